//! Fingerprints the code that decides a sample's value, for
//! `render::version` (DESIGN section 3: a farm's image equals a local render
//! only if every worker computes every sample with the same code).
//!
//! The digest covers the Rust sources under `src/geometry`, `src/render`
//! and `src/scene` (what turns a scene, settings and sample index into
//! radiance), `Cargo.lock` (glam, sobol_burley and the other crates they
//! call) and the dependency sections of `Cargo.toml` (features, such as
//! glam's `fast-math`, are not in the lock file). Line endings are
//! normalised and other files (editor backups, notes) are left out, so one
//! tree gives one id on every checkout. It is deliberately coarse: a comment
//! edit changes it too, which costs a farm an upgrade of all its processes
//! at once; missing a real change would cost it silently wrong images.

use std::path::{Path, PathBuf};

const SAMPLE_SOURCES: [&str; 3] = ["src/geometry", "src/render", "src/scene"];

/// FNV-1a, 64 bits: a fingerprint, not a defence against forgery.
fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn rust_files_under(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            rust_files_under(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    Ok(())
}

/// The text with CR LF as LF: a Windows checkout is the same tree.
fn normalised(data: Vec<u8>) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len());
    for (i, &b) in data.iter().enumerate() {
        if !(b == b'\r' && data.get(i + 1) == Some(&b'\n')) {
            out.push(b);
        }
    }
    out
}

/// The sections of Cargo.toml that choose dependencies and their features
/// (`[dependencies]`, `[dependencies.x]`, `[target.'...'.dependencies]`,
/// `[patch.*]`, `[replace]`), line by line as written. Not the whole file:
/// the Docker build drops the bench and test targets from it.
fn dependency_sections(manifest: &str) -> String {
    let mut out = String::new();
    let mut keep = false;
    for line in manifest.lines() {
        let t = line.trim();
        if t.starts_with('[') {
            let name = t.trim_matches(|c| c == '[' || c == ']');
            keep = name == "dependencies"
                || name.starts_with("dependencies.")
                || (name.starts_with("target.") && name.contains(".dependencies"))
                || name.starts_with("patch")
                || name == "replace";
        }
        if keep {
            out.push_str(t);
            out.push('\n');
        }
    }
    out
}

fn main() -> std::io::Result<()> {
    let root = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_default());
    let mut files = Vec::new();
    for dir in SAMPLE_SOURCES {
        println!("cargo::rerun-if-changed={dir}");
        rust_files_under(&root.join(dir), &mut files)?;
    }
    // A packaged crate has no lock file; its dependencies then count by
    // Cargo.toml only (the build is not reproducible anyway).
    println!("cargo::rerun-if-changed=Cargo.lock");
    let lock = root.join("Cargo.lock");
    if lock.exists() {
        files.push(lock);
    }
    // Sorted by the path inside the repository: the same tree gives the same
    // digest wherever it is checked out.
    let mut named: Vec<(String, PathBuf)> = files
        .into_iter()
        .map(|p| {
            let rel = p.strip_prefix(&root).unwrap_or(&p).to_string_lossy();
            (rel.replace('\\', "/"), p)
        })
        .collect();
    named.sort();
    let mut h = 0xcbf2_9ce4_8422_2325;
    for (rel, path) in &named {
        let data = normalised(std::fs::read(path)?);
        h = fnv1a(h, rel.as_bytes());
        h = fnv1a(h, &(data.len() as u64).to_le_bytes());
        h = fnv1a(h, &data);
    }
    println!("cargo::rerun-if-changed=Cargo.toml");
    let manifest = std::fs::read(root.join("Cargo.toml"))?;
    let deps = dependency_sections(&String::from_utf8_lossy(&normalised(manifest)));
    h = fnv1a(h, b"Cargo.toml dependencies");
    h = fnv1a(h, deps.as_bytes());
    println!("cargo::rustc-env=PORTALFARM_SAMPLE_SOURCES={h:016x}");
    Ok(())
}
