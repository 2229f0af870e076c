//! `GET /`: the intra-operative dashboard, a static page (plain HTML/CSS/JS in `web/`, built
//! into the binary: an OR network is closed, so nothing comes from a CDN). The page itself
//! holds no data; it reads `/v1/sessions/{id}/watch?frames=1` and `/v1/sessions` like any client.

use axum::http::header;
use axum::response::{IntoResponse, Response};

/// (URL path, content type, body) of every asset; the router serves exactly these.
pub const ASSETS: &[(&str, &str, &str)] = &[
    ("/", "text/html; charset=utf-8", include_str!("../../web/index.html")),
    ("/dashboard/app.js", "text/javascript; charset=utf-8", include_str!("../../web/app.js")),
    ("/dashboard/style.css", "text/css; charset=utf-8", include_str!("../../web/style.css")),
];

/// Same-origin only: scripts, styles and sockets come from this server, images from the
/// previews the page decodes itself.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; connect-src 'self' ws: wss:; base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

fn asset(path: &str) -> Response {
    let (_, ctype, body) = ASSETS.iter().find(|(p, _, _)| *p == path).expect("routes are built from ASSETS");
    (
        [
            (header::CONTENT_TYPE, *ctype),
            // Assets change with the binary; revalidating is cheap on a LAN and never serves a stale page.
            (header::CACHE_CONTROL, "no-cache"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            (header::CONTENT_SECURITY_POLICY, CSP),
        ],
        *body,
    )
        .into_response()
}

pub async fn index() -> Response {
    asset("/")
}

pub async fn app_js() -> Response {
    asset("/dashboard/app.js")
}

pub async fn style_css() -> Response {
    asset("/dashboard/style.css")
}
