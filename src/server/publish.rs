//! Publishing reports to a session's watchers off the answer path. The client's answer goes out
//! first; the watch preview (downscale + JPEG of the decoded frame, a few ms) is made afterwards
//! on the blocking pool, and one task per publisher keeps the watchers' events in frame order.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use tokio::sync::mpsc;

use super::watch::{SessionHub, WatchEvent};
use super::{pipeline, AppState};
use crate::engine::model::FrameInput;

/// Previews being made or waiting, per publisher; beyond it reports go out without one, so a
/// slow encoder never holds decoded frames without bound.
const MAX_PREVIEWS_IN_FLIGHT: usize = 4;

struct Publication {
    session: String,
    report_json: String,
    /// The decoded frame, when a watcher wants previews.
    frame: Option<Box<FrameInput>>,
}

/// Publishes one connection's (or request's) reports in the order given.
pub struct Publisher {
    tx: mpsc::UnboundedSender<Publication>,
    in_flight: Arc<AtomicUsize>,
    hub: Arc<SessionHub>,
}

impl Publisher {
    /// Start the publishing task; it ends when the Publisher is dropped and its queue is done.
    pub fn start(st: &AppState) -> Publisher {
        let (tx, mut rx) = mpsc::unbounded_channel::<Publication>();
        let in_flight = Arc::new(AtomicUsize::new(0));
        let (hub, side, count) = (st.sessions.clone(), st.cfg.limits.watch_frame_side, in_flight.clone());
        tokio::spawn(async move {
            while let Some(p) = rx.recv().await {
                let preview = match p.frame {
                    Some(frame) => {
                        let jpeg = pipeline::preview(frame, side).await;
                        count.fetch_sub(1, Ordering::Relaxed);
                        jpeg
                    }
                    None => None,
                };
                hub.publish(&p.session, WatchEvent { report_json: p.report_json, preview });
            }
        });
        Publisher { tx, in_flight, hub: st.sessions.clone() }
    }

    /// Publish a report (its `{"type":"report",…}` text); `frame` is used for a preview if a
    /// watcher of `session` wants one.
    pub fn publish(&self, session: &str, report_json: String, frame: Option<Box<FrameInput>>) {
        let frame = frame.filter(|_| self.hub.wants_frames(session)).filter(|_| {
            let taken = self.in_flight.fetch_add(1, Ordering::Relaxed) < MAX_PREVIEWS_IN_FLIGHT;
            if !taken {
                self.in_flight.fetch_sub(1, Ordering::Relaxed);
            }
            taken
        });
        let _ = self.tx.send(Publication { session: session.to_string(), report_json, frame });
    }
}
