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
        if !(tan_half > 0.0 && tan_half.is_finite()) {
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
