//! A client of the server's `/v1/stream` WebSocket: `hello` → `ready`, then per frame a `frame`
//! header + the binary image, paced at a frame rate (or lock-step), pairing every answer
//! (`report` / `dropped` / `error`, in order, by `seq`) with its send time. Used by
//! `surgscene stream` and by the `serve --demo` source, so both exercise the real path.

use std::collections::VecDeque;
use std::future::Future;
use std::time::{Duration, Instant};

use futures::stream::BoxStream;
use futures::{SinkExt, StreamExt};
use serde::Deserialize;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::protocol::CloseFrame;
use tokio_tungstenite::tungstenite::Message;

use super::summary::{CloseInfo, Summary};
use crate::protocol::{BoxInput, Report};

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// How long to wait for `ready`, and for the last answers once every frame is out.
const READY_TIMEOUT: Duration = Duration::from_secs(15);
const DRAIN_TIMEOUT: Duration = Duration::from_secs(60);

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("{0}: not a server URL (expected http://HOST:PORT or ws://HOST:PORT)")]
    BadUrl(String),
    #[error("{url}: {why}")]
    Connect { url: String, why: String },
    #[error("{url}: the server refused the WebSocket with HTTP {status}{hint}: {body}")]
    Refused { url: String, status: u16, hint: &'static str, body: String },
    #[error("the server answered hello with error {code}: {message}")]
    Hello { code: String, message: String },
    #[error("protocol: {0}")]
    Protocol(String),
    #[error("connection lost: {0}")]
    Lost(String),
    #[error("{0}")]
    Frame(String),
}

/// `http://h:p`, `ws://h:p` (with or without a path) → `ws://h:p/v1/stream`. No TLS backend is
/// built in: an https server is reached through a local plain endpoint or a TLS-terminating proxy.
pub fn stream_url(server: &str) -> Result<String, ClientError> {
    let s = server.trim().trim_end_matches('/');
    let rest = s
        .strip_prefix("http://")
        .or_else(|| s.strip_prefix("ws://"))
        .ok_or_else(|| {
            if s.starts_with("https://") || s.starts_with("wss://") {
                ClientError::BadUrl(format!("{server} (TLS is not built into this client; use a plain http:// endpoint)"))
            } else {
                ClientError::BadUrl(server.to_string())
            }
        })?;
    let host = rest.split('/').next().unwrap_or_default();
    if host.is_empty() {
        return Err(ClientError::BadUrl(server.to_string()));
    }
    Ok(format!("ws://{host}/v1/stream"))
}

/// Where and as whom to stream.
#[derive(Debug, Clone)]
pub struct StreamTarget {
    /// `ws://HOST:PORT/v1/stream` (see [`stream_url`]).
    pub url: String,
    /// API key, sent as `Authorization: Bearer`.
    pub token: Option<String>,
    /// Session name, so `watch` subscribers (the dashboard) see the reports.
    pub session: Option<String>,
}

/// One frame to send.
#[derive(Debug, Clone)]
pub struct OutgoingFrame {
    /// For the per-frame lines (e.g. the file name).
    pub name: String,
    /// PNG, JPEG or binary PPM bytes.
    pub image: Vec<u8>,
    pub boxes: Vec<BoxInput>,
}

/// When to send the next frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// One frame in flight: the next goes when the previous is answered (never dropped).
    Lockstep,
    /// A live source: frames go out at this rate whatever the answers do; the server drops
    /// what it cannot keep up with (newest frame wins).
    Fps(f64),
}

/// The server's answer to one frame.
#[derive(Debug, Clone)]
pub enum Outcome {
    Report(Box<Report>),
    Dropped { reason: String },
    Error { code: String, message: String, field: Option<String> },
}

/// One answered frame.
#[derive(Debug, Clone)]
pub struct FrameResult {
    pub seq: i64,
    pub name: String,
    /// From sending its header to receiving the answer.
    pub latency_ms: f64,
    pub outcome: Outcome,
}

/// A connected stream that has received `ready`.
pub struct StreamClient {
    ws: Ws,
    ready: serde_json::Value,
}

/// Any server → client message of `/v1/stream` (schemas in `proto/schemas/ws_*.json`).
#[derive(Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
enum Answer {
    Ready,
    Report(Box<Report>),
    Dropped { seq: i64, reason: String },
    Error {
        #[serde(default)]
        seq: Option<i64>,
        code: String,
        message: String,
        #[serde(default)]
        field: Option<String>,
    },
}

impl StreamClient {
    /// Open the socket, say hello, wait for `ready`.
    pub async fn connect(target: &StreamTarget) -> Result<StreamClient, ClientError> {
        let url = &target.url;
        let mut req = url.as_str().into_client_request().map_err(|e| ClientError::Connect { url: url.clone(), why: e.to_string() })?;
        if let Some(t) = &target.token {
            let v = HeaderValue::from_str(&format!("Bearer {t}"))
                .map_err(|_| ClientError::Connect { url: url.clone(), why: "the API key is not a valid header value".into() })?;
            req.headers_mut().insert("authorization", v);
        }
        // Nagle off: a frame header and its image must leave together.
        let (mut ws, _) = tokio_tungstenite::connect_async_with_config(req, None, true).await.map_err(|e| refused(url, e))?;
        let hello = serde_json::json!({"type": "hello", "session": target.session});
        ws.send(Message::Text(hello.to_string().into())).await.map_err(|e| ClientError::Lost(e.to_string()))?;
        let ready = tokio::time::timeout(READY_TIMEOUT, async {
            loop {
                match ws.next().await {
                    Some(Ok(Message::Text(t))) => return parse_ready(t.as_str()),
                    Some(Ok(Message::Close(c))) => return Err(ClientError::Lost(close_text(c.as_ref()))),
                    Some(Ok(_)) => continue,
                    Some(Err(e)) => return Err(ClientError::Lost(e.to_string())),
                    None => return Err(ClientError::Lost("closed before ready".into())),
                }
            }
        })
        .await
        .map_err(|_| ClientError::Protocol(format!("no ready within {READY_TIMEOUT:?}")))??;
        Ok(StreamClient { ws, ready })
    }

    /// The server's `ready` message (model, limits).
    pub fn ready(&self) -> &serde_json::Value {
        &self.ready
    }

    /// Send `frames` (numbered from `first_seq`) with `pacing` until they run out (then wait for
    /// the last answers and close) or `stop` resolves (then close at once). `on_result` sees
    /// every answer as it arrives. A server close before the end is reported in the summary,
    /// not as an error; only a broken connection or a protocol violation is an Err.
    pub async fn play(
        self,
        mut frames: BoxStream<'_, Result<OutgoingFrame, ClientError>>,
        pacing: Pacing,
        first_seq: i64,
        stop: impl Future<Output = ()>,
        mut on_result: impl FnMut(&FrameResult),
    ) -> Result<Summary, ClientError> {
        let StreamClient { mut ws, .. } = self;
        let start = Instant::now();
        let mut summary = Summary::default();
        let mut pending: VecDeque<(i64, String, Instant)> = VecDeque::new();
        let mut next: Option<OutgoingFrame> = None;
        let mut exhausted = false;
        let mut seq = first_seq;
        let period = match pacing {
            Pacing::Fps(fps) if fps > 0.0 => Some(Duration::from_secs_f64(1.0 / fps)),
            _ => None,
        };
        let mut send_at = tokio::time::Instant::now();
        let mut drain_deadline: Option<tokio::time::Instant> = None;
        tokio::pin!(stop);
        loop {
            if exhausted && next.is_none() {
                if pending.is_empty() {
                    break;
                }
                drain_deadline.get_or_insert_with(|| tokio::time::Instant::now() + DRAIN_TIMEOUT);
            }
            let may_send = next.is_some() && (period.is_some() || pending.is_empty());
            let drain_at = drain_deadline.unwrap_or_else(|| tokio::time::Instant::now() + DRAIN_TIMEOUT);
            tokio::select! {
                biased;
                _ = &mut stop => break,
                msg = ws.next() => match msg {
                    Some(Ok(Message::Text(t))) => {
                        if let Some(r) = pair_answer(t.as_str(), &mut pending)? {
                            summary.record(&r);
                            on_result(&r);
                        }
                    }
                    Some(Ok(Message::Close(c))) => {
                        summary.closed = Some(CloseInfo {
                            code: c.as_ref().map_or(1005, |c| u16::from(c.code)),
                            reason: c.as_ref().map(|c| c.reason.to_string()).unwrap_or_default(),
                        });
                        break;
                    }
                    Some(Ok(_)) => {}
                    Some(Err(e)) => return Err(ClientError::Lost(e.to_string())),
                    None => return Err(ClientError::Lost("the server went away without a close".into())),
                },
                f = frames.next(), if next.is_none() && !exhausted => match f {
                    Some(Ok(frame)) => next = Some(frame),
                    Some(Err(e)) => return Err(e),
                    None => exhausted = true,
                },
                _ = tokio::time::sleep_until(send_at), if may_send => {
                    let frame = next.take().expect("may_send implies a frame");
                    let header = serde_json::json!({"type": "frame", "seq": seq, "boxes": frame.boxes});
                    pending.push_back((seq, frame.name, Instant::now()));
                    ws.send(Message::Text(header.to_string().into())).await.map_err(|e| ClientError::Lost(e.to_string()))?;
                    ws.send(Message::Binary(frame.image.into())).await.map_err(|e| ClientError::Lost(e.to_string()))?;
                    summary.sent += 1;
                    seq += 1;
                    let now = tokio::time::Instant::now();
                    send_at = match period {
                        // Keep the schedule, but never burst to catch up after a stall.
                        Some(p) => (send_at + p).max(now),
                        None => now,
                    };
                }
                _ = tokio::time::sleep_until(drain_at), if drain_deadline.is_some() => break,
            }
        }
        summary.unanswered = pending.len();
        if summary.closed.is_none() {
            let _ = ws.close(None).await;
            // Read to the server's close so it sees an orderly goodbye (bounded: it may be gone).
            let _ = tokio::time::timeout(Duration::from_secs(2), async { while let Some(Ok(_)) = ws.next().await {} }).await;
        }
        summary.finish(start.elapsed().as_secs_f64());
        Ok(summary)
    }
}

/// Match an answer to the oldest frame awaiting it. Answers come in send order, so anything
/// older than the answered seq was skipped by the server (a protocol violation).
fn pair_answer(text: &str, pending: &mut VecDeque<(i64, String, Instant)>) -> Result<Option<FrameResult>, ClientError> {
    let answer: Answer = serde_json::from_str(text).map_err(|e| ClientError::Protocol(format!("unexpected message {text:.200}: {e}")))?;
    let (seq, outcome) = match answer {
        Answer::Report(r) => match r.seq {
            Some(s) => (s, Outcome::Report(r)),
            None => return Err(ClientError::Protocol("a report without seq".into())),
        },
        Answer::Dropped { seq, reason } => (seq, Outcome::Dropped { reason }),
        Answer::Error { seq: Some(seq), code, message, field } => (seq, Outcome::Error { code, message, field }),
        // Errors about the connection rather than a frame; this client never provokes them.
        Answer::Error { seq: None, code, message, .. } => {
            return Err(ClientError::Protocol(format!("server error {code}: {message}")));
        }
        Answer::Ready => return Err(ClientError::Protocol("a second ready".into())),
    };
    match pending.front() {
        Some((s, ..)) if *s == seq => {
            let (_, name, sent) = pending.pop_front().expect("front exists");
            Ok(Some(FrameResult { seq, name, latency_ms: sent.elapsed().as_secs_f64() * 1e3, outcome }))
        }
        Some((s, ..)) if *s < seq => Err(ClientError::Protocol(format!("frame {s} was never answered (the next answer is for {seq})"))),
        _ => Err(ClientError::Protocol(format!("an answer for seq {seq}, which is not awaiting one"))),
    }
}

fn parse_ready(text: &str) -> Result<serde_json::Value, ClientError> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| ClientError::Protocol(format!("hello answer is not JSON: {e}")))?;
    match v["type"].as_str() {
        Some("ready") => Ok(v),
        Some("error") => Err(ClientError::Hello {
            code: v["code"].as_str().unwrap_or("?").to_string(),
            message: v["message"].as_str().unwrap_or("").to_string(),
        }),
        _ => Err(ClientError::Protocol(format!("expected ready, got {text:.200}"))),
    }
}

fn refused(url: &str, e: tokio_tungstenite::tungstenite::Error) -> ClientError {
    use tokio_tungstenite::tungstenite::Error;
    match e {
        Error::Http(resp) => {
            let status = resp.status().as_u16();
            let body = resp.body().as_deref().map(|b| String::from_utf8_lossy(b).into_owned()).unwrap_or_default();
            let hint = match status {
                401 => " (give the API key with --api-key)",
                503 => " (the server is full or shutting down)",
                _ => "",
            };
            ClientError::Refused { url: url.to_string(), status, hint, body }
        }
        other => ClientError::Connect { url: url.to_string(), why: other.to_string() },
    }
}

fn close_text(c: Option<&CloseFrame>) -> String {
    match c {
        Some(c) => format!("closed by the server: {} {}", u16::from(c.code), c.reason),
        None => "closed by the server".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn server_urls_map_to_the_stream_endpoint() {
        assert_eq!(stream_url("http://127.0.0.1:8080").unwrap(), "ws://127.0.0.1:8080/v1/stream");
        assert_eq!(stream_url("http://h:1/").unwrap(), "ws://h:1/v1/stream");
        assert_eq!(stream_url("ws://h:1/v1/stream").unwrap(), "ws://h:1/v1/stream");
        assert!(stream_url("127.0.0.1:8080").unwrap_err().to_string().contains("not a server URL"));
        assert!(stream_url("https://h").unwrap_err().to_string().contains("TLS"));
        assert!(stream_url("http://").is_err());
    }

    #[test]
    fn answers_pair_with_their_frames_in_order() {
        let t = Instant::now();
        let mut pending: VecDeque<_> = [(3, "a".to_string(), t), (4, "b".to_string(), t)].into();
        let r = pair_answer(r#"{"type":"dropped","seq":3,"reason":"superseded"}"#, &mut pending).unwrap().unwrap();
        assert_eq!((r.seq, r.name.as_str()), (3, "a"));
        assert!(matches!(r.outcome, Outcome::Dropped { ref reason } if reason == "superseded"));
        let r = pair_answer(r#"{"type":"error","seq":4,"code":"invalid_box","message":"m","field":"boxes[0]"}"#, &mut pending).unwrap().unwrap();
        assert!(matches!(r.outcome, Outcome::Error { ref field, .. } if field.as_deref() == Some("boxes[0]")));
        assert!(pending.is_empty());
        // An answer nobody waits for, and a skipped frame, are protocol errors.
        assert!(pair_answer(r#"{"type":"dropped","seq":9,"reason":"x"}"#, &mut pending).is_err());
        let mut pending: VecDeque<_> = [(1, "a".to_string(), t), (2, "b".to_string(), t)].into();
        assert!(pair_answer(r#"{"type":"dropped","seq":2,"reason":"x"}"#, &mut pending).unwrap_err().to_string().contains("never answered"));
    }
}
