//! What each instrument looks like and what it may do.
//!
//! An instrument is a shaft entering from outside the frame, a wrist, and a class-specific tip
//! (jaws, blades, paddle, probe head, tube end) with its own shape and colours, so that a crop
//! of the tip identifies the class. Interactions are limited to what the instrument can do.

use super::raster::{Capsule, Material};
use super::Domain;
use crate::labels;

/// Interaction ids (labels::INTERACTIONS order).
pub const IDLE: usize = 0;
pub const GRASPING: usize = 1;
pub const RETRACTION: usize = 2;
pub const TISSUE_MANIPULATION: usize = 3;
pub const CUTTING: usize = 5;
pub const CAUTERIZATION: usize = 6;
pub const SUCTION: usize = 7;
pub const LOOPING: usize = 8;
pub const SUTURING: usize = 9;
pub const CLIPPING: usize = 10;
pub const STAPLE: usize = 11;
pub const ULTRASOUND_SENSING: usize = 12;

/// The interactions an instrument may show in a domain, with relative weights.
/// Tool_Manipulation (4) is not generated: its caption verb equals Tissue_Manipulation's,
/// so captions could not tell them apart. The target domain uses five kinds (SPEC §6.1 [PAPER]):
/// Idle, Retraction, Cauterization, Suction, Clipping.
pub fn allowed_interactions(class: usize, domain: Domain) -> &'static [(usize, f32)] {
    match (domain, class) {
        (Domain::Target, 6) => &[(IDLE, 1.0), (SUCTION, 2.0)],
        (Domain::Target, 7) => &[(IDLE, 1.0), (CLIPPING, 2.0)],
        (Domain::Target, 9) => &[(IDLE, 1.0), (RETRACTION, 2.0)],
        (Domain::Target, 10) => &[(IDLE, 1.0), (CAUTERIZATION, 2.0)],
        (_, 1) => &[
            (IDLE, 1.0),
            (TISSUE_MANIPULATION, 1.5),
            (CAUTERIZATION, 1.0),
            (GRASPING, 0.7),
            (LOOPING, 0.6),
        ],
        (_, 2) => &[
            (IDLE, 1.0),
            (GRASPING, 1.2),
            (RETRACTION, 1.2),
            (TISSUE_MANIPULATION, 1.0),
            (LOOPING, 0.5),
        ],
        (_, 3) => &[(IDLE, 1.0), (SUTURING, 1.5), (LOOPING, 1.0)],
        (_, 4) => &[
            (IDLE, 1.0),
            (CUTTING, 1.5),
            (CAUTERIZATION, 0.8),
            (TISSUE_MANIPULATION, 0.6),
        ],
        (_, 5) => &[(IDLE, 0.8), (ULTRASOUND_SENSING, 2.0)],
        (_, 6) => &[(IDLE, 1.0), (SUCTION, 2.0)],
        (_, 7) => &[(IDLE, 1.0), (CLIPPING, 2.0)],
        (_, 8) => &[(IDLE, 1.0), (STAPLE, 2.0)],
        (_, 9) => &[(IDLE, 1.0), (GRASPING, 1.0), (RETRACTION, 1.0)],
        (_, 10) => &[(IDLE, 1.0), (CAUTERIZATION, 2.0)],
        _ => &[(IDLE, 1.0)],
    }
}

/// Instruments a sequence of `domain` may show, with how often they appear (EndoVis18 is
/// dominated by forceps, needle driver and scissors).
pub fn instrument_pool(domain: Domain) -> &'static [(usize, f32)] {
    match domain {
        Domain::Source => &[
            (1, 3.0),
            (2, 3.0),
            (3, 2.0),
            (4, 2.5),
            (5, 0.8),
            (6, 1.0),
            (7, 0.8),
            (8, 0.6),
        ],
        Domain::Target => &[(6, 2.0), (7, 1.0), (9, 2.0), (10, 2.0)],
    }
}

/// Whether the interaction needs the tip on the tissue.
pub fn needs_contact(interaction: usize) -> bool {
    interaction != IDLE
}

/// Pose of one instrument in one frame, in frame pixels.
#[derive(Debug, Clone, Copy)]
pub struct Pose {
    pub class: usize,
    /// Where the shaft comes from (outside the frame).
    pub entry: [f32; 2],
    /// Centre of the wrist.
    pub tip: [f32; 2],
    /// Wrist articulation (radians) relative to the shaft direction.
    pub bend: f32,
    /// Jaw opening in [0, 1].
    pub open: f32,
    /// Height of the tip above the tissue, in shaft radii (0 = contact).
    pub z: f32,
    /// Highlight position across the shaft, [-1, 1] (shaft roll).
    pub roll: f32,
    /// Shaft radius in pixels.
    pub radius: f32,
}

/// One painted piece of an instrument.
pub struct Part {
    pub shape: Capsule,
    pub material: Material,
}

fn rot(v: [f32; 2], a: f32) -> [f32; 2] {
    let (s, c) = a.sin_cos();
    [v[0] * c - v[1] * s, v[0] * s + v[1] * c]
}

fn add(p: [f32; 2], v: [f32; 2], k: f32) -> [f32; 2] {
    [p[0] + v[0] * k, p[1] + v[1] * k]
}

pub fn unit(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l = (dx * dx + dy * dy).sqrt().max(1e-6);
    [dx / l, dy / l]
}

const BLACK_SHAFT: Material = Material {
    albedo: [0.07, 0.07, 0.08],
    spec: 0.55,
    shine: 12,
};
const STEEL: Material = Material {
    albedo: [0.62, 0.64, 0.68],
    spec: 0.55,
    shine: 6,
};
const DARK_STEEL: Material = Material {
    albedo: [0.36, 0.37, 0.40],
    spec: 0.5,
    shine: 8,
};
const BRONZE: Material = Material {
    albedo: [0.62, 0.46, 0.22],
    spec: 0.45,
    shine: 8,
};
const HOLE: Material = Material {
    albedo: [0.05, 0.04, 0.04],
    spec: 0.0,
    shine: 1,
};

/// Geometry of the tip: where the jaws start and which direction they point.
pub struct TipFrame {
    pub jaw_base: [f32; 2],
    pub dir: [f32; 2],
    pub jaw_len: f32,
}

/// The parts of an instrument, back to front, plus the frame of its tip.
pub fn parts(p: &Pose) -> (Vec<Part>, TipFrame) {
    let r = p.radius;
    let u = unit(p.entry, p.tip);
    let d = rot(u, p.bend);
    let mut out = Vec::with_capacity(8);
    let shaft = |rad: f32, m: Material| Part {
        shape: Capsule {
            a: p.entry,
            b: p.tip,
            ra: rad,
            rb: rad,
        },
        material: m,
    };
    let jaw = |base: [f32; 2], dir: [f32; 2], len: f32, ra: f32, rb: f32, m: Material| Part {
        shape: Capsule {
            a: base,
            b: add(base, dir, len),
            ra,
            rb,
        },
        material: m,
    };
    let jaws = |out: &mut Vec<Part>,
                base: [f32; 2],
                len: f32,
                ra: f32,
                rb: f32,
                max_open: f32,
                curve: f32,
                m: Material| {
        for sgn in [-1.0f32, 1.0] {
            let dir = rot(d, sgn * p.open * max_open * 0.5);
            if curve == 0.0 {
                out.push(jaw(base, dir, len, ra, rb, m));
            } else {
                let mid = add(base, dir, len * 0.55);
                let rm = lerp(ra, rb, 0.55);
                out.push(jaw(base, dir, len * 0.55, ra, rm, m));
                out.push(jaw(mid, rot(dir, curve), len * 0.45, rm, rb, m));
            }
        }
    };
    let wrist = |out: &mut Vec<Part>, len: f32, rad: f32, m: Material| -> [f32; 2] {
        let end = add(p.tip, d, len);
        out.push(Part {
            shape: Capsule {
                a: p.tip,
                b: end,
                ra: rad,
                rb: rad * 0.9,
            },
            material: m,
        });
        end
    };
    let (base, jaw_len) = match p.class {
        1 => {
            // Bipolar forceps: slim bronze-insulated jaws on a silver wrist.
            out.push(shaft(r, BLACK_SHAFT));
            let b = wrist(&mut out, 0.9 * r, 0.75 * r, STEEL);
            jaws(&mut out, b, 2.9 * r, 0.32 * r, 0.16 * r, 0.7, 0.0, BRONZE);
            (b, 2.9 * r)
        }
        2 => {
            // ProGrasp: wide fenestrated steel jaws.
            out.push(shaft(r, BLACK_SHAFT));
            let b = wrist(&mut out, 1.0 * r, 0.8 * r, DARK_STEEL);
            jaws(&mut out, b, 2.6 * r, 0.48 * r, 0.3 * r, 0.8, 0.0, STEEL);
            for sgn in [-1.0f32, 1.0] {
                let dir = rot(d, sgn * p.open * 0.4);
                let a = add(b, dir, 0.9 * r);
                out.push(Part {
                    shape: Capsule {
                        a,
                        b: add(a, dir, 1.1 * r),
                        ra: 0.17 * r,
                        rb: 0.12 * r,
                    },
                    material: HOLE,
                });
            }
            (b, 2.6 * r)
        }
        3 => {
            // Large needle driver: short, blocky jaws with a dark serration line.
            out.push(shaft(r, BLACK_SHAFT));
            let b = wrist(&mut out, 1.2 * r, 0.85 * r, STEEL);
            jaws(&mut out, b, 1.8 * r, 0.55 * r, 0.42 * r, 0.45, 0.0, STEEL);
            out.push(Part {
                shape: Capsule {
                    a: b,
                    b: add(b, d, 1.6 * r),
                    ra: 0.08 * r,
                    rb: 0.08 * r,
                },
                material: DARK_STEEL,
            });
            (b, 1.8 * r)
        }
        4 => {
            // Monopolar curved scissors: cream tip cover, pointed curved blades.
            out.push(shaft(r, BLACK_SHAFT));
            let cover = Material {
                albedo: [0.86, 0.74, 0.55],
                spec: 0.35,
                shine: 6,
            };
            let b = wrist(&mut out, 1.1 * r, 0.82 * r, cover);
            jaws(&mut out, b, 2.5 * r, 0.36 * r, 0.06 * r, 0.9, 0.35, STEEL);
            (b, 2.5 * r)
        }
        5 => {
            // Ultrasound probe: bulky white body, flat rounded head with a dark transducer face.
            let body = Material {
                albedo: [0.82, 0.83, 0.84],
                spec: 0.35,
                shine: 4,
            };
            out.push(shaft(1.15 * r, body));
            let end = add(p.tip, d, 3.0 * r);
            out.push(Part {
                shape: Capsule {
                    a: p.tip,
                    b: end,
                    ra: 1.35 * r,
                    rb: 1.2 * r,
                },
                material: body,
            });
            out.push(Part {
                shape: Capsule {
                    a: add(p.tip, d, 0.8 * r),
                    b: add(p.tip, d, 2.8 * r),
                    ra: 0.35 * r,
                    rb: 0.35 * r,
                },
                material: HOLE,
            });
            (end, 0.0)
        }
        6 => {
            // Suction: thin polished tube, open end.
            out.push(shaft(0.55 * r, STEEL));
            let end = add(p.tip, d, 1.2 * r);
            out.push(Part {
                shape: Capsule {
                    a: p.tip,
                    b: end,
                    ra: 0.55 * r,
                    rb: 0.5 * r,
                },
                material: STEEL,
            });
            out.push(Part {
                shape: Capsule {
                    a: add(end, d, -0.25 * r),
                    b: end,
                    ra: 0.3 * r,
                    rb: 0.3 * r,
                },
                material: HOLE,
            });
            (end, 0.0)
        }
        7 => {
            // Clip applier: dark steel body, long slim jaws.
            out.push(shaft(r, BLACK_SHAFT));
            let b = wrist(&mut out, 0.7 * r, 0.7 * r, DARK_STEEL);
            jaws(
                &mut out,
                b,
                3.0 * r,
                0.3 * r,
                0.22 * r,
                0.5,
                0.0,
                DARK_STEEL,
            );
            (b, 3.0 * r)
        }
        8 => {
            // Stapler: long, wide jaws; one is a blue-green cartridge.
            out.push(shaft(1.05 * r, BLACK_SHAFT));
            let b = wrist(&mut out, 1.0 * r, 0.95 * r, DARK_STEEL);
            let cart = Material {
                albedo: [0.12, 0.45, 0.55],
                spec: 0.3,
                shine: 4,
            };
            let open = p.open * 0.18;
            out.push(jaw(b, rot(d, -open), 4.4 * r, 0.85 * r, 0.8 * r, cart));
            out.push(jaw(b, rot(d, open), 4.4 * r, 0.75 * r, 0.7 * r, DARK_STEEL));
            (b, 4.4 * r)
        }
        9 => {
            // Maryland dissector: curved, slim dark-bronze jaws.
            out.push(shaft(r, BLACK_SHAFT));
            let b = wrist(&mut out, 0.9 * r, 0.75 * r, STEEL);
            let m = Material {
                albedo: [0.38, 0.28, 0.16],
                spec: 0.45,
                shine: 8,
            };
            jaws(&mut out, b, 2.7 * r, 0.3 * r, 0.1 * r, 0.7, 0.5, m);
            (b, 2.7 * r)
        }
        10 => {
            // Spatulated monopolar cautery: black insulation then one flat paddle.
            out.push(shaft(0.9 * r, BLACK_SHAFT));
            let ins = add(p.tip, d, 1.0 * r);
            out.push(Part {
                shape: Capsule {
                    a: p.tip,
                    b: ins,
                    ra: 0.7 * r,
                    rb: 0.55 * r,
                },
                material: BLACK_SHAFT,
            });
            out.push(Part {
                shape: Capsule {
                    a: ins,
                    b: add(ins, d, 2.0 * r),
                    ra: 0.5 * r,
                    rb: 0.62 * r,
                },
                material: STEEL,
            });
            (ins, 2.0 * r)
        }
        _ => {
            out.push(shaft(r, BLACK_SHAFT));
            (p.tip, 0.0)
        }
    };
    debug_assert!(p.class < labels::NODE_CLASSES.len());
    (
        out,
        TipFrame {
            jaw_base: base,
            dir: d,
            jaw_len,
        },
    )
}

fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

/// The point of the tip that touches the tissue.
pub fn contact_point(t: &TipFrame, radius: f32) -> [f32; 2] {
    add(
        t.jaw_base,
        t.dir,
        if t.jaw_len > 0.0 {
            t.jaw_len * 0.85
        } else {
            radius * 0.2
        },
    )
}

pub(crate) fn offset(p: [f32; 2], v: [f32; 2], k: f32) -> [f32; 2] {
    add(p, v, k)
}

pub(crate) fn rotate(v: [f32; 2], a: f32) -> [f32; 2] {
    rot(v, a)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_domain_uses_five_interaction_kinds_on_tors_instruments() {
        let mut kinds: Vec<usize> = Vec::new();
        for &(c, _) in instrument_pool(Domain::Target) {
            assert!(labels::TARGET_INSTRUMENTS.contains(&c));
            kinds.extend(allowed_interactions(c, Domain::Target).iter().map(|k| k.0));
        }
        kinds.sort();
        kinds.dedup();
        assert_eq!(
            kinds,
            vec![IDLE, RETRACTION, CAUTERIZATION, SUCTION, CLIPPING]
        );
        for &(c, _) in instrument_pool(Domain::Source) {
            assert!(labels::SOURCE_INSTRUMENTS.contains(&c));
        }
    }
}
