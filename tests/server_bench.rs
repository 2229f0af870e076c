//! Server overhead with an instant model: client-side round trip per frame over loopback,
//! sequential (one frame in flight), for HTTP multipart and the WebSocket stream.
//! Not part of the suite: `cargo test --release --test server_bench -- --ignored --nocapture`.

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use serde_json::json;

fn percentiles(mut v: Vec<Duration>) -> String {
    v.sort();
    let p = |q: f64| v[((v.len() as f64 * q) as usize).min(v.len() - 1)].as_secs_f64() * 1e3;
    format!("p50 {:.3} ms  p90 {:.3} ms  p99 {:.3} ms  (n = {})", p(0.5), p(0.9), p(0.99), v.len())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
#[ignore = "measurement, run by hand"]
async fn overhead_per_frame_with_an_instant_model() {
    const N: usize = 1000;
    let srv = start_server(Arc::new(TestModel::instant()), test_config()).await;
    let client = reqwest::Client::new();
    for (name, image, b) in [
        ("64x48 PNG", png(64, 48), boxes()),
        (
            "640x512 JPEG",
            jpeg(640, 512),
            json!([{"label": "kidney", "box": [0, 0, 639, 511]}, {"label": "suction", "box": [10, 10, 200, 200]}]),
        ),
    ] {
        let mut http = Vec::with_capacity(N);
        let mut server_total = Vec::with_capacity(N);
        for i in 0..N + 50 {
            let form = reqwest::multipart::Form::new()
                .part("image", reqwest::multipart::Part::bytes(image.clone()).file_name("f"))
                .text("boxes", b.to_string());
            let t = Instant::now();
            let r: serde_json::Value = client.post(srv.url("/v1/frames")).multipart(form).send().await.unwrap().json().await.unwrap();
            if i >= 50 {
                http.push(t.elapsed());
                server_total.push(Duration::from_secs_f64(r["timings_ms"]["total"].as_f64().unwrap() / 1e3));
            }
        }
        let (mut ws, _) = stream_connect(&srv, json!({"type": "hello"})).await;
        let mut stream = Vec::with_capacity(N);
        for seq in 0..(N + 50) as i64 {
            let t = Instant::now();
            send_frame(&mut ws, seq, &b, &image).await;
            let r = next_json(&mut ws).await;
            assert_eq!(r["type"], "report");
            if seq >= 50 {
                stream.push(t.elapsed());
            }
        }
        println!("{name}: HTTP round trip      {}", percentiles(http));
        println!("{name}: server `total`       {}", percentiles(server_total));
        println!("{name}: WebSocket round trip {}", percentiles(stream));
    }
}
