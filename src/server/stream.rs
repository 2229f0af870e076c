//! `GET /v1/stream`: live video over a WebSocket.
//!
//! Protocol (examples in `proto/README.md`): the client sends `hello`, the server answers
//! `ready`; then per frame a `frame` header (seq, boxes) followed by one binary message with
//! the JPEG/PNG/PPM bytes (or the header carries `image` as base64). Every frame gets exactly one
//! answer, in the order sent: `report`, `dropped` or `error` with its seq. When the client sends
//! faster than the model runs, the newest frame wins: a frame still waiting in the engine queue
//! is replaced by the next one of the same stream and answered `dropped: superseded`.
//! With a session name, each answer is stored in the session log before it is sent.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Extension;
use base64::Engine as _;
use futures::future::BoxFuture;
use futures::stream::FuturesOrdered;
use futures::{FutureExt, StreamExt};
use serde::Deserialize;

use super::error::ApiError;
use super::messages::{error_text, ClientMessage, ServerMessage};
use super::pipeline::{self, Answer, Origin, Stamp};
use super::socket::{
    close_message, is_too_big, ConnPermit, Outbox, SocketGuard, CLOSE_GOING_AWAY, CLOSE_NORMAL, CLOSE_POLICY, CLOSE_TOO_BIG,
};
use super::publish::Publisher;
use super::AppState;
use crate::engine::StreamKey;
use crate::protocol::BoxInput;
use crate::session::live::LiveGuard;

#[derive(Debug, Deserialize)]
pub struct StreamQuery {
    /// Session name for watchers (a `hello` may set it too).
    #[serde(default)]
    session: Option<String>,
}

pub async fn stream_ws(
    State(st): State<AppState>,
    Query(q): Query<StreamQuery>,
    headers: HeaderMap,
    permit: Option<Extension<ConnPermit>>,
    ws: WebSocketUpgrade,
) -> Response {
    // A bad key in the header is refused before the upgrade; no header means the key must come
    // in `hello` (browsers).
    let authed = match (&st.auth, super::auth::bearer(&headers)) {
        (None, _) => true,
        (Some(keys), Some(token)) if keys.accepts(token) => true,
        (Some(_), Some(_)) => return ApiError::unauthorized().into_response(),
        (Some(_), None) => false,
    };
    if st.is_shutting_down() {
        return ApiError::shutting_down().into_response();
    }
    let Some(guard) = SocketGuard::acquire(&st, permit.as_ref().map(|p| &p.0)) else {
        return ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "too_many_connections", "connection limit reached").into_response();
    };
    let max = st.cfg.limits.max_ws_message_bytes;
    ws.max_message_size(max).max_frame_size(max).on_upgrade(move |socket| async move {
        let key = st.next_stream_key();
        Connection::new(st, authed, q.session, key).run(socket).await;
        drop(guard);
    })
}

/// Answer to one frame: resolves to the text message to send.
type Pending = BoxFuture<'static, String>;

struct Connection {
    st: AppState,
    key: StreamKey,
    authed: bool,
    hello_done: bool,
    session: Option<String>,
    /// Keeps the session listed as live while this connection carries it.
    live: Option<LiveGuard>,
    /// A `frame` header waiting for its binary image: seq, boxes, client time.
    header: Option<(i64, Vec<BoxInput>, Option<f64>)>,
    next_seq: i64,
    answers: FuturesOrdered<Pending>,
    /// Publishes this connection's reports to its session's watchers, in order (made on the
    /// first report of a named session).
    publisher: Option<Arc<Publisher>>,
}

/// What the read loop does after a message.
enum Flow {
    Continue,
    Close(u16, String),
}

impl Connection {
    fn new(st: AppState, authed: bool, session: Option<String>, key: StreamKey) -> Self {
        Self { st, key, authed, hello_done: false, session, live: None, header: None, next_seq: 0, answers: FuturesOrdered::new(), publisher: None }
    }

    async fn run(mut self, socket: WebSocket) {
        let (out, mut inbound) = Outbox::start(&self.st, socket);
        let shutdown = self.st.shutdown_started();
        tokio::pin!(shutdown);
        let ping_every = Duration::from_millis(self.st.cfg.ping_interval_ms.max(10));
        let mut ping = tokio::time::interval_at(tokio::time::Instant::now() + ping_every, ping_every);
        let hello_deadline = tokio::time::sleep(Duration::from_millis(self.st.cfg.hello_timeout_ms));
        tokio::pin!(hello_deadline);
        let mut last_heard = Instant::now();
        // None: drain answers then close 1001 (shutdown); Some: close now with this code.
        let close: Option<(u16, String)> = loop {
            tokio::select! {
                biased;
                _ = &mut shutdown => break None,
                Some(text) = self.answers.next(), if !self.answers.is_empty() => {
                    if out.send(Message::Text(text.into())).is_err() { break Some((CLOSE_POLICY, String::new())); }
                }
                m = inbound.next() => match m {
                    Some(Ok(msg)) => {
                        last_heard = Instant::now();
                        match self.handle(msg, &out).await {
                            Flow::Continue => {}
                            Flow::Close(code, reason) => break Some((code, reason)),
                        }
                    }
                    Some(Err(e)) if is_too_big(&e) => {
                        let max = self.st.cfg.limits.max_ws_message_bytes;
                        break Some((CLOSE_TOO_BIG, format!("message larger than {max} bytes")));
                    }
                    // The peer closed or the connection broke: nobody to answer.
                    Some(Err(_)) | None => { out.finish(inbound).await; return; }
                },
                _ = ping.tick() => {
                    if last_heard.elapsed() > 3 * ping_every {
                        break Some((CLOSE_POLICY, "keep-alive timeout".into()));
                    }
                    let _ = out.send(Message::Ping(Bytes::new()));
                }
                _ = &mut hello_deadline, if !self.hello_done => {
                    let e = ApiError::new(StatusCode::REQUEST_TIMEOUT, "hello_timeout", "no hello received in time");
                    let _ = out.send(Message::Text(error_text(None, &e).into()));
                    break Some((CLOSE_POLICY, "no hello".into()));
                }
            }
            if out.is_dead() {
                break Some((CLOSE_POLICY, String::new()));
            }
        };
        match close {
            None => {
                // Shutdown: queued frames still run; send their answers, then say goodbye.
                if let Some((seq, _, time_ms)) = self.header.take() {
                    self.origin(seq, Instant::now(), time_ms).persist_dropped(&self.st, "shutting_down").await;
                    let _ = out.send(Message::Text(ServerMessage::Dropped { seq, reason: "shutting_down" }.to_text().into()));
                }
                while let Some(text) = self.answers.next().await {
                    if out.send(Message::Text(text.into())).is_err() {
                        break;
                    }
                }
                let _ = out.send(close_message(CLOSE_GOING_AWAY, "server shutting down"));
            }
            Some((code, reason)) => {
                let _ = out.send(close_message(code, &reason));
            }
        }
        out.finish(inbound).await;
    }

    async fn handle(&mut self, msg: Message, out: &Outbox) -> Flow {
        match msg {
            Message::Text(text) => self.handle_text(text.as_str(), out).await,
            Message::Binary(bytes) => match self.header.take() {
                Some((seq, boxes, time_ms)) => {
                    self.process(seq, bytes, boxes, time_ms).await;
                    Flow::Continue
                }
                None => {
                    let e = ApiError::bad_request("unexpected_binary", "binary message without a preceding frame header");
                    self.reply_now(error_text(None, &e));
                    Flow::Continue
                }
            },
            Message::Close(_) => Flow::Close(CLOSE_NORMAL, String::new()),
            Message::Ping(_) | Message::Pong(_) => Flow::Continue,
        }
    }

    async fn handle_text(&mut self, text: &str, out: &Outbox) -> Flow {
        let value: serde_json::Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(e) => {
                self.reply_now(error_text(None, &ApiError::bad_request("invalid_json", format!("message is not JSON: {e}"))));
                return Flow::Continue;
            }
        };
        let seq_hint = value.get("seq").and_then(|v| v.as_i64());
        let msg: ClientMessage = match serde_json::from_value(value) {
            Ok(m) => m,
            Err(e) => {
                self.reply_now(error_text(seq_hint, &ApiError::bad_request("invalid_message", e.to_string())));
                return Flow::Continue;
            }
        };
        match msg {
            ClientMessage::Hello { token, session } => {
                if self.hello_done {
                    self.reply_now(error_text(None, &ApiError::bad_request("duplicate_hello", "hello was already received")));
                    return Flow::Continue;
                }
                if !self.authed {
                    match (&self.st.auth, token) {
                        (Some(keys), Some(t)) if keys.accepts(&t) => self.authed = true,
                        _ => {
                            let _ = out.send(Message::Text(error_text(None, &ApiError::unauthorized()).into()));
                            return Flow::Close(CLOSE_POLICY, "unauthorized".into());
                        }
                    }
                }
                self.hello_done = true;
                if session.is_some() {
                    self.session = session;
                }
                self.live = self.session.as_deref().map(|s| self.st.session_log.open_stream(s));
                let cfg = &self.st.cfg;
                let ready = ServerMessage::Ready {
                    session: self.session.as_deref(),
                    model: self.st.engine.info(),
                    limits: &cfg.limits,
                    max_batch: cfg.max_batch,
                    ping_interval_s: cfg.ping_interval_ms as f64 / 1e3,
                };
                self.reply_now(ready.to_text());
                Flow::Continue
            }
            ClientMessage::Frame { seq, boxes, image, time_ms } => {
                let received = Instant::now();
                let seq = seq.unwrap_or(self.next_seq);
                self.next_seq = seq.saturating_add(1);
                if !self.hello_done {
                    let e = ApiError::bad_request("hello_required", "send hello before frames");
                    self.reply_now(error_text(Some(seq), &e));
                    return Flow::Continue;
                }
                if let Some((old, _, old_time)) = self.header.take() {
                    let e = ApiError::bad_request("missing_image", "a frame header came instead of the image of the previous one")
                        .field("image");
                    self.st.metrics.count_dropped("invalid");
                    self.reply_error(self.origin(old, received, old_time), e);
                }
                match image {
                    Some(b64) => match base64::engine::general_purpose::STANDARD.decode(b64.as_bytes()) {
                        Ok(bytes) => self.process(seq, Bytes::from(bytes), boxes, time_ms).await,
                        Err(e) => {
                            self.st.metrics.count_dropped("invalid");
                            let e = ApiError::bad_request("invalid_base64", e.to_string()).field("image");
                            self.reply_error(self.origin(seq, received, time_ms), e);
                        }
                    },
                    None => self.header = Some((seq, boxes, time_ms)),
                }
                Flow::Continue
            }
        }
    }

    /// Queue an answer that is already known; it still goes out after earlier frames' answers.
    fn reply_now(&mut self, text: String) {
        self.answers.push_back(futures::future::ready(text).boxed());
    }

    fn origin(&self, seq: i64, received: Instant, time_ms: Option<f64>) -> Origin {
        Origin::new(self.session.clone(), Some(seq), received, time_ms)
    }

    /// Answer a frame with an error, after storing it as rejected; still in order.
    fn reply_error(&mut self, origin: Origin, e: ApiError) {
        let st = self.st.clone();
        self.answers.push_back(
            async move {
                origin.persist_error(&st, &e).await;
                error_text(origin.seq, &e)
            }
            .boxed(),
        );
    }

    async fn process(&mut self, seq: i64, image: Bytes, boxes: Vec<BoxInput>, time_ms: Option<f64>) {
        let received = Instant::now();
        let origin = self.origin(seq, received, time_ms);
        let st = self.st.clone();
        let source = match pipeline::admit(&st, image, boxes) {
            Ok(s) => s,
            Err(e) => {
                st.metrics.count_dropped("invalid");
                self.reply_error(origin, e);
                return;
            }
        };
        let rx = match pipeline::submit(&st, source, Some(self.key)) {
            Ok(rx) => rx,
            Err(mut answer) => {
                if let Answer::Dropped(reason) = &answer {
                    st.metrics.count_dropped(reason);
                }
                self.answers.push_back(
                    async move {
                        origin.persist_answer(&st, &mut answer).await;
                        render(answer, seq)
                    }
                    .boxed(),
                );
                return;
            }
        };
        let session = self.session.clone();
        let stamp = Stamp { received, session: session.clone(), seq: Some(seq) };
        let publisher = session.as_ref().map(|_| self.publisher.get_or_insert_with(|| Arc::new(Publisher::start(&st))).clone());
        self.answers.push_back(
            async move {
                let (mut answer, frame) = pipeline::await_outcome(&st, rx, stamp).await;
                origin.persist_answer(&st, &mut answer).await;
                let text = render_ref(&answer, seq);
                if let (Answer::Report(_), Some(s), Some(p)) = (&answer, &session, publisher) {
                    p.publish(s, text.clone(), frame);
                }
                text
            }
            .boxed(),
        );
    }
}

/// The text message for an answer.
fn render(answer: Answer, seq: i64) -> String {
    render_ref(&answer, seq)
}

fn render_ref(answer: &Answer, seq: i64) -> String {
    match answer {
        Answer::Report(report) => ServerMessage::Report(report).to_text(),
        Answer::Dropped(reason) => ServerMessage::Dropped { seq, reason }.to_text(),
        Answer::Error(e) => error_text(Some(seq), e),
    }
}
