//! The candle model against the PyTorch reference (`tests/reference/`, fixtures made by
//! `make_fixtures.py`): bit-exact OpenCV resize, extractor features, graph logits, spatial
//! features, beam-search tokens and captions, and the import of the authors' checkpoint
//! formats (legacy and zip `torch.save`, pickled vocabulary). Tolerance for f32 values:
//! 1e-4 relative to the largest magnitude of the reference tensor.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use surgscene::model::config::SpatialMode;
use surgscene::model::extractor::resize::resize_linear_u8;
use surgscene::model::graph::spatial::all_pairs;
use surgscene::model::mtl::MtlModel;
use surgscene::model::validate::ValidBox;
use surgscene::protocol::BoxInput;

/// The committed tiny fixtures, or (local check at the paper's sizes) the folder named by
/// `SURGSCENE_FIXTURES` as written by `make_fixtures.py --real`.
fn fixtures() -> PathBuf {
    match std::env::var_os("SURGSCENE_FIXTURES") {
        Some(p) => PathBuf::from(p),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures"),
    }
}

/// `tiny` / `tiny_frame`, or `real` / `real_frame` for the paper-size fixtures.
fn set(name: &str) -> String {
    if std::env::var_os("SURGSCENE_FIXTURES").is_some() {
        name.replace("tiny", "real")
    } else {
        name.to_string()
    }
}

fn golden(dir: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(dir).join("golden.safetensors"), &Device::Cpu).unwrap()
}

fn rel_err(got: &Tensor, want: &Tensor) -> f32 {
    assert_eq!(got.dims(), want.dims(), "shape");
    let g = got.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let w = want.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = w.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
    g.iter().zip(&w).map(|(a, b)| (a - b).abs() / scale).fold(0f32, f32::max)
}

fn assert_close(name: &str, got: &Tensor, want: &Tensor) {
    let e = rel_err(got, want);
    assert!(e <= 1e-4, "{name}: max relative error {e}");
}

fn to_image(t: &Tensor) -> image::RgbImage {
    let (h, w, _) = t.dims3().unwrap();
    image::RgbImage::from_raw(w as u32, h as u32, t.flatten_all().unwrap().to_vec1::<u8>().unwrap()).unwrap()
}

fn boxes_of(g: &HashMap<String, Tensor>, key: &str, labels_key: &str) -> Vec<ValidBox> {
    let b = g[key].to_vec2::<i64>().unwrap();
    let l = g[labels_key].to_vec1::<i64>().unwrap();
    b.iter().zip(l).map(|(b, l)| ValidBox { class: l as usize, bbox: [b[0], b[1], b[2], b[3]] }).collect()
}

fn tokens(t: &Tensor) -> Vec<u32> {
    t.to_vec1::<i64>().unwrap().into_iter().map(|v| v as u32).collect()
}

#[test]
fn opencv_inter_linear_resize_is_bit_exact() {
    let g = golden_file("resize/cases.safetensors");
    let mut n = 0;
    for k in 0.. {
        let Some(src) = g.get(&format!("src_{k}")) else { break };
        let dst = &g[&format!("dst_{k}")];
        let (h, w, _) = src.dims3().unwrap();
        let got = resize_linear_u8(&src.flatten_all().unwrap().to_vec1::<u8>().unwrap(), w, h, 224, 224);
        let want = dst.flatten_all().unwrap().to_vec1::<u8>().unwrap();
        let diff = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "case {k} ({h}x{w}): {diff} bytes differ");
        n += 1;
    }
    assert!(n >= 10, "only {n} resize cases found");
}

fn golden_file(rel: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(rel), &Device::Cpu).unwrap()
}

#[test]
fn crop_variant_matches_reference() {
    let g = golden(&set("tiny"));
    let model = MtlModel::load(&fixtures().join(set("tiny")).join("native"), &Device::Cpu).unwrap();
    for x in ["a", "b"] {
        let img = to_image(&g[&format!("{x}_frame")]);
        let boxes = boxes_of(&g, &format!("{x}_boxes"), &format!("{x}_labels"));
        let bx: Vec<[i64; 4]> = boxes.iter().map(|b| b.bbox).collect();
        let input = model.extractor.preprocess(&img, &bx, &Device::Cpu).unwrap();
        // Crops: OpenCV bytes exactly.
        let crops = (input.permute((0, 2, 3, 1)).unwrap() * 255.0).unwrap().round().unwrap().to_dtype(DType::U8).unwrap();
        let want = &g[&format!("{x}_crops")];
        assert_eq!(crops.flatten_all().unwrap().to_vec1::<u8>().unwrap(), want.flatten_all().unwrap().to_vec1::<u8>().unwrap(), "{x}: crops");
        // Features with folded BN (eval) and with batch statistics (train, no dropout in the extractor).
        let f = model.extractor.features(&input, &bx, img.dimensions(), false).unwrap();
        assert_close(&format!("{x}_features"), &f, &g[&format!("{x}_features")]);
        let ft = model.extractor.features(&input, &bx, img.dimensions(), true).unwrap();
        assert_close(&format!("{x}_features_trainbn"), &ft, &g[&format!("{x}_features_trainbn")]);
        // Spatial features, both modes.
        let (w, h) = img.dimensions();
        let s = all_pairs(&bx, w, h, SpatialMode::Reference);
        let n = bx.len();
        assert_close("spatial", &Tensor::from_vec(s, (n * (n - 1), 16), &Device::Cpu).unwrap(), &g[&format!("{x}_spatial")]);
        let s = all_pairs(&bx, w, h, SpatialMode::Fixed);
        assert_close("spatial_fixed", &Tensor::from_vec(s, (n * (n - 1), 16), &Device::Cpu).unwrap(), &g[&format!("{x}_spatial_fixed")]);
        // The whole forward: graph logits, beam tokens, caption.
        let out = model.forward(&img, &boxes).unwrap();
        assert_close(&format!("{x}_graph_logits"), &out.edge_logits, &g[&format!("{x}_graph_logits")]);
        assert_eq!(out.tokens, tokens(&g[&format!("{x}_beam_tokens")]), "{x}: beam tokens");
        let gj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixtures().join(set("tiny")).join("golden.json")).unwrap()).unwrap();
        assert_eq!(out.caption, gj["frames"][x]["caption"].as_str().unwrap(), "{x}: caption");
        assert_eq!(out.caption_truncated, n > 6);
    }
}

#[test]
fn report_scores_match_reference_softmax() {
    let g = golden(&set("tiny"));
    let gj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixtures().join(set("tiny")).join("golden.json")).unwrap()).unwrap();
    let model = MtlModel::load(&fixtures().join(set("tiny")).join("native"), &Device::Cpu).unwrap();
    let img = to_image(&g["b_frame"]);
    let boxes: Vec<BoxInput> = gj["frames"]["b"]["boxes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| BoxInput {
            label: b["name"].as_str().unwrap().into(),
            bbox: serde_json::from_value::<[f64; 4]>(b["box"].clone()).unwrap(),
        })
        .collect();
    let r = model.infer(&img, &boxes).unwrap();
    let scores: Vec<f32> = r.edges.iter().flat_map(|e| e.scores.clone()).collect();
    let got = Tensor::from_vec(scores, (r.edges.len(), 13), &Device::Cpu).unwrap();
    assert_close("mtl_edge_scores", &got, &g["b_mtl_edge_scores"]);
    assert!(r.notes.iter().any(|n| n.contains("first 6")), "7 boxes: the report says the caption used 6");
}

#[test]
fn frame_variant_matches_reference() {
    let g = golden(&set("tiny_frame"));
    let model = MtlModel::load(&fixtures().join(set("tiny_frame")).join("native"), &Device::Cpu).unwrap();
    let img = to_image(&g["frame"]);
    let boxes = boxes_of(&g, "boxes", "labels");
    let bx: Vec<[i64; 4]> = boxes.iter().map(|b| b.bbox).collect();
    let input = model.extractor.preprocess(&img, &bx, &Device::Cpu).unwrap();
    assert_close("frame_input", &input, &g["frame_input"]);
    let (_, _, ih, iw) = g["frame_input"].dims4().unwrap();
    let rois = surgscene::model::extractor::frame_rois(&bx, img.dimensions(), [iw, ih]);
    assert_close("roi_boxes", &Tensor::from_vec(rois.concat(), (bx.len(), 4), &Device::Cpu).unwrap(), &g["roi_boxes"]);
    // RoIAlign on the reference trunk output, forward and backward.
    let trunk = g["trunk_out"].squeeze(0).unwrap();
    let feats = surgscene::model::extractor::roi_align::roi_features(&trunk, &rois, 1.0 / 32.0, 4, 2).unwrap();
    assert_close("roi_features", &feats, &g["roi_features"]);
    let var = candle_core::Var::from_tensor(&trunk).unwrap();
    let out = surgscene::model::extractor::roi_align::roi_align(var.as_tensor(), &rois, 1.0 / 32.0, 4, 2).unwrap();
    // ours: [N, bins, C]; reference weights: [N, C, 4, 4]
    let c = trunk.dim(0).unwrap();
    let w = g["roi_grad_weights"].reshape((bx.len(), c, 16)).unwrap().transpose(1, 2).unwrap();
    let grads = out.mul(&w).unwrap().sum_all().unwrap().backward().unwrap();
    assert_close("roi_grad", &grads.get(var.as_tensor()).unwrap().unsqueeze(0).unwrap(), &g["roi_grad"]);
    // The whole forward.
    let f = model.extractor.features(&input, &bx, img.dimensions(), false).unwrap();
    assert_close("frame features", &f, &g["caption_input"].squeeze(0).unwrap().narrow(0, 0, bx.len()).unwrap());
    let out = model.forward(&img, &boxes).unwrap();
    assert_close("graph_logits", &out.edge_logits, &g["graph_logits"]);
    assert_eq!(out.tokens, tokens(&g["beam_tokens"]));
}

/// `surgscene convert` on the authors' formats gives exactly the reference's native tensors.
#[test]
fn convert_imports_the_authors_checkpoints() {
    let t = fixtures().join(set("tiny"));
    let bin = env!("CARGO_BIN_EXE_surgscene");
    let want = candle_core::safetensors::load(t.join("native/model.safetensors"), &Device::Cpu).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let cases: Vec<(&str, Vec<String>)> = vec![
        (
            "separate files, legacy extractor, pickled vocab",
            vec![
                "--feature-extractor".into(), t.join("extractor.pkl").display().to_string(),
                "--caption".into(), t.join("caption.pth").display().to_string(),
                "--graph".into(), t.join("graph.pth").display().to_string(),
                "--vocab".into(), t.join("vocab.pkl").display().to_string(),
            ],
        ),
        (
            "separate files, zip extractor, text vocab",
            vec![
                "--feature-extractor".into(), t.join("extractor_zip.pkl").display().to_string(),
                "--caption".into(), t.join("caption.pth").display().to_string(),
                "--graph".into(), t.join("graph.pth").display().to_string(),
                "--vocab".into(), t.join("vocab.txt").display().to_string(),
            ],
        ),
        ("one MTL checkpoint", vec!["--mtl".into(), t.join("mtl.pth").display().to_string(), "--vocab".into(), t.join("vocab.txt").display().to_string()]),
    ];
    for (i, (what, args)) in cases.into_iter().enumerate() {
        let out = tmp.path().join(format!("out{i}"));
        let st = std::process::Command::new(bin)
            .arg("convert")
            .args(&args)
            .args(["--word2vec", &t.join("word2vec.json").display().to_string(), "--out", &out.display().to_string()])
            .output()
            .unwrap();
        assert!(st.status.success(), "{what}: {}", String::from_utf8_lossy(&st.stderr));
        let got = candle_core::safetensors::load(out.join("model.safetensors"), &Device::Cpu).unwrap();
        let mut keys: Vec<_> = want.keys().collect();
        keys.sort();
        let mut got_keys: Vec<_> = got.keys().collect();
        got_keys.sort();
        assert_eq!(got_keys, keys, "{what}: tensor names");
        for k in keys {
            assert_eq!(rel_err(&got[k], &want[k]), 0.0, "{what}: {k}");
        }
        // The converted folder runs.
        MtlModel::load(&out, &Device::Cpu).unwrap();
    }
}

#[test]
fn convert_names_the_bad_file_and_key() {
    let t = fixtures().join(set("tiny"));
    let bin = env!("CARGO_BIN_EXE_surgscene");
    let tmp = tempfile::tempdir().unwrap();
    // A caption checkpoint given where the graph belongs: the missing key is named.
    let st = std::process::Command::new(bin)
        .args(["convert", "--feature-extractor"])
        .arg(t.join("extractor.pkl"))
        .arg("--caption")
        .arg(t.join("caption.pth"))
        .arg("--graph")
        .arg(t.join("caption.pth"))
        .arg("--vocab")
        .arg(t.join("vocab.txt"))
        .arg("--word2vec")
        .arg(t.join("word2vec.json"))
        .arg("--out")
        .arg(tmp.path().join("x"))
        .output()
        .unwrap();
    assert!(!st.status.success());
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(err.contains("scene_graph"), "{err}");
    // A vocabulary that does not fit the checkpoint: both sizes are named.
    let v = tmp.path().join("v.txt");
    std::fs::write(&v, "<unk>\n<pad>\n<bos>\n<eos>\nkidney\n").unwrap();
    let st = std::process::Command::new(bin)
        .args(["convert", "--mtl"])
        .arg(t.join("mtl.pth"))
        .arg("--vocab")
        .arg(&v)
        .arg("--word2vec")
        .arg(t.join("word2vec.json"))
        .arg("--out")
        .arg(tmp.path().join("y"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && err.contains("41") && err.contains("5 tokens"), "{err}");
    // Not a checkpoint at all.
    let st = std::process::Command::new(bin)
        .args(["convert", "--mtl"])
        .arg(&v)
        .arg("--vocab")
        .arg(t.join("vocab.txt"))
        .arg("--word2vec")
        .arg(t.join("word2vec.json"))
        .arg("--out")
        .arg(tmp.path().join("z"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && err.contains("v.txt"), "{err}");
}
