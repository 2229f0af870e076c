//! Input limits and the checks that enforce them before any expensive work: image dimensions
//! are read from the file header and refused before a single pixel is decoded (a 100000×100000
//! PNG "bomb" costs a few bytes to send and 30 GB to decode).

use std::io::Cursor;

use axum::http::StatusCode;
use serde::{Deserialize, Serialize};

use super::error::ApiError;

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

/// A checked image file: JPEG or PNG, with dimensions inside the limits.
pub struct CheckedImage<'a> {
    pub bytes: &'a [u8],
    pub format: image::ImageFormat,
    pub width: u32,
    pub height: u32,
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
        Some(other) => {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_image_format",
                format!("{other:?} images are not accepted; send JPEG or PNG"),
            )
            .field("image"))
        }
        None => {
            return Err(
                ApiError::new(StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_image_format", "not a JPEG or PNG file").field("image")
            )
        }
    };
    let (width, height) = reader.into_dimensions().map_err(|e| {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", format!("unreadable {format:?} header: {e}")).field("image")
    })?;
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
    Ok(CheckedImage { bytes, format, width, height })
}

fn has_jpeg_end_marker(bytes: &[u8]) -> bool {
    let trimmed = bytes.iter().rposition(|b| *b != 0).map_or(&bytes[..0], |i| &bytes[..=i]);
    trimmed.ends_with(&[0xFF, 0xD9])
}

/// Decode a checked image to RGB, with the decoder's own allocation limits as a second guard.
pub fn decode(img: &CheckedImage<'_>, limits: &Limits) -> Result<image::RgbImage, ApiError> {
    let mut reader = image::ImageReader::with_format(Cursor::new(img.bytes), img.format);
    let mut dec_limits = image::Limits::default();
    dec_limits.max_image_width = Some(limits.max_image_width);
    dec_limits.max_image_height = Some(limits.max_image_height);
    dec_limits.max_alloc = Some(limits.max_image_pixels.saturating_mul(8));
    reader.limits(dec_limits);
    let decoded = reader.decode().map_err(|e| {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_image", format!("cannot decode the {:?} image: {e}", img.format))
            .field("image")
    })?;
    Ok(decoded.into_rgb8())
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
