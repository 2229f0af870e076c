//! Which sessions are live: an open `/v1/stream` connection carries them, or a frame of
//! theirs arrived within [`LIVE_WINDOW`] (`POST /v1/frames` has no connection to watch).
//! In memory only: after a restart nothing is live until frames come again.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::time::unix_ms_now;

/// How long after its latest frame a session without an open stream still counts as live.
pub const LIVE_WINDOW: Duration = Duration::from_secs(10);

struct Live {
    streams: usize,
    /// When it first became live, Unix ms (its start time before any frame is stored).
    since_ms: i64,
    last_frame: Option<Instant>,
}

impl Live {
    fn is_live(&self) -> bool {
        self.streams > 0 || self.last_frame.is_some_and(|t| t.elapsed() < LIVE_WINDOW)
    }
}

#[derive(Default)]
pub struct LiveSessions {
    map: Mutex<HashMap<String, Live>>,
}

impl LiveSessions {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Live>> {
        self.map.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn entry<'a>(map: &'a mut HashMap<String, Live>, id: &str) -> &'a mut Live {
        map.entry(id.to_string()).or_insert_with(|| Live { streams: 0, since_ms: unix_ms_now(), last_frame: None })
    }

    /// A stream carries `id` until the guard drops.
    pub fn open_stream(self: &Arc<Self>, id: &str) -> LiveGuard {
        Self::entry(&mut self.lock(), id).streams += 1;
        LiveGuard { live: self.clone(), id: id.to_string() }
    }

    /// A frame of `id` arrived.
    pub fn touch(&self, id: &str) {
        Self::entry(&mut self.lock(), id).last_frame = Some(Instant::now());
    }

    /// After a delete: recent frames no longer make it live (an open stream still does).
    pub fn forget_frames(&self, id: &str) {
        let mut map = self.lock();
        if let Some(l) = map.get_mut(id) {
            l.last_frame = None;
            if !l.is_live() {
                map.remove(id);
            }
        }
    }

    pub fn is_live(&self, id: &str) -> bool {
        self.lock().get(id).is_some_and(Live::is_live)
    }

    /// The live sessions with the time each became live; forgets the ones no longer live.
    pub fn live(&self) -> Vec<(String, i64)> {
        let mut map = self.lock();
        map.retain(|_, l| l.is_live());
        map.iter().map(|(id, l)| (id.clone(), l.since_ms)).collect()
    }
}

/// Held by a stream connection for as long as it carries its session.
pub struct LiveGuard {
    live: Arc<LiveSessions>,
    id: String,
}

impl Drop for LiveGuard {
    fn drop(&mut self) {
        let mut map = self.live.lock();
        if let Some(l) = map.get_mut(&self.id) {
            l.streams = l.streams.saturating_sub(1);
            if !l.is_live() {
                map.remove(&self.id);
            }
        }
    }
}
