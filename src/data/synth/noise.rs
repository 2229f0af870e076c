//! Hash-based value noise and fractal sums: cheap, seedable and pure functions of position, so
//! any pixel of any frame can be rendered independently (frames render in parallel).

/// A 2-D value-noise field identified by its seed.
#[derive(Debug, Clone, Copy)]
pub struct Noise {
    seed: u32,
}

#[inline]
fn hash(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^ (h >> 15)
}

#[inline]
fn unit(h: u32) -> f32 {
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

impl Noise {
    pub fn new(seed: u64) -> Noise {
        Noise {
            seed: (seed ^ (seed >> 32)) as u32,
        }
    }

    /// Smooth value noise in [0, 1] with unit lattice spacing.
    #[inline]
    pub fn value(&self, x: f32, y: f32) -> f32 {
        let xf = x.floor();
        let yf = y.floor();
        let (ix, iy) = (xf as i32, yf as i32);
        let (fx, fy) = (x - xf, y - yf);
        // Quintic fade: continuous second derivative, so shading from noise heights shows no lattice.
        let sx = fx * fx * fx * (fx * (fx * 6.0 - 15.0) + 10.0);
        let sy = fy * fy * fy * (fy * (fy * 6.0 - 15.0) + 10.0);
        let a = unit(hash(ix, iy, self.seed));
        let b = unit(hash(ix + 1, iy, self.seed));
        let c = unit(hash(ix, iy + 1, self.seed));
        let d = unit(hash(ix + 1, iy + 1, self.seed));
        let top = a + (b - a) * sx;
        let bot = c + (d - c) * sx;
        top + (bot - top) * sy
    }

    /// Fractal sum of `octaves` octaves (gain 0.5, lacunarity 2), normalised to [0, 1].
    #[inline]
    pub fn fbm(&self, x: f32, y: f32, octaves: u32) -> f32 {
        let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
        for o in 0..octaves {
            // Offset each octave so lattice points do not line up.
            let off = o as f32 * 17.31;
            sum += amp * self.value(x * f + off, y * f - off);
            norm += amp;
            amp *= 0.5;
            f *= 2.0;
        }
        sum / norm
    }

    /// A deterministic per-pixel uniform number (sensor noise, dithering).
    #[inline]
    pub fn white(&self, x: i32, y: i32, t: u32) -> f32 {
        unit(hash(x, y, self.seed ^ t.wrapping_mul(0x9e37_79b9)))
    }
}

#[inline]
pub fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[inline]
pub fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

#[inline]
pub fn mix3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        lerp(a[0], b[0], t),
        lerp(a[1], b[1], t),
        lerp(a[2], b[2], t),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_bounded_continuous_and_seeded() {
        let n = Noise::new(7);
        let m = Noise::new(8);
        let mut differs = false;
        for i in 0..200 {
            let x = i as f32 * 0.173;
            let v = n.value(x, 0.5 * x);
            assert!((0.0..=1.0).contains(&v));
            assert!((v - n.value(x + 1e-3, 0.5 * x)).abs() < 0.01);
            differs |= (v - m.value(x, 0.5 * x)).abs() > 1e-3;
        }
        assert!(differs);
    }
}
