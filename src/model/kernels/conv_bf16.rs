//! bf16 convolution on Intel AMX: inputs and weights rounded to bf16, products accumulated in
//! f32 tiles (`TDPBF16PS`), bias + residual + ReLU fused in f32 on the way out. Opt-in
//! reduced precision (issue #8): its error against the f32 path is measured, not assumed
//! (`tests/fast_kernels.rs`, `surgscene bench model --dtype bf16`).
//!
//! One implicit GEMM serves every conv of both trunks, with no im2col. For an output pixel
//! and one kernel row `dy`, the taps `dx = 0..k` over all input channels are `k·Cin`
//! *consecutive* values of the padded NHWC input (at any stride), and the next output pixel's
//! run starts `stride·Cin` values later. So an A tile (16 output pixels × 32 K-values) is a
//! strided `TILELOADD` straight from the activation map. Each run is cut into 32-value chunks;
//! the last chunk reads a little past the run (into the next pixel, the border, or the map's
//! zero slack), and the matching weight rows are zero, so those values count for nothing.
//! That also covers the 3-channel stems (a 7×7 row is 21 values: one chunk) and Cin = 16.
//!
//! Work unit: two 16-pixel segments of output rows × two 16-channel output tiles = the four
//! f32 accumulator tiles; A and B tiles are reloaded per K step (the 2×2 pattern whose rate
//! `bench::peak` measures). Rows of the output are split across rayon tasks.

use candle_core::{bail, Result};
use rayon::prelude::*;

use super::amx::{self, f32_to_bf16, TileConfig};
use super::conv::{ConvWeights, SendPtr};
use super::epilogue::Epilogue;
use super::nhwc::PaddedNhwc;
use super::simd::simd_fn;

/// K values per A-tile row / B-tile pair-row group: 64 bytes of bf16.
const K_CHUNK: usize = 32;
/// Output channels per B/C tile: 64 bytes of f32.
const N_TILE: usize = 16;
/// Most output pixels per A/C tile.
const M_TILE: usize = 16;
/// bf16 elements of one B tile (16 rows × 32).
const B_TILE_LEN: usize = 16 * K_CHUNK;

/// A padded NHWC map rounded to bf16, with zero slack after it so the last chunk of the last
/// pixel can be read whole. Same geometry (and `offset`) as the f32 map it came from.
pub struct Bf16Map {
    data: Vec<u16>,
    batch: usize,
    h: usize,
    w: usize,
    c: usize,
    pad: usize,
}

impl Bf16Map {
    pub fn from_f32(x: &PaddedNhwc) -> Self {
        let mut data = vec![0u16; x.data.len() + K_CHUNK];
        const CHUNK: usize = 1 << 14;
        data[..x.data.len()].par_chunks_mut(CHUNK).zip(x.data.par_chunks(CHUNK)).for_each(|(d, s)| round_to_bf16(d, s));
        Self { data, batch: x.batch, h: x.h, w: x.w, c: x.c, pad: x.pad }
    }

    fn matches(&self, x: &PaddedNhwc) -> bool {
        (self.batch, self.h, self.w, self.c, self.pad) == (x.batch, x.h, x.w, x.c, x.pad) && self.data.len() == x.data.len() + K_CHUNK
    }
}

simd_fn! {
    fn round_to_bf16(dst: &mut [u16], src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d = f32_to_bf16(*s);
        }
    }
}

/// The weights as B tiles in the VNNI layout `TDPBF16PS` expects: per 16-channel output tile
/// `nt`, per kernel row `dy`, per K chunk `j`, one 16 × 32 tile whose row `r` holds, for each
/// output channel `n`, the pair of K values `2r, 2r + 1`.
#[derive(Clone, Debug)]
pub struct Bf16Tiles {
    tiles: Vec<u16>,
    /// K chunks per kernel row: ⌈k·Cin / 32⌉.
    chunks: usize,
}

impl Bf16Tiles {
    fn k_tiles(&self, k: usize) -> usize {
        k * self.chunks
    }
}

impl ConvWeights {
    /// Round the weights to bf16 AMX tiles, so `forward_bf16` can run. Fails (and changes
    /// nothing) where AMX is unavailable or the output channels are not a multiple of 16.
    pub fn enable_bf16(&mut self) -> Result<()> {
        if let Err(why) = amx::available() {
            bail!("bf16 convolution needs AMX: {why}");
        }
        if self.cout % N_TILE != 0 {
            bail!("bf16 convolution: {} output channels is not a multiple of {N_TILE}", self.cout);
        }
        let (k, cin, cout) = (self.k, self.cin, self.cout);
        let run = k * cin;
        let chunks = run.div_ceil(K_CHUNK);
        let n_tiles = cout / N_TILE;
        let mut tiles = vec![0u16; n_tiles * k * chunks * B_TILE_LEN];
        for nt in 0..n_tiles {
            for dy in 0..k {
                for j in 0..chunks {
                    let tile = &mut tiles[((nt * k + dy) * chunks + j) * B_TILE_LEN..][..B_TILE_LEN];
                    for e in 0..K_CHUNK {
                        let q = j * K_CHUNK + e;
                        if q >= run {
                            break;
                        }
                        let row = &self.w[(dy * run + q) * cout + nt * N_TILE..][..N_TILE];
                        for (n, &v) in row.iter().enumerate() {
                            tile[(e / 2) * 2 * N_TILE + n * 2 + (e % 2)] = f32_to_bf16(v);
                        }
                    }
                }
            }
        }
        self.bf16 = Some(Bf16Tiles { tiles, chunks });
        Ok(())
    }

    /// Back to f32 only (frees the tiles).
    pub fn disable_bf16(&mut self) {
        self.bf16 = None;
    }

    pub fn has_bf16(&self) -> bool {
        self.bf16.is_some()
    }

    /// `act(conv(x) + bias + residual)` with bf16 products: `xb` is `x` rounded
    /// (`Bf16Map::from_f32(x)`, shared by the convs that read the same map).
    pub fn forward_bf16(&self, x: &PaddedNhwc, xb: &Bf16Map, ep: Epilogue, out_pad: usize) -> Result<PaddedNhwc> {
        let Some(tiles) = &self.bf16 else { bail!("bf16 convolution: call enable_bf16 first") };
        if !xb.matches(x) {
            bail!("bf16 convolution: the bf16 map does not match the f32 input's geometry");
        }
        let mut out = self.output_for(x, ep, out_pad)?;
        self.run_tiles(tiles, x, xb, ep, &mut out);
        Ok(out)
    }

    fn run_tiles(&self, tiles: &Bf16Tiles, x: &PaddedNhwc, xb: &Bf16Map, ep: Epilogue, out: &mut PaddedNhwc) {
        let (oh, ow, cout, s, k) = (out.h, out.w, self.cout, self.stride, self.k);
        let off = x.pad - self.padding;
        let m_rows = ow.min(M_TILE);
        let segs_per_row = ow.div_ceil(m_rows);
        let rows_total = x.batch * oh;
        let threads = rayon::current_num_threads().max(1);
        let rows_per_task = rows_total.div_ceil(4 * threads).max(1);
        let n_tiles = cout / N_TILE;
        let k_tiles = tiles.k_tiles(k);
        let chunks = tiles.chunks;
        // Byte strides: between the A rows of neighbouring output pixels, and between kernel rows.
        let a_stride = s * self.cin * 2;
        let dy_step = x.wp() * self.cin;
        let xin = xb.data.as_ptr() as usize;
        let dst = SendPtr(out.data.as_mut_ptr());
        let bias = self.bias.as_deref();
        let (ohp, owp, op) = (out.hp(), out.wp(), out.pad);

        let mut cfg = TileConfig::new();
        for t in 0..4 {
            cfg.set(t, m_rows, N_TILE * 4);
        }
        cfg.set(4, m_rows, K_CHUNK * 2).set(5, m_rows, K_CHUNK * 2).set(6, K_CHUNK / 2, N_TILE * 4).set(7, K_CHUNK / 2, N_TILE * 4);

        (0..rows_total.div_ceil(rows_per_task)).into_par_iter().for_each(|task| {
            let r0 = task * rows_per_task;
            let r1 = (r0 + rows_per_task).min(rows_total);
            // (bf16 element offset of the segment's first A row at dy = 0, f32 offset of its
            // first output pixel) for every segment of this task's rows.
            let segs: Vec<(usize, usize)> = (r0..r1)
                .flat_map(|r| (0..segs_per_row).map(move |sg| (r, (sg * m_rows).min(ow - m_rows))))
                .map(|(r, ox0)| {
                    let (b, oy) = (r / oh, r % oh);
                    let a = ((b * x.hp() + oy * s + off) * x.wp() + ox0 * s + off) * self.cin;
                    let o = ((b * ohp + oy + op) * owp + ox0 + op) * cout;
                    (a, o)
                })
                .collect();
            let mut acc = [0f32; 4 * M_TILE * N_TILE];
            // SAFETY: AMX is available (checked in `enable_bf16`, which made `tiles`). A reads
            // stay inside `xb.data`: a run starts at a valid pixel and reads at most
            // `chunks·32 ≤ k·Cin + 31` values, within the map or its 32-value slack. B reads are
            // within `tiles`. Tile stores go to `acc`.
            unsafe {
                amx::load_config(&cfg);
                for nt in (0..n_tiles).step_by(2) {
                    let two_n = nt + 1 < n_tiles;
                    let b0 = tiles.tiles.as_ptr().add(nt * k_tiles * B_TILE_LEN);
                    let b1 = b0.add(k_tiles * B_TILE_LEN);
                    for pair in segs.chunks(2) {
                        let two_m = pair.len() == 2;
                        let a0 = (xin as *const u16).add(pair[0].0);
                        let a1 = (xin as *const u16).add(pair[pair.len() - 1].0);
                        amx::zero_accumulators();
                        for dy in 0..k {
                            for j in 0..chunks {
                                let ka = dy * dy_step + j * K_CHUNK;
                                let kb = (dy * chunks + j) * B_TILE_LEN;
                                amx::step(a0.add(ka), a1.add(ka), a_stride, b0.add(kb), b1.add(kb), two_m, two_n);
                            }
                        }
                        amx::store_accumulators(acc.as_mut_ptr());
                        for (si, &(_, o)) in pair.iter().enumerate() {
                            for q in 0..if two_n { 2 } else { 1 } {
                                let n0 = (nt + q) * N_TILE;
                                let len = (m_rows - 1) * cout + N_TILE;
                                // SAFETY: this task owns every pixel of its rows; the slice
                                // covers pixels o.. of this segment only.
                                let d = std::slice::from_raw_parts_mut(dst.at(o + n0), len);
                                let res = ep.residual.map(|rm| &rm.data[o + n0..o + n0 + len]);
                                let t = si * 2 + q;
                                store_tile(d, cout, &acc[t * M_TILE * N_TILE..(t + 1) * M_TILE * N_TILE], bias.map(|b| &b[n0..n0 + N_TILE]), res, ep.relu, m_rows);
                            }
                        }
                    }
                }
                amx::release();
            }
        });
    }
}

simd_fn! {
    /// One accumulator tile into the output: row `i` (pixel `i` of the segment) goes to
    /// `dst[i·stride..][..16]` as `act(acc + bias + res)`.
    #[allow(clippy::too_many_arguments)]
    fn store_tile(dst: &mut [f32], stride: usize, acc: &[f32], bias: Option<&[f32]>, res: Option<&[f32]>, relu: bool, rows: usize) {
        for i in 0..rows {
            let d = &mut dst[i * stride..i * stride + N_TILE];
            d.copy_from_slice(&acc[i * N_TILE..(i + 1) * N_TILE]);
            if let Some(b) = bias {
                for (v, b) in d.iter_mut().zip(b) {
                    *v += *b;
                }
            }
            if let Some(r) = res {
                for (v, r) in d.iter_mut().zip(&r[i * stride..i * stride + N_TILE]) {
                    *v += *r;
                }
            }
            if relu {
                for v in d.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
    }
}
