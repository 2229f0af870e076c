//! Postoperative session reports (issue #6): every answered frame of a named session is
//! stored (SQLite, no pixels) and aggregated on request into a report of who did what to which
//! tissue, when and for how long.
//!
//! Flow: the server answers a frame → [`SessionLog::record`] hands it to the writer thread
//! (`writer.rs`) and waits for its commit → the answer goes out. Reports are computed from the
//! stored frames ([`aggregate`]) and rendered as JSON, Markdown or HTML.
//!
//! Frames without a session id (`POST /v1/frames` without `session`, a stream without one)
//! are not stored: nothing could report on them, and keeping anonymous frames would only
//! hold data nobody asked to keep.

pub mod aggregate;
pub mod error;
mod format;
pub mod html;
pub mod hysteresis;
pub mod live;
pub mod markdown;
pub mod migrations;
pub mod record;
pub mod report;
pub mod retention;
pub mod store;
pub mod summary;
pub mod time;
pub mod writer;

use std::path::Path;
use std::sync::Arc;

use error::Result;
pub use error::SessionError;
pub use hysteresis::Smoothing;
use live::{LiveGuard, LiveSessions};
pub use record::{FrameRecord, FrameStatus, StoredFrame};
pub use report::SessionReport;
use store::{NewFrame, Store, StoredSession};
pub use summary::SessionSummary;
use writer::Writer;

use crate::protocol::ModelRef;

/// Make the report of a stored session from its frames.
pub fn build_report(session: &StoredSession, frames: &[StoredFrame], smoothing: Smoothing, live: bool) -> SessionReport {
    SessionReport {
        session: session.id.clone(),
        generated_at: time::rfc3339(time::unix_ms_now()),
        started_at: Some(time::rfc3339(session.created_ms)),
        last_frame_at: Some(time::rfc3339(session.last_frame_ms)),
        live,
        model: session.model.clone(),
        timeline: aggregate::aggregate(frames, smoothing),
    }
}

/// The server's sessions: the store, its writer and who is live. Every method that touches
/// SQLite runs it off the async threads.
pub struct SessionLog {
    store: Arc<Store>,
    writer: Writer,
    live: Arc<LiveSessions>,
}

impl SessionLog {
    /// On `data_dir` (created if missing), or in memory without one.
    pub fn open(data_dir: Option<&Path>) -> Result<SessionLog> {
        let store = match data_dir {
            Some(dir) => Store::open_dir(dir)?,
            None => Store::in_memory()?,
        };
        Self::with_store(store)
    }

    pub fn with_store(store: Store) -> Result<SessionLog> {
        let store = Arc::new(store);
        let writer = Writer::start(store.clone()).map_err(|e| SessionError::WriteFailed(format!("starting the writer thread: {e}")))?;
        Ok(SessionLog { store, writer, live: Arc::default() })
    }

    pub fn store(&self) -> &Arc<Store> {
        &self.store
    }

    /// Store one answered frame of `session`; resolves once it is committed.
    pub async fn record(&self, session: &str, frame: FrameRecord, model: Option<ModelRef>) -> Result<()> {
        self.live.touch(session);
        self.writer.insert(NewFrame { session: session.to_string(), frame, model }).await
    }

    /// Mark `session` live while the guard is held (a stream connection).
    pub fn open_stream(&self, session: &str) -> LiveGuard {
        self.live.open_stream(session)
    }

    pub fn is_live(&self, session: &str) -> bool {
        self.live.is_live(session)
    }

    async fn blocking<T: Send + 'static>(&self, f: impl FnOnce(&Store) -> Result<T> + Send + 'static) -> Result<T> {
        let store = self.store.clone();
        tokio::task::spawn_blocking(move || f(&store))
            .await
            .unwrap_or_else(|e| Err(SessionError::WriteFailed(format!("store task failed: {e}"))))
    }

    /// Stored sessions (most recent first), then live ones with no stored frame yet.
    pub async fn list(&self) -> Result<Vec<SessionSummary>> {
        let stored = self.blocking(|s| s.sessions()).await?;
        let live = self.live.live();
        let mut out: Vec<SessionSummary> =
            stored.iter().map(|s| SessionSummary::stored(s, live.iter().any(|(id, _)| *id == s.id))).collect();
        let mut fresh: Vec<&(String, i64)> = live.iter().filter(|(id, _)| !stored.iter().any(|s| &s.id == id)).collect();
        fresh.sort();
        out.extend(fresh.into_iter().map(|(id, since)| SessionSummary::live_only(id, *since)));
        Ok(out)
    }

    /// A session's summary and a page of its frames (in arrival order).
    pub async fn detail(&self, id: &str, offset: u64, limit: u64) -> Result<(SessionSummary, Vec<StoredFrame>)> {
        let owned = id.to_string();
        let (session, frames) = self.blocking(move |s| Ok((s.session(&owned)?, s.frames(&owned, offset, limit)?))).await?;
        let live = self.live.live().into_iter().find(|(s, _)| s == id);
        match (session, live) {
            (Some(s), live) => Ok((SessionSummary::stored(&s, live.is_some()), frames)),
            (None, Some((_, since))) => Ok((SessionSummary::live_only(id, since), Vec::new())),
            (None, None) => Err(SessionError::NotFound(id.to_string())),
        }
    }

    pub async fn report(&self, id: &str, smoothing: Smoothing) -> Result<SessionReport> {
        let owned = id.to_string();
        let (session, frames) = self.blocking(move |s| Ok((s.session(&owned)?, s.all_frames(&owned)?))).await?;
        let live = self.is_live(id);
        match session {
            Some(s) => Ok(build_report(&s, &frames, smoothing, live)),
            None if live => {
                let empty = StoredSession {
                    id: id.to_string(),
                    created_ms: time::unix_ms_now(),
                    last_frame_ms: time::unix_ms_now(),
                    frames_processed: 0,
                    frames_dropped: 0,
                    frames_rejected: 0,
                    model: None,
                };
                let mut r = build_report(&empty, &[], smoothing, true);
                r.last_frame_at = None;
                Ok(r)
            }
            None => Err(SessionError::NotFound(id.to_string())),
        }
    }

    /// Delete every row of a session (after the frames queued before this call); returns how
    /// many frames went. A session with an open stream stays live and its next frames start it
    /// afresh; one fed by `POST /v1/frames` stops being live.
    pub async fn delete(&self, id: &str) -> Result<u64> {
        let deleted = self.writer.delete(id.to_string()).await?;
        self.live.forget_frames(id);
        Ok(deleted)
    }

    pub async fn delete_older_than(&self, cutoff_ms: i64) -> Result<Vec<String>> {
        self.writer.retain(cutoff_ms).await
    }

    /// Commit what is queued and stop the writer (blocking; call at shutdown).
    pub fn close(&self) {
        self.writer.close();
    }
}
