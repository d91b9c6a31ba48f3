//! # portalfarm
//!
//! A ray tracer for scenes with *viewing portals* (linked discs that act as
//! windows between two places) served as a distributed tile renderer over
//! HTTP. The project's shared design document, `DESIGN.md`, fixes the
//! contracts and this crate implements them; it is kept outside this
//! repository (at `../shared/DESIGN.md` beside it), and "DESIGN.md section
//! N" in the docs and comments refers to it.
//!
//! # Layout
//!
//! - [`geometry`]: rays, analytic shapes, triangles and the BVH, and the
//!   portal frame, intersection and teleport transform.
//! - [`scene`]: the scene description ([`scene::model`]), the `.obj`-extended
//!   parser and writer, JSON (its counts bounded while it is read,
//!   [`scene::bounded`]), validation, and [`scene::Scene`], the built,
//!   traceable scene.
//! - [`render`]: camera, per-sample random numbers, materials, lights, the
//!   integrators (one sample of transport each) and portal lighting, the film
//!   that merges tile buffers, image output, the tile loop that ties them,
//!   the render settings with their limits, and the renderer id every
//!   process of a farm must share ([`render::version`]).
//! - [`farm`]: the render farm: protocol types, the coordinator (HTTP API,
//!   scheduler, dashboard), the SQLite store, workers, the client, TLS,
//!   metrics, the farm's parsing and hashing of scenes ([`farm::scene_io`])
//!   and the bundled scenes ([`farm::scenes`]).
//! - [`cli`]: the `portalfarm` command line; `main.rs` only calls it.
//! - `test_stats` (tests only): the normal quantile and standard error
//!   that the unit tests' Monte Carlo bounds are derived from.

pub mod cli;
pub mod farm;
pub mod geometry;
pub mod render;
pub mod scene;
#[cfg(test)]
mod test_stats;
