//! A folder of frames with their boxes, for `surgscene stream`: the images of an EndoVis18/TORS
//! sequence (or any folder of PNG/JPEG/PPM files), boxes from the per-frame annotation XML (read
//! with the dataset reader) or from a `BOXES.json` per frame. Boxes are all read and checked
//! before the first frame goes out; images are read one at a time as they are sent.

use std::path::{Path, PathBuf};

use super::stream::{ClientError, OutgoingFrame};
use crate::data::xml::read_frame_xml;
use crate::labels;
use crate::protocol::BoxInput;

/// Where a frame's boxes come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BoxesFrom {
    /// `<stem>.xml` next to the image or in the sibling `xml/` folder (EndoVis18/TORS layout).
    Xml,
    /// `<stem>.json` (`[{"label", "box"}, …]`) next to the image or in a sibling `boxes/` folder.
    Json,
}

/// One frame of the folder.
#[derive(Debug, Clone)]
pub struct FrameFile {
    pub name: String,
    pub image_path: PathBuf,
    pub boxes: Vec<BoxInput>,
}

/// The image folder of `dir`: a sequence folder (`seq_1/`, `1/`) means its `left_frames/` or
/// `resized_frames/`.
pub fn image_dir(dir: &Path) -> PathBuf {
    for sub in ["left_frames", "resized_frames"] {
        if dir.join(sub).is_dir() {
            return dir.join(sub);
        }
    }
    dir.to_path_buf()
}

/// Every PNG/JPEG/PPM of the folder in name order, each with its boxes. `from: None` takes the XML
/// when there is one, else the JSON.
pub fn list_frames(dir: &Path, from: Option<BoxesFrom>) -> Result<Vec<FrameFile>, ClientError> {
    let images_dir = image_dir(dir);
    let entries = std::fs::read_dir(&images_dir).map_err(|e| ClientError::Frame(format!("{}: cannot list the folder: {e}", images_dir.display())))?;
    let mut images: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().and_then(|x| x.to_str()).is_some_and(|x| matches!(x.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg" | "ppm")))
        .collect();
    images.sort();
    if images.is_empty() {
        // A dataset root holds sequence folders: name one.
        let hint = match crate::data::endovis::sequence_dirs(&images_dir) {
            Ok(seqs) if !seqs.is_empty() => format!(" (it holds sequences: pass one, e.g. {})", seqs[0].path.display()),
            _ => String::new(),
        };
        return Err(ClientError::Frame(format!("{}: no .png/.jpg/.ppm frames in this folder{hint}", images_dir.display())));
    }
    images
        .into_iter()
        .map(|image_path| {
            let stem = image_path.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
            let boxes = boxes_for(&images_dir, &stem, from)?;
            let name = image_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            Ok(FrameFile { name, image_path, boxes })
        })
        .collect()
}

fn candidates(images_dir: &Path, stem: &str, from: BoxesFrom) -> Vec<PathBuf> {
    let (ext, sibling) = match from {
        BoxesFrom::Xml => ("xml", "xml"),
        BoxesFrom::Json => ("json", "boxes"),
    };
    let file = format!("{stem}.{ext}");
    let mut c = vec![images_dir.join(&file)];
    if let Some(parent) = images_dir.parent() {
        c.push(parent.join(sibling).join(&file));
    }
    c
}

fn boxes_for(images_dir: &Path, stem: &str, from: Option<BoxesFrom>) -> Result<Vec<BoxInput>, ClientError> {
    let kinds: &[BoxesFrom] = match &from {
        Some(k) => std::slice::from_ref(k),
        None => &[BoxesFrom::Xml, BoxesFrom::Json],
    };
    let mut looked = Vec::new();
    for &kind in kinds {
        for path in candidates(images_dir, stem, kind) {
            if path.is_file() {
                return match kind {
                    BoxesFrom::Xml => xml_boxes(&path),
                    BoxesFrom::Json => crate::cli::infer::read_boxes(&path).map_err(|e| ClientError::Frame(format!("{e:#}"))),
                };
            }
            looked.push(path.display().to_string());
        }
    }
    Err(ClientError::Frame(format!("frame {stem}: no boxes file (looked for {})", looked.join(", "))))
}

/// The annotation XML's objects as request boxes (class names as the server spells them).
fn xml_boxes(path: &Path) -> Result<Vec<BoxInput>, ClientError> {
    let xml = read_frame_xml(path).map_err(|errs| {
        let msgs: Vec<String> = errs.iter().map(|e| e.to_string()).collect();
        ClientError::Frame(msgs.join("; "))
    })?;
    Ok(xml
        .objects
        .iter()
        .map(|o| BoxInput { label: labels::NODE_CLASSES[o.class].to_string(), bbox: o.bbox.map(|v| v as f64) })
        .collect())
}

/// Read a frame's image for sending.
pub async fn load(frame: &FrameFile) -> Result<OutgoingFrame, ClientError> {
    let image = tokio::fs::read(&frame.image_path)
        .await
        .map_err(|e| ClientError::Frame(format!("{}: cannot read: {e}", frame.image_path.display())))?;
    Ok(OutgoingFrame { name: frame.name.clone(), image, boxes: frame.boxes.clone() })
}
