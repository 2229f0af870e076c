//! The EndoVis18 / TORS folder layout of SPEC §6.3:
//! `seq_<n>/left_frames/<frame>.png|jpg` + `seq_<n>/xml/<frame>.xml` (EndoVis18), or
//! `<n>/resized_frames/<frame>.png|jpg` + `<n>/xml/<frame>.xml` (TORS). Both may sit under one root.
//!
//! Only frames with an XML are records (the STL graph loader uses every XML, SPEC §6.4);
//! images without XML are ignored. Image sizes come from the file header, not from decoding.

use super::error::{DataError, Problem};
use super::splits::Split;
use super::xml::read_frame_xml;
use crate::labels;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One box of a frame: node class (SPEC §6.1), inclusive pixel box, and the instrument's
/// interaction with the tissue (tissue objects: 0 / Idle).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Annotation {
    pub class: usize,
    /// `[xmin, ymin, xmax, ymax]`, inclusive pixel indices.
    pub bbox: [i64; 4],
    pub interaction: usize,
}

impl Annotation {
    pub fn is_tissue(&self) -> bool {
        self.class == labels::TISSUE
    }
}

/// One annotated frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub seq: u32,
    /// File stem, e.g. `frame014`.
    pub name: String,
    pub image_path: PathBuf,
    pub width: u32,
    pub height: u32,
    /// In XML order: tissue first.
    pub objects: Vec<Annotation>,
    pub caption: Option<String>,
}

#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub frames: Vec<FrameRecord>,
}

/// The two folder conventions; they differ only in the name of the frame folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `seq_<n>/left_frames`.
    EndoVis,
    /// `<n>/resized_frames`.
    Tors,
}

impl Layout {
    pub fn sequence_dir(self, seq: u32) -> String {
        match self {
            Layout::EndoVis => format!("seq_{seq}"),
            Layout::Tors => seq.to_string(),
        }
    }

    pub fn frames_dir(self) -> &'static str {
        match self {
            Layout::EndoVis => "left_frames",
            Layout::Tors => "resized_frames",
        }
    }
}

/// A sequence folder found under the root.
#[derive(Debug, Clone)]
pub struct SequenceDir {
    pub seq: u32,
    pub layout: Layout,
    pub path: PathBuf,
}

const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

impl Dataset {
    /// Open the frames of `split`, failing on the first problem. Use [`Dataset::check`] to see all.
    pub fn open(root: &Path, split: &Split) -> Result<Dataset, DataError> {
        let (frames, mut problems) = scan(root, split)?;
        if !problems.is_empty() {
            return Err(problems.swap_remove(0));
        }
        Ok(Dataset {
            root: root.to_path_buf(),
            frames,
        })
    }

    /// Every problem of the frames in `split` (empty = the data is fine).
    pub fn check(root: &Path, split: &Split) -> Vec<DataError> {
        match scan(root, split) {
            Ok((_, problems)) => problems,
            Err(e) => vec![e],
        }
    }

    /// Sorted, distinct sequence numbers of the records.
    pub fn sequences(&self) -> Vec<u32> {
        let mut s: Vec<u32> = self.frames.iter().map(|f| f.seq).collect();
        s.dedup();
        s.sort_unstable();
        s.dedup();
        s
    }
}

/// The sequence folders under `root`, sorted by number.
pub fn sequence_dirs(root: &Path) -> Result<Vec<SequenceDir>, DataError> {
    let mut out: Vec<SequenceDir> = Vec::new();
    let entries = std::fs::read_dir(root).map_err(|e| DataError::io(root, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(root, e))?;
        let path = entry.path();
        if !path.is_dir() {
            continue;
        }
        let name = entry.file_name().to_string_lossy().into_owned();
        let found = if let Some(n) = name
            .strip_prefix("seq_")
            .and_then(|n| n.parse::<u32>().ok())
        {
            Some((n, Layout::EndoVis))
        } else {
            name.parse::<u32>().ok().map(|n| (n, Layout::Tors))
        };
        let Some((seq, layout)) = found else { continue };
        if !path.join("xml").is_dir() {
            continue;
        }
        if let Some(prev) = out.iter().find(|d| d.seq == seq) {
            return Err(DataError::DuplicateSequence {
                root: root.into(),
                seq,
                first: prev.path.clone(),
                second: path,
            });
        }
        out.push(SequenceDir { seq, layout, path });
    }
    if out.is_empty() {
        return Err(DataError::NoSequences { root: root.into() });
    }
    out.sort_by_key(|d| d.seq);
    Ok(out)
}

/// Walk the split's sequences; records for the good frames, problems for the others.
fn scan(root: &Path, split: &Split) -> Result<(Vec<FrameRecord>, Vec<DataError>), DataError> {
    let dirs = sequence_dirs(root)?;
    let mut problems = Vec::new();
    if let Some(wanted) = split.sequences() {
        for &seq in wanted {
            if !dirs.iter().any(|d| d.seq == seq) {
                problems.push(DataError::MissingSequence {
                    root: root.into(),
                    split: split.name().into(),
                    seq,
                });
            }
        }
    }
    let mut frames = Vec::new();
    for dir in dirs.iter().filter(|d| split.contains(d.seq)) {
        let xml_dir = dir.path.join("xml");
        let mut xmls: Vec<PathBuf> = std::fs::read_dir(&xml_dir)
            .map_err(|e| DataError::io(&xml_dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("xml")))
            .collect();
        xmls.sort();
        for xml in xmls {
            match read_frame(dir, &xml) {
                Ok(r) => frames.push(r),
                Err(mut e) => problems.append(&mut e),
            }
        }
    }
    Ok((frames, problems))
}

fn read_frame(dir: &SequenceDir, xml: &Path) -> Result<FrameRecord, Vec<DataError>> {
    let name = xml
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut problems = Vec::new();
    if name.contains('_') {
        problems.push(DataError::invalid(
            xml,
            "file name",
            Problem::UnderscoreInName,
        ));
    }
    let frames_dir = dir.path.join(dir.layout.frames_dir());
    let image_path = IMAGE_EXTENSIONS
        .iter()
        .flat_map(|e| [e.to_string(), e.to_ascii_uppercase()])
        .map(|e| frames_dir.join(format!("{name}.{e}")))
        .find(|p| p.is_file());
    let parsed = read_frame_xml(xml);
    let size = match &image_path {
        None => {
            let expected = frames_dir.join(format!("{name}.png"));
            problems.push(DataError::invalid(
                xml,
                format!("image {}", expected.display()),
                Problem::MissingImage,
            ));
            None
        }
        Some(p) => match image::image_dimensions(p) {
            Ok(wh) => Some(wh),
            Err(e) => {
                problems.push(DataError::invalid(
                    p,
                    "image header",
                    Problem::UnreadableImage(e.to_string()),
                ));
                None
            }
        },
    };
    let parsed = match parsed {
        Ok(x) => Some(x),
        Err(mut e) => {
            problems.append(&mut e);
            None
        }
    };
    if let (Some(x), Some((w, h))) = (&parsed, size) {
        for (i, o) in x.objects.iter().enumerate() {
            let [x0, y0, x1, y1] = o.bbox;
            if x0 < 0 || y0 < 0 || x1 >= w as i64 || y1 >= h as i64 {
                let p = Problem::BoxOutsideImage {
                    bbox: o.bbox,
                    width: w,
                    height: h,
                };
                problems.push(DataError::invalid(xml, format!("objects[{i}]/bndbox"), p));
            }
        }
    }
    match (parsed, size, image_path) {
        (Some(x), Some((width, height)), Some(image_path)) if problems.is_empty() => {
            Ok(FrameRecord {
                seq: dir.seq,
                name,
                image_path,
                width,
                height,
                objects: x.objects,
                caption: x.caption,
            })
        }
        _ => Err(problems),
    }
}
