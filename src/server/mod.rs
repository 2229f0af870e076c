//! The HTTP/WebSocket server (issue #5): routes, shared state, start-up and graceful shutdown.
//! The model runs on the engine's threads; handlers only decode, queue and await.

pub mod alloc;
pub mod auth;
pub mod config;
pub mod dashboard;
pub mod error;
pub mod frames;
pub mod health;
pub mod jpeg_strips;
pub mod limits;
pub mod messages;
pub mod metrics;
pub mod pipeline;
pub mod publish;
pub mod sessions;
pub mod socket;
pub mod stream;
pub mod watch;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::serve::ListenerExt;
use axum::Router;
use tokio::sync::{watch as watch_channel, Semaphore};
use tower_http::request_id::{MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;

use crate::engine::model::FrameModel;
use crate::engine::{Engine, StreamKey};
pub use config::ServerConfig;
use error::ApiError;

/// Every (method, path template) the router serves; `tests/server.rs` checks that
/// `proto/openapi.json` documents exactly these and that each answers.
pub const ROUTES: &[(&str, &str)] = &[
    ("get", "/"),
    ("get", "/dashboard/app.js"),
    ("get", "/dashboard/style.css"),
    ("get", "/healthz"),
    ("get", "/readyz"),
    ("get", "/metrics"),
    ("get", "/openapi.json"),
    ("get", "/v1/model"),
    ("post", "/v1/frames"),
    ("get", "/v1/stream"),
    ("get", "/v1/sessions/{id}/watch"),
    ("get", "/v1/sessions"),
    ("get", "/v1/sessions/{id}"),
    ("delete", "/v1/sessions/{id}"),
    ("get", "/v1/sessions/{id}/report"),
];

/// Shared by every handler; cheap to clone.
#[derive(Clone)]
pub struct AppState {
    pub engine: Arc<Engine>,
    pub cfg: Arc<ServerConfig>,
    pub metrics: Arc<metrics::Metrics>,
    pub auth: Option<Arc<auth::ApiKeys>>,
    pub sessions: Arc<watch::SessionHub>,
    /// Stored frames and reports of named sessions.
    pub session_log: Arc<crate::session::SessionLog>,
    /// Flips to true once shutdown begins.
    pub shutdown: watch_channel::Receiver<bool>,
    pub connections: Arc<Semaphore>,
    pub sockets: Arc<socket::Tracker>,
    next_stream: Arc<AtomicU64>,
}

impl AppState {
    pub fn is_shutting_down(&self) -> bool {
        *self.shutdown.borrow()
    }
    /// Resolves once shutdown has begun (immediately if it has).
    pub fn shutdown_started(&self) -> impl Future<Output = ()> + Send + 'static {
        let mut rx = self.shutdown.clone();
        async move {
            let _ = rx.wait_for(|s| *s).await.map(|_| ());
        }
    }
    pub fn next_stream_key(&self) -> StreamKey {
        self.next_stream.fetch_add(1, Ordering::Relaxed)
    }
}

pub fn router(st: AppState) -> Router {
    let protected = Router::new()
        .route("/metrics", get(metrics::get_metrics))
        .route("/v1/model", get(health::model))
        .route("/v1/frames", post(frames::post_frame))
        .route_layer(middleware::from_fn_with_state(st.clone(), auth::require_key));
    // Session data is protected too; the key may come as `?token=` so a browser can open a report.
    let session_routes = sessions::routes().route_layer(middleware::from_fn_with_state(st.clone(), sessions::require_key));
    // The WebSocket routes authenticate themselves (header, `hello` token or `?token=`).
    let open = Router::new()
        // The dashboard's static assets hold no data: served without a key, like /healthz.
        .route("/", get(dashboard::index))
        .route("/dashboard/app.js", get(dashboard::app_js))
        .route("/dashboard/style.css", get(dashboard::style_css))
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/openapi.json", get(health::openapi))
        .route("/v1/stream", get(stream::stream_ws))
        .route("/v1/sessions/{id}/watch", get(watch::watch_ws));
    let timeout = Duration::from_millis(st.cfg.request_timeout_ms);
    open.merge(protected)
        .merge(session_routes)
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(st.cfg.limits.max_body_bytes))
        .layer(middleware::from_fn_with_state(st.clone(), metrics::track_requests))
        .layer(middleware::from_fn_with_state(st.clone(), limit_connections))
        .layer(TimeoutLayer::with_status_code(StatusCode::REQUEST_TIMEOUT, timeout))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(TraceLayer::new_for_http().make_span_with(|req: &Request| {
            let id = req.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("-");
            tracing::info_span!("request", id = %id, method = %req.method(), path = %req.uri().path())
        }))
        .layer(SetRequestIdLayer::x_request_id(SequentialId::default()))
        .with_state(st)
}

async fn not_found() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such route")
}

/// Probes and metrics stay reachable when the server is full: that is when they matter.
async fn limit_connections(State(st): State<AppState>, req: Request, next: Next) -> Response {
    if matches!(req.uri().path(), "/healthz" | "/readyz" | "/metrics") {
        return next.run(req).await;
    }
    match st.connections.clone().try_acquire_owned() {
        Ok(permit) => {
            // A WebSocket handler takes this permit over for the socket's lifetime.
            let slot = socket::ConnPermit::new(permit);
            let mut req = req;
            req.extensions_mut().insert(slot.clone());
            let resp = next.run(req).await;
            drop(slot);
            resp
        }
        Err(_) => ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "too_many_connections", "connection limit reached").into_response(),
    }
}

/// Request ids `<process start in hex>-<counter>`: unique per process, cheap, sortable.
#[derive(Clone)]
struct SequentialId {
    prefix: Arc<str>,
    next: Arc<AtomicU64>,
}

impl Default for SequentialId {
    fn default() -> Self {
        let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        Self { prefix: format!("{t:x}").into(), next: Arc::new(AtomicU64::new(1)) }
    }
}

impl MakeRequestId for SequentialId {
    fn make_request_id<B>(&mut self, _req: &axum::http::Request<B>) -> Option<RequestId> {
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        HeaderValue::from_str(&format!("{}-{n}", self.prefix)).ok().map(RequestId::new)
    }
}

/// A bound, not yet serving server.
pub struct Server {
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown_tx: watch_channel::Sender<bool>,
    retention: Option<tokio::task::JoinHandle<()>>,
}

impl Server {
    /// Check the auth settings, start the engine on `model`, bind `cfg.addr`.
    pub async fn bind(model: Arc<dyn FrameModel>, cfg: ServerConfig) -> anyhow::Result<Server> {
        alloc::keep_large_buffers_off_the_heap();
        let auth = auth::resolve(&cfg)?.map(Arc::new);
        let data_dir = cfg.data_dir.clone();
        let session_log = tokio::task::spawn_blocking(move || crate::session::SessionLog::open(data_dir.as_deref()))
            .await?
            .map_err(|e| anyhow::anyhow!("opening the session log: {e}"))?;
        let session_log = Arc::new(session_log);
        if let Some(days) = cfg.retain_days {
            crate::session::retention::apply(&session_log, days).await.map_err(|e| anyhow::anyhow!("session retention: {e}"))?;
        }
        tracing::info!(store = %session_log.store().location(), retain_days = ?cfg.retain_days, "session log open");
        let engine = Arc::new(Engine::start(model, &cfg.engine())?);
        let listener = tokio::net::TcpListener::bind(cfg.addr).await.map_err(|e| anyhow::anyhow!("binding {}: {e}", cfg.addr))?;
        let retention = cfg.retain_days.map(|days| crate::session::retention::spawn(session_log.clone(), days));
        let (shutdown_tx, shutdown) = watch_channel::channel(false);
        let state = AppState {
            engine,
            connections: Arc::new(Semaphore::new(cfg.max_connections.max(1))),
            cfg: Arc::new(cfg),
            metrics: Arc::default(),
            auth,
            sessions: Arc::default(),
            session_log,
            shutdown,
            sockets: Arc::default(),
            next_stream: Arc::new(AtomicU64::new(0)),
        };
        Ok(Server { listener, state, shutdown_tx, retention })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.listener.local_addr().expect("a bound listener has an address")
    }

    /// Serve until `shutdown` resolves, then: stop accepting, let HTTP requests and open
    /// streams finish their queued frames (streams close with 1001), drain the engine.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send + 'static) -> anyhow::Result<()> {
        let Server { listener, state, shutdown_tx, retention } = self;
        let app = router(state.clone());
        tracing::info!(addr = %listener.local_addr()?, model = %state.engine.info().name, auth = state.auth.is_some(), "serving");
        let signal = async move {
            shutdown.await;
            tracing::info!("shutdown requested: draining");
            shutdown_tx.send_replace(true);
        };
        // No Nagle: a frame header and its image, or consecutive reports, must not wait for ACKs.
        let listener = listener.tap_io(|tcp| {
            let _ = tcp.set_nodelay(true);
        });
        axum::serve(listener, app).with_graceful_shutdown(signal).await?;
        let grace = Duration::from_millis(state.cfg.shutdown_grace_ms);
        if tokio::time::timeout(grace, state.sockets.wait_idle()).await.is_err() {
            tracing::warn!("some WebSockets did not close within {grace:?}");
        }
        let engine = state.engine.clone();
        tokio::task::spawn_blocking(move || engine.shutdown()).await?;
        if let Some(r) = retention {
            r.abort();
        }
        // Every answer already waited for its commit; this only joins the writer thread.
        let log = state.session_log.clone();
        tokio::task::spawn_blocking(move || log.close()).await?;
        tracing::info!("stopped");
        Ok(())
    }
}
