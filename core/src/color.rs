//! Colour: the named palette scenario files use, sRGB to CIELAB, and white balance from
//! an image (shades of gray), so that perception can compare colours across lighting.
//!
//! CIELAB conversion goes through the `palette` crate; the white-balance estimate is the
//! shades-of-gray method (Finlayson and Trezzi 2004): the illuminant is the Minkowski
//! p-norm mean of each linear channel over the pixels used.

use palette::{FromColor, Lab, LinSrgb, Srgb};

use crate::image::Rgb8Image;

/// The colour names scenario files may use, with their base sRGB.
pub const PALETTE: [(&str, [u8; 3]); 11] = [
    ("red", [200, 40, 40]),
    ("green", [40, 160, 60]),
    ("blue", [40, 70, 200]),
    ("yellow", [220, 190, 40]),
    ("orange", [235, 120, 30]),
    ("purple", [130, 50, 170]),
    ("white", [228, 228, 222]),
    ("gray", [128, 128, 128]),
    ("brown", [120, 75, 40]),
    ("pink", [235, 120, 170]),
    ("black", [30, 30, 30]),
];

/// The sRGB of a palette colour.
pub fn color_rgb(name: &str) -> Option<[u8; 3]> {
    PALETTE.iter().find(|(n, _)| *n == name).map(|(_, c)| *c)
}

/// A CIELAB colour (D65): `l` 0..100, `a` green(-)..red(+), `b` blue(-)..yellow(+).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabColor {
    pub l: f32,
    pub a: f32,
    pub b: f32,
}

impl LabColor {
    /// Chroma, the distance from gray.
    pub fn chroma(&self) -> f32 {
        self.a.hypot(self.b)
    }

    /// Hue angle, radians in (-pi, pi].
    pub fn hue_rad(&self) -> f32 {
        self.b.atan2(self.a)
    }

    /// Distance in the (a, b) plane plus `l_weight` times the lightness difference: with
    /// a small `l_weight` it compares colours under different light intensities.
    pub fn distance(&self, other: &LabColor, l_weight: f32) -> f32 {
        let da = self.a - other.a;
        let db = self.b - other.b;
        let dl = (self.l - other.l) * l_weight;
        (da * da + db * db + dl * dl).sqrt()
    }
}

/// sRGB (8 bit) to linear RGB, 0..1: palette's conversion, looked up per channel (it is
/// per channel, and a table of its 256 results gives the same bits without a `powf` per
/// pixel).
pub fn srgb_to_linear(rgb: [u8; 3]) -> [f32; 3] {
    static TABLE: std::sync::OnceLock<[f32; 256]> = std::sync::OnceLock::new();
    let t = TABLE.get_or_init(|| {
        let mut t = [0f32; 256];
        for (v, slot) in (0u8..=255).zip(t.iter_mut()) {
            let l: LinSrgb<f32> = Srgb::new(v, 0, 0).into_format::<f32>().into_linear();
            *slot = l.red;
        }
        t
    });
    [t[usize::from(rgb[0])], t[usize::from(rgb[1])], t[usize::from(rgb[2])]]
}

/// Linear RGB (0..1, may exceed 1 after white balance) to CIELAB.
pub fn linear_to_lab(rgb: [f32; 3]) -> LabColor {
    let lab = Lab::from_color(LinSrgb::new(rgb[0].max(0.0), rgb[1].max(0.0), rgb[2].max(0.0)));
    LabColor { l: lab.l, a: lab.a, b: lab.b }
}

/// sRGB (8 bit) to CIELAB.
pub fn srgb_to_lab(rgb: [u8; 3]) -> LabColor {
    linear_to_lab(srgb_to_linear(rgb))
}

/// Per-channel gains that map the estimated illuminant to neutral gray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WhiteBalance {
    /// Multiplies linear R, G, B.
    pub gain: [f32; 3],
}

impl Default for WhiteBalance {
    fn default() -> Self {
        Self { gain: [1.0; 3] }
    }
}

impl WhiteBalance {
    /// Shades of gray over the pixels where `use_pixel(index)` is true (all when it
    /// always is), with Minkowski norm `p` (1 = gray world, large = white patch; 6 is the
    /// usual choice). The gains keep the mean of the three channels, so overall
    /// brightness is unchanged. Returns the identity when no pixel is used.
    pub fn shades_of_gray(image: &Rgb8Image, p: f32, mut use_pixel: impl FnMut(usize) -> bool) -> Self {
        let lut = linear_lut();
        // |linear value|^p for each 8-bit value: the same numbers as a powf per pixel.
        let powed: [f64; 256] = std::array::from_fn(|v| f64::from(lut[v]).powf(f64::from(p)));
        let mut sums = [0f64; 3];
        let mut n = 0usize;
        // Every second pixel in each direction is plenty for a global estimate.
        let (w, h) = (image.width_px as usize, image.height_px as usize);
        for y in (0..h).step_by(2) {
            for x in (0..w).step_by(2) {
                let i = y * w + x;
                if !use_pixel(i) {
                    continue;
                }
                let px = &image.data[i * 3..i * 3 + 3];
                for k in 0..3 {
                    sums[k] += powed[px[k] as usize];
                }
                n += 1;
            }
        }
        if n == 0 {
            return Self::default();
        }
        let e = sums.map(|s| (s / n as f64).powf(1.0 / f64::from(p)).max(1e-6));
        let mean = (e[0] + e[1] + e[2]) / 3.0;
        Self { gain: e.map(|v| (mean / v) as f32) }
    }

    /// A pixel, white-balanced, in linear RGB.
    pub fn apply(&self, rgb: [u8; 3]) -> [f32; 3] {
        let l = srgb_to_linear(rgb);
        [l[0] * self.gain[0], l[1] * self.gain[1], l[2] * self.gain[2]]
    }

    /// A pixel, white-balanced, in CIELAB.
    pub fn lab(&self, rgb: [u8; 3]) -> LabColor {
        linear_to_lab(self.apply(rgb))
    }
}

/// The sRGB-to-linear table for 8-bit values.
pub fn linear_lut() -> [f32; 256] {
    let mut lut = [0f32; 256];
    for (v, slot) in lut.iter_mut().enumerate() {
        let c = v as f32 / 255.0;
        *slot = if c <= 0.040_45 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) };
    }
    lut
}

/// The palette name nearest to `lab` in the (a, b) plane with lightness weighted by
/// `l_weight`, among `names` (all palette colours when empty), with its distance.
pub fn nearest_named<'a>(lab: &LabColor, names: &[&'a str], l_weight: f32) -> Option<(&'a str, f32)> {
    let candidates: Vec<&'a str> = if names.is_empty() {
        // The palette's names are 'static, which outlives 'a.
        PALETTE.iter().map(|(n, _)| *n).collect()
    } else {
        names.to_vec()
    };
    candidates
        .into_iter()
        .filter_map(|n| color_rgb(n).map(|c| (n, srgb_to_lab(c).distance(lab, l_weight))))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// The light colour of a black body at `kelvin`, normalized so green is 1 (Tanner
/// Helland's fit, good to a few percent between 1000 K and 40000 K): what the scenarios'
/// OOD lighting multiplies surface colours by.
pub fn kelvin_rgb(kelvin: f64) -> [f64; 3] {
    let t = kelvin / 100.0;
    let r = if t <= 66.0 { 255.0 } else { 329.698_727_446 * (t - 60.0).powf(-0.133_204_759_2) };
    let g = if t <= 66.0 {
        99.470_802_586_1 * t.ln() - 161.119_568_166_1
    } else {
        288.122_169_528_3 * (t - 60.0).powf(-0.075_514_849_2)
    };
    let b = if t >= 66.0 {
        255.0
    } else if t <= 19.0 {
        0.0
    } else {
        138.517_731_223_1 * (t - 10.0).ln() - 305.044_792_730_7
    };
    let [r, g, b] = [r, g, b].map(|v: f64| v.clamp(0.0, 255.0));
    let g = g.max(1.0);
    [r / g, 1.0, b / g]
}

/// sRGB (8 bit) to hue (degrees), saturation and value (0..1).
pub fn rgb_to_hsv(c: [u8; 3]) -> (f64, f64, f64) {
    let [r, g, b] = c.map(|v| f64::from(v) / 255.0);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let h = if d < 1e-9 {
        0.0
    } else if max == r {
        60.0 * (((g - b) / d).rem_euclid(6.0))
    } else if max == g {
        60.0 * ((b - r) / d + 2.0)
    } else {
        60.0 * ((r - g) / d + 4.0)
    };
    let s = if max > 0.0 { d / max } else { 0.0 };
    (h, s, max)
}

/// Hue (degrees), saturation and value (0..1) to sRGB (8 bit).
pub fn hsv_to_rgb(h: f64, s: f64, v: f64) -> [u8; 3] {
    let c = v * s;
    let hp = h.rem_euclid(360.0) / 60.0;
    let x = c * (1.0 - (hp % 2.0 - 1.0).abs());
    let (r, g, b) = match hp as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r, g, b].map(|u| ((u + m) * 255.0).round().clamp(0.0, 255.0) as u8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_srgb_table_gives_palettes_bits() {
        for v in 0u8..=255 {
            let rgb = [v, 255 - v, v / 2];
            let l: LinSrgb<f32> = Srgb::new(rgb[0], rgb[1], rgb[2]).into_format::<f32>().into_linear();
            let want = [l.red, l.green, l.blue].map(f32::to_bits);
            assert_eq!(srgb_to_linear(rgb).map(f32::to_bits), want, "{rgb:?}");
        }
    }

    #[test]
    fn lab_of_white_and_red() {
        let w = srgb_to_lab([255, 255, 255]);
        assert!((w.l - 100.0).abs() < 0.5 && w.chroma() < 1.0, "{w:?}");
        let r = srgb_to_lab([255, 0, 0]);
        assert!((r.l - 53.2).abs() < 0.5 && (r.a - 80.1).abs() < 1.0 && (r.b - 67.2).abs() < 1.0, "{r:?}");
        let lut = linear_lut();
        for v in [0u8, 10, 128, 255] {
            assert!((lut[v as usize] - srgb_to_linear([v, v, v])[0]).abs() < 1e-5);
        }
    }

    #[test]
    fn white_balance_undoes_a_warm_light() {
        // A gray scene lit by a warm light (R x1.3, B x0.6 in linear terms).
        let warm = |c: [u8; 3]| {
            let l = srgb_to_linear(c);
            let m = [l[0] * 1.3, l[1], l[2] * 0.6];
            let enc = |v: f32| {
                let v = v.clamp(0.0, 1.0);
                let s = if v <= 0.003_130_8 { v * 12.92 } else { 1.055 * v.powf(1.0 / 2.4) - 0.055 };
                (s * 255.0).round() as u8
            };
            [enc(m[0]), enc(m[1]), enc(m[2])]
        };
        let mut img = Rgb8Image::filled(40, 40, 0);
        for y in 0..40 {
            for x in 0..40 {
                let base = if (x / 10 + y / 10) % 2 == 0 { [150, 150, 150] } else { [90, 90, 90] };
                img.put(x, y, warm(base));
            }
        }
        let wb = WhiteBalance::shades_of_gray(&img, 6.0, |_| true);
        let lab = wb.lab(warm([150, 150, 150]));
        assert!(lab.chroma() < 2.0, "balanced gray has chroma {}", lab.chroma());
        assert!(srgb_to_lab(warm([150, 150, 150])).chroma() > 10.0, "the warm light tints gray");
        // A red object under the warm light stays nearest to red after balancing.
        let red = wb.lab(warm([200, 40, 40]));
        assert_eq!(nearest_named(&red, &["red", "orange", "pink", "purple"], 0.3).map(|x| x.0), Some("red"));
    }
}
