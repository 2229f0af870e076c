//! SPEC §8 metrics against the original implementations (pycocoevalcap, scikit-learn) and
//! against values derived by hand.
//!
//! Fixtures: `tests/fixtures/metrics/*.json`, written by `tests/reference/metrics_ref.py`.
//! Tolerance: 1e-14 absolute for every reference value (`TOL`). Observed: the corpus scores of
//! the fixtures are bit-identical; a few per-sample values differ by one or two ulps (≤ 2.3e-16),
//! where numpy's `log` / CPython's `pow` and Rust's libm calls round differently.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use surgscene::cli::score::{load_captions, load_edges};
use surgscene::eval::{self, tokenize::tokenize, CaptionScores, InteractionScores};

const TOL: f64 = 1e-14;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/metrics")
        .join(name)
}

fn read_json(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture(name)).unwrap()).unwrap()
}

fn close(what: &str, actual: f64, expected: f64, tol: f64) {
    assert!(
        (actual - expected).abs() <= tol,
        "{what}: got {actual:.17}, expected {expected:.17} (tol {tol:e})"
    );
}

fn check_captions(what: &str, s: &CaptionScores, expected: &Value) {
    for (k, name) in ["bleu1", "bleu2", "bleu3", "bleu4"].iter().enumerate() {
        close(
            &format!("{what} {name}"),
            s.bleu[k],
            expected[name].as_f64().unwrap(),
            TOL,
        );
    }
    close(
        &format!("{what} cider"),
        s.cider,
        expected["cider"].as_f64().unwrap(),
        TOL,
    );
    close(
        &format!("{what} rouge_l"),
        s.rouge_l,
        expected["rouge_l"].as_f64().unwrap(),
        TOL,
    );
}

fn check_interactions(what: &str, s: &InteractionScores, expected: &Value) {
    close(
        &format!("{what} acc"),
        s.acc,
        expected["acc"].as_f64().unwrap(),
        TOL,
    );
    close(
        &format!("{what} map"),
        s.map,
        expected["map"].as_f64().unwrap(),
        TOL,
    );
    close(
        &format!("{what} recall"),
        s.recall,
        expected["recall"].as_f64().unwrap(),
        TOL,
    );
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

fn one_ref_each(refs: &[&str]) -> Vec<Vec<String>> {
    refs.iter().map(|r| vec![r.to_string()]).collect()
}

// ---------------------------------------------------------------- captions vs pycocoevalcap

#[test]
fn tokenizer_matches_stanford_ptb_on_fixture_cases() {
    for case in read_json("tokenize.json").as_array().unwrap() {
        let raw = case["raw"].as_str().unwrap();
        assert_eq!(
            tokenize(raw).join(" "),
            case["tokens"].as_str().unwrap(),
            "tokenising {raw:?}"
        );
    }
}

/// On noisy text the approximation holds except where a comma touches a hyphen or follows a
/// period (PTB then glues tokens such as `tissue.` or `-,3,12`): those lines are skipped,
/// every other line must match exactly, and the skipped share must stay small.
#[test]
fn tokenizer_matches_stanford_ptb_on_noisy_text_outside_documented_gaps() {
    let cases = read_json("tokenize_noisy.json");
    let cases = cases.as_array().unwrap();
    let mut skipped = 0;
    for case in cases {
        let raw = case["raw"].as_str().unwrap();
        if [".,", "-,", ",-"].iter().any(|p| raw.contains(p)) {
            skipped += 1;
            continue;
        }
        assert_eq!(
            tokenize(raw).join(" "),
            case["tokens"].as_str().unwrap(),
            "tokenising {raw:?}"
        );
    }
    assert!(
        skipped * 10 < cases.len(),
        "{skipped} of {} lines skipped",
        cases.len()
    );
}

#[test]
fn fifty_single_reference_captions_match_pycocoevalcap() {
    let (refs, hyps) = load_captions(
        &fixture("captions_refs.json"),
        &fixture("captions_hyps.json"),
    )
    .unwrap();
    assert_eq!(hyps.len(), 50);
    let expected = read_json("captions_expected.json");
    check_captions(
        "single-ref",
        &eval::caption_scores(&refs, &hyps),
        &expected["scores"],
    );

    let toks = |v: &[String]| -> Vec<Vec<String>> { v.iter().map(|s| tokenize(s)).collect() };
    let ref_toks: Vec<_> = refs.iter().map(|r| toks(r)).collect();
    let per = eval::cider::cider_d_per_sample(&ref_toks, &toks(&hyps));
    for (i, (a, e)) in per
        .iter()
        .zip(expected["cider_per_sample"].as_array().unwrap())
        .enumerate()
    {
        close(
            &format!("CIDEr-D of sample {i}"),
            *a,
            e.as_f64().unwrap(),
            TOL,
        );
    }
}

#[test]
fn multi_reference_captions_match_pycocoevalcap() {
    let (refs, hyps) = load_captions(
        &fixture("captions_multi_refs.json"),
        &fixture("captions_multi_hyps.json"),
    )
    .unwrap();
    assert!(refs.iter().all(|r| r.len() >= 2));
    let expected = read_json("captions_multi_expected.json");
    check_captions(
        "multi-ref",
        &eval::caption_scores(&refs, &hyps),
        &expected["scores"],
    );
}

#[test]
fn small_caption_cases_match_pycocoevalcap() {
    for case in read_json("caption_cases.json").as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let refs_obj = case["refs"].as_object().unwrap();
        // serde_json sorts keys; the cases use ids in sorted order so this is the file order.
        let refs: Vec<Vec<String>> = refs_obj
            .values()
            .map(|v| {
                v.as_array()
                    .unwrap()
                    .iter()
                    .map(|s| s.as_str().unwrap().to_string())
                    .collect()
            })
            .collect();
        let hyps: Vec<String> = refs_obj
            .keys()
            .map(|k| case["hyps"][k].as_str().unwrap().to_string())
            .collect();
        check_captions(name, &eval::caption_scores(&refs, &hyps), &case["expected"]);
    }
}

// ---------------------------------------------------------------- captions by hand

/// BLEU-n when every n-gram matches: the smoothed precisions and coco-caption's penalty
/// test `(c + 1e-15)/(r + 1e-9) < 1`, which fires even when c == r.
fn bleu_all_matching(c: f64, r: f64, guesses: &[f64]) -> Vec<f64> {
    let ratio = (c + 1e-15) / (r + 1e-9);
    let bp = if ratio < 1.0 {
        (1.0 - 1.0 / ratio).exp()
    } else {
        1.0
    };
    let mut prod = 1.0;
    guesses
        .iter()
        .enumerate()
        .map(|(k, g)| {
            prod *= (g + 1e-15) / (g + 1e-9);
            prod.powf(1.0 / (k as f64 + 1.0)) * bp
        })
        .collect()
}

#[test]
fn one_sample_has_zero_cider_and_near_one_bleu() {
    let s = eval::caption_scores(
        &one_ref_each(&["bipolar forceps is grasping tissue"]),
        &strings(&["bipolar forceps is grasping tissue"]),
    );
    // df from a single sample: idf = log 1 − log 1 = 0 for every n-gram.
    assert_eq!(s.cider, 0.0);
    assert_eq!(s.rouge_l, 1.0);
    let want = bleu_all_matching(5.0, 5.0, &[5.0, 4.0, 3.0, 2.0]);
    for (k, (&got, &w)) in s.bleu.iter().zip(&want).enumerate() {
        close(&format!("bleu{}", k + 1), got, w, 1e-15);
        assert!(got < 1.0, "the 1e-9 smoothing keeps BLEU below 1");
    }
}

#[test]
fn empty_hypothesis_scores_zero_and_shortens_the_corpus() {
    let refs = one_ref_each(&[
        "bipolar forceps is grasping tissue",
        "stapler is stapling tissue",
    ]);
    let s = eval::caption_scores(&refs, &strings(&["", "stapler is stapling tissue"]));
    // c = 4, r = 5 + 4: all hypothesis n-grams match, so BLEU-n is the brevity penalty.
    let want = bleu_all_matching(4.0, 9.0, &[4.0, 3.0, 2.0, 1.0]);
    for (k, (&got, &w)) in s.bleu.iter().zip(&want).enumerate() {
        close(&format!("bleu{}", k + 1), got, w, 1e-15);
    }
    close("bp", s.bleu[0], (-1.25f64).exp(), 1e-9);
    // The identical pair scores 10 (cosine 1 on every order), the empty one 0.
    close("cider", s.cider, 5.0, 1e-12);
    close("rouge", s.rouge_l, 0.5, 1e-15);
}

#[test]
fn repeated_words_are_clipped() {
    let refs = one_ref_each(&[
        "bipolar forceps is grasping tissue",
        "clip applier is clipping tissue",
    ]);
    let s = eval::caption_scores(
        &refs,
        &strings(&[
            "forceps forceps forceps forceps",
            "clip applier is clipping tissue",
        ]),
    );
    // Unigrams: 1 of 4 clipped matches + 5 of 5; c = 9, r = 10.
    close(
        "bleu1",
        s.bleu[0],
        6.0 / 9.0 * (1.0f64 - 10.0 / 9.0).exp(),
        1e-9,
    );
    // ROUGE-L sample a: LCS 1, P = 1/4, R = 1/5, F_β with β² = 1.44.
    let f = (1.0 + 1.44) * 0.25 * 0.2 / (0.2 + 1.44 * 0.25);
    close("rouge", s.rouge_l, (f + 1.0) / 2.0, 1e-12);
    // CIDEr-D sample a: only unigram "forceps" matches; "is"/"tissue" occur in both samples
    // (idf 0), the other three reference unigrams have idf log 2: cosine = 1/(4·√3).
    // Bigram lengths 3 vs 4 give the penalty exp(−1/72); mean over 4 orders, ×10.
    let cider_a = 10.0 * (1.0 / (4.0 * 3f64.sqrt())) * (-1.0f64 / 72.0).exp() / 4.0;
    close("cider", s.cider, (cider_a + 10.0) / 2.0, 1e-12);
}

#[test]
fn empty_set_scores_zero() {
    let s = eval::caption_scores(&[], &[]);
    assert_eq!(
        s,
        CaptionScores {
            bleu: [0.0; 4],
            cider: 0.0,
            rouge_l: 0.0
        }
    );
}

// ---------------------------------------------------------------- interactions vs sklearn

#[test]
fn interactions_match_sklearn() {
    let (labels, logits) = load_edges(&fixture("interactions.json")).unwrap();
    assert_eq!(labels.len(), 240);
    assert!(
        !labels.contains(&10) && !labels.contains(&12),
        "fixture keeps classes without positives"
    );
    let expected = read_json("interactions_expected.json");
    let s = eval::interaction_scores(&labels, &logits, 13);
    check_interactions("240 edges", &s, &expected["scores"]);

    let probs: Vec<Vec<f64>> = logits
        .iter()
        .map(|r| eval::interactions::softmax(r))
        .collect();
    for (c, e) in expected["ap_per_class"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let pos: Vec<bool> = labels.iter().map(|&l| l == c).collect();
        let scores: Vec<f64> = probs.iter().map(|p| p[c]).collect();
        close(
            &format!("AP of class {c}"),
            eval::interactions::average_precision(&pos, &scores),
            e.as_f64().unwrap(),
            TOL,
        );
    }
}

#[test]
fn small_interaction_cases_match_sklearn() {
    for case in read_json("interactions_cases.json").as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let labels: Vec<usize> = serde_json::from_value(case["labels"].clone()).unwrap();
        let logits: Vec<Vec<f32>> = serde_json::from_value(case["logits"].clone()).unwrap();
        check_interactions(
            name,
            &eval::interaction_scores(&labels, &logits, 13),
            &case["expected"],
        );
    }
}

// ---------------------------------------------------------------- interactions by hand

fn one_hot_logits(preds: &[usize]) -> Vec<Vec<f32>> {
    preds
        .iter()
        .map(|&p| (0..13).map(|c| if c == p { 4.0 } else { 0.0 }).collect())
        .collect()
}

#[test]
fn all_correct_predictions_divide_map_by_thirteen() {
    let labels = [1, 3, 3, 6, 8];
    let s = eval::interaction_scores(&labels, &one_hot_logits(&labels), 13);
    assert_eq!(s.acc, 1.0);
    assert_eq!(s.recall, 1.0);
    close("map", s.map, 4.0 / 13.0, 1e-15); // 4 classes with AP 1, 9 without positives
}

#[test]
fn class_without_positives_scores_zero_ap() {
    assert_eq!(
        eval::interactions::average_precision(&[false, false, false], &[0.9, 0.1, 0.5]),
        0.0
    );
    // Positives ranked 1st and 3rd: AP = 1·½ + ⅔·½.
    let ap = eval::interactions::average_precision(&[true, false, true], &[0.9, 0.5, 0.1]);
    close("ap", ap, 0.5 + (2.0 / 3.0) * 0.5, 1e-15);
    // A tie between a positive and a negative counts as one threshold: P = ½ at R = 1.
    let ap = eval::interactions::average_precision(&[true, false], &[0.5, 0.5]);
    close("tied ap", ap, 0.5, 1e-15);
}

#[test]
fn macro_recall_counts_labels_that_are_only_predicted() {
    // Targets {0, 1}; label 2 only predicted: recall (1/2 + 1 + 0) / 3.
    let r = eval::interactions::macro_recall(&[0, 0, 1], &[0, 2, 1], 13);
    close("recall", r, 0.5, 1e-15);
}

// ---------------------------------------------------------------- CLI

fn surgscene(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(args)
        .output()
        .unwrap()
}

fn stdout_json(out: &std::process::Output) -> Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn cli_scores_caption_files() {
    let out = surgscene(&[
        "score",
        "captions",
        "--refs",
        fixture("captions_multi_refs.json").to_str().unwrap(),
        "--hyps",
        fixture("captions_multi_hyps.json").to_str().unwrap(),
    ]);
    let v = stdout_json(&out);
    assert!(String::from_utf8_lossy(&out.stderr).contains("METEOR is not computed"));
    let expected = &read_json("captions_multi_expected.json")["scores"];
    let keys: Vec<&String> = v.as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 6, "no METEOR or other fields: {keys:?}");
    for k in ["bleu1", "bleu2", "bleu3", "bleu4", "cider", "rouge_l"] {
        close(
            k,
            v[k].as_f64().unwrap(),
            expected[k].as_f64().unwrap(),
            TOL,
        );
    }
}

#[test]
fn cli_scores_interaction_file() {
    let v = stdout_json(&surgscene(&[
        "score",
        "interactions",
        "--input",
        fixture("interactions.json").to_str().unwrap(),
    ]));
    let expected = &read_json("interactions_expected.json")["scores"];
    for k in ["acc", "map", "recall"] {
        close(
            k,
            v[k].as_f64().unwrap(),
            expected[k].as_f64().unwrap(),
            TOL,
        );
    }
}

/// Run a failing command and return its stderr.
fn failure(args: &[&str]) -> String {
    let out = surgscene(args);
    assert!(!out.status.success(), "expected failure for {args:?}");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn cli_rejects_bad_caption_files_naming_file_and_id() {
    let dir = tempfile::tempdir().unwrap();
    let refs = dir.path().join("refs.json");
    let hyps = dir.path().join("hyps.json");
    let (r, h) = (refs.to_str().unwrap(), hyps.to_str().unwrap());
    let run = |refs_text: &str, hyps_text: &str| {
        std::fs::write(&refs, refs_text).unwrap();
        std::fs::write(&hyps, hyps_text).unwrap();
        failure(&["score", "captions", "--refs", r, "--hyps", h])
    };

    let err = run(r#"{"0": "a b"}"#, r#"{"0": "a b", "7": "c"}"#);
    assert!(
        err.contains("hyps.json") && err.contains("\"7\"") && err.contains("missing"),
        "{err}"
    );

    let err = run(r#"{"0": "a b", "3": "c"}"#, r#"{"0": "a b"}"#);
    assert!(err.contains("hyps.json") && err.contains("\"3\""), "{err}");

    let err = run(r#"{"0": "a b"}"#, r#"{"0": 5}"#);
    assert!(
        err.contains("hyps.json") && err.contains("\"0\"") && err.contains("string"),
        "{err}"
    );

    let err = run(r#"{"0": ["a b", null]}"#, r#"{"0": "a"}"#);
    assert!(err.contains("refs.json") && err.contains("\"0\""), "{err}");

    let err = run(r#"{"0": "a b""#, r#"{"0": "a"}"#);
    assert!(
        err.contains("refs.json") && err.contains("invalid JSON"),
        "{err}"
    );

    let err = run(r#"{"0": "a", "0": "b"}"#, r#"{"0": "a"}"#);
    assert!(
        err.contains("refs.json") && err.contains("duplicate"),
        "{err}"
    );

    let missing = dir.path().join("nope.json");
    let err = failure(&[
        "score",
        "captions",
        "--refs",
        missing.to_str().unwrap(),
        "--hyps",
        h,
    ]);
    assert!(err.contains("nope.json"), "{err}");
}

#[test]
fn cli_rejects_bad_edge_files_naming_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("edges.json");
    let p = path.to_str().unwrap();
    let row = format!("[{}]", vec!["0.0"; 13].join(","));
    let run = |text: String| {
        std::fs::write(&path, text).unwrap();
        failure(&["score", "interactions", "--input", p])
    };
    let err = run(format!(r#"{{"labels": [13], "logits": [{row}]}}"#));
    assert!(
        err.contains("edges.json") && err.contains("labels[0]"),
        "{err}"
    );
    let err = run(r#"{"labels": [1], "logits": [[0.0, 1.0]]}"#.to_string());
    assert!(
        err.contains("edges.json") && err.contains("logits[0]") && err.contains("13"),
        "{err}"
    );
    let err = run(format!(r#"{{"labels": [1, 2], "logits": [{row}]}}"#));
    assert!(
        err.contains("edges.json") && err.contains("2 labels"),
        "{err}"
    );
    let err = run(r#"{"labels": [1], "logit": []}"#.to_string());
    assert!(
        err.contains("edges.json") && err.contains("invalid JSON"),
        "{err}"
    );
}
