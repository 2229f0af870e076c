//! The HTTP side of `surgscene serve`, against the real server on an ephemeral port with real
//! clients: every route, the documented answer to each kind of bad input (while a concurrent
//! stream keeps getting reports), auth, overload, model panics, schemas and OpenAPI.

mod common;

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use base64::Engine as _;
use common::*;
use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};
use surgscene::server::ServerConfig;

/// Binary PPM (P6) of the pixels of an encoded image.
fn ppm_of(encoded: &[u8]) -> Vec<u8> {
    surgscene::bench::input::encode_ppm(&image::load_from_memory(encoded).unwrap().to_rgb8())
}

fn form(image: Vec<u8>, boxes: &Value) -> Form {
    // Like `curl -F image=@frame.png -F boxes=@boxes.json`: file parts with filenames.
    Form::new()
        .part("image", Part::bytes(image).file_name("frame.png").mime_str("image/png").unwrap())
        .part("boxes", Part::bytes(boxes.to_string().into_bytes()).file_name("boxes.json").mime_str("application/json").unwrap())
}

async fn post_form(client: &reqwest::Client, srv: &TestServer, form: Form) -> (u16, Value) {
    let r = client.post(srv.url("/v1/frames")).multipart(form).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn routes_match_openapi_and_every_route_answers() {
    let srv = start_server(model(), test_config()).await;
    let api: Value = reqwest::get(srv.url("/openapi.json")).await.unwrap().json().await.unwrap();
    let documented: BTreeSet<(String, String)> = api["paths"]
        .as_object()
        .unwrap()
        .iter()
        .flat_map(|(path, ops)| ops.as_object().unwrap().keys().map(move |m| (m.clone(), path.clone())))
        .collect();
    let served: BTreeSet<(String, String)> = surgscene::server::ROUTES.iter().map(|(m, p)| (m.to_string(), p.to_string())).collect();
    assert_eq!(documented, served, "proto/openapi.json and server::ROUTES disagree");
    // Every schema the document points at exists.
    let text = api.to_string();
    for r in text.split("\"$ref\":\"").skip(1) {
        let file = r.split('"').next().unwrap();
        assert!(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/proto")).join(file).is_file(), "{file} missing");
    }
    // Every route is routed (a 405, or a 404 from the fallback, would mean ROUTES lies about
    // the router; an unknown session's 404 says `session_not_found`).
    let client = reqwest::Client::new();
    for (method, path) in surgscene::server::ROUTES {
        let url = srv.url(&path.replace("{id}", "s1"));
        let resp = match *method {
            "get" => client.get(&url).send().await.unwrap(),
            "post" => client.post(&url).send().await.unwrap(),
            "delete" => client.delete(&url).send().await.unwrap(),
            m => panic!("unexpected method {m}"),
        };
        let status = resp.status().as_u16();
        assert_ne!(status, 405, "{method} {path}");
        if status == 404 {
            let body: Value = resp.json().await.unwrap();
            assert_ne!(body["error"]["code"], "not_found", "{method} {path} is not routed");
        }
    }
    let r = client.get(srv.url("/v2/nothing")).send().await.unwrap();
    assert_eq!(r.status(), 404);
    Schemas::load().check("error", &r.json().await.unwrap());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_model_and_metrics() {
    let m = model();
    let info = m.info();
    let srv = start_server(m, test_config()).await;
    let schemas = Schemas::load();
    let client = reqwest::Client::new();
    for path in ["/healthz", "/readyz"] {
        let r = client.get(srv.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        schemas.check("status", &r.json().await.unwrap());
    }
    let model: Value = client.get(srv.url("/v1/model")).send().await.unwrap().json().await.unwrap();
    schemas.check("model", &model);
    assert_eq!(model["model"]["name"], info.name.as_str());
    assert_eq!(model["model"]["weights_hash"], info.weights_hash.as_str());
    assert_eq!(model["limits"]["max_boxes"], 32);

    let (status, _) = post_form(&client, &srv, form(png(64, 48), &boxes())).await;
    assert_eq!(status, 200);
    let metrics = client.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    for needle in [
        "surgscene_http_requests_total{route=\"/v1/frames\",status=\"200\"} 1",
        "surgscene_http_requests_total{route=\"/v1/model\",status=\"200\"} 1",
        "surgscene_frames_processed_total{result=\"ok\"} 1",
        "surgscene_queue_depth 0",
        "surgscene_batch_size_count 1",
        "surgscene_stage_ms_count{stage=\"total\"} 1",
        "surgscene_stage_ms_count{stage=\"queue\"} 1",
        "surgscene_stage_ms_count{stage=\"decode\"} 1",
    ] {
        assert!(metrics.contains(needle), "metrics lack {needle:?}:\n{metrics}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_as_multipart_or_json_gives_the_same_report() {
    let m = model();
    let info = m.info();
    let srv = start_server(m, test_config()).await;
    let schemas = Schemas::load();
    let client = reqwest::Client::new();
    let image = png(64, 48);
    let f = form(image.clone(), &boxes()).text("session", "or-3").text("seq", "17");
    let r = client.post(srv.url("/v1/frames")).multipart(f).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers().contains_key("x-request-id"), "every answer carries a request id");
    let a: Value = r.json().await.unwrap();
    schemas.check("served_report", &a);
    assert_eq!((a["session"].as_str(), a["seq"].as_i64()), (Some("or-3"), Some(17)));
    assert_eq!(a["nodes"].as_array().unwrap().len(), 3);
    assert_eq!(a["edges"].as_array().unwrap().len(), 2, "one edge per instrument→tissue pair");
    assert_eq!(a["model"]["weights_hash"], info.weights_hash.as_str());
    let t = &a["timings_ms"];
    assert!(t["total"].as_f64().unwrap() >= t["queue"].as_f64().unwrap());

    let body = json!({"image": base64::engine::general_purpose::STANDARD.encode(&image), "boxes": boxes()});
    let r = client.post(srv.url("/v1/frames")).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let b: Value = r.json().await.unwrap();
    schemas.check("served_report", &b);
    for k in ["nodes", "edges", "caption"] {
        assert_eq!(a[k], b[k], "{k} differs between multipart and JSON");
    }
    assert!(b.get("seq").is_none() && b.get("session").is_none());

    // The same pixels as binary PPM (raw RGB, no decoding): the same answer.
    let f = Form::new().part("image", Part::bytes(ppm_of(&image)).file_name("frame.ppm")).text("boxes", boxes().to_string());
    let r = client.post(srv.url("/v1/frames")).multipart(f).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let c: Value = r.json().await.unwrap();
    schemas.check("served_report", &c);
    for k in ["nodes", "edges", "caption"] {
        assert_eq!(a[k], c[k], "{k} differs between PNG and PPM");
    }

    // JPEG works too.
    let (status, _) = post_form(&client, &srv, form(jpeg(64, 48), &boxes())).await;
    assert_eq!(status, 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_inputs_get_their_documented_errors_while_a_stream_keeps_working() {
    let cfg = ServerConfig {
        limits: surgscene::server::limits::Limits { max_boxes: 8, max_body_bytes: 256 << 10, ..Default::default() },
        ..test_config()
    };
    let srv = start_server(model(), cfg).await;
    let schemas = Schemas::load();

    // A healthy stream, one frame at a time, for the whole test.
    let (mut ws, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let stop = Arc::new(AtomicBool::new(false));
    let reports = Arc::new(AtomicUsize::new(0));
    let (stop2, reports2) = (stop.clone(), reports.clone());
    let healthy = tokio::spawn(async move {
        let (img, b) = (png(64, 48), boxes());
        let mut seq = 0;
        while !stop2.load(Ordering::Relaxed) {
            send_frame(&mut ws, seq, &b, &img).await;
            let m = next_json(&mut ws).await;
            assert_eq!((m["type"].as_str(), m["seq"].as_i64()), (Some("report"), Some(seq)), "{m}");
            reports2.fetch_add(1, Ordering::Relaxed);
            seq += 1;
        }
    });
    let wait_reports = |n: usize| {
        let reports = reports.clone();
        async move {
            let t = std::time::Instant::now();
            while reports.load(Ordering::Relaxed) < n {
                assert!(t.elapsed() < Duration::from_secs(10), "the healthy stream stalled");
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
        }
    };
    wait_reports(1).await;

    let client = reqwest::Client::new();
    let good = png(64, 48);
    let mut truncated_jpeg = jpeg(64, 48);
    truncated_jpeg.truncate(truncated_jpeg.len() / 2);
    let mut corrupt_jpeg = vec![0xFF, 0xD8, 0xFF, 0xC0, 0x00, 0x03, 0x01];
    corrupt_jpeg.extend([0x5A; 200]);
    corrupt_jpeg.extend([0xFF, 0xD9]);
    let b = |v: Value| v;
    let tissue = json!({"label": "kidney", "box": [0, 0, 63, 47]});
    let cases: Vec<(&str, Form, u16, &str, Option<&str>)> = vec![
        ("truncated JPEG", form(truncated_jpeg, &boxes()), 422, "invalid_image", Some("image")),
        ("corrupt JPEG", form(corrupt_jpeg, &boxes()), 422, "invalid_image", Some("image")),
        ("truncated PNG", form(good[..good.len() / 2].to_vec(), &boxes()), 422, "invalid_image", Some("image")),
        ("PNG bomb", form(png_claiming(100_000, 100_000), &boxes()), 413, "image_too_large", Some("image")),
        ("0x0 image", form(png_claiming(0, 0), &boxes()), 422, "invalid_image", Some("image")),
        ("empty image", form(vec![], &boxes()), 422, "invalid_image", Some("image")),
        ("truncated PPM", form(ppm_of(&good)[..100].to_vec(), &boxes()), 422, "invalid_image", Some("image")),
        ("grey PGM", form(b"P5\n2 2\n255\n\x00\x00\x00\x00".to_vec(), &boxes()), 415, "unsupported_image_format", Some("image")),
        ("GIF", form(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec(), &boxes()), 415, "unsupported_image_format", Some("image")),
        ("missing image", Form::new().text("boxes", boxes().to_string()), 400, "missing_field", Some("image")),
        ("missing boxes", Form::new().part("image", Part::bytes(good.clone()).file_name("f.png")), 400, "missing_field", Some("boxes")),
        (
            "malformed boxes JSON",
            Form::new().part("image", Part::bytes(good.clone())).text("boxes", "[{\"label\": \"kidney\", "),
            400,
            "invalid_json",
            Some("boxes"),
        ),
        (
            "NaN in boxes",
            Form::new().part("image", Part::bytes(good.clone())).text("boxes", "[{\"label\":\"kidney\",\"box\":[NaN,0,9,9]}]"),
            400,
            "invalid_json",
            Some("boxes"),
        ),
        ("bad seq", form(good.clone(), &boxes()).text("seq", "seven"), 400, "invalid_field", Some("seq")),
        ("no boxes", form(good.clone(), &json!([])), 422, "invalid_boxes", Some("boxes")),
        (
            "negative box",
            form(good.clone(), &b(json!([tissue, {"label": "suction", "box": [-3, 0, 9, 9]}]))),
            422,
            "invalid_boxes",
            Some("boxes[1].box"),
        ),
        (
            "out of frame",
            form(good.clone(), &b(json!([tissue, {"label": "suction", "box": [10, 10, 64, 20]}]))),
            422,
            "invalid_boxes",
            Some("boxes[1].box"),
        ),
        (
            "inverted box",
            form(
                good.clone(),
                &b(json!([tissue, {"label": "suction", "box": [1, 1, 5, 5]}, {"label": "suction", "box": [30, 9, 20, 19]}])),
            ),
            422,
            "invalid_boxes",
            Some("boxes[2].box"),
        ),
        (
            "zero-width box",
            form(good.clone(), &b(json!([{"label": "kidney", "box": [5, 0, 5, 9]}]))),
            422,
            "invalid_boxes",
            Some("boxes[0].box"),
        ),
        (
            "unknown label",
            form(good.clone(), &b(json!([tissue, {"label": "scalpel", "box": [1, 1, 5, 5]}]))),
            422,
            "invalid_boxes",
            Some("boxes[1].label"),
        ),
        ("too many boxes", form(good.clone(), &Value::Array(vec![tissue.clone(); 9])), 422, "invalid_boxes", Some("boxes")),
        ("no tissue box", form(good.clone(), &b(json!([{"label": "suction", "box": [1, 1, 5, 5]}]))), 422, "invalid_boxes", Some("boxes")),
        (
            "tissue after instrument",
            form(good.clone(), &b(json!([tissue, {"label": "suction", "box": [1, 1, 5, 5]}, tissue]))),
            422,
            "invalid_boxes",
            Some("boxes[2]"),
        ),
        ("oversized body", form(vec![0u8; 300 << 10], &boxes()), 413, "payload_too_large", None),
        ("unknown part", form(good.clone(), &boxes()).text("colour", "red"), 400, "unknown_field", Some("colour")),
    ];
    for (name, form, status, code, field) in cases {
        let r = client.post(srv.url("/v1/frames")).multipart(form).send().await.unwrap();
        assert_eq!(r.status().as_u16(), status, "{name}");
        let body: Value = r.json().await.unwrap_or_else(|e| panic!("{name}: body is not JSON: {e}"));
        schemas.check("error", &body);
        assert_eq!(body["error"]["code"], code, "{name}: {body}");
        assert_eq!(body["error"]["field"].as_str(), field, "{name}: {body}");
    }
    // Non-multipart bodies.
    let raw = |ct: &'static str, body: &'static str| client.post(srv.url("/v1/frames")).header("content-type", ct).body(body);
    let cases = vec![
        ("wrong content type", raw("text/plain", "hello"), 415, "unsupported_media_type", None),
        ("malformed JSON body", raw("application/json", "{\"image\": "), 400, "invalid_json", None),
        ("JSON without boxes", raw("application/json", "{\"image\": \"\"}"), 400, "missing_field", Some("boxes")),
        ("bad base64", raw("application/json", "{\"image\": \"***\", \"boxes\": []}"), 400, "invalid_base64", Some("image")),
        ("multipart without boundary", raw("multipart/form-data", "x"), 400, "invalid_multipart", None),
    ];
    for (name, req, status, code, field) in cases {
        let r = req.send().await.unwrap();
        assert_eq!(r.status().as_u16(), status, "{name}");
        let body: Value = r.json().await.unwrap();
        schemas.check("error", &body);
        assert_eq!(body["error"]["code"], code, "{name}: {body}");
        assert_eq!(body["error"]["field"].as_str(), field, "{name}: {body}");
    }

    // The healthy stream is still served after all that.
    wait_reports(reports.load(Ordering::Relaxed) + 2).await;
    stop.store(true, Ordering::Relaxed);
    healthy.await.unwrap();
    let ok: Value = post_form(&client, &srv, form(png(64, 48), &boxes())).await.1;
    assert!(ok["caption"].is_string(), "the server still answers after the bad inputs");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_in_the_model_fails_only_that_frame() {
    let model = TestModel { panic_on_label: Some("stapler".into()), ..TestModel::instant() };
    let srv = start_server(Arc::new(model), test_config()).await;
    let client = reqwest::Client::new();
    let bad = json!([{"label": "kidney", "box": [0, 0, 63, 47]}, {"label": "stapler", "box": [1, 1, 9, 9]}]);
    // Several at once, so some share a batch with healthy frames.
    let mut tasks = Vec::new();
    for i in 0..6 {
        let (client, url) = (client.clone(), srv.url("/v1/frames"));
        let b = if i % 2 == 0 { bad.clone() } else { boxes() };
        tasks.push(tokio::spawn(async move { client.post(url).multipart(form(png(64, 48), &b)).send().await.unwrap() }));
    }
    for (i, t) in tasks.into_iter().enumerate() {
        let r = t.await.unwrap();
        let expect = if i % 2 == 0 { 500 } else { 200 };
        assert_eq!(r.status().as_u16(), expect, "frame {i}");
        if expect == 500 {
            let body: Value = r.json().await.unwrap();
            assert_eq!(body["error"]["code"], "model_error");
            assert!(body["error"]["message"].as_str().unwrap().contains("panicked"));
        }
    }
    let metrics = client.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("surgscene_model_panics_total 3"), "{metrics}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_answers_429_at_once() {
    let cfg = ServerConfig { queue_capacity: 1, max_batch: 1, ..test_config() };
    let srv = start_server(Arc::new(TestModel::new(Duration::from_millis(300))), cfg).await;
    let client = reqwest::Client::new();
    let mut tasks = Vec::new();
    for _ in 0..5 {
        let (client, url) = (client.clone(), srv.url("/v1/frames"));
        tasks.push(tokio::spawn(async move {
            let t = std::time::Instant::now();
            let r = client.post(url).multipart(form(png(64, 48), &boxes())).send().await.unwrap();
            (r.status().as_u16(), r.headers().get("retry-after").is_some(), t.elapsed())
        }));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut ok = 0;
    for t in tasks {
        let (status, retry_after, took) = t.await.unwrap();
        match status {
            200 => ok += 1,
            429 => {
                assert!(retry_after, "429 carries Retry-After");
                assert!(took < Duration::from_millis(250), "refused at once, not after waiting ({took:?})");
            }
            s => panic!("unexpected {s}"),
        }
    }
    // One running, one queued; the other three refused.
    assert_eq!(ok, 2);
    let metrics = client.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains("surgscene_frames_dropped_total{reason=\"overloaded\"} 3"), "{metrics}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_over_the_deadline_gets_408() {
    let cfg = ServerConfig { request_timeout_ms: 100, ..test_config() };
    let srv = start_server(Arc::new(TestModel::new(Duration::from_millis(400))), cfg).await;
    let t = std::time::Instant::now();
    let r = reqwest::Client::new().post(srv.url("/v1/frames")).multipart(form(png(64, 48), &boxes())).send().await.unwrap();
    assert_eq!(r.status(), 408);
    assert!(t.elapsed() < Duration::from_millis(350));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_keys_guard_http_and_websockets() {
    let cfg = ServerConfig { api_keys: vec!["sekret".into()], ..test_config() };
    let srv = start_server(model(), cfg).await;
    let client = reqwest::Client::new();
    assert_eq!(client.get(srv.url("/healthz")).send().await.unwrap().status(), 200, "probes stay open");
    assert_eq!(client.get(srv.url("/v1/model")).send().await.unwrap().status(), 401);
    let r = client.get(srv.url("/v1/model")).bearer_auth("wrong").send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(r.json::<Value>().await.unwrap()["error"]["code"], "unauthorized");
    assert_eq!(client.get(srv.url("/v1/model")).bearer_auth("sekret").send().await.unwrap().status(), 200);
    let r = client.post(srv.url("/v1/frames")).multipart(form(png(64, 48), &boxes())).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(client.get(srv.url("/metrics")).send().await.unwrap().status(), 401);

    // WebSocket: a bad header key is refused at the upgrade …
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut req = srv.ws_url("/v1/stream").into_client_request().unwrap();
    req.headers_mut().insert("authorization", "Bearer wrong".parse().unwrap());
    match tokio_tungstenite::connect_async(req).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => assert_eq!(resp.status(), 401),
        other => panic!("expected a 401, got {:?}", other.map(|_| ())),
    }
    // … a good one works, and browsers may send it in hello instead.
    let mut req = srv.ws_url("/v1/stream").into_client_request().unwrap();
    req.headers_mut().insert("authorization", "Bearer sekret".parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    use futures::SinkExt;
    ws.send(tokio_tungstenite::tungstenite::Message::Text(json!({"type": "hello"}).to_string().into())).await.unwrap();
    assert_eq!(next_json(&mut ws).await["type"], "ready");
    let (_ws, ready) = stream_connect(&srv, json!({"type": "hello", "token": "sekret"})).await;
    assert_eq!(ready["type"], "ready");
    let (mut ws, err) = stream_connect(&srv, json!({"type": "hello", "token": "nope"})).await;
    assert_eq!((err["type"].as_str(), err["code"].as_str()), (Some("error"), Some("unauthorized")));
    assert_eq!(close_code(&mut ws).await, Some(1008));
    // Watchers: header or ?token=.
    assert!(tokio_tungstenite::connect_async(srv.ws_url("/v1/sessions/a/watch")).await.is_err());
    assert!(tokio_tungstenite::connect_async(srv.ws_url("/v1/sessions/a/watch?token=sekret")).await.is_ok());
}

async fn close_code(ws: &mut Ws) -> Option<u16> {
    use futures::StreamExt;
    loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("closes in time") {
            Some(Ok(tokio_tungstenite::tungstenite::Message::Close(f))) => return f.map(|f| f.code.into()),
            Some(Ok(_)) => continue,
            _ => return None,
        }
    }
}

#[tokio::test]
async fn an_open_server_on_a_public_address_needs_explicit_consent() {
    let cfg = ServerConfig { addr: "0.0.0.0:0".parse().unwrap(), ..test_config() };
    let err = surgscene::server::Server::bind(model(), cfg.clone()).await.err().expect("refused");
    assert!(err.to_string().contains("--insecure-no-auth"), "{err}");
    let ok = surgscene::server::Server::bind(model(), ServerConfig { insecure_no_auth: true, ..cfg.clone() }).await;
    assert!(ok.is_ok());
    let keyed = surgscene::server::Server::bind(model(), ServerConfig { api_keys: vec!["k".into()], ..cfg }).await;
    assert!(keyed.is_ok());
}
