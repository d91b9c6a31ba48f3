//! # portalfarm
//!
//! A ray tracer for scenes with *viewing portals* (linked discs that act as
//! windows between two places) served as a distributed tile renderer over
//! HTTP. `../shared/DESIGN.md` fixes the contracts; this crate implements them.
//!
//! # Layout
//!
//! - [`geometry`]: rays, analytic shapes, triangles and the BVH, and the
//!   portal frame, intersection and teleport transform.
//! - [`scene`]: the scene description ([`scene::model`]), the `.obj`-extended
//!   parser and writer, JSON, validation, and [`scene::Scene`], the built,
//!   traceable scene.
//! - [`render`]: camera, per-sample random numbers, materials, lights, the
//!   integrators (one sample of transport each) and portal lighting, the film
//!   that merges tile buffers, image output, the tile loop that ties them,
//!   and the render settings with their limits.
//! - [`farm`]: the render farm: protocol types, the coordinator (HTTP API,
//!   scheduler, dashboard), the SQLite store, workers, the client, TLS and
//!   metrics.
//! - [`cli`]: the `portalfarm` command line; `main.rs` only calls it.

pub mod cli;
pub mod farm;
pub mod geometry;
pub mod render;
pub mod scene;
