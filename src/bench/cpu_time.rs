//! CPU time this process has used (user + system, all threads), from `getrusage`: what a run
//! cost the machine, beside what it took (`bench server` reports both, since `serve --spin-ms`
//! trades one for the other). `None` where the call is unavailable, never guessed.

/// Seconds of CPU this process has used so far.
pub fn process_seconds() -> Option<f64> {
    #[cfg(unix)]
    {
        // SAFETY: a zeroed `rusage` is a valid value for the kernel to fill; RUSAGE_SELF
        // covers every thread of this process.
        let mut u: libc::rusage = unsafe { std::mem::zeroed() };
        if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
            return None;
        }
        let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
        Some(secs(u.ru_utime) + secs(u.ru_stime))
    }
    #[cfg(not(unix))]
    {
        None
    }
}

#[cfg(all(test, unix))]
mod tests {
    #[test]
    fn cpu_time_grows_with_work_done() {
        let before = super::process_seconds().expect("getrusage works on unix");
        let t = std::time::Instant::now();
        let mut x = 0u64;
        while t.elapsed() < std::time::Duration::from_millis(200) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let used = super::process_seconds().unwrap() - before;
        // 200 ms of busy work on this thread: most of it is CPU time (the host may steal some).
        assert!(used > 0.05, "{used} s of CPU for 200 ms of busy work");
    }
}
