//! Procedural surface textures (`gam_core::wire::Surface`) evaluated at base-frame (x, y)
//! metres: plain, checker, stripes and smooth value noise, all deterministic.

use std::collections::HashMap;

use gam_core::wire::Surface;

/// Lattice cells per side of a noise table; the noise repeats after this many cells.
const LATTICE: usize = 256;

/// One seed's lattice values, row-major.
type Lattice = [f32; LATTICE * LATTICE];

/// Precomputed noise lattices, one per seed, reused between frames.
#[derive(Debug, Clone, Default)]
pub(crate) struct NoiseTables {
    tables: HashMap<u64, Box<Lattice>>,
}

impl NoiseTables {
    /// Makes sure the lattice of `surface`'s seed exists (a no-op for other surfaces).
    pub(crate) fn prepare(&mut self, surface: &Surface) {
        if let Surface::Noise { seed, .. } = *surface {
            if self.tables.len() >= 16 && !self.tables.contains_key(&seed) {
                self.tables.clear();
            }
            self.tables.entry(seed).or_insert_with(|| {
                let mut t = Box::new([0.0; LATTICE * LATTICE]);
                for (k, v) in t.iter_mut().enumerate() {
                    *v = lattice_hash((k % LATTICE) as u64, (k / LATTICE) as u64, seed);
                }
                t
            });
        }
    }

    fn get(&self, seed: u64) -> Option<&Lattice> {
        self.tables.get(&seed).map(|t| &**t)
    }
}

/// A `Surface` prepared for per-pixel evaluation (colours as f32, reciprocals precomputed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Texture<'a> {
    Plain([f32; 3]),
    Checker { a: [f32; 3], b: [f32; 3], inv_cell: f64 },
    Stripes { a: [f32; 3], b: [f32; 3], dir: [f64; 2] },
    Noise { a: [f32; 3], b: [f32; 3], inv_scale: f64, lattice: &'a Lattice },
}

fn rgbf(c: [u8; 3]) -> [f32; 3] {
    [f32::from(c[0]), f32::from(c[1]), f32::from(c[2])]
}

/// A usable reciprocal of a length, or `None` when the length is not positive and finite.
fn inv_len(len_m: f64) -> Option<f64> {
    (len_m.is_finite() && len_m > 1e-9).then(|| 1.0 / len_m)
}

/// `floor` as an integer, without a libm call; saturates far outside the i64 range.
#[inline]
fn floor_i(x: f64) -> i64 {
    let i = x as i64;
    i - i64::from(x < i as f64)
}

impl<'a> Texture<'a> {
    /// Prepares a surface; degenerate parameters (zero cell, period or scale, a noise seed
    /// whose lattice was not prepared) fall back to the plain first colour.
    pub(crate) fn new(surface: &Surface, noise: &'a NoiseTables) -> Self {
        match *surface {
            Surface::Plain { rgb } => Texture::Plain(rgbf(rgb)),
            Surface::Checker { rgb_a, rgb_b, cell_m } => match inv_len(cell_m) {
                Some(inv_cell) => Texture::Checker { a: rgbf(rgb_a), b: rgbf(rgb_b), inv_cell },
                None => Texture::Plain(rgbf(rgb_a)),
            },
            Surface::Stripes { rgb_a, rgb_b, period_m, angle_rad } => match inv_len(period_m) {
                Some(inv) if angle_rad.is_finite() => Texture::Stripes {
                    a: rgbf(rgb_a),
                    b: rgbf(rgb_b),
                    dir: [angle_rad.cos() * inv, angle_rad.sin() * inv],
                },
                _ => Texture::Plain(rgbf(rgb_a)),
            },
            Surface::Noise { rgb_a, rgb_b, scale_m, seed } => match (inv_len(scale_m), noise.get(seed)) {
                (Some(inv_scale), Some(lattice)) => {
                    Texture::Noise { a: rgbf(rgb_a), b: rgbf(rgb_b), inv_scale, lattice }
                }
                _ => Texture::Plain(rgbf(rgb_a)),
            },
        }
    }

    /// The base colour: the plain colour, or the first colour of a pattern.
    pub(crate) fn base(&self) -> [f32; 3] {
        match *self {
            Texture::Plain(c) => c,
            Texture::Checker { a, .. } | Texture::Stripes { a, .. } | Texture::Noise { a, .. } => a,
        }
    }

    /// Whether the colour is the same everywhere (no need to compute hit points).
    pub(crate) fn is_plain(&self) -> bool {
        matches!(self, Texture::Plain(_))
    }

    /// The albedo (0..255 per channel) at base-frame (x, y) metres.
    #[inline]
    pub(crate) fn eval(&self, x: f64, y: f64) -> [f32; 3] {
        match *self {
            Texture::Plain(c) => c,
            Texture::Checker { a, b, inv_cell } => {
                if (floor_i(x * inv_cell).wrapping_add(floor_i(y * inv_cell))) & 1 == 0 {
                    a
                } else {
                    b
                }
            }
            Texture::Stripes { a, b, dir } => {
                let t = x * dir[0] + y * dir[1];
                if t - (floor_i(t) as f64) < 0.5 {
                    a
                } else {
                    b
                }
            }
            Texture::Noise { a, b, inv_scale, lattice } => {
                let u = x * inv_scale;
                let v = y * inv_scale;
                let t =
                    0.65 * value_noise(lattice, u, v) + 0.35 * value_noise(lattice, 2.03 * u + 17.3, 2.03 * v - 5.1);
                [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
            }
        }
    }
}

/// A hash of a lattice point and a seed to [0, 1).
fn lattice_hash(i: u64, j: u64, seed: u64) -> f32 {
    // splitmix64 finaliser over the packed coordinates.
    let mut z =
        seed.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_add(j.wrapping_mul(0xC2B2_AE3D_27D4_EB4F));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    ((z >> 40) as f32) * (1.0 / (1u64 << 24) as f32)
}

/// Smooth value noise in [0, 1]: periodic lattice values blended with a smoothstep.
#[inline]
fn value_noise(lattice: &Lattice, u: f64, v: f64) -> f32 {
    let (fu, fv) = (floor_i(u), floor_i(v));
    let (tu, tv) = ((u - fu as f64) as f32, (v - fv as f64) as f32);
    let su = tu * tu * (3.0 - 2.0 * tu);
    let sv = tv * tv * (3.0 - 2.0 * tv);
    // LATTICE is a power of two: masking wraps (also for negative cells) and keeps every
    // index provably inside the table.
    let m = LATTICE as i64 - 1;
    let (i0, j0) = ((fu & m) as usize, (fv & m) as usize);
    let (i1, j1) = ((fu.wrapping_add(1) & m) as usize, (fv.wrapping_add(1) & m) as usize);
    let at = |i: usize, j: usize| lattice[(j * LATTICE + i) % (LATTICE * LATTICE)];
    let (v00, v10, v01, v11) = (at(i0, j0), at(i1, j0), at(i0, j1), at(i1, j1));
    let top = v00 + (v10 - v00) * su;
    let bottom = v01 + (v11 - v01) * su;
    top + (bottom - top) * sv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn textures_evaluate_as_documented() {
        let mut tables = NoiseTables::default();
        for seed in [7, 8] {
            tables.prepare(&Surface::Noise { rgb_a: [0; 3], rgb_b: [0; 3], scale_m: 1.0, seed });
        }
        let tables = &tables;
        let checker = Texture::new(&Surface::Checker { rgb_a: [0, 0, 0], rgb_b: [255, 255, 255], cell_m: 0.1 }, tables);
        assert_eq!(checker.eval(0.05, 0.05), [0.0; 3]);
        assert_eq!(checker.eval(0.15, 0.05), [255.0; 3]);
        assert_eq!(checker.eval(-0.05, 0.05), [255.0; 3]);
        let stripes = Texture::new(
            &Surface::Stripes { rgb_a: [10, 10, 10], rgb_b: [20, 20, 20], period_m: 0.2, angle_rad: 0.0 },
            tables,
        );
        assert_eq!(stripes.eval(0.05, 3.0), [10.0; 3]);
        assert_eq!(stripes.eval(0.15, -3.0), [20.0; 3]);
        let noise =
            Texture::new(&Surface::Noise { rgb_a: [0, 0, 0], rgb_b: [200, 100, 50], scale_m: 0.05, seed: 7 }, tables);
        let mut lo = f32::MAX;
        let mut hi = f32::MIN;
        for k in 0..400 {
            let c = noise.eval(f64::from(k) * 0.013, f64::from(k % 17) * 0.021);
            assert!(c[0] >= 0.0 && c[0] <= 200.0 && (c[1] - 0.5 * c[0]).abs() < 1e-3);
            lo = lo.min(c[0]);
            hi = hi.max(c[0]);
        }
        assert!(hi - lo > 60.0, "noise varies: {lo}..{hi}");
        // Smooth: nearby points have nearby values.
        let d = (noise.eval(0.3, 0.3)[0] - noise.eval(0.3005, 0.3)[0]).abs();
        assert!(d < 10.0, "{d}");
        // Deterministic from the seed, and the seed matters.
        let other =
            Texture::new(&Surface::Noise { rgb_a: [0, 0, 0], rgb_b: [200, 100, 50], scale_m: 0.05, seed: 8 }, tables);
        assert_eq!(noise.eval(0.123, 0.456), noise.eval(0.123, 0.456));
        assert_ne!(noise.eval(0.123, 0.456), other.eval(0.123, 0.456));
        // Degenerate parameters fall back to the first colour.
        let bad = Texture::new(&Surface::Checker { rgb_a: [1, 2, 3], rgb_b: [4, 5, 6], cell_m: 0.0 }, tables);
        assert_eq!(bad, Texture::Plain([1.0, 2.0, 3.0]));
    }
}
