//! Liveness, readiness, model description and the OpenAPI document.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

use super::error::ApiError;
use super::AppState;

/// The served OpenAPI document, kept next to the JSON Schemas it references.
pub const OPENAPI_JSON: &str = include_str!("../../proto/openapi.json");

/// Alive as long as the process answers.
pub async fn healthz() -> Json<serde_json::Value> {
    Json(json!({"status": "ok"}))
}

/// Ready while the model is loaded and the server is not draining.
pub async fn readyz(State(st): State<AppState>) -> Response {
    if st.is_shutting_down() {
        return ApiError::shutting_down().into_response();
    }
    Json(json!({"status": "ready", "queue_depth": st.engine.queue_depth()})).into_response()
}

pub async fn model(State(st): State<AppState>) -> Json<serde_json::Value> {
    let cfg = &st.cfg;
    Json(json!({
        "model": st.engine.info(),
        "limits": cfg.limits,
        "engine": {
            "queue_capacity": cfg.queue_capacity,
            "max_batch": cfg.max_batch,
            "max_batch_wait_ms": cfg.max_batch_wait_ms,
            "workers": cfg.workers,
            "spin_ms": cfg.spin_ms,
        },
    }))
}

pub async fn openapi() -> Response {
    (StatusCode::OK, [("content-type", "application/json")], OPENAPI_JSON).into_response()
}
