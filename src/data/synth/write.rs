//! Write generated sequences to disk in the SPEC §6.3 layout, frames in parallel.

use super::{Domain, ImageFormat, SequenceRenderer, SynthConfig};
use crate::data::endovis::Layout;
use crate::data::error::DataError;
use crate::data::splits::{SD_TRAIN, SD_VAL, TD_TRAIN, TD_VAL};
use crate::data::xml::frame_xml_string;
use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::ImageEncoder;
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

#[derive(Debug, Clone, PartialEq)]
pub struct WriteSummary {
    pub sequences: usize,
    pub frames: usize,
    /// Instrument boxes (tissue boxes not counted).
    pub instrument_boxes: usize,
    pub seconds: f64,
}

impl WriteSummary {
    pub fn frames_per_second(&self) -> f64 {
        self.frames as f64 / self.seconds.max(1e-9)
    }
}

/// The paper's sequence numbers for a domain (SPEC §6.4): 14 EndoVis18 sequences, 23 TORS folders.
pub fn paper_sequences(domain: Domain) -> Vec<u32> {
    let mut s: Vec<u32> = match domain {
        Domain::Source => [SD_TRAIN.as_slice(), SD_VAL.as_slice()].concat(),
        Domain::Target => [TD_TRAIN.as_slice(), TD_VAL.as_slice()].concat(),
    };
    s.sort_unstable();
    s
}

fn layout(domain: Domain) -> Layout {
    match domain {
        Domain::Source => Layout::EndoVis,
        Domain::Target => Layout::Tors,
    }
}

/// Generate `frames` frames for each sequence number in `sequences` under `out`.
/// Frame names are `frame000`, `frame001`, … (no underscore, SPEC §6.3).
pub fn write_dataset(
    cfg: &SynthConfig,
    out: &Path,
    sequences: &[u32],
    frames: usize,
) -> Result<WriteSummary, DataError> {
    let start = Instant::now();
    let lay = layout(cfg.domain);
    let digits = frames.saturating_sub(1).to_string().len().max(3);
    let mut boxes = 0;
    for &seq in sequences {
        let dir = out.join(lay.sequence_dir(seq));
        let img_dir = dir.join(lay.frames_dir());
        let xml_dir = dir.join("xml");
        for d in [&img_dir, &xml_dir] {
            std::fs::create_dir_all(d).map_err(|e| DataError::io(d, e))?;
        }
        let renderer = SequenceRenderer::new(cfg, seq, frames);
        let counts: Vec<usize> = (0..frames)
            .into_par_iter()
            .map(|t| -> Result<usize, DataError> {
                let f = renderer.frame(t);
                let name = format!("frame{t:0digits$}");
                let file = format!("{name}.{}", cfg.format.extension());
                let img_path = img_dir.join(&file);
                encode(&f.image, cfg.format, &img_path)?;
                let xml =
                    frame_xml_string(&file, cfg.width, cfg.height, &f.objects, Some(&f.caption));
                let xml_path = xml_dir.join(format!("{name}.xml"));
                std::fs::write(&xml_path, xml).map_err(|e| DataError::io(&xml_path, e))?;
                Ok(f.objects.iter().filter(|o| !o.is_tissue()).count())
            })
            .collect::<Result<_, _>>()?;
        boxes += counts.iter().sum::<usize>();
    }
    Ok(WriteSummary {
        sequences: sequences.len(),
        frames: sequences.len() * frames,
        instrument_boxes: boxes,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Encode fast: PNG with the fast deflate setting (frames are large and many), or JPEG.
pub(crate) fn encode(
    img: &image::RgbImage,
    format: ImageFormat,
    path: &Path,
) -> Result<(), DataError> {
    let file = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    let w = std::io::BufWriter::new(file);
    let (iw, ih) = img.dimensions();
    let res = match format {
        ImageFormat::Png => PngEncoder::new_with_quality(w, CompressionType::Fast, FilterType::Sub)
            .write_image(img.as_raw(), iw, ih, image::ExtendedColorType::Rgb8),
        ImageFormat::Jpeg { quality } => JpegEncoder::new_with_quality(w, quality).write_image(
            img.as_raw(),
            iw,
            ih,
            image::ExtendedColorType::Rgb8,
        ),
    };
    res.map_err(|e| DataError::ImageWrite {
        path: path.into(),
        why: e.to_string(),
    })
}
