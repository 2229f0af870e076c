//! `GET /v1/sessions/{id}/watch`: read-only subscribers of one session's reports (and, with
//! `?frames=1`, a downscaled JPEG of each frame, sent as a binary message right after its
//! report). Publishing never waits on a watcher: each has a bounded broadcast lane, a lagging
//! one is told how many events it missed.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use axum::body::Bytes;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Query, State};
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use axum::Extension;
use futures::StreamExt;
use serde::Deserialize;
use tokio::sync::broadcast;

use super::error::ApiError;
use super::socket::{close_message, ConnPermit, Outbox, SocketGuard, CLOSE_GOING_AWAY};
use super::AppState;

/// Events buffered per watcher before it counts as lagging.
const WATCH_LANE: usize = 64;

/// One published frame.
#[derive(Debug)]
pub struct WatchEvent {
    /// The `{"type":"report",…}` text, serialised once for all watchers.
    pub report_json: String,
    pub preview: Option<Bytes>,
}

struct Channel {
    tx: broadcast::Sender<Arc<WatchEvent>>,
    frame_watchers: Arc<AtomicUsize>,
}

#[derive(Default)]
pub struct SessionHub {
    sessions: Mutex<HashMap<String, Channel>>,
}

impl SessionHub {
    /// Whether anyone watching `session` wants previews (so publishers know to make one).
    pub fn wants_frames(&self, session: &str) -> bool {
        let map = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        map.get(session).is_some_and(|c| c.frame_watchers.load(Ordering::Relaxed) > 0)
    }

    pub fn publish(&self, session: &str, event: WatchEvent) {
        let map = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = map.get(session) {
            let _ = c.tx.send(Arc::new(event));
        }
    }

    fn subscribe(self: &Arc<Self>, session: &str, frames: bool) -> Subscription {
        let mut map = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        let c = map
            .entry(session.to_string())
            .or_insert_with(|| Channel { tx: broadcast::channel(WATCH_LANE).0, frame_watchers: Arc::new(AtomicUsize::new(0)) });
        if frames {
            c.frame_watchers.fetch_add(1, Ordering::Relaxed);
        }
        Subscription { hub: self.clone(), session: session.to_string(), frames, rx: Some(c.tx.subscribe()) }
    }
}

/// Unsubscribes on drop and forgets the session once nobody watches it.
struct Subscription {
    hub: Arc<SessionHub>,
    session: String,
    frames: bool,
    rx: Option<broadcast::Receiver<Arc<WatchEvent>>>,
}

impl Drop for Subscription {
    fn drop(&mut self) {
        drop(self.rx.take());
        let mut map = self.hub.sessions.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = map.get(&self.session) {
            if self.frames {
                c.frame_watchers.fetch_sub(1, Ordering::Relaxed);
            }
            if c.tx.receiver_count() == 0 {
                map.remove(&self.session);
            }
        }
    }
}

#[derive(Debug, Deserialize)]
pub struct WatchQuery {
    /// `1`/`true`: also send a JPEG preview of each frame.
    #[serde(default)]
    frames: Option<String>,
    /// API key for browsers, which cannot set an Authorization header on a WebSocket.
    #[serde(default)]
    token: Option<String>,
}

pub async fn watch_ws(
    State(st): State<AppState>,
    Path(session): Path<String>,
    Query(q): Query<WatchQuery>,
    headers: HeaderMap,
    permit: Option<Extension<ConnPermit>>,
    ws: WebSocketUpgrade,
) -> Response {
    if !watch_authorized(&st, &headers, q.token.as_deref()) {
        return ApiError::unauthorized().into_response();
    }
    let frames = matches!(q.frames.as_deref(), Some("1" | "true" | "yes"));
    let Some(guard) = SocketGuard::acquire(&st, permit.as_ref().map(|p| &p.0)) else {
        return ApiError::new(axum::http::StatusCode::SERVICE_UNAVAILABLE, "too_many_connections", "connection limit reached")
            .into_response();
    };
    let max = st.cfg.limits.max_ws_message_bytes;
    ws.max_message_size(max).max_frame_size(max).on_upgrade(move |socket| run_watch(st, socket, session, frames, guard))
}

/// `watch` needs only the header key; browsers put it in `?token=` instead (it cannot carry a hello).
pub fn watch_authorized(st: &AppState, headers: &HeaderMap, query_token: Option<&str>) -> bool {
    match &st.auth {
        None => true,
        Some(keys) => super::auth::bearer(headers).or(query_token).is_some_and(|t| keys.accepts(t)),
    }
}

async fn run_watch(st: AppState, socket: WebSocket, session: String, frames: bool, _guard: SocketGuard) {
    let mut sub = st.sessions.subscribe(&session, frames);
    let mut rx = sub.rx.take().expect("fresh subscription");
    let (out, mut inbound) = Outbox::start(&st, socket);
    let shutdown = st.shutdown_started();
    tokio::pin!(shutdown);
    let hello = serde_json::json!({"type": "watching", "session": session, "frames": frames}).to_string();
    let _ = out.send(Message::Text(hello.into()));
    loop {
        tokio::select! {
            _ = &mut shutdown => {
                let _ = out.send(close_message(CLOSE_GOING_AWAY, "server shutting down"));
                break;
            }
            ev = rx.recv() => match ev {
                Ok(ev) => {
                    if out.send(Message::Text(ev.report_json.clone().into())).is_err() { break; }
                    if frames {
                        if let Some(jpeg) = &ev.preview {
                            if out.send(Message::Binary(jpeg.clone())).is_err() { break; }
                        }
                    }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    let msg = serde_json::json!({"type": "lagged", "missed": n}).to_string();
                    if out.send(Message::Text(msg.into())).is_err() { break; }
                }
                Err(broadcast::error::RecvError::Closed) => break,
            },
            m = inbound.next() => match m {
                // Watchers are read-only: anything they send is ignored.
                Some(Ok(_)) => {}
                Some(Err(_)) | None => break,
            },
        }
    }
    sub.rx = Some(rx);
    drop(sub);
    out.finish(inbound).await;
}
