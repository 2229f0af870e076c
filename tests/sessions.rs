//! Session reports (issue #6): the hysteresis aggregation on hand-made frame sequences, a
//! synthetic session streamed through the real server against its ground truth, dropped
//! frames recorded with their reasons, SIGKILL of the real binary losing no answered frame,
//! schema migrations, delete (every row, even from the file's bytes) and retention, the
//! schemas of every answer, and the offline `surgscene report`.

mod common;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::hash::{Hash, Hasher};
use std::io::BufRead;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use futures::{SinkExt, StreamExt};
use serde_json::{json, Value};
use surgscene::data::endovis::Annotation;
use surgscene::data::synth::{render_sequence, Domain, SynthConfig};
use surgscene::engine::model::{FrameInput, FrameModel};
use surgscene::labels;
use surgscene::model::error::ModelError;
use surgscene::protocol::{Edge, ModelInfo, Node, Report};
use surgscene::server::ServerConfig;
use surgscene::session::aggregate::aggregate;
use surgscene::session::record::{FrameRecord, FrameStatus, StoredBox, StoredEdge, StoredFrame};
use surgscene::session::store::{NewFrame, Store, DB_FILE};
use surgscene::session::{migrations, Smoothing};
use tokio_tungstenite::tungstenite::Message;

// ---------------------------------------------------------------- aggregation, by hand

/// A processed frame at `t` ms (client clock) with these (instrument, interaction, confidence)
/// edges to the kidney, the instruments' boxes, and a caption.
fn frame(id: i64, t: f64, edges: &[(&str, &str, f32)], caption: &str) -> StoredFrame {
    let mut boxes = vec![StoredBox { label: "kidney".into(), bbox: [0.0, 0.0, 63.0, 47.0] }];
    boxes.extend(edges.iter().map(|(i, _, _)| StoredBox { label: i.to_string(), bbox: [1.0, 1.0, 9.0, 9.0] }));
    StoredFrame {
        id,
        frame: FrameRecord {
            seq: Some(100 + id),
            received_ms: 1_000_000 + id,
            time_ms: Some(t),
            status: FrameStatus::Processed,
            reason: None,
            caption: Some(caption.into()),
            boxes,
            edges: edges
                .iter()
                .map(|(i, k, c)| StoredEdge {
                    instrument: i.to_string(),
                    tissue: "kidney".into(),
                    interaction: k.to_string(),
                    confidence: *c,
                })
                .collect(),
            total_ms: Some(5.0),
        },
    }
}

fn dropped(id: i64, t: f64, reason: &str) -> StoredFrame {
    StoredFrame { id, frame: FrameRecord::dropped(Some(100 + id), reason, 1_000_000 + id, Some(t)) }
}

/// `pattern`: one char per frame, `G` = bipolar forceps grasping, `.` = nothing, `d` = dropped.
fn sequence(pattern: &str) -> Vec<StoredFrame> {
    pattern
        .chars()
        .enumerate()
        .map(|(i, c)| {
            let t = i as f64 * 40.0;
            match c {
                'G' => frame(i as i64, t, &[("bipolar_forceps", "Grasping", 0.8)], "bipolar forceps grasping tissue"),
                'd' => dropped(i as i64, t, "superseded"),
                _ => frame(i as i64, t, &[], "no instrument"),
            }
        })
        .collect()
}

const S35: Smoothing = Smoothing { open_frames: 3, close_frames: 5 };

#[test]
fn a_one_frame_flicker_does_not_split_an_interval() {
    let t = aggregate(&sequence("..GGGGG.GGGG...."), S35);
    assert_eq!(t.interactions.len(), 1, "{:#?}", t.interactions);
    let i = &t.interactions[0];
    assert_eq!((i.instrument.as_str(), i.tissue.as_str(), i.interaction.as_str()), ("bipolar_forceps", "kidney", "Grasping"));
    assert_eq!((i.span.start_frame, i.span.end_frame, i.span.frames), (2, 11, 9));
    assert_eq!((i.span.start_seq, i.span.end_seq), (Some(102), Some(111)));
    assert!((i.span.start_s - 0.08).abs() < 1e-9 && (i.span.end_s - 0.44).abs() < 1e-9, "{:?}", i.span);
    assert!((i.span.duration_s - 0.36).abs() < 1e-9);
    assert!((i.mean_confidence - 0.8).abs() < 1e-6);
    // A gap of close_frames does split it.
    let t = aggregate(&sequence("GGGG.....GGGG"), S35);
    let spans: Vec<_> = t.interactions.iter().map(|i| (i.span.start_frame, i.span.end_frame)).collect();
    assert_eq!(spans, vec![(0, 3), (9, 12)]);
}

#[test]
fn a_short_blip_opens_no_interval() {
    let t = aggregate(&sequence("....GG....G.G.G....."), S35);
    assert!(t.interactions.is_empty(), "{:#?}", t.interactions);
    // The instrument was on screen in those frames, but never 3 in a row either.
    assert_eq!(t.instruments.len(), 1);
    assert_eq!(t.instruments[0].frames, 5);
    assert!(t.instruments[0].spans.is_empty());
    // With one-frame smoothing the raw runs come back.
    let raw = aggregate(&sequence("....GG....G.G.G....."), Smoothing { open_frames: 1, close_frames: 1 });
    assert_eq!(raw.interactions.len(), 4);
}

#[test]
fn boundaries_at_the_start_and_end_of_the_session() {
    let t = aggregate(&sequence("GGG......GGG"), S35);
    let spans: Vec<_> = t.interactions.iter().map(|i| (i.span.start_frame, i.span.end_frame, i.span.frames)).collect();
    assert_eq!(spans, vec![(0, 2, 3), (9, 11, 3)], "an interval may start at frame 0 and end on the last frame");
    assert!((t.duration_s - 0.44).abs() < 1e-9);
}

#[test]
fn dropped_frames_neither_break_nor_extend_intervals_and_are_counted() {
    // GG d d d GG: three dropped frames inside; on processed frames it is one unbroken run of 4.
    let t = aggregate(&sequence("..GGdddGG..dd"), S35);
    assert_eq!(t.interactions.len(), 1);
    assert_eq!((t.interactions[0].span.start_frame, t.interactions[0].span.end_frame, t.interactions[0].span.frames), (2, 8, 4));
    assert_eq!((t.frames.seen, t.frames.processed, t.frames.dropped, t.frames.rejected), (13, 8, 5, 0));
    assert_eq!(t.frames.dropped_by_reason, BTreeMap::from([("superseded".to_string(), 5)]));
    assert_eq!(t.smoothing.params, S35);
    assert_eq!(t.smoothing.method, "hysteresis");
}

#[test]
fn idle_is_not_an_interaction_and_pairs_and_kinds_are_separate() {
    let mut frames = Vec::new();
    for i in 0..12 {
        let t = i as f64 * 40.0;
        let kind = if i < 6 { "Grasping" } else { "Retraction" };
        frames.push(frame(i, t, &[("bipolar_forceps", kind, 0.9), ("suction", "Idle", 0.99)], "x"));
    }
    let t = aggregate(&frames, S35);
    let got: Vec<_> = t.interactions.iter().map(|i| (i.interaction.as_str(), i.span.start_frame, i.span.end_frame)).collect();
    assert_eq!(got, vec![("Grasping", 0, 5), ("Retraction", 6, 11)]);
    assert_eq!(t.smoothing.ignored_interactions, vec!["Idle"]);
    let names: Vec<_> = t.instruments.iter().map(|u| (u.instrument.as_str(), u.frames)).collect();
    assert_eq!(names, vec![("bipolar_forceps", 12), ("suction", 12)], "idle instruments are still on screen");
}

#[test]
fn captions_are_deduplicated_into_ranges_and_flicker_is_ignored() {
    let caps = ["a", "a", "a", "a", "b", "a", "a", "c", "c", "c", "c", "c"];
    let frames: Vec<_> = caps.iter().enumerate().map(|(i, c)| frame(i as i64, i as f64 * 40.0, &[], c)).collect();
    let t = aggregate(&frames, Smoothing { open_frames: 3, close_frames: 2 });
    let got: Vec<_> = t.captions.iter().map(|c| (c.text.as_str(), c.span.start_frame, c.span.end_frame, c.span.frames)).collect();
    assert_eq!(got, vec![("a", 0, 6, 6), ("c", 7, 11, 5)]);
}

#[test]
fn a_session_without_client_times_uses_server_receive_times_throughout() {
    let mut frames = sequence("GGGG");
    frames[2].frame.time_ms = None;
    let t = aggregate(&frames, S35);
    assert_eq!(t.clock, surgscene::session::report::Clock::Server);
    // received_ms are 1 ms apart in `frame`.
    assert!((t.interactions[0].span.end_s - 0.003).abs() < 1e-9);
}

// ---------------------------------------------------------------- the real server, synthetic ground truth

/// Answers each synthetic frame with its ground truth: one edge per visible instrument with
/// the annotated interaction (confidence 0.9) and the generated caption, found by a hash of
/// the decoded pixels (PNG is lossless, so the server decodes exactly the generated image).
/// The bundled tiny model predicts at random, so this is what makes the server → store →
/// aggregate path checkable against ground truth; the model itself is not under test here.
struct OracleModel {
    truth: HashMap<u64, (Vec<Annotation>, String)>,
}

fn pixel_hash(img: &image::RgbImage) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    img.as_raw().hash(&mut h);
    h.finish()
}

impl FrameModel for OracleModel {
    fn info(&self) -> ModelInfo {
        ModelInfo {
            name: "oracle".into(),
            variant: "frame".into(),
            node_classes: labels::NODE_CLASSES.iter().map(|s| s.to_string()).collect(),
            interactions: labels::INTERACTIONS.iter().map(|s| s.to_string()).collect(),
            vocab_size: 41,
            weights_hash: "feedfacefeedface".into(),
            caption_regions: 6,
            precision: None,
            device: None,
        }
    }
    fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>> {
        frames
            .iter()
            .map(|f| {
                let (objects, caption) = self.truth.get(&pixel_hash(&f.image)).expect("a frame of the generated sequence");
                let nodes = f.boxes.iter().enumerate().map(|(index, b)| Node { index, label: b.label.clone(), bbox: b.bbox }).collect();
                let edges = objects
                    .iter()
                    .enumerate()
                    .filter(|(_, o)| !o.is_tissue())
                    .map(|(i, o)| {
                        let mut scores = vec![0.1 / 12.0; labels::INTERACTIONS.len()];
                        scores[o.interaction] = 0.9;
                        Edge { subject: i, object: 0, label: labels::INTERACTIONS[o.interaction].into(), score: 0.9, scores }
                    })
                    .collect();
                Ok(Report { nodes, edges, caption: caption.clone(), ..Report::default() })
            })
            .collect()
    }
}

fn boxes_of(objects: &[Annotation]) -> Value {
    Value::Array(
        objects
            .iter()
            .map(|o| json!({"label": labels::NODE_CLASSES[o.class], "box": o.bbox.iter().map(|&v| v as f64).collect::<Vec<_>>()}))
            .collect(),
    )
}

fn png_bytes(img: &image::RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
    out
}

type Key = (String, String, String);

/// Ground-truth interactions of one frame (Idle excluded, as in the report).
fn truth_keys(objects: &[Annotation]) -> BTreeSet<Key> {
    objects
        .iter()
        .filter(|o| !o.is_tissue() && labels::INTERACTIONS[o.interaction] != "Idle")
        .map(|o| (labels::NODE_CLASSES[o.class].to_string(), "kidney".to_string(), labels::INTERACTIONS[o.interaction].to_string()))
        .collect()
}

/// Maximal runs of consecutive frames with `key`.
fn runs(truth: &[BTreeSet<Key>], key: &Key) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for (t, keys) in truth.iter().enumerate() {
        if keys.contains(key) {
            match out.last_mut() {
                Some((_, end)) if *end + 1 == t => *end = t,
                _ => out.push((t, t)),
            }
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_streamed_session_reports_the_ground_truth_intervals_within_the_smoothing_window() {
    let cfg = SynthConfig { width: 128, height: 104, ..SynthConfig::new(Domain::Source, 6) };
    let frames: Vec<_> = render_sequence(&cfg, 1, 240).collect();
    let truth: Vec<BTreeSet<Key>> = frames.iter().map(|f| truth_keys(&f.objects)).collect();
    let keys: BTreeSet<Key> = truth.iter().flatten().cloned().collect();
    assert!(keys.len() >= 2, "the sequence should show at least two interactions, got {keys:?}");
    let oracle = OracleModel { truth: frames.iter().map(|f| (pixel_hash(&f.image), (f.objects.clone(), f.caption.clone()))).collect() };

    let dir = tempfile::tempdir().unwrap();
    let srv = start_server(Arc::new(oracle), ServerConfig { data_dir: Some(dir.path().to_path_buf()), ..test_config() }).await;
    let (mut ws, ready) = stream_connect(&srv, json!({"type": "hello", "session": "synth-1"})).await;
    assert_eq!(ready["type"], "ready");
    // One frame at a time, so none is superseded: every frame is evidence.
    for (t, f) in frames.iter().enumerate() {
        let header = json!({"type": "frame", "seq": t, "time_ms": t as f64 * 40.0, "boxes": boxes_of(&f.objects)});
        ws.send(Message::Text(header.to_string().into())).await.unwrap();
        ws.send(Message::Binary(png_bytes(&f.image).into())).await.unwrap();
        let a = next_json(&mut ws).await;
        assert_eq!((a["type"].as_str(), a["seq"].as_u64()), (Some("report"), Some(t as u64)), "{a}");
    }
    let s = Smoothing { open_frames: 3, close_frames: 4 };
    let client = reqwest::Client::new();
    let report: Value = client
        .get(srv.url(&format!("/v1/sessions/synth-1/report?open_frames={}&close_frames={}", s.open_frames, s.close_frames)))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    Schemas::load().check("session_report", &report);
    let r: surgscene::session::SessionReport = serde_json::from_value(report).unwrap();
    assert!(r.live, "the stream is still open");
    assert_eq!((r.timeline.frames.seen, r.timeline.frames.processed), (240, 240));
    assert_eq!(r.timeline.clock, surgscene::session::report::Clock::Client);
    assert_eq!(r.model.as_ref().map(|m| m.name.as_str()), Some("oracle"));

    let mut matched = 0;
    for key in &keys {
        let gt = runs(&truth, key);
        let got: Vec<_> =
            r.timeline.interactions.iter().filter(|i| (&i.instrument, &i.tissue, &i.interaction) == (&key.0, &key.1, &key.2)).collect();
        // Every ground-truth run long enough to open lies inside exactly one reported interval.
        for &(a, b) in gt.iter().filter(|(a, b)| b - a + 1 >= s.open_frames) {
            let inside = got.iter().filter(|i| i.span.start_frame <= a && b <= i.span.end_frame).count();
            assert_eq!(inside, 1, "{key:?}: ground truth {a}..={b} not covered once by {got:#?}");
            matched += 1;
        }
        for i in &got {
            let (a, b) = (i.span.start_frame, i.span.end_frame);
            // Starts and ends on a ground-truth frame with the interaction …
            assert!(truth[a].contains(key) && truth[b].contains(key), "{key:?}: {a}..={b} does not start and end on the truth");
            // … bridges only gaps shorter than close_frames …
            let inside: Vec<_> = gt.iter().filter(|(x, y)| a <= *x && *y <= b).collect();
            for w in inside.windows(2) {
                assert!(w[1].0 - w[0].1 - 1 < s.close_frames, "{key:?}: bridged a gap of {} frames", w[1].0 - w[0].1 - 1);
            }
            // … and counts exactly the frames that showed it, on the client's clock.
            assert_eq!(i.span.frames, (a..=b).filter(|&t| truth[t].contains(key)).count());
            assert!((i.span.start_s - a as f64 * 0.04).abs() < 1e-9 && (i.span.end_s - b as f64 * 0.04).abs() < 1e-9);
            assert_eq!((i.span.start_seq, i.span.end_seq), (Some(a as i64), Some(b as i64)));
            assert!((i.mean_confidence - 0.9).abs() < 1e-6);
        }
    }
    assert!(matched >= 2, "only {matched} ground-truth runs were long enough to check");
    eprintln!("{} ground-truth runs matched by {} reported intervals over {} keys", matched, r.timeline.interactions.len(), keys.len());
    // Without smoothing (1 frame to open, 1 to close) the intervals are exactly the truth's runs.
    let raw: surgscene::session::SessionReport =
        client.get(srv.url("/v1/sessions/synth-1/report?open_frames=1&close_frames=1")).send().await.unwrap().json().await.unwrap();
    let got: BTreeSet<(Key, usize, usize)> = raw
        .timeline
        .interactions
        .iter()
        .map(|i| ((i.instrument.clone(), i.tissue.clone(), i.interaction.clone()), i.span.start_frame, i.span.end_frame))
        .collect();
    let want: BTreeSet<(Key, usize, usize)> =
        keys.iter().flat_map(|k| runs(&truth, k).into_iter().map(move |(a, b)| (k.clone(), a, b))).collect();
    assert_eq!(got, want);
    // Instruments: every visible frame counted.
    for u in &r.timeline.instruments {
        let class = labels::node_class(&u.instrument).unwrap();
        assert_eq!(u.frames, frames.iter().filter(|f| f.objects.iter().any(|o| o.class == class)).count(), "{}", u.instrument);
    }
    // Captions: the generated ones, in order, each range showing its text at both ends.
    assert!(!r.timeline.captions.is_empty());
    for c in &r.timeline.captions {
        assert_eq!(frames[c.span.start_frame].caption, c.text);
        assert_eq!(frames[c.span.end_frame].caption, c.text);
    }
    // The Markdown and HTML renderings carry the same intervals.
    let md = client.get(srv.url("/v1/sessions/synth-1/report?format=md&open_frames=3&close_frames=4")).send().await.unwrap();
    assert_eq!(md.headers()["content-type"], "text/markdown; charset=utf-8");
    let md = md.text().await.unwrap();
    let html = client.get(srv.url("/v1/sessions/synth-1/report?format=html&open_frames=3&close_frames=4")).send().await.unwrap();
    assert_eq!(html.headers()["content-type"], "text/html; charset=utf-8");
    let html = html.text().await.unwrap();
    for i in &r.timeline.interactions {
        let row = format!("| {} | kidney | {} |", i.instrument.replace('_', " "), i.interaction.replace('_', " "));
        assert!(md.contains(&row), "markdown lacks {row:?}");
    }
    check_html(&html, &r);
    drop(ws);
    srv.stop().await.unwrap();
}

/// Self-contained (nothing fetched from anywhere), and one SVG bar per interval and span.
fn check_html(html: &str, r: &surgscene::session::SessionReport) {
    assert!(html.starts_with("<!DOCTYPE html>"));
    for banned in ["<script", "<link", "src=", "@import", "url("] {
        assert!(!html.contains(banned), "the report page must not load anything: found {banned:?}");
    }
    let bars = html.matches("<rect class=\"bar\"").count();
    let spans: usize = r.timeline.instruments.iter().map(|u| u.spans.len()).sum();
    assert_eq!(bars, r.timeline.interactions.len() + spans);
    assert!(html.contains("<svg") && html.contains(&format!("Session report: {}", r.session)));
}

// ---------------------------------------------------------------- dropped frames

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_answer_is_stored_with_its_status_and_reason() {
    let srv = start_server(Arc::new(TestModel::new(Duration::from_millis(40))), test_config()).await;
    let (mut ws, _) = stream_connect(&srv, json!({"type": "hello", "session": "burst"})).await;
    let img = png(64, 48);
    // A burst: newest frame wins, so frames waiting in the queue are superseded.
    for seq in 0..12 {
        send_frame(&mut ws, seq, &boxes(), &img).await;
    }
    // And one bad frame (a box outside the image).
    send_frame(&mut ws, 12, &json!([{"label": "kidney", "box": [0, 0, 640, 47]}]), &img).await;
    let mut answers = BTreeMap::new();
    while answers.len() < 13 {
        let m = next_json(&mut ws).await;
        let status = match m["type"].as_str().unwrap() {
            "report" => ("processed".to_string(), Value::Null),
            "dropped" => ("dropped".to_string(), m["reason"].clone()),
            "error" => ("rejected".to_string(), m["code"].clone()),
            other => panic!("unexpected {other}: {m}"),
        };
        answers.insert(m["seq"].as_i64().unwrap(), status);
    }
    let dropped = answers.values().filter(|(s, _)| s == "dropped").count();
    assert!(dropped > 0, "the burst should supersede frames: {answers:?}");
    let client = reqwest::Client::new();
    let detail: Value = client.get(srv.url("/v1/sessions/burst")).send().await.unwrap().json().await.unwrap();
    Schemas::load().check("session_detail", &detail);
    let stored: BTreeMap<i64, (String, Value)> = detail["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["seq"].as_i64().unwrap(), (f["status"].as_str().unwrap().to_string(), f["reason"].clone())))
        .collect();
    assert_eq!(stored, answers, "the store must say exactly what the client was answered");
    assert_eq!(detail["frames_dropped"].as_u64(), Some(dropped as u64));
    assert_eq!(detail["frames_rejected"].as_u64(), Some(1));
    assert_eq!(detail["live"], true);
    let report: Value = client.get(srv.url("/v1/sessions/burst/report")).send().await.unwrap().json().await.unwrap();
    assert_eq!(report["frames"]["dropped_by_reason"]["superseded"].as_u64(), Some(dropped as u64));
    assert_eq!(report["frames"]["rejected_by_reason"]["invalid_boxes"].as_u64(), Some(1));
    // Frames without a session are not stored.
    let (mut anon, _) = stream_connect(&srv, json!({"type": "hello"})).await;
    send_frame(&mut anon, 0, &boxes(), &img).await;
    assert_eq!(next_json(&mut anon).await["type"], "report");
    let list: Value = client.get(srv.url("/v1/sessions")).send().await.unwrap().json().await.unwrap();
    Schemas::load().check("session_list", &list);
    let ids: Vec<_> = list["sessions"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap().to_string()).collect();
    assert_eq!(ids, vec!["burst"]);
}

// ---------------------------------------------------------------- SIGKILL

/// The real binary on the tiny model, its address read from its first line of output.
struct Child {
    proc: std::process::Child,
    addr: String,
    /// Kept open: a closed pipe would make the server's next line of output fail.
    _stdout: std::io::BufReader<std::process::ChildStdout>,
}

fn start_binary(data_dir: &Path) -> Child {
    let weights = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_frame/native");
    let mut proc = std::process::Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["serve", "--weights", weights, "--addr", "127.0.0.1:0", "--data-dir"])
        .arg(data_dir)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("surgscene starts");
    let mut line = String::new();
    let mut stdout = std::io::BufReader::new(proc.stdout.take().unwrap());
    stdout.read_line(&mut line).unwrap();
    let addr =
        line.trim().strip_prefix("surgscene serving on http://").unwrap_or_else(|| panic!("unexpected first line {line:?}")).to_string();
    Child { proc, addr, _stdout: stdout }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_mid_session_loses_no_answered_frame() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = start_binary(dir.path());
    let (ws, _) = tokio_tungstenite::connect_async(format!("ws://{}/v1/stream", child.addr)).await.unwrap();
    let (mut tx, mut rx) = ws.split();
    tx.send(Message::Text(json!({"type": "hello", "session": "crash"}).to_string().into())).await.unwrap();
    let img = png(64, 48);
    let b = boxes();
    // Send frames without waiting, so some are in flight (queued, running, being stored) at the kill.
    let sender = tokio::spawn(async move {
        for seq in 0..100_000i64 {
            let header = json!({"type": "frame", "seq": seq, "time_ms": seq * 40, "boxes": b});
            if tx.send(Message::Text(header.to_string().into())).await.is_err()
                || tx.send(Message::Binary(img.clone().into())).await.is_err()
            {
                return;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    });
    let mut answered: BTreeMap<i64, String> = BTreeMap::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let msg = tokio::time::timeout(Duration::from_secs(20), rx.next()).await.expect("an answer in time");
        let t = match msg {
            Some(Ok(Message::Text(t))) => t,
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            other => panic!("stream ended before the kill: {other:?}"),
        };
        let m: Value = serde_json::from_str(t.as_str()).unwrap();
        if let Some(seq) = m["seq"].as_i64() {
            answered.insert(seq, m["type"].as_str().unwrap().to_string());
        }
        if answered.len() >= 40 {
            break;
        }
        assert!(Instant::now() < deadline);
    }
    child.proc.kill().unwrap(); // SIGKILL on Unix: no shutdown code runs.
    child.proc.wait().unwrap();
    // Answers already on the wire still count as answered.
    while let Ok(Some(Ok(msg))) = tokio::time::timeout(Duration::from_secs(2), rx.next()).await {
        let Message::Text(t) = msg else { continue };
        let m: Value = serde_json::from_str(t.as_str()).unwrap();
        if let Some(seq) = m["seq"].as_i64() {
            answered.insert(seq, m["type"].as_str().unwrap().to_string());
        }
    }
    sender.abort();

    let mut again = start_binary(dir.path());
    let detail: Value = reqwest::get(format!("http://{}/v1/sessions/crash?limit=10000", again.addr)).await.unwrap().json().await.unwrap();
    again.proc.kill().unwrap();
    again.proc.wait().unwrap();
    let stored: BTreeMap<i64, String> = detail["frames"]
        .as_array()
        .unwrap_or_else(|| panic!("no frames in {detail}"))
        .iter()
        .map(|f| (f["seq"].as_i64().unwrap(), f["status"].as_str().unwrap().to_string()))
        .collect();
    let expect = |ty: &str| match ty {
        "report" => "processed",
        "dropped" => "dropped",
        _ => "rejected",
    };
    for (seq, ty) in &answered {
        assert_eq!(stored.get(seq).map(String::as_str), Some(expect(ty)), "answered frame {seq} ({ty}) lost or changed");
    }
    assert_eq!(detail["live"], false, "nothing is live after a restart");
    let counts = |m: &BTreeMap<i64, String>, s: &str| m.values().filter(|v| v.as_str() == s).count();
    eprintln!(
        "{} answered before SIGKILL ({} reports, {} dropped), {} stored",
        answered.len(),
        counts(&answered, "report"),
        counts(&answered, "dropped"),
        stored.len()
    );
}

// ---------------------------------------------------------------- migrations

#[test]
fn an_old_database_is_migrated_and_reopening_is_idempotent() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(DB_FILE);
    {
        // A version-1 database with two frames, as an older surgscene wrote it.
        let mut conn = rusqlite::Connection::open(&path).unwrap();
        migrations::migrate_to(&mut conn, "old", 1).unwrap();
        assert_eq!(migrations::version(&conn, "old").unwrap(), 1);
        conn.execute_batch(
            "INSERT INTO sessions (id, created_ms, last_frame_ms) VALUES ('or-1', 1000, 2000);
             INSERT INTO frames (session_id, seq, received_ms, status, caption) VALUES ('or-1', 0, 1000, 'processed', 'a');
             INSERT INTO frames (session_id, seq, received_ms, status, reason) VALUES ('or-1', 1, 2000, 'dropped', 'superseded');",
        )
        .unwrap();
    }
    let store = Store::open_file(&path).unwrap();
    let s = store.session("or-1").unwrap().unwrap();
    assert_eq!((s.frames_processed, s.frames_dropped, s.frames_rejected), (1, 1, 0), "counters backfilled by migration 2");
    store
        .insert(&[NewFrame { session: "or-1".into(), frame: FrameRecord::rejected(Some(2), "invalid_image", 3000, None), model: None }])
        .unwrap();
    drop(store);
    let store = Store::open_file(&path).unwrap();
    let s = store.session("or-1").unwrap().unwrap();
    assert_eq!((s.frames_processed, s.frames_dropped, s.frames_rejected, s.last_frame_ms), (1, 1, 1, 3000));
    assert_eq!(store.all_frames("or-1").unwrap().len(), 3);
    drop(store);
    let conn = rusqlite::Connection::open(&path).unwrap();
    assert_eq!(migrations::version(&conn, "x").unwrap(), migrations::latest());
    // A database from a newer surgscene is refused, naming the file and both versions.
    conn.pragma_update(None, "user_version", 99).unwrap();
    drop(conn);
    let err = Store::open_file(&path).err().expect("too new").to_string();
    assert!(err.contains(&path.display().to_string()) && err.contains("99") && err.contains(&migrations::latest().to_string()), "{err}");
}

// ---------------------------------------------------------------- delete and retention

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn delete_removes_every_row_and_then_the_session_is_not_found() {
    let dir = tempfile::tempdir().unwrap();
    let srv =
        start_server(Arc::new(TestModel::instant()), ServerConfig { data_dir: Some(dir.path().to_path_buf()), ..test_config() }).await;
    let client = reqwest::Client::new();
    let body = |seq: i64| {
        use base64::Engine as _;
        json!({"image": base64::engine::general_purpose::STANDARD.encode(png(64, 48)), "boxes": boxes(), "session": "patient-zq7", "seq": seq, "time_ms": seq * 40})
    };
    for seq in 0..5 {
        assert_eq!(client.post(srv.url("/v1/frames")).json(&body(seq)).send().await.unwrap().status(), 200);
    }
    let schemas = Schemas::load();
    let detail: Value = client.get(srv.url("/v1/sessions/patient-zq7?limit=2")).send().await.unwrap().json().await.unwrap();
    schemas.check("session_detail", &detail);
    assert_eq!((detail["frames"].as_array().unwrap().len(), detail["next_offset"].as_u64()), (2, Some(2)));
    let db = std::fs::read(dir.path().join(DB_FILE)).unwrap();
    let wal = std::fs::read(dir.path().join(format!("{DB_FILE}-wal"))).unwrap_or_default();
    assert!(contains(&db, b"patient-zq7") || contains(&wal, b"patient-zq7"), "the session should be on disk before the delete");

    let r = client.delete(srv.url("/v1/sessions/patient-zq7")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let deleted: Value = r.json().await.unwrap();
    schemas.check("session_deleted", &deleted);
    assert_eq!(deleted["deleted_frames"], 5);
    for path in ["/v1/sessions/patient-zq7", "/v1/sessions/patient-zq7/report", "/v1/sessions/patient-zq7/report?format=html"] {
        let r = client.get(srv.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 404, "{path}");
        let e: Value = r.json().await.unwrap();
        schemas.check("error", &e);
        assert_eq!(e["error"]["code"], "session_not_found");
    }
    assert_eq!(client.delete(srv.url("/v1/sessions/patient-zq7")).send().await.unwrap().status(), 404);
    // No trace left in the files (secure_delete zeroes the rows; the WAL was checkpointed).
    for name in [DB_FILE.to_string(), format!("{DB_FILE}-wal")] {
        let bytes = std::fs::read(dir.path().join(&name)).unwrap_or_default();
        assert!(!contains(&bytes, b"patient-zq7"), "{name} still holds the deleted session id");
    }
    srv.stop().await.unwrap();
}

fn contains(hay: &[u8], needle: &[u8]) -> bool {
    hay.windows(needle.len()).any(|w| w == needle)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_deletes_old_sessions_at_start_up() {
    let dir = tempfile::tempdir().unwrap();
    let now = surgscene::session::time::unix_ms_now();
    {
        let store = Store::open_dir(dir.path()).unwrap();
        let day = 86_400_000;
        for (id, age_days) in [("old", 40), ("recent", 2)] {
            let f = FrameRecord::dropped(Some(0), "overloaded", now - age_days * day, None);
            store.insert(&[NewFrame { session: id.into(), frame: f, model: None }]).unwrap();
        }
    }
    let srv = start_server(
        Arc::new(TestModel::instant()),
        ServerConfig { data_dir: Some(dir.path().to_path_buf()), retain_days: Some(30), ..test_config() },
    )
    .await;
    let list: Value = reqwest::get(srv.url("/v1/sessions")).await.unwrap().json().await.unwrap();
    let ids: Vec<_> = list["sessions"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
    assert_eq!(ids, vec!["recent"]);
    assert_eq!(list["sessions"][0]["live"], false);
    srv.stop().await.unwrap();
}

// ---------------------------------------------------------------- offline report

#[test]
fn the_report_command_reads_the_data_dir_offline_and_names_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    {
        let store = Store::open_dir(dir.path()).unwrap();
        let frames: Vec<NewFrame> =
            sequence("GGGGGG").into_iter().map(|f| NewFrame { session: "or-9".into(), frame: f.frame, model: None }).collect();
        store.insert(&frames).unwrap();
    }
    let run = |args: &[&str]| std::process::Command::new(env!("CARGO_BIN_EXE_surgscene")).arg("report").args(args).output().unwrap();
    let d = dir.path().to_str().unwrap();
    let md = run(&["or-9", "--data-dir", d]);
    assert!(md.status.success(), "{}", String::from_utf8_lossy(&md.stderr));
    let md = String::from_utf8(md.stdout).unwrap();
    assert!(md.contains("# Session report: or-9") && md.contains("| bipolar forceps | kidney | Grasping |"), "{md}");
    let json = run(&["or-9", "--data-dir", d, "--format", "json"]);
    let v: Value = serde_json::from_slice(&json.stdout).unwrap();
    Schemas::load().check("session_report", &v);
    assert_eq!(v["interactions"][0]["frames"], 6);
    let html = run(&["or-9", "--data-dir", d, "--format", "html", "--open-frames", "7"]);
    let html = String::from_utf8(html.stdout).unwrap();
    assert!(html.contains("No interaction lasted long enough"), "open_frames=7 > 6 frames");

    let err = |args: &[&str]| {
        let out = run(args);
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let e = err(&["nope", "--data-dir", d]);
    assert!(e.contains("\"nope\"") && e.contains(DB_FILE), "{e}");
    let e = err(&["or-9", "--data-dir", "/nonexistent/surgscene-data"]);
    assert!(e.contains("/nonexistent/surgscene-data") && e.contains("does not exist"), "{e}");
    let empty = tempfile::tempdir().unwrap();
    let e = err(&["or-9", "--data-dir", empty.path().to_str().unwrap()]);
    assert!(e.contains(&empty.path().join(DB_FILE).display().to_string()), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_routes_need_the_key_and_accept_it_as_a_token() {
    let cfg = ServerConfig { api_keys: vec!["k3y".into()], ..test_config() };
    let srv = start_server(Arc::new(TestModel::instant()), cfg).await;
    let client = reqwest::Client::new();
    assert_eq!(client.get(srv.url("/v1/sessions")).send().await.unwrap().status(), 401);
    assert_eq!(client.get(srv.url("/v1/sessions?token=wrong")).send().await.unwrap().status(), 401);
    assert_eq!(client.get(srv.url("/v1/sessions?token=k3y")).send().await.unwrap().status(), 200);
    assert_eq!(client.get(srv.url("/v1/sessions")).bearer_auth("k3y").send().await.unwrap().status(), 200);
    let r = client.get(srv.url("/v1/sessions/x/report?format=pdf&token=k3y")).send().await.unwrap();
    assert_eq!(r.status(), 400);
    let e: Value = r.json().await.unwrap();
    assert_eq!((e["error"]["code"].as_str(), e["error"]["field"].as_str()), (Some("invalid_query"), Some("format")));
    let r = client.get(srv.url("/v1/sessions/x/report?open_frames=0&token=k3y")).send().await.unwrap();
    assert_eq!(r.status(), 400);
}

/// What each answer waits for: one frame committed through the writer thread to a WAL file.
/// Printed as a figure; the bound only catches a pathological store (an fsync per commit on a
/// slow disk, a lock held across batches).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_single_frame_commit_is_cheap() {
    let dir = tempfile::tempdir().unwrap();
    let log = surgscene::session::SessionLog::open(Some(dir.path())).unwrap();
    let f = sequence("G").remove(0).frame;
    let n = 300;
    let t = Instant::now();
    for seq in 0..n {
        log.record("bench", FrameRecord { seq: Some(seq), ..f.clone() }, None).await.unwrap();
    }
    let per = t.elapsed() / n as u32;
    eprintln!("one frame stored and acknowledged: {per:?} (mean of {n}, sequential)");
    assert_eq!(log.store().session("bench").unwrap().unwrap().frames_processed, n as u64);
    assert!(per < Duration::from_millis(20), "{per:?} per commit");
}
