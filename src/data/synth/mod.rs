//! Synthetic endoscopic scenes in the exact dataset format of SPEC §6.3: textured, shaded
//! tissue with vessels and highlights; instruments entering from the frame border with
//! class-specific tips; interactions visible in the pixels (contact, jaws, smoke, thread,
//! clips, staples, blood, retraction); nuisances (smoke haze, blood, blur, glare, noise).
//!
//! Source domain: kidney + the 8 EndoVis18 instruments. Target domain: oropharyngeal tissue
//! under other light and colour + the TORS instruments (6, 7 and novel 9, 10) with five
//! interaction kinds. A sequence is scripted once and every frame is a pure function of
//! (seed, sequence, frame index): deterministic, renderable in parallel, and it plays as video.

pub mod captions;
pub mod instruments;
mod noise;
mod raster;
pub mod render;
pub mod scene;
mod tissue;
mod write;

pub use write::{paper_sequences, write_dataset, WriteSummary};

use crate::data::endovis::Annotation;
use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Domain {
    /// EndoVis18-like: kidney + instruments 1–8, `seq_<n>/left_frames` layout.
    Source,
    /// TORS-like: oropharynx + instruments 6, 7, 9, 10, `<n>/resized_frames` layout.
    Target,
}

impl FromStr for Domain {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "source" | "sd" => Ok(Domain::Source),
            "target" | "td" => Ok(Domain::Target),
            _ => Err(format!("unknown domain {s:?} (source or target)")),
        }
    }
}

impl fmt::Display for Domain {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Domain::Source => "source",
            Domain::Target => "target",
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Jpeg { quality: u8 },
}

impl ImageFormat {
    pub fn extension(&self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg { .. } => "jpg",
        }
    }
}

#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub domain: Domain,
    pub width: u32,
    pub height: u32,
    pub seed: u64,
    /// Encoding used by [`write_dataset`].
    pub format: ImageFormat,
}

impl SynthConfig {
    /// 1280×1024 PNG, the EndoVis18 frame size.
    pub fn new(domain: Domain, seed: u64) -> SynthConfig {
        SynthConfig {
            domain,
            width: 1280,
            height: 1024,
            seed,
            format: ImageFormat::Png,
        }
    }
}

/// One generated frame with its ground truth.
#[derive(Debug, Clone)]
pub struct SynthFrame {
    pub image: RgbImage,
    /// Tissue first, then the visible instruments (SPEC §6.3 order).
    pub objects: Vec<Annotation>,
    pub caption: String,
}

/// A scripted sequence ready to render any of its frames.
pub struct SequenceRenderer {
    scene: scene::Scene,
    base: tissue::TissueBase,
    optics: render::Optics,
    noise: noise::Noise,
    frames: usize,
}

/// Seed of one sequence: mixes the run seed, the domain and the sequence index.
pub(crate) fn sequence_seed(cfg: &SynthConfig, seq_index: u32) -> u64 {
    let d = match cfg.domain {
        Domain::Source => 0x5eed_0001u64,
        Domain::Target => 0x5eed_0002u64,
    };
    let mut x = cfg.seed
        ^ d.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (seq_index as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x ^= x >> 31;
    x = x.wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 29)
}

impl SequenceRenderer {
    /// Script sequence `seq_index` for `frames` frames and render its tissue canvas.
    pub fn new(cfg: &SynthConfig, seq_index: u32, frames: usize) -> SequenceRenderer {
        let (w, h) = (cfg.width.max(32) as usize, cfg.height.max(32) as usize);
        let seed = sequence_seed(cfg, seq_index);
        let scene = scene::Scene::new(cfg.domain, w, h, frames, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0071_550e);
        let bw = w + 2 * scene.margin[0].ceil() as usize + 2;
        let bh = h + 2 * scene.margin[1].ceil() as usize + 2;
        let base = tissue::TissueBase::generate(cfg.domain, bw, bh, scene.scale, &mut rng);
        let optics = render::Optics::new(cfg.domain, w, h);
        SequenceRenderer {
            scene,
            base,
            optics,
            noise: noise::Noise::new(seed ^ 0xabc),
            frames,
        }
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Render frame `t` (any order; same output for the same seed).
    pub fn frame(&self, t: usize) -> SynthFrame {
        let r = render::render_frame(&self.scene, &self.base, &self.optics, &self.noise, t);
        let caption = captions::caption(&r.objects);
        SynthFrame {
            image: r.image,
            objects: r.objects,
            caption,
        }
    }
}

/// The frames of one sequence, in order.
pub fn render_sequence(
    cfg: &SynthConfig,
    seq_index: u32,
    frames: usize,
) -> impl Iterator<Item = SynthFrame> {
    let r = SequenceRenderer::new(cfg, seq_index, frames);
    (0..frames).map(move |t| r.frame(t))
}
