//! Running a whole multi-stage pass on one of rayon's workers.

/// Runs `f` on a rayon worker (when there are several threads and this is not one already).
/// A parallel loop started from outside the pool hands its job over and puts the caller to
/// sleep until it is done — a futex wait and wake-up per loop, dozens per frame (every conv,
/// pool and border pass of the trunk; hundreds of small splits in a beam search). From a
/// worker the loops are work-stealing splits, and the caller's thread is woken once.
pub fn in_pool<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    if rayon::current_num_threads() > 1 && rayon::current_thread_index().is_none() {
        let mut out = None;
        rayon::scope(|_| out = Some(f()));
        out.expect("rayon::scope ran its body")
    } else {
        f()
    }
}
