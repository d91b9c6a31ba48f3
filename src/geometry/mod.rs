//! Geometry: rays, analytic shapes, triangles, the BVH, and portals.
//!
//! Everything is world space in `f64`: scenes may sit 1e5 from the origin and
//! portals may differ in size by 1e6, where `f32` runs out of digits.
//!
//! - [`ray`]: rays and the scale-aware origin offset for spawned rays.
//! - [`shapes`]: sphere (stable form), plane, quad, disc, triangle.
//! - [`bvh`]: a SAH bounding-volume hierarchy over finite primitives.
//! - [`portal`]: the portal frame, ray-portal hit, and the teleport transform.

// Samples must be the same bits on every CPU and C library: no platform
// libm here (clippy.toml).
#![warn(clippy::disallowed_methods)]

pub mod bvh;
pub mod portal;
pub mod ray;
pub mod shapes;

pub use glam::DVec3 as Vec3;
pub use portal::Portal;
pub use ray::Ray;
