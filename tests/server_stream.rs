//! `/v1/stream` and `watch`: the WebSocket protocol, newest-frame-wins under load, slow readers,
//! keep-alive, size limits and graceful shutdown.

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use base64::Engine as _;
use common::*;
use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use surgscene::server::ServerConfig;
use tokio_tungstenite::tungstenite::Message;

fn text(v: Value) -> Message {
    Message::Text(v.to_string().into())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_answers_each_frame_in_order_and_survives_bad_frames() {
    let srv = start_server(model(), test_config()).await;
    let schemas = Schemas::load();
    let (mut ws, ready) = stream_connect(&srv, json!({"type": "hello", "session": "s"})).await;
    schemas.check("ws_ready", &ready);
    schemas.check("ws_server_message", &ready);
    assert_eq!(ready["session"], "s");
    assert_eq!(ready["model"]["interactions"].as_array().unwrap().len(), 13);

    let img = png(64, 48);
    let t = Instant::now();
    for seq in 0..5 {
        send_frame(&mut ws, seq, &boxes(), &img).await;
        let r = next_json(&mut ws).await;
        schemas.check("ws_report", &r);
        assert_eq!((r["type"].as_str(), r["seq"].as_i64(), r["session"].as_str()), (Some("report"), Some(seq), Some("s")));
    }
    eprintln!("5 sequential frames: {:?}", t.elapsed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn per_frame_faults_are_answered_and_the_connection_stays_up() {
    let srv = start_server(model(), test_config()).await;
    let schemas = Schemas::load();

    // Frames before hello are refused, with their seq.
    let mut early = connect(&srv.ws_url("/v1/stream")).await.unwrap();
    send_frame(&mut early, 4, &boxes(), &png(64, 48)).await;
    let e = next_json(&mut early).await;
    assert_eq!((e["type"].as_str(), e["seq"].as_i64(), e["code"].as_str()), (Some("error"), Some(4), Some("hello_required")));

    let (mut ws, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    let img = png(64, 48);
    let expect = |m: Value, ty: &str, seq: Option<i64>, code: Option<&str>, field: Option<&str>| {
        schemas.check("ws_server_message", &m);
        assert_eq!(m["type"], ty, "{m}");
        assert_eq!(m["seq"].as_i64(), seq, "{m}");
        assert_eq!(m["code"].as_str(), code, "{m}");
        assert_eq!(m["field"].as_str(), field, "{m}");
    };
    // Bad box → error for that seq.
    let bad = json!([{"label": "kidney", "box": [0, 0, 63, 47]}, {"label": "suction", "box": [0, 0, 70, 9]}]);
    send_frame(&mut ws, 0, &bad, &img).await;
    expect(next_json(&mut ws).await, "error", Some(0), Some("invalid_boxes"), Some("boxes[1].box"));
    // Corrupt image → error for that seq.
    send_frame(&mut ws, 1, &boxes(), b"\x89PNG\r\n\x1a\nnot really").await;
    expect(next_json(&mut ws).await, "error", Some(1), Some("invalid_image"), Some("image"));
    // Not JSON, unknown message type, binary without a header, second hello: protocol errors.
    ws.send(Message::Text("{nope".into())).await.unwrap();
    expect(next_json(&mut ws).await, "error", None, Some("invalid_json"), None);
    ws.send(text(json!({"type": "dance", "seq": 9}))).await.unwrap();
    expect(next_json(&mut ws).await, "error", Some(9), Some("invalid_message"), None);
    ws.send(Message::Binary(img.clone().into())).await.unwrap();
    expect(next_json(&mut ws).await, "error", None, Some("unexpected_binary"), None);
    ws.send(text(json!({"type": "hello"}))).await.unwrap();
    expect(next_json(&mut ws).await, "error", None, Some("duplicate_hello"), None);
    // A header followed by another header: the first is answered missing_image.
    ws.send(text(json!({"type": "frame", "seq": 2, "boxes": boxes()}))).await.unwrap();
    send_frame(&mut ws, 3, &boxes(), &img).await;
    expect(next_json(&mut ws).await, "error", Some(2), Some("missing_image"), Some("image"));
    expect(next_json(&mut ws).await, "report", Some(3), None, None);
    // The image may ride in the header as base64; seq defaults to the previous + 1.
    let b64 = base64::engine::general_purpose::STANDARD.encode(&img);
    ws.send(text(json!({"type": "frame", "boxes": boxes(), "image": b64}))).await.unwrap();
    let r = next_json(&mut ws).await;
    expect(r.clone(), "report", Some(4), None, None);
    schemas.check("ws_report", &r);
}

/// Eight clients each push frames without waiting, against a model slower than their rate:
/// each frame gets exactly one answer, in order; stale queued frames are superseded; frames
/// of different streams share batches.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn eight_fast_streams_get_one_answer_per_frame_newest_winning() {
    const STREAMS: usize = 8;
    const FRAMES: i64 = 30;
    let model = Arc::new(TestModel::new(Duration::from_millis(15)));
    let cfg = ServerConfig { max_batch: 4, max_batch_wait_ms: 3, ..test_config() };
    let srv = start_server(model.clone(), cfg).await;
    let mut tasks = Vec::new();
    for s in 0..STREAMS {
        let (ws, _) = stream_connect(&srv, json!({"type": "hello", "session": format!("s{s}")})).await;
        tasks.push(tokio::spawn(async move {
            let (mut tx, mut rx) = ws.split();
            let img = png(64, 48);
            let sender = tokio::spawn(async move {
                for seq in 0..FRAMES {
                    tx.send(text(json!({"type": "frame", "seq": seq, "boxes": boxes()}))).await.unwrap();
                    tx.send(Message::Binary(img.clone().into())).await.unwrap();
                    tokio::time::sleep(Duration::from_millis(2)).await;
                }
                tx
            });
            let mut answers = Vec::new();
            while answers.len() < FRAMES as usize {
                match tokio::time::timeout(Duration::from_secs(20), rx.next()).await.expect("answers keep coming") {
                    Some(Ok(Message::Text(t))) => answers.push(serde_json::from_str::<Value>(t.as_str()).unwrap()),
                    Some(Ok(_)) => {}
                    other => panic!("stream {s} ended early: {other:?}"),
                }
            }
            let _tx = sender.await.unwrap();
            answers
        }));
    }
    let schemas = Schemas::load();
    let (mut reports, mut superseded) = (0, 0);
    for (s, t) in tasks.into_iter().enumerate() {
        let answers = t.await.unwrap();
        let seqs: Vec<i64> = answers.iter().map(|a| a["seq"].as_i64().unwrap()).collect();
        assert_eq!(seqs, (0..FRAMES).collect::<Vec<_>>(), "stream {s}: one answer per frame, in order");
        for a in &answers {
            schemas.check("ws_server_message", a);
            match a["type"].as_str().unwrap() {
                "report" => reports += 1,
                "dropped" => {
                    assert_eq!(a["reason"], "superseded", "{a}");
                    superseded += 1;
                }
                other => panic!("unexpected {other}: {a}"),
            }
        }
        assert_eq!(answers.last().unwrap()["type"], "report", "stream {s}: the newest frame always runs");
    }
    let total = STREAMS * FRAMES as usize;
    assert_eq!(reports + superseded, total);
    assert!(superseded > 0 && reports >= STREAMS, "reports {reports}, superseded {superseded}");
    let (frames, batches) =
        (model.frames.load(std::sync::atomic::Ordering::Relaxed), model.batches.load(std::sync::atomic::Ordering::Relaxed));
    assert_eq!(frames, reports, "only reported frames reached the model");
    assert!(batches < frames, "frames of different streams were batched ({frames} frames in {batches} batches)");
    let metrics = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains(&format!("surgscene_frames_dropped_total{{reason=\"superseded\"}} {superseded}")), "{metrics}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_drops_stream_frames_as_overloaded() {
    let cfg = ServerConfig { queue_capacity: 1, max_batch: 1, ..test_config() };
    let srv = start_server(Arc::new(TestModel::new(Duration::from_millis(200))), cfg).await;
    let img = png(64, 48);
    let mut socks = Vec::new();
    for _ in 0..3 {
        socks.push(stream_connect(&srv, json!({"type": "hello"})).await.0);
    }
    for ws in socks.iter_mut() {
        send_frame(ws, 0, &boxes(), &img).await;
        tokio::time::sleep(Duration::from_millis(40)).await;
    }
    let answers: Vec<Value> = futures::future::join_all(socks.iter_mut().map(next_json)).await;
    assert_eq!(answers[0]["type"], "report", "running");
    assert_eq!(answers[1]["type"], "report", "queued, then run");
    assert_eq!((answers[2]["type"].as_str(), answers[2]["reason"].as_str()), (Some("dropped"), Some("overloaded")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_does_not_read_is_disconnected_with_1008() {
    // 64 KiB reports, 4 queued messages: a few MB of socket buffers fill quickly.
    let model = TestModel { caption_pad: 64 << 10, ..TestModel::instant() };
    let cfg = ServerConfig { limits: surgscene::server::limits::Limits { ws_send_queue: 4, ..Default::default() }, ..test_config() };
    let srv = start_server(Arc::new(model), cfg).await;
    let (mut slow, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    let (mut healthy, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    let img = png(64, 48);
    let t = Instant::now();
    let mut seq = 0;
    loop {
        // Send in bursts without reading, until the server gives up on us.
        for _ in 0..20 {
            if tokio::time::timeout(Duration::from_millis(200), send_frame(&mut slow, seq, &boxes(), &img)).await.is_err() {
                break;
            }
            seq += 1;
        }
        let metrics = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
        if metrics.contains("surgscene_slow_consumer_disconnects_total 1") {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "never disconnected after {seq} frames");
    }
    // The other stream is unaffected.
    send_frame(&mut healthy, 0, &boxes(), &img).await;
    assert_eq!(next_json(&mut healthy).await["type"], "report");
    // Reading now drains what was buffered, then the close frame.
    let close = loop {
        match tokio::time::timeout(Duration::from_secs(10), slow.next()).await.expect("ends in time") {
            Some(Ok(Message::Close(f))) => break f,
            Some(Ok(_)) => continue,
            other => panic!("expected a close frame, got {other:?}"),
        }
    };
    let close = close.expect("a close frame with a code");
    assert_eq!(u16::from(close.code), 1008);
    assert!(close.reason.contains("not reading"), "{}", close.reason);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_peers_time_out_and_oversized_messages_close_1009() {
    let cfg = ServerConfig {
        ping_interval_ms: 50,
        hello_timeout_ms: 100,
        limits: surgscene::server::limits::Limits { max_ws_message_bytes: 64 << 10, ..Default::default() },
        ..test_config()
    };
    let srv = start_server(model(), cfg).await;
    let (mut big, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    big.send(Message::Binary(vec![0u8; 100 << 10].into())).await.unwrap();
    assert_eq!(close_of(&mut big).await, Some(1009));

    // No hello in time: told so, then closed.
    let mut mute = connect(&srv.ws_url("/v1/stream")).await.unwrap();
    let e = next_json(&mut mute).await;
    assert_eq!((e["type"].as_str(), e["code"].as_str()), (Some("error"), Some("hello_timeout")));
    assert_eq!(close_of(&mut mute).await, Some(1008));

    // A peer that does not even answer pings (it never reads) is dropped after 3 periods.
    let (mut silent, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert_eq!(close_of(&mut silent).await, Some(1008));

    // One that reads (so its library answers pings) stays connected.
    let (mut alive, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(400) {
        if let Ok(m) = tokio::time::timeout(Duration::from_millis(50), alive.next()).await {
            assert!(matches!(m, Some(Ok(Message::Ping(_)))), "only pings while idle: {m:?}");
        }
    }
    send_frame(&mut alive, 0, &boxes(), &png(64, 48)).await;
    assert_eq!(next_json(&mut alive).await["type"], "report");
}

async fn close_of(ws: &mut Ws) -> Option<u16> {
    loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("closes in time") {
            Some(Ok(Message::Close(f))) => return f.map(|f| f.code.into()),
            Some(Ok(_)) => continue,
            other => {
                eprintln!("socket ended without a close frame: {other:?}");
                return None;
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watchers_see_a_sessions_reports_and_previews() {
    let srv = start_server(model(), test_config()).await;
    let schemas = Schemas::load();
    let mut watcher = connect(&srv.ws_url("/v1/sessions/or-1/watch?frames=1")).await.unwrap();
    let mut plain = connect(&srv.ws_url("/v1/sessions/or-1/watch")).await.unwrap();
    let mut other = connect(&srv.ws_url("/v1/sessions/or-2/watch")).await.unwrap();
    for w in [&mut watcher, &mut plain, &mut other] {
        let hello = next_json(w).await;
        schemas.check("watch_message", &hello);
        assert_eq!(hello["type"], "watching");
    }
    let (mut ws, _) = stream_connect(&srv, json!({"type": "hello", "session": "or-1"})).await;
    let img = png(640, 480);
    let b = json!([{"label": "kidney", "box": [0, 0, 639, 479]}, {"label": "suction", "box": [10, 10, 100, 100]}]);
    for seq in 0..3 {
        send_frame(&mut ws, seq, &b, &img).await;
        assert_eq!(next_json(&mut ws).await["type"], "report");
    }
    for seq in 0..3 {
        let r = next_json(&mut watcher).await;
        schemas.check("watch_message", &r);
        assert_eq!((r["type"].as_str(), r["seq"].as_i64(), r["session"].as_str()), (Some("report"), Some(seq), Some("or-1")));
        let jpeg = match tokio::time::timeout(Duration::from_secs(5), watcher.next()).await.unwrap() {
            Some(Ok(Message::Binary(b))) => b,
            other => panic!("expected the preview, got {other:?}"),
        };
        let preview = image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg).unwrap();
        assert_eq!((preview.width(), preview.height()), (320, 240), "longest side limited to watch_frame_side");
        assert_eq!(next_json(&mut plain).await["seq"], seq, "no preview for plain watchers");
    }
    // HTTP frames with a session are published too.
    let form = reqwest::multipart::Form::new()
        .part("image", reqwest::multipart::Part::bytes(png(64, 48)).file_name("f.png"))
        .text("boxes", boxes().to_string())
        .text("session", "or-1");
    let r = reqwest::Client::new().post(srv.url("/v1/frames")).multipart(form).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let r = next_json(&mut plain).await;
    schemas.check("watch_message", &r);
    assert_eq!((r["type"].as_str(), r.get("seq")), (Some("report"), None));
    // The other session heard nothing.
    assert!(tokio::time::timeout(Duration::from_millis(100), other.next()).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_finishes_queued_frames_then_closes_1001() {
    let cfg = ServerConfig { max_batch: 1, ..test_config() };
    let mut srv = start_server(Arc::new(TestModel::new(Duration::from_millis(150))), cfg).await;
    let (mut ws, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    let mut watcher = connect(&srv.ws_url("/v1/sessions/x/watch")).await.unwrap();
    let _ = next_json(&mut watcher).await;
    let img = png(64, 48);
    // Frame 0 runs, the HTTP frame and frame 1 wait in the queue.
    send_frame(&mut ws, 0, &boxes(), &img).await;
    tokio::time::sleep(Duration::from_millis(30)).await;
    let form =
        reqwest::multipart::Form::new().part("image", reqwest::multipart::Part::bytes(img.clone())).text("boxes", boxes().to_string());
    let url = srv.url("/v1/frames");
    let http = tokio::spawn(async move { reqwest::Client::new().post(url).multipart(form).send().await.unwrap().status().as_u16() });
    tokio::time::sleep(Duration::from_millis(30)).await;
    send_frame(&mut ws, 1, &boxes(), &img).await;
    tokio::time::sleep(Duration::from_millis(30)).await;
    let t = Instant::now();
    let stopped = srv.begin_stop();
    assert_eq!((next_json(&mut ws).await["seq"].as_i64()), Some(0));
    let r1 = next_json(&mut ws).await;
    assert_eq!((r1["type"].as_str(), r1["seq"].as_i64()), (Some("report"), Some(1)), "queued frame finished: {r1}");
    assert_eq!(close_of(&mut ws).await, Some(1001));
    assert_eq!(close_of(&mut watcher).await, Some(1001));
    assert_eq!(http.await.unwrap(), 200, "the in-flight HTTP frame was answered");
    stopped.await.unwrap().expect("server exits cleanly");
    assert!(t.elapsed() < Duration::from_secs(3), "drained promptly ({:?})", t.elapsed());
    assert!(reqwest::get(srv.url("/healthz")).await.is_err(), "no longer accepting");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_connection_limit_refuses_with_503_and_frees_on_close() {
    let cfg = ServerConfig { max_connections: 2, ..test_config() };
    let srv = start_server(model(), cfg).await;
    let (mut a, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    let _b = connect(&srv.ws_url("/v1/sessions/z/watch")).await.unwrap();
    match connect(&srv.ws_url("/v1/stream")).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => assert_eq!(resp.status(), 503),
        other => panic!("expected 503, got {:?}", other.map(|_| ())),
    }
    assert_eq!(reqwest::get(srv.url("/v1/model")).await.unwrap().status(), 503);
    assert_eq!(reqwest::get(srv.url("/healthz")).await.unwrap().status(), 200, "probes bypass the limit");
    a.close(None).await.unwrap();
    let t = Instant::now();
    while connect(&srv.ws_url("/v1/stream")).await.is_err() {
        assert!(t.elapsed() < Duration::from_secs(3), "the closed socket's slot was never freed");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// A frame whose header is fine but whose pixels do not decode now fails in the engine's lazy
/// decode stage, not in the server before queueing: still an `invalid_image` error naming
/// `image`, for its seq, counted as invalid; the stream goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_that_fails_to_decode_in_the_engine_is_answered_invalid_image() {
    let srv = start_server(model(), test_config()).await;
    let (mut ws, _) = stream_connect(&srv, json!({"type": "hello", "session": "undecodable"})).await;
    let mut bad = png(64, 48);
    // Inside the IDAT chunk (signature 8 + IHDR 25 + length and type 8): the header still reads.
    for b in &mut bad[41..49] {
        *b ^= 0xFF;
    }
    send_frame(&mut ws, 0, &boxes(), &bad).await;
    let e = next_json(&mut ws).await;
    assert_eq!(
        (e["type"].as_str(), e["seq"].as_i64(), e["code"].as_str(), e["field"].as_str()),
        (Some("error"), Some(0), Some("invalid_image"), Some("image")),
        "{e}"
    );
    send_frame(&mut ws, 1, &boxes(), &png(64, 48)).await;
    let r = next_json(&mut ws).await;
    assert_eq!((r["type"].as_str(), r["seq"].as_i64()), (Some("report"), Some(1)), "{r}");
    let t = &r["timings_ms"];
    assert!(t["decode"].as_f64().unwrap() > 0.0 && t["preprocess"].as_f64().unwrap() >= 0.0, "{t}");
    assert!(t["total"].as_f64().unwrap() >= t["decode"].as_f64().unwrap() + t["queue"].as_f64().unwrap(), "{t}");
    let metrics = reqwest::get(srv.url("/metrics")).await.unwrap().text().await.unwrap();
    assert!(metrics.contains("surgscene_frames_dropped_total{reason=\"invalid\"} 1"), "{metrics}");
}
