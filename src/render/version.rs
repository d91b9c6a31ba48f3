//! Which renderer computes a sample: the identity two processes must share
//! for their samples to be the same bytes.
//!
//! DESIGN section 3 promises that a farm's image equals a local render with
//! the same settings. That holds only if every worker computes each sample
//! `(job seed, pixel, sample index)` with the same code. [`renderer_id`]
//! names a digest of the sources that decide a sample's value, `Cargo.lock`
//! and the dependency sections of `Cargo.toml`, made at build time (see
//! `build.rs`).
//!
//! The platform is not part of it, because nothing platform-dependent
//! decides a sample: the transcendental functions of the sample path come
//! from the pure-Rust `libm` crate (clippy's `disallowed_methods` keeps
//! `f64::sin` and friends out of `geometry`, `render` and `scene`), and the
//! rest is IEEE 754 arithmetic, which Rust never contracts into FMA. So
//! one source gives one id, and the same samples, on any CPU, C library or
//! OS. (The platform's libm would not: glibc picks FMA variants at run
//! time, so one binary rounds `sin` otherwise on a CPU without FMA.)
//!
//! The coordinator refuses workers whose id differs from its own, and its
//! store drops the completed units of unfinished jobs when it restarts with
//! another id (they would be merged with samples of another renderer).

/// `<crate version>+src.<16 hex>` (the digest, made by `build.rs`), the
/// same for every process built from one source tree.
pub fn renderer_id() -> &'static str {
    concat!(
        env!("CARGO_PKG_VERSION"),
        "+src.",
        env!("PORTALFARM_SAMPLE_SOURCES")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_id_names_the_version_and_the_source_digest() {
        let id = renderer_id();
        let (version, digest) = id.split_once("+src.").expect("version+src.digest");
        assert_eq!(version, env!("CARGO_PKG_VERSION"));
        assert_eq!(digest, env!("PORTALFARM_SAMPLE_SOURCES"));
        assert_eq!(digest.len(), 16, "{id}");
        assert!(digest.chars().all(|c| c.is_ascii_hexdigit()), "{id}");
    }
}
