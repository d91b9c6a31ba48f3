//! Scenes: the description, its parsers, validation, and the built scene.
//!
//! - [`model`]: the description ([`SceneDesc`]), serde-ready; JSON is its
//!   serde form.
//! - [`parse`]: the paper's `.obj`-extended text format (`tobj` reads meshes).
//! - [`validate`]: checks that every parser shares (links, radii, normals...).
//! - [`bounded`]: the counts a JSON scene may hold, checked while it is read.
//! - [`mod@write`]: the description back as `.obj`-extended text or JSON.
//! - [`build`]: turns a valid description into a traceable [`Scene`].

// Samples must be the same bits on every CPU and C library: no platform
// libm here (clippy.toml).
#![warn(clippy::disallowed_methods)]

pub mod bounded;
pub mod build;
pub mod model;
pub mod parse;
pub mod validate;
pub mod write;

pub use build::{BuildError, Scene};
pub use model::SceneDesc;
