//! Render settings: the options that decide an image.
//!
//! [`SettingsOverrides`] is what a user says (command line or HTTP); every
//! field is optional. [`RenderSettings`] is the resolved, validated set the
//! renderer uses: options override the scene file's defaults, which override
//! the built-in ones.

use serde::{Deserialize, Serialize};

use crate::scene::model::SceneDefaults;

/// Which transport algorithm traces each sample.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum IntegratorKind {
    /// The paper's renderer (Cook et al. 1984): direct light at diffuse
    /// surfaces, mirror and glossy recursion, no diffuse interreflection.
    Whitted,
    /// Unbiased path tracer with next-event estimation and MIS.
    Path,
    /// BSDF sampling only: no light sampling at all. Slow, unbiased and
    /// independent of every light estimator, so it serves as ground truth.
    Reference,
}

/// How light from emitters reaches a shading point through portals
/// (DESIGN.md section 2).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum PortalLight {
    None,
    Naive,
    Center,
    Stochastic,
    Image,
    Mis,
}

impl PortalLight {
    pub const ALL: [PortalLight; 6] = [
        PortalLight::None,
        PortalLight::Naive,
        PortalLight::Center,
        PortalLight::Stochastic,
        PortalLight::Image,
        PortalLight::Mis,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PortalLight::None => "none",
            PortalLight::Naive => "naive",
            PortalLight::Center => "center",
            PortalLight::Stochastic => "stochastic",
            PortalLight::Image => "image",
            PortalLight::Mis => "mis",
        }
    }

    /// Whether `portal_samples` changes what this method computes: the ones
    /// that draw points on the portals' discs (`mis` for its disc
    /// technique). The others ignore it.
    pub fn draws_disc_points(self) -> bool {
        matches!(
            self,
            PortalLight::Naive | PortalLight::Stochastic | PortalLight::Mis
        )
    }
}

impl IntegratorKind {
    pub fn name(self) -> &'static str {
        match self {
            IntegratorKind::Whitted => "whitted",
            IntegratorKind::Path => "path",
            IntegratorKind::Reference => "reference",
        }
    }
}

/// Most pixels on either side of an image, for every way a size arrives
/// (a scene's `resolution`, job settings, `--width`/`--height`).
pub const MAX_IMAGE_SIDE: u32 = 16_384;

/// Upper bounds on what one job may ask for. The defaults keep a single
/// request from exhausting a machine; servers may configure their own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Limits {
    pub max_pixels: u64,
    /// Most pixels on either side; [`MAX_IMAGE_SIDE`] but for a worker,
    /// which leaves frame sizes to its coordinator.
    pub max_image_side: u32,
    pub max_spp: u32,
    pub max_depth: u32,
    pub max_portal_depth: u32,
    pub max_portal_samples: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_pixels: 8192 * 8192,
            max_image_side: MAX_IMAGE_SIDE,
            // sobol_burley supports 2^16 samples per pixel.
            max_spp: 1 << 16,
            max_depth: 64,
            max_portal_depth: 32,
            max_portal_samples: 1024,
        }
    }
}

/// The options a user may set; `None` means "scene default, else built-in".
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SettingsOverrides {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 16384)]
    pub width: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 16384)]
    pub height: Option<u32>,
    /// At most the server's `--max-spp` (65536 by default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub spp: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 4096)]
    pub tile: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub samples_per_pass: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub integrator: Option<IntegratorKind>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub portal_light: Option<PortalLight>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 1024)]
    pub portal_samples: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(maximum = 64)]
    pub max_depth: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(maximum = 32)]
    pub max_portal_depth: Option<u32>,
}

/// Fully resolved settings. `tile` and `samples_per_pass` decide only how
/// work is split; they never change a byte of the image (DESIGN.md section 3).
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
pub struct RenderSettings {
    pub width: u32,
    pub height: u32,
    /// Samples per pixel.
    pub spp: u32,
    pub seed: u64,
    /// Tile edge in pixels.
    pub tile: u32,
    /// Samples per work unit; the first pass gives an early full preview.
    pub samples_per_pass: u32,
    pub integrator: IntegratorKind,
    pub portal_light: PortalLight,
    /// Points sampled per portal per shading point (stochastic, naive, mis).
    pub portal_samples: u32,
    /// Surface bounces along a path.
    pub max_depth: u32,
    /// Portal traversals along a path, counted separately from bounces.
    pub max_portal_depth: u32,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("setting `{name}`: {reason}")]
pub struct SettingsError {
    pub name: &'static str,
    pub reason: String,
}

impl RenderSettings {
    pub const DEFAULT_WIDTH: u32 = 320;
    pub const DEFAULT_HEIGHT: u32 = 240;
    pub const DEFAULT_SPP: u32 = 16;
    pub const DEFAULT_TILE: u32 = 32;
}

impl SettingsOverrides {
    /// Resolves the overrides against the scene's defaults and validates the
    /// result against `limits`.
    pub fn resolve(
        &self,
        scene: &SceneDefaults,
        limits: &Limits,
    ) -> Result<RenderSettings, SettingsError> {
        let s = RenderSettings {
            width: self
                .width
                .or(scene.width)
                .unwrap_or(RenderSettings::DEFAULT_WIDTH),
            height: self
                .height
                .or(scene.height)
                .unwrap_or(RenderSettings::DEFAULT_HEIGHT),
            spp: self
                .spp
                .or(scene.samples)
                .unwrap_or(RenderSettings::DEFAULT_SPP),
            seed: self.seed.unwrap_or(0),
            tile: self.tile.unwrap_or(RenderSettings::DEFAULT_TILE),
            samples_per_pass: 0,
            integrator: self.integrator.unwrap_or(IntegratorKind::Path),
            portal_light: self.portal_light.unwrap_or(PortalLight::Mis),
            portal_samples: self.portal_samples.unwrap_or(1),
            max_depth: self.max_depth.unwrap_or(8),
            max_portal_depth: self.max_portal_depth.unwrap_or(8),
        };
        let s = RenderSettings {
            samples_per_pass: self
                .samples_per_pass
                .unwrap_or_else(|| default_samples_per_pass(s.width, s.height, s.spp, s.tile)),
            ..s
        };
        s.validate(limits)?;
        Ok(s)
    }
}

/// Pixel samples (tile pixels x samples per pass) a default work unit holds
/// at least: about 20 ms of one core on `scenes/spheres.obj`. A unit's
/// fixed cost (lease and result round trips, a durable row, a merge, a
/// wakeup) is then a few per cent of it; at 8 192 (a 32x32 tile x 8
/// samples, 2-3 ms) it was a third.
pub const MIN_UNIT_PIXEL_SAMPLES: u64 = 65_536;

/// The default pass length: the fewest samples that fill a unit of a full
/// tile to [`MIN_UNIT_PIXEL_SAMPLES`], never fewer than the old eighth of
/// `spp` (at most 64), never more than `spp`. With the default 32-pixel tile
/// that is 64 samples a pass: a job of up to 64 spp is one pass (its preview
/// fills in tile by tile, each tile tens of milliseconds of one core), and a
/// big one still shows a whole frame every 64 samples, first after
/// 64/spp of its time. Only how work is split depends on it, never the
/// image (DESIGN.md section 3).
pub fn default_samples_per_pass(width: u32, height: u32, spp: u32, tile: u32) -> u32 {
    let tile = u64::from(tile.max(1));
    // A frame smaller than a tile has smaller units.
    let pixels = tile.min(u64::from(width.max(1))) * tile.min(u64::from(height.max(1)));
    let fill = MIN_UNIT_PIXEL_SAMPLES.div_ceil(pixels);
    let eighth = u64::from((spp / 8).clamp(1, 64));
    fill.max(eighth).min(u64::from(spp.max(1))) as u32
}

impl RenderSettings {
    pub fn validate(&self, limits: &Limits) -> Result<(), SettingsError> {
        fn err(name: &'static str, reason: String) -> Result<(), SettingsError> {
            Err(SettingsError { name, reason })
        }
        if self.width == 0 || self.height == 0 {
            return err("width/height", "must be at least 1".into());
        }
        let side = limits.max_image_side;
        if self.width > side || self.height > side {
            return err(
                "width/height",
                format!(
                    "{}x{} is above the limit of {side} pixels a side",
                    self.width, self.height
                ),
            );
        }
        let pixels = u64::from(self.width) * u64::from(self.height);
        if pixels > limits.max_pixels {
            return err(
                "width/height",
                format!("{pixels} pixels exceeds the limit of {}", limits.max_pixels),
            );
        }
        if self.spp == 0 || self.spp > limits.max_spp {
            return err("spp", format!("must be in 1..={}", limits.max_spp));
        }
        if self.tile == 0 || self.tile > 4096 {
            return err("tile", "must be in 1..=4096".into());
        }
        if self.samples_per_pass == 0 {
            return err("samples_per_pass", "must be at least 1".into());
        }
        if self.portal_samples == 0 || self.portal_samples > limits.max_portal_samples {
            return err(
                "portal_samples",
                format!("must be in 1..={}", limits.max_portal_samples),
            );
        }
        if self.max_depth > limits.max_depth {
            return err("max_depth", format!("must be at most {}", limits.max_depth));
        }
        if self.max_portal_depth > limits.max_portal_depth {
            return err(
                "max_portal_depth",
                format!("must be at most {}", limits.max_portal_depth),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_units_hold_the_pixel_sample_budget_or_the_whole_pixel() {
        for (w, h, spp, tile) in [
            (512, 512, 64, 32),
            (512, 512, 1024, 32),
            (512, 512, 16, 32),
            (320, 240, 16, 8),
            (1920, 1080, 4096, 64),
            (10, 10, 100_000, 32),
            (4096, 4096, 65_536, 1),
            (1, 1, 1, 4096),
        ] {
            let p = default_samples_per_pass(w, h, spp, tile);
            assert!(p >= 1 && p <= spp, "{w}x{h} {spp} spp tile {tile}: {p}");
            let px = u64::from(tile.min(w)) * u64::from(tile.min(h));
            assert!(
                p == spp || px * u64::from(p) >= MIN_UNIT_PIXEL_SAMPLES,
                "{w}x{h} {spp} spp tile {tile}: {p} x {px} pixels"
            );
            // Never smaller units than the eighth-of-spp rule gave.
            assert!(p >= (spp / 8).clamp(1, 64), "{p}");
        }
        // The default tile: 64 samples a pass, so 1024 spp is 16 passes.
        assert_eq!(default_samples_per_pass(512, 512, 64, 32), 64);
        assert_eq!(default_samples_per_pass(512, 512, 1024, 32), 64);
        assert_eq!(default_samples_per_pass(512, 512, 16, 32), 16);
    }

    #[test]
    fn an_explicit_samples_per_pass_wins() {
        let o = SettingsOverrides {
            spp: Some(64),
            samples_per_pass: Some(8),
            ..Default::default()
        };
        let s = o
            .resolve(&SceneDefaults::default(), &Limits::default())
            .expect("valid settings");
        assert_eq!(s.samples_per_pass, 8);
        let d = SettingsOverrides {
            spp: Some(64),
            ..Default::default()
        }
        .resolve(&SceneDefaults::default(), &Limits::default())
        .expect("valid settings");
        assert_eq!(d.samples_per_pass, 64);
    }
}
