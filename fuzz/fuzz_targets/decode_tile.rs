//! Fuzz target: `TileBuffer::decode`, which reads a worker's result body
//! (peer-controlled bytes) against the rectangle the coordinator leased.
//!
//! Contract: any body and any expected rectangle end in an error or in a
//! buffer that covers exactly that rectangle, whose non-finite samples lie
//! inside it, and that encodes back to the same bytes in the body's own
//! format (PFT1 fixed-width; PFT2 to PFT4 numbers in their shortest form,
//! so each value has one encoding), and that counts at least the non-finite
//! samples it lists; merging it into a film never panics. Panics,
//! aborts, timeouts and out-of-memory are findings.
//!
//! Input layout: byte 0 picks where the expected rectangle comes from (even:
//! the next 16 bytes, any values; odd: the body's own header, so the fuzzer
//! reaches the pixel loop); the rest is the body.
#![no_main]

use libfuzzer_sys::fuzz_target;
use portalfarm::render::film::{Film, Rect, TileBuffer, TileEncoding};

fn rect_at(b: &[u8]) -> Option<Rect> {
    let u = |i: usize| -> Option<u32> {
        let s = b.get(i..i + 4)?;
        Some(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    };
    Some(Rect::new(u(0)?, u(4)?, u(8)?, u(12)?))
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let (expected, body) = if mode % 2 == 0 {
        let Some(r) = rect_at(rest) else {
            return;
        };
        (r, &rest[16..])
    } else {
        match rest.get(4..).and_then(rect_at) {
            Some(r) => (r, rest),
            None => (Rect::new(0, 0, 2, 2), rest),
        }
    };
    let Ok(tile) = TileBuffer::decode(body, expected) else {
        return;
    };
    assert_eq!(tile.rect, expected);
    assert_eq!(tile.pixels.len(), expected.area());
    assert!(tile.non_finite.count >= tile.non_finite.first.len() as u64);
    for n in &tile.non_finite.first {
        assert!(
            n.x >= expected.x0 && n.x < expected.x1 && n.y >= expected.y0 && n.y < expected.y1,
            "non-finite sample {n:?} outside {expected}"
        );
    }
    let format = match &body[..4] {
        b"PFT1" => TileEncoding::Fixed,
        b"PFT2" => TileEncoding::Compact,
        b"PFT3" => TileEncoding::Counted,
        _ => TileEncoding::Clipped,
    };
    assert!(
        tile.encode_as(format) == body,
        "decode then encode changed the bytes"
    );
    // A film the size of the rectangle's far corner (bounded: the body held
    // every pixel), and one smaller, which clips.
    let (w, h) = (expected.x1.min(256), expected.y1.min(256));
    let mut film = Film::new(w, h);
    film.merge(&tile);
    let mut small = Film::new(w / 2, h / 2);
    small.merge(&tile);
});
