//! The two-view augmentation of CICL (SPEC §3.2): horizontal flip (p 0.5) and colour jitter
//! (brightness/contrast/saturation 0.4, hue 0.1, applied with p 0.8), on [0, 1] tensors.
//! Deviation (documented): the jitter components are applied in a fixed order, and hue is
//! rotated in YIQ space rather than HSV.

use candle_core::{Result, Tensor};
use rand::Rng;

/// Flip `[N, 3, H, W]` along W.
pub fn hflip(x: &Tensor) -> Result<Tensor> {
    let w = x.dim(3)?;
    let idx: Vec<u32> = (0..w as u32).rev().collect();
    x.index_select(&Tensor::new(idx.as_slice(), x.device())?, 3)
}

/// Mirror inclusive boxes of a `width`-wide frame.
pub fn flip_boxes(boxes: &[[i64; 4]], width: u32) -> Vec<[i64; 4]> {
    let w = width as i64 - 1;
    boxes.iter().map(|b| [w - b[2], b[1], w - b[0], b[3]]).collect()
}

fn gray(x: &Tensor) -> Result<Tensor> {
    let r = x.narrow(1, 0, 1)?;
    let g = x.narrow(1, 1, 1)?;
    let b = x.narrow(1, 2, 1)?;
    (r * 0.299)? + (g * 0.587)? + (b * 0.114)?
}

/// Colour jitter with factors drawn from `rng`.
pub fn color_jitter(x: &Tensor, rng: &mut impl Rng) -> Result<Tensor> {
    let b = rng.random_range(0.6..=1.4);
    let c = rng.random_range(0.6..=1.4);
    let s = rng.random_range(0.6..=1.4);
    let h: f64 = rng.random_range(-0.1..=0.1);
    let x = (x * b)?.clamp(0.0, 1.0)?;
    let mean = gray(&x)?.mean_all()?;
    let x = x.broadcast_sub(&mean)?.affine(c, 0.0)?.broadcast_add(&mean)?.clamp(0.0, 1.0)?;
    let g = gray(&x)?;
    let x = x.broadcast_sub(&g)?.affine(s, 0.0)?.broadcast_add(&g)?.clamp(0.0, 1.0)?;
    // Hue: rotate the chroma (I, Q) plane by 2π·h.
    let (r, gg, bb) = (x.narrow(1, 0, 1)?, x.narrow(1, 1, 1)?, x.narrow(1, 2, 1)?);
    let y = ((&r * 0.299)? + (&gg * 0.587)? + (&bb * 0.114)?)?;
    let i = ((&r * 0.596)? - (&gg * 0.274)? - (&bb * 0.322)?)?;
    let q = ((&r * 0.211)? - (&gg * 0.523)? + (&bb * 0.312)?)?;
    let (sn, cs) = (2.0 * std::f64::consts::PI * h).sin_cos();
    let i2 = ((&i * cs)? - (&q * sn)?)?;
    let q2 = ((&i * sn)? + (&q * cs)?)?;
    let r = ((&y + (&i2 * 0.956)?)? + (&q2 * 0.621)?)?;
    let gg = ((&y - (&i2 * 0.272)?)? - (&q2 * 0.647)?)?;
    let bb = ((&y - (&i2 * 1.106)?)? + (&q2 * 1.703)?)?;
    Tensor::cat(&[&r, &gg, &bb], 1)?.clamp(0.0, 1.0)
}

/// One augmented view: returns the input and the (possibly mirrored) boxes.
pub fn view(x: &Tensor, boxes: &[[i64; 4]], frame_width: u32, per_crop: bool, rng: &mut impl Rng) -> Result<(Tensor, Vec<[i64; 4]>)> {
    let (mut x, mut bx) = (x.clone(), boxes.to_vec());
    if rng.random_bool(0.5) {
        x = hflip(&x)?;
        if !per_crop {
            bx = flip_boxes(boxes, frame_width);
        }
    }
    if rng.random_bool(0.8) {
        x = color_jitter(&x, rng)?;
    }
    Ok((x, bx))
}
