//! Rendering: everything between a built scene and pixels.
//!
//! - [`camera`]: primary rays. [`sampler`]: per-sample random numbers.
//! - [`material`]: BSDFs. [`light`]: emitters and the light-choice table.
//! - [`integrator`]: one sample of light transport per call (`whitted`,
//!   `path`, `reference`), with portal lighting in its own module.
//! - [`film`]: tile buffers and the frame they merge into.
//! - [`tile`]: the tile loop (one integrator call per pixel sample) and the
//!   local frame renderer. [`output`]: PNG, PFM and EXR.
//! - [`settings`]: what a render is asked for (integrator, portal light,
//!   samples, size, seed), its defaults, and the limits that refuse it.
//! - [`version`]: the renderer's identity (a digest of the sample-deciding
//!   sources), which every process of a farm must share.

// Samples must be the same bits on every CPU and C library: no platform
// libm here (clippy.toml).
#![warn(clippy::disallowed_methods)]

pub mod camera;
pub mod film;
pub mod integrator;
pub mod light;
pub mod material;
pub mod output;
pub mod sampler;
pub mod settings;
pub mod tile;
pub mod version;

pub use film::{Film, Rect, TileBuffer};
pub use settings::{
    IntegratorKind, Limits, MAX_IMAGE_SIDE, PortalLight, RenderSettings, SettingsOverrides,
};
pub use tile::{render_frame, render_sample, render_tile, render_tile_until};
