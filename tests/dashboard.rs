//! `GET /`: the dashboard page and its assets are served from the binary with the right content
//! types and a same-origin policy, reference nothing outside the server, and the previews the
//! page draws on say which frame size the report's boxes refer to.

mod common;

use std::time::Duration;

use common::*;
use futures::StreamExt;
use serde_json::json;
use surgscene::server::dashboard::ASSETS;
use tokio_tungstenite::tungstenite::Message;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_and_its_assets_are_served_with_their_content_types() {
    let srv = start_server(model(), test_config()).await;
    let client = reqwest::Client::new();
    let page = client.get(srv.url("/")).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert_eq!(page.headers()["content-type"], "text/html; charset=utf-8");
    let csp = page.headers()["content-security-policy"].to_str().unwrap().to_string();
    assert!(csp.contains("default-src 'none'") && csp.contains("script-src 'self'"), "{csp}");
    let html = page.text().await.unwrap();
    // Every asset the page links is served, with the type a browser needs to use it.
    for (path, ctype) in [("/dashboard/app.js", "text/javascript"), ("/dashboard/style.css", "text/css")] {
        assert!(html.contains(&format!("\"{path}\"")), "index.html links {path}");
        let r = client.get(srv.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        assert!(r.headers()["content-type"].to_str().unwrap().starts_with(ctype), "{path}");
        assert_eq!(r.headers()["x-content-type-options"], "nosniff");
        let body = r.text().await.unwrap();
        assert!(body.len() > 1000, "{path} is the real asset");
    }
    // Nothing from a CDN: no absolute http(s) URL in src/href, and every asset path is a route.
    for (path, _, body) in ASSETS {
        for attr in ["src=\"http", "href=\"http", "url(http", "@import"] {
            assert!(!body.contains(attr), "{path} loads something from outside the server ({attr})");
        }
        assert!(surgscene::server::ROUTES.contains(&("get", path)), "{path} is in ROUTES (and so in openapi.json)");
    }
    // The page reads the watch socket with previews and the session list.
    let js = client.get(srv.url("/dashboard/app.js")).send().await.unwrap().text().await.unwrap();
    assert!(js.contains("/watch?frames=1") && js.contains("/v1/sessions"));
    // Unknown asset paths are still the JSON 404.
    let r = client.get(srv.url("/dashboard/missing.js")).send().await.unwrap();
    assert_eq!(r.status(), 404);
    srv.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_needs_no_key_but_its_data_does() {
    let cfg = surgscene::server::ServerConfig { api_keys: vec!["k".into()], ..test_config() };
    let srv = start_server(model(), cfg).await;
    let r = reqwest::get(srv.url("/")).await.unwrap();
    assert_eq!(r.status(), 200, "static assets hold no data");
    assert!(connect(&srv.ws_url("/v1/sessions/demo/watch")).await.is_err(), "watching needs the key");
    assert!(connect(&srv.ws_url("/v1/sessions/demo/watch?token=k")).await.is_ok(), "the page passes ?token=");
    srv.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn previews_carry_the_size_of_their_frame() {
    let srv = start_server(model(), test_config()).await;
    let mut watcher = connect(&srv.ws_url("/v1/sessions/s/watch?frames=1")).await.unwrap();
    assert_eq!(next_json(&mut watcher).await["type"], "watching");
    let (mut ws, _) = stream_connect(&srv, json!({"type": "hello", "session": "s"})).await;
    send_frame(&mut ws, 0, &json!([{"label": "kidney", "box": [0, 0, 999, 499]}, {"label": "suction", "box": [100, 100, 400, 300]}]), &jpeg(1000, 500)).await;
    assert_eq!(next_json(&mut ws).await["type"], "report");
    assert_eq!(next_json(&mut watcher).await["type"], "report");
    let Some(Ok(Message::Binary(preview))) = tokio::time::timeout(Duration::from_secs(10), watcher.next()).await.unwrap() else {
        panic!("no preview")
    };
    let img = image::load_from_memory_with_format(&preview, image::ImageFormat::Jpeg).expect("still a valid JPEG");
    assert_eq!((img.width(), img.height()), (320, 160));
    // The comment segment right after SOI/APP0: FF FE, length, "surgscene-frame 1000x500".
    let text = b"surgscene-frame 1000x500";
    let at = preview.windows(text.len()).position(|w| w == text).expect("size comment");
    assert_eq!(&preview[at - 4..at - 2], &[0xFF, 0xFE]);
    assert_eq!(u16::from_be_bytes([preview[at - 2], preview[at - 1]]) as usize, text.len() + 2);
    srv.stop().await.unwrap();
}
