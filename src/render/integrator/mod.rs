//! Integrators: one sample of light transport per call.
//!
//! - [`transport`]: the path loop shared by `whitted`, `path` and
//!   `reference` (they differ only in which techniques they use, see
//!   [`Techniques`]); it returns radiance and never writes pixels.
//! - [`portal_light`]: the five portal-lighting estimators of DESIGN.md
//!   section 2 and direct light sampling, which is the `image` estimator
//!   through the empty portal chain.
//! - [`mis`]: the weights that combine BSDF sampling, light sampling through
//!   portal chains and portal-disc sampling without counting a path twice.

pub mod mis;
pub mod portal_light;
pub mod transport;

use crate::render::settings::{IntegratorKind, PortalLight, RenderSettings};
use crate::scene::Scene;

pub use transport::radiance;

/// Longest portal chain a path may follow (the settings limit).
pub const MAX_CHAIN: usize = 32;

/// What an integrator does at each vertex: fixed per render.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Techniques {
    /// Sample lights directly (next-event estimation) at rough surfaces.
    pub light_sampling: bool,
    /// Continue paths from diffuse surfaces by BSDF sampling.
    pub diffuse_bounces: bool,
    /// Russian roulette after a few bounces.
    pub roulette: bool,
    pub portal_light: PortalLight,
}

impl Techniques {
    pub fn for_settings(s: &RenderSettings) -> Techniques {
        match s.integrator {
            IntegratorKind::Whitted => Techniques {
                light_sampling: true,
                diffuse_bounces: false,
                roulette: false,
                portal_light: s.portal_light,
            },
            IntegratorKind::Path => Techniques {
                light_sampling: true,
                diffuse_bounces: true,
                roulette: true,
                portal_light: s.portal_light,
            },
            // Ground truth: BSDF sampling only, sharing no code with light
            // sampling (it finds emitters only by hitting them).
            IntegratorKind::Reference => Techniques {
                light_sampling: false,
                diffuse_bounces: true,
                roulette: true,
                portal_light: PortalLight::None,
            },
        }
    }
}

/// Everything one sample needs to read, borrowed for a tile.
#[derive(Debug, Clone, Copy)]
pub struct Context<'a> {
    pub scene: &'a Scene,
    pub settings: &'a RenderSettings,
    pub tech: Techniques,
}

impl<'a> Context<'a> {
    pub fn new(scene: &'a Scene, settings: &'a RenderSettings) -> Context<'a> {
        Context {
            scene,
            settings,
            tech: Techniques::for_settings(settings),
        }
    }
}

/// Counters a sample adds to; owned by the tile loop, so no atomics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SampleStats {
    pub rays: u64,
}
