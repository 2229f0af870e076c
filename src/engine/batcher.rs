//! The engine's bounded job queue and the dynamic batcher that drains it.
//!
//! Admission is decided at `push`, at once: a full queue rejects (the caller answers 429 /
//! `dropped: overloaded`) instead of making anyone wait. A job tagged with a stream key replaces
//! that stream's job still waiting in the queue (newest frame wins for live video); the replaced
//! job is handed back so its sender can be told it was superseded.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use super::Job;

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
    wake: Condvar,
    capacity: usize,
}

struct QueueState {
    jobs: VecDeque<Job>,
    closed: bool,
}

impl JobQueue {
    pub(crate) fn new(capacity: usize) -> Self {
        Self { state: Mutex::new(QueueState { jobs: VecDeque::new(), closed: false }), wake: Condvar::new(), capacity: capacity.max(1) }
    }

    /// Queue `job`. Ok(Some(old)) when it replaced `old` of the same stream.
    pub(crate) fn push(&self, job: Job) -> Result<Option<Job>, (SubmitError, Job)> {
        let mut st = self.state.lock().unwrap_or_else(|p| p.into_inner());
        if st.closed {
            return Err((SubmitError::ShuttingDown, job));
        }
        if let Some(key) = job.stream {
            if let Some(slot) = st.jobs.iter_mut().find(|j| j.stream == Some(key)) {
                // Keep the old job's place in line: the stream does not lose its turn.
                let old = std::mem::replace(slot, job);
                return Ok(Some(old));
            }
        }
        if st.jobs.len() >= self.capacity {
            return Err((SubmitError::Overloaded, job));
        }
        st.jobs.push_back(job);
        drop(st);
        self.wake.notify_one();
        Ok(None)
    }

    pub(crate) fn len(&self) -> usize {
        self.state.lock().unwrap_or_else(|p| p.into_inner()).jobs.len()
    }

    /// Refuse new jobs; workers finish what is queued, then `next_batch` returns None.
    pub(crate) fn close(&self) {
        self.state.lock().unwrap_or_else(|p| p.into_inner()).closed = true;
        self.wake.notify_all();
    }

    /// Block until at least one job is queued, then gather up to `max_batch` jobs, waiting at
    /// most `max_wait` after the first for more to arrive. None once closed and empty.
    pub(crate) fn next_batch(&self, max_batch: usize, max_wait: Duration) -> Option<Vec<Job>> {
        let mut st = self.state.lock().unwrap_or_else(|p| p.into_inner());
        while st.jobs.is_empty() {
            if st.closed {
                return None;
            }
            st = self.wake.wait(st).unwrap_or_else(|p| p.into_inner());
        }
        let mut batch = Vec::with_capacity(max_batch);
        let deadline = Instant::now() + max_wait;
        loop {
            while batch.len() < max_batch {
                match st.jobs.pop_front() {
                    Some(j) => batch.push(j),
                    None => break,
                }
            }
            let now = Instant::now();
            if batch.len() >= max_batch || st.closed || now >= deadline {
                break;
            }
            st = self.wake.wait_timeout(st, deadline - now).unwrap_or_else(|p| p.into_inner()).0;
        }
        Some(batch)
    }
}
