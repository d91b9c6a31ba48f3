//! Geometry: rays, shapes, BVH and portals. All in world space, `f64`.
