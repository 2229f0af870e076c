//! Checking a frame's boxes before anything runs: one rule set for the CLI, the server and
//! the model, each failure naming the offending box (SPEC §9.8, §9.30).

use crate::labels;
use crate::model::error::InputError;
use crate::protocol::BoxInput;

/// A box that passed validation: class id and inclusive integer pixel box.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ValidBox {
    pub class: usize,
    pub bbox: [i64; 4],
}

/// Rules: at least one box and at most `max_boxes`; known labels; finite coordinates;
/// `xmin < xmax` and `ymin < ymax` (a zero width would give ln 0 in the spatial features);
/// inside `[0, w−1] × [0, h−1]`; tissue boxes first and at least one of them.
/// Coordinates are rounded to the nearest integer pixel (the XML holds integers).
pub fn validate_boxes(
    boxes: &[BoxInput],
    width: u32,
    height: u32,
    node_classes: &[String],
    max_boxes: usize,
) -> Result<Vec<ValidBox>, InputError> {
    if boxes.is_empty() {
        return Err(InputError::NoBoxes);
    }
    if boxes.len() > max_boxes {
        return Err(InputError::TooManyBoxes { count: boxes.len(), max: max_boxes });
    }
    let mut out = Vec::with_capacity(boxes.len());
    let mut seen_instrument = false;
    for (index, b) in boxes.iter().enumerate() {
        let class = labels::node_class(&b.label)
            .filter(|&c| c < node_classes.len())
            .ok_or_else(|| InputError::UnknownLabel { index, label: b.label.clone() })?;
        if b.bbox.iter().any(|v| !v.is_finite()) {
            return Err(InputError::NonFinite { index, bbox: b.bbox });
        }
        let r = b.bbox.map(|v| v.round() as i64);
        if r[0] >= r[2] || r[1] >= r[3] {
            return Err(InputError::EmptyBox { index, bbox: b.bbox });
        }
        if r[0] < 0 || r[1] < 0 || r[2] > width as i64 - 1 || r[3] > height as i64 - 1 {
            return Err(InputError::OutsideFrame { index, bbox: b.bbox, width, height });
        }
        if class == labels::TISSUE {
            if seen_instrument {
                return Err(InputError::TissueNotFirst { index });
            }
        } else {
            seen_instrument = true;
        }
        out.push(ValidBox { class, bbox: r });
    }
    if out[0].class != labels::TISSUE {
        return Err(InputError::NoTissue);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn b(label: &str, bbox: [f64; 4]) -> BoxInput {
        BoxInput { label: label.into(), bbox }
    }

    fn classes() -> Vec<String> {
        labels::NODE_CLASSES.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn accepts_a_good_frame() {
        let v = validate_boxes(&[b("kidney", [0., 0., 99., 79.]), b("bipolar_forceps", [10., 10., 20., 30.])], 100, 80, &classes(), 16)
            .unwrap();
        assert_eq!(v[1], ValidBox { class: 1, bbox: [10, 10, 20, 30] });
    }

    #[test]
    fn names_the_offending_box() {
        let c = classes();
        let t = b("kidney", [0., 0., 50., 50.]);
        let cases = [
            (vec![t.clone(), b("scalpel", [1., 1., 5., 5.])], "boxes[1].label"),
            (vec![t.clone(), b("suction", [f64::NAN, 1., 5., 5.])], "boxes[1].box"),
            (vec![t.clone(), b("suction", [5., 1., 5., 5.])], "boxes[1].box"),
            (vec![t.clone(), b("suction", [6., 1., 5., 5.])], "boxes[1].box"),
            (vec![t.clone(), b("suction", [1., 1., 100., 5.])], "boxes[1].box"),
            (vec![t.clone(), b("suction", [-1., 1., 5., 5.])], "boxes[1].box"),
            (vec![b("suction", [1., 1., 5., 5.])], "boxes"),
            (vec![t.clone(), b("suction", [1., 1., 5., 5.]), t.clone()], "boxes[2]"),
            (vec![], "boxes"),
        ];
        for (boxes, field) in cases {
            let e = validate_boxes(&boxes, 100, 80, &c, 16).unwrap_err();
            assert_eq!(e.field(), field, "{e}");
        }
        let many: Vec<_> = std::iter::once(t).chain((0..20).map(|_| b("suction", [1., 1., 5., 5.]))).collect();
        assert!(matches!(validate_boxes(&many, 100, 80, &c, 16), Err(InputError::TooManyBoxes { count: 21, max: 16 })));
    }
}
