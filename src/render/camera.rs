//! The pinhole / thin-lens camera.
//!
//! Raster space: `x` in `[0, width)` to the right, `y` in `[0, height)`
//! downwards from the top row. The vertical field of view spans the image
//! height; the box filter is a uniform jitter over the pixel.

use glam::DVec3;

use crate::geometry::Ray;
use crate::geometry::shapes::concentric_disc;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub eye: DVec3,
    /// Unit view direction.
    pub forward: DVec3,
    /// Unit, image right.
    pub right: DVec3,
    /// Unit, image up (orthogonal to `forward`).
    pub up: DVec3,
    /// `tan(vfov / 2)`.
    pub tan_half: f64,
    /// Lens radius (half the aperture); 0 for a pinhole.
    pub lens_radius: f64,
    /// Distance to the plane in focus, along `forward`.
    pub focus_distance: f64,
}

impl Camera {
    /// `None` when the frame is degenerate (eye on target, up parallel to
    /// the view, non-finite numbers): validation reports those first.
    pub fn new(
        eye: DVec3,
        target: DVec3,
        up: DVec3,
        vfov_deg: f64,
        aperture: f64,
        focus_distance: Option<f64>,
    ) -> Option<Camera> {
        let forward = (target - eye).try_normalize()?;
        let right = forward.cross(up).try_normalize()?;
        let up = right.cross(forward);
        let tan_half = libm::tan(vfov_deg.to_radians() * 0.5);
        // tan(90 deg) in f64 is finite (1.6e16), so 180 is refused by name.
        if !(vfov_deg < 180.0 && tan_half > 0.0 && tan_half.is_finite()) {
            return None;
        }
        let focus_distance = focus_distance.unwrap_or_else(|| (target - eye).length());
        Some(Camera {
            eye,
            forward,
            right,
            up,
            tan_half,
            lens_radius: (aperture * 0.5).max(0.0),
            focus_distance,
        })
    }

    /// The primary ray through raster position `(px, py)` (pixel index plus
    /// jitter in `[0, 1)`), with lens sample `lens` in `[0, 1)^2`.
    #[inline]
    pub fn ray(&self, px: f64, py: f64, width: u32, height: u32, lens: [f64; 2]) -> Ray {
        let aspect = f64::from(width) / f64::from(height);
        let sx = (2.0 * px / f64::from(width) - 1.0) * self.tan_half * aspect;
        let sy = (1.0 - 2.0 * py / f64::from(height)) * self.tan_half;
        let dir = (self.forward + self.right * sx + self.up * sy).normalize();
        if self.lens_radius <= 0.0 {
            return Ray::new(self.eye, dir);
        }
        let focus = self.eye + dir * (self.focus_distance / dir.dot(self.forward));
        let (lx, ly) = concentric_disc(lens);
        let o = self.eye + (self.right * lx + self.up * ly) * self.lens_radius;
        Ray::new(o, (focus - o).normalize())
    }
}

#[cfg(test)]
mod tests {
    use super::Camera;
    use glam::DVec3;

    const W: u32 = 200;
    const H: u32 = 100;
    const VFOV: f64 = 50.0;
    const EYE: DVec3 = DVec3::new(1.0, 2.0, 3.0);
    const TARGET: DVec3 = DVec3::new(4.0, 0.0, -1.0);

    /// An oblique camera: looking down and to the side, up +y.
    fn oblique(aperture: f64, focus: Option<f64>) -> Camera {
        Camera::new(EYE, TARGET, DVec3::Y, VFOV, aperture, focus).expect("a camera")
    }

    /// The raster position a direction `d` from the eye lands on, worked
    /// out from the frame: right is `forward x up`, up is as close to the
    /// given up as is orthogonal to `forward`, `y` grows downwards, and the
    /// vertical field of view spans the height.
    fn raster_of(c: &Camera, d: DVec3) -> (f64, f64) {
        let forward = (TARGET - EYE).normalize();
        let right = forward.cross(DVec3::Y).normalize();
        let up = right.cross(forward);
        assert!((c.forward - forward).length() < 1e-15 && (c.right - right).length() < 1e-15);
        assert!(up.y > 0.0 && (c.up - up).length() < 1e-15);
        let t = libm::tan(VFOV.to_radians() / 2.0);
        let aspect = f64::from(W) / f64::from(H);
        let (sx, sy) = (d.dot(right) / d.dot(forward), d.dot(up) / d.dot(forward));
        (
            (sx / (t * aspect) + 1.0) * f64::from(W) / 2.0,
            (1.0 - sy / t) * f64::from(H) / 2.0,
        )
    }

    /// A pinhole's ray leaves the eye, unit length, and points at the
    /// raster position it was asked for: the centre along the view, the
    /// top edge's middle half the field of view up, the right edge's
    /// middle at `aspect` times that tangent to the right.
    #[test]
    fn a_pinhole_ray_points_at_its_raster_position() {
        let c = oblique(0.0, None);
        for (px, py) in [
            (100.0, 50.0),
            (100.0, 0.0),
            (200.0, 50.0),
            (0.0, 100.0),
            (37.25, 81.5),
        ] {
            let ray = c.ray(px, py, W, H, [0.3, 0.8]);
            assert_eq!(ray.o, c.eye);
            assert!((ray.d.length() - 1.0).abs() < 1e-15);
            let (x, y) = raster_of(&c, ray.d);
            assert!(
                (x - px).abs() < 1e-9 && (y - py).abs() < 1e-9,
                "({px}, {py}) -> ({x}, {y})"
            );
        }
        let centre = c.ray(100.0, 50.0, W, H, [0.5; 2]).d;
        assert!((centre - c.forward).length() < 1e-15);
        let top = c.ray(100.0, 0.0, W, H, [0.5; 2]).d;
        let half = libm::acos(top.dot(c.forward)).to_degrees();
        assert!(
            (half - VFOV / 2.0).abs() < 1e-9 && top.dot(c.up) > 0.0,
            "{half}"
        );
        let side = c.ray(200.0, 50.0, W, H, [0.5; 2]).d;
        let t = libm::tan(VFOV.to_radians() / 2.0);
        assert!((side.dot(c.right) / side.dot(c.forward) - 2.0 * t).abs() < 1e-12);
    }

    /// A thin lens's rays start on the lens (a disc of half the aperture
    /// around the eye, across the view) and all meet the pinhole's ray on
    /// the plane in focus, so that plane is sharp; the default focus is
    /// the target's distance.
    #[test]
    fn thin_lens_rays_meet_on_the_plane_in_focus() {
        let focus = 4.5;
        let c = oblique(0.5, Some(focus));
        assert_eq!((c.lens_radius, c.focus_distance), (0.25, focus));
        let mut widest: f64 = 0.0;
        for (px, py) in [(100.0, 50.0), (3.5, 97.0), (180.0, 12.0)] {
            let pin = oblique(0.0, Some(focus)).ray(px, py, W, H, [0.5; 2]);
            let sharp = pin.at(focus / pin.d.dot(c.forward));
            for i in 0..5 {
                for j in 0..5 {
                    let lens = [f64::from(i) / 4.0 * 0.999, f64::from(j) / 4.0 * 0.999];
                    let ray = c.ray(px, py, W, H, lens);
                    let off = ray.o - c.eye;
                    assert!(off.dot(c.forward).abs() < 1e-15 && off.length() <= 0.25 + 1e-15);
                    widest = widest.max(off.length());
                    let t = (focus - off.dot(c.forward)) / ray.d.dot(c.forward);
                    let miss = (ray.at(t) - sharp).length();
                    assert!(miss < 1e-12, "({px}, {py}) lens {lens:?}: {miss}");
                }
            }
        }
        assert!(widest > 0.24, "the lens is used to its rim: {widest}");
        let default_focus = oblique(0.5, None).focus_distance;
        assert!((default_focus - (TARGET - EYE).length()).abs() < 1e-15);
        assert_eq!(oblique(-1.0, None).lens_radius, 0.0);
    }

    /// Frames with no orientation or no field of view give no camera.
    #[test]
    fn a_degenerate_frame_gives_no_camera() {
        let (eye, t, up) = (DVec3::ZERO, DVec3::new(0.0, 0.0, -1.0), DVec3::Y);
        assert!(Camera::new(eye, t, up, 40.0, 0.0, None).is_some());
        assert!(
            Camera::new(eye, eye, up, 40.0, 0.0, None).is_none(),
            "eye on target"
        );
        assert!(
            Camera::new(eye, t, -t, 40.0, 0.0, None).is_none(),
            "up along the view"
        );
        for fov in [0.0, -10.0, 180.0, 200.0, f64::NAN, f64::INFINITY] {
            assert!(
                Camera::new(eye, t, up, fov, 0.0, None).is_none(),
                "vfov {fov}"
            );
        }
        let nan = DVec3::new(f64::NAN, 0.0, 0.0);
        assert!(Camera::new(nan, t, up, 40.0, 0.0, None).is_none());
    }
}
