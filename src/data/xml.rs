//! The per-frame annotation XML of SPEC §6.3: read into [`FrameXml`], written from it.
//!
//! The file is tiny, so it is read into a small element tree first and then walked; that
//! keeps every check able to name the element path (`objects[2]/bndbox/xmin`) it complains about.

use super::endovis::Annotation;
use super::error::{DataError, Problem};
use crate::labels;
use quick_xml::events::Event;
use quick_xml::Reader;
use std::fmt::Write as _;
use std::path::Path;

/// One annotation file, validated against the label tables (not yet against the image size).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameXml {
    pub objects: Vec<Annotation>,
    pub caption: Option<String>,
}

/// A parsed XML element: just what the annotation format needs.
#[derive(Debug, Default)]
struct Element {
    name: String,
    text: String,
    children: Vec<Element>,
}

impl Element {
    fn child(&self, name: &str) -> Option<&Element> {
        self.children.iter().find(|c| c.name == name)
    }
}

/// Read and validate one annotation file. Returns every problem found in it (not only the first).
pub fn read_frame_xml(path: &Path) -> Result<FrameXml, Vec<DataError>> {
    let text = std::fs::read_to_string(path).map_err(|e| vec![DataError::io(path, e)])?;
    parse_frame_xml(&text, path)
}

/// Parse annotation text; `path` is only used to name the file in errors.
pub fn parse_frame_xml(text: &str, path: &Path) -> Result<FrameXml, Vec<DataError>> {
    let root = parse_tree(text).map_err(|m| {
        vec![DataError::invalid(
            path,
            "document",
            Problem::MalformedXml(m),
        )]
    })?;
    let mut problems = Vec::new();
    let mut objects = Vec::new();
    let mut seen_instrument = false;
    let mut seen_tissue = false;
    for (i, obj) in root
        .children
        .iter()
        .filter(|c| c.name == "objects")
        .enumerate()
    {
        let at = |sub: &str| {
            if sub.is_empty() {
                format!("objects[{i}]")
            } else {
                format!("objects[{i}]/{sub}")
            }
        };
        let class = match obj.child("name") {
            None => {
                problems.push(DataError::invalid(
                    path,
                    at("name"),
                    Problem::MissingElement,
                ));
                None
            }
            Some(n) => match labels::node_class(&n.text) {
                Some(c) => Some(c),
                None => {
                    problems.push(DataError::invalid(
                        path,
                        at("name"),
                        Problem::UnknownClass(n.text.trim().to_string()),
                    ));
                    None
                }
            },
        };
        if let Some(c) = class {
            if c == labels::TISSUE {
                seen_tissue = true;
                if seen_instrument {
                    problems.push(DataError::invalid(path, at(""), Problem::TissueNotFirst));
                }
            } else {
                seen_instrument = true;
            }
        }
        // Tissue objects carry no interaction of their own; an absent one means Idle.
        let interaction = match obj.child("interaction") {
            None if class == Some(labels::TISSUE) => Some(0),
            None => {
                problems.push(DataError::invalid(
                    path,
                    at("interaction"),
                    Problem::MissingElement,
                ));
                None
            }
            Some(n) => match labels::interaction_class(&n.text) {
                Some(k) => Some(k),
                None => {
                    let p = Problem::UnknownInteraction(n.text.trim().to_string());
                    problems.push(DataError::invalid(path, at("interaction"), p));
                    None
                }
            },
        };
        let bbox = match obj.child("bndbox") {
            None => {
                problems.push(DataError::invalid(path, at("bndbox"), Problem::MissingBox));
                None
            }
            Some(b) => read_box(b, path, &at, &mut problems),
        };
        if let (Some(class), Some(interaction), Some(bbox)) = (class, interaction, bbox) {
            objects.push(Annotation {
                class,
                bbox,
                interaction,
            });
        }
    }
    if root.children.iter().all(|c| c.name != "objects") {
        problems.push(DataError::invalid(path, "objects", Problem::NoObjects));
    } else if !seen_tissue && problems.is_empty() {
        problems.push(DataError::invalid(path, "objects", Problem::NoTissue));
    }
    let caption = root
        .child("caption")
        .map(|c| c.text.trim().to_string())
        .filter(|c| !c.is_empty());
    if problems.is_empty() {
        Ok(FrameXml { objects, caption })
    } else {
        Err(problems)
    }
}

fn read_box(
    b: &Element,
    path: &Path,
    at: &dyn Fn(&str) -> String,
    problems: &mut Vec<DataError>,
) -> Option<[i64; 4]> {
    let mut out = [0i64; 4];
    let mut ok = true;
    for (k, name) in ["xmin", "ymin", "xmax", "ymax"].iter().enumerate() {
        let el = format!("bndbox/{name}");
        match b.child(name) {
            None => {
                problems.push(DataError::invalid(path, at(&el), Problem::MissingElement));
                ok = false;
            }
            Some(v) => match v.text.trim().parse::<i64>() {
                Ok(x) => out[k] = x,
                Err(_) => {
                    problems.push(DataError::invalid(
                        path,
                        at(&el),
                        Problem::NotAnInteger(v.text.trim().to_string()),
                    ));
                    ok = false;
                }
            },
        }
    }
    if !ok {
        return None;
    }
    let [x0, y0, x1, y1] = out;
    if x0 > x1 || y0 > y1 {
        problems.push(DataError::invalid(
            path,
            at("bndbox"),
            Problem::InvertedBox(out),
        ));
        None
    } else if x0 == x1 || y0 == y1 {
        problems.push(DataError::invalid(
            path,
            at("bndbox"),
            Problem::ZeroAreaBox(out),
        ));
        None
    } else {
        Some(out)
    }
}

fn parse_tree(text: &str) -> Result<Element, String> {
    let mut reader = Reader::from_str(text);
    reader.config_mut().check_end_names = true;
    let mut stack: Vec<Element> = vec![Element::default()];
    loop {
        let pos = reader.buffer_position();
        let ev = reader
            .read_event()
            .map_err(|e| format!("at byte {pos}: {e}"))?;
        match ev {
            Event::Start(s) => {
                let name = String::from_utf8_lossy(s.local_name().as_ref()).into_owned();
                stack.push(Element {
                    name,
                    ..Default::default()
                });
            }
            Event::Empty(s) => {
                let name = String::from_utf8_lossy(s.local_name().as_ref()).into_owned();
                let top = stack.last_mut().expect("stack never empty");
                top.children.push(Element {
                    name,
                    ..Default::default()
                });
            }
            Event::End(_) => {
                let el = stack.pop().expect("checked end names");
                match stack.last_mut() {
                    Some(parent) => parent.children.push(el),
                    None => return Err("unbalanced end tag".into()),
                }
            }
            Event::Text(t) => {
                let s = t.decode().map_err(|e| format!("at byte {pos}: {e}"))?;
                stack
                    .last_mut()
                    .expect("stack never empty")
                    .text
                    .push_str(&s);
            }
            Event::CData(t) => {
                let s = t.decode().map_err(|e| format!("at byte {pos}: {e}"))?;
                stack
                    .last_mut()
                    .expect("stack never empty")
                    .text
                    .push_str(&s);
            }
            Event::GeneralRef(r) => {
                let resolved = match r
                    .resolve_char_ref()
                    .map_err(|e| format!("at byte {pos}: {e}"))?
                {
                    Some(c) => c.to_string(),
                    None => {
                        let name = r.decode().map_err(|e| format!("at byte {pos}: {e}"))?;
                        quick_xml::escape::resolve_predefined_entity(&name)
                            .ok_or_else(|| format!("at byte {pos}: unknown entity &{name};"))?
                            .to_string()
                    }
                };
                stack
                    .last_mut()
                    .expect("stack never empty")
                    .text
                    .push_str(&resolved);
            }
            Event::Eof => break,
            _ => {}
        }
    }
    if stack.len() != 1 {
        return Err(format!(
            "unexpected end of file inside <{}>",
            stack.last().map(|e| e.name.as_str()).unwrap_or("")
        ));
    }
    let mut doc = stack.pop().expect("one element");
    match doc.children.len() {
        1 => Ok(doc.children.pop().expect("one root")),
        0 => Err("no root element".into()),
        n => Err(format!("{n} root elements, expected one")),
    }
}

/// Write an annotation file in the layout the reader expects (`<annotation>` root,
/// `<filename>`, `<size>`, `<caption>`, then one `<objects>` per box, tissue first).
pub fn frame_xml_string(
    filename: &str,
    width: u32,
    height: u32,
    objects: &[Annotation],
    caption: Option<&str>,
) -> String {
    let esc = |s: &str| quick_xml::escape::escape(s).into_owned();
    let mut s = String::with_capacity(256 + 200 * objects.len());
    s.push_str("<annotation>\n");
    let _ = writeln!(s, "  <filename>{}</filename>", esc(filename));
    let _ = writeln!(
        s,
        "  <size><width>{width}</width><height>{height}</height><depth>3</depth></size>"
    );
    if let Some(c) = caption {
        let _ = writeln!(s, "  <caption>{}</caption>", esc(c));
    }
    for o in objects {
        let [x0, y0, x1, y1] = o.bbox;
        s.push_str("  <objects>\n");
        let _ = writeln!(s, "    <name>{}</name>", labels::NODE_CLASSES[o.class]);
        let _ = writeln!(
            s,
            "    <bndbox><xmin>{x0}</xmin><ymin>{y0}</ymin><xmax>{x1}</xmax><ymax>{y1}</ymax></bndbox>"
        );
        let _ = writeln!(
            s,
            "    <interaction>{}</interaction>",
            labels::INTERACTIONS[o.interaction]
        );
        s.push_str("  </objects>\n");
    }
    s.push_str("</annotation>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<FrameXml, Vec<DataError>> {
        parse_frame_xml(s, Path::new("f.xml"))
    }

    #[test]
    fn writer_output_reads_back() {
        let objs = vec![
            Annotation {
                class: 0,
                bbox: [0, 0, 99, 79],
                interaction: 0,
            },
            Annotation {
                class: 4,
                bbox: [10, 20, 30, 40],
                interaction: 5,
            },
        ];
        let s = frame_xml_string(
            "frame000.png",
            100,
            80,
            &objs,
            Some("monopolar curved scissors is cutting tissue"),
        );
        let x = parse(&s).unwrap();
        assert_eq!(x.objects, objs);
        assert_eq!(
            x.caption.as_deref(),
            Some("monopolar curved scissors is cutting tissue")
        );
    }

    #[test]
    fn entities_and_tissue_without_interaction() {
        let s = "<a><caption>x &amp; y</caption><objects><name>tissue</name>\
                 <bndbox><xmin>1</xmin><ymin>1</ymin><xmax>5</xmax><ymax>5</ymax></bndbox></objects></a>";
        let x = parse(s).unwrap();
        assert_eq!(x.caption.as_deref(), Some("x & y"));
        assert_eq!(x.objects[0].interaction, 0);
    }

    #[test]
    fn collects_every_problem_of_a_file() {
        let s = "<a><objects><name>scalpel</name><interaction>Idle</interaction></objects>\
                 <objects><name>suction</name><interaction>Dancing</interaction>\
                 <bndbox><xmin>1</xmin><ymin>x</ymin><xmax>5</xmax><ymax>5</ymax></bndbox></objects></a>";
        let errs = parse(s).unwrap_err();
        let got: Vec<_> = errs.iter().map(|e| e.to_string()).collect();
        assert_eq!(errs.len(), 4, "{got:#?}");
        assert!(got[0].contains("objects[0]/name") && got[0].contains("scalpel"));
        assert!(got[1].contains("objects[0]/bndbox"));
        assert!(got[2].contains("objects[1]/interaction") && got[2].contains("Dancing"));
        assert!(got[3].contains("objects[1]/bndbox/ymin"));
    }

    #[test]
    fn malformed_xml_is_reported() {
        let errs = parse("<a><objects></a>").unwrap_err();
        assert!(
            matches!(errs[0].problem(), Some(Problem::MalformedXml(_))),
            "{errs:?}"
        );
    }
}
