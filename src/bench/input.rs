//! The benchmarks' input: a synthetic surgical frame from the project's generator
//! (`data::synth`, deterministic in the seed), encoded as the client would send it, plus
//! exactly `n` boxes (tissue first). Real pixels matter: PNG/JPEG decoding cost depends on
//! the content, and a flat test pattern would flatter the decoder.

use crate::data::synth::{Domain, ImageFormat, SequenceRenderer, SynthConfig};
use crate::protocol::BoxInput;
use crate::server::jpeg_strips::{self, ChromaSampling};

/// Wire encoding of the benchmark frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// JPEG quality 90, chroma at full resolution (4:4:4, `image`'s encoder): the most a
    /// decoder has to do at this quality.
    Jpeg,
    /// JPEG quality 90 with chroma halved both ways (4:2:0), what OpenCV's `imencode` and the
    /// browsers' canvas encoders write by default: half the coefficients of 4:4:4 to decode.
    Jpeg420,
    /// JPEG quality 90 with a restart marker at every MCU row, as `cjpeg -restart 1` writes
    /// it: the server decodes it in strips on all threads (`server::jpeg_strips`).
    #[serde(rename = "jpeg-restart")]
    JpegRestart,
    /// `jpeg420` with a restart marker at every MCU row: what OpenCV writes with
    /// `IMWRITE_JPEG_RST_INTERVAL`, decoded in strips like `jpeg-restart`.
    #[serde(rename = "jpeg420-restart")]
    Jpeg420Restart,
    /// PNG (the EndoVis18 files).
    Png,
    /// Binary PPM (P6): raw 8-bit RGB behind a one-line header, nothing to decode (a capture
    /// card's frames sent as they are).
    Ppm,
}

impl Encoding {
    /// The name `--encoding` takes and the JSON reports (`jpeg-restart`).
    pub fn name(self) -> &'static str {
        match self {
            Encoding::Jpeg => "jpeg",
            Encoding::Jpeg420 => "jpeg420",
            Encoding::JpegRestart => "jpeg-restart",
            Encoding::Jpeg420Restart => "jpeg420-restart",
            Encoding::Png => "png",
            Encoding::Ppm => "ppm",
        }
    }
}

/// One encoded frame and its boxes.
#[derive(Debug, Clone)]
pub struct BenchFrame {
    pub width: u32,
    pub height: u32,
    /// Shared, so that sending it costs what a client holding its frame pays: a fresh 4 MB
    /// copy per send (a PPM frame) would put ≈ 2 ms of page faults into the measured wire.
    pub encoded: axum::body::Bytes,
    pub encoding: Encoding,
    pub boxes: Vec<BoxInput>,
}

/// Binary PPM (P6) of an RGB image: the one-line header and the pixels as they are.
pub fn encode_ppm(img: &image::RgbImage) -> Vec<u8> {
    [format!("P6\n{} {}\n255\n", img.width(), img.height()).as_bytes(), img.as_raw()].concat()
}

/// Render frame `index` of synthetic sequence 0 (source domain) at `width × height`, encode
/// it, and give it `n_boxes` boxes: the scene's own tissue and instrument boxes first, then
/// (if the scene has fewer) deterministic extra instrument boxes; `node_classes` names them.
pub fn synthetic_frame(
    width: u32,
    height: u32,
    n_boxes: usize,
    encoding: Encoding,
    seed: u64,
    index: usize,
    node_classes: &[String],
) -> anyhow::Result<BenchFrame> {
    if n_boxes == 0 {
        anyhow::bail!("--boxes 0: a frame needs at least one (tissue) box");
    }
    if width < 32 || height < 32 {
        anyhow::bail!("frame size {width}x{height}: the generator needs at least 32x32");
    }
    if node_classes.len() < 2 {
        anyhow::bail!("the model has {} node classes; the benchmark needs tissue + one instrument", node_classes.len());
    }
    let cfg = SynthConfig { domain: Domain::Source, width, height, seed, format: ImageFormat::Png };
    let frame = SequenceRenderer::new(&cfg, 0, index + 1).frame(index);
    let mut boxes: Vec<BoxInput> = frame
        .objects
        .iter()
        .filter(|o| o.class < node_classes.len())
        .map(|o| BoxInput { label: node_classes[o.class].clone(), bbox: o.bbox.map(|v| v as f64) })
        .collect();
    if boxes.first().map(|b| b.label != node_classes[0]).unwrap_or(true) {
        boxes.insert(0, BoxInput { label: node_classes[0].clone(), bbox: [0.0, 0.0, (width - 1) as f64, (height - 1) as f64] });
    }
    boxes.truncate(n_boxes);
    // Extra instruments: quarter-frame boxes on a fixed pseudo-random walk.
    let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    while boxes.len() < n_boxes {
        let (bw, bh) = ((width / 4).max(8), (height / 4).max(8));
        let x0 = (next() % (width - bw) as u64) as f64;
        let y0 = (next() % (height - bh) as u64) as f64;
        let class = 1 + boxes.len() % (node_classes.len() - 1);
        boxes.push(BoxInput { label: node_classes[class].clone(), bbox: [x0, y0, x0 + (bw - 1) as f64, y0 + (bh - 1) as f64] });
    }
    let mut encoded = Vec::new();
    match encoding {
        Encoding::Jpeg => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut encoded, 90).encode_image(&frame.image)?,
        Encoding::JpegRestart => encoded = jpeg_strips::encode_with_restart_rows(&frame.image, 90)?,
        Encoding::Jpeg420 => encoded = jpeg_strips::encode_jpeg(&frame.image, 90, ChromaSampling::Half, false)?,
        Encoding::Jpeg420Restart => encoded = jpeg_strips::encode_jpeg(&frame.image, 90, ChromaSampling::Half, true)?,
        Encoding::Png => frame.image.write_to(&mut std::io::Cursor::new(&mut encoded), image::ImageFormat::Png)?,
        Encoding::Ppm => encoded = encode_ppm(&frame.image),
    }
    Ok(BenchFrame { width, height, encoded: encoded.into(), encoding, boxes })
}

/// Parse `WxH` (e.g. `1280x1024`).
pub fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| anyhow::anyhow!("size {s:?}: expected WxH, e.g. 1280x1024"))?;
    let parse = |v: &str, what: &str| -> anyhow::Result<u32> {
        let n: u32 = v.trim().parse().map_err(|_| anyhow::anyhow!("size {s:?}: {what} {v:?} is not a whole number"))?;
        if n == 0 {
            anyhow::bail!("size {s:?}: {what} must be positive");
        }
        Ok(n)
    };
    Ok((parse(w, "width")?, parse(h, "height")?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoding_names_are_the_flag_values_and_the_json_ones() {
        crate::bench::tests::names_are_the_flag_values_and_the_json_ones(|e: &Encoding| e.name());
    }

    /// Every encoding decodes through the server's own check and decoder to the frame's size;
    /// the 4:2:0 ones really are (the luma's sampling factors 2 × 2 in the frame header) where
    /// the others are 4:4:4; exactly the restart ones can be decoded in strips.
    #[test]
    fn every_encoding_decodes_in_the_server_and_the_jpegs_have_their_sampling() {
        use clap::ValueEnum;
        let limits = crate::server::limits::Limits::default();
        for &e in Encoding::value_variants() {
            let f = synthetic_frame(160, 128, 2, e, 5, 0, &classes()).unwrap();
            let checked = crate::server::limits::check_image(&f.encoded, &limits).unwrap_or_else(|err| panic!("{}: {}", e.name(), err.message));
            let img = crate::server::limits::decode(&checked, &limits).unwrap_or_else(|err| panic!("{}: {}", e.name(), err.message));
            assert_eq!(img.dimensions(), (160, 128), "{}", e.name());
            let luma_sampling = |bytes: &[u8]| {
                let sof = bytes.windows(2).position(|w| w == [0xff, 0xc0]).expect("a baseline frame header");
                // FFC0, length (2), precision, height (2), width (2), components, then the first
                // component's id and its sampling byte (H << 4 | V).
                bytes[sof + 11]
            };
            // The restart encodings are the ones the server can cut into strips.
            let strips = jpeg_strips::layout(&f.encoded).is_some();
            assert_eq!(strips, matches!(e, Encoding::JpegRestart | Encoding::Jpeg420Restart), "{}: strip layout", e.name());
            match e {
                Encoding::Jpeg | Encoding::JpegRestart => assert_eq!(luma_sampling(&f.encoded), 0x11, "{}", e.name()),
                Encoding::Jpeg420 | Encoding::Jpeg420Restart => assert_eq!(luma_sampling(&f.encoded), 0x22, "{}", e.name()),
                Encoding::Png | Encoding::Ppm => {}
            }
        }
    }

    fn classes() -> Vec<String> {
        crate::labels::NODE_CLASSES.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn gives_exactly_n_valid_boxes_tissue_first() {
        for n in [1, 3, 6, 9] {
            let f = synthetic_frame(160, 128, n, Encoding::Png, 3, 0, &classes()).unwrap();
            assert_eq!(f.boxes.len(), n);
            assert_eq!(f.boxes[0].label, "kidney");
            let valid = crate::model::validate::validate_boxes(&f.boxes, f.width, f.height, &classes(), 32);
            assert!(valid.is_ok(), "n = {n}: {valid:?}");
            let img = image::load_from_memory(&f.encoded).unwrap();
            assert_eq!((img.width(), img.height()), (160, 128));
        }
    }

    #[test]
    fn sizes_parse_and_bad_ones_are_named() {
        assert_eq!(parse_size("1280x1024").unwrap(), (1280, 1024));
        assert_eq!(parse_size("640X512").unwrap(), (640, 512));
        assert!(parse_size("640").unwrap_err().to_string().contains("expected WxH"));
        assert!(parse_size("0x5").unwrap_err().to_string().contains("width must be positive"));
        assert!(parse_size("ax5").unwrap_err().to_string().contains("width \"a\""));
        assert!(synthetic_frame(64, 64, 0, Encoding::Jpeg, 0, 0, &classes()).is_err());
    }
}
