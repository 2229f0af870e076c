//! The float canvas frames are painted on, and its anti-aliased primitives: tapered capsules
//! with cylindrical metal shading (instrument parts), soft shadows, discs and polylines.

use super::noise::smoothstep;

/// Linear-ish RGB in [0, 1] per pixel; converted to 8 bits at the very end.
pub struct Canvas {
    pub w: usize,
    pub h: usize,
    pub px: Vec<[f32; 3]>,
}

/// How an instrument part reflects the (coaxial) endoscope light.
#[derive(Debug, Clone, Copy)]
pub struct Material {
    pub albedo: [f32; 3],
    /// Strength of the specular stripe.
    pub spec: f32,
    /// Exponent of the stripe: higher = narrower, more polished.
    pub shine: i32,
}

/// A segment with a radius interpolated from `ra` (at `a`) to `rb` (at `b`).
#[derive(Debug, Clone, Copy)]
pub struct Capsule {
    pub a: [f32; 2],
    pub b: [f32; 2],
    pub ra: f32,
    pub rb: f32,
}

/// Closest-point geometry of a pixel centre relative to a capsule.
struct Hit {
    /// Distance to the axis.
    dist: f32,
    /// Signed side of the axis (for the shading across the cylinder).
    side: f32,
    radius: f32,
}

impl Capsule {
    /// Pixel rectangle `[x0, y0, x1, y1)` covered by the capsule grown by `pad`, clipped to the canvas.
    fn bounds(&self, w: usize, h: usize, pad: f32) -> Option<[usize; 4]> {
        let r = self.ra.max(self.rb) + pad + 1.0;
        let x0 = (self.a[0].min(self.b[0]) - r).floor().max(0.0);
        let y0 = (self.a[1].min(self.b[1]) - r).floor().max(0.0);
        let x1 = (self.a[0].max(self.b[0]) + r).ceil().min(w as f32);
        let y1 = (self.a[1].max(self.b[1]) + r).ceil().min(h as f32);
        (x1 > x0 && y1 > y0).then_some([x0 as usize, y0 as usize, x1 as usize, y1 as usize])
    }

    #[inline]
    fn hit(&self, p: [f32; 2], dx: f32, dy: f32, inv_len2: f32) -> Hit {
        let (px, py) = (p[0] - self.a[0], p[1] - self.a[1]);
        let t = ((px * dx + py * dy) * inv_len2).clamp(0.0, 1.0);
        let (qx, qy) = (px - t * dx, py - t * dy);
        let dist = (qx * qx + qy * qy).sqrt();
        let side = if dx * py - dy * px >= 0.0 { 1.0 } else { -1.0 };
        Hit {
            dist,
            side,
            radius: self.ra + (self.rb - self.ra) * t,
        }
    }

    pub fn translated(&self, d: [f32; 2]) -> Capsule {
        Capsule {
            a: [self.a[0] + d[0], self.a[1] + d[1]],
            b: [self.b[0] + d[0], self.b[1] + d[1]],
            ..*self
        }
    }
}

impl Canvas {
    pub fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            px: vec![[0.0; 3]; w * h],
        }
    }

    /// Visit every pixel near `c` with its capsule geometry.
    fn for_capsule(
        &mut self,
        c: &Capsule,
        pad: f32,
        mut f: impl FnMut(&mut [f32; 3], usize, f32, f32, f32),
    ) {
        let Some([x0, y0, x1, y1]) = c.bounds(self.w, self.h, pad) else {
            return;
        };
        let (dx, dy) = (c.b[0] - c.a[0], c.b[1] - c.a[1]);
        let inv_len2 = 1.0 / (dx * dx + dy * dy).max(1e-6);
        for y in y0..y1 {
            let row = y * self.w;
            for x in x0..x1 {
                let h = c.hit([x as f32 + 0.5, y as f32 + 0.5], dx, dy, inv_len2);
                if h.dist > h.radius + pad + 0.5 {
                    continue;
                }
                f(&mut self.px[row + x], row + x, h.dist, h.side, h.radius);
            }
        }
    }

    /// Paint a shaded cylinder-like part. Pixels with coverage >= 0.5 get `id` in `ids`.
    /// `roll` in [-1, 1] moves the highlight stripe across the part.
    pub fn capsule(&mut self, c: &Capsule, m: &Material, roll: f32, ids: Option<(&mut [u8], u8)>) {
        let mut ids = ids;
        self.for_capsule(c, 0.0, |p, idx, dist, side, radius| {
            let cov = (radius - dist + 0.5).clamp(0.0, 1.0);
            if cov <= 0.0 {
                return;
            }
            let q = (side * dist / radius.max(0.5)).clamp(-1.0, 1.0);
            let nz = (1.0 - q * q).max(0.0).sqrt();
            let diffuse = 0.25 + 0.75 * nz;
            let hq = (q - roll * 0.5).abs().min(1.0);
            let stripe = (1.0 - hq * hq).max(0.0).powi(m.shine);
            let s = m.spec * stripe;
            for (c, a) in p.iter_mut().zip(m.albedo) {
                *c += (a * diffuse + s - *c) * cov;
            }
            if let Some((buf, id)) = ids.as_mut() {
                if cov >= 0.5 {
                    buf[idx] = *id;
                }
            }
        });
    }

    /// Darken under a capsule with a soft edge of `soft` pixels (instrument shadows, creases).
    pub fn shadow(&mut self, c: &Capsule, soft: f32, strength: f32) {
        self.for_capsule(c, soft, |p, _, dist, _, radius| {
            let a = strength * (1.0 - smoothstep(radius - soft, radius + soft, dist));
            for v in p.iter_mut() {
                *v *= 1.0 - a;
            }
        });
    }

    /// Blend a flat colour over a capsule with opacity `alpha` (thread, marks, incisions).
    pub fn flat(&mut self, c: &Capsule, colour: [f32; 3], alpha: f32) {
        self.for_capsule(c, 0.0, |p, _, dist, _, radius| {
            let a = alpha * (radius - dist + 0.5).clamp(0.0, 1.0);
            for k in 0..3 {
                p[k] += (colour[k] - p[k]) * a;
            }
        });
    }

    /// A polyline of flat capsules.
    pub fn polyline(&mut self, pts: &[[f32; 2]], width: f32, colour: [f32; 3], alpha: f32) {
        for w in pts.windows(2) {
            self.flat(
                &Capsule {
                    a: w[0],
                    b: w[1],
                    ra: width * 0.5,
                    rb: width * 0.5,
                },
                colour,
                alpha,
            );
        }
    }

    /// Apply `f(pixel, d)` to every pixel within `radius` of `c`, d = distance / radius in [0, 1).
    pub fn disc(
        &mut self,
        c: [f32; 2],
        radius: f32,
        mut f: impl FnMut(&mut [f32; 3], f32, usize, usize),
    ) {
        let x0 = (c[0] - radius).floor().max(0.0) as usize;
        let y0 = (c[1] - radius).floor().max(0.0) as usize;
        let x1 = ((c[0] + radius).ceil().max(0.0) as usize).min(self.w);
        let y1 = ((c[1] + radius).ceil().max(0.0) as usize).min(self.h);
        let inv = 1.0 / radius.max(1e-3);
        for y in y0..y1 {
            for x in x0..x1 {
                let dx = x as f32 + 0.5 - c[0];
                let dy = y as f32 + 0.5 - c[1];
                let d = (dx * dx + dy * dy).sqrt() * inv;
                if d < 1.0 {
                    f(&mut self.px[y * self.w + x], d, x, y);
                }
            }
        }
    }

    /// Separable box blur with radii (rx, ry): camera motion blur and defocus.
    pub fn box_blur(&mut self, rx: usize, ry: usize) {
        if rx > 0 {
            let mut line = vec![[0.0f32; 3]; self.w];
            for y in 0..self.h {
                let row = &mut self.px[y * self.w..(y + 1) * self.w];
                blur_line(row, &mut line, rx);
            }
        }
        if ry > 0 {
            let mut col = vec![[0.0f32; 3]; self.h];
            let mut line = vec![[0.0f32; 3]; self.h];
            for x in 0..self.w {
                for (y, c) in col.iter_mut().enumerate() {
                    *c = self.px[y * self.w + x];
                }
                blur_line(&mut col, &mut line, ry);
                for (y, c) in col.iter().enumerate() {
                    self.px[y * self.w + x] = *c;
                }
            }
        }
    }
}

/// Running-sum box filter of one line in place (`tmp` is scratch of the same length).
fn blur_line(v: &mut [[f32; 3]], tmp: &mut [[f32; 3]], r: usize) {
    let n = v.len();
    let mut acc = [0.0f32; 3];
    let get = |i: isize| v[i.clamp(0, n as isize - 1) as usize];
    for i in -(r as isize)..=(r as isize) {
        let p = get(i);
        for k in 0..3 {
            acc[k] += p[k];
        }
    }
    let inv = 1.0 / (2 * r + 1) as f32;
    for (i, out) in tmp.iter_mut().enumerate() {
        *out = [acc[0] * inv, acc[1] * inv, acc[2] * inv];
        let add = get(i as isize + r as isize + 1);
        let sub = get(i as isize - r as isize);
        for ((a, p), q) in acc.iter_mut().zip(add).zip(sub) {
            *a += p - q;
        }
    }
    v.copy_from_slice(tmp);
}
