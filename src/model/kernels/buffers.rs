//! A small pool of the extractor's multi-MB activation buffers, reused across layers and frames.
//!
//! Why: a fresh map every conv is a fresh mapping (glibc serves blocks this large with `mmap`,
//! and the server pins its threshold at 1 MiB, `server::alloc`), and the kernel must fault in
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
/// Buffers kept per element type.
const MAX_POOLED: usize = 12;

pub(crate) struct BufferPool<T> {
    free: Mutex<Vec<Vec<T>>>,
}

impl<T> BufferPool<T> {
    pub(crate) const fn new() -> Self {
        Self { free: Mutex::new(Vec::new()) }
    }

    /// An empty `Vec` with room for `len` values: the smallest pooled buffer that fits, else a
    /// new allocation (with a huge-page hint, `nhwc::advise_huge_pages`).
    pub(crate) fn take(&self, len: usize) -> Vec<T> {
        if len * std::mem::size_of::<T>() >= MIN_POOLED_BYTES {
            let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
            let best = free.iter().enumerate().filter(|(_, b)| b.capacity() >= len).min_by_key(|(_, b)| b.capacity()).map(|(i, _)| i);
            if let Some(i) = best {
                return free.swap_remove(i);
            }
        }
        let mut v = Vec::with_capacity(len);
        super::nhwc::advise_huge_pages(&mut v, len);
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

    /// Hand a buffer back (its values are not kept).
    pub(crate) fn give(&self, mut buf: Vec<T>) {
        if buf.capacity() * std::mem::size_of::<T>() < MIN_POOLED_BYTES {
            return;
        }
        buf.clear();
        let mut free = self.free.lock().unwrap_or_else(|p| p.into_inner());
        free.push(buf);
        if free.len() > MAX_POOLED {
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

/// The f32 maps (`PaddedNhwc`).
pub(crate) static F32_MAPS: BufferPool<f32> = BufferPool::new();
/// The bf16 maps (`Bf16Map`).
pub(crate) static BF16_MAPS: BufferPool<u16> = BufferPool::new();

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_buffers_come_back_best_fit_and_the_pool_stays_bounded() {
        let pool = BufferPool::<u8>::new();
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
}
