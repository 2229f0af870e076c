//! Baseline JPEGs with restart markers, decoded in horizontal strips on several threads.
//!
//! Why: a JPEG's Huffman-coded data is one bit stream that a decoder reads in order, so the
//! decode of a 1280×1024 frame (≈ 6 ms on this CPU, most of the server's overhead) runs on one
//! core while the other waits (docs/PERFORMANCE.md, log entry 62). A restart marker resets the
//! decoder's state (DC predictions, bit position). Where the encoder put one every k whole MCU
//! rows (libjpeg-turbo's `cjpeg -restart k`, OpenCV's `IMWRITE_JPEG_RST_INTERVAL`, `surgscene
//! bench … --encoding jpeg-restart`), each run of rows between two markers can be decoded on its
//! own: here each strip is rebuilt as a JPEG of its own (the frame's headers with the strip's
//! height, then its coded rows) and decoded by the same decoder as a whole frame
//! ([`decode_rgb_into`]: zune-jpeg, as inside `image`).
//!
//! Same pixels: a decoder's vertical chroma upsampling (4:2:0, 4:4:0) reads the chroma rows
//! above and below. There each strip is decoded with one restart interval more on each side
//! where there is one, and only its own rows are kept, so every kept row sees the neighbours it
//! sees in a whole decode. Bit-identical to the whole decode in every sampling
//! (`tests::strips_give_the_whole_decode_bit_for_bit`).
//!
//! Anything else — progressive or arithmetic coding, several scans, no restart markers,
//! intervals that are not whole MCU rows — has no [`Layout`] and is decoded whole, as is a frame
//! with too few intervals to share ([`Layout::strips_for`] gives 1).

use std::ops::Range;
use std::sync::Mutex;

use crate::model::kernels::buffers::BufferPool;
use crate::model::kernels::conv::SendPtr;
use crate::model::kernels::threads::share_parts;

/// Strips per thread: the calling thread starts at once, a helper from the pool only once it
/// has woken (up to milliseconds after the frame arrives, log entry 62), so small strips let
/// the helper take whatever share is left when it comes.
const STRIPS_PER_THREAD: usize = 4;
/// Restart intervals per strip at least: where a strip decodes one more interval on each side
/// for context, 8 keeps that extra work ≤ 25 %; without context a strip can be small.
const MIN_INTERVALS_PER_STRIP: [usize; 2] = [2, 8];

/// Strips decoded with context rows land here first (their own rows are then copied out).
static STRIP_PIXELS: BufferPool<u8> = BufferPool::bounded(8, 16 << 20);

/// How a JPEG written here samples its chroma.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChromaSampling {
    /// 4:4:4, as `image`'s encoder writes it: MCUs of 8 × 8 pixels.
    Full,
    /// 4:2:0, halved both ways, as OpenCV and the browsers write it: MCUs of 16 × 16 pixels.
    Half,
}

/// The client's side: a JPEG of `img` with a restart marker at the start of every MCU row (as
/// `cjpeg -restart 1` writes it), 4:4:4 like `image`'s encoder, so that [`decode`] can split it
/// into strips. The markers cost ≈ 0.2 % of the file (log entry 62). Used by the benchmarks'
/// `--encoding jpeg-restart` and the `serve --demo` source.
pub fn encode_with_restart_rows(img: &image::RgbImage, quality: u8) -> anyhow::Result<Vec<u8>> {
    encode_jpeg(img, quality, ChromaSampling::Full, true)
}

/// A baseline JPEG of `img` with its chroma sampled as `chroma`, and a restart marker at the
/// start of every MCU row where `restart_every_row` (what OpenCV writes with
/// `IMWRITE_JPEG_RST_INTERVAL`): the benchmarks' `--encoding jpeg420`, `jpeg420-restart`.
pub fn encode_jpeg(img: &image::RgbImage, quality: u8, chroma: ChromaSampling, restart_every_row: bool) -> anyhow::Result<Vec<u8>> {
    let (w, h) = (u16::try_from(img.width())?, u16::try_from(img.height())?);
    let mut out = Vec::new();
    let mut encoder = jpeg_encoder::Encoder::new(&mut out, quality);
    let (factor, mcu_width) = match chroma {
        ChromaSampling::Full => (jpeg_encoder::SamplingFactor::R_4_4_4, 8),
        ChromaSampling::Half => (jpeg_encoder::SamplingFactor::R_4_2_0, 16),
    };
    encoder.set_sampling_factor(factor);
    if restart_every_row {
        encoder.set_restart_interval(w.div_ceil(mcu_width));
    }
    encoder.encode(img.as_raw(), w, h, jpeg_encoder::ColorType::Rgb)?;
    Ok(out)
}

/// Where the parts of a strip-decodable JPEG are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    /// Bytes from the start through the scan header: every table a strip needs.
    header_end: usize,
    /// Offset of the frame header's 16-bit image height.
    height_at: usize,
    width: u32,
    height: u32,
    /// Pixel rows per restart interval (whole MCU rows).
    rows_per_interval: u32,
    /// Whether a row's chroma depends on the rows above and below (vertical subsampling).
    vertical_context: bool,
    /// The coded data of each interval, restart markers excluded.
    intervals: Vec<Range<usize>>,
}

impl Layout {
    /// The pixel rows that intervals `iv` decode to.
    fn rows(&self, iv: &Range<usize>) -> Range<usize> {
        let r = self.rows_per_interval as usize;
        iv.start * r..(iv.end * r).min(self.height as usize)
    }

    /// How many restart intervals the frame has.
    pub fn intervals(&self) -> usize {
        self.intervals.len()
    }

    /// Strips worth making on `threads` threads: a few per thread, fewer where the intervals
    /// would be spread too thin; 1 means decode whole.
    pub fn strips_for(&self, threads: usize) -> usize {
        if threads < 2 {
            return 1;
        }
        let per_strip = MIN_INTERVALS_PER_STRIP[usize::from(self.vertical_context)];
        (threads * STRIPS_PER_THREAD).min(self.intervals.len() / per_strip).max(1)
    }
}

fn be16(b: &[u8], at: usize) -> Option<usize> {
    Some(usize::from(*b.get(at)?) << 8 | usize::from(*b.get(at + 1)?))
}

/// The layout of `bytes` if it is a baseline (or extended sequential) Huffman JPEG of three
/// components in one interleaved scan, with a restart marker every whole number of MCU rows;
/// None otherwise (the frame is then decoded whole, which also reports what is wrong with it).
pub fn layout(bytes: &[u8]) -> Option<Layout> {
    if bytes.get(..2)? != [0xFF, 0xD8] {
        return None;
    }
    let (mut at, mut frame, mut restart) = (2, None, 0);
    let header_end = loop {
        if *bytes.get(at)? != 0xFF {
            return None;
        }
        let marker = *bytes.get(at + 1)?;
        if marker == 0xFF {
            at += 1; // a fill byte
            continue;
        }
        let len = be16(bytes, at + 2)?;
        let seg = bytes.get(at + 4..at + 2 + len)?;
        match marker {
            // Start of frame, baseline or extended sequential, Huffman-coded.
            0xC0 | 0xC1 => {
                let (precision, height, width, n) = (seg[0], be16(seg, 1)?, be16(seg, 3)?, usize::from(*seg.get(5)?));
                // Each component: id, H << 4 | V, quantisation table.
                let factors: Vec<(u8, u8)> = (0..n).map(|c| seg.get(6 + 3 * c + 1).map(|f| (f >> 4, f & 15))).collect::<Option<_>>()?;
                if precision != 8 || n != 3 || height == 0 || width == 0 {
                    return None;
                }
                frame = Some((at + 5, width as u32, height as u32, factors));
            }
            // Progressive, lossless, hierarchical or arithmetic-coded frames.
            0xC2 | 0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => return None,
            // Define restart interval.
            0xDD => restart = be16(seg, 0)?,
            // Define number of lines: the height comes after the scan.
            0xDC => return None,
            // Start of scan: it must hold all three components.
            0xDA if seg.first() == Some(&3) => break at + 2 + len,
            0xDA => return None,
            // Markers without a length have no place before the scan.
            0x01 | 0xD0..=0xD9 => return None,
            _ => {}
        }
        at += 2 + len;
    };
    let (height_at, width, height, factors) = frame?;
    let hmax = u32::from(factors.iter().map(|f| f.0).max()?);
    let vmax = u32::from(factors.iter().map(|f| f.1).max()?);
    if hmax == 0 || vmax == 0 || restart == 0 {
        return None;
    }
    let mcus_per_row = width.div_ceil(8 * hmax) as usize;
    if restart % mcus_per_row != 0 {
        return None;
    }
    let rows_per_interval = (restart / mcus_per_row) as u32 * 8 * vmax;
    let intervals = coded_intervals(bytes, header_end)?;
    if intervals.len() != height.div_ceil(rows_per_interval) as usize {
        return None;
    }
    let vertical_context = factors.iter().any(|f| u32::from(f.1) < vmax);
    Some(Layout { header_end, height_at, width, height, rows_per_interval, vertical_context, intervals })
}

/// The coded data between the restart markers of the scan starting at `from`, up to the end
/// of image; None if the scan ends in any other marker.
fn coded_intervals(bytes: &[u8], from: usize) -> Option<Vec<Range<usize>>> {
    let mut intervals = Vec::new();
    let mut start = from;
    let mut at = from;
    while let Some(i) = memchr::memchr(0xFF, &bytes[at..]) {
        let p = at + i;
        match *bytes.get(p + 1)? {
            // A stuffed 0xFF data byte, or a fill byte before a marker.
            0x00 => at = p + 2,
            0xFF => at = p + 1,
            0xD0..=0xD7 => {
                intervals.push(start..p);
                start = p + 2;
                at = start;
            }
            0xD9 => {
                intervals.push(start..p);
                return Some(intervals);
            }
            _ => return None,
        }
    }
    None
}

/// The strip of intervals `iv` as a JPEG of its own: the frame's headers with the strip's
/// height, its intervals with restart markers renumbered from 0, the end of image.
fn strip_jpeg(bytes: &[u8], layout: &Layout, iv: Range<usize>) -> Vec<u8> {
    let rows = layout.rows(&iv).len() as u16;
    let coded: usize = layout.intervals[iv.clone()].iter().map(|r| r.len() + 2).sum();
    let mut jpeg = Vec::with_capacity(layout.header_end + coded + 2);
    jpeg.extend_from_slice(&bytes[..layout.header_end]);
    jpeg[layout.height_at..layout.height_at + 2].copy_from_slice(&rows.to_be_bytes());
    for (k, j) in iv.enumerate() {
        if k > 0 {
            jpeg.extend_from_slice(&[0xFF, 0xD0 + ((k - 1) % 8) as u8]);
        }
        jpeg.extend_from_slice(&bytes[layout.intervals[j].clone()]);
    }
    jpeg.extend_from_slice(&[0xFF, 0xD9]);
    jpeg
}

/// Decode a colour JPEG (a frame, or one strip of one) of `size` as 8-bit RGB into `out`, its
/// `width·height·3` bytes: zune-jpeg with the options `image`'s JPEG decoder gives
/// it, so the same pixels, read from `jpeg` in place. `image`'s decoder first copies the whole
/// JPEG into a vector of its own, grown by doubling: ≈ 130 page faults per 270 KB frame since
/// the server maps buffers of 256 KiB and more (docs/PERFORMANCE.md, log entry 84). Grey and
/// RGBA JPEGs are refused here (`Err`): callers decode those through `image`.
pub(crate) fn decode_rgb_into(jpeg: &[u8], size: (u32, u32), limits: &image::Limits, out: &mut [u8]) -> Result<(), String> {
    use zune_core::colorspace::ColorSpace;
    let mut decoder = headers_read(jpeg, limits)?;
    let colour = decoder.input_colorspace().ok_or("no colour space in the JPEG's headers")?;
    if matches!(colour, ColorSpace::Luma | ColorSpace::LumaA | ColorSpace::RGBA) {
        return Err(format!("a {colour:?} JPEG, not colour: decoded through `image`"));
    }
    let (w, h) = decoder.dimensions().ok_or("no size in the JPEG's headers")?;
    if (w, h) != (size.0 as usize, size.1 as usize) || w * h * 3 != out.len() {
        return Err(format!("a {w}x{h} JPEG where {}x{} ({} bytes of RGB) was expected", size.0, size.1, out.len()));
    }
    decoder.set_options(decoder.options().jpeg_set_out_colorspace(ColorSpace::RGB));
    decoder.decode_into(out).map_err(|e| e.to_string())
}

/// A JPEG's width and height from its headers, read in place (`image`'s reader copies the
/// whole file for them): the same headers accepted and refused as `image` does, which reads
/// them with the same decoder and options.
pub(crate) fn dimensions(jpeg: &[u8]) -> Result<(u32, u32), String> {
    let (w, h) = headers_read(jpeg, &image::Limits::no_limits())?.dimensions().ok_or("no size in the JPEG's headers")?;
    Ok((w as u32, h as u32))
}

/// zune-jpeg, as `image` sets it up, on `jpeg` with its headers read.
fn headers_read<'a>(jpeg: &'a [u8], limits: &image::Limits) -> Result<zune_jpeg::JpegDecoder<zune_core::bytestream::ZCursor<&'a [u8]>>, String> {
    let max = |m: Option<u32>| m.map_or(usize::MAX, |v| v as usize);
    let options = zune_core::options::DecoderOptions::default()
        .set_strict_mode(false)
        .set_max_width(max(limits.max_image_width))
        .set_max_height(max(limits.max_image_height));
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(zune_core::bytestream::ZCursor::new(jpeg), options);
    decoder.decode_headers().map_err(|e| e.to_string())?;
    Ok(decoder)
}

/// Decode one strip JPEG into `out` (its RGB rows, exactly).
fn decode_one(jpeg: &[u8], size: (u32, u32), limits: &image::Limits, out: &mut [u8]) -> image::ImageResult<()> {
    decode_rgb_into(jpeg, size, limits, out).map_err(|e| {
        image::ImageError::Decoding(image::error::DecodingError::new(image::ImageFormat::Jpeg.into(), format!("a strip: {e}")))
    })
}

/// Decode `bytes` (of layout `layout`) as 8-bit RGB into `out` (`width·height·3` bytes) in
/// `strips` strips: this thread and whichever pool workers are free
/// (`kernels::threads::share_parts`), so a busy pool never delays the frame beyond one whole
/// decode on this thread.
pub fn decode(bytes: &[u8], layout: &Layout, strips: usize, limits: &image::Limits, out: &mut [u8]) -> image::ImageResult<()> {
    let strips = strips.clamp(1, layout.intervals.len());
    let row_bytes = layout.width as usize * 3;
    assert_eq!(out.len(), row_bytes * layout.height as usize, "jpeg_strips::decode: output of the frame's size");
    let task = StripTask { bytes, layout, limits, out: SendPtr(out.as_mut_ptr()), strips, row_bytes };
    let failed = Mutex::new(None);
    share_parts(strips, |s| {
        // SAFETY: each strip is decoded once (`share_parts`), into its own rows of `out`.
        if let Err(e) = unsafe { task.decode_strip(s) } {
            *failed.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
        }
    });
    failed.into_inner().unwrap_or_else(|p| p.into_inner()).map_or(Ok(()), Err)
}

/// One frame's strips, as the threads decoding them see it.
struct StripTask<'a> {
    bytes: &'a [u8],
    layout: &'a Layout,
    limits: &'a image::Limits,
    /// The frame's RGB rows; strip `s` writes only its own.
    out: SendPtr<u8>,
    strips: usize,
    row_bytes: usize,
}

impl StripTask<'_> {
    /// The intervals of strip `s`.
    fn own(&self, s: usize) -> Range<usize> {
        let n = self.layout.intervals.len();
        s * n / self.strips..(s + 1) * n / self.strips
    }

    /// Decode strip `s` into its rows of the output.
    ///
    /// # Safety
    /// No other thread decodes strip `s` now; `out` is alive.
    unsafe fn decode_strip(&self, s: usize) -> image::ImageResult<()> {
        let (layout, n_iv) = (self.layout, self.layout.intervals.len());
        let own = self.own(s);
        let rows = layout.rows(&own);
        // SAFETY: strips' rows are disjoint and inside the frame (`decode`'s length check).
        let dst = unsafe { std::slice::from_raw_parts_mut(self.out.0.add(rows.start * self.row_bytes), rows.len() * self.row_bytes) };
        let context = usize::from(layout.vertical_context);
        let with = own.start.saturating_sub(context)..(own.end + context).min(n_iv);
        let jpeg = strip_jpeg(self.bytes, layout, with.clone());
        if with == own {
            return decode_one(&jpeg, (layout.width, rows.len() as u32), self.limits, dst);
        }
        let decoded = layout.rows(&with);
        let mut scratch = STRIP_PIXELS.take_filled(decoded.len() * self.row_bytes, 0);
        let result = decode_one(&jpeg, (layout.width, decoded.len() as u32), self.limits, &mut scratch);
        if result.is_ok() {
            let skip = (rows.start - decoded.start) * self.row_bytes;
            dst.copy_from_slice(&scratch[skip..skip + dst.len()]);
        }
        STRIP_PIXELS.give(scratch);
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::ImageDecoder;
    use jpeg_encoder::{ColorType, Encoder, SamplingFactor};
    use std::io::Cursor;

    /// A frame with detail in every channel (edges, gradients, noise), so chroma upsampling
    /// and every DCT coefficient matter.
    fn frame(w: u32, h: u32) -> image::RgbImage {
        let mut s = 0x2545_f491_4f6c_dd1du64;
        image::RgbImage::from_fn(w, h, |x, y| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let n = (s & 31) as u8;
            let ring = (((x as i64 - 300).pow(2) + (y as i64 - 200).pow(2)) / 900 % 2) as u8 * 90;
            image::Rgb([(x * 255 / w) as u8 ^ n, ring.wrapping_add((y * 200 / h) as u8), ((x + y) % 64) as u8 * 3 + n])
        })
    }

    fn encode(img: &image::RgbImage, sampling: SamplingFactor, restart_mcus: u16) -> Vec<u8> {
        let mut out = Vec::new();
        let mut e = Encoder::new(&mut out, 90);
        e.set_sampling_factor(sampling);
        if restart_mcus > 0 {
            e.set_restart_interval(restart_mcus);
        }
        e.encode(img.as_raw(), img.width() as u16, img.height() as u16, ColorType::Rgb).unwrap();
        out
    }

    fn whole(jpeg: &[u8]) -> Vec<u8> {
        let d = image::codecs::jpeg::JpegDecoder::new(Cursor::new(jpeg)).unwrap();
        let mut v = vec![0; d.total_bytes() as usize];
        d.read_image(&mut v).unwrap();
        v
    }

    fn by_strips(jpeg: &[u8], strips: usize) -> Vec<u8> {
        let l = layout(jpeg).expect("strip-decodable");
        let mut v = vec![7; l.width as usize * l.height as usize * 3];
        decode(jpeg, &l, strips, &image::Limits::default(), &mut v).unwrap();
        v
    }

    /// Every sampling, sizes that are and are not whole MCUs, restart intervals of one and two
    /// MCU rows, 2–5 strips: the same bytes as one whole decode.
    #[test]
    fn strips_give_the_whole_decode_bit_for_bit() {
        let samplings = [
            (SamplingFactor::R_4_4_4, 8, 8),
            (SamplingFactor::R_4_2_2, 16, 8),
            (SamplingFactor::R_4_2_0, 16, 16),
            (SamplingFactor::R_4_4_0, 8, 16),
        ];
        for (w, h) in [(640u32, 512u32), (333, 250)] {
            let img = frame(w, h);
            for &(sampling, mcu_w, mcu_h) in &samplings {
                let mcus_per_row = w.div_ceil(mcu_w) as u16;
                for rows in [1, 2] {
                    let jpeg = encode(&img, sampling, mcus_per_row * rows);
                    let l = layout(&jpeg).unwrap_or_else(|| panic!("{w}x{h} {sampling:?}: no layout"));
                    assert_eq!(l.intervals(), h.div_ceil(mcu_h * u32::from(rows)) as usize);
                    assert_eq!(l.vertical_context, mcu_h == 16, "{sampling:?}");
                    let reference = whole(&jpeg);
                    for strips in [2, 3, 4, 5, 8] {
                        assert!(by_strips(&jpeg, strips) == reference, "{w}x{h} {sampling:?}, restart every {rows} MCU rows, {strips} strips");
                    }
                }
            }
        }
    }

    /// The in-place decode gives `image`'s pixels for every sampling and for sizes that are not
    /// whole MCUs, with and without restart markers; a JPEG of another size and a grey one are
    /// refused (their callers fall back to `image`). `dimensions` reads the size, or refuses a
    /// cut header.
    #[test]
    fn the_in_place_decode_gives_images_pixels() {
        let samplings = [SamplingFactor::R_4_4_4, SamplingFactor::R_4_2_2, SamplingFactor::R_4_2_0, SamplingFactor::R_4_4_0];
        for (w, h) in [(640u32, 512u32), (333, 250)] {
            let img = frame(w, h);
            for sampling in samplings {
                for restart in [0, 40] {
                    let jpeg = encode(&img, sampling, restart);
                    assert_eq!(dimensions(&jpeg), Ok((w, h)));
                    assert!(dimensions(&jpeg[..100]).is_err(), "a cut header");
                    let mut v = vec![7; (w * h * 3) as usize];
                    decode_rgb_into(&jpeg, (w, h), &image::Limits::default(), &mut v).unwrap();
                    assert!(v == whole(&jpeg), "{w}x{h} {sampling:?}, restart {restart}");
                    let swapped = decode_rgb_into(&jpeg, (h, w), &image::Limits::default(), &mut v).unwrap_err();
                    assert!(swapped.contains(&format!("a {w}x{h} JPEG where {h}x{w}")), "{swapped}");
                }
            }
        }
        let grey = image::GrayImage::from_fn(64, 48, |x, y| image::Luma([(x * 4 + y) as u8]));
        let mut jpeg = Vec::new();
        grey.write_to(&mut Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
        let e = decode_rgb_into(&jpeg, (64, 48), &image::Limits::default(), &mut vec![0; 64 * 48 * 3]).unwrap_err();
        assert!(e.contains("Luma"), "{e}");
    }

    /// A strip decoded without its context rows gives other chroma at its edge: the reason for
    /// the context (and proof that the test above can fail).
    #[test]
    fn without_context_rows_a_subsampled_frame_differs_at_strip_edges() {
        let img = frame(320, 256);
        let jpeg = encode(&img, SamplingFactor::R_4_2_0, 20);
        let mut l = layout(&jpeg).unwrap();
        l.vertical_context = false;
        let mut v = vec![0; 320 * 256 * 3];
        decode(&jpeg, &l, 2, &image::Limits::default(), &mut v).unwrap();
        let reference = whole(&jpeg);
        let differing_rows: Vec<usize> = (0..256).filter(|&y| v[y * 960..(y + 1) * 960] != reference[y * 960..(y + 1) * 960]).collect();
        assert!(!differing_rows.is_empty() && differing_rows.iter().all(|y| (120..136).contains(y)), "rows {differing_rows:?}");
    }

    #[test]
    fn frames_that_cannot_be_split_have_no_layout() {
        let img = frame(320, 256);
        // No restart markers; intervals that end mid-row; progressive.
        assert_eq!(layout(&encode(&img, SamplingFactor::R_4_2_0, 0)), None);
        assert_eq!(layout(&encode(&img, SamplingFactor::R_4_2_0, 7)), None);
        let mut out = Vec::new();
        let mut e = Encoder::new(&mut out, 90);
        e.set_progressive(true);
        e.set_restart_interval(20);
        e.encode(img.as_raw(), 320, 256, ColorType::Rgb).unwrap();
        assert_eq!(layout(&out), None);
        // Greyscale (one component), and `image`'s own encoder (no restart markers).
        let mut grey = Vec::new();
        let mut e = Encoder::new(&mut grey, 90);
        e.set_restart_interval(40);
        e.encode(image::imageops::grayscale(&img).as_raw(), 320, 256, ColorType::Luma).unwrap();
        assert_eq!(layout(&grey), None);
        let mut plain = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut plain, 90).encode_image(&img).unwrap();
        assert_eq!(layout(&plain), None);
        // A frame cut short inside its coded data.
        let whole = encode(&img, SamplingFactor::R_4_2_0, 20);
        assert_eq!(layout(&whole[..whole.len() / 2]), None);
    }

    #[test]
    fn strips_per_thread_leave_each_strip_enough_intervals() {
        let jpeg = encode(&frame(320, 256), SamplingFactor::R_4_2_0, 20);
        let l = layout(&jpeg).unwrap();
        assert_eq!(l.intervals(), 16);
        assert_eq!((l.strips_for(1), l.strips_for(2), l.strips_for(4)), (1, 2, 2), "4:2:0: 8 intervals a strip at least");
        let l = layout(&encode_with_restart_rows(&frame(320, 256), 90).unwrap()).unwrap();
        assert_eq!(l.intervals(), 32);
        assert_eq!((l.strips_for(1), l.strips_for(2), l.strips_for(4), l.strips_for(8)), (1, 8, 16, 16), "4:4:4: no context rows");
    }
}
