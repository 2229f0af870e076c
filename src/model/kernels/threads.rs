//! The thread pool the kernels run on: its size and (optionally) each worker pinned to a core of
//! its own; work shared between a busy caller and whichever workers are free; and running a
//! whole multi-stage pass on one of its workers.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// Whether to pin the compute workers to cores of their own (`--pin-threads`,
/// `SURGSCENE_PIN_THREADS`).
///
/// Off by default: pinning pays where the pool sleeps between frames (one stream: model p50
/// −1.2 ms on the default model) and costs where other busy threads need the cores (8 streams:
/// the preparer's decodes beside the model, −20 % frames/s answered; log entry 62).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Pinning {
    /// Where the pool has exactly one worker per core the process may use: it owns its cores
    /// (a small VM, a container with a CPU set). Not on a larger machine, where many processes
    /// each pinning to "the first N" would pile onto the same cores.
    Auto,
    /// To the first N cores the process may use, where there are at least N.
    #[value(alias = "1", alias = "true")]
    On,
    /// Never.
    #[default]
    #[value(alias = "0", alias = "false")]
    Off,
}

/// Whether `configure` pinned the global pool's workers.
static PINNED: AtomicBool = AtomicBool::new(false);

/// Whether this process's compute workers are pinned to cores of their own (`configure`).
pub fn pinned() -> bool {
    PINNED.load(Ordering::Relaxed)
}

/// Set the pool's size (`None`: `RAYON_NUM_THREADS` if set, else every core this process may
/// run on) for rayon and candle (its barrier pool reads `CANDLE_NUM_THREADS`; `gemm` uses
/// rayon's global pool), pin each rayon worker to a core of its own as `pinning` says, and
/// return the size. Both pools are sized lazily on first use, so
/// call this once, at the start of the process, before any candle or rayon work.
///
/// Why pin (docs/PERFORMANCE.md, log entry 62): a worker that slept through an idle gap (a
/// live stream's 66 ms between frames) is woken onto the core of the thread that woke it, which
/// is busy with the other half of the work, and the scheduler moved it to the idle core only
/// milliseconds later. On this 2-vCPU VM five back-to-back two-way splits of 2 × 1 ms took
/// 9.8 ms after 60 ms idle instead of 5.4 with pinned workers: the second core sat idle. Pinned,
/// a worker can only run on its own core. If `sched_setaffinity` refuses, the worker runs
/// unpinned and a warning says so.
pub fn configure(requested: Option<usize>, pinning: Pinning) -> anyhow::Result<usize> {
    let from_env = std::env::var("RAYON_NUM_THREADS").ok().and_then(|s| s.parse::<usize>().ok()).filter(|&n| n > 0);
    let n = match requested {
        Some(0) => anyhow::bail!("--threads 0: need at least one thread"),
        Some(n) => n,
        None => from_env.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
    };
    // SAFETY (edition 2021 `set_var` is safe to call, but not thread-safe): this runs at the
    // start of the command, before it or any library spawns threads that read the environment.
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    std::env::set_var("CANDLE_NUM_THREADS", n.to_string());
    let cores = allowed_cores().and_then(|allowed| pinning_cores(n, pinning, &allowed));
    let mut builder = rayon::ThreadPoolBuilder::new().num_threads(n);
    if let Some(cores) = cores.clone() {
        builder = builder.start_handler(move |i| pin_current_thread(cores[i]));
    }
    // Fails only if the global pool already exists (e.g. in a test process); then the count
    // above still governs candle's own pool, and we say so.
    if builder.build_global().is_err() && rayon::current_num_threads() != n {
        tracing::warn!(requested = n, actual = rayon::current_num_threads(), "rayon's global pool was already built");
    } else {
        PINNED.store(cores.is_some(), Ordering::Relaxed);
        tracing::debug!(threads = n, pinned_to = ?cores, "compute pool");
    }
    Ok(n)
}

/// The cores to pin `n` workers to under `pinning`, of the `allowed` ones; None: do not pin.
fn pinning_cores(n: usize, pinning: Pinning, allowed: &[usize]) -> Option<Vec<usize>> {
    let wanted = match pinning {
        Pinning::Auto => n == allowed.len(),
        Pinning::On => n <= allowed.len(),
        Pinning::Off => false,
    };
    (n > 1 && wanted).then(|| allowed[..n].to_vec())
}

#[cfg(target_os = "linux")]
fn allowed_cores() -> Option<Vec<usize>> {
    // SAFETY: a zeroed `cpu_set_t` is a valid empty set; the kernel fills it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return None;
        }
        Some((0..libc::CPU_SETSIZE as usize).filter(|&c| libc::CPU_ISSET(c, &set)).collect())
    }
}

#[cfg(not(target_os = "linux"))]
fn allowed_cores() -> Option<Vec<usize>> {
    None
}

#[cfg(target_os = "linux")]
fn pin_current_thread(core: usize) {
    // SAFETY: as above; `sched_setaffinity(0, …)` acts on the calling thread only.
    let ok = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(core, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    };
    if !ok {
        tracing::warn!(core, error = %std::io::Error::last_os_error(), "could not pin a compute thread to its core; it runs unpinned");
    }
}

#[cfg(not(target_os = "linux"))]
fn pin_current_thread(_core: usize) {}

/// Run `work(0)`, …, `work(parts − 1)` on this thread, with one helper job per pool thread
/// taking parts from a shared counter as soon as a worker is free; returns when every part is
/// done. The caller never waits for a helper that has not started: it claims parts itself from
/// the first, and at the end waits only for parts a helper has claimed and not yet finished (a
/// helper that starts later finds none left).
///
/// Why not `par_iter`: that hands every part to the pool and puts the caller to sleep until the
/// pool has run them. From a thread beside the model (the engine's preparer decoding and
/// resizing the next frame) the parts then queue behind the model's work: with 8 streams the
/// preparer's resize waited for the model's convolutions and the answered rate fell 116 → 95
/// frames/s (log entry 62). Here a busy pool only means the caller does the work alone, as
/// before.
///
/// A panic in a part is re-raised here once every claimed part has finished.
pub fn share_parts(parts: usize, work: impl Fn(usize) + Sync) {
    if parts == 0 {
        return;
    }
    stop_spinning();
    let work: &(dyn Fn(usize) + Sync) = &work;
    // SAFETY (of the lifetime erasure): the pointer is dereferenced only by a thread holding a
    // claimed part, and this function returns only after every claimed part is done.
    let task: *const (dyn Fn(usize) + Sync + 'static) = unsafe { std::mem::transmute(work as *const (dyn Fn(usize) + Sync)) };
    let shared = Arc::new(Parts { task, parts, next: AtomicUsize::new(0), done: AtomicUsize::new(0), panic: Mutex::new(None) });
    // One helper per pool thread, not one fewer: rayon wakes one sleeping worker per job, and
    // the one woken may be pinned to (or queued on) this thread's busy core.
    for _ in 0..rayon::current_num_threads().min(parts) {
        let shared = Arc::clone(&shared);
        rayon::spawn(move || shared.claim_and_run());
    }
    shared.claim_and_run();
    while shared.done.load(Ordering::Acquire) < parts {
        std::hint::spin_loop();
        std::thread::yield_now();
    }
    let panic = shared.panic.lock().unwrap_or_else(|p| p.into_inner()).take();
    if let Some(payload) = panic {
        std::panic::resume_unwind(payload);
    }
}

/// The counter `share_parts`' threads claim parts from; it outlives the call (a late helper
/// reads it and finds nothing left).
struct Parts {
    /// The caller's `work`, lifetime erased: valid while a claimed part is unfinished.
    task: *const (dyn Fn(usize) + Sync + 'static),
    parts: usize,
    next: AtomicUsize,
    done: AtomicUsize,
    panic: Mutex<Option<Box<dyn std::any::Any + Send>>>,
}

// SAFETY: `task` is only called under the claim protocol (`share_parts`); the rest is atomics
// and a mutex.
unsafe impl Send for Parts {}
unsafe impl Sync for Parts {}

impl Parts {
    fn claim_and_run(&self) {
        loop {
            let i = self.next.fetch_add(1, Ordering::AcqRel);
            if i >= self.parts {
                return;
            }
            // SAFETY: part `i` is claimed and unfinished, so `share_parts` has not returned.
            let work = unsafe { &*self.task };
            if let Err(payload) = catch_unwind(AssertUnwindSafe(|| work(i))) {
                *self.panic.lock().unwrap_or_else(|p| p.into_inner()) = Some(payload);
            }
            self.done.fetch_add(1, Ordering::Release);
        }
    }
}

/// Runs `f` on a rayon worker (when there are several threads and this is not one already).
/// A parallel loop started from outside the pool hands its job over and puts the caller to
/// sleep until it is done — a futex wait and wake-up per loop, dozens per frame (every conv,
/// pool and border pass of the trunk; hundreds of small splits in a beam search). From a
/// worker the loops are work-stealing splits, and the caller's thread is woken once.
pub fn in_pool<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    stop_spinning();
    if rayon::current_num_threads() > 1 && rayon::current_thread_index().is_none() {
        let mut out = None;
        rayon::scope(|_| out = Some(f()));
        out.expect("rayon::scope ran its body")
    } else {
        f()
    }
}

/// Idle polls of a `keep_pool_awake` helper before it yields its core between polls: long
/// enough to bridge the serial steps between two parallel loops of a trunk (a map taken from
/// the pool, a border filled: microseconds), short enough (tens of µs) that a thread of the
/// process with other work (the preparer's JPEG decode) gets the core soon when the pass has
/// no more loops for it.
const AWAKE_POLLS_BEFORE_YIELD: u32 = 4096;

/// Run `f` on this worker with every other worker of the pool kept awake until it returns:
/// they poll for the jobs of its parallel loops (`rayon::yield_now`, which runs any job it
/// finds) instead of going to sleep between them. Outside the pool, or with one thread, just
/// `f()`.
///
/// Why (docs/PERFORMANCE.md, log entry 88): a worker that finds no job sleeps on a futex
/// within microseconds, and the trunk's two dozen parallel loops (one per conv, pool and border
/// pass) with serial steps between them then paid a wake-up each: about 26 context switches per
/// 640×512 bf16 trunk (`perf stat`), ≈ 20 µs each on this VM. Kept awake, the extractor's
/// median fell 3–7 % (one crop, 640×512, 1280×1024; six crops unchanged), interleaved in one
/// process. It is what OpenMP's spin between parallel regions does in the peers' runtimes.
pub fn keep_pool_awake<T>(f: impl FnOnce() -> T) -> T {
    let Some(me) = rayon::current_thread_index() else { return f() };
    if rayon::current_num_threads() < 2 {
        return f();
    }
    /// Sets the flag when `f` returns or unwinds: the helpers always leave.
    struct Done(Arc<AtomicBool>);
    impl Drop for Done {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Release);
        }
    }
    let done = Done(Arc::new(AtomicBool::new(false)));
    let flag = Arc::clone(&done.0);
    rayon::spawn_broadcast(move |ctx| {
        // This worker runs `f`; it may pick its own copy of the job up while it waits inside
        // one of `f`'s loops, and must not get stuck in it.
        if ctx.index() == me {
            return;
        }
        AWAKE_HELPERS.fetch_add(1, Ordering::AcqRel);
        let mut idle = 0u32;
        while !flag.load(Ordering::Acquire) {
            if rayon::yield_now() == Some(rayon::Yield::Executed) {
                idle = 0;
            } else if idle < AWAKE_POLLS_BEFORE_YIELD {
                idle += 1;
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        AWAKE_HELPERS.fetch_sub(1, Ordering::AcqRel);
    });
    let out = f();
    drop(done);
    out
}

/// Workers in a `keep_pool_awake` helper loop now.
static AWAKE_HELPERS: AtomicUsize = AtomicUsize::new(0);

/// Workers kept awake by a `keep_pool_awake` pass now (0: none; they leave when it returns).
pub fn awake_helpers() -> usize {
    AWAKE_HELPERS.load(Ordering::Acquire)
}

/// `PAUSE`s between two yields of a spinning worker: 4–6 µs on this Sapphire Rapids VM (a loop
/// of them timed alone). Chosen with `bench server` (log entry 86): 16 cost 10 s of system time
/// in 20 s; 4,096 let the decoder and the connection tasks wait for the core and widened the
/// tail again.
const SPIN_PAUSES_PER_YIELD: usize = 256;

/// Bumped whenever work arrives (`stop_spinning`): spinning workers see it and return to the
/// pool at once.
static WORK_EPOCH: AtomicUsize = AtomicUsize::new(0);
/// Workers of the current spin that have not left it yet (`spin_workers`).
static SPINNERS: AtomicUsize = AtomicUsize::new(0);

/// Keep every worker of the pool busy-waiting for up to `window`, or until `stop_spinning`,
/// instead of letting it sleep; returns at once (the spin runs on the workers). Started by the
/// engine after each batch (`serve --spin-ms`); does nothing (and returns false) while a spin is
/// still running, with one pool thread, or when `busy`.
///
/// Why (docs/PERFORMANCE.md, log entry 86): on this shared VM, after the pool slept through the
/// gap between two frames (66 ms at 15 fps), the next frame took 16.2–19.4 ms p50 instead of
/// 13.8–14.5 back to back, with a wider tail, as if its caches had been emptied (a core whose
/// threads all sleep is halted, and the host runs others on it). Spinning only for the last
/// 2–10 ms before the frame did not help; spinning the whole gap did. It is OpenMP's
/// `KMP_BLOCKTIME` (200 ms in Intel's runtime, which OpenVINO's and PyTorch's builds spin
/// through between inferences): the price is every worker's core busy while a stream is live.
/// The spin yields the core on every round, so the decoder and the connection tasks that share
/// these cores run as soon as they are woken.
///
/// `busy` is asked after this spin's start is fixed: work that began before returns true there,
/// and work that begins after ends the spin through `stop_spinning` (so a spin never holds the
/// pool while work is on it).
pub fn spin_workers(window: std::time::Duration, busy: impl Fn() -> bool) -> bool {
    let workers = rayon::current_num_threads();
    // Every worker of the last spin counts until it has left: at most one spin at a time.
    if window.is_zero() || workers < 2 || SPINNERS.compare_exchange(0, workers, Ordering::AcqRel, Ordering::Acquire).is_err() {
        return false;
    }
    let epoch = WORK_EPOCH.load(Ordering::Acquire);
    if busy() {
        SPINNERS.store(0, Ordering::Release);
        return false;
    }
    let deadline = std::time::Instant::now() + window;
    rayon::spawn_broadcast(move |_| {
        while WORK_EPOCH.load(Ordering::Acquire) == epoch && std::time::Instant::now() < deadline {
            for _ in 0..SPIN_PAUSES_PER_YIELD {
                std::hint::spin_loop();
            }
            std::thread::yield_now();
        }
        SPINNERS.fetch_sub(1, Ordering::AcqRel);
    });
    true
}

/// End any `spin_workers` spin now: work has arrived (a frame submitted, a batch starting).
/// Costs one atomic add; call it before handing the pool work.
pub fn stop_spinning() {
    WORK_EPOCH.fetch_add(1, Ordering::AcqRel);
}

/// Workers of the current spin that have not left it yet (0: none is running).
pub fn spinning_workers() -> usize {
    SPINNERS.load(Ordering::Acquire)
}

/// The spin tests (here and the engine's) start the pool's one spin: one at a time.
#[cfg(test)]
pub(crate) static SPIN_TESTS: Mutex<()> = Mutex::new(());

#[cfg(test)]
mod spin_tests {
    use std::time::{Duration, Instant};

    use rayon::prelude::*;

    use super::*;

    fn wait_for_no_spin() {
        let t = Instant::now();
        while spinning_workers() > 0 {
            assert!(t.elapsed() < Duration::from_secs(30), "a spin outlived its 20 s window");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn a_spin_gives_the_pool_back_as_soon_as_work_arrives() {
        let _one = SPIN_TESTS.lock().unwrap_or_else(|p| p.into_inner());
        wait_for_no_spin();
        if rayon::current_num_threads() < 2 {
            assert!(!spin_workers(Duration::from_secs(20), || false), "nothing to keep awake with one thread");
            return;
        }
        let t = Instant::now();
        assert!(spin_workers(Duration::from_secs(20), || false));
        assert_eq!(spinning_workers(), rayon::current_num_threads());
        assert!(!spin_workers(Duration::from_secs(20), || false), "a second spin beside the first");
        // Pool work from outside ends the spin first: it runs now, not in 20 s.
        let sum: u64 = in_pool(|| (0..10_000u64).into_par_iter().sum());
        assert_eq!(sum, 10_000 * 9_999 / 2);
        wait_for_no_spin();
        assert!(spin_workers(Duration::from_secs(20), || false));
        let hits = AtomicUsize::new(0);
        share_parts(8, |_| {
            hits.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(hits.load(Ordering::Relaxed), 8);
        wait_for_no_spin();
        assert!(t.elapsed() < Duration::from_secs(15), "the 20 s spins held the pool: {:?}", t.elapsed());
    }

    /// Inside a `keep_pool_awake` pass every other worker polls for its jobs (also while the
    /// pass waits inside a join, and in the serial steps between loops); when it returns, or
    /// panics, they leave.
    #[test]
    fn the_pool_stays_awake_through_a_pass_and_leaves_after_it() {
        let _one = SPIN_TESTS.lock().unwrap_or_else(|p| p.into_inner());
        let threads = rayon::current_num_threads();
        let until = |what: &str, ok: &dyn Fn() -> bool| {
            let t = Instant::now();
            while !ok() {
                assert!(t.elapsed() < Duration::from_secs(10), "{what}: {} awake helpers, {threads} threads", awake_helpers());
                std::thread::sleep(Duration::from_millis(1));
            }
        };
        let sum = in_pool(|| {
            keep_pool_awake(|| {
                if threads > 1 {
                    until("the other workers did not join the pass", &|| awake_helpers() >= threads - 1);
                }
                let (a, b) = rayon::join(|| (0..1000u64).into_par_iter().sum::<u64>(), || 7u64);
                a + b
            })
        });
        assert_eq!(sum, 999 * 500 + 7);
        until("a helper outlived its pass", &|| awake_helpers() == 0);
        let r = std::panic::catch_unwind(|| in_pool(|| keep_pool_awake(|| panic!("a pass that fails"))));
        assert!(r.is_err());
        until("a helper outlived a pass that panicked", &|| awake_helpers() == 0);
    }

    #[test]
    fn a_spin_ends_by_itself_and_none_starts_beside_busy_work() {
        let _one = SPIN_TESTS.lock().unwrap_or_else(|p| p.into_inner());
        wait_for_no_spin();
        assert!(!spin_workers(Duration::from_secs(20), || true));
        assert_eq!(spinning_workers(), 0);
        assert!(!spin_workers(Duration::ZERO, || false));
        if rayon::current_num_threads() < 2 {
            return;
        }
        assert!(spin_workers(Duration::from_millis(30), || false));
        wait_for_no_spin();
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    #[test]
    fn workers_are_pinned_where_the_process_owns_its_cores_or_is_told_to() {
        use clap::ValueEnum;
        // The environment's spellings.
        assert_eq!(Pinning::from_str("0", true), Ok(Pinning::Off));
        assert_eq!(Pinning::from_str("1", true), Ok(Pinning::On));
        let four = [0, 1, 2, 3];
        // Auto: one worker per allowed core pins; fewer workers than cores do not.
        assert_eq!(pinning_cores(4, Pinning::Auto, &four), Some(vec![0, 1, 2, 3]));
        assert_eq!(pinning_cores(2, Pinning::Auto, &four), None);
        // On: the first n allowed cores, where there are enough.
        assert_eq!(pinning_cores(2, Pinning::On, &[3, 5, 7]), Some(vec![3, 5]));
        assert_eq!(pinning_cores(5, Pinning::On, &four), None);
        // Off, and a single worker: never.
        assert_eq!(pinning_cores(4, Pinning::Off, &four), None);
        assert_eq!(pinning_cores(1, Pinning::Auto, &[2]), None);
    }

    #[test]
    fn shared_parts_run_each_part_once_and_re_raise_a_panic() {
        let hits: Vec<AtomicUsize> = (0..37).map(|_| AtomicUsize::new(0)).collect();
        share_parts(hits.len(), |i| {
            hits[i].fetch_add(1, Ordering::Relaxed);
        });
        assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
        // From inside a busy pool as well (the caller is a worker).
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        let sum = AtomicUsize::new(0);
        pool.install(|| share_parts(100, |i| {
            sum.fetch_add(i, Ordering::Relaxed);
        }));
        assert_eq!(sum.load(Ordering::Relaxed), 4950);
        let r = std::panic::catch_unwind(|| share_parts(8, |i| assert!(i != 5, "part five")));
        assert!(r.is_err(), "a part's panic reaches the caller");
    }

    #[test]
    fn a_pinned_thread_runs_on_its_core_only() {
        let allowed = allowed_cores().expect("sched_getaffinity works on Linux");
        let core = *allowed.last().unwrap();
        let seen = std::thread::spawn(move || {
            pin_current_thread(core);
            allowed_cores()
        });
        assert_eq!(seen.join().unwrap(), Some(vec![core]));
    }
}
