//! Image bytes of a (possibly partial) film in the formats `render` writes
//! and the farm serves, and films as stored bytes (the coordinator's store).
//! Pixels with no sample yet are transparent (alpha 0) in PNG and EXR.

use crate::render::{Film, Rect, TileBuffer};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Pfm,
    Exr,
}

impl ImageFormat {
    pub fn from_name(s: &str) -> Option<ImageFormat> {
        match s.to_ascii_lowercase().as_str() {
            "png" => Some(ImageFormat::Png),
            "pfm" => Some(ImageFormat::Pfm),
            "exr" => Some(ImageFormat::Exr),
            _ => None,
        }
    }
    /// From a file name's extension.
    pub fn from_path(p: &std::path::Path) -> Option<ImageFormat> {
        Self::from_name(p.extension()?.to_str()?)
    }
    pub fn name(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Pfm => "pfm",
            ImageFormat::Exr => "exr",
        }
    }
    pub fn media_type(self) -> &'static str {
        match self {
            ImageFormat::Png => "image/png",
            ImageFormat::Pfm => "image/x-portable-floatmap",
            ImageFormat::Exr => "image/x-exr",
        }
    }
}

/// Encodes `film`; the same bytes the local `render` command writes.
pub fn encode(film: &Film, format: ImageFormat) -> Result<Vec<u8>, String> {
    match format {
        ImageFormat::Png => encoders::png(film),
        ImageFormat::Pfm => Ok(encoders::pfm(film)),
        ImageFormat::Exr => encoders::exr(film),
    }
}

/// More bytes than any format's encoding of a `width` x `height` film:
/// twice the largest uncompressed one (EXR's four f32 channels, 16 bytes a
/// pixel, with its tiles' headers and offsets well inside 64 bytes a row)
/// and a MiB of headers. A reader of an image from elsewhere stops there (a
/// proxy's endless answer). Saturates rather than wrapping for any sizes.
pub fn max_encoded_len(width: u32, height: u32) -> u64 {
    let (w, h) = (u64::from(width), u64::from(height));
    let raw = (16 * w).saturating_mul(h).saturating_add(64 * h);
    raw.saturating_mul(2).saturating_add(1 << 20)
}

/// The part of `film` inside `rect` (which must lie within it) as a film
/// of its own: what `GET /v1/jobs/{id}/image?x0=..` encodes.
pub fn crop(film: &Film, rect: Rect) -> Option<Film> {
    if !rect.in_frame(film.width, film.height) {
        return None;
    }
    let w = film.width as usize;
    let mut pixels = Vec::with_capacity(rect.area());
    for y in rect.y0 as usize..rect.y1 as usize {
        let row = film
            .pixels
            .get(y * w + rect.x0 as usize..y * w + rect.x1 as usize)?;
        pixels.extend_from_slice(row);
    }
    Some(Film {
        width: rect.width(),
        height: rect.height(),
        pixels,
    })
}

/// A whole film as one tile buffer (how the store keeps a finished film).
pub fn film_to_bytes(film: &Film) -> Vec<u8> {
    crate::render::film::encode_film(film)
}

/// [`film_to_bytes`] of a film no longer needed: its pixels move into the
/// encoder rather than being copied.
pub fn film_into_bytes(film: Film) -> Vec<u8> {
    TileBuffer {
        rect: Rect::new(0, 0, film.width, film.height),
        pixels: film.pixels,
        non_finite: Default::default(),
        clipped: 0,
        rays: 0,
    }
    .encode()
}

pub fn film_from_bytes(bytes: &[u8], width: u32, height: u32) -> Result<Film, String> {
    let t = TileBuffer::decode(bytes, Rect::new(0, 0, width, height)).map_err(|e| e.to_string())?;
    Ok(Film {
        width,
        height,
        pixels: t.pixels,
    })
}

/// The encoders behind [`encode`], by format.
mod encoders {
    use std::io::Cursor;

    use crate::render::Film;

    fn srgb(c: f32) -> u8 {
        let c = c.clamp(0.0, 1.0);
        let v = if c <= 0.003_130_8 {
            12.92 * c
        } else {
            1.055 * libm::powf(c, 1.0 / 2.4) - 0.055
        };
        (v * 255.0).round() as u8
    }

    pub fn png(film: &Film) -> Result<Vec<u8>, String> {
        let mut buf = Vec::with_capacity(film.pixels.len() * 4);
        for [r, g, b, a] in film.to_rgba() {
            buf.extend_from_slice(&[srgb(r), srgb(g), srgb(b), (a * 255.0) as u8]);
        }
        let mut out = Vec::new();
        let enc = image::codecs::png::PngEncoder::new(&mut out);
        use image::ImageEncoder;
        enc.write_image(
            &buf,
            film.width,
            film.height,
            image::ExtendedColorType::Rgba8,
        )
        .map_err(|e| e.to_string())?;
        Ok(out)
    }

    pub fn pfm(film: &Film) -> Vec<u8> {
        let mut out = format!("PF\n{} {}\n-1.0\n", film.width, film.height).into_bytes();
        let rgba = film.to_rgba();
        let w = film.width as usize;
        // PFM stores rows bottom to top.
        for y in (0..film.height as usize).rev() {
            for p in &rgba[y * w..(y + 1) * w] {
                for c in &p[..3] {
                    out.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
        out
    }

    pub fn exr(film: &Film) -> Result<Vec<u8>, String> {
        let data: Vec<f32> = film.to_rgba().into_iter().flatten().collect();
        let img = image::Rgba32FImage::from_raw(film.width, film.height, data)
            .ok_or("film size mismatch")?;
        let mut out = Cursor::new(Vec::new());
        image::DynamicImage::ImageRgba32F(img)
            .write_to(&mut out, image::ImageFormat::OpenExr)
            .map_err(|e| e.to_string())?;
        Ok(out.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::sampler::mix64;

    /// Noise compresses worst: every format's encoding of a noisy film, with
    /// unsampled pixels and values that are not finite among them, stays
    /// under the bound.
    #[test]
    fn encodings_fit_their_bound() {
        for (w, h) in [(1, 1), (3, 700), (257, 5), (128, 96)] {
            let mut film = Film::new(w, h);
            let mut z = u64::from(w * 131 + h);
            for p in &mut film.pixels {
                z = mix64(z);
                if z % 7 != 0 {
                    let v = [z as f32, (z >> 20) as f32, f32::from_bits((z >> 32) as u32)];
                    p.add_sample([
                        f64::from(v[0]) * 1e-12,
                        f64::from(v[1]) * 1e-9,
                        f64::from(v[2]),
                    ]);
                }
            }
            let bound = max_encoded_len(w, h);
            for format in [ImageFormat::Png, ImageFormat::Pfm, ImageFormat::Exr] {
                let len = encode(&film, format).expect("encodes").len() as u64;
                assert!(
                    len <= bound,
                    "{} of {w}x{h}: {len} > {bound}",
                    format.name()
                );
            }
        }
    }
}
