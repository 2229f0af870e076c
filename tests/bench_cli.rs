//! `surgscene bench model` on the tiny fixtures: it runs, prints one valid JSON object with
//! every stage and figure, and refuses what it cannot do with a clear message. Figures, not
//! timed tests: nothing here depends on how fast the machine is.

use std::process::Command;

use serde_json::Value;

const STAGES: [&str; 11] =
    ["decode", "crop_resize", "extractor", "extractor_alone", "caption_encoder", "beam_search", "graph", "heads", "serialise", "model_total", "total"];

fn bench(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["bench", "model", "--iters", "1", "--warmup", "0", "--frame", "320x256", "--threads", "1", "--peak-ms", "5", "--matmul-size", "64"])
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the binary runs")
}

fn json_of(out: &std::process::Output) -> Value {
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    assert_eq!(text.trim().lines().count(), 1, "one JSON object on one line: {text}");
    serde_json::from_str(text.trim()).expect("valid JSON")
}

fn check_stages(v: &Value, iters: u64) {
    for s in STAGES {
        let st = &v["stages"][s];
        assert_eq!(st["n"].as_u64(), Some(iters), "stage {s}: {st}");
        let f = |k: &str| st[k].as_f64().unwrap_or_else(|| panic!("stage {s} has no {k}: {st}"));
        assert!(f("min") >= 0.0 && f("min") <= f("p50") && f("p50") <= f("p95") && f("p95") <= f("p99") && f("p99") <= f("max"), "{s}: {st}");
    }
    // The model's stages fit inside its total (the graph runs beside the beam search, so the
    // longer of the two counts), and its total inside the iteration's.
    let p50 = |s: &str| v["stages"][s]["p50"].as_f64().unwrap();
    if iters == 1 {
        let heads = p50("caption_encoder") + p50("beam_search").max(p50("graph"));
        let parts = p50("crop_resize") + p50("extractor") + heads;
        assert!(parts <= p50("model_total") + 1e-6, "{parts} > model_total {}", p50("model_total"));
        assert!(p50("model_total") + p50("decode") + p50("serialise") <= p50("total") + 1e-6);
        assert!((p50("heads") - heads).abs() < 1e-9, "heads {} vs {heads}", p50("heads"));
    }
    assert!(v["frames_per_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn bench_model_on_the_tiny_frame_fixture_prints_every_figure_as_json() {
    let v = json_of(&bench(&["--weights", "tests/fixtures/tiny_frame/native", "--boxes", "3", "--json"]));
    check_stages(&v, 1);
    assert_eq!(v["bench"], "model");
    assert_eq!((v["threads"].as_u64(), v["dtype"].as_str(), v["iters"].as_u64()), (Some(1), Some("f32"), Some(1)));
    // One worker has no core to share: never pinned.
    assert_eq!(v["threads_pinned"], false);
    assert_eq!(v["device"], "cpu");
    assert_eq!(v["model"]["variant"], "frame");
    assert_eq!(v["model"]["boxes"], 3);
    assert_eq!(v["model"]["input"], serde_json::json!([128, 96]));
    // Convolution MACs of the 128×96 trunk at base width 8, by hand: stem 3·8·49·(64·48)
    // = 3,612,672; layer1 at 32×24: 4·8·8·9·768 = 1,769,472; layers 2–4 each 1,572,864
    // (e.g. layer2 at 16×12: 16·8·9·192 + 3·16·16·9·192 + 16·8·192).
    let gmac = v["extractor"]["gmac"].as_f64().unwrap();
    assert!((gmac * 1e9 - 10_100_736.0).abs() < 1.0, "{gmac}");
    assert!(v["extractor"]["gflops"].as_f64().unwrap() > 0.0);
    for p in ["fp32_fma", "fp32_matmul_candle", "amx_bf16"] {
        let peak = &v["peaks"][p];
        assert!(peak["what"].is_string(), "{p}: {peak}");
        assert!(peak["gflops"].as_f64().map(|g| g > 0.0).unwrap_or(false) || peak["note"].is_string(), "{p}: {peak}");
    }
    let share = &v["extractor"]["share_of_fp32_fma_peak"];
    assert_eq!(share.is_number(), v["peaks"]["fp32_fma"]["gflops"].is_number());
    if cfg!(target_os = "linux") {
        assert!(v["memory"]["peak_rss_bytes"].as_u64().unwrap() >= v["memory"]["rss_end_bytes"].as_u64().unwrap());
    }
    assert!(v["model"]["weights_bytes"].as_u64().unwrap() > 100_000);
    assert!(v["encoded_bytes"].as_u64().unwrap() > 0 && v["caption"].is_string());
}

#[test]
fn bench_model_runs_the_crop_fixture_and_saves_the_extractor_io() {
    let dir = tempfile::tempdir().unwrap();
    let io = dir.path().join("io.safetensors");
    let v = json_of(&bench(&[
        "--weights",
        "tests/fixtures/tiny/native",
        "--variant",
        "crop",
        "--boxes",
        "2",
        "--size",
        "64x64",
        "--no-peaks",
        "--encoding",
        "png",
        "--save-io",
        io.to_str().unwrap(),
        "--json",
    ]));
    check_stages(&v, 1);
    assert_eq!(v["model"]["input"], serde_json::json!([64, 64]));
    assert!(v["peaks"].is_null() && v["extractor"]["share_of_fp32_fma_peak"].is_null());
    let t = candle_core::safetensors::load(&io, &candle_core::Device::Cpu).unwrap();
    assert_eq!(t["input"].dims(), &[2, 3, 64, 64]);
    assert_eq!(t["features"].dims(), &[2, 64]);
    assert_eq!(t["boxes"].dims(), &[2, 4]);
    assert_eq!(t["frame"].dims(), &[256, 320, 3]);
}

/// Frames with restart markers (what the server decodes in strips on several threads) are a
/// JPEG of their own in the report.
#[test]
fn bench_model_sends_jpeg_with_restart_markers_when_asked() {
    let v = json_of(&bench(&["--weights", "tests/fixtures/tiny_frame/native", "--encoding", "jpeg-restart", "--no-peaks", "--json"]));
    check_stages(&v, 1);
    assert_eq!(v["encoding"], "jpeg-restart");
    assert!(v["encoded_bytes"].as_u64().unwrap() > 1000);
}

#[test]
fn bench_model_refuses_what_it_cannot_run_with_a_clear_message() {
    // bf16 runs where AMX is; elsewhere it says so instead of timing an f32 run as bf16.
    let out = bench(&["--weights", "tests/fixtures/tiny_frame/native", "--dtype", "bf16", "--no-peaks", "--json"]);
    if surgscene::model::kernels::amx::available().is_ok() {
        assert_eq!(json_of(&out)["dtype"], "bf16");
    } else {
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--dtype bf16") && err.contains("AMX"), "{err}");
    }
    let out = bench(&["--weights", "tests/fixtures/tiny_frame/native", "--dtype", "f16", "--no-peaks", "--json"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--dtype f16"));

    let out = bench(&["--weights", "tests/fixtures/tiny_frame/native", "--variant", "crop", "--no-peaks"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("frame variant"));

    let out = bench(&["--weights", "tests/fixtures/tiny_frame/native", "--size", "64", "--no-peaks"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--size"), "{}", String::from_utf8_lossy(&out.stderr));

    // A device name it does not know, and CUDA in a build without it, are refused up front.
    let out = bench(&["--weights", "tests/fixtures/tiny_frame/native", "--device", "gpu", "--no-peaks"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--device \"gpu\"") && err.contains("cuda:N"), "{err}");
    if !cfg!(feature = "cuda") {
        let out = bench(&["--weights", "tests/fixtures/tiny_frame/native", "--device", "cuda", "--no-peaks"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("--features cuda"), "{err}");
    }
}

#[test]
fn bench_model_runs_a_frame_with_only_the_tissue_box() {
    // One crop, no instrument: the graph has no edges (the paper variant's "1 crop" workload).
    let v = json_of(&bench(&["--weights", "tests/fixtures/tiny/native", "--boxes", "1", "--size", "32x32", "--no-peaks", "--json"]));
    check_stages(&v, 1);
    assert_eq!(v["model"]["boxes"], 1);
}

#[test]
fn bench_model_text_output_names_every_stage() {
    let out = bench(&["--weights", "tests/fixtures/tiny_frame/native", "--no-peaks"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    for s in STAGES {
        assert!(text.lines().any(|l| l.starts_with(s)), "no row for {s}:\n{text}");
    }
    assert!(text.contains("frames/s") && text.contains("GFLOP/s"));
}

/// `bench precision` on the bundled default model: bf16 against f32 on real synthetic scenes.
/// Two frames keep it quick; the figures it prints are checked for consistency, and on a CPU
/// without AMX it must refuse with the reason.
#[test]
fn bench_precision_counts_changed_frames_on_the_default_model() {
    let out = Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["bench", "precision", "--frames", "2", "--frames-per-sequence", "1", "--threads", "1", "--json"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the binary runs");
    if surgscene::model::kernels::amx::available().is_err() {
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains("AMX"));
        return;
    }
    let v = json_of(&out);
    assert_eq!(v["frames"], 2);
    assert_eq!(v["dtype"], "bf16");
    let n = |k: &str| v[k].as_u64().unwrap_or_else(|| panic!("{k}: {v}"));
    assert!(n("edges") >= 1, "the synthetic scenes have instruments: {v}");
    assert!(n("frames_label_changed") <= n("frames_changed") + n("frames_caption_changed"));
    assert!(n("frames_changed") <= 2 && n("frames_changed") <= n("frames_label_changed") + n("frames_caption_changed"));
    let dp = v["max_prob_diff"].as_f64().unwrap();
    // bf16 really ran (the probabilities moved) and stayed close.
    assert!(dp > 0.0 && dp < 0.05, "{v}");
    assert!(v["extractor_ms_f32"].as_f64().unwrap() > 0.0 && v["extractor_ms_reduced"].as_f64().unwrap() > 0.0);
    // The features moved too, relative to their scale, and the candidate ran on the CPU.
    let df = v["max_feature_rel_diff"].as_f64().unwrap();
    assert!(df > 0.0 && df < 0.1, "{v}");
    assert_eq!(v["device"], "cpu");
}

/// `bench precision` compares against f32 on the CPU, so f32 on the CPU is refused (it would
/// compare the model with itself), and so is CUDA where the build has none.
#[test]
fn bench_precision_refuses_comparing_the_reference_with_itself() {
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_surgscene")).args(["bench", "precision", "--frames", "1"]).args(args).current_dir(env!("CARGO_MANIFEST_DIR")).output().expect("the binary runs")
    };
    let out = run(&["--dtype", "f32"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--dtype f32 on the CPU") && err.contains("--device"), "{err}");
    if !cfg!(feature = "cuda") {
        let out = run(&["--dtype", "f32", "--device", "cuda"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("--features cuda"), "{err}");
    }
}
