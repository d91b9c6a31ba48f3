//! Analytic shapes and triangles: intersection, area sampling, bounds.
//!
//! All functions take world-space rays with unit directions and return the
//! parametric distance `t` of the nearest hit in `(t_min, t_max)`; a sphere
//! skips the roots within its skin (see [`Sphere::intersect`]), so from its
//! own surface inwards it returns the far one.

use glam::DVec3;

use super::Ray;

/// Smallest distance a hit may have. Spawned rays are already offset off
/// their surface (see [`super::ray::offset_origin`]), so this only rejects
/// hits at the origin itself (a sphere also skips its skin, see
/// [`Sphere::intersect`]).
pub const T_MIN: f64 = 0.0;

/// A flat primitive's skin: a hit is refused when the ray starts within
/// this many units of `f64::EPSILON` of its plane, relative to the
/// magnitudes its distance was computed from (the corner's or vertices'
/// offsets from the ray's origin), where the sign of that distance is
/// rounding. The spawn offset scales with the hit point's coordinates
/// instead, and on a quad or triangle whose corners lie 1e4 from a hit
/// near the origin it was 10 times below the rounding: up to 39 % of the
/// bounces met their own surface again (pbrt-v4 refuses `t` below its
/// error bound the same way). 64 covers the distance's own rounding (a
/// few ulps of those magnitudes) and the hit point's, moved back onto the
/// plane from the same far reference point ([`Quad::intersect`]).
const FLAT_SKIN: f64 = 64.0 * f64::EPSILON;

/// Axis-aligned bounding box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: DVec3,
    pub max: DVec3,
}

/// The empty box, which any union leaves unchanged.
impl Default for Aabb {
    fn default() -> Self {
        Aabb::EMPTY
    }
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb {
        min: DVec3::splat(f64::INFINITY),
        max: DVec3::splat(f64::NEG_INFINITY),
    };
    pub fn union(self, o: Aabb) -> Aabb {
        Aabb {
            min: self.min.min(o.min),
            max: self.max.max(o.max),
        }
    }
    pub fn grow(self, p: DVec3) -> Aabb {
        Aabb {
            min: self.min.min(p),
            max: self.max.max(p),
        }
    }
    pub fn centroid(&self) -> DVec3 {
        (self.min + self.max) * 0.5
    }
    /// Whether the two closed boxes share a point (touching counts).
    #[inline]
    pub fn overlaps(&self, o: &Aabb) -> bool {
        self.min.cmple(o.max).all() && o.min.cmple(self.max).all()
    }
    pub fn surface_area(&self) -> f64 {
        let e = (self.max - self.min).max(DVec3::ZERO);
        2.0 * (e.x * e.y + e.y * e.z + e.z * e.x)
    }
    /// Slab test against a ray with precomputed inverse direction: whether
    /// the ray meets the closed box at some `t` in `[0, t_max]` (within a
    /// slack of 4 ulps of the exit).
    #[inline]
    pub fn hit(&self, o: DVec3, inv_d: DVec3, t_max: f64) -> bool {
        // Per axis the face met first is chosen by the direction's sign bit
        // (a direction of -0.0 has the inverse -inf), so the crossings come
        // in order without comparing them. A ray parallel to a face and in
        // its plane (the direction's component zero, the origin's coordinate
        // the face's) makes 0 * inf = NaN for that face, and the
        // comparisons below are false for NaN: that axis leaves the span
        // alone, as it should, the ray lying in the slab. (`f64::min` took
        // the other face's infinity instead, and the box was missed.)
        let (mut tmin, mut tmax) = (0.0, t_max);
        for a in 0..3 {
            let (first, last) = if inv_d[a].is_sign_negative() {
                (self.max[a], self.min[a])
            } else {
                (self.min[a], self.max[a])
            };
            let near = (first - o[a]) * inv_d[a];
            let far = (last - o[a]) * inv_d[a];
            if near > tmin {
                tmin = near;
            }
            if far < tmax {
                tmax = far;
            }
        }
        // A tiny relative slack keeps rays along a face from slipping through.
        tmin <= tmax * (1.0 + 4.0 * f64::EPSILON)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub center: DVec3,
    pub radius: f64,
}

impl Sphere {
    /// Ray-sphere intersection in the numerically stable form of Haines et
    /// al., "Precision Improvements for Ray/Sphere Intersection" (Ray Tracing
    /// Gems, ch. 7): the discriminant is computed from the ray's closest
    /// approach, not from `b^2 - 4ac`, and the smaller root from `c / q`.
    #[inline(always)]
    pub fn intersect(&self, ray: &Ray, t_max: f64) -> Option<f64> {
        let f = ray.o - self.center;
        let b = -f.dot(ray.d); // d is unit, a = 1
        let c = f.length_squared() - self.radius * self.radius;
        let l = f + b * ray.d;
        let disc = self.radius * self.radius - l.length_squared();
        if disc < 0.0 {
            return None;
        }
        // `copysign` is `signum() *` here (the root is not negative, a zero
        // root makes `q` zero or `b` either way, NaN stays NaN) without
        // signum's NaN test.
        let q = b + disc.sqrt().copysign(b);
        if q == 0.0 {
            return None;
        }
        let (t0, t1) = {
            let a = c / q;
            let b2 = q;
            if a < b2 { (a, b2) } else { (b2, a) }
        };
        let skin = self.skin();
        if t0 > skin && t0 < t_max {
            Some(t0)
        } else if t1 > skin && t1 < t_max {
            Some(t1)
        } else {
            None
        }
    }
    /// Roots this near are the surface the ray starts on, not a hit. A
    /// point on the sphere is known to about `ulp(|center| + radius)` (`c`
    /// above cancels at `ulp(radius²)`), which the spawn offset, ulps of the
    /// point's own coordinates, does not cover where a large sphere has
    /// small coordinates: a ground sphere of radius 1e4 shadowed a third
    /// of its points 42-67 units from the origin. 2^-40 of the sphere's
    /// scale is 2^12 ulps of it: the near root's error, about `ulp(scale) /
    /// cos` for a ray at angle `acos(cos)` to the normal, stays inside it
    /// down to grazing angles of cos 2^-12. The price is a gap: a ray
    /// from another surface that close to the sphere (1.8e-8 on that
    /// ground sphere, 1.2e-5 on an Earth-sized one) skips the near side
    /// and, heading in, meets the far side from within.
    ///
    /// At most 2^-20 of the radius, though: a small sphere far from the
    /// origin (radius 1 at 1e13, a skin of 9) was seen through from 4 units
    /// away. The cap applies only to spheres under 2^-20 of their scale.
    /// Their points have coordinates as large as the centre's, so the spawn
    /// offset, 2^14 ulps of each coordinate along the normal, is what keeps
    /// a ray off its own sphere there, as on any surface far from the
    /// origin; the skin is not needed for it. What the offset leaves
    /// uncovered (where the normal barely leans into a large coordinate)
    /// is a small multiple of 2^-66 of the scale, over the cosine, which
    /// the cap covers while the radius is above about 2^-40 of the scale:
    /// a sphere of a few thousand ulps, not one that renders anyway. The
    /// hard cases far-sphere.obj and far-sphere-light.obj check both sides:
    /// the sphere is seen, and its light does not shadow itself.
    #[inline(always)]
    fn skin(&self) -> f64 {
        const SKIN: f64 = 1.0 / 1_099_511_627_776.0; // 2^-40
        const OF_RADIUS: f64 = 1.0 / 1_048_576.0; // 2^-20
        (SKIN * (self.center.abs().max_element() + self.radius)).min(OF_RADIUS * self.radius)
    }
    /// Unit outward normal at `p`, a point on the sphere. Normalised, not
    /// just divided by the radius: far from the origin `p` is known only to
    /// ulps of its coordinates, and `|p - c| / r` strays from 1 by their
    /// ratio to the radius (7e-4 for radius 1 at 1e13). Divided first, so
    /// a tiny radius does not underflow the length.
    #[inline]
    pub fn normal_at(&self, p: DVec3) -> DVec3 {
        let n = (p - self.center) / self.radius;
        n / n.length()
    }
    pub fn area(&self) -> f64 {
        4.0 * std::f64::consts::PI * self.radius * self.radius
    }
    pub fn bounds(&self) -> Aabb {
        Aabb {
            min: self.center - DVec3::splat(self.radius),
            max: self.center + DVec3::splat(self.radius),
        }
    }
    /// Uniform point on the surface and its outward normal.
    pub fn sample(&self, u: [f64; 2]) -> (DVec3, DVec3) {
        let z = 1.0 - 2.0 * u[0];
        let r = (1.0 - z * z).max(0.0).sqrt();
        let phi = 2.0 * std::f64::consts::PI * u[1];
        let (s, c) = libm::sincos(phi);
        let n = DVec3::new(r * c, r * s, z);
        (self.center + n * self.radius, n)
    }
}

/// Infinite plane through `point`; `normal` is unit and marks the front
/// side. Scenes build it with `point` the plane's foot from the origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub point: DVec3,
    pub normal: DVec3,
}

impl Plane {
    #[inline]
    pub fn intersect(&self, ray: &Ray, t_max: f64) -> Option<f64> {
        let denom = ray.d.dot(self.normal);
        if denom == 0.0 {
            return None;
        }
        let t = (self.point - ray.o).dot(self.normal) / denom;
        (t > T_MIN && t < t_max).then_some(t)
    }
}

/// Parallelogram `origin + a e1 + b e2`, `a, b` in `[0, 1]`; front is
/// `e1 x e2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quad {
    pub origin: DVec3,
    pub e1: DVec3,
    pub e2: DVec3,
    /// Unit normal `e1 x e2 / |e1 x e2|`.
    pub normal: DVec3,
    /// `(e1 x e2) / |e1 x e2|^2`, for the planar coordinates.
    w: DVec3,
    area: f64,
}

impl Quad {
    pub fn new(origin: DVec3, e1: DVec3, e2: DVec3) -> Quad {
        let n = e1.cross(e2);
        let len2 = n.length_squared();
        Quad {
            origin,
            e1,
            e2,
            normal: n / len2.sqrt(),
            w: n / len2,
            area: len2.sqrt(),
        }
    }
    #[inline(always)]
    pub fn intersect(&self, ray: &Ray, t_max: f64) -> Option<f64> {
        let denom = ray.d.dot(self.normal);
        if denom == 0.0 {
            return None;
        }
        let rel = self.origin - ray.o;
        let across = rel.dot(self.normal);
        let t = across / denom;
        if !(t > T_MIN && t < t_max) || across.abs() <= FLAT_SKIN * rel.abs().dot(self.normal.abs())
        {
            return None;
        }
        // Relative to the quad, not through the world point `o + t d`,
        // which far from the origin is rounded to ulp(|o|) (at 1e13 an edge
        // moved by 1e-3 whatever the quad's size).
        let q = ray.d * t - rel;
        let a = self.w.dot(q.cross(self.e2));
        let b = self.w.dot(self.e1.cross(q));
        ((0.0..=1.0).contains(&a) && (0.0..=1.0).contains(&b)).then_some(t)
    }
    pub fn area(&self) -> f64 {
        self.area
    }
    pub fn bounds(&self) -> Aabb {
        Aabb::EMPTY
            .grow(self.origin)
            .grow(self.origin + self.e1)
            .grow(self.origin + self.e2)
            .grow(self.origin + self.e1 + self.e2)
    }
    pub fn sample(&self, u: [f64; 2]) -> DVec3 {
        self.origin + self.e1 * u[0] + self.e2 * u[1]
    }
}

/// Disc; `normal` is unit and marks the front side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Disc {
    pub center: DVec3,
    pub normal: DVec3,
    pub radius: f64,
    /// Orthonormal tangents spanning the disc (any pair will do: a disc's
    /// look does not depend on them).
    pub s: DVec3,
    pub t: DVec3,
}

impl Disc {
    pub fn new(center: DVec3, normal: DVec3, radius: f64) -> Disc {
        let (s, t) = normal.any_orthonormal_pair();
        Disc {
            center,
            normal,
            radius,
            s,
            t,
        }
    }
    #[inline(always)]
    pub fn intersect(&self, ray: &Ray, t_max: f64) -> Option<f64> {
        let denom = ray.d.dot(self.normal);
        if denom == 0.0 {
            return None;
        }
        let rel = self.center - ray.o;
        let across = rel.dot(self.normal);
        let t = across / denom;
        if !(t > T_MIN && t < t_max) || across.abs() <= FLAT_SKIN * rel.abs().dot(self.normal.abs())
        {
            return None;
        }
        // Relative to the disc, as for a quad (and with its skin).
        let q = ray.d * t - rel;
        let (u, v) = (q.dot(self.s), q.dot(self.t));
        (u * u + v * v <= self.radius * self.radius).then_some(t)
    }
    pub fn area(&self) -> f64 {
        std::f64::consts::PI * self.radius * self.radius
    }
    pub fn bounds(&self) -> Aabb {
        // Extent of a disc along axis i is r * sqrt(1 - n_i^2).
        let e = (DVec3::ONE - self.normal * self.normal).max(DVec3::ZERO);
        let e = DVec3::new(e.x.sqrt(), e.y.sqrt(), e.z.sqrt()) * self.radius;
        Aabb {
            min: self.center - e,
            max: self.center + e,
        }
    }
    pub fn sample(&self, u: [f64; 2]) -> DVec3 {
        let (x, y) = concentric_disc(u);
        self.center + (self.s * x + self.t * y) * self.radius
    }
}

/// Triangle with vertices `a, b, c`; front is `(b - a) x (c - a)`. The
/// vertices are kept as given, not as edges from `a`: triangles of a mesh
/// that share a vertex then hold the same bits for it, which the watertight
/// intersection relies on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangle {
    pub a: DVec3,
    pub b: DVec3,
    pub c: DVec3,
    pub normal: DVec3,
    area: f64,
}

impl Triangle {
    /// `None` for a degenerate (zero-area or non-finite) triangle, which a
    /// scene then simply does not contain.
    pub fn new(a: DVec3, b: DVec3, c: DVec3) -> Option<Triangle> {
        let n = (b - a).cross(c - a);
        let len = n.length();
        if !(len > 0.0 && len.is_finite()) {
            return None;
        }
        Some(Triangle {
            a,
            b,
            c,
            normal: n / len,
            area: 0.5 * len,
        })
    }
    /// The edge `b - a`.
    #[inline]
    pub fn e1(&self) -> DVec3 {
        self.b - self.a
    }
    /// The edge `c - a`.
    #[inline]
    pub fn e2(&self) -> DVec3 {
        self.c - self.a
    }
    /// Watertight ray-triangle intersection (Woop, Benthin and Wald 2013,
    /// as in pbrt-v4), in `f64`. The vertices are moved to the ray's origin
    /// and sheared so the ray runs along +z; which side of an edge the ray
    /// passes is then a 2-D cross product of the edge's two transformed
    /// vertices. That value depends only on those vertices and the ray, and
    /// `x y' - y x'` rounds to exactly the negation of `x' y - y' x`, so two
    /// triangles sharing an edge see the ray on opposite sides of it, or
    /// both on it (a hit for both): no ray passes between them.
    /// Möller-Trumbore computes each triangle's barycentrics from its own
    /// edge vectors, and 0.35 % of rays aimed at a shared diagonal missed
    /// both triangles.
    #[inline]
    pub fn intersect(&self, ray: &Ray, t_max: f64) -> Option<f64> {
        // The axis along which the direction is largest becomes z.
        let ad = ray.d.abs();
        let kz = if ad.x > ad.y {
            if ad.x > ad.z { 0 } else { 2 }
        } else if ad.y > ad.z {
            1
        } else {
            2
        };
        let (kx, ky) = ((kz + 1) % 3, (kz + 2) % 3);
        let sz = 1.0 / ray.d[kz];
        let (sx, sy) = (-ray.d[kx] * sz, -ray.d[ky] * sz);
        let sheared = |v: DVec3| {
            let p = v - ray.o;
            let z = p[kz];
            (p[kx] + sx * z, p[ky] + sy * z, z)
        };
        let (x0, y0, z0) = sheared(self.a);
        let (x1, y1, z1) = sheared(self.b);
        let (x2, y2, z2) = sheared(self.c);
        // Edge functions: twice the signed areas the ray's (0, 0) makes
        // with each edge, zero on it.
        let e0 = x1 * y2 - y1 * x2;
        let e1 = x2 * y0 - y2 * x0;
        let e2 = x0 * y1 - y0 * x1;
        if (e0 < 0.0 || e1 < 0.0 || e2 < 0.0) && (e0 > 0.0 || e1 > 0.0 || e2 > 0.0) {
            return None;
        }
        let det = e0 + e1 + e2;
        if det == 0.0 || !det.is_finite() {
            return None;
        }
        // The barycentric mean of the vertices' z, over the ray's z speed.
        let t = (e0 * z0 + e1 * z1 + e2 * z2) / det * sz;
        if !(t > T_MIN && t < t_max) {
            return None;
        }
        // The skin, across the plane: the distance is rounded to ulps of
        // the sheared vertices (within twice their offsets from the origin).
        let scale = [x0, y0, z0, x1, y1, z1, x2, y2, z2]
            .into_iter()
            .fold(0.0f64, |m, v| m.max(v.abs()));
        (t * ray.d.dot(self.normal).abs() > FLAT_SKIN * scale).then_some(t)
    }
    pub fn area(&self) -> f64 {
        self.area
    }
    pub fn bounds(&self) -> Aabb {
        Aabb::EMPTY.grow(self.a).grow(self.b).grow(self.c)
    }
    pub fn sample(&self, u: [f64; 2]) -> DVec3 {
        // Uniform barycentrics: (1 - sqrt u0, sqrt u0 (1 - u1), sqrt u0 u1).
        let su = u[0].sqrt();
        self.a + self.e1() * (su * (1.0 - u[1])) + self.e2() * (su * u[1])
    }
}

/// Shirley-Chiu concentric map of the unit square onto the unit disc
/// (area-preserving up to a constant, so uniform in, uniform out).
#[inline]
pub fn concentric_disc(u: [f64; 2]) -> (f64, f64) {
    let a = 2.0 * u[0] - 1.0;
    let b = 2.0 * u[1] - 1.0;
    if a == 0.0 && b == 0.0 {
        return (0.0, 0.0);
    }
    let (r, theta) = if a.abs() > b.abs() {
        (a, std::f64::consts::FRAC_PI_4 * (b / a))
    } else {
        (
            b,
            std::f64::consts::FRAC_PI_2 - std::f64::consts::FRAC_PI_4 * (a / b),
        )
    };
    let (s, c) = libm::sincos(theta);
    (r * c, r * s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit quad and a disc of radius 1/2 at 1e13 (where ulp is 2^-9),
    /// seen from 4 in front: a ray whose crossing is 5e-4 past an edge
    /// misses, one inside hits. Through the world point `o + t d`, rounded
    /// to 2^-9, the first two hit (edge coordinates 1.0 and 0.0).
    #[test]
    fn far_quads_and_discs_keep_their_edges() {
        let x = 1e13;
        let quad = Quad::new(DVec3::new(x, 0.0, 0.0), DVec3::X, DVec3::Y);
        let disc = Disc::new(DVec3::new(x + 0.5, 0.5, 0.0), DVec3::Z, 0.5);
        let o = DVec3::new(x + 0.5, 0.5, 4.0);
        // (lateral offset at the plane, inside?)
        for (dx, inside) in [
            (0.5005, false),
            (-0.5004, false),
            (0.4, true),
            (-0.4999, true),
        ] {
            let ray = Ray::new(o, DVec3::new(dx, 0.0, -4.0).normalize());
            assert_eq!(
                quad.intersect(&ray, f64::INFINITY).is_some(),
                inside,
                "quad, {dx}"
            );
            assert_eq!(
                disc.intersect(&ray, f64::INFINITY).is_some(),
                inside,
                "disc, {dx}"
            );
        }
    }

    /// The slab test on the unit box, from outside, inside, along and in the
    /// planes of its faces (where 0 * inf = NaN), with both signs of a zero
    /// direction component, and on a flat box.
    #[test]
    fn box_hits_include_rays_in_a_face_plane() {
        let unit = Aabb {
            min: DVec3::ZERO,
            max: DVec3::ONE,
        };
        let flat = Aabb {
            min: DVec3::ZERO,
            max: DVec3::new(1.0, 0.0, 1.0),
        };
        let hit = |b: &Aabb, o: [f64; 3], d: [f64; 3], t_max: f64| {
            b.hit(DVec3::from(o), DVec3::ONE / DVec3::from(d), t_max)
        };
        let inf = f64::INFINITY;
        for zero in [0.0, -0.0] {
            // Along y, in the planes x = 0 and x = 1, from below, inside and
            // from above looking down; and along a face's edge.
            for x in [0.0, 1.0] {
                assert!(hit(&unit, [x, -2.0, 0.5], [zero, 1.0, zero], inf), "x {x}");
                assert!(hit(&unit, [x, 0.5, 0.5], [zero, 1.0, zero], inf), "x {x}");
                assert!(hit(&unit, [x, 3.0, 0.5], [zero, -1.0, zero], inf), "x {x}");
                assert!(hit(&unit, [x, -2.0, 1.0], [zero, 1.0, zero], inf), "x {x}");
            }
            // In the plane of a flat box, from its side, and across it.
            assert!(hit(&flat, [-1.0, 0.0, 0.5], [1.0, zero, zero], inf));
            assert!(hit(&flat, [0.5, 2.0, 0.5], [zero, -1.0, zero], inf));
            // Parallel to the faces and outside the slab: a miss.
            assert!(!hit(&unit, [1.5, -2.0, 0.5], [zero, 1.0, zero], inf));
            assert!(!hit(&unit, [-1e-300, -2.0, 0.5], [zero, 1.0, zero], inf));
            assert!(!hit(&flat, [0.5, 1e-300, -2.0], [zero, zero, 1.0], inf));
        }
        // The span: behind the origin, short of `t_max`, and just reaching it.
        assert!(!hit(&unit, [0.5, 2.0, 0.5], [0.0, 1.0, 0.0], inf));
        assert!(!hit(&unit, [0.5, -2.0, 0.5], [0.0, 1.0, 0.0], 1.5));
        assert!(hit(&unit, [0.5, -2.0, 0.5], [0.0, 1.0, 0.0], 2.0));
        let d = DVec3::new(1.0, 1.0, 0.0).normalize();
        assert!(hit(&unit, [-0.5, -0.5, 0.5], d.into(), inf));
        assert!(!hit(&unit, [-0.5, -1.6, 0.5], d.into(), inf));
    }

    #[test]
    fn stable_sphere_hit_far_away_is_accurate() {
        // A tiny sphere seen from far away: the naive quadratic loses all
        // digits of the discriminant here.
        let s = Sphere {
            center: DVec3::new(0.0, 0.0, 1e7),
            radius: 1e-2,
        };
        let r = Ray::new(DVec3::ZERO, DVec3::Z);
        let t = s.intersect(&r, f64::INFINITY).expect("hit");
        assert!((t - (1e7 - 1e-2)).abs() < 1e-6, "t = {t}");
    }

    #[test]
    fn sphere_from_inside_hits_far_side() {
        let s = Sphere {
            center: DVec3::ZERO,
            radius: 2.0,
        };
        let r = Ray::new(DVec3::ZERO, DVec3::X);
        assert_eq!(s.intersect(&r, f64::INFINITY), Some(2.0));
    }

    #[test]
    fn quad_and_triangle_hit_inside_only() {
        let q = Quad::new(DVec3::ZERO, DVec3::X, DVec3::Y);
        let down = -DVec3::Z;
        assert!(
            q.intersect(&Ray::new(DVec3::new(0.5, 0.5, 1.0), down), 9.0)
                .is_some()
        );
        assert!(
            q.intersect(&Ray::new(DVec3::new(1.5, 0.5, 1.0), down), 9.0)
                .is_none()
        );
        let t = Triangle::new(DVec3::ZERO, DVec3::X, DVec3::Y).expect("tri");
        assert!(
            t.intersect(&Ray::new(DVec3::new(0.2, 0.2, 1.0), down), 9.0)
                .is_some()
        );
        assert!(
            t.intersect(&Ray::new(DVec3::new(0.6, 0.6, 1.0), down), 9.0)
                .is_none()
        );
        assert!(Triangle::new(DVec3::ZERO, DVec3::X, DVec3::X * 2.0).is_none());
    }

    /// An octahedron's eight triangles, sharing their six vertices, tilted
    /// and moved off the axes so no coordinate is round.
    fn octahedron() -> Vec<Triangle> {
        let (s, c) = libm::sincos(0.37);
        let turn = |v: DVec3| DVec3::new(c * v.x - s * v.z, v.y, s * v.x + c * v.z);
        let at = DVec3::new(0.31, -0.17, 0.73);
        let v = [
            DVec3::X * 1.3,
            -DVec3::X * 0.7,
            DVec3::Y * 1.1,
            -DVec3::Y * 0.9,
            DVec3::Z * 1.7,
            -DVec3::Z * 0.6,
        ]
        .map(|p| {
            let p = turn(p);
            turn(DVec3::new(p.z, p.x, p.y)) + at
        });
        let faces = [
            [0, 2, 4],
            [2, 1, 4],
            [1, 3, 4],
            [3, 0, 4],
            [2, 0, 5],
            [1, 2, 5],
            [3, 1, 5],
            [0, 3, 5],
        ];
        faces
            .iter()
            .map(|f| Triangle::new(v[f[0]], v[f[1]], v[f[2]]).expect("face"))
            .collect()
    }

    /// A closed mesh has no cracks: a ray aimed at a point of an edge two
    /// faces share, or at a vertex, hits, from inside the mesh or from
    /// outside where every face around the point faces it (past a
    /// silhouette, a point rounded off the edge may miss by right). Möller-Trumbore judges each
    /// triangle by its own edge vectors, and such rays slipped between the
    /// faces.
    #[test]
    fn a_closed_mesh_lets_no_ray_through_its_edges() {
        let mesh = octahedron();
        let centre = DVec3::new(0.31, -0.17, 0.73);
        let mut key = 3u64;
        let mut u = || {
            key = crate::render::sampler::mix64(key);
            crate::render::sampler::unit(key)
        };
        let first_hit = |ray: &Ray| {
            mesh.iter()
                .filter_map(|t| t.intersect(ray, f64::INFINITY))
                .reduce(f64::min)
        };
        let (mut inside, mut outside) = (0, 0);
        for k in 0..40_000 {
            let t = mesh[(u() * 8.0) as usize % 8];
            let (p, q) = match (u() * 3.0) as usize {
                0 => (t.a, t.b),
                1 => (t.b, t.c),
                _ => (t.c, t.a),
            };
            // A point of the edge (its end, a vertex, one time in ten).
            let f = if u() < 0.1 { 0.0 } else { u() };
            let aim = p + (q - p) * f;
            // The faces around that point: the edge's two, or the vertex's.
            let has = |f: &Triangle, v: DVec3| f.a == v || f.b == v || f.c == v;
            let around: Vec<&Triangle> = mesh
                .iter()
                .filter(|m| has(m, p) && (f == 0.0 || has(m, q)))
                .collect();
            assert!(around.len() >= 2);
            let eye = if k % 2 == 0 {
                inside += 1;
                centre + DVec3::new(u() - 0.5, u() - 0.5, u() - 0.5) * 0.2
            } else {
                let eye =
                    DVec3::new(u() - 0.5, u() - 0.5, u() - 0.5).normalize() * (3.0 + 30.0 * u());
                if around.iter().any(|m| (eye - aim).dot(m.normal) <= 0.0) {
                    continue;
                }
                outside += 1;
                eye
            };
            let hit = first_hit(&Ray::new(eye, (aim - eye).normalize()));
            let dist = (aim - eye).length();
            assert!(
                hit.is_some_and(|t| (t - dist).abs() <= dist * 1e-12),
                "a ray from {eye:?} to {aim:?} ({dist}) slipped through: {hit:?}"
            );
        }
        assert!(inside == 20_000 && outside > 5_000, "{inside} {outside}");
    }

    #[test]
    fn disc_bounds_contain_samples() {
        let d = Disc::new(
            DVec3::new(1.0, 2.0, 3.0),
            DVec3::new(1.0, 1.0, 0.0).normalize(),
            2.0,
        );
        let b = d.bounds();
        for i in 0..16 {
            for j in 0..16 {
                let p = d.sample([(i as f64 + 0.5) / 16.0, (j as f64 + 0.5) / 16.0]);
                assert!(p.cmpge(b.min - 1e-12).all() && p.cmple(b.max + 1e-12).all());
            }
        }
    }
}
