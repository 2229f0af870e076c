//! Paint one frame of a scene: tissue window (+ local deformation), marks, contact cues,
//! shadows, instruments (recording which pixels each one owns), smoke, glare, blur,
//! haze, vignetting and sensor noise. Boxes come from the owned pixels, so they are exactly
//! the visible extent of each instrument, clipped to the frame.

use super::instruments::{self, contact_point, offset, parts, rotate};
use super::noise::{mix3, smoothstep, Noise};
use super::raster::{Canvas, Capsule, Material};
use super::scene::{MarkKind, Scene, ToolState};
use super::tissue::TissueBase;
use super::Domain;
use crate::data::endovis::Annotation;
use crate::labels;
use image::RgbImage;

/// An instrument counts as visible when it owns at least this many pixels (in shaft radii²).
const MIN_VISIBLE_R2: f32 = 0.5;

const GOLD: Material = Material {
    albedo: [0.85, 0.70, 0.36],
    spec: 0.6,
    shine: 6,
};
const SILVER: Material = Material {
    albedo: [0.75, 0.76, 0.8],
    spec: 0.6,
    shine: 6,
};

/// Camera-fixed per-pixel factors: vignetting and the domain's white balance.
pub struct Optics {
    pub vignette: Vec<f32>,
    pub tint: [f32; 3],
    pub exposure: f32,
}

impl Optics {
    pub fn new(domain: Domain, w: usize, h: usize) -> Optics {
        let (cx, cy) = (w as f32 * 0.5, h as f32 * 0.5);
        let half_diag = (cx * cx + cy * cy).sqrt();
        let mut vignette = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                let dx = x as f32 + 0.5 - cx;
                let dy = y as f32 + 0.5 - cy;
                let v = match domain {
                    Domain::Source => {
                        let r = (dx * dx + dy * dy).sqrt() / half_diag;
                        1.0 - 0.7 * smoothstep(0.35, 1.05, r)
                    }
                    Domain::Target => {
                        // A rounder, tighter field of view (rigid scope through the mouth).
                        let r = (dx * dx + dy * dy).sqrt() / (0.62 * w as f32);
                        1.0 - 0.92 * smoothstep(0.45, 1.0, r)
                    }
                };
                vignette[y * w + x] = v;
            }
        }
        match domain {
            Domain::Source => Optics {
                vignette,
                tint: [1.04, 0.98, 0.92],
                exposure: 1.12,
            },
            Domain::Target => Optics {
                vignette,
                tint: [0.95, 1.0, 1.07],
                exposure: 1.15,
            },
        }
    }
}

/// A rendered frame before encoding.
pub struct Rendered {
    pub image: RgbImage,
    /// Tissue first, then visible instruments in track order.
    pub objects: Vec<Annotation>,
}

pub fn render_frame(
    scene: &Scene,
    base: &TissueBase,
    optics: &Optics,
    noise: &Noise,
    t: usize,
) -> Rendered {
    let (w, h) = (scene.w, scene.h);
    let tf = t as f32;
    let cam = scene.camera(tf);
    let (ox, oy) = (cam[0].round() as usize, cam[1].round() as usize);
    let mut cv = Canvas::new(w, h);
    for y in 0..h {
        let src = (y + oy) * base.w + ox;
        cv.px[y * w..(y + 1) * w].copy_from_slice(&base.px[src..src + w]);
    }
    let tools: Vec<ToolState> = (0..scene.tracks.len())
        .filter_map(|i| scene.tool_state(i, t))
        .collect();
    let camf = [ox as f32, oy as f32];
    // Tissue pulled, pinched or pushed by the tip.
    for st in &tools {
        let (_, tip) = parts(&st.pose);
        let cp = contact_point(&tip, st.pose.radius);
        let r = st.pose.radius;
        let (radius, pull) = match st.interaction {
            instruments::RETRACTION => (3.6 * r, -1.5 * r),
            instruments::GRASPING => (2.2 * r, -0.45 * r),
            instruments::TISSUE_MANIPULATION => (2.0 * r, 0.35 * r),
            _ => continue,
        };
        let v = [tip.dir[0] * pull * st.engage, tip.dir[1] * pull * st.engage];
        cv.disc(cp, radius, |p, d, x, y| {
            let f = (1.0 - d * d) * (1.0 - d * d);
            let sx = x as f32 + 0.5 + camf[0] - v[0] * f;
            let sy = y as f32 + 0.5 + camf[1] - v[1] * f;
            let c = base.sample(sx - 0.5, sy - 0.5);
            // Stretched tissue blanches and shines a little.
            let k = 1.0 + 0.18 * f * (pull.abs() / r).min(1.0) * st.engage;
            *p = [c[0] * k, c[1] * k, c[2] * k];
        });
    }
    // Folds of tissue gathered by the pull: soft creases running back from the jaws.
    for st in &tools {
        let (len, spread) = match st.interaction {
            instruments::RETRACTION => (2.8, 0.7),
            instruments::GRASPING => (1.4, 0.45),
            _ => continue,
        };
        let (_, tip) = parts(&st.pose);
        let r = st.pose.radius;
        let cp = contact_point(&tip, r);
        let perp = [-tip.dir[1], tip.dir[0]];
        for k in [-1.0f32, 0.0, 1.0] {
            let a = offset(cp, perp, k * spread * r * 0.6);
            let b = offset(offset(cp, tip.dir, -len * r), perp, k * spread * r * 1.6);
            let crease = Capsule {
                a,
                b,
                ra: 0.16 * r,
                rb: 0.05 * r,
            };
            cv.shadow(&crease, 0.12 * r, 0.35 * st.engage);
        }
    }
    draw_marks(&mut cv, scene, camf, tf);
    // Pressure at the contact point darkens the tissue around the tip.
    for st in &tools {
        if st.engage <= 0.0 {
            continue;
        }
        let (_, tip) = parts(&st.pose);
        let cp = contact_point(&tip, st.pose.radius);
        let k = 0.3 * st.engage;
        cv.disc(cp, 1.6 * st.pose.radius, |p, d, _, _| {
            let a = k * (1.0 - d) * (1.0 - d);
            for v in p.iter_mut() {
                *v *= 1.0 - a;
            }
        });
    }
    // Shadows: offset grows with the height above the tissue (hovering tips cast detached shadows).
    for st in &tools {
        let (ps, _) = parts(&st.pose);
        let r = st.pose.radius;
        let tip_off = (0.25 + 1.3 * st.pose.z) * r;
        let l = scene.light;
        for (i, part) in ps.iter().enumerate() {
            let shape = if i == 0 {
                Capsule {
                    a: offset(part.shape.a, l, 4.0 * r),
                    b: offset(part.shape.b, l, tip_off),
                    ..part.shape
                }
            } else {
                part.shape.translated([l[0] * tip_off, l[1] * tip_off])
            };
            cv.shadow(
                &shape,
                (0.3 + 0.35 * st.pose.z) * r,
                0.5 - 0.1 * st.pose.z.min(2.0),
            );
        }
    }
    // Instruments, back to front, each marking the pixels it owns.
    let mut ids = vec![0u8; w * h];
    for st in &tools {
        let (ps, tip) = parts(&st.pose);
        let id = st.track as u8 + 1;
        for part in &ps {
            cv.capsule(
                &part.shape,
                &part.material,
                st.pose.roll,
                Some((&mut ids, id)),
            );
        }
        draw_held(&mut cv, scene, st, &tip, camf);
    }
    // Smoke plumes and sparks of cauterisation.
    for st in &tools {
        if st.interaction != instruments::CAUTERIZATION || st.engage < 0.2 {
            continue;
        }
        let (_, tip) = parts(&st.pose);
        let cp = contact_point(&tip, st.pose.radius);
        let r = st.pose.radius;
        let origin = [cp[0], cp[1] - 2.5 * r];
        let e = st.engage;
        // A billowing plume rising from the tip: grey-white, textured, drifting upwards.
        cv.disc(origin, 5.5 * r, |p, d, x, y| {
            let n = noise.fbm(
                x as f32 / (1.4 * r),
                (y as f32 + tf * 4.0 * scene.scale) / (1.4 * r),
                4,
            );
            let a = e * (1.0 - d * d).powf(1.5) * (0.35 + 0.65 * smoothstep(0.3, 0.6, n));
            *p = mix3(*p, [0.80, 0.80, 0.79], a.min(0.92));
        });
        let flicker = 0.5 + 0.5 * noise.white(t as i32, st.track as i32, 7);
        cv.disc(cp, 0.35 * r, |p, d, _, _| {
            *p = mix3(*p, [1.0, 0.97, 0.85], e * flicker * (1.0 - d));
        });
    }
    for g in &scene.glares {
        if t < g.start || t >= g.start + g.len {
            continue;
        }
        let life = (t - g.start) as f32 / g.len as f32;
        let s = g.strength * (std::f32::consts::PI * life).sin();
        cv.disc(g.pos, g.radius, |p, d, _, _| {
            let a = s * (-d * d * 5.0).exp();
            p[0] += a;
            p[1] += a * 0.97;
            p[2] += a * 0.93;
        });
    }
    let vel = scene.camera_velocity(tf);
    let (mut rx, mut ry) = ((vel[0].abs() * 0.6) as usize, (vel[1].abs() * 0.6) as usize);
    if scene.defocused(t) {
        let d = (2.5 * scene.scale).ceil() as usize;
        rx = rx.max(d);
        ry = ry.max(d);
    }
    if rx > 0 || ry > 0 {
        cv.box_blur(rx, ry);
    }
    let objects = boxes(scene, base, &ids, &tools, [ox, oy]);
    let image = finish(&cv, scene, optics, noise, t);
    Rendered { image, objects }
}

/// Tissue box (organ region in the window) first, then each visible instrument's owned extent.
fn boxes(
    scene: &Scene,
    base: &TissueBase,
    ids: &[u8],
    tools: &[ToolState],
    o: [usize; 2],
) -> Vec<Annotation> {
    let (w, h) = (scene.w, scene.h);
    let mut out = Vec::new();
    let (mut tx0, mut ty0, mut tx1, mut ty1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for y in 0..h {
        if let Some((a, b)) = base.organ_rows[y + o[1]] {
            let a = (a as i64 - o[0] as i64).max(0);
            let b = (b as i64 - o[0] as i64).min(w as i64 - 1);
            if a <= b {
                tx0 = tx0.min(a);
                tx1 = tx1.max(b);
                ty0 = ty0.min(y as i64);
                ty1 = ty1.max(y as i64);
            }
        }
    }
    if tx1 <= tx0 || ty1 <= ty0 {
        // Organ out of view: the visible tissue is the whole frame.
        (tx0, ty0, tx1, ty1) = (0, 0, w as i64 - 1, h as i64 - 1);
    }
    out.push(Annotation {
        class: labels::TISSUE,
        bbox: [tx0, ty0, tx1, ty1],
        interaction: 0,
    });
    let n = scene.tracks.len();
    let mut ext = vec![(usize::MAX, usize::MAX, 0usize, 0usize, 0usize); n];
    for y in 0..h {
        let row = &ids[y * w..(y + 1) * w];
        for (x, &id) in row.iter().enumerate() {
            if id != 0 {
                let e = &mut ext[id as usize - 1];
                e.0 = e.0.min(x);
                e.1 = e.1.min(y);
                e.2 = e.2.max(x);
                e.3 = e.3.max(y);
                e.4 += 1;
            }
        }
    }
    for st in tools {
        let e = ext[st.track];
        let min_px = MIN_VISIBLE_R2 * st.pose.radius * st.pose.radius;
        if (e.4 as f32) < min_px.max(12.0) || e.2 <= e.0 || e.3 <= e.1 {
            continue;
        }
        out.push(Annotation {
            class: st.pose.class,
            bbox: [e.0 as i64, e.1 as i64, e.2 as i64, e.3 as i64],
            interaction: st.interaction,
        });
    }
    out
}

fn draw_marks(cv: &mut Canvas, scene: &Scene, cam: [f32; 2], t: f32) {
    for m in &scene.marks {
        if t < m.appear as f32 || m.vanish.is_some_and(|v| t >= v as f32) {
            continue;
        }
        let grow = if m.full > m.appear {
            smoothstep(m.appear as f32, m.full as f32, t).max(0.3)
        } else {
            1.0
        };
        let pos = [m.pos[0] - cam[0], m.pos[1] - cam[1]];
        let perp = [-m.dir[1], m.dir[0]];
        let s = m.size;
        match m.kind {
            MarkKind::Char => {
                let r = s * grow;
                cv.disc(pos, r * 1.35, |p, d, _, _| {
                    let dd = d * 1.35;
                    if dd < 1.0 {
                        *p = mix3(*p, [0.13, 0.07, 0.05], 0.85 * (1.0 - dd * dd));
                    } else {
                        *p = mix3(
                            *p,
                            [0.92, 0.86, 0.74],
                            0.55 * (1.0 - (dd - 1.17).abs() / 0.18).max(0.0),
                        );
                    }
                });
            }
            MarkKind::Incision => {
                let len = s * grow;
                let a = offset(pos, m.dir, -0.3 * len);
                let b = offset(pos, m.dir, 0.7 * len);
                cv.disc(pos, 0.5 * len, |p, d, _, _| {
                    *p = mix3(*p, [0.45, 0.03, 0.04], 0.45 * (1.0 - d))
                });
                cv.flat(
                    &Capsule {
                        a,
                        b,
                        ra: 0.09 * s,
                        rb: 0.05 * s,
                    },
                    [0.22, 0.01, 0.02],
                    0.95,
                );
            }
            MarkKind::Clip => {
                for sgn in [-1.0f32, 1.0] {
                    let d = rotate(perp, sgn * 0.18);
                    let c = Capsule {
                        a: pos,
                        b: offset(pos, d, 0.9 * s),
                        ra: 0.08 * s,
                        rb: 0.07 * s,
                    };
                    cv.capsule(&c, &GOLD, 0.0, None);
                }
            }
            MarkKind::Staples => {
                let n = 7;
                for row in [-0.35f32, 0.35] {
                    for i in 0..n {
                        let c0 = offset(
                            offset(pos, m.dir, -s * (0.1 + 0.8 * i as f32 / n as f32)),
                            perp,
                            row * scene.scale * 34.0,
                        );
                        let c = Capsule {
                            a: offset(c0, m.dir, -5.0 * scene.scale),
                            b: offset(c0, m.dir, 5.0 * scene.scale),
                            ra: 1.6 * scene.scale,
                            rb: 1.6 * scene.scale,
                        };
                        cv.capsule(&c, &SILVER, 0.0, None);
                    }
                }
            }
            MarkKind::Stitch => {
                let col = scene.thread_colour;
                for i in 0..3 {
                    let c = offset(pos, m.dir, (i as f32 - 1.0) * 0.5 * s);
                    cv.polyline(
                        &[offset(c, perp, -0.3 * s), offset(c, perp, 0.3 * s)],
                        0.09 * s,
                        col,
                        0.95,
                    );
                }
            }
            MarkKind::BloodPool => {
                let shrink = match m.vanish {
                    Some(v) => 1.0 - 0.75 * smoothstep(m.full as f32, v as f32, t),
                    None => 1.0,
                };
                let r = s * grow * shrink;
                // Glossy pooled blood: deep red, brighter towards the rim, with highlights.
                cv.disc(pos, r, |p, d, _, _| {
                    let c = mix3([0.30, 0.01, 0.02], [0.55, 0.04, 0.05], d * d);
                    *p = mix3(*p, c, 0.95 * smoothstep(1.0, 0.85, d));
                });
                for (hx, hy, hr) in [
                    (-0.35f32, -0.3f32, 0.2f32),
                    (0.25, -0.45, 0.1),
                    (0.1, 0.3, 0.08),
                ] {
                    let hl = [pos[0] + hx * r, pos[1] + hy * r];
                    cv.disc(hl, hr * r, |p, d, _, _| {
                        *p = mix3(*p, [1.0, 0.93, 0.93], 0.8 * (1.0 - d) * (1.0 - d))
                    });
                }
            }
        }
    }
}

/// Things held by or wound around the tip (not part of the instrument's box).
fn draw_held(
    cv: &mut Canvas,
    scene: &Scene,
    st: &ToolState,
    tip: &instruments::TipFrame,
    cam: [f32; 2],
) {
    let r = st.pose.radius;
    let d = tip.dir;
    let perp = [-d[1], d[0]];
    let col = scene.thread_colour;
    match st.interaction {
        instruments::LOOPING => {
            let c = offset(tip.jaw_base, d, 0.45 * tip.jaw_len);
            let pts: Vec<[f32; 2]> = (0..=28)
                .map(|i| {
                    let a = i as f32 / 28.0 * std::f32::consts::TAU;
                    offset(
                        offset(c, d, a.cos() * 0.45 * tip.jaw_len),
                        perp,
                        a.sin() * 0.75 * r,
                    )
                })
                .collect();
            cv.polyline(&pts, 0.12 * r, col, 0.95);
            let anchor = [
                st.seg_pin[0] - cam[0] + perp[0] * 3.0 * r,
                st.seg_pin[1] - cam[1] + perp[1] * 3.0 * r,
            ];
            let start = offset(c, perp, 0.75 * r);
            let mid = [
                (start[0] + anchor[0]) * 0.5 + d[0] * r,
                (start[1] + anchor[1]) * 0.5 + d[1] * r,
            ];
            cv.polyline(&[start, mid, anchor], 0.1 * r, col, 0.9);
        }
        instruments::SUTURING => {
            let c = offset(contact_point(tip, r), perp, 0.2 * r);
            let pts: Vec<[f32; 2]> = (0..=20)
                .map(|i| {
                    let a = std::f32::consts::PI * (0.1 + 1.1 * i as f32 / 20.0);
                    let v = rotate(perp, a);
                    offset(c, v, 0.95 * r)
                })
                .collect();
            for w in pts.windows(2) {
                let cap = Capsule {
                    a: w[0],
                    b: w[1],
                    ra: 0.07 * r,
                    rb: 0.07 * r,
                };
                cv.capsule(&cap, &SILVER, 0.0, None);
            }
            let tail = pts[pts.len() - 1];
            let anchor = [
                st.seg_pin[0] - cam[0] - d[0] * 2.0 * r,
                st.seg_pin[1] - cam[1] - d[1] * 2.0 * r + 2.5 * r,
            ];
            cv.polyline(
                &[
                    tail,
                    [(tail[0] + anchor[0]) * 0.5, (tail[1] + anchor[1]) * 0.5 + r],
                    anchor,
                ],
                0.09 * r,
                col,
                0.9,
            );
        }
        instruments::CLIPPING if st.phase < 0.5 => {
            for sgn in [-1.0f32, 1.0] {
                let dir = rotate(d, sgn * st.pose.open * 0.2);
                let a = offset(tip.jaw_base, d, 0.25 * tip.jaw_len);
                let cap = Capsule {
                    a,
                    b: offset(a, dir, 0.6 * tip.jaw_len),
                    ra: 0.1 * r,
                    rb: 0.08 * r,
                };
                cv.capsule(&cap, &GOLD, 0.0, None);
            }
        }
        _ => {}
    }
}

/// Haze, vignetting, exposure drift, white balance and sensor noise; to 8 bits.
fn finish(cv: &Canvas, scene: &Scene, optics: &Optics, noise: &Noise, t: usize) -> RgbImage {
    let (w, h) = (scene.w, scene.h);
    let haze = scene.haze(t as f32);
    let gain = optics.exposure * (1.0 + 0.05 * (0.07 * t as f32 + scene.gain_phase).sin());
    let tint = [
        optics.tint[0] * gain,
        optics.tint[1] * gain,
        optics.tint[2] * gain,
    ];
    let mut buf = vec![0u8; w * h * 3];
    let mut state = (t as u32).wrapping_mul(0x9e37_79b9)
        ^ 0x1234_5678
        ^ (noise.white(0, 0, t as u32) * 1e9) as u32;
    for y in 0..h {
        let hz = haze * (1.0 - 0.5 * y as f32 / h as f32);
        for x in 0..w {
            let i = y * w + x;
            let p = cv.px[i];
            let v = optics.vignette[i];
            // xorshift: cheap per-pixel sensor noise.
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let n = ((state >> 8) as f32 * (1.0 / 16_777_216.0) - 0.5) * 0.035;
            for k in 0..3 {
                let c = p[k] + (0.8 - p[k]) * hz;
                let c = c * v * tint[k] + n;
                buf[i * 3 + k] = (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            }
        }
    }
    RgbImage::from_raw(w as u32, h as u32, buf).expect("buffer has w*h*3 bytes")
}
