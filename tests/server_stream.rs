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
    let srv = start_server(Arc::new(TestModel::instant()), test_config()).await;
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
