//! Property tests of the portal maths (issue 6, DESIGN.md section 1).
//!
//! Random portal pairs: any angles (including the exact axis-aligned ones),
//! radii log-uniform in 1e-3..1e3, centres up to 1e5 from the origin. Checked:
//!
//! - the transform round trip `T_{Q->P}(T_{P->Q}(p)) = p` and
//!   `R_{Q->P}(R_{P->Q}(d)) = d`, within an error bound derived from f64
//!   rounding (see [`K`]);
//! - the hit/miss decision of `Portal::intersect` against an independent f64
//!   reference (frame from quaternions, local-space intersection), with a
//!   margin band near the rim, for grazing rays and for origins on the plane
//!   where either answer is acceptable; band cases are counted;
//! - every exit ray of `teleport` leaves the linked portal's front
//!   (`d . n_Q > 0`, origin in front) and never hits it again;
//! - nothing is NaN or infinite.
//!
//! The number of cases and rays is printed (`--nocapture` shows it).

use std::cell::Cell;
use std::f64::consts::{FRAC_PI_2, PI};

use glam::{DMat3, DQuat, DVec3};
use portalfarm::geometry::portal::{PortalHit, frame};
use portalfarm::geometry::{Portal, Ray};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};

/// Unit roundoff of f64.
const U: f64 = f64::EPSILON / 2.0;

/// Error-bound multiplier, in units of `U` times the scale of the quantities
/// involved. Derivation (first-order, each rounded operation costs `<= U`
/// relative to its result, sin/cos are within 1 ulp):
/// - each frame vector entry carries `<= 4U` (a product of up to two rounded
///   sin/cos values plus one add), so `B^T B = I + E` with `|E| <= 8U` and
///   the quaternion frame of the reference is equally close (`<= 10U`);
/// - `rel = p - c` costs `U|rel|`; a dot product with a frame vector
///   `3U + 4U`; the scale `r_Q/r_P` and its use `2U`; adding the far centre
///   `U(|c| + |s rel|)`.
///
/// Summing both directions of a round trip gives at most about `21U` times
/// `|rel| + |c_P| + |c_Q| r_P / r_Q`; the intersection (dot, divide, fused
/// position, two dots, square sum) costs about the same on each side, and the
/// two sides (implementation and reference) add. `K = 64` is that worst case
/// (~32) doubled, so a correct implementation never trips it while any real
/// mistake (a wrong sign, a wrong frame column, an unsnapped point) is
/// orders of magnitude above it.
const K: f64 = 64.0;

#[derive(Debug, Clone, Copy)]
struct PortalParams {
    c: DVec3,
    theta: f64,
    phi: f64,
    rho: f64,
    r: f64,
}

impl PortalParams {
    fn portal(&self, link: usize) -> Portal {
        Portal::new(self.c, self.theta, self.phi, self.rho, self.r, link)
    }
    /// The reference frame: `Rz(theta) Ry(phi) Rz(rho)` from quaternions, a
    /// different computation from the closed form in `frame`.
    fn reference_basis(&self) -> DMat3 {
        DMat3::from_quat(
            DQuat::from_rotation_z(self.theta)
                * DQuat::from_rotation_y(self.phi)
                * DQuat::from_rotation_z(self.rho),
        )
    }
}

fn log_uniform(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
    (lo.ln()..hi.ln()).prop_map(f64::exp)
}

fn coord() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => -10.0..10.0f64,
        3 => -1e5..1e5f64,
        1 => prop_oneof![Just(1e5), Just(-1e5), Just(0.0)],
        1 => (-1.0..1.0f64).prop_map(|x| 1e5 + x),
    ]
}

fn angle() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -7.0..7.0f64,
        2 => prop_oneof![
            Just(0.0),
            Just(FRAC_PI_2),
            Just(-FRAC_PI_2),
            Just(PI),
            Just(-PI),
            Just(3.0 * FRAC_PI_2)
        ],
        // Beyond one turn: still a valid angle.
        1 => -1e3..1e3f64,
    ]
}

fn portal_params() -> impl Strategy<Value = PortalParams> {
    (
        (coord(), coord(), coord()),
        angle(),
        angle(),
        angle(),
        log_uniform(1e-3, 1e3),
    )
        .prop_map(|((x, y, z), theta, phi, rho, r)| PortalParams {
            c: DVec3::new(x, y, z),
            theta,
            phi,
            rho,
            r,
        })
}

/// How a test ray is made, relative to portal P's disc.
#[derive(Debug, Clone, Copy)]
struct RayParams {
    /// Aim point in P's local disc coordinates.
    target: (f64, f64),
    /// Cosine of the angle between `-d` and `n_P` (signed: negative rays come
    /// from behind); near 0 for grazing rays.
    elev: f64,
    azim: f64,
    /// Distance of the origin from the aim point, in units of `r_P`.
    dist: f64,
    /// 0: no limit; 1: limit just past the plane; 2: limit just before it.
    tmax_mode: u8,
}

fn ray_params() -> impl Strategy<Value = RayParams> {
    let target = prop_oneof![
        // Anywhere around the disc, inside and out.
        4 => (-1.5..1.5f64, -1.5..1.5f64),
        // Exactly at the rim (as exactly as f64 allows) and a hair either side.
        2 => (0.0..2.0 * PI, prop_oneof![Just(1.0), Just(1.0 - 1e-12), Just(1.0 + 1e-12)])
            .prop_map(|(a, k)| (k * a.cos(), k * a.sin())),
        1 => prop_oneof![Just((1.0, 0.0)), Just((0.0, 1.0)), Just((-1.0, 0.0)), Just((0.0, 0.0))],
    ];
    let elev = prop_oneof![
        4 => -0.3..1.0f64,
        // Grazing, from either side, down to below f64 resolution.
        2 => (-17.0..-1.0f64, any::<bool>())
            .prop_map(|(e, s)| if s { 10f64.powf(e) } else { -(10f64.powf(e)) }),
        1 => Just(0.0),
    ];
    (target, elev, 0.0..2.0 * PI, log_uniform(1e-3, 1e3), 0u8..3).prop_map(
        |(target, elev, azim, dist, tmax_mode)| RayParams {
            target,
            elev,
            azim,
            dist,
            tmax_mode,
        },
    )
}

fn finite(v: DVec3) -> bool {
    v.is_finite()
}

fn check(cond: bool, msg: impl FnOnce() -> String) -> Result<(), TestCaseError> {
    if cond {
        Ok(())
    } else {
        Err(TestCaseError::fail(msg()))
    }
}

fn runner(cases: u32) -> TestRunner {
    TestRunner::new(Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    })
}

#[test]
fn transform_round_trip_is_identity_within_rounding() {
    let cases = Cell::new(0u64);
    let points = Cell::new(0u64);
    let worst = Cell::new(0.0f64);
    let strategy = (
        portal_params(),
        portal_params(),
        prop::collection::vec(
            (
                log_uniform(1e-3, 1e3),
                -1.0..1.0f64,
                0.0..2.0 * PI,
                (coord(), coord(), coord()),
                any::<bool>(),
            ),
            16,
        ),
    );
    let mut r = runner(4000);
    r.run(&strategy, |(pp, qp, pts)| {
        cases.set(cases.get() + 1);
        let p = pp.portal(1);
        let q = qp.portal(0);
        // Frames: orthonormal, right-handed, within the derived bound.
        for port in [&p, &q] {
            // B = [b t n], from the fields the transforms use.
            let m = DMat3::from_cols(port.b, port.t, port.n);
            check(
                ((m.transpose() * m) - DMat3::IDENTITY).abs_diff_eq(DMat3::ZERO, K * U),
                || format!("frame not orthonormal: {m:?}"),
            )?;
            check((m.determinant() - 1.0).abs() <= K * U, || {
                format!("frame not right-handed: det {}", m.determinant())
            })?;
        }
        let s = q.radius / p.radius;
        for (k, cz, az, far, use_far) in pts {
            points.set(points.get() + 1);
            // Near P (k radii away, any direction) or anywhere in the world.
            let x = if use_far {
                DVec3::new(far.0, far.1, far.2)
            } else {
                let sz = (1.0 - cz * cz).sqrt();
                p.center + DVec3::new(sz * az.cos(), sz * az.sin(), cz) * (k * p.radius)
            };
            let y = p.map_point(&q, x);
            let back = q.map_point(&p, y);
            check(finite(y) && finite(back), || {
                format!("non-finite: {x} -> {y} -> {back}")
            })?;
            let rel = (x - p.center).length();
            let scale = rel + p.center.length() + q.center.length() / s + x.length();
            let err = (back - x).length();
            worst.set(worst.get().max(err / (U * scale)));
            check(err <= K * U * scale, || {
                format!(
                    "round trip {x} -> {y} -> {back}: error {err:e} > {:e}",
                    K * U * scale
                )
            })?;
            // Distances scale by r_Q / r_P.
            let ry = (y - q.center).length();
            check(
                (ry - s * rel).abs() <= K * U * (s * scale + q.center.length()),
                || {
                    format!(
                        "distance from centre {rel} maps to {ry}, expected {}",
                        s * rel
                    )
                },
            )?;
            // Directions: a rotation, and its inverse.
            let d = (x - p.center).normalize_or(DVec3::Z);
            let rd = p.map_dir(&q, d);
            let dd = q.map_dir(&p, rd);
            check(finite(rd) && (rd.length() - 1.0).abs() <= K * U, || {
                format!("map_dir not a rotation: {d} -> {rd}")
            })?;
            check((dd - d).length() <= K * U, || {
                format!("dir round trip {d} -> {rd} -> {dd}")
            })?;
            // Entering P's front means leaving Q's front.
            check((rd.dot(q.n) + d.dot(p.n)).abs() <= K * U, || {
                format!("R d . n_Q = {} but d . n_P = {}", rd.dot(q.n), d.dot(p.n))
            })?;
        }
        // The baseline lands on the baseline, the centre on the centre.
        check((p.map_dir(&q, p.b) - q.b).length() <= K * U, || {
            "baseline".into()
        })?;
        let cc = p.map_point(&q, p.center);
        check(
            (cc - q.center).length() <= K * U * q.center.length().max(q.radius),
            || format!("centre maps to {cc}, not {}", q.center),
        )?;
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{e}"));
    eprintln!(
        "props_portal round trip: {} portal pairs, {} points, worst error {:.2} U*scale (bound {K})",
        cases.get(),
        points.get(),
        worst.get()
    );
}

/// What the reference says about a ray and a portal.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Reference {
    Hit {
        u: f64,
        v: f64,
        tol: f64,
    },
    Miss,
    /// Within rounding of the decision boundary: either answer is right.
    Band,
}

/// Independent f64 reference: transform the ray into the portal's local
/// frame (quaternion frame), intersect the plane `w = 0` there.
///
/// Error propagation (local units, radius 1): `w = o . n` and `d . n` carry
/// `e_w = K U |o - c| / r` and `e_dn = K U` (see [`K`]); `t = -w / (d . n)`
/// then has relative error `e_w / |w| + e_dn / |d . n|`, and the hit point
/// `o + t d` absolute error `K U |o - c| / r` plus `t` times that relative
/// error. Within those bounds of a decision boundary (grazing, origin on the
/// plane, the rim, `t_max`) either answer is right.
fn reference(pp: &PortalParams, ray: &Ray, t_max: f64) -> Reference {
    let m = pp.reference_basis().transpose();
    let rel = ray.o - pp.c;
    let o = m * rel / pp.r;
    let d = m * ray.d;
    let rel_l = rel.length() / pp.r;
    let e_dn = K * U;
    let e_w = K * U * rel_l;
    if d.z > e_dn {
        return Reference::Miss; // clearly the back face
    }
    if d.z.abs() <= e_dn || o.z.abs() <= e_w {
        // Grazing, or the origin is on the plane within rounding.
        return Reference::Band;
    }
    let t = -o.z / d.z; // in units of r
    if t <= 0.0 {
        return Reference::Miss;
    }
    let rel_t = e_w / o.z.abs() + e_dn / d.z.abs() + K * U;
    let t_world = t * pp.r;
    if (t_world - t_max).abs() <= t_world * rel_t {
        return Reference::Band;
    }
    if t_world >= t_max {
        return Reference::Miss;
    }
    let u = o.x + t * d.x;
    let v = o.y + t * d.y;
    let rr = (u * u + v * v).sqrt();
    let e_uv = K * U * (rel_l + 1.0) + t * rel_t;
    if (rr - 1.0).abs() <= e_uv {
        return Reference::Band;
    }
    if rr < 1.0 {
        Reference::Hit { u, v, tol: e_uv }
    } else {
        Reference::Miss
    }
}

fn make_ray(p: &Portal, rp: &RayParams) -> Ray {
    let target = p.point(rp.target.0, rp.target.1);
    let elev = rp.elev.clamp(-1.0, 1.0);
    let side = (1.0 - elev * elev).max(0.0).sqrt();
    let out = p.n * elev + (p.b * rp.azim.cos() + p.t * rp.azim.sin()) * side;
    let o = target + out * (rp.dist * p.radius);
    let d = (target - o).normalize_or(-p.n);
    Ray::new(o, d)
}

#[test]
fn hit_decision_matches_reference_and_exit_rays_leave_the_front() {
    let cases = Cell::new(0u64);
    let rays = Cell::new(0u64);
    let (hits, misses, band) = (Cell::new(0u64), Cell::new(0u64), Cell::new(0u64));
    let band_hit = Cell::new(0u64);
    let exits = Cell::new(0u64);
    let strategy = (
        portal_params(),
        portal_params(),
        prop::collection::vec(ray_params(), 32),
    );
    let mut r = runner(3000);
    r.run(&strategy, |(pp, qp, rps)| {
        cases.set(cases.get() + 1);
        let p = pp.portal(1);
        let q = qp.portal(0);
        for rp in rps {
            rays.set(rays.get() + 1);
            let ray = make_ray(&p, &rp);
            check(finite(ray.o) && finite(ray.d), || format!("bad test ray {ray:?}"))?;
            // The distance to the plane along the ray, for the t_max modes.
            let t_plane = (p.center - ray.o).dot(p.n) / ray.d.dot(p.n);
            let t_max = match rp.tmax_mode {
                1 if t_plane.is_finite() && t_plane > 0.0 => t_plane * 1.001,
                2 if t_plane.is_finite() && t_plane > 0.0 => t_plane * 0.999,
                _ => f64::INFINITY,
            };
            let got = p.intersect(&ray, t_max);
            let want = reference(&pp, &ray, t_max);
            match (want, got) {
                (Reference::Band, g) => {
                    band.set(band.get() + 1);
                    if g.is_some() {
                        band_hit.set(band_hit.get() + 1);
                    }
                }
                (Reference::Miss, None) => misses.set(misses.get() + 1),
                (Reference::Hit { u, v, tol }, Some(h)) => {
                    hits.set(hits.get() + 1);
                    check((h.u - u).abs() <= tol && (h.v - v).abs() <= tol, || {
                        format!("hit at ({}, {}), reference ({u}, {v}) +- {tol:e}; {ray:?}", h.u, h.v)
                    })?;
                }
                (w, g) => {
                    return Err(TestCaseError::fail(format!(
                        "decision differs: reference {w:?}, intersect {g:?}; portal {pp:?}, ray {rp:?} -> {ray:?}, t_max {t_max}"
                    )));
                }
            }
            if let Some(h) = got {
                exits.set(exits.get() + 1);
                check_exit(&p, &q, &ray, &h)?;
            }
        }
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{e}"));
    let n = rays.get();
    eprintln!(
        "props_portal hit/miss: {} portal pairs, {n} rays: {} hits, {} misses agree with the reference; {} in the rim/grazing band ({} of them hit); {} exit rays checked",
        cases.get(),
        hits.get(),
        misses.get(),
        band.get(),
        band_hit.get(),
        exits.get()
    );
    // The band is a margin, not a way out: most decisions must be checked,
    // and both answers must occur.
    assert!(
        band.get() * 4 < n,
        "band swallowed {} of {n} rays",
        band.get()
    );
    assert!(hits.get() * 10 > n && misses.get() * 10 > n);
}

fn check_exit(p: &Portal, q: &Portal, ray: &Ray, h: &PortalHit) -> Result<(), TestCaseError> {
    check(
        h.t.is_finite() && h.u.is_finite() && h.v.is_finite(),
        || format!("non-finite hit {h:?}"),
    )?;
    check(h.u * h.u + h.v * h.v <= 1.0, || {
        format!("hit outside the disc {h:?}")
    })?;
    let out = p.teleport(q, ray, h);
    check(finite(out.o) && finite(out.d), || {
        format!("non-finite exit {out:?}")
    })?;
    check((out.d.length() - 1.0).abs() <= K * U, || {
        format!("exit dir not unit {out:?}")
    })?;
    // Every exit, grazing ones included, leaves Q's front (teleport keeps
    // the normal component at least 1e-12).
    check(out.d.dot(q.n) > 0.0, || {
        format!(
            "exit ray does not leave Q's front: d . n_Q = {:e} (entry d . n_P = {:e}); P {p:?} Q {q:?} ray {ray:?} hit {h:?}",
            out.d.dot(q.n),
            ray.d.dot(p.n)
        )
    })?;
    check(q.in_front(out.o), || {
        format!(
            "exit origin behind Q: {:e}; Q {q:?} exit {out:?}",
            (out.o - q.center).dot(q.n)
        )
    })?;
    check(q.intersect(&out, f64::INFINITY).is_none(), || {
        format!("exit ray hits Q again: Q {q:?} exit {out:?}")
    })?;
    // The exit point is offset by `offset_origin`: per coordinate up to
    // 2^14 ulps (ulp <= 2^-52 |x|) times the normal's component, or 2^-36
    // near the origin. That vector is not parallel to n_Q (ulps differ per
    // coordinate), so it bounds the difference in every direction.
    let max_offset =
        16384.0 * f64::EPSILON * out.o.abs().max_element() * 3.0f64.sqrt() + 2f64.powi(-36);
    // The exit point is on Q's disc, up to rounding and that offset.
    let e = out.o - q.center;
    let in_plane = (e - q.n * e.dot(q.n)).length();
    let disc_tol = q.radius * K * U + K * U * q.center.length() + max_offset;
    check(in_plane <= q.radius + disc_tol, || {
        format!(
            "exit point off Q's disc: {in_plane} > r_Q {} + {disc_tol:e}",
            q.radius
        )
    })?;
    // ... and the same point as the mapped world hit point, within the error
    // of mapping an unsnapped point (the snap moves it by rounding only).
    let mapped = p.map_point(q, ray.at(h.t));
    let s = q.radius / p.radius;
    let tol = K
        * U
        * (s * ((ray.o - p.center).length() + h.t) * (1.0 + 1.0 / ray.d.dot(p.n).abs())
            + s * (ray.o.length() + p.center.length())
            + q.center.length()
            + q.radius);
    // Beyond the offset the points must agree to rounding.
    let diff = mapped - out.o;
    check(diff.length() <= tol + max_offset, || {
        format!(
            "exit point {} but mapped hit point {mapped} (tol {tol:e} + offset {max_offset:e})",
            out.o
        )
    })?;
    Ok(())
}

/// The closed-form frame equals the quaternion reference for any angles.
#[test]
fn closed_form_frame_matches_quaternion_reference() {
    let count = Cell::new(0u64);
    let mut r = runner(20000);
    r.run(&(angle(), angle(), angle()), |(theta, phi, rho)| {
        count.set(count.get() + 1);
        let (b, t, n) = frame(theta, phi, rho);
        let pp = PortalParams {
            c: DVec3::ZERO,
            theta,
            phi,
            rho,
            r: 1.0,
        };
        let m = pp.reference_basis();
        // Angles up to 1e3: sin/cos of a large argument are still within an
        // ulp of the true value; the quaternion halves the angle and loses
        // |angle| * U in doing so, so the tolerance grows with the angle.
        let tol = K * U * (1.0 + theta.abs() + phi.abs() + rho.abs());
        check(
            (m.x_axis - b).length() <= tol
                && (m.y_axis - t).length() <= tol
                && (m.z_axis - n).length() <= tol,
            || format!("frame({theta}, {phi}, {rho}) = {b} {t} {n}, reference {m:?}"),
        )?;
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{e}"));
    eprintln!("props_portal frame: {} angle triples", count.get());
}

/// Minimal repro (shrunk by proptest): a ray lying in the plane of P up to
/// rounding (`d . n_P = -4.8e-17`) counts as a front hit; `teleport` then maps
/// its direction to `d . n_Q = -2.8e-17 < 0`, so the exit ray does not leave
/// Q's front (DESIGN.md 1: `R d . n_Q = -(d . n_P) > 0`). `map_dir` recomputes
/// the normal component from dot products whose rounding (~1e-16) exceeds it.
#[test]
fn grazing_exit_ray_leaves_front() {
    let p = Portal::new(
        DVec3::new(0.0, -3.755350512592664, 0.0),
        -FRAC_PI_2,
        3.0 * FRAC_PI_2,
        -4.6684497945761985,
        0.010169316336368644,
        1,
    );
    let q = Portal::new(
        DVec3::ZERO,
        -2.3454081827715303,
        -4.430277048336438,
        2.683418851369781,
        1.0,
        0,
    );
    let ray = Ray::new(
        DVec3::new(-1.0996644537998284, -3.755350512592664, 0.08141614894000623),
        DVec3::new(0.9972906344442122, 0.0, -0.07356215365159627),
    );
    let h = p
        .intersect(&ray, f64::INFINITY)
        .expect("counts as a front hit");
    assert!(ray.d.dot(p.n) < 0.0);
    let out = p.teleport(&q, &ray, &h);
    assert!(
        out.d.dot(q.n) > 0.0,
        "entry d.n_P = {:e}, exit d.n_Q = {:e}",
        ray.d.dot(p.n),
        out.d.dot(q.n)
    );
}
