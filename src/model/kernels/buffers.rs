//! Small pools of multi-MB buffers reused across layers and frames: the extractor's activation
//! maps here, and the server's decoded frames (`engine::model::FRAME_PIXELS`).
//!
//! Why: a fresh map every conv is a fresh mapping (glibc serves blocks this large with `mmap`,
//! and the server fixes its threshold at 256 KiB, `server::alloc`), and the kernel must fault in
//! and zero every page of it before our kernel writes it again. On the paper crop variant
//! (six 226×226×64 maps, 78 MB each) that was a fifth of the bf16 extractor's time in page
//! faults, and with huge pages a third in the kernel's page clearing (`perf`, docs/PERFORMANCE.md
//! log entry 23). A buffer that comes back from the pool is already mapped; `Unfilled` zeroes
//! only the borders the conv does not write.
//!
//! Bounded: at most `MAX_POOLED` buffers per element type are kept (the largest dropped first
//! when full). What stays resident between frames is about one frame's working set: on the
//! paper crop variant with 6 crops in bf16, peak RSS 766 → 782 MiB, RSS after a frame 351 →
//! 782 MiB (`bench model --variant crop --boxes 6 --dtype bf16`); the default model's maps are
//! ≤ 1.4 MB. Plain best fit: reserving large buffers for large maps used more memory (log
//! entry 23).

use std::sync::Mutex;

/// Buffers smaller than this come and go through the allocator as usual.
const MIN_POOLED_BYTES: usize = 1 << 20;
/// Activation maps kept per element type.
const MAX_POOLED: usize = 12;

/// Buffers kept, best fit. A buffer keeps its values while pooled (the `Vec`'s length is left
/// as it was), so `take_filled` can hand back initialised memory without writing it again.
pub(crate) struct BufferPool<T> {
    free: Mutex<Vec<Vec<T>>>,
    max: usize,
    max_bytes: usize,
}

impl<T> BufferPool<T> {
    /// A pool keeping at most `max` buffers.
    pub(crate) const fn new(max: usize) -> Self {
        Self::bounded(max, usize::MAX)
    }

    /// A pool keeping at most `max` buffers and `max_bytes` of capacity in all.
    pub(crate) const fn bounded(max: usize, max_bytes: usize) -> Self {
        Self { free: Mutex::new(Vec::new()), max, max_bytes }
    }

    /// The smallest pooled buffer with room for `len` values, values kept, else None.
    fn best_fit(&self, len: usize) -> Option<Vec<T>> {
        if len * std::mem::size_of::<T>() < MIN_POOLED_BYTES {
            return None;
        }
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        let best = free.iter().enumerate().filter(|(_, b)| b.capacity() >= len).min_by_key(|(_, b)| b.capacity()).map(|(i, _)| i);
        best.map(|i| free.swap_remove(i))
    }

    /// An empty `Vec` with room for `len` values: the smallest pooled buffer that fits, else a
    /// new allocation.
    pub(crate) fn take(&self, len: usize) -> Vec<T> {
        match self.best_fit(len) {
            Some(mut v) => {
                v.clear();
                v
            }
            None => Self::fresh(len),
        }
    }

    /// A new, empty allocation for `len` values, with a huge-page hint (`nhwc::advise_huge_pages`).
    fn fresh(len: usize) -> Vec<T> {
        let mut v = Vec::with_capacity(len);
        super::nhwc::advise_huge_pages(&mut v, len);
        v
    }

    /// `len` initialised values, for a caller that overwrites them all (a decoder writing into
    /// a slice): a pooled buffer's old values, then `fill` where it was shorter. Saves the pass
    /// that zeroing a recycled multi-MB buffer would cost.
    pub(crate) fn take_filled(&self, len: usize, fill: T) -> Vec<T>
    where
        T: Copy,
    {
        let mut v = self.best_fit(len).unwrap_or_else(|| Self::fresh(len));
        v.truncate(len);
        v.resize(len, fill);
        v
    }

    /// `len` copies of `zero`, written on all threads (one-thread `memset` of a multi-MB map
    /// costs as much as the conv that fills it).
    pub(crate) fn take_zeroed(&self, len: usize, zero: T) -> Vec<T>
    where
        T: Copy + Send + Sync,
    {
        use rayon::prelude::*;
        let mut v = self.take(len);
        v.spare_capacity_mut()[..len].par_chunks_mut(1 << 15).for_each(|chunk| {
            for e in chunk {
                e.write(zero);
            }
        });
        // SAFETY: all `len` elements were initialised just above.
        unsafe { v.set_len(len) };
        v
    }

    /// Hand a buffer back.
    pub(crate) fn give(&self, buf: Vec<T>) {
        if buf.capacity() * std::mem::size_of::<T>() < MIN_POOLED_BYTES {
            return;
        }
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        free.push(buf);
        let bytes = |free: &Vec<Vec<T>>| free.iter().map(|b| b.capacity() * std::mem::size_of::<T>()).sum::<usize>();
        while free.len() > self.max || (!free.is_empty() && bytes(&free) > self.max_bytes) {
            // Keep the smaller ones: the largest is the likeliest to be a one-off (a big batch).
            let largest = free.iter().enumerate().max_by_key(|(_, b)| b.capacity()).map(|(i, _)| i).expect("non-empty");
            free.swap_remove(largest);
        }
    }

    #[cfg(test)]
    fn pooled(&self) -> usize {
        self.free.lock().unwrap().len()
    }
}

/// A per-thread f32 scratch of `len` values starting on a 64-byte line (`AlignedF32`), kept
/// for the thread's next call: the banded kernels (`conv_smoothed`, `conv_pooled`) hold a
/// band's conv rows in it. A fresh `vec![0.0; len]` per task cost a 640 KB zero-fill (or fresh
/// pages) each time, ≈ 0.1 ms of every banded unit on the paper crop variant
/// (docs/PERFORMANCE.md, log entry 55). The line is not left to the allocator: a scratch 16
/// bytes off a line (where `malloc` puts it in a thread arena or a fresh mapping) splits every
/// tile row stored into it and every vector the depthwise loads from it, and made the six-crop
/// stem ≈ 25 % slower on the thread whose buffer landed there (log entry 85). Its values are
/// whatever the thread's last call left, so callers must write every value before reading it;
/// debug builds fill it with NaN on every call so a value read before it is written shows in
/// the tests' bit-for-bit comparisons.
pub(crate) fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    thread_local! {
        static SCRATCH: std::cell::RefCell<AlignedF32> = std::cell::RefCell::new(AlignedF32::zeros(0));
    }
    let run = |scratch: &mut [f32]| {
        if cfg!(debug_assertions) {
            scratch.fill(f32::NAN);
        }
        f(scratch)
    };
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.as_slice().len() < len {
                *buf = AlignedF32::zeros(len);
            }
            run(&mut buf.as_mut_slice()[..len])
        }
        // Used again on this thread before the first use returned (a nested parallel call
        // ran another task here): a buffer of its own.
        Err(_) => run(AlignedF32::zeros(len).as_mut_slice()),
    })
}

/// The f32 maps (`PaddedNhwc`).
pub(crate) static F32_MAPS: BufferPool<f32> = BufferPool::new(MAX_POOLED);
/// The bf16 maps (`Bf16Map`).
pub(crate) static BF16_MAPS: BufferPool<u16> = BufferPool::new(MAX_POOLED);

#[cfg(test)]
mod tests {
    use super::*;

    /// Every scratch starts on a 64-byte line: the first, a grown one, a smaller one from the
    /// grown buffer, and one nested inside another (a buffer of its own).
    #[test]
    fn every_scratch_starts_on_a_line() {
        let on_line = |s: &mut [f32]| (s.as_ptr() as usize).is_multiple_of(64);
        for len in [1, 1000, 163_328, 5, 332_800, 17] {
            assert!(with_scratch(len, |s| s.len() == len && on_line(s)), "len {len}");
        }
        assert!(with_scratch(4096, |outer| {
            let inner_ok = with_scratch(777, |inner| inner.len() == 777 && on_line(inner) && inner.as_ptr() != outer.as_ptr());
            inner_ok && on_line(outer)
        }));
    }

    #[test]
    fn large_buffers_come_back_best_fit_and_the_pool_stays_bounded() {
        let pool = BufferPool::<u8>::new(MAX_POOLED);
        let big = MIN_POOLED_BYTES * 2;
        let a = pool.take(big);
        let p = a.as_ptr();
        pool.give(a);
        // The same allocation, empty, for anything it can hold.
        let b = pool.take(MIN_POOLED_BYTES + 1);
        assert_eq!((b.as_ptr(), b.len()), (p, 0));
        pool.give(b);
        // Too big for what is pooled: a new one.
        let c = pool.take(big * 2);
        assert_ne!(c.as_ptr(), p);
        // Small buffers are not pooled.
        pool.give(Vec::with_capacity(16));
        assert_eq!(pool.pooled(), 1);
        for _ in 0..MAX_POOLED + 3 {
            pool.give(Vec::with_capacity(big));
        }
        assert_eq!(pool.pooled(), MAX_POOLED);
        drop(c);
    }

    #[test]
    fn a_filled_take_keeps_pooled_values_and_the_byte_bound_drops_the_largest() {
        let pool = BufferPool::<u8>::new(2);
        let n = MIN_POOLED_BYTES + 10;
        pool.give(vec![7u8; n]);
        let v = pool.take_filled(n - 5, 0);
        assert_eq!((v.len(), v[0], v[n - 6]), (n - 5, 7, 7));
        pool.give(v);
        // Longer than the pooled values, within its capacity: old values, then the fill.
        let mut short = Vec::with_capacity(2 * n);
        short.resize(n, 3u8);
        pool.give(short);
        let w = pool.take_filled(n + 4, 9);
        assert_eq!((w.len(), w[n - 1], w[n], w[n + 3]), (n + 4, 3, 9, 9));
        // A plain take is empty, whatever it held.
        pool.give(w);
        assert!(pool.take(n).is_empty());
        // The byte bound drops the largest first: one buffer of 3 MiB does not fit 2.5 MiB.
        let small = BufferPool::<u8>::bounded(4, MIN_POOLED_BYTES * 5 / 2);
        small.give(Vec::with_capacity(MIN_POOLED_BYTES));
        small.give(Vec::with_capacity(3 * MIN_POOLED_BYTES));
        assert_eq!(small.pooled(), 1);
        small.give(Vec::with_capacity(MIN_POOLED_BYTES));
        assert_eq!(small.pooled(), 2);
        // None pooled: all fill.
        let fresh = BufferPool::<u8>::new(1).take_filled(n, 5);
        assert!(fresh.len() == n && fresh.iter().all(|&b| b == 5));
    }
}

/// Packed f32 weights that start on a 64-byte line (the direct and Winograd kernels' aligned
/// panel loads need it). A copy of a `Vec` lands wherever the allocator puts it, so `Clone`
/// finds the copy its own boundary.
#[derive(Debug)]
pub(crate) struct AlignedF32 {
    buf: Vec<f32>,
    /// Values skipped at the front of `buf` to reach the boundary.
    start: usize,
    len: usize,
}

impl AlignedF32 {
    /// Values per 64-byte line.
    const LINE: usize = 64 / std::mem::size_of::<f32>();

    /// `len` zeros from a 64-byte boundary.
    pub(crate) fn zeros(len: usize) -> Self {
        let buf = vec![0f32; len + Self::LINE];
        let start = buf.as_ptr().align_offset(64);
        assert!(start < Self::LINE, "f32 buffers are 4-byte aligned");
        Self { buf, start, len }
    }

    pub(crate) fn as_slice(&self) -> &[f32] {
        &self.buf[self.start..self.start + self.len]
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.buf[self.start..self.start + self.len]
    }
}

impl Clone for AlignedF32 {
    fn clone(&self) -> Self {
        let mut copy = Self::zeros(self.len);
        copy.as_mut_slice().copy_from_slice(self.as_slice());
        copy
    }
}
