//! Two threads in lockstep for the beam search's large products (issue #8, log entry 35).
//!
//! At the paper widths a beam step is ~35 products of 5 rows against 0.5–2 MB weights, split
//! over the two pool threads because two cores stream a weight twice as fast. A `rayon::join`
//! per product paid a thread wake-up each time (the idle worker sleeps on a futex between
//! products; `perf` put ~10 % of the samples in the scheduler). Here the second pool thread
//! joins the search once and spins beside it: the leader posts each product as numbered parts
//! (halves of the weight's 64-column panels), both threads claim parts from one atomic
//! counter, and the leader goes on when every part is done. Which thread computes a part does
//! not change its arithmetic, so the results are the same bits as on one thread. (With
//! AVX-512 the default model's small products gain nothing from it, log entry 33, and do not
//! split; with AVX2 they do, entry 93: `small_gemm::PARALLEL_MIN_WEIGHTS_AVX2`.)
//!
//! The helper is never waited for: if it has not arrived, or is descheduled, the leader claims
//! every part itself. It only delays the leader by the one part it is computing.

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU32, AtomicU64, Ordering};

/// Empty polls of the helper before it starts yielding its core between polls (≈ 10–50 µs):
/// between two products it should answer at once; while the leader spends longer on the rest
/// of a step (attention, the beam bookkeeping) it should not hold a core another thread of
/// the process (the preparer's JPEG decode) may want.
const SPINS_BEFORE_YIELD: u32 = 1 << 14;

/// The shared state of one search's leader and helper.
pub struct PanelTeam {
    posted: CacheLine<Posted>,
    done: CacheLine<Done>,
}

/// What the leader writes and the helper polls, on one cache line: a claim brings the job
/// with it.
struct Posted {
    /// The posted job: a pointer to the leader's `&(dyn Fn(usize) + Sync)`, valid while the
    /// job has unclaimed or unfinished parts.
    job: AtomicPtr<()>,
    /// `epoch << 32 | parts << 16 | next unclaimed part`; only the leader posts epochs.
    claim: AtomicU64,
    /// Set when the leader is done (or unwinding): the helper returns.
    closed: AtomicBool,
}

/// What the helper writes and the leader polls, on a line of its own.
struct Done {
    /// Parts of the current job finished by the helper.
    helped: AtomicU32,
    /// A part panicked on the helper's thread (the leader re-raises it).
    poisoned: AtomicBool,
}

#[repr(align(64))]
struct CacheLine<T>(T);

impl<T> std::ops::Deref for CacheLine<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.0
    }
}

const PART_BITS: u32 = 16;
const PART_MASK: u64 = (1 << PART_BITS) - 1;

impl PanelTeam {
    fn new() -> Self {
        Self {
            posted: CacheLine(Posted {
                job: AtomicPtr::new(std::ptr::null_mut()),
                claim: AtomicU64::new(0),
                closed: AtomicBool::new(false),
            }),
            done: CacheLine(Done { helped: AtomicU32::new(0), poisoned: AtomicBool::new(false) }),
        }
    }

    /// Runs `leader` on a rayon worker with a second worker helping its [`Self::split`]s.
    /// Only worth it with two idle pool threads; with one, `leader` runs alone (the helper
    /// closure, left to the same thread, finds the team closed and returns).
    pub fn run<T: Send>(leader: impl FnOnce(&PanelTeam) -> T + Send) -> T {
        let team = PanelTeam::new();
        let (out, ()) = rayon::join(
            || {
                let _close = CloseOnDrop(&team);
                leader(&team)
            },
            || team.help(),
        );
        out
    }

    /// Calls `part(i)` for every `i < parts`, on this thread and the helper's, and returns
    /// when all are done. Call from the leader only (the closure given to [`Self::run`]).
    pub fn split(&self, parts: usize, part: impl Fn(usize) + Sync) {
        if parts <= 1 {
            (0..parts).for_each(&part);
            return;
        }
        assert!(parts as u64 <= PART_MASK, "team: {parts} parts in one job");
        let part: &(dyn Fn(usize) + Sync) = &part;
        self.posted.job.store(&part as *const &(dyn Fn(usize) + Sync) as *mut (), Ordering::Relaxed);
        self.done.helped.store(0, Ordering::Relaxed);
        let epoch = (self.posted.claim.load(Ordering::Relaxed) >> 32) + 1;
        // Release: the helper that claims a part of this epoch sees the job and the reset count.
        self.posted.claim.store(epoch << 32 | (parts as u64) << PART_BITS, Ordering::Release);
        let (mut mine, mut panicked) = (0, None);
        loop {
            let next = (self.posted.claim.fetch_add(1, Ordering::AcqRel) & PART_MASK) as usize;
            if next >= parts {
                break;
            }
            // A panic here must wait for the helper too: it may be running `part` right now.
            if let Err(p) = catch_unwind(AssertUnwindSafe(|| part(next))) {
                panicked.get_or_insert(p);
            }
            mine += 1;
        }
        // Acquire: the helper's outputs are visible once its count is.
        while self.done.helped.load(Ordering::Acquire) as usize + mine < parts {
            std::hint::spin_loop();
        }
        if let Some(p) = panicked {
            resume_unwind(p);
        }
        if self.done.poisoned.load(Ordering::Relaxed) {
            panic!("team: a part panicked on the helper thread");
        }
    }

    /// The helper's loop: claim parts of posted jobs until the leader closes the team.
    fn help(&self) {
        let mut idle = 0u32;
        while !self.posted.closed.load(Ordering::Acquire) {
            let c = self.posted.claim.load(Ordering::Acquire);
            let (parts, next) = ((c >> PART_BITS) & PART_MASK, c & PART_MASK);
            if next < parts {
                if self.posted.claim.compare_exchange_weak(c, c + 1, Ordering::AcqRel, Ordering::Relaxed).is_ok() {
                    // SAFETY: the claim succeeded, so the job of this epoch has an unfinished
                    // part (ours) and the leader keeps its closure alive until it is counted.
                    let part = unsafe { &*(self.posted.job.load(Ordering::Relaxed) as *const &(dyn Fn(usize) + Sync)) };
                    if catch_unwind(AssertUnwindSafe(|| part(next as usize))).is_err() {
                        self.done.poisoned.store(true, Ordering::Relaxed);
                    }
                    self.done.helped.fetch_add(1, Ordering::Release);
                    idle = 0;
                }
                continue;
            }
            idle = idle.saturating_add(1);
            if idle < SPINS_BEFORE_YIELD {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
    }
}

struct CloseOnDrop<'a>(&'a PanelTeam);

impl Drop for CloseOnDrop<'_> {
    fn drop(&mut self) {
        self.0.posted.closed.store(true, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    fn pool(threads: usize) -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
    }

    /// Every part runs exactly once per job, over thousands of jobs of varied sizes, whether
    /// a helper is there (two threads) or not (one).
    #[test]
    fn every_part_runs_once() {
        for threads in [1, 2] {
            let counts: Vec<AtomicUsize> = (0..64).map(|_| AtomicUsize::new(0)).collect();
            let helper_parts = AtomicUsize::new(0);
            let jobs = pool(threads).install(|| {
                PanelTeam::run(|team| {
                    let leader = std::thread::current().id();
                    for job in 0..3000 {
                        let parts = 1 + job % 64;
                        team.split(parts, |i| {
                            counts[i].fetch_add(1, Ordering::Relaxed);
                            if std::thread::current().id() != leader {
                                helper_parts.fetch_add(1, Ordering::Relaxed);
                            }
                        });
                        // All parts of this job are done when split returns.
                        let done: usize = counts.iter().map(|c| c.load(Ordering::Relaxed)).sum();
                        assert_eq!(done, (0..=job).map(|j| 1 + j % 64).sum::<usize>(), "job {job}");
                    }
                    3000
                })
            });
            for (i, c) in counts.iter().enumerate() {
                let want = (0..jobs).filter(|j| j % 64 >= i).count();
                assert_eq!(c.load(Ordering::Relaxed), want, "{threads} thread(s), part {i}");
            }
            if threads == 1 {
                assert_eq!(helper_parts.load(Ordering::Relaxed), 0);
            }
        }
    }

    #[test]
    fn a_panicking_part_on_either_thread_reaches_the_caller() {
        let result = std::panic::catch_unwind(|| {
            pool(2).install(|| {
                PanelTeam::run(|team| {
                    for _ in 0..1000 {
                        team.split(8, |i| assert!(i != 5, "part 5 fails"));
                    }
                })
            })
        });
        assert!(result.is_err());
    }
}
