//! Portals: linked discs that are windows between two places.
//!
//! The frame, the hit test and the teleport are exactly DESIGN.md section 1.
//! A portal `P` has centre `c`, radius `r` and an orthonormal frame
//! `B = [b t n]` (baseline, tangent, normal) built from the paper's angles in
//! closed form. Local coordinates of a world point `p` are
//! `l = B^T (p - c) / r`; the disc is `w = 0, u^2 + v^2 <= 1`. Only the front
//! face (`d . n < 0`) is a portal; rays pass through the back.
//!
//! Linked portals are joined back to back: `F = diag(1, -1, -1)` (a half turn
//! about the baseline, so nothing is mirrored), and
//! `T(p) = c_Q + (r_Q / r_P) B_Q F B_P^T (p - c_P)`, `R(d) = B_Q F B_P^T d`.

use glam::DVec3;

use super::Ray;
use super::ray::offset_origin;
use super::shapes::Aabb;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Portal {
    pub center: DVec3,
    pub radius: f64,
    /// Baseline: the "up" reference of the image seen through the portal.
    pub b: DVec3,
    /// Tangent, `n x b`.
    pub t: DVec3,
    /// Unit normal; the front face looks along it.
    pub n: DVec3,
    /// Index of the linked portal in the scene's portal list.
    pub link: usize,
}

/// A ray-portal hit in the portal's local disc coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PortalHit {
    pub t: f64,
    /// Local coordinates on the unit disc, `u^2 + v^2 <= 1`.
    pub u: f64,
    pub v: f64,
}

/// The closed-form frame of DESIGN.md section 1: columns of
/// `Rz(theta) Ry(phi) Rz(rho)` (baseline, tangent, normal).
pub fn frame(theta: f64, phi: f64, rho: f64) -> (DVec3, DVec3, DVec3) {
    let (st, ct) = libm::sincos(theta);
    let (sp, cp) = libm::sincos(phi);
    let (sr, cr) = libm::sincos(rho);
    let n = DVec3::new(sp * ct, sp * st, cp);
    let b = DVec3::new(cp * ct, cp * st, -sp) * cr + DVec3::new(-st, ct, 0.0) * sr;
    let t = n.cross(b);
    (b, t, n)
}

impl Portal {
    pub fn new(center: DVec3, theta: f64, phi: f64, rho: f64, radius: f64, link: usize) -> Portal {
        let (b, t, n) = frame(theta, phi, rho);
        Portal {
            center,
            radius,
            b,
            t,
            n,
            link,
        }
    }

    pub fn area(&self) -> f64 {
        std::f64::consts::PI * self.radius * self.radius
    }

    /// Hits the front face only, inside the disc (rim included).
    #[inline]
    pub fn intersect(&self, ray: &Ray, t_max: f64) -> Option<PortalHit> {
        let dn = ray.d.dot(self.n);
        // Back face and exactly grazing rays (and NaN): not a portal hit.
        if dn >= 0.0 || dn.is_nan() {
            return None;
        }
        let rel = ray.o - self.center;
        let t = -rel.dot(self.n) / dn;
        if !(t > 0.0 && t < t_max) {
            return None;
        }
        // Local coordinates, snapped onto the plane (w = 0) by construction:
        // u, v come from the in-plane components only.
        let l = rel + ray.d * t;
        let u = l.dot(self.b) / self.radius;
        let v = l.dot(self.t) / self.radius;
        (u * u + v * v <= 1.0).then_some(PortalHit { t, u, v })
    }

    /// World point of local disc coordinates `(u, v)`.
    #[inline]
    pub fn point(&self, u: f64, v: f64) -> DVec3 {
        self.center + (self.b * u + self.t * v) * self.radius
    }

    /// `R_{P->Q}(d)`, with `q` this portal's link.
    #[inline]
    pub fn map_dir(&self, q: &Portal, d: DVec3) -> DVec3 {
        q.b * d.dot(self.b) - q.t * d.dot(self.t) - q.n * d.dot(self.n)
    }

    /// `T_{P->Q}(p)`, with `q` this portal's link.
    #[inline]
    pub fn map_point(&self, q: &Portal, p: DVec3) -> DVec3 {
        let rel = p - self.center;
        let s = q.radius / self.radius;
        q.center + (q.b * rel.dot(self.b) - q.t * rel.dot(self.t) - q.n * rel.dot(self.n)) * s
    }

    /// Continues a ray that hit this portal's front at `hit` out of `q`'s
    /// front. The exit point is mapped from the snapped local `(u, v)`, not
    /// from the world hit point, and starts on `q`'s plane offset along `+n_q`
    /// (never along the ray), so it cannot hit `q` again.
    #[inline]
    pub fn teleport(&self, q: &Portal, ray: &Ray, hit: &PortalHit) -> Ray {
        let exit = q.center + (q.b * hit.u - q.t * hit.v) * q.radius;
        let mut d = self.map_dir(q, ray.d);
        // `R d . n_Q = -(d . n_P) > 0` holds exactly, but for a grazing ray
        // the rounding of the in-plane terms (~1e-16) can outweigh it: keep
        // the exit's normal component at least 1e-12, so the ray always
        // leaves Q's front (a tilt far below any visible angle).
        let want = (-ray.d.dot(self.n)).max(1e-12);
        let dn = d.dot(q.n);
        if dn < want {
            d += q.n * (want - dn);
        }
        // R is a rotation; renormalise only to stop drift over long chains.
        d /= d.length();
        Ray::new(offset_origin(exit, q.n), d)
    }

    pub fn bounds(&self) -> Aabb {
        let e = (DVec3::ONE - self.n * self.n).max(DVec3::ZERO);
        let e = DVec3::new(e.x.sqrt(), e.y.sqrt(), e.z.sqrt()) * self.radius;
        Aabb {
            min: self.center - e,
            max: self.center + e,
        }
    }

    /// Whether `x` is strictly in front of the portal's plane.
    #[inline]
    pub fn in_front(&self, x: DVec3) -> bool {
        (x - self.center).dot(self.n) > 0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DMat3, DQuat};

    fn pair() -> (Portal, Portal) {
        let p = Portal::new(DVec3::new(1.0, 2.0, 3.0), 0.3, 1.1, -0.4, 0.5, 1);
        let q = Portal::new(DVec3::new(-4.0, 0.5, 2.0), -2.0, 2.5, 0.9, 2.0, 0);
        (p, q)
    }

    #[test]
    fn closed_form_frame_is_zyz_euler_rotation() {
        for &(theta, phi, rho) in &[
            (0.0, 0.0, 0.0),
            (0.3, 1.1, -0.4),
            (-2.0, 2.5, 0.9),
            (3.0, -1.0, 6.0),
        ] {
            let m = DMat3::from_quat(
                DQuat::from_rotation_z(theta)
                    * DQuat::from_rotation_y(phi)
                    * DQuat::from_rotation_z(rho),
            );
            let (b, t, n) = frame(theta, phi, rho);
            assert!((m * DVec3::X - b).length() < 1e-12);
            assert!((m * DVec3::Y - t).length() < 1e-12);
            assert!((m * DVec3::Z - n).length() < 1e-12);
        }
    }

    #[test]
    fn default_portal_is_xy_plane() {
        let (b, t, n) = frame(0.0, 0.0, 0.0);
        assert_eq!((b, t, n), (DVec3::X, DVec3::Y, DVec3::Z));
    }

    #[test]
    fn transform_round_trip_baseline_and_handedness() {
        let (p, q) = pair();
        let x = DVec3::new(0.3, -1.0, 7.0);
        let back = q.map_point(&p, p.map_point(&q, x));
        assert!((back - x).length() < 1e-12);
        // Baseline lands on baseline; det R = +1 (nothing mirrored).
        assert!((p.map_dir(&q, p.b) - q.b).length() < 1e-12);
        let r = DMat3::from_cols(
            p.map_dir(&q, DVec3::X),
            p.map_dir(&q, DVec3::Y),
            p.map_dir(&q, DVec3::Z),
        );
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        // The centre maps to the centre, radii scale.
        assert!((p.map_point(&q, p.center) - q.center).length() < 1e-12);
        let rim = p.point(1.0, 0.0);
        assert!(((p.map_point(&q, rim) - q.center).length() - q.radius).abs() < 1e-12);
    }

    #[test]
    fn ray_into_front_leaves_linked_front() {
        let (p, q) = pair();
        let o = p.center + p.n * 2.0 + p.b * 0.1;
        let ray = Ray::new(o, (p.point(0.2, -0.3) - o).normalize());
        let hit = p.intersect(&ray, f64::INFINITY).expect("front hit");
        // `point` and `intersect` use the same disc coordinates.
        assert!((hit.u - 0.2).abs() < 1e-12 && (hit.v + 0.3).abs() < 1e-12);
        assert!((ray.at(hit.t) - p.point(hit.u, hit.v)).length() < 1e-12);
        let out = p.teleport(&q, &ray, &hit);
        assert!(out.d.dot(q.n) > 0.0);
        assert!((out.d.dot(q.n) + ray.d.dot(p.n)).abs() < 1e-12);
        assert!(q.in_front(out.o));
        assert!(q.intersect(&out, f64::INFINITY).is_none());
        // The back face is not a portal.
        let back = Ray::new(p.center - p.n, p.n);
        assert!(p.intersect(&back, f64::INFINITY).is_none());
    }

    #[test]
    fn rim_rays_hit_or_miss_consistently() {
        let (p, q) = pair();
        let eye = p.center + p.n * 3.0 + p.t * 0.7;
        let mut hits = 0;
        for k in 0..4096 {
            let a = k as f64 / 4096.0 * std::f64::consts::TAU;
            // Exactly at the rim, and one part in 1e12 either side.
            for s in [1.0 - 1e-12, 1.0, 1.0 + 1e-12] {
                let (sa, ca) = libm::sincos(a);
                let target = p.point(s * ca, s * sa);
                let ray = Ray::new(eye, (target - eye).normalize());
                match p.intersect(&ray, f64::INFINITY) {
                    Some(h) => {
                        hits += 1;
                        // The decision is the one the local coordinates give,
                        // and the exit lies on the linked disc.
                        assert!(h.u * h.u + h.v * h.v <= 1.0);
                        let out = p.teleport(&q, &ray, &h);
                        let l = out.o - q.center;
                        let r2 = (l.dot(q.b).powi(2) + l.dot(q.t).powi(2)) / (q.radius * q.radius);
                        // The origin offset moves each coordinate by 2^14 ulps
                        // (~1.5e-11 here), so allow that much off the rim.
                        let slack =
                            4.0 * 16384.0 * f64::EPSILON * q.center.abs().max_element().max(1.0)
                                / q.radius;
                        assert!(r2 <= 1.0 + slack, "exit off the disc: {r2}");
                        assert!(out.d.dot(q.n) > 0.0 && out.d.is_finite());
                    }
                    None => assert!(s >= 1.0, "inside ray missed at {a}"),
                }
            }
        }
        assert!(hits >= 4096, "{hits}");
    }

    #[test]
    fn grazing_rays_never_produce_nan() {
        let (p, q) = pair();
        for k in 0..2000 {
            // |d . n| from 1e-1 down to 1e-300 and exactly 0.
            let e = if k == 1999 {
                0.0
            } else {
                libm::pow(10.0, -(k as f64) * 0.15)
            };
            let d = (p.b - p.n * e).normalize();
            let ray = Ray::new(p.center + p.n * e * 0.5 - p.b * 0.25, d);
            if let Some(h) = p.intersect(&ray, f64::INFINITY) {
                assert!(h.t.is_finite() && h.u.is_finite() && h.v.is_finite());
                let out = p.teleport(&q, &ray, &h);
                assert!(out.o.is_finite() && out.d.is_finite());
                assert!(out.d.dot(q.n) >= 0.0);
            }
        }
    }

    /// The hit interval is open at both ends, as for every shape: a ray
    /// starting on the disc does not meet it again at t = 0 (a path would
    /// cross it a second time in place), and a hit at exactly `t_max` is
    /// not nearer than what set `t_max`.
    #[test]
    fn hits_lie_strictly_between_zero_and_t_max() {
        let p = Portal::new(DVec3::ZERO, 0.0, 0.0, 0.0, 1.0, 0);
        let down = Ray::new(DVec3::new(0.25, 0.0, 0.0), -DVec3::Z);
        assert_eq!(p.intersect(&down, f64::INFINITY), None);
        let from_two = Ray::new(DVec3::new(0.25, 0.5, 2.0), -DVec3::Z);
        assert_eq!(p.intersect(&from_two, 2.0), None);
        let h = p.intersect(&from_two, 2.0f64.next_up()).expect("hit at 2");
        assert_eq!((h.t, h.u, h.v), (2.0, 0.25, 0.5));
    }
}
