//! `surgscene experiment paper --preset smoke` end to end through the real CLI: every stage of
//! the study runs, RESULTS.md has Tables 1–2 with every row filled, a re-run skips every step,
//! and `--config FILE` feeds flags to the commands (later flags win).

use std::path::Path;
use std::process::{Command, Output};

fn surgscene(args: &[&str], cwd: &Path) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_surgscene")).args(args).current_dir(cwd).output().unwrap();
    assert!(out.status.success(), "surgscene {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
    out
}

#[test]
fn smoke_study_writes_both_tables_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    // The preset comes from a config file; the seed flag after it overrides the file's.
    std::fs::write(d.join("study.toml"), "preset = \"smoke\"\nseed = 9\n").unwrap();
    surgscene(&["experiment", "paper", "--config", "study.toml", "--seed", "4", "--out", "study"], d);
    let study = d.join("study");
    let plan: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(study.join("plan.json")).unwrap()).unwrap();
    assert_eq!(plan["seed"], 4);
    assert_eq!(plan["preset"], "smoke");

    let results = std::fs::read_to_string(study.join("RESULTS.md")).unwrap();
    for needle in ["## Table 1", "## Table 2", "| STL caption", "| STL graph", "| MTL (task-aware)", "| MTL-FT (BG)", "| MTL-FT (BC)", "| MTL-V BG", "| MTL-KD BC", "| MTL-KD-FT BG", "| baseline (majority)", "## Commands", "surgscene train mtl --regime kd-ft"] {
        assert!(results.contains(needle), "RESULTS.md lacks {needle:?}:\n{results}");
    }
    // Every scored model on both domains, with metrics in range.
    let evals: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(study.join("results.json")).unwrap()).unwrap();
    let scores = evals["scores"].as_object().unwrap();
    assert_eq!(scores.len(), 22 * 2, "{:?}", scores.keys().collect::<Vec<_>>());
    for (k, s) in scores {
        for m in ["acc", "map", "recall", "bleu1"] {
            let v = s[m].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&v), "{k}.{m} = {v}");
        }
        assert!(s["frames"].as_u64().unwrap() > 0 && s["edges"].as_u64().unwrap() > 0, "{k}");
    }
    // No table cell is left empty for a model that was scored.
    let table_rows: Vec<&str> = results.lines().filter(|l| l.starts_with("| MTL")).collect();
    assert!(table_rows.len() >= 2 * 2 + 2 * 8, "{table_rows:?}");
    assert!(table_rows.iter().all(|l| !l.contains("| – | – | – | – | – |")), "{table_rows:?}");
    // Wall time per step is recorded.
    let timings: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(study.join("timings.json")).unwrap()).unwrap();
    assert_eq!(timings.as_object().unwrap().len(), 19);

    // A second run finds every step done and every evaluation cached.
    let again = surgscene(&["experiment", "paper", "--preset", "smoke", "--seed", "4", "--out", "study"], d);
    let log = String::from_utf8_lossy(&again.stderr);
    assert_eq!(log.matches("done already").count(), 19, "{log}");
    assert!(!log.contains("eval "), "evaluations should be cached: {log}");

    // `train --config`: the file's epochs, overridden by a later flag.
    std::fs::write(
        d.join("cap.toml"),
        "weights = \"study/ext/model\"\ndata = \"study/sd\"\nsplit = \"sd-train\"\nepochs = 1\nbatch = 8\nlr = \"1e-3\"\nquiet = true\n",
    )
    .unwrap();
    surgscene(&["train", "caption", "--config", "cap.toml", "--out", "cap1"], d);
    surgscene(&["train", "caption", "--config", "cap.toml", "--epochs", "2", "--out", "cap2"], d);
    let epochs = |run: &str| std::fs::read_to_string(d.join(run).join("metrics.jsonl")).unwrap().lines().count();
    assert_eq!((epochs("cap1"), epochs("cap2")), (1, 2));
}

#[test]
fn a_bad_config_file_is_named_in_the_error() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    std::fs::write(d.join("bad.toml"), "epochz = 3\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["train", "caption", "--config", "bad.toml", "--weights", "w", "--data", "x", "--split", "all", "--out", "o"])
        .current_dir(d)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml") && err.contains("--epochz"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_surgscene")).args(["experiment", "paper", "--config", "missing.toml", "--out", "o"]).current_dir(d).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.toml"));
}
