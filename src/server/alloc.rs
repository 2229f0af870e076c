//! Keeps the server's resident memory flat over long streams (glibc only).
//!
//! Every frame allocates and frees a few large buffers: the decoded 1280×1024 RGB frame (4 MB,
//! pooled since log entry 25), the received JPEG (≈ 270 KB at q90), the decoder's, and until
//! entry 83 the model's f32 input (1 MB). glibc serves the first from mmap, and when it is freed
//! raises its mmap threshold (dynamically, up to 32 MB), so later ones come from the heap, where
//! buffers freed on other threads fragment it and RSS creeps up: +12 MB over 1,500 reports in
//! `bench server --fps 60` (PERFORMANCE.md, log entry 7). A fixed threshold keeps such buffers
//! on mmap, returned to the OS when freed. At 1 MiB (entries 7–81) the sub-MiB ones still
//! fragmented the thread arenas: `serve` alone grew 2–4 MB between 1,000 and 10,000 frames, in
//! ≈ 1 MB steps, before levelling off. At 256 KiB it stays within ±0.5 MB over the same frames
//! (entry 82). The cost is the page faults of fresh mappings, off the model's thread: at first
//! overhead p50 +0.3 to +1.3 ms per 1280×1024 frame (median +0.5). Since the model takes its
//! input as bytes (entry 83) and JPEGs are decoded in place (entry 84), only the default
//! model's trunk maps between 256 KiB and 1 MiB still fault (0–125 pages a frame), and end to
//! end is 0.2–0.4 ms faster than with the 1 MiB threshold and the f32 input.

/// Buffers at least this large are mmap'd (and unmapped when freed).
pub const MMAP_THRESHOLD_BYTES: usize = 256 << 10;

/// Fix glibc's mmap threshold at `MMAP_THRESHOLD_BYTES` for this process. Idempotent; a no-op
/// on other allocators and platforms. Returns whether the setting took.
pub fn keep_large_buffers_off_the_heap() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes allocator parameters; any thread may call it at any time.
        unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES as libc::c_int) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn glibc_accepts_the_threshold() {
        assert!(super::keep_large_buffers_off_the_heap());
    }
}
