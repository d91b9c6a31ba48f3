//! The renderer and the scene formats, without a farm: the command line,
//! the parsers, the portal maths, the estimators and the hard cases. One
//! test binary for all of them; run one part with its module name, e.g.
//! `cargo test --test core hard_scenes:: -- --nocapture`.

mod stats_support;

mod cli;
mod hard_scenes;
mod props_parser;
mod props_portal;
mod scene_format;
mod tracer;
