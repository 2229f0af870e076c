//! Keeps the server's resident memory flat over long streams (glibc only).
//!
//! Every frame allocates and frees a few large buffers (the decoded 1280×1024 RGB frame is 4 MB,
//! plus the decoder's and the resize's). glibc serves the first from mmap, and when it is freed
//! raises its mmap threshold (dynamically, up to 32 MB), so later frames come from the heap,
//! where buffers freed on different threads fragment it and RSS creeps up: +12 MB over 1,500
//! reports in `bench server --fps 60` (PERFORMANCE.md, optimisation log). A fixed 1 MiB threshold
//! keeps such buffers on mmap, returned to the OS when freed: the same run stays flat. The cost
//! is the page faults of a fresh mapping per frame, ~0.5 ms for 4 MB, off the model's thread.

/// Buffers at least this large are mmap'd (and unmapped when freed).
pub const MMAP_THRESHOLD_BYTES: usize = 1 << 20;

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
