//! Synthetic frames for the tracker tests: a textured background with a textured
//! rectangle (the patch) at a known, sub-pixel position, and flat occluders.

use gam_core::wire::{Frame, FrameHeader};
use gam_core::{DepthImage, InstanceImage, Intrinsics, Pose, Rgb8Image, PROTOCOL_VERSION};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A smooth random texture: a sum of sinusoids around mid-gray.
#[derive(Debug, Clone)]
pub(crate) struct Texture {
    /// (kx, ky, phase, amplitude) of each wave.
    waves: Vec<[f64; 4]>,
}

impl Texture {
    /// `n` waves with wavelengths in `min_wl..max_wl` pixels, random directions and phases.
    pub(crate) fn random(rng: &mut ChaCha8Rng, n: usize, min_wl: f64, max_wl: f64, amp: f64) -> Self {
        let waves = (0..n)
            .map(|_| {
                let wl = rng.gen_range(min_wl..max_wl);
                let dir = rng.gen_range(0.0..std::f64::consts::PI);
                let k = std::f64::consts::TAU / wl;
                [k * dir.cos(), k * dir.sin(), rng.gen_range(0.0..std::f64::consts::TAU), amp]
            })
            .collect();
        Self { waves }
    }

    /// The gray value at (x, y), 0..255.
    pub(crate) fn value(&self, x: f64, y: f64) -> f64 {
        let v: f64 = self.waves.iter().map(|[kx, ky, ph, a]| a * (kx * x + ky * y + ph).sin()).sum();
        (128.0 + v).clamp(0.0, 255.0)
    }
}

/// A background texture and a patch of `patch_size` with its own texture.
#[derive(Debug, Clone)]
pub(crate) struct Scene {
    pub(crate) width_px: u32,
    pub(crate) height_px: u32,
    background: Texture,
    patch: Texture,
    patch_size: (f64, f64),
}

/// The colour of the flat occluders.
pub(crate) const OCCLUDER_RGB: [u8; 3] = [200, 40, 40];

impl Scene {
    pub(crate) fn new(width_px: u32, height_px: u32, seed: u64, patch_size: (f64, f64)) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut background = Texture::random(&mut rng, 3, 10.0, 60.0, 22.0);
        background.waves.extend(Texture::random(&mut rng, 2, 60.0, 120.0, 15.0).waves);
        let mut patch = Texture::random(&mut rng, 4, 8.0, 24.0, 18.0);
        patch.waves.extend(Texture::random(&mut rng, 3, 24.0, 80.0, 18.0).waves);
        Self { width_px, height_px, background, patch, patch_size }
    }

    /// The image with the patch's top-left corner at `patch_at` (none: no patch) and a flat
    /// occluder `(x0, y0, x1, y1)` on top.
    pub(crate) fn render(&self, patch_at: Option<(f64, f64)>, occluder: Option<(f64, f64, f64, f64)>) -> Rgb8Image {
        let mut img = Rgb8Image::filled(self.width_px, self.height_px, 0);
        for row in 0..self.height_px {
            for col in 0..self.width_px {
                let (x, y) = (f64::from(col), f64::from(row));
                let on = |(x0, y0, x1, y1): (f64, f64, f64, f64)| x >= x0 && x < x1 && y >= y0 && y < y1;
                let rgb = if occluder.is_some_and(on) {
                    OCCLUDER_RGB
                } else {
                    let v = match patch_at {
                        Some((px, py)) if on((px, py, px + self.patch_size.0, py + self.patch_size.1)) => {
                            self.patch.value(x - px, y - py)
                        }
                        _ => self.background.value(x, y),
                    };
                    [v.round() as u8, (0.9 * v + 10.0).round() as u8, (0.8 * v + 20.0).round() as u8]
                };
                img.put(col, row, rgb);
            }
        }
        img
    }
}

/// A frame with a dummy header around `rgb`, without instance ids.
pub(crate) fn frame(seq: u64, rgb: Rgb8Image) -> Frame {
    let (w, h) = (rgb.width_px, rgb.height_px);
    Frame {
        header: FrameHeader {
            v: PROTOCOL_VERSION,
            camera: "test".to_string(),
            seq,
            stamp_s: seq as f64 * 0.1,
            intrinsics: Intrinsics::from_hfov(w, h, 1.0),
            T_base_camera: Pose::identity(),
        },
        rgb,
        depth: DepthImage::filled(w, h, 1.0),
        instance: None,
    }
}

/// A frame with instance ids and a gray RGB image of their size.
pub(crate) fn instance_frame(seq: u64, instance: InstanceImage) -> Frame {
    let mut f = frame(seq, Rgb8Image::filled(instance.width_px, instance.height_px, 128));
    f.instance = Some(instance);
    f
}
