//! Box validation shared by the server (to answer 422 before queueing) and the model (which
//! must not trust its caller). One function, so both reject exactly the same inputs.

use crate::labels;
use crate::model::error::InputError;
use crate::protocol::BoxInput;

/// A box that passed validation: its class id and its pixel rectangle, inclusive on both ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ValidBox {
    pub class: usize,
    pub bbox: [i64; 4],
}

/// Check `boxes` against a `width`×`height` frame and the model's `node_classes`.
///
/// Rules, in the order they are checked: at least one box; at most `max_boxes`; per box a label
/// known to `labels::node_class` and to the model, finite coordinates, `xmin < xmax` and
/// `ymin < ymax` (a zero-width box is an error), inside `[0, w-1] × [0, h-1]`; tissue boxes
/// before instrument boxes (SPEC §9.30: the graph readout assumes it) and at least one tissue box.
/// Coordinates are rounded to the nearest pixel after the range checks.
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
        let [x0, y0, x1, y1] = b.bbox;
        if !b.bbox.iter().all(|v| v.is_finite()) {
            return Err(InputError::NonFinite { index, bbox: b.bbox });
        }
        if !(x0 < x1 && y0 < y1) {
            return Err(InputError::EmptyBox { index, bbox: b.bbox });
        }
        let (max_x, max_y) = (f64::from(width) - 1.0, f64::from(height) - 1.0);
        if x0 < 0.0 || y0 < 0.0 || x1 > max_x || y1 > max_y {
            return Err(InputError::OutsideFrame { index, bbox: b.bbox, width, height });
        }
        let bbox = [x0.round() as i64, y0.round() as i64, x1.round() as i64, y1.round() as i64];
        if !(bbox[0] < bbox[2] && bbox[1] < bbox[3]) {
            // e.g. [3.2, 0, 3.4, 9]: non-empty as floats but no full pixel wide.
            return Err(InputError::EmptyBox { index, bbox: b.bbox });
        }
        if class == labels::TISSUE {
            if seen_instrument {
                return Err(InputError::TissueNotFirst { index });
            }
        } else {
            seen_instrument = true;
        }
        out.push(ValidBox { class, bbox });
    }
    if out[0].class != labels::TISSUE {
        return Err(InputError::NoTissue);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn classes() -> Vec<String> {
        labels::NODE_CLASSES.iter().map(|s| s.to_string()).collect()
    }
    fn b(label: &str, bbox: [f64; 4]) -> BoxInput {
        BoxInput { label: label.into(), bbox }
    }
    fn check(boxes: &[BoxInput]) -> Result<Vec<ValidBox>, InputError> {
        validate_boxes(boxes, 100, 50, &classes(), 4)
    }

    #[test]
    fn accepts_tissue_then_instruments() {
        let v = check(&[b("Tissue", [0.0, 0.0, 99.0, 49.0]), b("bipolar forceps", [10.4, 5.0, 20.6, 9.0])]).unwrap();
        assert_eq!(v, vec![ValidBox { class: 0, bbox: [0, 0, 99, 49] }, ValidBox { class: 1, bbox: [10, 5, 21, 9] }]);
    }

    #[test]
    fn rejects_each_rule_with_its_field() {
        let t = b("kidney", [0.0, 0.0, 10.0, 10.0]);
        assert_eq!(check(&[]), Err(InputError::NoBoxes));
        let five = vec![t.clone(); 5];
        assert_eq!(check(&five), Err(InputError::TooManyBoxes { count: 5, max: 4 }));
        let e = check(&[t.clone(), b("scalpel", [0.0, 0.0, 1.0, 1.0])]).unwrap_err();
        assert_eq!(e.field(), "boxes[1].label");
        let e = check(&[t.clone(), b("suction", [0.0, f64::NAN, 1.0, 1.0])]).unwrap_err();
        assert!(matches!(e, InputError::NonFinite { index: 1, .. }));
        let e = check(&[b("kidney", [5.0, 0.0, 5.0, 10.0])]).unwrap_err();
        assert!(matches!(e, InputError::EmptyBox { index: 0, .. }), "zero width is an error");
        let e = check(&[b("kidney", [9.0, 0.0, 5.0, 10.0])]).unwrap_err();
        assert!(matches!(e, InputError::EmptyBox { .. }), "inverted");
        let e = check(&[b("kidney", [3.2, 0.0, 3.4, 10.0])]).unwrap_err();
        assert!(matches!(e, InputError::EmptyBox { .. }), "less than a pixel");
        let e = check(&[b("kidney", [0.0, 0.0, 100.0, 10.0])]).unwrap_err();
        assert!(matches!(e, InputError::OutsideFrame { width: 100, height: 50, .. }), "x = w is outside");
        let e = check(&[b("kidney", [-1.0, 0.0, 10.0, 10.0])]).unwrap_err();
        assert!(matches!(e, InputError::OutsideFrame { .. }));
        assert_eq!(check(&[b("suction", [0.0, 0.0, 5.0, 5.0])]), Err(InputError::NoTissue));
        assert_eq!(check(&[t.clone(), b("suction", [0.0, 0.0, 5.0, 5.0]), t]), Err(InputError::TissueNotFirst { index: 2 }));
    }

    #[test]
    fn labels_beyond_the_models_classes_are_unknown() {
        let few: Vec<String> = classes()[..9].to_vec();
        let e = validate_boxes(&[b("kidney", [0.0, 0.0, 5.0, 5.0]), b("maryland_dissector", [0.0, 0.0, 5.0, 5.0])], 10, 10, &few, 8);
        assert!(matches!(e, Err(InputError::UnknownLabel { index: 1, .. })));
    }
}
