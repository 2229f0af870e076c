//! The study as data: resolved sizes ([`Plan`]), the commands that run it ([`steps`]) and the
//! models the tables score ([`scored_models`]). Paths are relative to the study folder.
//!
//! Which checkpoint feeds which stage follows SPEC §7.6: UDA uses the period-0 extractor
//! (classes 0–8, "R18_09") with heads trained on SD; few-shot uses the extractor after the
//! incremental period ("R18_11"), a caption head trained on SD then fine-tuned on TD, and the
//! graph's D1 → D2 stages; the MTL regimes then train on SD (UDA) or TD (few-shot). Best
//! checkpoints are selected on the validation split of the domain being trained and every
//! model is scored on both domains' validation splits (SPEC §7.5, the paper's protocol: there
//! is no separate test split).

use std::path::PathBuf;

use anyhow::bail;

use super::PaperArgs;
use crate::cli::train::mtl_stage_name;
use crate::train::mtl::Regime;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    Smoke,
    Small,
    Full,
}

/// Every size and epoch count of one study, after the preset and the flags.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Plan {
    pub preset: Preset,
    pub seed: u64,
    pub sd_frames: usize,
    pub td_frames: usize,
    pub image_size: (u32, u32),
    pub variant: String,
    pub tiny: bool,
    pub base_width: Option<usize>,
    pub frame_size: Option<String>,
    pub d_model: Option<usize>,
    pub readout_hidden: Option<usize>,
    pub epochs_extractor: usize,
    pub ft_epochs_extractor: usize,
    pub epochs_caption: usize,
    pub epochs_graph: usize,
    pub epochs_mtl: usize,
    /// Learning rates: `reference` values for `full`, faster constants for short runs.
    pub lr_caption: String,
    pub lr_graph: f64,
    pub lr_mtl: f64,
    pub every: usize,
    pub quiet: bool,
}

impl Plan {
    pub fn resolve(a: &PaperArgs) -> anyhow::Result<Self> {
        let mut p = match a.preset {
            Preset::Smoke => Plan {
                preset: a.preset,
                seed: a.seed,
                sd_frames: 2,
                td_frames: 2,
                image_size: (160, 128),
                variant: "frame".into(),
                tiny: true,
                base_width: None,
                frame_size: None,
                d_model: None,
                readout_hidden: None,
                epochs_extractor: 1,
                ft_epochs_extractor: 1,
                epochs_caption: 2,
                epochs_graph: 2,
                epochs_mtl: 1,
                lr_caption: "1e-3".into(),
                lr_graph: 1e-3,
                lr_mtl: 1e-4,
                every: 1,
                quiet: true,
            },
            Preset::Small => Plan {
                preset: a.preset,
                seed: a.seed,
                sd_frames: 10,
                td_frames: 4,
                image_size: (640, 512),
                variant: "frame".into(),
                tiny: false,
                base_width: Some(8),
                frame_size: Some("256x192".into()),
                d_model: Some(128),
                readout_hidden: Some(128),
                epochs_extractor: 2,
                ft_epochs_extractor: 1,
                epochs_caption: 6,
                epochs_graph: 8,
                epochs_mtl: 4,
                lr_caption: "5e-4".into(),
                lr_graph: 1e-3,
                lr_mtl: 1e-4,
                every: 1,
                quiet: a.quiet,
            },
            // The paper's model and schedule (SPEC §3.4, §4.8, §5.5, §7.2).
            Preset::Full => Plan {
                preset: a.preset,
                seed: a.seed,
                sd_frames: 120,
                td_frames: 15,
                image_size: (1280, 1024),
                variant: "crop".into(),
                tiny: false,
                base_width: None,
                frame_size: None,
                d_model: None,
                readout_hidden: None,
                epochs_extractor: 30,
                ft_epochs_extractor: 15,
                epochs_caption: 50,
                epochs_graph: 251,
                epochs_mtl: 40,
                lr_caption: "reference".into(),
                lr_graph: 1e-5,
                lr_mtl: 7.5e-6,
                every: 1,
                quiet: a.quiet,
            },
        };
        if let Some(v) = a.sd_frames {
            p.sd_frames = v;
        }
        if let Some(v) = a.td_frames {
            p.td_frames = v;
        }
        if let Some(s) = &a.image_size {
            p.image_size = parse_wh(s)?;
        }
        if let Some(v) = &a.variant {
            p.variant = v.clone();
        }
        if a.base_width.is_some() || a.d_model.is_some() || a.readout_hidden.is_some() || a.frame_size.is_some() {
            p.tiny = false;
        }
        p.base_width = a.base_width.or(p.base_width);
        p.frame_size = a.frame_size.clone().or(p.frame_size);
        p.d_model = a.d_model.or(p.d_model);
        p.readout_hidden = a.readout_hidden.or(p.readout_hidden);
        p.epochs_extractor = a.epochs_extractor.unwrap_or(p.epochs_extractor);
        p.epochs_caption = a.epochs_caption.unwrap_or(p.epochs_caption);
        p.epochs_graph = a.epochs_graph.unwrap_or(p.epochs_graph);
        p.epochs_mtl = a.epochs_mtl.unwrap_or(p.epochs_mtl);
        p.lr_mtl = a.lr_mtl.unwrap_or(p.lr_mtl);
        p.every = a.every.unwrap_or(p.every);
        if p.sd_frames == 0 || p.td_frames == 0 {
            bail!("--sd-frames / --td-frames must be at least 1");
        }
        if p.epochs_extractor == 0 || p.epochs_caption == 0 || p.epochs_graph == 0 || p.epochs_mtl == 0 {
            bail!("every --epochs-* must be at least 1");
        }
        Ok(p)
    }
}

fn parse_wh(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s.split_once('x').ok_or_else(|| anyhow::anyhow!("--image-size {s:?}: expected WxH, e.g. 640x512"))?;
    match (w.parse(), h.parse()) {
        (Ok(w), Ok(h)) if w >= 64 && h >= 64 => Ok((w, h)),
        _ => bail!("--image-size {s:?}: expected WxH with both at least 64"),
    }
}

/// The two domains and their data (the paper's sequence numbers, SPEC §6.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Domain {
    Sd,
    Td,
}

impl Domain {
    pub fn key(self) -> &'static str {
        match self {
            Domain::Sd => "sd",
            Domain::Td => "td",
        }
    }
    pub fn data_dir(self) -> &'static str {
        self.key()
    }
    pub fn train_split(self) -> &'static str {
        match self {
            Domain::Sd => "sd-train",
            Domain::Td => "td-train",
        }
    }
    pub fn val_split(self) -> &'static str {
        match self {
            Domain::Sd => "sd-val",
            Domain::Td => "td-val",
        }
    }
}

/// The two adaptation settings of SPEC §7.6.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    Uda,
    Few,
}

impl Setting {
    pub fn key(self) -> &'static str {
        match self {
            Setting::Uda => "uda",
            Setting::Few => "few",
        }
    }
    pub fn label(self) -> &'static str {
        match self {
            Setting::Uda => "UDA",
            Setting::Few => "Few",
        }
    }
    /// The domain the MTL regimes train (and select checkpoints) on.
    pub fn domain(self) -> Domain {
        match self {
            Setting::Uda => Domain::Sd,
            Setting::Few => Domain::Td,
        }
    }
    /// The CICL extractor of this setting.
    pub fn extractor(self) -> &'static str {
        match self {
            Setting::Uda => "ext/period0",
            Setting::Few => "ext/model",
        }
    }
}

/// One command of the study.
#[derive(Debug, Clone)]
pub struct Step {
    pub id: String,
    /// Arguments after `surgscene`.
    pub argv: Vec<String>,
    /// Exists once the step has run (it is skipped then).
    pub output: PathBuf,
}

impl Step {
    pub fn command_line(&self) -> String {
        std::iter::once("surgscene".to_string()).chain(self.argv.iter().cloned()).collect::<Vec<_>>().join(" ")
    }
}

fn step(id: &str, output: &str, argv: &[&str], extra: &[String]) -> Step {
    let mut v: Vec<String> = argv.iter().map(|s| s.to_string()).collect();
    v.extend(extra.iter().cloned());
    Step { id: id.into(), argv: v, output: output.into() }
}

pub const MTL_REGIMES: [Regime; 4] = [Regime::TaFt, Regime::Vanilla, Regime::Kd, Regime::KdFt];

pub fn regime_key(r: Regime) -> &'static str {
    match r {
        Regime::Ta => "ta",
        Regime::TaFt => "ta-ft",
        Regime::Vanilla => "vanilla",
        Regime::Kd => "kd",
        Regime::KdFt => "kd-ft",
    }
}

pub fn regime_label(r: Regime) -> &'static str {
    match r {
        Regime::Ta => "MTL",
        Regime::TaFt => "MTL-FT",
        Regime::Vanilla => "MTL-V",
        Regime::Kd => "MTL-KD",
        Regime::KdFt => "MTL-KD-FT",
    }
}

/// Where the STL and MTL models of the study live.
pub fn caption_model(s: Setting) -> String {
    format!("cap-{}/caption/best_caption", s.key())
}
pub fn graph_model(s: Setting) -> String {
    match s {
        Setting::Uda => "graph-uda/graph-d1/best_graph".into(),
        Setting::Few => "graph-few/graph-d2/best_graph".into(),
    }
}
pub fn mtl_run(r: Regime, s: Setting) -> String {
    format!("mtl-{}-{}", regime_key(r), s.key())
}
/// `best_graph` or `best_caption` of an MTL run (the assembled model for `ta`).
pub fn mtl_model(r: Regime, s: Setting, best: &str) -> String {
    match r {
        Regime::Ta => format!("{}/model", mtl_run(r, s)),
        _ => format!("{}/{}/{best}", mtl_run(r, s), mtl_stage_name(r)),
    }
}

/// Every command of the study, in order.
pub fn steps(p: &Plan) -> Vec<Step> {
    let q: Vec<String> = if p.quiet { vec!["--quiet".into()] } else { vec![] };
    let seed = p.seed.to_string();
    let (w, h) = (p.image_size.0.to_string(), p.image_size.1.to_string());
    let every = p.every.to_string();
    let common = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        v.extend(["--seed".to_string(), seed.clone(), "--every".into(), every.clone()]);
        v.extend(q.iter().cloned());
        v
    };
    let mut out = Vec::new();
    // Data: the paper's sequence numbering so the sd-*/td-* split presets apply.
    for (d, domain, frames, dseed) in [("sd", "source", p.sd_frames, p.seed), ("td", "target", p.td_frames, p.seed + 1)] {
        let (f, s) = (frames.to_string(), dseed.to_string());
        out.push(step(
            &format!("synth-{d}"),
            d,
            &["synth", "--out", d, "--domain", domain, "--split-like-paper", "--frames", &f, "--seed", &s, "--width", &w, "--height", &h],
            &[],
        ));
    }
    let mut init = vec!["init".to_string(), "--variant".into(), p.variant.clone(), "--seed".into(), seed.clone(), "--out".into(), "init".into()];
    if p.tiny {
        init.push("--tiny".into());
    }
    for (flag, v) in [("--base-width", p.base_width), ("--d-model", p.d_model), ("--d-ff", p.d_model), ("--readout-hidden", p.readout_hidden)] {
        if let Some(v) = v {
            init.extend([flag.to_string(), v.to_string()]);
        }
    }
    if let Some(fs) = &p.frame_size {
        init.extend(["--frame-size".into(), fs.clone()]);
    }
    out.push(Step { id: "init".into(), argv: init, output: "init".into() });

    // CICL (SPEC §3.4): period 0 = SD classes 0–8 → ext/period0; period 1 = the novel TD
    // classes 9–10 with exemplar memory and distillation, balanced fine-tuning → ext/model.
    let (ee, fe) = (p.epochs_extractor.to_string(), p.ft_epochs_extractor.to_string());
    out.push(step(
        "extractor",
        "ext/model",
        &["train", "extractor", "--init", "init", "--data", "sd", "--split", "sd-train", "--novel-data", "td", "--novel-split", "td-train"],
        &common(&["--epochs", &ee, "--ft-epochs", &fe, "--batch", "8", "--out", "ext"]),
    ));

    // STL caption heads (SPEC §4.8) on the frozen extractors.
    let ec = p.epochs_caption.to_string();
    let cap = |weights: &str, data: &str, split: &str, val: &str, out_dir: &str| -> Vec<String> {
        let mut v: Vec<String> = ["train", "caption", "--weights", weights, "--data", data, "--split", split, "--val-split", val]
            .iter()
            .map(|s| s.to_string())
            .collect();
        v.extend(common(&["--epochs", &ec, "--batch", "16", "--lr", &p.lr_caption, "--feature-bn", "eval", "--out", out_dir]));
        v
    };
    out.push(Step { id: "caption-uda".into(), argv: cap("ext/period0", "sd", "sd-train", "sd-val", "cap-uda"), output: caption_model(Setting::Uda).into() });
    out.push(Step { id: "caption-sd-inc".into(), argv: cap("ext/model", "sd", "sd-train", "sd-val", "cap-sdinc"), output: "cap-sdinc/caption/best_caption".into() });
    out.push(Step {
        id: "caption-few".into(),
        argv: cap("cap-sdinc/caption/best_caption", "td", "td-train", "td-val", "cap-few"),
        output: caption_model(Setting::Few).into(),
    });

    // STL graph heads (SPEC §5.5): D1 on SD (UDA); D1 → D2 with distillation (few-shot).
    let eg = p.epochs_graph.to_string();
    let lg = p.lr_graph.to_string();
    let mut g_uda: Vec<String> =
        ["train", "graph", "--weights", "ext/period0", "--data", "sd", "--split", "sd-train", "--val-split", "sd-val", "--stages", "d1"]
            .iter()
            .map(|s| s.to_string())
            .collect();
    g_uda.extend(common(&["--epochs-d1", &eg, "--lr", &lg, "--batch", "16", "--feature-bn", "eval", "--out", "graph-uda"]));
    out.push(Step { id: "graph-uda".into(), argv: g_uda, output: graph_model(Setting::Uda).into() });
    let mut g_few: Vec<String> = [
        "train", "graph", "--weights", "ext/model", "--data", "sd", "--split", "sd-train", "--val-data", "td", "--val-split", "td-val",
        "--target-data", "td", "--target-split", "td-train", "--stages", "d1,d2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    g_few.extend(common(&["--epochs-d1", &eg, "--epochs-d2", &eg, "--lr", &lg, "--batch", "16", "--feature-bn", "eval", "--out", "graph-few"]));
    out.push(Step { id: "graph-few".into(), argv: g_few, output: graph_model(Setting::Few).into() });

    // MTL regimes (SPEC §7.3).
    let em = p.epochs_mtl.to_string();
    let lm = p.lr_mtl.to_string();
    for s in [Setting::Uda, Setting::Few] {
        let d = s.domain();
        let data = ["--data", d.data_dir(), "--split", d.train_split(), "--val-split", d.val_split()];
        let ta_run = mtl_run(Regime::Ta, s);
        let (cm, gm) = (caption_model(s), graph_model(s));
        let mut v: Vec<String> = ["train", "mtl", "--regime", "ta", "--adapt", if s == Setting::Uda { "uda" } else { "few-shot" }]
            .iter()
            .map(|s| s.to_string())
            .collect();
        v.extend(["--extractor", s.extractor(), "--caption", &cm, "--graph", &gm].iter().map(|s| s.to_string()));
        v.extend(data.iter().map(|s| s.to_string()));
        v.extend(common(&["--out", &ta_run]));
        out.push(Step { id: format!("mtl-ta-{}", s.key()), argv: v, output: mtl_model(Regime::Ta, s, "").into() });
        for r in MTL_REGIMES {
            let weights = match r {
                Regime::TaFt | Regime::Kd => mtl_model(Regime::Ta, s, ""),
                Regime::Vanilla => s.extractor().to_string(),
                Regime::KdFt => mtl_model(Regime::Kd, s, "best_caption"),
                Regime::Ta => unreachable!(),
            };
            let run = mtl_run(r, s);
            let mut v: Vec<String> = ["train", "mtl", "--regime", regime_key(r), "--adapt", if s == Setting::Uda { "uda" } else { "few-shot" }]
                .iter()
                .map(|s| s.to_string())
                .collect();
            v.extend(["--weights".to_string(), weights]);
            v.extend(data.iter().map(|s| s.to_string()));
            v.extend(common(&["--epochs", &em, "--lr", &lm, "--batch", "4", "--out", &run]));
            out.push(Step { id: run.clone(), argv: v, output: format!("{run}/model").into() });
        }
    }
    out
}

/// A model the tables score.
#[derive(Debug, Clone)]
pub struct Scored {
    pub id: String,
    pub dir: String,
}

/// Every model of Tables 1–2.
pub fn scored_models(_p: &Plan) -> Vec<Scored> {
    let mut v = Vec::new();
    for s in [Setting::Uda, Setting::Few] {
        v.push(Scored { id: format!("stl-caption-{}", s.key()), dir: caption_model(s) });
        v.push(Scored { id: format!("stl-graph-{}", s.key()), dir: graph_model(s) });
        v.push(Scored { id: format!("mtl-{}", s.key()), dir: mtl_model(Regime::Ta, s, "") });
        for r in MTL_REGIMES {
            for (b, best) in [("bg", "best_graph"), ("bc", "best_caption")] {
                v.push(Scored { id: format!("{}-{}-{b}", regime_key(r), s.key()), dir: mtl_model(r, s, best) });
            }
        }
    }
    v
}
