//! The session-log routes: list sessions, one session with its stored frames, its report
//! (JSON, Markdown or a printable HTML page), and delete (privacy: every row of it goes).
//! Protected by the API key like `/v1/frames`; the key may also come as `?token=` so that a
//! browser can open `report?format=html` from a link.

use axum::extract::{Path, Query, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::{Deserialize, Serialize};

use super::error::ApiError;
use super::AppState;
use crate::session::{html, markdown, SessionError, SessionSummary, Smoothing, StoredFrame};

/// Frames per page of `GET /v1/sessions/{id}` unless `limit` says otherwise, and the most it may say.
pub const DEFAULT_FRAME_PAGE: u64 = 1000;
pub const MAX_FRAME_PAGE: u64 = 10_000;
/// Upper bound for `open_frames` / `close_frames`.
pub const MAX_SMOOTHING_FRAMES: usize = 10_000;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v1/sessions", get(list))
        .route("/v1/sessions/{id}", get(detail).delete(delete))
        .route("/v1/sessions/{id}/report", get(report))
}

#[derive(Deserialize)]
struct TokenQuery {
    #[serde(default)]
    token: Option<String>,
}

/// `Authorization: Bearer KEY` or `?token=KEY`.
pub async fn require_key(State(st): State<AppState>, req: Request, next: Next) -> Response {
    if let Some(keys) = &st.auth {
        let query = Query::<TokenQuery>::try_from_uri(req.uri()).ok().and_then(|q| q.0.token);
        let token = super::auth::bearer(req.headers()).map(str::to_string).or(query);
        if !token.is_some_and(|t| keys.accepts(&t)) {
            return ApiError::unauthorized().into_response();
        }
    }
    next.run(req).await
}

fn api_error(e: SessionError) -> ApiError {
    match e {
        SessionError::NotFound(id) => ApiError::new(StatusCode::NOT_FOUND, "session_not_found", format!("no session {id:?}")).field("id"),
        other => {
            tracing::error!("session store: {other}");
            ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "session_store_error", other.to_string())
        }
    }
}

#[derive(Serialize)]
struct SessionList {
    sessions: Vec<SessionSummary>,
}

async fn list(State(st): State<AppState>) -> Result<Json<SessionList>, ApiError> {
    Ok(Json(SessionList { sessions: st.session_log.list().await.map_err(api_error)? }))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PageQuery {
    #[serde(default)]
    offset: Option<u64>,
    #[serde(default)]
    limit: Option<u64>,
    #[serde(default)]
    #[allow(dead_code)] // read by `require_key`
    token: Option<String>,
}

#[derive(Serialize)]
struct SessionDetail {
    #[serde(flatten)]
    summary: SessionSummary,
    offset: u64,
    limit: u64,
    /// Offset of the next page; absent on the last one.
    #[serde(skip_serializing_if = "Option::is_none")]
    next_offset: Option<u64>,
    frames: Vec<StoredFrame>,
}

/// The query string as `T`; a bad one is a 400 in the API's error shape.
fn query<T: serde::de::DeserializeOwned>(uri: &axum::http::Uri) -> Result<T, ApiError> {
    Query::<T>::try_from_uri(uri).map(|q| q.0).map_err(|e| ApiError::bad_request("invalid_query", e.body_text()))
}

async fn detail(State(st): State<AppState>, Path(id): Path<String>, uri: axum::http::Uri) -> Result<Json<SessionDetail>, ApiError> {
    let q: PageQuery = query(&uri)?;
    let offset = q.offset.unwrap_or(0);
    let limit = q.limit.unwrap_or(DEFAULT_FRAME_PAGE);
    if limit == 0 || limit > MAX_FRAME_PAGE {
        return Err(
            ApiError::bad_request("invalid_query", format!("limit = {limit}: must be between 1 and {MAX_FRAME_PAGE}")).field("limit")
        );
    }
    let (summary, frames) = st.session_log.detail(&id, offset, limit).await.map_err(api_error)?;
    let next_offset = (frames.len() as u64 == limit && offset + limit < summary.frames_seen).then_some(offset + limit);
    Ok(Json(SessionDetail { summary, offset, limit, next_offset, frames }))
}

#[derive(Serialize)]
struct Deleted {
    id: String,
    deleted_frames: u64,
    /// Still live: frames arriving from now on start the session afresh.
    live: bool,
}

async fn delete(State(st): State<AppState>, Path(id): Path<String>) -> Result<Json<Deleted>, ApiError> {
    let deleted_frames = st.session_log.delete(&id).await.map_err(api_error)?;
    tracing::info!(session = %id, deleted_frames, "session deleted");
    Ok(Json(Deleted { live: st.session_log.is_live(&id), id, deleted_frames }))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ReportQuery {
    #[serde(default)]
    format: Option<String>,
    #[serde(default)]
    open_frames: Option<usize>,
    #[serde(default)]
    close_frames: Option<usize>,
    #[serde(default)]
    #[allow(dead_code)] // read by `require_key`
    token: Option<String>,
}

async fn report(State(st): State<AppState>, Path(id): Path<String>, uri: axum::http::Uri) -> Result<Response, ApiError> {
    let q: ReportQuery = query(&uri)?;
    let d = Smoothing::default();
    let smoothing =
        Smoothing { open_frames: q.open_frames.unwrap_or(d.open_frames), close_frames: q.close_frames.unwrap_or(d.close_frames) };
    smoothing.validate(MAX_SMOOTHING_FRAMES).map_err(|m| {
        let field = if m.starts_with("open") { "open_frames" } else { "close_frames" };
        ApiError::bad_request("invalid_query", m).field(field)
    })?;
    let format = q.format.as_deref().unwrap_or("json");
    if !matches!(format, "json" | "html" | "md") {
        return Err(ApiError::bad_request("invalid_query", format!("format {format:?}: use json, html or md")).field("format"));
    }
    let r = st.session_log.report(&id, smoothing).await.map_err(api_error)?;
    Ok(match format {
        "html" => ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], html::html(&r)).into_response(),
        "md" => ([(header::CONTENT_TYPE, "text/markdown; charset=utf-8")], markdown::markdown(&r)).into_response(),
        _ => Json(r).into_response(),
    })
}
