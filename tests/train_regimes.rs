//! A tiny end-to-end run of every training stage through the real CLI (tiny widths, small
//! synthetic frames, seconds each): each stage's loss goes down over its epochs, checkpoints
//! are written as weights folders that load, and the final models run inference.

use std::path::Path;
use std::process::Command;

fn surgscene(args: &[&str], cwd: &Path) {
    let out = Command::new(env!("CARGO_BIN_EXE_surgscene")).args(args).current_dir(cwd).output().unwrap();
    assert!(out.status.success(), "surgscene {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
}

/// Caption widths that cannot work are refused with a message naming the flag (`--heads 0`
/// had panicked on a division by zero), and no weights folder is written.
#[test]
fn init_refuses_impossible_attention_widths() {
    let d = tempfile::tempdir().unwrap();
    for (args, says) in [(["--heads", "0"], "--heads 0"), (["--heads", "7"], "not divisible by --heads 7")] {
        let out = Command::new(env!("CARGO_BIN_EXE_surgscene")).args(["init", "--tiny", "--out", "w"]).args(args).current_dir(d.path()).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(says) && !err.contains("panicked"), "{args:?}: {err}");
        assert!(!d.path().join("w").exists(), "{args:?}");
    }
}

/// (stage, epoch, train_loss) rows of a run's metrics log.
fn losses(run: &Path) -> Vec<(String, usize, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["stage"].as_str().unwrap().to_string(), v["epoch"].as_u64().unwrap() as usize, v["train_loss"].as_f64().unwrap())
        })
        .collect()
}

fn assert_loss_goes_down(run: &Path, stage: &str) {
    let l: Vec<f64> = losses(run).into_iter().filter(|r| r.0 == stage).map(|r| r.2).collect();
    assert!(l.len() >= 2, "{stage}: {} epochs logged", l.len());
    assert!(l.iter().all(|v| v.is_finite()));
    assert!(l.last().unwrap() < l.first().unwrap(), "{stage}: loss did not go down: {l:?}");
}

fn loads_and_infers(dir: &Path) {
    let model = surgscene::model::mtl::MtlModel::load(dir, &candle_core::Device::Cpu).unwrap();
    let img = image::RgbImage::from_fn(160, 128, |x, y| image::Rgb([(x % 256) as u8, (y % 256) as u8, 90]));
    let b = |l: &str, bb: [f64; 4]| surgscene::protocol::BoxInput { label: l.into(), bbox: bb };
    let r = model.infer(&img, &[b("kidney", [0., 0., 159., 127.]), b("suction", [20., 20., 80., 90.])]).unwrap();
    assert_eq!(r.edges.len(), 1);
}

#[test]
fn every_stage_trains_and_its_checkpoints_load() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let common = ["--seed", "3", "--quiet"];
    surgscene(&["synth", "--out", "sd", "--domain", "source", "--sequences", "2", "--frames", "6", "--width", "160", "--height", "128", "--seed", "1"], d);
    surgscene(&["synth", "--out", "td", "--domain", "target", "--sequences", "2", "--frames", "6", "--width", "160", "--height", "128", "--seed", "1"], d);
    surgscene(&["init", "--tiny", "--variant", "frame", "--seed", "2", "--out", "init"], d);

    // CICL: period 0 (base classes), period 1 (novel 9, 10 from the target), balanced fine-tuning.
    let mut a = vec!["train", "extractor", "--init", "init", "--data", "sd", "--split", "all", "--novel-data", "td", "--novel-split", "all"];
    a.extend(["--epochs", "3", "--ft-epochs", "2", "--batch", "4", "--lr", "0.01", "--out", "ext"]);
    a.extend(common);
    surgscene(&a, d);
    for s in ["cicl-p0", "cicl-p1"] {
        assert_loss_goes_down(&d.join("ext"), s);
    }
    // The balanced fine-tuning redraws its novel boxes every epoch at a tenth of the rate:
    // its loss is logged, not monotone.
    assert_eq!(losses(&d.join("ext")).iter().filter(|r| r.0 == "cicl-p1-ft").count(), 2);
    loads_and_infers(&d.join("ext/model"));
    loads_and_infers(&d.join("ext/cicl-p0/last"));

    let mut a = vec!["train", "caption", "--weights", "ext/model", "--data", "sd", "--split", "seq:1", "--val-split", "seq:2"];
    a.extend(["--max-val-frames", "2", "--epochs", "3", "--batch", "4", "--lr", "0.002", "--out", "cap"]);
    a.extend(common);
    surgscene(&a, d);
    assert_loss_goes_down(&d.join("cap"), "caption");
    loads_and_infers(&d.join("cap/caption/best_caption"));

    let mut a = vec!["train", "graph", "--weights", "cap/model", "--data", "sd", "--split", "all", "--target-data", "td", "--target-split", "all"];
    a.extend(["--stages", "d1,d2,d2f", "--epochs-d1", "3", "--epochs-d2", "3", "--epochs-d2f", "3", "--lr", "0.003", "--lr-d2f", "0.001"]);
    a.extend(["--replay", "4", "--batch", "4", "--out", "graph"]);
    a.extend(common);
    surgscene(&a, d);
    assert_loss_goes_down(&d.join("graph"), "graph-d1");
    // D2 redraws its replayed source frames every epoch and D2F draws fresh frames of both
    // domains: logged, not monotone (D2's 3-epoch loss was seen to rise once in ~7 runs,
    // 0.450 → 0.513 → 0.495, with 4 replayed frames beside 12 target frames).
    for (stage, epochs) in [("graph-d2", 3), ("graph-d2f", 3)] {
        let l: Vec<f64> = losses(&d.join("graph")).into_iter().filter(|r| r.0 == stage).map(|r| r.2).collect();
        assert_eq!(l.len(), epochs, "{stage}: epochs logged");
        assert!(l.iter().all(|v| v.is_finite() && *v > 0.0), "{stage}: losses {l:?}");
    }

    // MTL regimes: ta (assembly only), ta-ft, vanilla, kd (teacher = the assembled STL model), kd-ft.
    let mut a = vec!["train", "mtl", "--regime", "ta", "--extractor", "ext/model", "--caption", "cap/model", "--graph", "graph/model"];
    a.extend(["--data", "sd", "--split", "seq:1", "--val-split", "seq:2", "--max-val-frames", "2", "--out", "ta"]);
    a.extend(common);
    surgscene(&a, d);
    loads_and_infers(&d.join("ta/model"));
    for (regime, init, out) in [("ta-ft", "ta/model", "taft"), ("vanilla", "ta/model", "v"), ("kd", "ta/model", "kd"), ("kd-ft", "kd/model", "kdft")] {
        let mut a = vec!["train", "mtl", "--regime", regime, "--weights", init, "--data", "sd", "--split", "seq:1"];
        a.extend(["--epochs", "3", "--batch", "3", "--lr", "0.002", "--out", out]);
        a.extend(common);
        surgscene(&a, d);
        let stage = format!("mtl-{}", regime.replace('-', ""));
        assert_loss_goes_down(&d.join(out), &stage);
        loads_and_infers(&d.join(out).join("model"));
    }

    // --resume continues from the last completed epoch instead of starting over.
    let mut a = vec!["train", "mtl", "--regime", "ta-ft", "--weights", "ta/model", "--data", "sd", "--split", "seq:1"];
    a.extend(["--epochs", "4", "--batch", "3", "--lr", "0.002", "--out", "taft", "--resume"]);
    a.extend(common);
    surgscene(&a, d);
    let epochs: Vec<usize> = losses(&d.join("taft")).into_iter().map(|r| r.1).collect();
    assert_eq!(epochs, vec![0, 1, 2, 3], "resume ran only the missing epoch");
}
