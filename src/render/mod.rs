//! Rendering: everything between a built scene and pixels.

pub mod film;
pub mod settings;
pub mod tile;

pub use film::{Film, Rect, TileBuffer};
pub use settings::{IntegratorKind, Limits, PortalLight, RenderSettings, SettingsOverrides};
pub use tile::render_tile;
