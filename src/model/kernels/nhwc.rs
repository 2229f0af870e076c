//! The activation layout of the fast inference path: a batch of NHWC maps, each with a zero
//! border of `pad` pixels stored in place. Convs read their padding from that border instead
//! of copying into a padded buffer, and each stage writes its output straight into the next
//! stage's padded layout, so nothing is copied between stages.

use candle_core::{Device, Result, Tensor};
use rayon::prelude::*;

#[derive(Clone, Debug)]
pub struct PaddedNhwc {
    /// `[batch, h + 2·pad, w + 2·pad, c]`, row-major; the border is zero.
    pub data: Vec<f32>,
    pub batch: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub pad: usize,
}

impl PaddedNhwc {
    /// Zero-filled on all threads: `vec![0.0; n]` memsets recycled heap memory on one thread,
    /// which for a multi-MB map cost as much as the conv that fills it (perf, issue #8).
    pub fn zeros(batch: usize, h: usize, w: usize, c: usize, pad: usize) -> Self {
        let len = batch * (h + 2 * pad) * (w + 2 * pad) * c;
        let mut data: Vec<f32> = Vec::with_capacity(len);
        data.spare_capacity_mut()[..len].par_chunks_mut(1 << 15).for_each(|chunk| {
            for v in chunk {
                v.write(0.0);
            }
        });
        // SAFETY: all `len` elements were initialised just above.
        unsafe { data.set_len(len) };
        Self { data, batch, h, w, c, pad }
    }

    /// Padded height.
    pub fn hp(&self) -> usize {
        self.h + 2 * self.pad
    }

    /// Padded width.
    pub fn wp(&self) -> usize {
        self.w + 2 * self.pad
    }

    /// Floats per image (padded).
    pub fn image_len(&self) -> usize {
        self.hp() * self.wp() * self.c
    }

    /// Offset of pixel (y, x) of image `b` in padded coordinates (the border is at 0..pad).
    pub fn offset(&self, b: usize, y: usize, x: usize) -> usize {
        ((b * self.hp() + y) * self.wp() + x) * self.c
    }

    /// Same batch, size, channels and padding: the condition for adding one map to another
    /// element by element in the flat layout.
    pub fn same_geometry(&self, other: &PaddedNhwc) -> bool {
        (self.batch, self.h, self.w, self.c, self.pad) == (other.batch, other.h, other.w, other.c, other.pad)
    }

    /// From a contiguous-or-not `[B, C, H, W]` f32 tensor (the one layout change at the start).
    pub fn from_nchw(t: &Tensor, pad: usize) -> Result<Self> {
        let (b, c, h, w) = t.dims4()?;
        // NHWC on candle's side, then one parallel copy into the padded rows.
        let src = t.permute((0, 2, 3, 1))?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut out = Self::zeros(b, h, w, c, pad);
        let (wp, row) = (out.wp(), w * c);
        let hp = out.hp();
        out.data.par_chunks_mut(wp * c).enumerate().for_each(|(r, dst)| {
            let (img, y) = (r / hp, r % hp);
            if y < pad || y >= pad + h {
                return;
            }
            let s = ((img * h) + (y - pad)) * row;
            dst[pad * c..pad * c + row].copy_from_slice(&src[s..s + row]);
        });
        Ok(out)
    }

    /// The valid pixels as a `[B, C, H, W]` tensor (the one layout change at the end).
    pub fn to_nchw(&self, device: &Device) -> Result<Tensor> {
        let (b, h, w, c) = (self.batch, self.h, self.w, self.c);
        let mut v = vec![0f32; b * c * h * w];
        v.par_chunks_mut(h * w).enumerate().for_each(|(bc, dst)| {
            let (img, ch) = (bc / c, bc % c);
            for y in 0..h {
                let o = self.offset(img, y + self.pad, self.pad);
                for x in 0..w {
                    dst[y * w + x] = self.data[o + x * c + ch];
                }
            }
        });
        Tensor::from_vec(v, (b, c, h, w), device)
    }

    /// Zero the border of every image: stages that compute over the flat padded grid leave
    /// junk there.
    pub fn zero_border(&mut self) {
        let (hp, wp, c, pad, h, w) = (self.hp(), self.wp(), self.c, self.pad, self.h, self.w);
        if pad == 0 {
            return;
        }
        self.data.par_chunks_mut(wp * c).enumerate().for_each(|(r, row)| {
            let y = r % hp;
            if y < pad || y >= pad + h {
                row.fill(0.0);
            } else {
                row[..pad * c].fill(0.0);
                row[(pad + w) * c..].fill(0.0);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nchw_round_trip_keeps_values_and_a_zero_border() {
        let t = Tensor::rand(-1f32, 1f32, (2, 5, 4, 7), &Device::Cpu).unwrap();
        let p = PaddedNhwc::from_nchw(&t, 2).unwrap();
        assert_eq!((p.hp(), p.wp()), (8, 11));
        let border_sum: f32 = (0..2)
            .flat_map(|b| (0..8).flat_map(move |y| (0..11).map(move |x| (b, y, x))))
            .filter(|&(_, y, x)| !(2..6).contains(&y) || !(2..9).contains(&x))
            .map(|(b, y, x)| p.data[p.offset(b, y, x)..p.offset(b, y, x) + 5].iter().map(|v| v.abs()).sum::<f32>())
            .sum();
        assert_eq!(border_sum, 0.0);
        let back = p.to_nchw(&Device::Cpu).unwrap();
        let d = (back - &t).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(d, 0.0);
    }
}
