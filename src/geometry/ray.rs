//! Rays and where to start the next one.

use glam::DVec3;

/// A ray `o + t d`, `t > 0`. `d` is unit length wherever a distance is read
/// from `t` (all rays the renderer makes are).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    pub o: DVec3,
    pub d: DVec3,
}

impl Ray {
    #[inline]
    pub fn new(o: DVec3, d: DVec3) -> Ray {
        Ray { o, d }
    }
    #[inline]
    pub fn at(&self, t: f64) -> DVec3 {
        self.o + self.d * t
    }
}

// 2^14 ulps of f64 is ~3.6e-12 relative: far above the rounding error of
// the intersection routines here, far below any feature size of a scene.
const OFFSET_INT_SCALE: f64 = 16384.0;
/// The fixed step near the origin, where ulps vanish: 2^-36.
const OFFSET_FLOAT_SCALE: f64 = 1.0 / 68_719_476_736.0;
/// Below this magnitude a coordinate moves by the fixed step.
const OFFSET_ORIGIN: f64 = 1.0 / 32.0;

/// Moves `p` off its surface along `n` (the side the new ray leaves from) by
/// an amount that scales with `|p|`, after Wächter and Binder, "A Fast and
/// Robust Method for Avoiding Self-Intersection" (Ray Tracing Gems, ch. 6),
/// adapted to `f64`: the offset is a fixed number of ulps of each coordinate,
/// so it is as large as the coordinate's rounding error wherever the scene is,
/// and a small absolute epsilon near the origin where ulps vanish.
#[inline]
pub fn offset_origin(p: DVec3, n: DVec3) -> DVec3 {
    let of = |pc: f64, nc: f64| -> f64 {
        let ulps = (OFFSET_INT_SCALE * nc) as i64;
        let bits = pc.to_bits() as i64;
        let moved = if pc < 0.0 { bits - ulps } else { bits + ulps };
        let pi = f64::from_bits(moved as u64);
        if pc.abs() < OFFSET_ORIGIN {
            pc + OFFSET_FLOAT_SCALE * nc
        } else {
            pi
        }
    };
    DVec3::new(of(p.x, n.x), of(p.y, n.y), of(p.z, n.z))
}

/// How far [`offset_origin`] moves a coordinate of magnitude `x` (along a
/// unit normal's full component): its fixed step near the origin, else its
/// ulps. What a scene's smallest features must be well above.
pub fn offset_of(x: f64) -> f64 {
    if x < OFFSET_ORIGIN {
        OFFSET_FLOAT_SCALE
    } else {
        let up = f64::from_bits(x.to_bits().saturating_add(OFFSET_INT_SCALE as u64));
        up - x
    }
}

/// Spawns a ray from surface point `p` with geometric normal `n` in direction
/// `d`, offset to the side of `n` that `d` leaves on.
#[inline]
pub fn spawn(p: DVec3, n: DVec3, d: DVec3) -> Ray {
    let side = if d.dot(n) >= 0.0 { n } else { -n };
    Ray::new(offset_origin(p, side), d)
}

/// Spawns a ray from `p` towards `target`, returning it and the distance
/// to travel (slightly short of the target, so its own surface never counts).
#[inline]
pub fn spawn_to(p: DVec3, n: DVec3, target: DVec3) -> (Ray, f64) {
    let to = target - p;
    let dist = to.length();
    let d = to / dist;
    let r = spawn(p, n, d);
    let remaining = (target - r.o).length();
    (r, remaining * (1.0 - 1e-9))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_moves_to_the_normal_side_everywhere() {
        let n = DVec3::new(0.0, 1.0, 0.0);
        for base in [0.0, 1e-3, 1.0, 1e5, -1e5, 1e8] {
            let p = DVec3::new(base, base, -base);
            let q = offset_origin(p, n);
            assert!(q.y > p.y, "no upward offset at {base}");
            assert_eq!(q.x, p.x);
            let q = offset_origin(p, -n);
            assert!(q.y < p.y, "no downward offset at {base}");
        }
    }
}
