//! The script of one sequence: camera path, instrument tracks with their interaction
//! segments, and the marks they leave on the tissue. Everything is a pure function of the
//! frame index, so frames can be rendered in any order (in parallel) and still play as video.

use super::instruments::{
    self, allowed_interactions, contact_point, instrument_pool, needs_contact, parts, Pose,
};
use super::noise::{lerp, smoothstep};
use super::Domain;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Frames over which contact is made or released.
const EASE: f32 = 8.0;
/// Blood pools before a suction segment this many frames ahead of it.
const POOL_LEAD: usize = 40;
/// Events and segments are scripted this far past the last frame. A frame depends only on
/// events starting before it + POOL_LEAD + a segment's half length (pins and marks are placed at
/// segment middles), so with this margin a shorter run is an exact prefix of a longer one.
const HORIZON: usize = 160;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    /// The instrument shows this interaction.
    Act(usize),
    /// The instrument is pulled back out of view.
    Away,
}

#[derive(Debug, Clone)]
pub struct Segment {
    pub start: usize,
    pub len: usize,
    pub kind: Kind,
    /// Wrist position in tissue (base) coordinates while in contact: the tip moves with the tissue.
    pub pin_base: [f32; 2],
}

impl Segment {
    fn end(&self) -> usize {
        self.start + self.len
    }
}

#[derive(Debug, Clone)]
pub struct Track {
    pub class: usize,
    pub radius: f32,
    entry: [f32; 2],
    entry_wobble: [f32; 2],
    centre: [f32; 2],
    amp: [f32; 2],
    freq: [f32; 2],
    phase: [f32; 4],
    pub segments: Vec<Segment>,
}

/// Something an interaction leaves on the tissue, fixed in base coordinates.
#[derive(Debug, Clone)]
pub struct Mark {
    pub kind: MarkKind,
    pub pos: [f32; 2],
    pub dir: [f32; 2],
    pub size: f32,
    pub appear: usize,
    /// Frame from which the mark has grown to full size.
    pub full: usize,
    pub vanish: Option<usize>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MarkKind {
    Char,
    Incision,
    Clip,
    Staples,
    Stitch,
    BloodPool,
}

#[derive(Debug, Clone)]
pub struct Flash {
    pub start: usize,
    pub len: usize,
    pub pos: [f32; 2],
    pub radius: f32,
    pub strength: f32,
}

#[derive(Debug, Clone)]
pub struct Pan {
    pub start: usize,
    pub len: usize,
    pub delta: [f32; 2],
}

pub struct Scene {
    pub domain: Domain,
    pub w: usize,
    pub h: usize,
    pub scale: f32,
    /// Size of the margin of the tissue canvas around the frame.
    pub margin: [f32; 2],
    cam_amp: [f32; 2],
    cam_freq: [f32; 2],
    cam_phase: [f32; 2],
    pub pans: Vec<Pan>,
    pub defocus: Vec<(usize, usize)>,
    pub glares: Vec<Flash>,
    pub tracks: Vec<Track>,
    pub marks: Vec<Mark>,
    /// Direction shadows are cast in (the light sits slightly off the lens axis).
    pub light: [f32; 2],
    pub gain_phase: f32,
    pub thread_colour: [f32; 3],
}

/// The state of one instrument in one frame.
#[derive(Debug, Clone, Copy)]
pub struct ToolState {
    pub track: usize,
    pub pose: Pose,
    /// Interaction shown (Idle while hovering or away).
    pub interaction: usize,
    /// 0..1: how firmly the contact/effect is established (eased at segment boundaries).
    pub engage: f32,
    /// 0..1 progress through the current segment.
    pub phase: f32,
    /// Frames since the segment started.
    pub local: f32,
    pub seg_pin: [f32; 2],
}

fn pick<T: Copy>(rng: &mut ChaCha8Rng, items: &[(T, f32)]) -> T {
    let total: f32 = items.iter().map(|i| i.1).sum();
    let mut x = rng.random_range(0.0..total);
    for &(v, w) in items {
        if x < w {
            return v;
        }
        x -= w;
    }
    items[items.len() - 1].0
}

impl Scene {
    /// Build the script for `frames` frames. Tracks draw from their own random streams, so a
    /// longer sequence starts with exactly the frames of a shorter one.
    pub fn new(domain: Domain, w: usize, h: usize, frames: usize, seed: u64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (wf, hf) = (w as f32, h as f32);
        let scale = ((wf * hf) / (1280.0 * 1024.0)).sqrt();
        let margin = [0.07 * wf, 0.07 * hf];
        let n_tools = pick(&mut rng, &[(1usize, 0.25), (2, 0.5), (3, 0.25)]);
        let mut classes: Vec<usize> = Vec::new();
        while classes.len() < n_tools {
            let c = pick(&mut rng, instrument_pool(domain));
            if !classes.contains(&c) {
                classes.push(c);
            }
        }
        let la: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        let mut scene = Scene {
            domain,
            w,
            h,
            scale,
            margin,
            cam_amp: [
                margin[0] * rng.random_range(0.3..0.6),
                margin[1] * rng.random_range(0.3..0.6),
            ],
            cam_freq: [rng.random_range(0.01..0.03), rng.random_range(0.01..0.03)],
            cam_phase: [rng.random_range(0.0..6.3), rng.random_range(0.0..6.3)],
            pans: Vec::new(),
            defocus: Vec::new(),
            glares: Vec::new(),
            tracks: Vec::new(),
            marks: Vec::new(),
            light: [la.cos(), la.sin()],
            gain_phase: rng.random_range(0.0..6.3),
            thread_colour: if rng.random_bool(0.5) {
                [0.45, 0.22, 0.62]
            } else {
                [0.22, 0.55, 0.32]
            },
        };
        // Camera pans, defocus and glare: one stream each, so the number of events (which
        // depends on the sequence length) never shifts another stream.
        let mut ev = ChaCha8Rng::seed_from_u64(rng.random());
        let frames = frames + HORIZON;
        let mut t = ev.random_range(20..80);
        while t < frames {
            let len = ev.random_range(5..12);
            let ang: f32 = ev.random_range(0.0..std::f32::consts::TAU);
            let mag = ev.random_range(0.02..0.045) * wf;
            scene.pans.push(Pan {
                start: t,
                len,
                delta: [ang.cos() * mag, ang.sin() * mag],
            });
            t += len + ev.random_range(40..160);
        }
        let mut ev = ChaCha8Rng::seed_from_u64(rng.random());
        let mut t = ev.random_range(30..120);
        while t < frames {
            let len = ev.random_range(6..16);
            scene.defocus.push((t, len));
            t += len + ev.random_range(80..250);
        }
        let mut ev = ChaCha8Rng::seed_from_u64(rng.random());
        let mut t = ev.random_range(0..60);
        while t < frames {
            let len = ev.random_range(4..18);
            let pos = [
                ev.random_range(0.15..0.85) * wf,
                ev.random_range(0.15..0.85) * hf,
            ];
            let radius = ev.random_range(0.06..0.18) * wf;
            scene.glares.push(Flash {
                start: t,
                len,
                pos,
                radius,
                strength: ev.random_range(0.25..0.6),
            });
            t += len + ev.random_range(30..140);
        }
        for (i, &class) in classes.iter().enumerate() {
            let track_seed: u64 = rng.random();
            let track = scene.make_track(class, i, n_tools, frames, track_seed);
            scene.tracks.push(track);
        }
        scene.make_marks();
        scene
    }

    fn make_track(&self, class: usize, i: usize, n: usize, frames: usize, seed: u64) -> Track {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (wf, hf) = (self.w as f32, self.h as f32);
        // Tools enter from different sides: spread the entry angles around the frame.
        let base_ang =
            std::f32::consts::TAU * (i as f32 + rng.random_range(0.0..0.6)) / n as f32 + 0.4;
        let ang = base_ang + rng.random_range(-0.3..0.3);
        let reach = 0.5 * (wf * wf + hf * hf).sqrt() * rng.random_range(1.05..1.25);
        let entry = [wf * 0.5 + ang.cos() * reach, hf * 0.5 + ang.sin() * reach];
        let centre_k = rng.random_range(0.05..0.3);
        let centre = [
            wf * 0.5 + ang.cos() * wf * centre_k + rng.random_range(-0.08..0.08) * wf,
            hf * 0.5 + ang.sin() * hf * centre_k + rng.random_range(-0.08..0.08) * hf,
        ];
        let radius = 40.0 * self.scale * rng.random_range(0.85..1.15);
        let mut track = Track {
            class,
            radius,
            entry,
            entry_wobble: [
                rng.random_range(0.0..0.03) * wf,
                rng.random_range(0.0..0.03) * hf,
            ],
            centre,
            amp: [
                rng.random_range(0.05..0.14) * wf,
                rng.random_range(0.05..0.14) * hf,
            ],
            freq: [rng.random_range(0.012..0.03), rng.random_range(0.012..0.03)],
            phase: [
                rng.random_range(0.0..6.3),
                rng.random_range(0.0..6.3),
                rng.random_range(0.0..6.3),
                rng.random_range(0.0..6.3),
            ],
            segments: Vec::new(),
        };
        let choices = allowed_interactions(class, self.domain);
        let mut t = 0;
        let mut last = None;
        while t < frames {
            let kind = if t > 0 && rng.random_bool(0.08) {
                Kind::Away
            } else {
                let mut k = pick(&mut rng, choices);
                if Some(k) == last && choices.len() > 1 {
                    k = pick(&mut rng, choices);
                }
                Kind::Act(k)
            };
            let len = match kind {
                Kind::Away => rng.random_range(20..50),
                Kind::Act(_) => rng.random_range(30..90),
            };
            if let Kind::Act(k) = kind {
                last = Some(k);
            }
            let mid = (t + len / 2) as f32;
            let free = track.free_tip(mid);
            let cam = self.camera(mid);
            track.segments.push(Segment {
                start: t,
                len,
                kind,
                pin_base: [free[0] + cam[0], free[1] + cam[1]],
            });
            t += len;
        }
        track
    }

    fn make_marks(&mut self) {
        let mut marks = Vec::new();
        for (ti, tr) in self.tracks.iter().enumerate() {
            for seg in &tr.segments {
                let Kind::Act(k) = seg.kind else { continue };
                if !needs_contact(k) {
                    continue;
                }
                let mid = seg.start + seg.len / 2;
                let Some(st) = self.tool_state(ti, mid) else {
                    continue;
                };
                let (_, tip) = parts(&st.pose);
                let cam = self.camera(mid as f32);
                let cp = contact_point(&tip, tr.radius);
                let pos = [cp[0] + cam[0], cp[1] + cam[1]];
                let r = tr.radius;
                let mk = |kind, appear: usize, full: usize, size, vanish| Mark {
                    kind,
                    pos,
                    dir: tip.dir,
                    size,
                    appear,
                    full,
                    vanish,
                };
                match k {
                    instruments::CAUTERIZATION => {
                        // Centred a little beyond the tip so the burn shows around it.
                        let mut m =
                            mk(MarkKind::Char, seg.start + 8, seg.start + 30, 1.0 * r, None);
                        m.pos = [pos[0] + tip.dir[0] * 0.5 * r, pos[1] + tip.dir[1] * 0.5 * r];
                        marks.push(m)
                    }
                    instruments::CUTTING => marks.push(mk(
                        MarkKind::Incision,
                        seg.start + 8,
                        seg.end(),
                        1.6 * r,
                        None,
                    )),
                    instruments::CLIPPING => marks.push(mk(MarkKind::Clip, mid, mid, r, None)),
                    instruments::STAPLE => marks.push(mk(
                        MarkKind::Staples,
                        seg.start + seg.len / 3,
                        seg.start + seg.len / 3,
                        tip.jaw_len,
                        None,
                    )),
                    instruments::SUTURING => marks.push(mk(
                        MarkKind::Stitch,
                        seg.start + seg.len * 2 / 3,
                        seg.start + seg.len * 2 / 3,
                        r,
                        None,
                    )),
                    instruments::SUCTION => marks.push(mk(
                        MarkKind::BloodPool,
                        seg.start.saturating_sub(POOL_LEAD),
                        seg.start,
                        2.8 * r,
                        Some(seg.end()),
                    )),
                    _ => {}
                }
            }
        }
        self.marks = marks;
    }

    /// Frame origin in tissue-canvas coordinates.
    pub fn camera(&self, t: f32) -> [f32; 2] {
        let wander = |k: usize| {
            self.margin[k] + self.cam_amp[k] * (self.cam_freq[k] * t + self.cam_phase[k]).sin()
        };
        let mut c = [wander(0), wander(1)];
        for p in &self.pans {
            // Alternate directions so the pans do not drift the view away.
            let k = smoothstep(p.start as f32, (p.start + p.len) as f32, t)
                - smoothstep(
                    (p.start + p.len + 30) as f32,
                    (p.start + p.len + 90) as f32,
                    t,
                );
            c[0] += p.delta[0] * k;
            c[1] += p.delta[1] * k;
        }
        [
            c[0].clamp(0.0, 2.0 * self.margin[0]),
            c[1].clamp(0.0, 2.0 * self.margin[1]),
        ]
    }

    /// Camera speed in pixels per frame (for motion blur).
    pub fn camera_velocity(&self, t: f32) -> [f32; 2] {
        let a = self.camera(t - 0.5);
        let b = self.camera(t + 0.5);
        [b[0] - a[0], b[1] - a[1]]
    }

    pub fn defocused(&self, t: usize) -> bool {
        self.defocus.iter().any(|&(s, l)| t >= s && t < s + l)
    }

    /// Smoke haze level from recent cauterisation, 0..~0.35.
    pub fn haze(&self, t: f32) -> f32 {
        let mut h: f32 = 0.0;
        for tr in &self.tracks {
            for s in &tr.segments {
                if s.kind == Kind::Act(instruments::CAUTERIZATION) {
                    let (a, e) = (s.start as f32, s.end() as f32);
                    h += 0.22 * smoothstep(a, a + 25.0, t) * (1.0 - smoothstep(e, e + 70.0, t));
                }
            }
        }
        h.min(0.35)
    }

    pub fn tool_state(&self, ti: usize, t: usize) -> Option<ToolState> {
        let tr = &self.tracks[ti];
        let seg = tr.segments.iter().find(|s| t >= s.start && t < s.end())?;
        let tf = t as f32;
        let local = (t - seg.start) as f32;
        let phase = local / seg.len as f32;
        let ease =
            smoothstep(0.0, EASE, local + 1.0) * smoothstep(0.0, EASE, (seg.end() - t) as f32);
        let free = tr.free_tip(tf);
        let entry = [
            tr.entry[0] + tr.entry_wobble[0] * (0.01 * tf + tr.phase[2]).sin(),
            tr.entry[1] + tr.entry_wobble[1] * (0.013 * tf + tr.phase[3]).sin(),
        ];
        let hover = 0.9 + 0.4 * (0.05 * tf + tr.phase[0]).sin();
        let (tip, z, interaction, engage) = match seg.kind {
            Kind::Away => {
                let back = [
                    entry[0] + (free[0] - entry[0]) * 0.15,
                    entry[1] + (free[1] - entry[1]) * 0.15,
                ];
                (
                    [lerp(free[0], back[0], ease), lerp(free[1], back[1], ease)],
                    hover + 1.0,
                    instruments::IDLE,
                    0.0,
                )
            }
            Kind::Act(k) if needs_contact(k) => {
                let cam = self.camera(tf);
                let pin = [seg.pin_base[0] - cam[0], seg.pin_base[1] - cam[1]];
                let jitter = 0.04 * tr.radius;
                let pin = [
                    pin[0] + jitter * (0.3 * tf).sin(),
                    pin[1] + jitter * (0.37 * tf).cos(),
                ];
                (
                    [lerp(free[0], pin[0], ease), lerp(free[1], pin[1], ease)],
                    hover * (1.0 - ease),
                    k,
                    ease,
                )
            }
            Kind::Act(k) => (free, hover, k, 0.0),
        };
        let interaction = if matches!(seg.kind, Kind::Act(_)) {
            interaction
        } else {
            instruments::IDLE
        };
        let open = match interaction {
            instruments::GRASPING => lerp(0.8, 0.05, smoothstep(3.0, 12.0, local)),
            instruments::RETRACTION => 0.05,
            instruments::TISSUE_MANIPULATION => 0.35,
            instruments::CUTTING => 0.5 + 0.45 * (0.45 * local).sin(),
            instruments::CAUTERIZATION => 0.1,
            instruments::LOOPING => 0.15,
            instruments::SUTURING => 0.08,
            instruments::CLIPPING => lerp(0.65, 0.05, smoothstep(0.42, 0.5, phase)),
            instruments::STAPLE => lerp(0.8, 0.0, smoothstep(0.1, 0.3, phase)),
            _ => 0.3 + 0.25 * (0.15 * tf + tr.phase[1]).sin(),
        };
        // While in contact the wrist holds its articulation, so the contact point stays put.
        let mid = (seg.start + seg.len / 2) as f32;
        let bend = lerp(tr.bend(tf), tr.bend(mid), engage);
        let pose = Pose {
            class: tr.class,
            entry,
            tip,
            bend,
            open: open.clamp(0.0, 1.0),
            z,
            roll: 0.6 * (0.017 * tf + tr.phase[3]).sin(),
            radius: tr.radius,
        };
        Some(ToolState {
            track: ti,
            pose,
            interaction,
            engage,
            phase,
            local,
            seg_pin: seg.pin_base,
        })
    }
}

impl Track {
    fn bend(&self, t: f32) -> f32 {
        0.3 * (0.02 * t + self.phase[2]).sin()
    }

    /// Where the wrist would be without contact: smooth Lissajous wandering.
    fn free_tip(&self, t: f32) -> [f32; 2] {
        [
            self.centre[0] + self.amp[0] * (self.freq[0] * t + self.phase[0]).sin(),
            self.centre[1] + self.amp[1] * (self.freq[1] * t + self.phase[1]).sin(),
        ]
    }
}
