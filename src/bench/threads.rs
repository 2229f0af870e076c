//! One thread count for everything a benchmark runs: candle's CPU kernels (its barrier pool
//! reads `CANDLE_NUM_THREADS`, then `RAYON_NUM_THREADS`; `gemm` uses rayon's global pool) and
//! rayon itself. Both are sized lazily on first use, so this must run before any tensor op.

/// Set the thread count (`None`: `RAYON_NUM_THREADS` if set, else all available cores) and
/// return it. Call once, at the start of the process, before any candle or rayon work.
pub fn configure(requested: Option<usize>) -> anyhow::Result<usize> {
    let from_env = std::env::var("RAYON_NUM_THREADS").ok().and_then(|s| s.parse::<usize>().ok()).filter(|&n| n > 0);
    let n = match requested {
        Some(0) => anyhow::bail!("--threads 0: need at least one thread"),
        Some(n) => n,
        None => from_env.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
    };
    // SAFETY (edition 2021 `set_var` is safe to call, but not thread-safe): this runs at the
    // start of the benchmark command, before it or any library spawns threads that read the
    // environment.
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    std::env::set_var("CANDLE_NUM_THREADS", n.to_string());
    // Fails only if the global pool already exists (e.g. in a test process); then the count
    // above still governs candle's own pool, and we say so.
    if rayon::ThreadPoolBuilder::new().num_threads(n).build_global().is_err() && rayon::current_num_threads() != n {
        tracing::warn!(requested = n, actual = rayon::current_num_threads(), "rayon's global pool was already built");
    }
    Ok(n)
}
