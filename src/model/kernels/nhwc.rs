//! The activation layout of the fast inference path: a batch of NHWC maps, each with a zero
//! border of `pad` pixels stored in place. Convs read their padding from that border instead
//! of copying into a padded buffer, and each stage writes its output straight into the next
//! stage's padded layout, so nothing is copied between stages.

use candle_core::{Device, Result, Tensor};

use super::buffers::{BufferPool, F32_MAPS};
use crate::model::extractor::unit_value;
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

/// Back to the pool: the next map of this size is already mapped (`buffers`).
impl Drop for PaddedNhwc {
    fn drop(&mut self) {
        F32_MAPS.give(std::mem::take(&mut self.data));
    }
}

impl PaddedNhwc {
    /// Zero-filled on all threads: `vec![0.0; n]` memsets recycled heap memory on one thread,
    /// which for a multi-MB map cost as much as the conv that fills it (perf, issue #8).
    pub fn zeros(batch: usize, h: usize, w: usize, c: usize, pad: usize) -> Self {
        let len = batch * (h + 2 * pad) * (w + 2 * pad) * c;
        Self { data: F32_MAPS.take_zeroed(len, 0.0), batch, h, w, c, pad }
    }

    /// A map whose border is zero and whose interior a kernel writes through `Unfilled::ptr`
    /// (no zero-fill pass over it first).
    pub(crate) fn unfilled(batch: usize, h: usize, w: usize, c: usize, pad: usize) -> Unfilled<f32> {
        Unfilled::new(&F32_MAPS, batch, h, w, c, pad, 0, std::mem::align_of::<f32>(), 0.0)
    }

    /// The map of [`PaddedNhwc::unfilled`] once written.
    ///
    /// # Safety
    /// Every interior value was written (`Unfilled::assume_filled`).
    pub(crate) unsafe fn assume_filled(u: Unfilled<f32>, batch: usize, h: usize, w: usize, c: usize, pad: usize) -> Self {
        let (data, start) = unsafe { u.assume_filled() };
        debug_assert_eq!(start, 0, "f32 maps start at their allocation");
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

    /// From a contiguous-or-not `[B, C, H, W]` tensor (the one layout change at the start): f32
    /// values, or the model's input as u8 pixels, read as `extractor::unit_value` of each.
    pub fn from_nchw(t: &Tensor, pad: usize) -> Result<Self> {
        let (b, c, h, w) = t.dims4()?;
        let mut out = Self::zeros(b, h, w, c, pad);
        input_into_padded(t, pad, &mut out.data, |v| v)?;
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

    /// The interior pixels as rows `[B·H·W, C]` (NHWC without the border): RoIAlign's operand,
    /// which the NCHW map would only be transposed back into.
    pub fn to_rows(&self, device: &Device) -> Result<Tensor> {
        let (b, h, w, c) = (self.batch, self.h, self.w, self.c);
        let mut v = Vec::with_capacity(b * h * w * c);
        for img in 0..b {
            for y in 0..h {
                let o = self.offset(img, y + self.pad, self.pad);
                v.extend_from_slice(&self.data[o..o + w * c]);
            }
        }
        Tensor::from_vec(v, (b * h * w, c), device)
    }

    /// Zero the border of every image: stages that compute over the flat padded grid leave
    /// junk there.
    pub fn zero_border(&mut self) {
        fill_border(&mut self.data, (self.batch, self.h, self.w, self.c, self.pad), 0.0);
    }
}

/// The f32 values of a `[B, C, H, W]` tensor as `f` reads them: a slice and the strides of
/// the four axes in it. Borrowed from the tensor's CPU storage in whatever layout it has (the
/// model's input is a `permute` view of HWC pixels); other dtypes or devices are copied once.
pub(crate) fn with_nchw_values<R>(t: &Tensor, f: impl FnOnce(&[f32], [usize; 4]) -> R) -> Result<R> {
    if t.dtype() == candle_core::DType::F32 {
        let (storage, layout) = t.storage_and_layout();
        if let candle_core::Storage::Cpu(cpu) = &*storage {
            let strides: [usize; 4] = layout.stride().try_into().map_err(|_| candle_core::Error::Msg("expected a 4-d tensor".into()))?;
            return Ok(f(&cpu.as_slice::<f32>()?[layout.start_offset()..], strides));
        }
    }
    let (_, c, h, w) = t.dims4()?;
    let v = t.to_dtype(candle_core::DType::F32)?.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(f(&v, [c * h * w, h * w, w, 1]))
}

/// A `[B, C, H, W]` input — f32 values, or the model's input as u8 pixels, each read as
/// `extractor::unit_value` — into the interior of the zero-bordered padded NHWC `dst` of its
/// geometry, through `convert`.
pub(crate) fn input_into_padded<E: Send>(t: &Tensor, pad: usize, dst: &mut [E], convert: impl Fn(f32) -> E + Sync) -> Result<()> {
    let dims = t.dims4()?;
    if let Some(done) = with_nchw_pixels(t, |src, st| nchw_into_padded(src, st, dims, pad, dst, |p| convert(unit_value(p)))) {
        return done;
    }
    with_nchw_values(t, |src, st| nchw_into_padded(src, st, dims, pad, dst, &convert))
}

/// The bytes of a u8 `[B, C, H, W]` tensor in the CPU's memory as `f` reads them (a slice and
/// the strides of the four axes); None for any other tensor.
fn with_nchw_pixels<R>(t: &Tensor, f: impl FnOnce(&[u8], [usize; 4]) -> R) -> Option<Result<R>> {
    if t.dtype() != candle_core::DType::U8 {
        return None;
    }
    let (storage, layout) = t.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else { return None };
    let strides: Result<[usize; 4]> = layout.stride().try_into().map_err(|_| candle_core::Error::Msg("expected a 4-d tensor".into()));
    Some(strides.and_then(|st| Ok(f(&cpu.as_slice::<u8>()?[layout.start_offset()..], st))))
}

/// The `[B, C, H, W]` values `src` (axis strides `st`) into the interior of a zero-bordered
/// padded NHWC buffer `dst` of that geometry, through `convert`: one pass, output rows in
/// parallel. From the model's input, a view of HWC pixels, each row is one straight run;
/// other layouts are gathered value by value. It replaced candle's `permute(0, 2, 3, 1)` +
/// `contiguous` + `to_vec1` + a copy into the border: three passes where the view was already
/// HWC, and for a contiguous NCHW tensor a strided copy of 4.4 ms at 640×512 and 29 ms at
/// 1280×1024 (log entry 50).
pub(crate) fn nchw_into_padded<S: Copy + Sync, E: Send>(src: &[S], st: [usize; 4], (b, c, h, w): (usize, usize, usize, usize), pad: usize, dst: &mut [E], convert: impl Fn(S) -> E + Sync) {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    let last = (b.max(1) - 1) * st[0] + (c.max(1) - 1) * st[1] + (h.max(1) - 1) * st[2] + (w.max(1) - 1) * st[3];
    assert!(b * c * h * w == 0 || src.len() > last, "nchw_into_padded: source too short");
    assert!(dst.len() >= b * hp * wp * c, "nchw_into_padded: destination too short");
    let hwc_rows = st[1] == 1 && st[3] == c;
    dst[..b * hp * wp * c].par_chunks_mut(wp * c).enumerate().for_each(|(r, row)| {
        let (img, y) = (r / hp, r % hp);
        if y < pad || y >= pad + h {
            return;
        }
        let base = img * st[0] + (y - pad) * st[2];
        let row = &mut row[pad * c..(pad + w) * c];
        if hwc_rows {
            for (d, &v) in row.iter_mut().zip(&src[base..base + w * c]) {
                *d = convert(v);
            }
        } else {
            for (x, px) in row.chunks_exact_mut(c).enumerate() {
                for (ch, d) in px.iter_mut().enumerate() {
                    *d = convert(src[base + ch * st[1] + x * st[3]]);
                }
            }
        }
    });
}

/// Set the border pixels (the first and last `pad` rows, and the first and last `pad` columns
/// of the others) of every image of a padded NHWC map with geometry `(batch, h, w, c, pad)` to
/// `value`. On one thread: the border is a sliver of the map, and a parallel pass would wake the
/// other thread for every conv.
pub(crate) fn fill_border<E: Copy>(map: &mut [E], (batch, h, w, c, pad): (usize, usize, usize, usize, usize), value: E) {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    if pad == 0 {
        return;
    }
    for (r, row) in map[..batch * hp * wp * c].chunks_mut(wp * c).enumerate() {
        if (pad..pad + h).contains(&(r % hp)) {
            row[..pad * c].fill(value);
            row[(pad + w) * c..].fill(value);
        } else {
            row.fill(value);
        }
    }
}

/// Ask Linux for transparent huge pages under a new multi-MB activation buffer (THP in its
/// `madvise` mode, as here): the first touch of a fresh mapping then faults once per 2 MiB
/// instead of once per 4 KiB. Most maps now come from the pool (`buffers`) already mapped; this
/// serves the first frame and sizes the pool has not seen. A hint only: nothing changes where
/// the kernel declines (docs/PERFORMANCE.md log entry 23).
pub(crate) fn advise_huge_pages<T>(buf: &mut Vec<T>, len: usize) {
    const MIN_BYTES: usize = 4 << 20;
    let bytes = len * std::mem::size_of::<T>();
    if bytes < MIN_BYTES || buf.capacity() < len {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        const PAGE: usize = 4096;
        let start = buf.as_mut_ptr() as usize;
        let aligned = start.next_multiple_of(PAGE);
        let end = (start + bytes) & !(PAGE - 1);
        if end > aligned {
            // SAFETY: the range lies inside this Vec's allocation, page-aligned; MADV_HUGEPAGE
            // only changes how the kernel backs it, never its contents.
            unsafe { libc::madvise(aligned as *mut libc::c_void, end - aligned, libc::MADV_HUGEPAGE) };
        }
    }
}

/// A padded NHWC buffer whose border (and `slack` values after it, and any lead-in before an
/// aligned start) is zero and whose interior is not written yet: for a kernel that writes every
/// interior value anyway, zero-filling it first is one more pass over a map that does not fit
/// in cache (issue #8). The kernel writes through [`Unfilled::ptr`], then
/// [`Unfilled::assume_filled`] hands out the values.
pub(crate) struct Unfilled<T> {
    buf: Vec<T>,
    /// Index of the first value (`buf` may start before a requested alignment).
    start: usize,
    /// Values written once filled: lead-in, map, slack.
    total: usize,
}

impl<T: Copy> Unfilled<T> {
    /// `batch` images of `(h + 2·pad) × (w + 2·pad) × c` values starting on an `align`-byte
    /// boundary, then `slack` values.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(pool: &BufferPool<T>, batch: usize, h: usize, w: usize, c: usize, pad: usize, slack: usize, align: usize, zero: T) -> Self {
        let (hp, wp) = (h + 2 * pad, w + 2 * pad);
        let len = batch * hp * wp * c;
        let lead = align.div_ceil(std::mem::size_of::<T>());
        let mut buf = pool.take(len + slack + lead);
        let start = buf.as_ptr().align_offset(align);
        assert!(start <= lead, "alignment {align} not reachable");
        let spare = &mut buf.spare_capacity_mut()[..start + len + slack];
        let (head, rest) = spare.split_at_mut(start);
        let (map, tail) = rest.split_at_mut(len);
        head.iter_mut().chain(tail.iter_mut()).for_each(|v| {
            v.write(zero);
        });
        fill_border(map, (batch, h, w, c, pad), std::mem::MaybeUninit::new(zero));
        Self { buf, start, total: start + len + slack }
    }

    /// The first value of the map (the `align`-byte boundary).
    pub(crate) fn ptr(&mut self) -> *mut T {
        self.buf.as_mut_ptr().wrapping_add(self.start)
    }

    /// The values (`buf`, and the index of the map's first value in it).
    ///
    /// # Safety
    /// Every interior value (rows `pad..pad + h`, columns `pad..pad + w`, all channels, of every
    /// image) must have been written through `ptr()`.
    pub(crate) unsafe fn assume_filled(mut self) -> (Vec<T>, usize) {
        // SAFETY: the lead-in, border and slack were written in `new`, the interior by the
        // caller (this function's contract); `total` ≤ the capacity asked for in `new`.
        unsafe { self.buf.set_len(self.total) };
        (self.buf, self.start)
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

    #[test]
    fn unfilled_zeroes_border_slack_and_lead_in_and_starts_aligned() {
        let (b, h, w, c, pad, slack) = (2, 3, 4, 5, 1, 7);
        let mut u = Unfilled::new(&super::super::buffers::BF16_MAPS, b, h, w, c, pad, slack, 64, 0u16);
        assert_eq!(u.ptr() as usize % 64, 0);
        let (hp, wp) = (h + 2 * pad, w + 2 * pad);
        let interior = |img: usize, y: usize, x: usize| ((img * hp + y) * wp + x) * c;
        for img in 0..b {
            for y in pad..pad + h {
                for x in pad..pad + w {
                    for ch in 0..c {
                        // SAFETY: inside the map's interior.
                        unsafe { u.ptr().add(interior(img, y, x) + ch).write(1 + ch as u16) };
                    }
                }
            }
        }
        // SAFETY: every interior value was written just above.
        let (buf, start) = unsafe { u.assume_filled() };
        assert_eq!(buf.len(), start + b * hp * wp * c + slack);
        assert!(buf[..start].iter().all(|&v| v == 0), "lead-in");
        assert!(buf[start + b * hp * wp * c..].iter().all(|&v| v == 0), "slack");
        let map = &buf[start..];
        for img in 0..b {
            for y in 0..hp {
                for x in 0..wp {
                    let inside = (pad..pad + h).contains(&y) && (pad..pad + w).contains(&x);
                    for ch in 0..c {
                        let want = if inside { 1 + ch as u16 } else { 0 };
                        assert_eq!(map[interior(img, y, x) + ch], want, "image {img}, pixel ({y}, {x}), channel {ch}");
                    }
                }
            }
        }
    }
}
