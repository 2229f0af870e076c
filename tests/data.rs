//! Dataset layer end to end: synthetic data written, read back and checked; malformed
//! annotation files each give their own typed error naming the file; split presets; vocab.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use surgscene::data::endovis::Dataset;
use surgscene::data::error::{DataError, Problem};
use surgscene::data::splits::Split;
use surgscene::data::synth::{
    paper_sequences, render_sequence, write_dataset, Domain, ImageFormat, SequenceRenderer,
    SynthConfig,
};
use surgscene::data::vocab::{Vocab, BOS, EOS, PAPER_VOCAB, UNK};
use surgscene::labels;

fn small(domain: Domain, seed: u64) -> SynthConfig {
    SynthConfig {
        width: 160,
        height: 128,
        ..SynthConfig::new(domain, seed)
    }
}

#[test]
fn synth_write_open_check_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(Domain::Source, 11);
    let summary = write_dataset(&cfg, dir.path(), &[1, 2], 6).unwrap();
    assert_eq!(summary.frames, 12);
    assert!(Dataset::check(dir.path(), &Split::all()).is_empty());
    let ds = Dataset::open(dir.path(), &Split::all()).unwrap();
    assert_eq!(ds.frames.len(), 12);
    assert_eq!(ds.sequences(), vec![1, 2]);
    for seq in [1u32, 2] {
        let generated: Vec<_> = render_sequence(&cfg, seq, 6).collect();
        let read: Vec<_> = ds.frames.iter().filter(|f| f.seq == seq).collect();
        assert_eq!(read.len(), 6);
        for (g, r) in generated.iter().zip(&read) {
            assert_eq!((r.width, r.height), (160, 128));
            assert_eq!(r.objects, g.objects, "{}", r.image_path.display());
            assert_eq!(r.caption.as_deref(), Some(g.caption.as_str()));
            assert!(r
                .image_path
                .starts_with(dir.path().join(format!("seq_{seq}/left_frames"))));
        }
        // PNG is lossless: the file holds exactly the generated pixels.
        let decoded = image::open(&read[3].image_path).unwrap().to_rgb8();
        assert!(
            decoded == generated[3].image,
            "PNG pixels differ from the generated frame"
        );
    }
    assert_eq!(
        summary.instrument_boxes,
        ds.frames.iter().map(|f| f.objects.len() - 1).sum::<usize>()
    );
}

#[test]
fn jpeg_output_is_readable() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        format: ImageFormat::Jpeg { quality: 85 },
        ..small(Domain::Target, 2)
    };
    write_dataset(&cfg, dir.path(), &[3], 2).unwrap();
    let ds = Dataset::open(dir.path(), &Split::all()).unwrap();
    assert_eq!(ds.frames.len(), 2);
    assert!(ds.frames[0]
        .image_path
        .ends_with("3/resized_frames/frame000.jpg"));
    assert_eq!((ds.frames[0].width, ds.frames[0].height), (160, 128));
}

#[test]
fn deterministic_for_a_seed_and_prefix_stable() {
    let cfg = small(Domain::Source, 5);
    let a: Vec<_> = render_sequence(&cfg, 4, 8).collect();
    let b: Vec<_> = render_sequence(&cfg, 4, 8).collect();
    let prefix: Vec<_> = render_sequence(&cfg, 4, 3).collect();
    // Scripting a much longer sequence must not change the early frames (e.g. no blood pool
    // for a segment the short script never reaches).
    for seq in 1..=8 {
        let short = SequenceRenderer::new(&cfg, seq, 6);
        let long = SequenceRenderer::new(&cfg, seq, 400);
        for t in [0, 5] {
            let (s, l) = (short.frame(t), long.frame(t));
            assert!(s.image == l.image, "seq {seq} frame {t}: images differ");
            assert_eq!(s.objects, l.objects);
        }
    }
    for (x, y) in a.iter().zip(&b) {
        assert!(x.image == y.image, "same seed, different image");
        assert_eq!(x.objects, y.objects);
        assert_eq!(x.caption, y.caption);
    }
    for (x, y) in prefix.iter().zip(&a) {
        assert!(
            x.image == y.image,
            "a shorter sequence is a prefix of a longer one"
        );
    }
    let other: Vec<_> = render_sequence(&small(Domain::Source, 6), 4, 1).collect();
    assert!(other[0].image != a[0].image);
    let other_seq: Vec<_> = render_sequence(&cfg, 5, 1).collect();
    assert!(other_seq[0].image != a[0].image);
}

/// Many frames of both domains: label sets, caption vocabulary, box validity, temporal coherence.
#[test]
fn generated_labels_captions_and_motion_are_plausible() {
    let paper: HashSet<&str> = PAPER_VOCAB.iter().copied().collect();
    let td_kinds: HashSet<usize> = [0, 2, 6, 7, 10].into_iter().collect();
    for domain in [Domain::Source, Domain::Target] {
        let cfg = SynthConfig {
            width: 128,
            height: 104,
            ..SynthConfig::new(domain, 21)
        };
        let mut interactions = HashSet::new();
        for seq in 1..=4 {
            let frames: Vec<_> = render_sequence(&cfg, seq, 40).collect();
            let mut runs = Vec::new();
            let mut last: Option<(usize, usize)> = None;
            let mut run = 0;
            for (t, f) in frames.iter().enumerate() {
                assert!(f.objects[0].is_tissue(), "tissue first");
                assert!(f.objects[1..].iter().all(|o| !o.is_tissue()));
                for o in &f.objects {
                    let [x0, y0, x1, y1] = o.bbox;
                    assert!(
                        0 <= x0 && x0 < x1 && x1 < 128 && 0 <= y0 && y0 < y1 && y1 < 104,
                        "{o:?}"
                    );
                }
                for o in &f.objects[1..] {
                    match domain {
                        Domain::Source => assert!(labels::SOURCE_INSTRUMENTS.contains(&o.class)),
                        Domain::Target => {
                            assert!(labels::TARGET_INSTRUMENTS.contains(&o.class));
                            assert!(td_kinds.contains(&o.interaction), "{o:?}");
                        }
                    }
                    interactions.insert(o.interaction);
                }
                for tok in surgscene::data::vocab::tokenize(&f.caption) {
                    assert!(
                        paper.contains(tok.as_str()),
                        "{tok:?} of {:?} not in the 41-token vocab",
                        f.caption
                    );
                }
                assert_eq!(f.caption.is_empty(), f.objects.len() == 1);
                // Track the first instrument's interaction run and box motion.
                if let (Some(o), Some(prev)) =
                    (f.objects.get(1), t.checked_sub(1).map(|p| &frames[p]))
                {
                    if let Some(p) = prev.objects.iter().find(|q| q.class == o.class) {
                        let shift = (o.bbox[0] - p.bbox[0])
                            .abs()
                            .max((o.bbox[1] - p.bbox[1]).abs());
                        let edge = o.bbox[2] >= 127
                            || o.bbox[3] >= 103
                            || o.bbox[0] == 0
                            || o.bbox[1] == 0;
                        assert!(
                            shift <= 24 || edge,
                            "box jumped by {shift}px between frames {} and {t}",
                            t - 1
                        );
                    }
                }
                let key = f.objects.get(1).map(|o| (o.class, o.interaction));
                if key == last {
                    run += 1;
                } else {
                    if run > 0 {
                        runs.push(run);
                    }
                    run = 1;
                    last = key;
                }
            }
            runs.push(run);
            let mean = runs.iter().sum::<usize>() as f32 / runs.len() as f32;
            assert!(
                mean >= 8.0,
                "interactions should last many frames, runs {runs:?}"
            );
        }
        assert!(interactions.len() >= 3, "{domain}: {interactions:?}");
    }
}

/// Write one valid synthetic frame into `root/seq_<seq>` and return (xml path, xml text).
fn one_frame(root: &Path, seq: u32) -> (PathBuf, String) {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(&small(Domain::Source, 1), tmp.path(), &[seq], 1).unwrap();
    let src = tmp.path().join(format!("seq_{seq}"));
    let dst = root.join(format!("seq_{seq}"));
    for sub in ["left_frames", "xml"] {
        std::fs::create_dir_all(dst.join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dst.join(sub).join(e.file_name())).unwrap();
        }
    }
    let xml = dst.join("xml/frame000.xml");
    let text = std::fs::read_to_string(&xml).unwrap();
    (xml, text)
}

const TISSUE: &str = "<objects><name>kidney</name><bndbox><xmin>0</xmin><ymin>0</ymin><xmax>150</xmax><ymax>120</ymax></bndbox><interaction>Idle</interaction></objects>";

fn obj(name: &str, b: [i64; 4], interaction: &str) -> String {
    format!(
        "<objects><name>{name}</name><bndbox><xmin>{}</xmin><ymin>{}</ymin><xmax>{}</xmax><ymax>{}</ymax></bndbox><interaction>{interaction}</interaction></objects>",
        b[0], b[1], b[2], b[3]
    )
}

#[test]
fn each_malformed_file_gives_its_specific_error_naming_the_file() {
    let root = tempfile::tempdir().unwrap();
    let good = obj("bipolar_forceps", [10, 10, 50, 60], "Grasping");
    type Case = (u32, String, Box<dyn Fn(&Problem) -> bool>, &'static str);
    let cases: Vec<Case> = vec![
        (1, format!("<a>{TISSUE}<objects><name>suction</name><interaction>Idle</interaction></objects></a>"), Box::new(|p| *p == Problem::MissingBox), "objects[1]/bndbox"),
        (2, format!("<a>{TISSUE}{}</a>", obj("scalpel", [1, 1, 5, 5], "Idle")), Box::new(|p| *p == Problem::UnknownClass("scalpel".into())), "objects[1]/name"),
        (3, format!("<a>{TISSUE}{}</a>", obj("suction", [1, 1, 5, 5], "Juggling")), Box::new(|p| *p == Problem::UnknownInteraction("Juggling".into())), "objects[1]/interaction"),
        (4, format!("<a>{good}{TISSUE}</a>"), Box::new(|p| *p == Problem::TissueNotFirst), "objects[1]"),
        (5, format!("<a>{TISSUE}{}</a>", obj("suction", [5, 5, 5, 9], "Idle")), Box::new(|p| matches!(p, Problem::ZeroAreaBox(_))), "objects[1]/bndbox"),
        (6, format!("<a>{TISSUE}{}</a>", obj("suction", [9, 5, 4, 9], "Idle")), Box::new(|p| matches!(p, Problem::InvertedBox(_))), "objects[1]/bndbox"),
        (7, format!("<a>{TISSUE}{}</a>", obj("suction", [100, 5, 160, 9], "Idle")), Box::new(|p| matches!(p, Problem::BoxOutsideImage { width: 160, height: 128, .. })), "objects[1]/bndbox"),
        (9, "<a><objects><name>kidney</name></a>".to_string(), Box::new(|p| matches!(p, Problem::MalformedXml(_))), "document"),
        (10, format!("<a>{TISSUE}{}</a>", obj("suction", [1, 1, 5, 5], "Idle").replace("<xmax>5</xmax>", "<xmax>5.5</xmax>")), Box::new(|p| *p == Problem::NotAnInteger("5.5".into())), "objects[1]/bndbox/xmax"),
        (11, format!("<a>{good}</a>"), Box::new(|p| *p == Problem::NoTissue), "objects"),
    ];
    let mut files = Vec::new();
    for (seq, text, _, _) in &cases {
        let (xml, _) = one_frame(root.path(), *seq);
        std::fs::write(&xml, text).unwrap();
        files.push(xml);
    }
    // Unreadable image and missing image.
    one_frame(root.path(), 12);
    let img_u = root.path().join("seq_12/left_frames/frame000.png");
    std::fs::write(&img_u, b"not a png").unwrap();
    let (xml_m, _) = one_frame(root.path(), 13);
    std::fs::remove_file(root.path().join("seq_13/left_frames/frame000.png")).unwrap();
    // An underscore in the frame name.
    let (xml_n, _) = one_frame(root.path(), 14);
    std::fs::rename(&xml_n, root.path().join("seq_14/xml/frame_000.xml")).unwrap();
    std::fs::rename(
        root.path().join("seq_14/left_frames/frame000.png"),
        root.path().join("seq_14/left_frames/frame_000.png"),
    )
    .unwrap();

    let problems = Dataset::check(root.path(), &Split::all());
    let msgs: Vec<String> = problems.iter().map(|e| e.to_string()).collect();
    for (i, (seq, _, is_expected, element)) in cases.iter().enumerate() {
        let hit = problems.iter().find(|e| {
            matches!(e, DataError::Invalid { file, element: el, problem }
            if file == &files[i] && el == element && is_expected(problem))
        });
        assert!(
            hit.is_some(),
            "case seq {seq}: no matching error in {msgs:#?}"
        );
        let m = hit.unwrap().to_string();
        assert!(
            m.contains(&files[i].display().to_string()) && m.contains(element),
            "{m}"
        );
        // open() fails on exactly that file when only that sequence is asked for.
        let only = Dataset::open(root.path(), &Split::custom(vec![*seq])).unwrap_err();
        assert!(
            only.to_string().contains(&files[i].display().to_string()),
            "{only}"
        );
    }
    assert!(problems.iter().any(|e| matches!(e, DataError::Invalid { file, problem: Problem::UnreadableImage(_), .. } if file == &img_u)));
    assert!(problems.iter().any(|e| matches!(e, DataError::Invalid { file, problem: Problem::MissingImage, .. } if file == &xml_m)));
    assert!(problems.iter().any(|e| matches!(
        e,
        DataError::Invalid {
            problem: Problem::UnderscoreInName,
            ..
        }
    )));
    assert_eq!(problems.len(), cases.len() + 3, "{msgs:#?}");
}

#[test]
fn split_presets_on_paper_numbering_for_both_layouts() {
    let root = tempfile::tempdir().unwrap();
    let sd = paper_sequences(Domain::Source);
    assert_eq!(sd.len(), 14);
    write_dataset(
        &SynthConfig {
            width: 64,
            height: 48,
            ..SynthConfig::new(Domain::Source, 3)
        },
        &root.path().join("sd"),
        &sd,
        1,
    )
    .unwrap();
    let td = paper_sequences(Domain::Target);
    assert_eq!(td, (1..=23).collect::<Vec<_>>());
    write_dataset(
        &SynthConfig {
            width: 64,
            height: 48,
            ..SynthConfig::new(Domain::Target, 3)
        },
        &root.path().join("td"),
        &td,
        1,
    )
    .unwrap();
    assert!(
        root.path()
            .join("td/17/resized_frames/frame000.png")
            .is_file(),
        "TORS layout"
    );
    assert!(root.path().join("td/17/xml/frame000.xml").is_file());
    let count = |sub: &str, split: &str| {
        Dataset::open(&root.path().join(sub), &Split::parse(split).unwrap())
            .unwrap()
            .sequences()
    };
    assert_eq!(
        count("sd", "sd-train"),
        vec![2, 3, 4, 6, 7, 9, 10, 11, 12, 14, 15]
    );
    assert_eq!(count("sd", "sd-val"), vec![1, 5, 16]);
    assert_eq!(
        count("td", "td-train"),
        vec![14, 15, 16, 17, 18, 19, 21, 22]
    );
    assert_eq!(
        count("td", "td-val"),
        vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 20, 23]
    );
    assert_eq!(count("td", "seq:1,5,16"), vec![1, 5, 16]);
    assert_eq!(count("td", "all").len(), 23);
    let ds = Dataset::open(&root.path().join("td"), &Split::parse("td-train").unwrap()).unwrap();
    assert!(ds.frames.iter().all(|f| f
        .objects
        .iter()
        .skip(1)
        .all(|o| labels::TARGET_INSTRUMENTS.contains(&o.class))));
    // A split naming a sequence the data lacks is an error that says which.
    match Dataset::open(&root.path().join("sd"), &Split::parse("td-val").unwrap()) {
        Err(DataError::MissingSequence { seq, .. }) => assert_eq!(seq, 8),
        other => panic!("{other:?}"),
    }
}

#[test]
fn vocab_from_synthetic_captions_is_within_the_paper_vocab() {
    let mut captions = Vec::new();
    for domain in [Domain::Source, Domain::Target] {
        for seq in 1..=3 {
            captions.extend(
                render_sequence(
                    &SynthConfig {
                        width: 96,
                        height: 80,
                        ..SynthConfig::new(domain, 8)
                    },
                    seq,
                    10,
                )
                .map(|f| f.caption),
            );
        }
    }
    let v = Vocab::build(captions.iter().map(String::as_str), 2);
    assert_eq!(&v.itos[..4], ["<unk>", "<pad>", "<bos>", "<eos>"]);
    assert!(
        v.itos.iter().all(|t| PAPER_VOCAB.contains(&t.as_str())),
        "{:?}",
        v.itos
    );
    let ids = v.encode(&captions[0]);
    assert_eq!((ids[0], *ids.last().unwrap()), (BOS, EOS));
    let paper = Vocab::from_itos(PAPER_VOCAB.iter().map(|s| s.to_string()).collect());
    for c in &captions {
        assert!(!paper.encode(c).contains(&UNK), "{c}");
        assert_eq!(paper.decode(&paper.encode(c)), *c.replace(',', "").as_str());
    }
}

#[test]
fn data_check_cli_lists_problems_and_fails() {
    let root = tempfile::tempdir().unwrap();
    let (xml, _) = one_frame(root.path(), 1);
    std::fs::write(
        &xml,
        format!("<a>{TISSUE}{}</a>", obj("scalpel", [1, 1, 5, 5], "Dancing")),
    )
    .unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["data", "check"])
        .arg(root.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("unknown class \"scalpel\"")
            && text.contains("unknown interaction \"Dancing\""),
        "{text}"
    );
    let ok = tempfile::tempdir().unwrap();
    one_frame(ok.path(), 2);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["data", "stats", "--json"])
        .arg(ok.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v[0]["frames"], 1);
    assert_eq!(v[0]["classes"]["kidney"], 1);
}
