//! Which renderer computes a sample: the identity two processes must share
//! for their samples to be the same bytes.
//!
//! DESIGN section 3 promises that a farm's image equals a local render with
//! the same settings. That holds only if every worker computes each sample
//! `(job seed, pixel, sample index)` with the same code and the same
//! floating-point library. [`renderer_id`] names both:
//!
//! - a digest of the sources that decide a sample's value, `Cargo.lock`
//!   and the dependency sections of `Cargo.toml`, made at build time (see
//!   `build.rs`);
//! - a probe of the math library: the bits of the transcendental functions
//!   the tracer calls (`sin`, `cos`, `tan`, `powf`, ...) at fixed arguments.
//!   Rust's `f64::sin` and friends call the platform's libm, so the same
//!   source built against another C library (another glibc, musl) can give
//!   other bits. A probe cannot prove two libraries equal everywhere; it
//!   does tell different implementations apart in practice.
//!
//! The coordinator refuses workers whose id differs from its own, and its
//! store drops the completed units of unfinished jobs when it restarts with
//! another id (they would be merged with samples of another renderer).

use std::sync::OnceLock;

/// Digest of the sample-deciding sources (build time).
const SAMPLE_SOURCES: &str = env!("PORTALFARM_SAMPLE_SOURCES");

/// `<crate version>+src.<16 hex>.libm.<8 hex>`, the same for every process
/// of one build on one C library.
pub fn renderer_id() -> &'static str {
    static ID: OnceLock<String> = OnceLock::new();
    ID.get_or_init(|| {
        format!(
            "{}+src.{SAMPLE_SOURCES}.libm.{:08x}",
            env!("CARGO_PKG_VERSION"),
            libm_probe()
        )
    })
}

/// A digest of libm results over arguments spread across the ranges the
/// tracer uses (angles in a few turns, cosines in [-1, 1], exponents of
/// glossy lobes and of the power heuristic). `black_box` keeps the compiler
/// from folding the calls at build time with its own math.
fn libm_probe() -> u32 {
    use std::hint::black_box;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut mix = |v: f64| {
        for b in v.to_bits().to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for i in 0..256u32 {
        // Irrational steps, so the arguments are not round numbers where
        // every library happens to be exact.
        let t = black_box(f64::from(i) * 0.618_033_988_749_894_9 + 1e-3);
        let angle = t * std::f64::consts::TAU / 16.0;
        let c = (t / 160.0).fract() * 2.0 - 1.0;
        mix(angle.sin());
        mix(angle.cos());
        let (s, co) = (angle * 3.7).sin_cos();
        mix(s);
        mix(co);
        mix((angle * 0.24).tan());
        mix(c.acos());
        mix(c.atan2(t.fract() - 0.5));
        mix((t.fract() + 1e-3).powf(1.0 / (1.0 + t)));
        mix((c.abs() + 1e-3).powf(t * 40.0 + 1.0));
        mix((c * 4.0).exp());
        mix((t + 1e-3).ln());
    }
    (h ^ (h >> 32)) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_id_is_stable_within_a_process_and_names_both_parts() {
        let id = renderer_id();
        assert_eq!(id, renderer_id());
        let (version, rest) = id.split_once('+').expect("version+digests");
        assert_eq!(version, env!("CARGO_PKG_VERSION"));
        let parts: Vec<&str> = rest.split('.').collect();
        assert_eq!(parts.len(), 4, "{id}");
        assert_eq!((parts[0], parts[2]), ("src", "libm"));
        assert_eq!(parts[1].len(), 16);
        assert_eq!(parts[3].len(), 8);
        assert!(
            parts[1]
                .chars()
                .chain(parts[3].chars())
                .all(|c| c.is_ascii_hexdigit())
        );
    }
}
