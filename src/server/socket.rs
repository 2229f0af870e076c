//! What `/v1/stream` and `watch` share: the bounded outgoing queue with its writer task (a
//! client that stops reading fills it and is closed with 1008 instead of growing server
//! memory), close codes, and the guard that counts a socket against the connection limit and
//! lets shutdown wait for it.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures::stream::{SplitSink, SplitStream};
use futures::{SinkExt, StreamExt};
use tokio::sync::{mpsc, Notify, OwnedSemaphorePermit};

use super::AppState;

pub const CLOSE_NORMAL: u16 = 1000;
pub const CLOSE_GOING_AWAY: u16 = 1001;
pub const CLOSE_POLICY: u16 = 1008;
pub const CLOSE_TOO_BIG: u16 = 1009;

/// How long a closing writer tries to get its close frame out to a peer that is not reading.
const CLOSE_FLUSH_GRACE: Duration = Duration::from_secs(5);
/// How long to wait for the peer's close reply after ours.
const CLOSE_HANDSHAKE_GRACE: Duration = Duration::from_secs(2);

pub fn close_message(code: u16, reason: &str) -> Message {
    Message::Close(Some(CloseFrame { code, reason: reason.to_string().into() }))
}

/// The sending half of a socket: never waits; Err means the socket is gone (closed or killed).
pub struct Outbox {
    tx: mpsc::Sender<Message>,
    kill: Arc<Notify>,
    dead: Arc<AtomicBool>,
    writer: tokio::task::JoinHandle<()>,
    st: AppState,
}

#[derive(Debug)]
pub struct Gone;

impl Outbox {
    pub fn start(st: &AppState, socket: WebSocket) -> (Outbox, SplitStream<WebSocket>) {
        let (sink, stream) = socket.split();
        let (tx, rx) = mpsc::channel(st.cfg.limits.ws_send_queue.max(1));
        let kill = Arc::new(Notify::new());
        let dead = Arc::new(AtomicBool::new(false));
        let writer = tokio::spawn(write_loop(sink, rx, kill.clone(), dead.clone()));
        (Outbox { tx, kill, dead, writer, st: st.clone() }, stream)
    }

    pub fn send(&self, msg: Message) -> Result<(), Gone> {
        if self.dead.load(Ordering::Relaxed) {
            return Err(Gone);
        }
        match self.tx.try_send(msg) {
            Ok(()) => Ok(()),
            Err(mpsc::error::TrySendError::Full(_)) => {
                tracing::warn!("closing a WebSocket whose client is not reading (send queue full)");
                self.st.metrics.slow_consumer_disconnects.fetch_add(1, Ordering::Relaxed);
                self.dead.store(true, Ordering::Relaxed);
                self.kill.notify_one();
                Err(Gone)
            }
            Err(mpsc::error::TrySendError::Closed(_)) => Err(Gone),
        }
    }

    pub fn is_dead(&self) -> bool {
        self.dead.load(Ordering::Relaxed) || self.tx.is_closed()
    }

    /// Let the writer flush what is queued (a close frame last, if one was sent) and end, then
    /// wait briefly for the peer's close reply before the TCP connection goes: closing at once
    /// would make the peer's next write (a pong, its close reply) fail before it has read our
    /// close frame.
    pub async fn finish(self, mut inbound: SplitStream<WebSocket>) {
        drop(self.tx);
        let mut writer = self.writer;
        if tokio::time::timeout(CLOSE_FLUSH_GRACE, &mut writer).await.is_err() {
            writer.abort();
        }
        let _ = tokio::time::timeout(CLOSE_HANDSHAKE_GRACE, async {
            while let Some(Ok(m)) = inbound.next().await {
                if matches!(m, Message::Close(_)) {
                    break;
                }
            }
        })
        .await;
    }
}

async fn write_loop(mut sink: SplitSink<WebSocket, Message>, mut rx: mpsc::Receiver<Message>, kill: Arc<Notify>, dead: Arc<AtomicBool>) {
    let killed = loop {
        let msg = tokio::select! {
            biased;
            _ = kill.notified() => break true,
            m = rx.recv() => match m {
                Some(m) => m,
                None => break false,
            },
        };
        let is_close = matches!(msg, Message::Close(_));
        let sent = tokio::select! {
            biased;
            _ = kill.notified() => break true,
            r = sink.send(msg) => r.is_ok(),
        };
        if !sent || is_close {
            break false;
        }
    };
    dead.store(true, Ordering::Relaxed);
    if killed {
        let close = close_message(CLOSE_POLICY, "send queue full: the client is not reading its messages");
        let _ = tokio::time::timeout(CLOSE_FLUSH_GRACE, sink.send(close)).await;
    } else {
        let _ = tokio::time::timeout(CLOSE_FLUSH_GRACE, sink.flush()).await;
    }
}

/// Counts open sockets so shutdown can wait for them to finish.
#[derive(Default)]
pub struct Tracker {
    open: AtomicUsize,
    changed: Notify,
}

impl Tracker {
    pub async fn wait_idle(&self) {
        loop {
            let notified = self.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            if self.open.load(Ordering::SeqCst) == 0 {
                return;
            }
            notified.await;
        }
    }
}

/// The connection-limit permit of an HTTP request, in its extensions, so that a WebSocket
/// upgrade can keep it for the socket's lifetime instead of counting twice.
#[derive(Clone)]
pub struct ConnPermit(Arc<std::sync::Mutex<Option<OwnedSemaphorePermit>>>);

impl ConnPermit {
    pub fn new(p: OwnedSemaphorePermit) -> Self {
        Self(Arc::new(std::sync::Mutex::new(Some(p))))
    }
    pub fn take(&self) -> Option<OwnedSemaphorePermit> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).take()
    }
}

/// Held for a socket's lifetime: a connection-limit permit plus a tracker count.
pub struct SocketGuard {
    _permit: OwnedSemaphorePermit,
    st: AppState,
}

impl SocketGuard {
    /// Keep the request's permit, or take a fresh one (None when the server is full).
    pub fn acquire(st: &AppState, request_permit: Option<&ConnPermit>) -> Option<SocketGuard> {
        let permit = match request_permit.and_then(ConnPermit::take) {
            Some(p) => p,
            None => st.connections.clone().try_acquire_owned().ok()?,
        };
        st.sockets.open.fetch_add(1, Ordering::SeqCst);
        st.metrics.open_sockets.fetch_add(1, Ordering::Relaxed);
        Some(SocketGuard { _permit: permit, st: st.clone() })
    }
}

impl Drop for SocketGuard {
    fn drop(&mut self) {
        self.st.metrics.open_sockets.fetch_sub(1, Ordering::Relaxed);
        self.st.sockets.open.fetch_sub(1, Ordering::SeqCst);
        self.st.sockets.changed.notify_waiters();
    }
}

/// Whether a read error is the peer sending a message over the size limit.
pub fn is_too_big(err: &axum::Error) -> bool {
    let mut src: Option<&(dyn std::error::Error + 'static)> = Some(err);
    while let Some(e) = src {
        if let Some(tungstenite::Error::Capacity(_)) = e.downcast_ref::<tungstenite::Error>() {
            return true;
        }
        src = e.source();
    }
    false
}
