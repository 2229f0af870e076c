//! The `/v1/stream` client (`surgscene stream`, the `serve --demo` source) against the real
//! server in-process: frame folders with XML or JSON boxes, lock-step and paced sending with
//! drops, per-frame errors, auth, the CLI's output, and the demo feeding session `demo`.

mod common;

use std::sync::Arc;
use std::time::Duration;

use common::*;
use futures::StreamExt;
use serde_json::Value;
use surgscene::client::demo::{self, DemoConfig};
use surgscene::client::frames::{list_frames, load, BoxesFrom};
use surgscene::client::stream::{ClientError, Outcome, Pacing, StreamClient, StreamTarget};
use surgscene::data::synth::{write_dataset, Domain, ImageFormat, SynthConfig};
use surgscene::server::ServerConfig;
use tokio_tungstenite::tungstenite::Message;

/// A synthetic EndoVis18 sequence `seq_1/{left_frames,xml}` of `n` small frames.
fn synth_sequence(dir: &std::path::Path, n: usize) -> std::path::PathBuf {
    let cfg = SynthConfig { width: 160, height: 128, format: ImageFormat::Jpeg { quality: 90 }, ..SynthConfig::new(Domain::Source, 3) };
    write_dataset(&cfg, dir, &[1], n).unwrap();
    dir.join("seq_1")
}

fn target(srv: &TestServer, session: Option<&str>, token: Option<&str>) -> StreamTarget {
    StreamTarget { url: srv.ws_url("/v1/stream"), token: token.map(String::from), session: session.map(String::from) }
}

fn frames_of(files: Vec<surgscene::client::frames::FrameFile>) -> futures::stream::BoxStream<'static, Result<surgscene::client::stream::OutgoingFrame, ClientError>> {
    futures::stream::iter(files).then(|f| async move { load(&f).await }).boxed()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lockstep_sends_a_sequence_with_its_xml_boxes_and_answers_every_frame() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_sequence(dir.path(), 4);
    let files = list_frames(&seq, None).unwrap();
    assert_eq!(files.len(), 4);
    // The dataset root is not a frame folder; the error names a sequence to pass instead.
    let err = list_frames(dir.path(), None).unwrap_err().to_string();
    assert!(err.contains("no .png/.jpg/.ppm frames") && err.contains("seq_1"), "{err}");
    assert_eq!(files[0].name, "frame000.jpg");
    // The XML's objects, tissue first, as the server spells the classes.
    assert_eq!(files[0].boxes[0].label, "kidney");
    assert!(files[0].boxes.len() >= 2, "the synthetic scene has instruments");

    let srv = start_server(model(), test_config()).await;
    let client = StreamClient::connect(&target(&srv, Some("or-7"), None)).await.unwrap();
    assert_eq!(client.ready()["type"], "ready");
    let mut seen = Vec::new();
    let summary = client
        .play(frames_of(files), Pacing::Lockstep, 10, std::future::pending(), |r| seen.push((r.seq, r.name.clone(), r.outcome.clone())))
        .await
        .unwrap();
    assert_eq!((summary.sent, summary.processed, summary.dropped_total(), summary.errors_total(), summary.unanswered), (4, 4, 0, 0, 0));
    assert!(summary.closed.is_none());
    let seqs: Vec<i64> = seen.iter().map(|s| s.0).collect();
    assert_eq!(seqs, vec![10, 11, 12, 13], "numbered from first_seq, answered in order");
    for (_, name, outcome) in &seen {
        let Outcome::Report(r) = outcome else { panic!("{name}: {outcome:?}") };
        assert_eq!(r.session.as_deref(), Some("or-7"));
        assert!(!r.caption.is_empty() && r.timings_ms.contains_key("total"));
    }
    let lat = summary.latency_ms.unwrap();
    assert_eq!(lat.count, 4);
    assert!(lat.p50 > 0.0 && lat.p50 <= lat.p95 && lat.p95 <= lat.max);
    // Client-side latency includes the server's own total.
    assert!(lat.max >= summary.server_total_ms.unwrap().max);
    srv.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_source_faster_than_the_model_sees_frames_dropped_not_lost() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_sequence(dir.path(), 3);
    let files = list_frames(&seq, Some(BoxesFrom::Xml)).unwrap();
    let srv = start_server(Arc::new(TestModel::new(Duration::from_millis(150))), test_config()).await;
    let client = StreamClient::connect(&target(&srv, None, None)).await.unwrap();
    // 12 frames at 100 fps against a 150 ms model: most are superseded (newest frame wins).
    let stream = futures::stream::iter((0..12).map(move |i| files[i % 3].clone())).then(|f| async move { load(&f).await }).boxed();
    let summary = client.play(stream, Pacing::Fps(100.0), 0, std::future::pending(), |_| {}).await.unwrap();
    assert_eq!(summary.sent, 12);
    assert_eq!(summary.processed + summary.dropped_total() + summary.errors_total(), 12, "one answer per frame: {summary:?}");
    assert!(summary.dropped.get("superseded").copied().unwrap_or(0) >= 6, "{summary:?}");
    assert!(summary.processed >= 2, "the first and the last frame run: {summary:?}");
    assert!(summary.to_text().contains("superseded"));
    srv.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_boxes_are_answered_as_errors_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a.png"), png(64, 48)).unwrap();
    std::fs::write(dir.path().join("b.png"), png(64, 48)).unwrap();
    std::fs::write(dir.path().join("a.json"), boxes().to_string()).unwrap();
    // b has no boxes file yet: listing fails before anything is sent, naming where it looked.
    let err = list_frames(dir.path(), Some(BoxesFrom::Json)).unwrap_err().to_string();
    assert!(err.contains("frame b") && err.contains("b.json"), "{err}");
    std::fs::write(dir.path().join("b.json"), r#"[{"label": "kidney", "box": [0, 0, 63, 47]}, {"label": "suction", "box": [10, 10, 500, 20]}]"#).unwrap();
    let files = list_frames(dir.path(), None).unwrap();
    let srv = start_server(model(), test_config()).await;
    let client = StreamClient::connect(&target(&srv, None, None)).await.unwrap();
    let mut errors = Vec::new();
    let summary = client
        .play(frames_of(files), Pacing::Lockstep, 0, std::future::pending(), |r| {
            if let Outcome::Error { code, field, .. } = &r.outcome {
                errors.push((r.name.clone(), code.clone(), field.clone()));
            }
        })
        .await
        .unwrap();
    assert_eq!((summary.processed, summary.errors_total()), (1, 1));
    assert_eq!(errors.len(), 1);
    assert_eq!(errors[0].0, "b.png");
    assert_eq!(errors[0].2.as_deref(), Some("boxes[1].box"), "{errors:?}");
    srv.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_are_sent_and_a_refusal_is_a_clear_error() {
    let cfg = ServerConfig { api_keys: vec!["k1".into()], ..test_config() };
    let srv = start_server(model(), cfg).await;
    let err = StreamClient::connect(&target(&srv, None, Some("wrong"))).await.err().unwrap();
    assert!(matches!(err, ClientError::Refused { status: 401, .. }), "{err}");
    assert!(err.to_string().contains("--api-key"), "{err}");
    let err = StreamClient::connect(&target(&srv, None, None)).await.err().unwrap();
    assert!(matches!(&err, ClientError::Hello { code, .. } if code == "unauthorized"), "{err}");
    assert!(StreamClient::connect(&target(&srv, None, Some("k1"))).await.is_ok());
    // Nobody listening at all.
    let closed = format!("ws://{}/v1/stream", std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap());
    let t = StreamTarget { url: closed.clone(), token: None, session: None };
    let err = StreamClient::connect(&t).await.err().unwrap();
    assert!(matches!(err, ClientError::Connect { .. }) && err.to_string().contains(&closed), "{err}");
    srv.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stream_command_prints_lines_and_a_json_summary() {
    let dir = tempfile::tempdir().unwrap();
    let seq = synth_sequence(dir.path(), 3);
    let srv = start_server(model(), test_config()).await;
    let server = srv.url("");
    let frames = seq.join("left_frames");
    let out = tokio::process::Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["stream", "--server", &server, "--frames", frames.to_str().unwrap(), "--boxes-from", "xml", "--fps", "20"])
        .args(["--session", "cli-1", "--json", "--repeat", "2"])
        .output()
        .await
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)));
    assert_eq!(summary["sent"], 6);
    let dropped: u64 = summary["dropped"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(summary["processed"].as_u64().unwrap() + dropped, 6, "{summary}");
    for k in ["p50", "p95", "p99", "max"] {
        assert!(summary["latency_ms"][k].as_f64().unwrap() > 0.0, "{k}: {summary}");
    }
    // One line per answered frame on stderr, each with its latency.
    let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with("seq ")).collect();
    assert_eq!(lines.len(), 6, "{stderr}");
    assert!(lines.iter().all(|l| l.contains(" ms") && (l.contains("report") || l.contains("dropped"))), "{stderr}");

    // Without a server: a clear error naming the URL, non-zero exit.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["stream", "--server", "http://127.0.0.1:9", "--frames", frames.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("ws://127.0.0.1:9/v1/stream"), "{}", String::from_utf8_lossy(&out.stderr));
    srv.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_source_feeds_session_demo_through_the_stream_route() {
    let srv = start_server(model(), test_config()).await;
    let mut watcher = connect(&srv.ws_url("/v1/sessions/demo/watch?frames=1")).await.unwrap();
    assert_eq!(next_json(&mut watcher).await["type"], "watching");
    let cfg = DemoConfig { fps: 20.0, width: 160, height: 128, loop_frames: 4, ..DemoConfig::new(srv.ws_url("/v1/stream"), None) };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let task = tokio::spawn(demo::run(cfg, stop_rx));
    let mut seqs = Vec::new();
    while seqs.len() < 6 {
        let r = next_json(&mut watcher).await;
        assert_eq!((r["type"].as_str(), r["session"].as_str()), (Some("report"), Some(demo::DEMO_SESSION)));
        assert!(r["nodes"].as_array().unwrap().len() >= 2, "synthetic boxes: {r}");
        seqs.push(r["seq"].as_i64().unwrap());
        // Its preview says which frame size the boxes refer to.
        let jpeg = loop {
            match tokio::time::timeout(Duration::from_secs(20), watcher.next()).await.unwrap() {
                Some(Ok(Message::Binary(b))) => break b,
                Some(Ok(Message::Ping(_))) => continue,
                other => panic!("expected the preview, got {other:?}"),
            }
        };
        let marker = b"surgscene-frame 160x128";
        assert!(jpeg.windows(marker.len()).any(|w| w == marker), "preview comment missing");
        assert!(image::load_from_memory(&jpeg).is_ok());
    }
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "seq increases across the loop: {seqs:?}");
    assert!(*seqs.last().unwrap() >= 5, "the 4-frame loop repeats: {seqs:?}");
    stop_tx.send_replace(true);
    tokio::time::timeout(Duration::from_secs(10), task).await.expect("the demo stops when told").unwrap();
    srv.stop().await.unwrap();
}
