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
//! `bench::peak` measures). Rows of the output are split across rayon tasks, or output
//! channels where the weights outweigh the input map (`channel_split`). Within a task the
//! units run pixels outer when all the weight tiles fit in L2 (each input run is then read
//! once, and a pixel's channels are written together), channels outer otherwise. Each unit's
//! epilogue (bias, residual, ReLU, the bf16 rounding) runs one unit late: after the next
//! unit's K loop is issued, so the vector units work while the tile unit multiplies, instead
//! of the tile unit idling through every epilogue (docs/PERFORMANCE.md, log entry 45; it
//! replaces entry 26's prefetching of the next epilogue's lines, which cost more than it saved
//! once the epilogue overlapped). A conv with no epilogue at all — f32 output, no bias, residual
//! or ReLU: the paper crop variant's conv before its CBS depthwise — stores its tiles straight
//! into the output (log entry 56: −10 to −14 % on that variant's bf16 trunk).

use std::mem::MaybeUninit;

use candle_core::{bail, Result};
use rayon::prelude::*;

use super::amx::{self, bf16_to_f32, f32_to_bf16, TileConfig};
use super::buffers::BF16_MAPS;
use super::conv::{ConvWeights, SendPtr};
use super::epilogue::{Accumulate, Epilogue, Residual, ResidualRun};
use super::segments::{channel_split, Segment, SegmentPlan};
use super::nhwc::{fill_border, input_into_padded, PaddedNhwc, Unfilled};
use super::simd::simd_fn;

/// Weight tiles up to this size (half of a Sapphire Rapids core's L2) run pixels outer: each
/// segment pair's A tiles are loaded once for all output channels. Measured on the paper crop
/// variant (its 64- and 128-channel layers), six crops: 8–19 % faster (log entry 26).
const B_RESIDENT_BYTES: usize = 1 << 20;

/// K values per A-tile row / B-tile pair-row group: 64 bytes of bf16.
const K_CHUNK: usize = 32;
/// Output channels per B/C tile: 64 bytes of f32.
const N_TILE: usize = 16;
/// Most output pixels per A/C tile.
pub(super) const M_TILE: usize = 16;
/// bf16 elements of one B tile (16 rows × 32).
const B_TILE_LEN: usize = 16 * K_CHUNK;

/// bf16 values starting on a 64-byte boundary. A tile row is 64 bytes; from a plain `Vec`
/// (16-byte aligned: large blocks come from `mmap` at page + 16) every row of every B tile and
/// of every A tile with Cin ≥ 32 straddles two cache lines, which doubles the lines
/// `TILELOADD` touches (measured: `examples/conv_layers.rs`, docs/PERFORMANCE.md).
#[derive(Clone, Debug)]
struct AlignedBf16 {
    buf: Vec<u16>,
    /// Elements skipped at the front of `buf` to reach the boundary.
    start: usize,
    len: usize,
}

/// Back to the pool (`buffers`).
impl Drop for AlignedBf16 {
    fn drop(&mut self) {
        BF16_MAPS.give(std::mem::take(&mut self.buf));
    }
}

impl AlignedBf16 {
    const ALIGN: usize = 64;
    const ALIGN_ELEMS: usize = Self::ALIGN / std::mem::size_of::<u16>();

    fn zeros(len: usize) -> Self {
        let buf = BF16_MAPS.take_zeroed(len + Self::ALIGN_ELEMS, 0);
        let start = buf.as_ptr().align_offset(Self::ALIGN);
        debug_assert!(start < Self::ALIGN_ELEMS);
        Self { buf, start, len }
    }

    fn as_slice(&self) -> &[u16] {
        &self.buf[self.start..self.start + self.len]
    }

    fn as_mut_slice(&mut self) -> &mut [u16] {
        &mut self.buf[self.start..self.start + self.len]
    }

    fn as_ptr(&self) -> *const u16 {
        self.as_slice().as_ptr()
    }
}

/// Four 16 × 16 f32 accumulator tiles, stored on 64-byte lines.
#[repr(C, align(64))]
struct AccTiles([f32; 4 * M_TILE * N_TILE]);

/// A padded NHWC map rounded to bf16, with zero slack after it so the last chunk of the last
/// pixel can be read whole. Same geometry (and `offset`) as the f32 map it came from.
pub struct Bf16Map {
    data: AlignedBf16,
    batch: usize,
    h: usize,
    w: usize,
    c: usize,
    pad: usize,
}

impl Bf16Map {
    pub fn from_f32(x: &PaddedNhwc) -> Self {
        let mut map = Self::zeros(x.batch, x.h, x.w, x.c, x.pad);
        const CHUNK: usize = 1 << 14;
        map.data.as_mut_slice()[..x.data.len()].par_chunks_mut(CHUNK).zip(x.data.par_chunks(CHUNK)).for_each(|(d, s)| round_to_bf16(d, s));
        map
    }

    /// From a `[B, C, H, W]` tensor (f32, or u8 pixels as `PaddedNhwc::from_nchw` reads them),
    /// rounded: `from_f32(&PaddedNhwc::from_nchw(t, pad))` without the f32 map (the bf16 stems
    /// read only this).
    pub fn from_nchw(t: &candle_core::Tensor, pad: usize) -> Result<Self> {
        let (b, c, h, w) = t.dims4()?;
        let mut map = Self::zeros(b, h, w, c, pad);
        input_into_padded(t, pad, map.data.as_mut_slice(), f32_to_bf16)?;
        Ok(map)
    }

    /// All zero (border, interior and slack).
    pub(super) fn zeros(batch: usize, h: usize, w: usize, c: usize, pad: usize) -> Self {
        let len = batch * (h + 2 * pad) * (w + 2 * pad) * c;
        Self { data: AlignedBf16::zeros(len + K_CHUNK), batch, h, w, c, pad }
    }

    /// A map whose border and slack are zero and whose interior a kernel writes through
    /// `Unfilled::ptr` (no zero-fill pass over it first).
    pub(super) fn unfilled(batch: usize, h: usize, w: usize, c: usize, pad: usize) -> Unfilled<u16> {
        Unfilled::new(&BF16_MAPS, batch, h, w, c, pad, K_CHUNK, AlignedBf16::ALIGN, 0u16)
    }

    /// The map of [`Bf16Map::unfilled`] once written.
    ///
    /// # Safety
    /// Every interior value was written (`Unfilled::assume_filled`).
    pub(super) unsafe fn assume_filled(u: Unfilled<u16>, batch: usize, h: usize, w: usize, c: usize, pad: usize) -> Self {
        let (buf, start) = unsafe { u.assume_filled() };
        let len = buf.len() - start;
        Self { data: AlignedBf16 { buf, start, len }, batch, h, w, c, pad }
    }

    /// The rounded values in the f32 map's layout (border included), then the zero slack.
    pub fn values(&self) -> &[u16] {
        self.data.as_slice()
    }

    /// Where `values` start, for a kernel that writes the map in place.
    pub(super) fn as_mut_ptr(&mut self) -> *mut u16 {
        self.data.as_mut_slice().as_mut_ptr()
    }

    /// (batch, h, w, channels, border): the geometry of the f32 map it stands for.
    pub fn geometry(&self) -> (usize, usize, usize, usize, usize) {
        (self.batch, self.h, self.w, self.c, self.pad)
    }

    fn wp(&self) -> usize {
        self.w + 2 * self.pad
    }
}

/// Which maps a bf16 conv writes: the f32 output, its bf16 rounding (the next bf16 conv's
/// input, written from the same registers instead of by a second pass over the map), or both
/// (a block's output is also the next block's f32 residual).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16Outputs {
    F32,
    Bf16,
    Both,
}

impl Bf16Outputs {
    pub fn new(f32: bool, bf16: bool) -> Self {
        match (f32, bf16) {
            (_, false) => Self::F32,
            (false, true) => Self::Bf16,
            (true, true) => Self::Both,
        }
    }

    pub(super) fn f32(self) -> bool {
        self != Self::Bf16
    }

    pub(super) fn bf16(self) -> bool {
        self != Self::F32
    }
}

simd_fn! {
    /// `dst[i] = bf16(src[i])`, round to nearest even.
    fn round_to_bf16(dst: &mut [u16], src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d = f32_to_bf16(*s);
        }
    }
}

simd_fn! {
    /// [`round_to_bf16`] into values not written yet.
    pub(super) fn round_to_bf16_into(dst: &mut [MaybeUninit<u16>], src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            d.write(f32_to_bf16(*s));
        }
    }
}

/// The weights as B tiles in the VNNI layout `TDPBF16PS` expects: per 16-channel output tile
/// `nt`, per kernel row `dy`, per K chunk `j`, one 16 × 32 tile whose row `r` holds, for each
/// output channel `n`, the pair of K values `2r, 2r + 1`.
#[derive(Clone, Debug)]
pub struct Bf16Tiles {
    tiles: AlignedBf16,
    /// K chunks per kernel row: ⌈k·Cin / 32⌉.
    chunks: usize,
}

impl Bf16Tiles {
    fn k_tiles(&self, k: usize) -> usize {
        k * self.chunks
    }

    fn bytes(&self) -> usize {
        self.tiles.len * 2
    }
}

impl ConvWeights {
    /// Round the weights to bf16 AMX tiles, so `forward_bf16` can run. Fails (and changes
    /// nothing) where AMX is unavailable or the output channels are not a multiple of 16.
    pub fn enable_bf16(&mut self) -> Result<()> {
        if let Err(why) = amx::available() {
            bail!("bf16 convolution needs AMX: {why}");
        }
        if !self.cout.is_multiple_of(N_TILE) {
            bail!("bf16 convolution: {} output channels is not a multiple of {N_TILE}", self.cout);
        }
        let (k, cin, cout) = (self.k, self.cin, self.cout);
        let run = k * cin;
        let chunks = run.div_ceil(K_CHUNK);
        let n_tiles = cout / N_TILE;
        let mut packed = AlignedBf16::zeros(n_tiles * k * chunks * B_TILE_LEN);
        let tiles = packed.as_mut_slice();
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
        self.bf16 = Some(Bf16Tiles { tiles: packed, chunks });
        // In bf16 this conv runs on the tiles: the f32 panels would only hold memory (an f32
        // `forward` still works, on the GEMM path).
        self.direct = None;
        self.winograd = None;
        Ok(())
    }

    /// Back to f32 only (frees the tiles, packs the direct f32 kernel's panels again).
    pub fn disable_bf16(&mut self) {
        self.bf16 = None;
        if self.direct.is_none() {
            self.direct = self.pack_direct();
        }
        if self.winograd.is_none() {
            self.winograd = self.pack_winograd();
        }
    }

    pub fn has_bf16(&self) -> bool {
        self.bf16.is_some()
    }

    /// `act(conv(x) + bias + residual)` with bf16 products, from `xb`, the input rounded to
    /// bf16 (`Bf16Map::from_f32(x)`, or what the conv that wrote `x` gave; shared by the convs
    /// that read the same map). The f32 output.
    pub fn forward_bf16(&self, xb: &Bf16Map, ep: Epilogue, out_pad: usize) -> Result<PaddedNhwc> {
        Ok(self.forward_bf16_to(xb, ep, out_pad, Bf16Outputs::F32)?.0.expect("f32 output asked for"))
    }

    /// [`forward_bf16`](Self::forward_bf16) writing the maps `outputs` names; the bf16 one
    /// equals `Bf16Map::from_f32` of the f32 one, border and slack included.
    pub fn forward_bf16_to(&self, xb: &Bf16Map, ep: Epilogue, out_pad: usize, outputs: Bf16Outputs) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
        let tiles = self.bf16_tiles()?;
        let (batch, h, w, c, pad) = xb.geometry();
        let (oh, ow) = self.check_output(batch, h, w, c, pad, ep, out_pad)?;
        let cout = self.cout;
        // Only the borders are zeroed: the tiles write every interior value (next comment).
        let mut out = outputs.f32().then(|| PaddedNhwc::unfilled(batch, oh, ow, cout, out_pad));
        let mut rounded = outputs.bf16().then(|| Bf16Map::unfilled(batch, oh, ow, cout, out_pad));
        let dst = out.as_mut().map(|u| SendPtr(u.ptr()));
        let dst16 = rounded.as_mut().map(|u| SendPtr(u.ptr()));
        let plan = SegmentPlan::new(self, xb, (oh, ow, out_pad));
        self.run_tiles(tiles, xb, ep, Accumulate::No, &plan, dst, dst16);
        // SAFETY: `run_tiles` wrote every interior value of both maps: the plan's segments cover
        // every output pixel (`SegmentPlan::new`), and every channel (`cout` is a multiple of 16,
        // which `enable_bf16` checked, and the tile pairs cover all 16-channel tiles).
        let mut out = out.map(|u| unsafe { PaddedNhwc::assume_filled(u, batch, oh, ow, cout, out_pad) });
        let mut rounded = rounded.map(|u| unsafe { Bf16Map::assume_filled(u, batch, oh, ow, cout, out_pad) });
        if plan.flat {
            // The flat plan wrote junk on the side borders between rows: the next conv reads
            // them as padding.
            if let Some(o) = out.as_mut() {
                o.zero_border();
            }
            if let Some(r) = rounded.as_mut() {
                fill_border(r.data.as_mut_slice(), (batch, oh, ow, cout, out_pad), 0);
            }
        }
        Ok((out, rounded))
    }

    /// `act(conv(x) + bias + acc)` written over `acc`, a bf16 map of the output's geometry,
    /// which it returns: the bf16 trunk's residual add in place, as oneDNN's sum post-op does.
    /// The same bits as [`forward_bf16_to`](Self::forward_bf16_to) with `acc` as a bf16
    /// residual and a bf16 output, without a fresh map: where maps stream from L3 (layer 1 at
    /// 1280×1024, 10.5 MB), writing a new map costs a read of every line before it is written.
    pub fn forward_bf16_onto(&self, xb: &Bf16Map, relu: bool, mut acc: Bf16Map) -> Result<Bf16Map> {
        let tiles = self.bf16_tiles()?;
        let (batch, h, w, c, pad) = xb.geometry();
        let out_pad = acc.pad;
        let (oh, ow) = self.check_output(batch, h, w, c, pad, Epilogue { residual: Some(Residual::Bf16(&acc)), relu }, out_pad)?;
        let plan = SegmentPlan::new(self, xb, (oh, ow, out_pad));
        let dst16 = SendPtr(acc.as_mut_ptr());
        // The residual is read from `dst16` itself, each value just before it is overwritten
        // (`Accumulate::Onto`): no shared borrow of `acc` lives while the tiles write it.
        self.run_tiles(tiles, xb, Epilogue { residual: None, relu }, Accumulate::Onto, &plan, None, Some(dst16));
        if plan.flat {
            // As in `forward_bf16_to`: junk on the side borders between rows.
            fill_border(acc.data.as_mut_slice(), (batch, oh, ow, self.cout, out_pad), 0);
        }
        Ok(acc)
    }

    #[allow(clippy::too_many_arguments)]
    fn run_tiles(&self, tiles: &Bf16Tiles, x: &Bf16Map, ep: Epilogue, onto: Accumulate, plan: &SegmentPlan, dst: Option<SendPtr>, dst16: Option<SendPtr<u16>>) {
        let threads = rayon::current_num_threads().max(1);
        let n_tiles = self.cout / N_TILE;
        if let Some(ranges) = channel_split(n_tiles, tiles.bytes(), x.values().len() * 2, 4 * threads) {
            ranges.into_par_iter().for_each(|nts| {
                // SAFETY: the tasks write disjoint output channels (`channel_split`) of every
                // pixel; otherwise as below.
                unsafe { self.run_segments(tiles, x, ep, onto, plan.rows, &plan.segments, nts, dst, dst16) }
            });
            return;
        }
        plan.tasks(4 * threads).into_par_iter().for_each(|segs| {
            // SAFETY: the plan's tasks write disjoint pixels of both maps (`SegmentPlan::tasks`),
            // whose interiors `dst` / `dst16` point at; `tiles` was made by `enable_bf16`, which
            // checked AMX.
            unsafe { self.run_segments(tiles, x, ep, onto, plan.rows, segs, 0..n_tiles, dst, dst16) }
        });
    }

    /// Output rows `rows` of image `b` of the border-1 output map `plan` was made for (`(oh, ow)`
    /// interior pixels), through the plan's segments that cover them, into `scratch`: a window
    /// of that map's padded rows from padded row `top` on (`SegmentPlan::rows_in_window`).
    ///
    /// # Safety
    /// `tiles` are this conv's (`bf16_tiles`), and `plan` was made for this conv and `xb`.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn run_rows_into(
        &self,
        tiles: &Bf16Tiles,
        xb: &Bf16Map,
        ep: Epilogue,
        plan: &SegmentPlan,
        b: usize,
        rows: std::ops::Range<usize>,
        (oh, ow): (usize, usize),
        top: isize,
        scratch: &mut [f32],
    ) {
        let (segs, base) = plan.rows_in_window(self.cout, b, rows, (oh, ow), top, scratch.len());
        if segs.is_empty() {
            return;
        }
        let window = SendPtr(scratch.as_mut_ptr().wrapping_offset(-base));
        // SAFETY: the caller's conditions, and every chosen segment writes inside `scratch`
        // (`rows_in_window` asserts it), which this call holds exclusively.
        unsafe { self.run_segments(tiles, xb, ep, Accumulate::No, plan.rows, segs, 0..self.cout / N_TILE, Some(window), None) };
    }

    /// The bf16 weight tiles, or an error naming what is missing.
    pub(super) fn bf16_tiles(&self) -> Result<&Bf16Tiles> {
        self.bf16.as_ref().ok_or_else(|| candle_core::Error::Msg("bf16 convolution: call enable_bf16 first".into()))
    }

    /// The segments `segs` (an even number, or all of a plan's last ones) on this thread, for
    /// the 16-channel output tiles `nts` (an even start), into `dst` / `dst16` at each segment's
    /// output offset.
    ///
    /// # Safety
    /// AMX is available (`tiles` came from `enable_bf16`); `x` is the map the segments were
    /// planned for; `nts` lies within the conv's tiles; every output offset of every segment
    /// (`o .. o + (rows - 1)·cout + cout`) lies inside the memory `dst` / `dst16` address, and
    /// no other thread writes those pixels' channels of `nts` now. With `Accumulate::Onto`,
    /// `dst16` is given, `dst` and `ep.residual` are not, and the values `dst16` addresses are
    /// initialised.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn run_segments(&self, tiles: &Bf16Tiles, x: &Bf16Map, ep: Epilogue, onto: Accumulate, m_rows: usize, segs: &[Segment], nts: std::ops::Range<usize>, dst: Option<SendPtr>, dst16: Option<SendPtr<u16>>) {
        debug_assert!(onto == Accumulate::No || (dst.is_none() && dst16.is_some() && ep.residual.is_none()));
        let (cout, s, k) = (self.cout, self.stride, self.k);
        let k_tiles = tiles.k_tiles(k);
        let chunks = tiles.chunks;
        // Byte strides: between the A rows of neighbouring output pixels, and between kernel rows.
        let a_stride = s * self.cin * 2;
        let dy_step = x.wp() * self.cin;
        let xin = x.data.as_ptr();
        let bias = self.bias.as_deref();

        let mut cfg = TileConfig::new();
        for t in 0..4 {
            cfg.set(t, m_rows, N_TILE * 4);
        }
        cfg.set(4, m_rows, K_CHUNK * 2).set(5, m_rows, K_CHUNK * 2).set(6, K_CHUNK / 2, N_TILE * 4).set(7, K_CHUNK / 2, N_TILE * 4);

        let pixels_outer = nts.len() * k_tiles * B_TILE_LEN * 2 <= B_RESIDENT_BYTES;
        // This call's work units in order: (first of its two N tiles, its segment pair).
        let items: Vec<(usize, &[Segment])> = if pixels_outer {
            segs.chunks(2).flat_map(|p| nts.clone().step_by(2).map(move |nt| (nt, p))).collect()
        } else {
            nts.clone().step_by(2).flat_map(|nt| segs.chunks(2).map(move |p| (nt, p))).collect()
        };
        // An f32 output with nothing to add or clamp (the CBS conv before its depthwise): the
        // tiles are stored straight into the map, with no epilogue pass (log entry 56).
        let plain = bias.is_none() && ep.residual.is_none() && !ep.relu && dst16.is_none();
        let plain_dst = dst.filter(|_| plain);
        // Two sets of accumulators: one unit's, stored for its deferred epilogue, and the next's.
        let mut acc = [AccTiles([0f32; 4 * M_TILE * N_TILE]), AccTiles([0f32; 4 * M_TILE * N_TILE])];
        // The epilogue of one unit: its accumulators (in `acc`) + bias (+ residual), ReLU, into
        // the maps.
        let finish = |nt: usize, pair: &[Segment], acc: &AccTiles| {
            let two_n = nt + 1 < nts.end;
            for (si, &Segment { o, redone, .. }) in pair.iter().enumerate() {
                // Onto the output, pixels the segment before wrote already hold their sum.
                let first = if onto == Accumulate::Onto { redone } else { 0 };
                for q in 0..if two_n { 2 } else { 1 } {
                    let n0 = (nt + q) * N_TILE;
                    let len = (m_rows - 1) * cout + N_TILE;
                    // SAFETY: the pixels o.. of this segment are this call's alone and
                    // inside the maps (this function's contract).
                    let d = dst.map(|p| unsafe { std::slice::from_raw_parts_mut(p.at(o + n0).cast::<MaybeUninit<f32>>(), len) });
                    let d16 = dst16.map(|p| unsafe { std::slice::from_raw_parts_mut(p.at(o + n0).cast::<MaybeUninit<u16>>(), len) });
                    let res = ep.residual.map(|r| r.run(o + n0, len));
                    let t = si * 2 + q;
                    store_tile(d, d16, cout, &acc.0[t * M_TILE * N_TILE..(t + 1) * M_TILE * N_TILE], bias.map(|b| &b[n0..n0 + N_TILE]), res, onto, ep.relu, first..m_rows);
                }
            }
        };
        // SAFETY: AMX is available (this function's contract). A reads stay inside `x.data`: a
        // run starts at a pixel of the map (an output pixel's window, or in the flat plan a
        // border pixel between two rows' windows) and reads at most `chunks·32 ≤ k·Cin + 31`
        // values, within the map or its 32-value slack. B reads are within `tiles`. Tile stores
        // go to `acc`.
        unsafe {
            amx::load_config(&cfg);
            for (w, &(nt, pair)) in items.iter().enumerate() {
                let two_n = nt + 1 < nts.end;
                let b0 = tiles.tiles.as_ptr().add(nt * k_tiles * B_TILE_LEN);
                let b1 = b0.add(k_tiles * B_TILE_LEN);
                let two_m = pair.len() == 2;
                let a0 = xin.add(pair[0].a);
                let a1 = xin.add(pair[pair.len() - 1].a);
                amx::zero_accumulators();
                for dy in 0..k {
                    for j in 0..chunks {
                        let ka = dy * dy_step + j * K_CHUNK;
                        let kb = (dy * chunks + j) * B_TILE_LEN;
                        amx::step(a0.add(ka), a1.add(ka), a_stride, b0.add(kb), b1.add(kb), two_m, two_n);
                    }
                }
                if let Some(d) = plain_dst {
                    for (si, seg) in pair.iter().enumerate() {
                        for q in 0..if two_n { 2 } else { 1 } {
                            amx::store_accumulator(si * 2 + q, d.at(seg.o + (nt + q) * N_TILE), cout * 4);
                        }
                    }
                    continue;
                }
                // While the tile unit works through this unit's products, the vector units run
                // the previous unit's epilogue (unit w's accumulators go to `acc[w % 2]`).
                if w > 0 {
                    let (pnt, ppair) = items[w - 1];
                    finish(pnt, ppair, &acc[(w - 1) % 2]);
                }
                amx::store_accumulators(acc[w % 2].0.as_mut_ptr());
            }
            if let (Some(&(nt, pair)), None) = (items.last(), plain_dst) {
                finish(nt, pair, &acc[(items.len() - 1) % 2]);
            }
            amx::release();
        }
    }
}

/// In a window of a border-1 map's padded rows (`scratch`, padded row `top` at scratch row
/// `margin`), zero what the next pass reads as padding in the `count` rows from `top`: the side
/// columns (the flat plan writes junk there) and whole rows above or below the image
/// (`(oh, ow)` interior pixels of `cout` channels).
pub(super) fn zero_window_padding(scratch: &mut [f32], (oh, ow, cout): (usize, usize, usize), margin: usize, top: usize, count: usize) {
    let row_len = (ow + 2) * cout;
    for (i, row) in scratch.chunks_exact_mut(row_len).skip(margin).take(count).enumerate() {
        let padded = top + i;
        if padded == 0 || padded == oh + 1 {
            row.fill(0.0);
        } else {
            row[..cout].fill(0.0);
            row[row_len - cout..].fill(0.0);
        }
    }
}

/// The tasks of a banded pass over `rows` output rows of each of `batch` images: `(image, first
/// row, end row)` strips, at most ⌈rows / min_rows⌉ per image, about four per thread in all, so both
/// threads stay busy while each strip's first band is the only one that recomputes a row.
pub(super) fn strip_tasks(batch: usize, rows: usize, min_rows: usize) -> Vec<(usize, usize, usize)> {
    strip_tasks_for(batch, rows, min_rows, rayon::current_num_threads().max(1))
}

/// [`strip_tasks`] for a pool of `threads` (at least 1: `strip_tasks` passes `.max(1)`).
fn strip_tasks_for(batch: usize, rows: usize, min_rows: usize, threads: usize) -> Vec<(usize, usize, usize)> {
    let mut strips = (4 * threads).div_ceil(batch).min(rows.div_ceil(min_rows)).max(1);
    // Whole rounds of tasks where the count allows: one crop's 112 rows in 7 strips gave one of
    // two threads 4 of them, and each layer-2 unit took 14 % longer than its work (log entry 64).
    let total = batch * strips;
    if total > threads && !total.is_multiple_of(threads) {
        let fewer = total / threads * threads / batch;
        if fewer >= 1 && (batch * fewer).is_multiple_of(threads) {
            strips = fewer;
        }
    }
    let per_strip = rows.div_ceil(strips);
    (0..batch).flat_map(|b| (0..rows).step_by(per_strip).map(move |s0| (b, s0, (s0 + per_strip).min(rows)))).collect()
}

simd_fn! {
    /// One accumulator tile into the output: row `i` (pixel `i` of the segment, for `i` in
    /// `rows`) is `act(acc + bias + res)`, written to `dst[i·stride..][..16]` and rounded to
    /// `dst16` at the same place (each where given; the maps' interiors are not initialised
    /// before). With `Accumulate::Onto` the residual is the bf16 value `dst16` holds there.
    #[allow(clippy::too_many_arguments)]
    fn store_tile(dst: Option<&mut [MaybeUninit<f32>]>, dst16: Option<&mut [MaybeUninit<u16>]>, stride: usize, acc: &[f32], bias: Option<&[f32]>, res: Option<ResidualRun>, onto: Accumulate, relu: bool, rows: std::ops::Range<usize>) {
        // Rows as fixed-size arrays: each step below is one vector operation with the row in a
        // register. Over slices of run-time length the bias went through a 4-wide loop and the
        // row through the stack between steps (log entry 45).
        let (mut dst, mut dst16) = (dst, dst16);
        let bias: Option<&[f32; N_TILE]> = bias.map(|b| b[..N_TILE].try_into().expect("16 biases"));
        for i in rows {
            let mut v: [f32; N_TILE] = acc[i * N_TILE..][..N_TILE].try_into().expect("16 accumulators");
            if let Some(b) = bias {
                for k in 0..N_TILE {
                    v[k] += b[k];
                }
            }
            if let Some(r) = res {
                let r: [f32; N_TILE] = r.load(i * stride);
                for k in 0..N_TILE {
                    v[k] += r[k];
                }
            }
            if onto == Accumulate::Onto {
                let d16: &[MaybeUninit<u16>; N_TILE] = (&dst16.as_deref().expect("onto a bf16 map")[i * stride..][..N_TILE]).try_into().expect("16 values");
                for k in 0..N_TILE {
                    // SAFETY: onto an initialised map (`run_segments`' contract).
                    v[k] += bf16_to_f32(unsafe { d16[k].assume_init() });
                }
            }
            if relu {
                for vk in v.iter_mut() {
                    *vk = vk.max(0.0);
                }
            }
            if let Some(d) = dst.as_deref_mut() {
                let d: &mut [MaybeUninit<f32>; N_TILE] = (&mut d[i * stride..][..N_TILE]).try_into().expect("16 outputs");
                for k in 0..N_TILE {
                    d[k].write(v[k]);
                }
            }
            if let Some(d16) = dst16.as_deref_mut() {
                let d16: &mut [MaybeUninit<u16>; N_TILE] = (&mut d16[i * stride..][..N_TILE]).try_into().expect("16 outputs");
                for k in 0..N_TILE {
                    d16[k].write(f32_to_bf16(v[k]));
                }
            }
        }
    }
}

#[cfg(test)]
mod strip_tests {
    use super::strip_tasks_for;

    /// Every row of every image in exactly one strip, at most ⌈rows / min_rows⌉ strips per
    /// image, and whole rounds of tasks for the pool where the count allows.
    #[test]
    fn strips_cover_every_row_once_in_whole_rounds() {
        for (batch, rows, min_rows, threads, rounds) in [(1, 112, 16, 2, true), (1, 224, 16, 2, true), (3, 224, 16, 2, true), (6, 56, 16, 2, true), (1, 28, 16, 2, true), (1, 20, 16, 2, true), (1, 12, 16, 2, false), (5, 100, 16, 4, true), (1, 7, 16, 2, false)] {
            let tasks = strip_tasks_for(batch, rows, min_rows, threads);
            let case = format!("{batch} × {rows} rows, {threads} threads: {tasks:?}");
            let mut next = vec![0; batch];
            for &(b, s0, s1) in &tasks {
                assert!(s0 == next[b] && s1 > s0, "{case}");
                next[b] = s1;
            }
            assert!(next.iter().all(|&n| n == rows), "{case}");
            assert!(tasks.len() <= batch * rows.div_ceil(min_rows), "{case}: more strips than ⌈rows / min_rows⌉ per image");
            assert_eq!(tasks.len().is_multiple_of(threads), rounds, "{case}");
        }
    }
}
