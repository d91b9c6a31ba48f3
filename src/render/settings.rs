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

/// Upper bounds on what one job may ask for. The defaults keep a single
/// request from exhausting a machine; servers may configure their own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Limits {
    pub max_pixels: u64,
    pub max_spp: u32,
    pub max_depth: u32,
    pub max_portal_depth: u32,
    pub max_portal_samples: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_pixels: 8192 * 8192,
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
    pub width: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spp: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tile: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples_per_pass: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub integrator: Option<IntegratorKind>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub portal_light: Option<PortalLight>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub portal_samples: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_depth: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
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
        let spp = s.spp;
        let s = RenderSettings {
            // Default: about eight passes, so the first one is a quick full
            // preview while units stay large enough that their per-unit cost
            // (a request, a database row, a merge) is small beside rendering.
            samples_per_pass: self.samples_per_pass.unwrap_or((spp / 8).clamp(1, 64)),
            ..s
        };
        s.validate(limits)?;
        Ok(s)
    }
}

impl RenderSettings {
    pub fn validate(&self, limits: &Limits) -> Result<(), SettingsError> {
        fn err(name: &'static str, reason: String) -> Result<(), SettingsError> {
            Err(SettingsError { name, reason })
        }
        if self.width == 0 || self.height == 0 {
            return err("width/height", "must be at least 1".into());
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
