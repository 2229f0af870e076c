//! The engine's bounded two-stage job queue and the dynamic batcher that drains it.
//!
//! A job is first *pending* (as the server handed it over, usually still encoded), then taken by a
//! preparer thread (decode + the model's preprocessing), then *ready* for the model. Splitting
//! the stages lets the preparer get frame k+1 ready while the model runs frame k, and lets
//! newest-frame-wins act before the decode: a job replaced while pending is never decoded.
//!
//! Admission is decided at `push`, at once: a full queue rejects (the caller answers 429 /
//! `dropped: overloaded`) instead of making anyone wait. A job tagged with a stream key replaces
//! that stream's job still pending; a prepared job replaces that stream's job still ready. The
//! replaced job is handed back so its sender can be told it was superseded. Both keep the old
//! job's place in line: the stream does not lose its turn.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::{Job, StreamKey};

/// Why a job was not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubmitError {
    /// The queue is full.
    Overloaded,
    /// The engine is draining for shutdown.
    ShuttingDown,
}

pub(crate) struct JobQueue {
    state: Mutex<QueueState>,
    /// Wakes preparers: a job became pending, or the queue closed.
    to_prepare: Condvar,
    /// Wakes workers: a job became ready, or the last preparation after closing ended.
    to_run: Condvar,
    capacity: usize,
}

struct QueueState {
    pending: VecDeque<Job>,
    /// Streams of the jobs in a preparer's hands now (`None` for untagged ones).
    preparing: Vec<Option<StreamKey>>,
    ready: VecDeque<Job>,
    closed: bool,
}

impl QueueState {
    fn waiting(&self) -> usize {
        self.pending.len() + self.preparing.len() + self.ready.len()
    }

    /// Workers may stop: closed and nothing left in any stage.
    fn drained(&self) -> bool {
        self.closed && self.pending.is_empty() && self.preparing.is_empty() && self.ready.is_empty()
    }
}

impl JobQueue {
    pub(crate) fn new(capacity: usize) -> Self {
        Self {
            state: Mutex::new(QueueState { pending: VecDeque::new(), preparing: Vec::new(), ready: VecDeque::new(), closed: false }),
            to_prepare: Condvar::new(),
            to_run: Condvar::new(),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> MutexGuard<'_, QueueState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queue `job` for preparation. Ok(Some(old)) when it replaced `old` of the same stream.
    // The Ok variant carries a whole `Job` too, so boxing the rejected one would not shrink
    // the Result; it would only add an allocation on the reject path.
    #[allow(clippy::result_large_err)]
    pub(crate) fn push(&self, job: Job) -> Result<Option<Job>, (SubmitError, Job)> {
        let mut st = self.lock();
        if st.closed {
            return Err((SubmitError::ShuttingDown, job));
        }
        let mut replaces_later = false;
        if let Some(key) = job.stream {
            if let Some(slot) = st.pending.iter_mut().find(|j| j.stream == Some(key)) {
                return Ok(Some(std::mem::replace(slot, job)));
            }
            // Its ready (or being prepared) frame will be replaced by this one once it is
            // prepared, so it takes no new slot for good: admit it even when full.
            replaces_later = st.ready.iter().any(|j| j.stream == Some(key)) || st.preparing.contains(&Some(key));
        }
        if !replaces_later && st.waiting() >= self.capacity {
            return Err((SubmitError::Overloaded, job));
        }
        st.pending.push_back(job);
        drop(st);
        self.to_prepare.notify_one();
        Ok(None)
    }

    /// Frames waiting in any stage (pending, being prepared, ready).
    pub(crate) fn len(&self) -> usize {
        self.lock().waiting()
    }

    /// Frames prepared and waiting for the model.
    pub(crate) fn ready_len(&self) -> usize {
        self.lock().ready.len()
    }

    /// Refuse new jobs; preparers and workers finish what is queued, then their `next_*`
    /// return None.
    pub(crate) fn close(&self) {
        self.lock().closed = true;
        self.to_prepare.notify_all();
        self.to_run.notify_all();
    }

    /// For a preparer: block until a job is pending and take it (oldest first). None once
    /// closed and nothing is pending. Pair every Some with `finish_preparing`.
    pub(crate) fn next_to_prepare(&self) -> Option<Job> {
        let mut st = self.lock();
        loop {
            if let Some(job) = st.pending.pop_front() {
                st.preparing.push(job.stream);
                return Some(job);
            }
            if st.closed {
                return None;
            }
            st = self.to_prepare.wait(st).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// For a preparer: the job taken from `next_to_prepare` is done. `Some(job)`: it is ready
    /// for the model; the result is the same stream's ready job it replaced, if any. `None`:
    /// preparation failed (the preparer answered the job itself).
    pub(crate) fn finish_preparing(&self, stream: Option<StreamKey>, job: Option<Job>) -> Option<Job> {
        let mut st = self.lock();
        if let Some(i) = st.preparing.iter().position(|s| *s == stream) {
            st.preparing.swap_remove(i);
        }
        let replaced = job.and_then(|job| {
            let slot = job.stream.and_then(|key| st.ready.iter_mut().find(|j| j.stream == Some(key)));
            match slot {
                Some(slot) => Some(std::mem::replace(slot, job)),
                None => {
                    st.ready.push_back(job);
                    None
                }
            }
        });
        let wake_all = st.drained();
        drop(st);
        if wake_all {
            self.to_run.notify_all();
        } else {
            self.to_run.notify_one();
        }
        replaced
    }

    /// For a worker: block until at least one job is ready, then gather up to `max_batch` jobs,
    /// waiting at most `max_wait` after the first for more to arrive. None once closed and
    /// every stage is empty.
    pub(crate) fn next_batch(&self, max_batch: usize, max_wait: Duration) -> Option<Vec<Job>> {
        let mut st = self.lock();
        while st.ready.is_empty() {
            if st.drained() {
                return None;
            }
            st = self.to_run.wait(st).unwrap_or_else(|p| p.into_inner());
        }
        let mut batch = Vec::with_capacity(max_batch);
        let deadline = Instant::now() + max_wait;
        loop {
            while batch.len() < max_batch {
                match st.ready.pop_front() {
                    Some(j) => batch.push(j),
                    None => break,
                }
            }
            let now = Instant::now();
            let nothing_coming = st.closed && st.pending.is_empty() && st.preparing.is_empty();
            if batch.len() >= max_batch || nothing_coming || now >= deadline {
                break;
            }
            st = self.to_run.wait_timeout(st, deadline - now).unwrap_or_else(|p| p.into_inner()).0;
        }
        Some(batch)
    }
}
