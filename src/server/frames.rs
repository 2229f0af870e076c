//! `POST /v1/frames`: one frame per request, as `multipart/form-data` (parts `image`, `boxes`,
//! optional `session`, `seq`, `time_ms`; what `curl -F image=@frame.png -F boxes=@boxes.json`
//! sends) or as `application/json` `{"image": "<base64>", "boxes": […], "session", "seq", "time_ms"}`.
//! A frame with a `session` is stored in the session log before it is answered; one without
//! is not stored.

use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{header, StatusCode};
use axum::Json;
use base64::Engine as _;
use serde::Deserialize;

use super::error::ApiError;
use super::messages::ServerMessage;
use super::pipeline::{self, Answer, Origin, Stamp};
use super::publish::Publisher;
use super::AppState;
use crate::protocol::{BoxInput, Report};

struct FrameRequest {
    image: Bytes,
    boxes: Vec<BoxInput>,
    session: Option<String>,
    seq: Option<i64>,
    time_ms: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonFrame {
    image: String,
    boxes: Vec<BoxInput>,
    #[serde(default)]
    session: Option<String>,
    #[serde(default)]
    seq: Option<i64>,
    #[serde(default)]
    time_ms: Option<f64>,
}

pub async fn post_frame(State(st): State<AppState>, req: Request) -> Result<Json<Report>, ApiError> {
    let received = Instant::now();
    let content_type = req.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    let frame = if content_type.starts_with("multipart/form-data") {
        let multipart = Multipart::from_request(req, &st).await.map_err(|e| ApiError::bad_request("invalid_multipart", e.body_text()))?;
        read_multipart(multipart).await?
    } else if content_type.starts_with("application/json") {
        read_json(req, st.cfg.limits.max_body_bytes).await?
    } else {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("Content-Type {content_type:?}: send multipart/form-data or application/json"),
        ));
    };
    let origin = Origin::new(frame.session.clone(), frame.seq, received, frame.time_ms);
    let source = match pipeline::admit(&st, frame.image, frame.boxes) {
        Ok(s) => s,
        Err(e) => {
            st.metrics.count_dropped("invalid");
            origin.persist_error(&st, &e).await;
            return Err(e);
        }
    };
    let rx = match pipeline::submit(&st, source, None) {
        Ok(rx) => rx,
        Err(a) => {
            let Answer::Dropped(reason) = a else { unreachable!("submit only drops") };
            st.metrics.count_dropped(reason);
            origin.persist_dropped(&st, reason).await;
            return Err(if reason == "overloaded" { ApiError::overloaded() } else { ApiError::shutting_down() });
        }
    };
    let stamp = Stamp { received, session: frame.session.clone(), seq: frame.seq };
    let (mut answer, decoded) = pipeline::await_outcome(&st, rx, stamp).await;
    origin.persist_answer(&st, &mut answer).await;
    match answer {
        Answer::Report(report) => {
            if let Some(s) = &frame.session {
                Publisher::start(&st).publish(s, ServerMessage::Report(&report).to_text(), decoded);
            }
            Ok(Json(*report))
        }
        Answer::Dropped(_) => Err(ApiError::shutting_down()),
        Answer::Error(e) => Err(e),
    }
}

async fn read_multipart(mut mp: Multipart) -> Result<FrameRequest, ApiError> {
    let (mut image, mut boxes, mut session, mut seq, mut time_ms) = (None, None, None, None, None);
    let part_error = |e: axum::extract::multipart::MultipartError| {
        let status = e.status();
        let code = if status == StatusCode::PAYLOAD_TOO_LARGE { "payload_too_large" } else { "invalid_multipart" };
        ApiError::new(status, code, e.body_text())
    };
    while let Some(field) = mp.next_field().await.map_err(part_error)? {
        let name = field.name().unwrap_or("").to_string();
        let data = field.bytes().await.map_err(part_error)?;
        match name.as_str() {
            "image" => image = Some(data),
            "boxes" => boxes = Some(parse_boxes(&data)?),
            "session" => session = Some(utf8(&data, "session")?.to_string()),
            "seq" => {
                let text = utf8(&data, "seq")?;
                seq = Some(
                    text.trim()
                        .parse::<i64>()
                        .map_err(|e| ApiError::bad_request("invalid_field", format!("seq {text:?}: {e}")).field("seq"))?,
                );
            }
            "time_ms" => {
                let text = utf8(&data, "time_ms")?;
                let t = text.trim().parse::<f64>().ok().filter(|t| t.is_finite()).ok_or_else(|| {
                    ApiError::bad_request("invalid_field", format!("time_ms {text:?} is not a finite number")).field("time_ms")
                })?;
                time_ms = Some(t);
            }
            other => {
                return Err(ApiError::bad_request(
                    "unknown_field",
                    format!("unexpected part {other:?} (expected image, boxes, session, seq, time_ms)"),
                )
                .field(other))
            }
        }
    }
    Ok(FrameRequest { image: image.ok_or_else(|| missing("image"))?, boxes: boxes.ok_or_else(|| missing("boxes"))?, session, seq, time_ms })
}

async fn read_json(req: Request, limit: usize) -> Result<FrameRequest, ApiError> {
    let body = axum::body::to_bytes(req.into_body(), limit)
        .await
        .map_err(|e| ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", format!("request body over {limit} bytes: {e}")))?;
    let f: JsonFrame = serde_json::from_slice(&body).map_err(|e| {
        let field = if e.to_string().contains("missing field `image`") {
            Some("image")
        } else if e.to_string().contains("missing field `boxes`") {
            Some("boxes")
        } else {
            None
        };
        let err = ApiError::bad_request("invalid_json", format!("request body: {e}"));
        match field {
            Some(f) => ApiError { code: "missing_field", ..err }.field(f),
            None => err,
        }
    })?;
    let image = base64::engine::general_purpose::STANDARD
        .decode(f.image.as_bytes())
        .map_err(|e| ApiError::bad_request("invalid_base64", format!("image: {e}")).field("image"))?;
    Ok(FrameRequest { image: Bytes::from(image), boxes: f.boxes, session: f.session, seq: f.seq, time_ms: f.time_ms })
}

fn parse_boxes(data: &[u8]) -> Result<Vec<BoxInput>, ApiError> {
    serde_json::from_slice(data).map_err(|e| ApiError::bad_request("invalid_json", format!("boxes: {e}")).field("boxes"))
}

fn utf8<'a>(data: &'a [u8], field: &str) -> Result<&'a str, ApiError> {
    std::str::from_utf8(data).map_err(|_| ApiError::bad_request("invalid_field", format!("{field} is not UTF-8")).field(field))
}

fn missing(field: &str) -> ApiError {
    ApiError::bad_request("missing_field", format!("the {field:?} part is missing")).field(field)
}
