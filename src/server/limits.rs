//! Input limits and the checks that enforce them before any expensive work: image dimensions
//! are read from the file header and refused before a single pixel is decoded (a 100000×100000
//! PNG "bomb" costs a few bytes to send and 30 GB to decode).

use std::io::Cursor;

use axum::http::StatusCode;
use image::ImageDecoder;
use serde::{Deserialize, Serialize};

use super::error::ApiError;
use crate::engine::model::FRAME_PIXELS;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Whole HTTP request body.
    pub max_body_bytes: usize,
    pub max_image_width: u32,
    pub max_image_height: u32,
    pub max_image_pixels: u64,
    pub max_boxes: usize,
    /// One WebSocket message (and frame).
    pub max_ws_message_bytes: usize,
    /// Outgoing messages buffered per WebSocket; a client that lets it fill is disconnected (1008).
    pub ws_send_queue: usize,
    /// Longest side of the JPEG previews sent to `watch?frames=1` subscribers.
    pub watch_frame_side: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_body_bytes: 16 << 20,
            max_image_width: 4096,
            max_image_height: 4096,
            max_image_pixels: 4096 * 2160,
            max_boxes: 32,
            max_ws_message_bytes: 16 << 20,
            ws_send_queue: 64,
            watch_frame_side: 320,
        }
    }
}

/// A checked image file: JPEG, PNG or binary PPM (raw RGB, P6), with dimensions inside the
/// limits.
pub struct CheckedImage<'a> {
    pub bytes: &'a [u8],
    pub format: image::ImageFormat,
    pub width: u32,
    pub height: u32,
    /// For an 8-bit binary PPM: where its pixels start (decoding is one copy from there).
    raw_rgb_at: Option<usize>,
}

/// Sniff the format and read the dimensions from the header only.
pub fn check_image<'a>(bytes: &'a [u8], limits: &Limits) -> Result<CheckedImage<'a>, ApiError> {
    if bytes.is_empty() {
        return Err(ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", "the image is empty").field("image"));
    }
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", e.to_string()).field("image"))?;
    let format = match reader.format() {
        Some(f @ (image::ImageFormat::Jpeg | image::ImageFormat::Png)) => f,
        // Of the PNM family only P6 (binary RGB) is a camera frame; the others are refused
        // here rather than decoded into something the sender did not mean.
        Some(image::ImageFormat::Pnm) if bytes.starts_with(b"P6") => image::ImageFormat::Pnm,
        Some(image::ImageFormat::Pnm) => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_image_format",
                format!("PNM type {:?} is not accepted; of the PNM family only binary PPM (P6, RGB) is", String::from_utf8_lossy(&bytes[..2.min(bytes.len())])),
            )
            .field("image"))
        }
        Some(other) => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_image_format",
                format!("{other:?} images are not accepted; send JPEG, PNG or binary PPM (P6)"),
            )
            .field("image"))
        }
        None => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_image_format",
                "not a JPEG, PNG or binary PPM (P6) file",
            )
            .field("image"))
        }
    };
    let unreadable = |e: String| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", format!("unreadable {format:?} header: {e}")).field("image");
    let (width, height) = match format {
        // In place: `image`'s reader would copy the whole JPEG to read its size.
        image::ImageFormat::Jpeg => super::jpeg_strips::dimensions(bytes).map_err(unreadable)?,
        _ => reader.into_dimensions().map_err(|e| unreadable(e.to_string()))?,
    };
    if width == 0 || height == 0 {
        return Err(
            ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", format!("the image is {width}x{height}")).field("image")
        );
    }
    if width > limits.max_image_width || height > limits.max_image_height || u64::from(width) * u64::from(height) > limits.max_image_pixels
    {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "image_too_large",
            format!(
                "the image is {width}x{height}; at most {}x{} and {} pixels are accepted",
                limits.max_image_width, limits.max_image_height, limits.max_image_pixels
            ),
        )
        .field("image"));
    }
    if format == image::ImageFormat::Jpeg && !has_jpeg_end_marker(bytes) {
        // The JPEG decoder pads a cut-off scan with grey instead of failing; a frame missing its
        // tail is a transport fault the client should hear about, not a grey half-image.
        return Err(
            ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", "truncated JPEG (no end-of-image marker)").field("image")
        );
    }
    let raw_rgb_at = if format == image::ImageFormat::Pnm { check_ppm_payload(bytes, width, height)? } else { None };
    Ok(CheckedImage { bytes, format, width, height, raw_rgb_at })
}

/// A PPM's pixels are the `w·h·3` bytes (`·6` for 16-bit samples) after its header: a short one
/// is a cut-off transfer, refused before it is queued, as a JPEG without its end marker is.
/// Gives where 8-bit pixels start (16-bit ones go through the decoder).
fn check_ppm_payload(bytes: &[u8], width: u32, height: u32) -> Result<Option<usize>, ApiError> {
    let invalid = |m: String| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", m).field("image");
    // Header: "P6", then width, height and maxval as decimal tokens separated by whitespace
    // (with `#` comments to the end of a line), then exactly one whitespace byte.
    let (mut at, mut tokens) = (2, Vec::with_capacity(3));
    while tokens.len() < 3 {
        match bytes.get(at) {
            None => return Err(invalid("truncated PPM header".into())),
            Some(b'#') => at += bytes[at..].iter().position(|&b| b == b'\n').unwrap_or(bytes.len() - at),
            Some(b) if b.is_ascii_whitespace() => at += 1,
            Some(_) => {
                let len = bytes[at..].iter().position(|b| !b.is_ascii_digit()).unwrap_or(bytes.len() - at);
                let token = std::str::from_utf8(&bytes[at..at + len]).ok().and_then(|t| t.parse::<u64>().ok());
                tokens.push(token.ok_or_else(|| invalid("malformed PPM header".into()))?);
                at += len;
            }
        }
    }
    let sample_bytes = if tokens[2] < 256 { 1 } else { 2 };
    let want = u64::from(width) * u64::from(height) * 3 * sample_bytes;
    let have = bytes.len().saturating_sub(at + 1) as u64;
    if have < want {
        return Err(invalid(format!("truncated PPM: {have} bytes of pixels, {width}x{height} RGB needs {want}")));
    }
    Ok((sample_bytes == 1).then_some(at + 1))
}

fn has_jpeg_end_marker(bytes: &[u8]) -> bool {
    let trimmed = bytes.iter().rposition(|b| *b != 0).map_or(&bytes[..0], |i| &bytes[..=i]);
    trimmed.ends_with(&[0xFF, 0xD9])
}

/// Decode a checked image to RGB, with the decoder's own allocation limits as a second guard.
/// 8-bit RGB lands in a recycled buffer (`FRAME_PIXELS`, given back when the frame is dropped),
/// the common case for camera frames; other layouts are converted.
pub fn decode(img: &CheckedImage<'_>, limits: &Limits) -> Result<image::RgbImage, ApiError> {
    let rgb = |pixels: Vec<u8>| image::RgbImage::from_raw(img.width, img.height, pixels).expect("length checked");
    let len = img.width as usize * img.height as usize * 3;
    if let Some(at) = img.raw_rgb_at {
        // Raw 8-bit RGB, length checked in `check_image`: one copy (`image`'s PNM reader
        // took ≈ 2 ms for 1280×1024, this ≈ a memcpy).
        let mut pixels = FRAME_PIXELS.take(len);
        pixels.extend_from_slice(&img.bytes[at..at + len]);
        return Ok(rgb(pixels));
    }
    let undecodable = |e: image::ImageError| {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", format!("cannot decode the {:?} image: {e}", img.format)).field("image")
    };
    let mut dec_limits = image::Limits::default();
    dec_limits.max_image_width = Some(limits.max_image_width);
    dec_limits.max_image_height = Some(limits.max_image_height);
    dec_limits.max_alloc = Some(limits.max_image_pixels.saturating_mul(8));
    if img.format == image::ImageFormat::Jpeg {
        // A colour JPEG, the camera's frame: decoded from the received bytes in place, in strips
        // where it has restart markers (`jpeg_strips`, the same pixels either way). Should that
        // fail, `image` below decodes it or says why.
        let mut pixels = FRAME_PIXELS.take_filled(len, 0);
        if let Some(layout) = super::jpeg_strips::layout(img.bytes) {
            let strips = layout.strips_for(rayon::current_num_threads());
            if strips > 1 && super::jpeg_strips::decode(img.bytes, &layout, strips, &dec_limits, &mut pixels).is_ok() {
                return Ok(rgb(pixels));
            }
        }
        if super::jpeg_strips::decode_rgb_into(img.bytes, (img.width, img.height), &dec_limits, &mut pixels).is_ok() {
            return Ok(rgb(pixels));
        }
        FRAME_PIXELS.give(pixels);
    }
    let mut reader = image::ImageReader::with_format(Cursor::new(img.bytes), img.format);
    reader.limits(dec_limits.clone());
    let decoder = reader.into_decoder().map_err(undecodable)?;
    if decoder.color_type() == image::ColorType::Rgb8 && decoder.dimensions() == (img.width, img.height) {
        let mut pixels = FRAME_PIXELS.take_filled(len, 0);
        decoder.read_image(&mut pixels).map_err(undecodable)?;
        return Ok(rgb(pixels));
    }
    Ok(image::DynamicImage::from_decoder(decoder).map_err(undecodable)?.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let mut out = Vec::new();
        image::RgbImage::new(w, h).write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
        out
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }

    #[test]
    fn a_png_bomb_is_refused_from_its_header() {
        let mut bytes = png(4, 4);
        // IHDR width/height live at bytes 16..24; claim 100000×100000 and fix the chunk CRC.
        bytes[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bytes[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let crc = crc32(&bytes[12..29]);
        bytes[29..33].copy_from_slice(&crc.to_be_bytes());
        let e = check_image(&bytes, &Limits::default()).err().expect("refused");
        assert_eq!((e.status, e.code), (StatusCode::PAYLOAD_TOO_LARGE, "image_too_large"));
    }

    fn ppm(w: u32, h: u32) -> Vec<u8> {
        crate::bench::input::encode_ppm(&image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, (x * y) as u8])))
    }

    #[test]
    fn binary_ppm_is_raw_rgb_and_a_short_or_grey_one_is_refused() {
        let bytes = ppm(5, 4);
        let c = check_image(&bytes, &Limits::default()).unwrap();
        assert_eq!((c.format, c.width, c.height), (image::ImageFormat::Pnm, 5, 4));
        let rgb = decode(&c, &Limits::default()).unwrap();
        assert_eq!(rgb.get_pixel(3, 2).0, [3, 2, 6]);
        // A header with a comment is still read right.
        let commented = [b"P6\n# from the capture card\n5 4\n255\n".as_slice(), &bytes[bytes.len() - 60..]].concat();
        assert_eq!(decode(&check_image(&commented, &Limits::default()).unwrap(), &Limits::default()).unwrap(), rgb);
        // 16-bit samples go through `image`'s decoder (big-endian, scaled to 8 bits).
        let deep = b"P6\n1 1\n65535\n\xff\xff\x80\x00\x00\x00";
        let px = decode(&check_image(deep, &Limits::default()).unwrap(), &Limits::default()).unwrap().get_pixel(0, 0).0;
        assert_eq!((px[0], px[2]), (255, 0));
        let e = check_image(&bytes[..bytes.len() - 1], &Limits::default()).err().unwrap();
        assert_eq!((e.status, e.code), (StatusCode::UNPROCESSABLE_ENTITY, "invalid_image"));
        assert!(e.message.contains("truncated PPM"), "{}", e.message);
        let e = check_image(b"P5\n2 2\n255\n\x00\x00\x00\x00", &Limits::default()).err().unwrap();
        assert_eq!(e.status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
        let huge = b"P6\n5000 5000\n255\n".to_vec();
        assert_eq!(check_image(&huge, &Limits::default()).err().unwrap().code, "image_too_large");
    }

    /// Large enough (1.2 MB of RGB) that decoding goes through the frame pool: every format and
    /// colour type gives `image`'s own pixels, also when the recycled buffer still holds an
    /// earlier frame's values (a decoder must overwrite them all), and so does a JPEG decoded
    /// in strips.
    #[test]
    fn pooled_decodes_give_the_decoders_own_pixels_for_every_layout() {
        let (w, h) = (640u32, 640u32);
        let encode = |img: image::DynamicImage, format: image::ImageFormat| {
            let mut out = Vec::new();
            match format {
                image::ImageFormat::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&img).unwrap(),
                _ => img.write_to(&mut Cursor::new(&mut out), format).unwrap(),
            }
            out
        };
        let rgb = |seed: u32| image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7 + seed) as u8, (y * 3 + seed * 5) as u8, ((x ^ y) + seed) as u8]));
        let cases = [
            (image::DynamicImage::ImageRgb8(rgb(1)), image::ImageFormat::Jpeg),
            (image::DynamicImage::ImageRgb8(rgb(2)), image::ImageFormat::Png),
            // Converted, not decoded into the pool: RGBA, grey, 16-bit.
            (image::DynamicImage::ImageRgba8(image::DynamicImage::ImageRgb8(rgb(3)).to_rgba8()), image::ImageFormat::Png),
            (image::DynamicImage::ImageLuma8(image::DynamicImage::ImageRgb8(rgb(4)).to_luma8()), image::ImageFormat::Png),
            (image::DynamicImage::ImageRgb16(image::DynamicImage::ImageRgb8(rgb(5)).to_rgb16()), image::ImageFormat::Png),
            (image::DynamicImage::ImageRgb8(rgb(6)), image::ImageFormat::Jpeg),
        ];
        let mut ppm_bytes = format!("P6\n{w} {h}\n255\n").into_bytes();
        ppm_bytes.extend_from_slice(rgb(7).as_raw());
        let mut inputs: Vec<Vec<u8>> = cases.into_iter().map(|(img, f)| encode(img, f)).collect();
        inputs.push(ppm_bytes);
        // Restart markers at every MCU row: decoded in strips (three threads, twelve strips).
        let restart = crate::server::jpeg_strips::encode_with_restart_rows(&rgb(8), 90).unwrap();
        assert_eq!(crate::server::jpeg_strips::layout(&restart).map(|l| l.strips_for(3)), Some(12));
        inputs.push(restart);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        for _round in 0..2 {
            for bytes in &inputs {
                let want = image::load_from_memory(bytes).unwrap().into_rgb8();
                let checked = check_image(bytes, &Limits::default()).unwrap();
                let got = pool.install(|| decode(&checked, &Limits::default())).unwrap();
                assert!(got == want, "{:?} decoded differently", checked.format);
                // Back to the pool, as a served frame's pixels go when it is dropped.
                FRAME_PIXELS.give(got.into_raw());
            }
        }
    }

    #[test]
    fn small_png_decodes_and_other_formats_are_refused() {
        let bytes = png(6, 3);
        let c = check_image(&bytes, &Limits::default()).unwrap();
        assert_eq!((c.width, c.height), (6, 3));
        assert_eq!(decode(&c, &Limits::default()).unwrap().dimensions(), (6, 3));
        let e = check_image(b"GIF89a\x01\x00\x01\x00", &Limits::default()).err().unwrap();
        assert_eq!(e.status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    }
}
