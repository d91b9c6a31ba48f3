//! Whether a local render fits in memory, checked before it starts. The
//! largest frame's film alone is 4.3 GB (64 bytes a pixel); a render that
//! did not fit was OOM-killed, or aborted at an allocation, minutes in.
//!
//! What is free is the least of what Linux says is available
//! (`MemAvailable`), what the process's cgroup may still use (a container
//! sees the host's `MemAvailable`) and what its address-space limit
//! (`ulimit -v`) leaves. Where none of these can be read (not Linux) there
//! is no check.

use std::path::Path;

use crate::render::film::PixelSum;
use crate::render::output::ImageFormat;

/// Bytes a pixel of the output's encoding holds beside the film, at the
/// encoding's peak (`output::encode`): the RGBA floats (16 bytes) and what
/// each format builds from them. Measured: peak RSS of a 2048x2048 render
/// at 1 spp less a 16x16 one's and the film's.
fn encoding_bytes_per_pixel(format: ImageFormat) -> u64 {
    match format {
        ImageFormat::Png => 20,
        ImageFormat::Pfm => 28,
        ImageFormat::Exr => 32,
    }
}

/// Pixels of the tile buffers a render of a `width` x `height` frame in
/// `tile`-pixel tiles holds at once on `threads` threads: one tile each
/// (`render::tile::render_frame` merges a tile as it finishes), at most
/// the frame. 64 bytes a pixel, as the film: at `--tile 4096` two threads
/// held a second film's worth, which the check did not count.
pub fn tiles_in_flight(width: u32, height: u32, tile: u32, threads: usize) -> u64 {
    let tile = u64::from(tile.max(1));
    let (w, h) = (u64::from(width), u64::from(height));
    let tiles = w.div_ceil(tile).saturating_mul(h.div_ceil(tile));
    let at_once = tiles.min(threads as u64);
    at_once.saturating_mul(tile.min(w) * tile.min(h)).min(w * h)
}

/// About the most a render of `pixels` pixels with `in_flight` pixels of
/// tiles at once ([`tiles_in_flight`]), written as `format`, holds at
/// once: its film, and the tiles while it renders or the image's encoding
/// after.
pub fn render_peak(pixels: u64, in_flight: u64, format: ImageFormat) -> u64 {
    let film = std::mem::size_of::<PixelSum>() as u64;
    let tiles = in_flight.saturating_mul(film);
    let encoding = pixels.saturating_mul(encoding_bytes_per_pixel(format));
    pixels
        .saturating_mul(film)
        .saturating_add(tiles.max(encoding))
}

/// About the most a convergence study of `methods` methods at `pixels`
/// pixels holds at once (`converge`): a film being rendered, that render's
/// image, the reference's two halves and their mean, and per method its
/// last image (12 bytes a pixel each) and its two panels of the error map
/// (6 bytes), and the tiles in flight of a render (`in_flight` pixels,
/// [`tiles_in_flight`]). Every image it keeps until the end is linear f32
/// RGB.
pub fn converge_peak(pixels: u64, in_flight: u64, methods: u64) -> u64 {
    let film = std::mem::size_of::<PixelSum>() as u64;
    let kept = methods.saturating_mul(12 + 6).saturating_add(4 * 12);
    pixels
        .saturating_mul(film.saturating_add(kept))
        .saturating_add(in_flight.saturating_mul(film))
}

/// An error if `need` bytes are more than `free` (`None`: unknown, no
/// check), naming both and the ways out.
pub fn check(need: u64, free: Option<u64>, what: &str) -> Result<(), String> {
    match free {
        Some(free) if need > free => Err(format!(
            "{what} needs about {} of memory and {} is free (the least of \
             MemAvailable, the cgroup's limit and ulimit -v): render a smaller \
             frame or free memory, or pass --no-memory-check to try anyway",
            gb(need),
            gb(free)
        )),
        _ => Ok(()),
    }
}

fn gb(bytes: u64) -> String {
    format!("{:.1} GB", bytes as f64 / 1e9)
}

/// Bytes this process may still allocate, as far as Linux says.
pub fn free() -> Option<u64> {
    let read = |p: &str| std::fs::read_to_string(Path::new(p)).ok();
    let available = read("/proc/meminfo").and_then(|t| kib_field(&t, "MemAvailable:"));
    let cgroup = read("/proc/self/cgroup").and_then(|t| cgroup_room(&t, read));
    let address_space = read("/proc/self/limits")
        .zip(read("/proc/self/status"))
        .and_then(|(l, s)| address_space_room(&l, &s));
    [available, cgroup, address_space]
        .into_iter()
        .flatten()
        .min()
}

/// A `Key:   123 kB` line of `/proc/meminfo` or `/proc/self/status`, in
/// bytes.
fn kib_field(text: &str, key: &str) -> Option<u64> {
    let line = text.lines().find_map(|l| l.strip_prefix(key))?;
    let mut words = line.split_whitespace();
    let kib: u64 = words.next()?.parse().ok()?;
    (words.next() == Some("kB")).then_some(kib.saturating_mul(1024))
}

/// What the soft address-space limit (`/proc/self/limits`) leaves beyond
/// the process's mapped size (`VmSize` of `/proc/self/status`); `None`
/// when unlimited.
fn address_space_room(limits: &str, status: &str) -> Option<u64> {
    let soft = limits
        .lines()
        .find_map(|l| l.strip_prefix("Max address space"))?
        .split_whitespace()
        .next()?;
    let soft: u64 = soft.parse().ok()?;
    Some(soft.saturating_sub(kib_field(status, "VmSize:")?))
}

/// What the process's own cgroup may still use: its limit less its usage,
/// cgroup v2 (`0::/path`: `memory.max`, `memory.current`) or v1
/// (`N:memory:/path`); `None` without a limit or where the files are not
/// visible. `read` reads a file. The usage counts page cache, which the
/// kernel reclaims before the cgroup runs out: it is left out
/// (`memory.stat`'s `file`, v1 `total_cache`), so a container that read or
/// wrote big files is not refused a render that fits (a refusal of one
/// that fits is worse than no check).
fn cgroup_room(cgroups: &str, read: impl Fn(&str) -> Option<String>) -> Option<u64> {
    let number = |p: String| read(&p)?.trim().parse::<u64>().ok();
    cgroups
        .lines()
        .filter_map(|l| {
            let mut parts = l.splitn(3, ':');
            let (_, controllers, path) = (parts.next()?, parts.next()?, parts.next()?);
            let path = path.trim_end_matches('/');
            // "max" (v2) is no number: no limit.
            let (limit, usage, cache) = match controllers {
                "" => (
                    number(format!("/sys/fs/cgroup{path}/memory.max"))?,
                    number(format!("/sys/fs/cgroup{path}/memory.current"))?,
                    read(&format!("/sys/fs/cgroup{path}/memory.stat"))
                        .and_then(|s| stat_field(&s, "file")),
                ),
                c if c.split(',').any(|c| c == "memory") => (
                    number(format!("/sys/fs/cgroup/memory{path}/memory.limit_in_bytes"))?,
                    number(format!("/sys/fs/cgroup/memory{path}/memory.usage_in_bytes"))?,
                    read(&format!("/sys/fs/cgroup/memory{path}/memory.stat"))
                        .and_then(|s| stat_field(&s, "total_cache")),
                ),
                _ => return None,
            };
            let held = usage.saturating_sub(cache.unwrap_or(0));
            Some(limit.saturating_sub(held))
        })
        .min()
}

/// A `key N` line of a cgroup's `memory.stat`.
fn stat_field(text: &str, key: &str) -> Option<u64> {
    text.lines().find_map(|l| {
        let (k, v) = l.split_once(' ')?;
        if k == key {
            v.trim().parse().ok()
        } else {
            None
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_largest_frame_needs_its_film_and_encoding() {
        let pixels = 8192 * 8192;
        assert_eq!(std::mem::size_of::<PixelSum>(), 64);
        let small_tiles = tiles_in_flight(8192, 8192, 32, 64);
        assert_eq!(small_tiles, 64 * 32 * 32);
        assert_eq!(
            render_peak(pixels, small_tiles, ImageFormat::Exr),
            pixels * (64 + 32)
        );
        assert_eq!(render_peak(u64::MAX, 0, ImageFormat::Png), u64::MAX);
    }

    /// Large tiles hold a film's worth beside the film while they render:
    /// 8192x4096 in tiles of 4096 on two threads needs 4.3 GB, not the 2.8
    /// GB of its film and encoding.
    #[test]
    fn large_tiles_count_beside_the_film() {
        let (w, h) = (8192, 4096);
        let pixels = u64::from(w) * u64::from(h);
        let in_flight = tiles_in_flight(w, h, 4096, 2);
        assert_eq!(in_flight, 2 * 4096 * 4096);
        assert_eq!(
            render_peak(pixels, in_flight, ImageFormat::Png),
            pixels * 128
        );
        // Never more than the frame, however many threads or large tiles.
        assert_eq!(tiles_in_flight(w, h, 4096, 256), pixels);
        assert_eq!(tiles_in_flight(100, 50, 4096, 8), 5000);
        assert_eq!(tiles_in_flight(100, 50, 32, 1), 32 * 32);
        assert_eq!(tiles_in_flight(100, 50, 0, 1), 1);
    }

    #[test]
    fn a_convergence_study_keeps_an_image_per_method() {
        let pixels = 8192 * 8192;
        // 64 (film) + 48 (render, halves, mean) + 7 x 18: 15.7 GB.
        assert_eq!(converge_peak(pixels, 0, 7), pixels * 238);
        assert_eq!(converge_peak(pixels, 1024, 7), pixels * 238 + 1024 * 64);
        assert_eq!(converge_peak(pixels, 0, u64::MAX), u64::MAX);
    }

    #[test]
    fn more_than_is_free_is_refused_with_the_numbers() {
        let e =
            check(4_300_000_000, Some(3_000_000_000), "an 8192x8192 render").expect_err("too big");
        assert!(
            e.starts_with("an 8192x8192 render needs about 4.3 GB")
                && e.contains("3.0 GB is free")
                && e.contains("--no-memory-check"),
            "{e}"
        );
        assert!(check(3_000_000_000, Some(3_000_000_000), "x").is_ok());
        assert!(check(u64::MAX, None, "x").is_ok());
    }

    #[test]
    fn proc_files_are_read_in_bytes() {
        let meminfo = "MemTotal:       24000000 kB\nMemFree:  1 kB\nMemAvailable:    3000000 kB\n";
        assert_eq!(kib_field(meminfo, "MemAvailable:"), Some(3_072_000_000));
        assert_eq!(kib_field("MemAvailable: 12\n", "MemAvailable:"), None);
        assert_eq!(kib_field("MemAvailable: x kB\n", "MemAvailable:"), None);
        let status = "Name:\tportalfarm\nVmPeak:\t  9000 kB\nVmSize:\t    4000 kB\n";
        let limits = |soft: &str| {
            format!(
                "Limit                     Soft Limit           Hard Limit           Units     \n\
                 Max stack size            8388608              unlimited            bytes     \n\
                 Max address space         {soft:<20} unlimited            bytes     \n"
            )
        };
        assert_eq!(
            address_space_room(&limits("1000000000"), status),
            Some(1_000_000_000 - 4000 * 1024)
        );
        assert_eq!(address_space_room(&limits("unlimited"), status), None);
        assert_eq!(address_space_room(&limits("1000"), status), Some(0));
    }

    #[test]
    fn cgroup_limits_less_usage_v1_and_v2() {
        let files = |p: &str| {
            match p {
                "/sys/fs/cgroup/a/memory.max" => Some("2000\n"),
                "/sys/fs/cgroup/a/memory.current" => Some("500\n"),
                "/sys/fs/cgroup/memory.max" => Some("max\n"),
                "/sys/fs/cgroup/memory.current" => Some("7\n"),
                "/sys/fs/cgroup/memory/b/memory.limit_in_bytes" => Some("900"),
                "/sys/fs/cgroup/memory/b/memory.usage_in_bytes" => Some("100"),
                "/sys/fs/cgroup/c/memory.max" => Some("2000\n"),
                "/sys/fs/cgroup/c/memory.current" => Some("1500\n"),
                "/sys/fs/cgroup/c/memory.stat" => {
                    Some("anon 400\nfile 1000\nactive_file 700\ninactive_file 300\n")
                }
                "/sys/fs/cgroup/memory/d/memory.limit_in_bytes" => Some("900"),
                "/sys/fs/cgroup/memory/d/memory.usage_in_bytes" => Some("800"),
                "/sys/fs/cgroup/memory/d/memory.stat" => {
                    Some("cache 1\nrss 200\ntotal_cache 600\ntotal_inactive_file 100\n")
                }
                _ => None,
            }
            .map(String::from)
        };
        assert_eq!(cgroup_room("0::/a\n", files), Some(1500));
        assert_eq!(cgroup_room("0::/\n", files), None, "no limit");
        assert_eq!(cgroup_room("4:memory:/b\n0::/\n", files), Some(800));
        assert_eq!(cgroup_room("4:cpu,memory:/b/\n0::/a\n", files), Some(800));
        assert_eq!(cgroup_room("4:memory:/gone\n3:cpu:/b\n", files), None);
        assert_eq!(cgroup_room("garbage", files), None);
        // Page cache, active or not, is reclaimed before the limit bites.
        assert_eq!(cgroup_room("0::/c\n", files), Some(1500));
        assert_eq!(cgroup_room("4:memory:/d\n", files), Some(700));
    }
}
