//! `RESULTS.md` of a study: Table 1 (STL caption, STL graph, MTL, MTL-FT; UDA and Few; SD and
//! TD) and Table 2 (MTL-FT, MTL-V, MTL-KD, MTL-KD-FT × UDA/Few × BG/BC) shaped like the
//! paper's, the majority baselines, the paper's own numbers for reference, the wall time of
//! every step and the exact commands.

use std::collections::BTreeMap;
use std::fmt::Write;

use super::plan::{regime_key, regime_label, Plan, Setting, Step, MTL_REGIMES};
use super::Evals;
use crate::train::evaluate::EvalScores;

/// Which metric columns a row fills (an STL caption model has no trained graph head).
#[derive(Clone, Copy, PartialEq)]
enum Cols {
    Caption,
    Graph,
    All,
}

fn cells(s: Option<&EvalScores>, cols: Cols) -> String {
    let Some(s) = s else { return "| – ".repeat(5) };
    let f = |v: f64| format!("| {v:.4} ");
    let dash = "| – ".to_string();
    let cap = cols != Cols::Graph;
    let gr = cols != Cols::Caption;
    [
        if cap { f(s.bleu1) } else { dash.clone() },
        if cap { f(s.cider) } else { dash.clone() },
        if gr { f(s.acc) } else { dash.clone() },
        if gr { f(s.map) } else { dash.clone() },
        if gr { f(s.recall) } else { dash.clone() },
    ]
    .concat()
}

const HEAD: &str = "| BLEU-1 | CIDEr | Acc | mAP | Recall ";
const RULE: &str = "|---:|---:|---:|---:|---:";

fn row(out: &mut String, label: &str, e: &Evals, id: &str, cols: Cols) {
    let _ = writeln!(
        out,
        "| {label} {}{}|",
        cells(e.scores.get(&format!("{id}/sd")), cols),
        cells(e.scores.get(&format!("{id}/td")), cols)
    );
}

fn table_head(out: &mut String, first: &str) {
    let _ = writeln!(out, "| {first} {HEAD}{HEAD}|");
    let _ = writeln!(out, "|---{RULE}{RULE}|");
}

pub fn render(plan: &Plan, steps: &[Step], e: &Evals, timings: &BTreeMap<String, f64>) -> String {
    let mut o = String::new();
    let preset = serde_json::to_value(plan.preset).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
    let _ = writeln!(o, "# Results: the paper's study on synthetic data (`surgscene experiment paper --preset {preset}`)\n");
    let _ = writeln!(
        o,
        "Every number below is measured on **synthetic** scenes made by `surgscene synth` (SD: source \
         domain, the paper's 14 EndoVis18 sequence numbers, {} frames each; TD: target domain, 23 TORS \
         sequence numbers, {} frames each; {}×{} pixels). None of it is real surgery and none of it is \
         comparable to the paper's numbers in magnitude; the paper's own figures are quoted at the end \
         for shape only.\n",
        plan.sd_frames, plan.td_frames, plan.image_size.0, plan.image_size.1
    );
    let _ = writeln!(
        o,
        "Protocol (SPEC §7.5–§7.6, the paper's): every model is scored on the validation split of both \
         domains (SD val = sequences 1, 5, 16; TD val = 1–13, 20, 23); BG = the epoch with the highest \
         interaction accuracy, BC = the highest CIDEr, selected on the validation split of the domain \
         being trained. As in the paper, selection and scoring use the same split, so BG/BC rows are \
         optimistic. BLEU = BLEU-1; CIDEr = CIDEr-D; Acc/mAP/Recall over interaction edges.\n"
    );
    let _ = writeln!(o, "Model: `{}` variant, {}.\n", plan.variant, widths(plan));

    let _ = writeln!(o, "## Table 1: STL heads, task-aware MTL, MTL-FT\n");
    for s in [Setting::Uda, Setting::Few] {
        let _ = writeln!(o, "**{}** (columns: SD val | TD val)\n", s.label());
        table_head(&mut o, "model");
        let k = s.key();
        let _ = writeln!(
            o,
            "| baseline (majority) {}{}|",
            cells(e.baseline.get("sd"), Cols::All),
            cells(e.baseline.get("td"), Cols::All)
        );
        row(&mut o, "STL caption", e, &format!("stl-caption-{k}"), Cols::Caption);
        row(&mut o, "STL graph", e, &format!("stl-graph-{k}"), Cols::Graph);
        row(&mut o, "MTL (task-aware)", e, &format!("mtl-{k}"), Cols::All);
        // The paper's Table 1 MTL-FT rows are UDA-BG and Few-BC (SPEC §7.5).
        let b = if s == Setting::Uda { "bg" } else { "bc" };
        row(&mut o, &format!("MTL-FT ({})", b.to_uppercase()), e, &format!("ta-ft-{k}-{b}"), Cols::All);
        o.push('\n');
    }

    let _ = writeln!(o, "## Table 2: MTL regimes, best-graph (BG) and best-caption (BC) checkpoints\n");
    for s in [Setting::Uda, Setting::Few] {
        let _ = writeln!(o, "**{}** (columns: SD val | TD val)\n", s.label());
        table_head(&mut o, "regime");
        for r in MTL_REGIMES {
            for b in ["bg", "bc"] {
                row(&mut o, &format!("{} {}", regime_label(r), b.to_uppercase()), e, &format!("{}-{}-{b}", regime_key(r), s.key()), Cols::All);
            }
        }
        o.push('\n');
    }

    let _ = writeln!(o, "## The paper's numbers (real EndoVis18 / TORS; from the authors' logs, SPEC §7.5)\n");
    let _ = writeln!(o, "| row | Acc / mAP | BLEU-1 / CIDEr |\n|---|---|---|");
    for (r, g, c) in PAPER_ROWS {
        let _ = writeln!(o, "| {r} | {g} | {c} |");
    }
    o.push('\n');

    let _ = writeln!(o, "## Wall time per step (this machine, CPU)\n\n| step | seconds |\n|---|---:|");
    let mut total = 0.0;
    for s in steps {
        if let Some(t) = timings.get(&s.id) {
            total += t;
            let _ = writeln!(o, "| {} | {t:.0} |", s.id);
        }
    }
    let _ = writeln!(o, "| evaluation ({} models × 2 domains) | {:.0} |", e.scores.len() / 2, e.eval_s);
    let _ = writeln!(o, "| **total** | {:.0} |\n", total + e.eval_s);

    let _ = writeln!(o, "## Commands\n\nRun in the study folder, in this order (what `experiment paper` ran):\n\n```sh");
    for s in steps {
        let _ = writeln!(o, "{}", s.command_line());
    }
    let _ = writeln!(o, "```");
    o
}

fn widths(p: &Plan) -> String {
    if p.tiny {
        return "the tiny test widths (`init --tiny`)".into();
    }
    let mut v = Vec::new();
    if let Some(b) = p.base_width {
        v.push(format!("base width {b}"));
    }
    if let Some(f) = &p.frame_size {
        v.push(format!("frame {f}"));
    }
    if let Some(d) = p.d_model {
        v.push(format!("d_model {d}"));
    }
    if let Some(r) = p.readout_hidden {
        v.push(format!("readout {r}"));
    }
    if v.is_empty() {
        "the paper's widths".into()
    } else {
        v.join(", ")
    }
}

/// Rows of SPEC §7.5 (the authors' logs behind the paper's tables).
const PAPER_ROWS: &[(&str, &str, &str)] = &[
    ("MTL (UDA, SD)", "0.6434 / 0.3041", "0.5000 / 2.0261"),
    ("MTL-FT UDA-BG (SD)", "0.6606 / 0.2951", "0.6049 / 2.4098"),
    ("MTL-FT UDA-BC (SD)", "0.6400 / 0.3052", "0.5652 / 2.5902"),
    ("MTL (Few, TD)", "0.3479 / 0.0920", "0.5232 / 2.5304"),
    ("MTL-FT Few-BG (TD)", "0.3624 / 0.0974", "0.3446 / 2.1511"),
    ("MTL-FT Few-BC (TD)", "0.3508 / 0.0968", "0.4049 / 2.4075"),
    ("MTL-KD UDA-BG (SD)", "0.6288 / 0.2119", "0.5429 / 1.9870"),
    ("MTL-KD UDA-BC (SD)", "0.6012 / 0.2311", "0.5765 / 2.6308"),
    ("MTL-KD Few-BG (TD)", "0.4003 / 0.0839", "0.3227 / 0.7236"),
    ("MTL-KD Few-BC (TD)", "0.3479 / 0.0856", "0.2839 / 1.6126"),
];
