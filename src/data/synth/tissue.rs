//! The per-sequence tissue surface: a shaded, textured organ (kidney for the source domain,
//! oropharyngeal mucosa for the target domain) on its surroundings, with vessels, wet
//! highlights and old blood stains. Rendered once per sequence on a canvas larger than the
//! frame; the camera then looks at a moving window of it.

use super::noise::{mix3, smoothstep, Noise};
use super::Domain;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

pub struct TissueBase {
    pub w: usize,
    pub h: usize,
    pub px: Vec<[f32; 3]>,
    /// Per row: inclusive x range of the organ (tissue node) region, or None.
    pub organ_rows: Vec<Option<(i32, i32)>>,
}

/// Colours and texture scales that make the two domains look different (the intensity shift).
struct Palette {
    organ_dark: [f32; 3],
    organ_light: [f32; 3],
    patch: [f32; 3],
    surround_a: [f32; 3],
    surround_b: [f32; 3],
    vessel: [f32; 3],
    /// Texture feature size relative to the frame width.
    grain: f32,
    dome: f32,
    wet: f32,
}

fn palette(domain: Domain) -> Palette {
    match domain {
        // Kidney: dark red-brown capsule surrounded by yellow perirenal fat.
        Domain::Source => Palette {
            organ_dark: [0.42, 0.10, 0.08],
            organ_light: [0.66, 0.24, 0.18],
            patch: [0.55, 0.30, 0.26],
            surround_a: [0.86, 0.68, 0.34],
            surround_b: [0.72, 0.40, 0.26],
            vessel: [0.30, 0.04, 0.08],
            grain: 0.018,
            dome: 0.22,
            wet: 0.9,
        },
        // Oropharynx: pink mucosa with whitish mucus patches inside a dark cavity; brighter, cooler light.
        Domain::Target => Palette {
            organ_dark: [0.80, 0.42, 0.45],
            organ_light: [0.96, 0.64, 0.64],
            patch: [0.97, 0.90, 0.86],
            surround_a: [0.38, 0.08, 0.10],
            surround_b: [0.55, 0.18, 0.20],
            vessel: [0.70, 0.10, 0.16],
            grain: 0.011,
            dome: 0.15,
            wet: 0.55,
        },
    }
}

/// Soft organ shape: `< 1` inside. A blob with low harmonics of the angle.
struct OrganShape {
    c: [f32; 2],
    r: [f32; 2],
    harm: [(f32, f32); 3],
}

impl OrganShape {
    fn rho(&self, x: f32, y: f32) -> f32 {
        let dx = (x - self.c[0]) / self.r[0];
        let dy = (y - self.c[1]) / self.r[1];
        let th = dy.atan2(dx);
        let mut k = 1.0;
        for (i, (a, ph)) in self.harm.iter().enumerate() {
            k += a * ((i as f32 + 2.0) * th + ph).sin();
        }
        (dx * dx + dy * dy).sqrt() / k
    }
}

struct Vessel {
    pts: Vec<[f32; 2]>,
    width: Vec<f32>,
}

fn grow_vessels(
    rng: &mut ChaCha8Rng,
    w: f32,
    h: f32,
    s: f32,
    count: usize,
    base_width: f32,
) -> Vec<Vessel> {
    let mut out = Vec::new();
    let mut stack: Vec<([f32; 2], f32, f32, usize)> = (0..count)
        .map(|_| {
            (
                [rng.random_range(0.0..w), rng.random_range(0.0..h)],
                rng.random_range(0.0..std::f32::consts::TAU),
                base_width * rng.random_range(0.6..1.3) * s,
                0,
            )
        })
        .collect();
    while let Some((mut p, mut ang, mut wd, depth)) = stack.pop() {
        let mut v = Vessel {
            pts: vec![p],
            width: vec![wd],
        };
        let steps = rng.random_range(12..40);
        for _ in 0..steps {
            ang += rng.random_range(-0.22..0.22);
            let step = 10.0 * s;
            p = [p[0] + ang.cos() * step, p[1] + ang.sin() * step];
            wd *= 0.985;
            v.pts.push(p);
            v.width.push(wd);
            if depth < 3 && rng.random_bool(0.07) {
                stack.push((
                    p,
                    ang + rng.random_range(0.5..1.1)
                        * if rng.random_bool(0.5) { 1.0 } else { -1.0 },
                    wd * 0.65,
                    depth + 1,
                ));
            }
        }
        out.push(v);
    }
    out
}

impl TissueBase {
    pub fn generate(
        domain: Domain,
        w: usize,
        h: usize,
        scale: f32,
        rng: &mut ChaCha8Rng,
    ) -> TissueBase {
        let pal = palette(domain);
        let (wf, hf) = (w as f32, h as f32);
        let noise = Noise::new(rng.random());
        let shape = OrganShape {
            c: [
                wf * rng.random_range(0.42..0.58),
                hf * rng.random_range(0.42..0.58),
            ],
            r: [
                wf * rng.random_range(0.32..0.58),
                hf * rng.random_range(0.36..0.62),
            ],
            harm: [
                (rng.random_range(0.04..0.12), rng.random_range(0.0..6.3)),
                (rng.random_range(0.02..0.07), rng.random_range(0.0..6.3)),
                (rng.random_range(0.0..0.04), rng.random_range(0.0..6.3)),
            ],
        };
        let grain = pal.grain * wf;
        let lo = 0.28 * wf;
        // Height (in pixels) and albedo per pixel.
        let mut height = vec![0.0f32; w * h];
        let mut albedo = vec![[0.0f32; 3]; w * h];
        let mut inside = vec![0.0f32; w * h];
        let mut bump = vec![0.0f32; w * h];
        let dome_h = pal.dome * wf;
        let target = domain == Domain::Target;
        height
            .par_chunks_mut(w)
            .zip(albedo.par_chunks_mut(w))
            .zip(inside.par_chunks_mut(w))
            .zip(bump.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (((hrow, arow), irow), brow))| {
                let yf = y as f32 + 0.5;
                for x in 0..w {
                    let xf0 = x as f32 + 0.5;
                    let rho = shape.rho(xf0, yf);
                    // Texture lookups on rotated axes, so nothing lines up with the pixel grid.
                    let (xf, yf) = (0.8 * xf0 - 0.6 * yf + 4096.0, 0.6 * xf0 + 0.8 * yf);
                    let m = smoothstep(1.02, 0.97, rho);
                    let n_lo = noise.fbm(xf / lo, yf / lo, 3);
                    let n_mid = noise.fbm(xf / (grain * 4.0) + 31.0, yf / (grain * 4.0), 3);
                    let n_hi = noise.fbm(xf / grain + 71.0, yf / grain, 2);
                    let organ_col = {
                        let c = mix3(
                            pal.organ_dark,
                            pal.organ_light,
                            smoothstep(0.25, 0.75, n_lo) * 0.8 + n_hi * 0.2,
                        );
                        let patch = smoothstep(0.64, 0.8, n_mid) * if target { 0.45 } else { 0.25 };
                        mix3(c, pal.patch, patch)
                    };
                    let sur_col = {
                        // Fat lobules (source) / cavity folds (target).
                        let lob = smoothstep(0.45, 0.6, n_mid);
                        mix3(pal.surround_b, pal.surround_a, lob * 0.8 + 0.2 * n_hi)
                    };
                    arow[x] = mix3(sur_col, organ_col, m);
                    irow[x] = m;
                    let dome = if rho < 1.0 {
                        (1.0 - rho * rho).sqrt()
                    } else {
                        0.0
                    };
                    let bumps = if target {
                        // Papillae: fine, round bumps.
                        (noise.value(xf / (grain * 0.7), yf / (grain * 0.7)) - 0.5) * grain * 0.12
                    } else {
                        (n_hi - 0.5) * grain * 0.18
                    };
                    let sur_h = (n_mid - 0.5) * 0.05 * wf * (1.0 - m);
                    hrow[x] = dome * dome_h * m + (n_lo - 0.5) * 0.06 * wf + sur_h
                        - (1.0 - m) * 0.02 * wf;
                    brow[x] = bumps;
                }
            });
        // Vessels and old blood stains go into the albedo (and flatten the height a little).
        let vessels = grow_vessels(
            rng,
            wf,
            hf,
            scale,
            if target { 14 } else { 8 },
            if target { 3.0 } else { 6.0 },
        );
        for v in &vessels {
            for (i, seg) in v.pts.windows(2).enumerate() {
                let r = v.width[i];
                stamp_segment(
                    &mut albedo,
                    &mut height,
                    w,
                    h,
                    seg[0],
                    seg[1],
                    r,
                    pal.vessel,
                    0.45,
                    0.15,
                );
            }
        }
        let stains = rng.random_range(1..4);
        for _ in 0..stains {
            let c = [
                rng.random_range(0.1..0.9) * wf,
                rng.random_range(0.1..0.9) * hf,
            ];
            let r = rng.random_range(18.0..50.0) * scale;
            let lobes: Vec<[f32; 2]> = (0..8)
                .map(|_| {
                    [
                        c[0] + rng.random_range(-r..r) * 0.5,
                        c[1] + rng.random_range(-r..r) * 0.5,
                    ]
                })
                .collect();
            for l in lobes {
                stamp_segment(
                    &mut albedo,
                    &mut height,
                    w,
                    h,
                    c,
                    l,
                    r * 0.55,
                    [0.36, 0.03, 0.04],
                    0.6,
                    0.0,
                );
            }
        }
        // Shade with the coaxial endoscope light: diffuse from the full (bumpy) normal; wet
        // highlights from the smooth surface normal, broken into irregular patches by a wetness
        // field. (Highlights from the bumpy normal would sit on the noise lattice and look tiled.)
        let mut px = vec![[0.0f32; 3]; w * h];
        let wet = pal.wet;
        px.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let ym = y.saturating_sub(1);
            let yp = (y + 1).min(h - 1);
            for x in 0..w {
                let xm = x.saturating_sub(1);
                let xp = (x + 1).min(w - 1);
                let sx = (height[y * w + xp] - height[y * w + xm]) * 0.5;
                let sy = (height[yp * w + x] - height[ym * w + x]) * 0.5;
                let gx = sx + (bump[y * w + xp] - bump[y * w + xm]) * 0.5;
                let gy = sy + (bump[yp * w + x] - bump[ym * w + x]) * 0.5;
                let nz = 1.0 / (1.0 + gx * gx + gy * gy).sqrt();
                let nz_s = 1.0 / (1.0 + sx * sx + sy * sy).sqrt();
                let diffuse = 0.22 + 0.85 * nz.powf(1.6);
                let (xf, yf) = (x as f32, y as f32);
                let (rx, ry) = (0.8 * xf - 0.6 * yf, 0.6 * xf + 0.8 * yf);
                let wetf = noise.fbm(rx / (grain * 1.6) + 5.0, ry / (grain * 1.6), 4);
                let spots = smoothstep(0.6, 0.74, wetf);
                let lobe = nz_s.powi(40);
                // Patch cores saturate (specular), their rims fade.
                let spec = (lobe * spots * spots * wet * 1.2 + lobe * 0.08).min(1.0);
                let a = albedo[y * w + x];
                row[x] = [
                    a[0] * diffuse + spec,
                    a[1] * diffuse + spec * 0.97,
                    a[2] * diffuse + spec * 0.95,
                ];
            }
        });
        let organ_rows = inside
            .chunks(w)
            .map(|row| {
                let first = row.iter().position(|&m| m >= 0.5)?;
                let last = row.iter().rposition(|&m| m >= 0.5)?;
                Some((first as i32, last as i32))
            })
            .collect();
        TissueBase {
            w,
            h,
            px,
            organ_rows,
        }
    }

    /// Bilinear sample in base coordinates (clamped at the border).
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> [f32; 3] {
        let x = x.clamp(0.0, self.w as f32 - 1.001);
        let y = y.clamp(0.0, self.h as f32 - 1.001);
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let i = y0 * self.w + x0;
        let top = mix3(self.px[i], self.px[i + 1], fx);
        let bot = mix3(self.px[i + self.w], self.px[i + self.w + 1], fx);
        mix3(top, bot, fy)
    }
}

/// Paint a soft line into the albedo (vessels, stains) and lower the height under it by `dent` radii.
#[allow(clippy::too_many_arguments)]
fn stamp_segment(
    albedo: &mut [[f32; 3]],
    height: &mut [f32],
    w: usize,
    h: usize,
    a: [f32; 2],
    b: [f32; 2],
    r: f32,
    col: [f32; 3],
    alpha: f32,
    dent: f32,
) {
    let x0 = (a[0].min(b[0]) - r - 2.0).floor().max(0.0) as usize;
    let y0 = (a[1].min(b[1]) - r - 2.0).floor().max(0.0) as usize;
    let x1 = ((a[0].max(b[0]) + r + 2.0).ceil().max(0.0) as usize).min(w);
    let y1 = ((a[1].max(b[1]) + r + 2.0).ceil().max(0.0) as usize).min(h);
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let inv = 1.0 / (dx * dx + dy * dy).max(1e-6);
    for y in y0..y1 {
        for x in x0..x1 {
            let (px, py) = (x as f32 + 0.5 - a[0], y as f32 + 0.5 - a[1]);
            let t = ((px * dx + py * dy) * inv).clamp(0.0, 1.0);
            let (qx, qy) = (px - t * dx, py - t * dy);
            let d = (qx * qx + qy * qy).sqrt();
            let k = alpha * (1.0 - smoothstep(r * 0.2, r * 1.3 + 1.0, d));
            if k > 0.0 {
                let i = y * w + x;
                albedo[i] = mix3(albedo[i], col, k);
                height[i] -= k * r * dent;
            }
        }
    }
}
