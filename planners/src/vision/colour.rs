//! Colour names against white-balanced segment colours.
//!
//! A segment's colour is the per-channel median of its white-balanced linear RGB. It is
//! compared with each palette colour *at the segment's brightness*: the palette colour's
//! linear RGB is scaled so that its luminance equals the segment's, and the two are
//! compared in CIELAB's (a, b) plane, plus a small weight on the unscaled lightness
//! difference (which alone separates white, gray and black). Scaling first makes the
//! distance blind to how strongly a face is lit (Lambert shading multiplies all three
//! channels alike), which a plain Lab distance is not: a shaded face's chroma shrinks
//! with its lightness.
//!
//! Pixels are decoded with a pure 2.2 power law ([`decode_lut`]) rather than the sRGB
//! curve: a light's colour multiplies each channel, and under a power law a scale of the
//! encoded value stays a scale of the decoded one, while the sRGB curve's linear toe
//! bends dark channels (a red face's green and blue) away from it, which white balance
//! then magnifies (a red under a warm light turned pink).

use std::sync::OnceLock;

use gam_core::color::{linear_to_lab, LabColor, PALETTE};

/// Weight of the unscaled lightness difference in [`distance`].
pub const LIGHTNESS_WEIGHT: f32 = 0.12;

/// A palette colour, precomputed.
#[derive(Debug, Clone, Copy)]
pub struct NamedColour {
    pub name: &'static str,
    pub linear: [f32; 3],
    pub luminance: f32,
    pub lab: LabColor,
}

/// The colour of a segment (white-balanced).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentColour {
    /// Median white-balanced linear RGB.
    pub linear: [f32; 3],
    pub lab: LabColor,
}

impl SegmentColour {
    /// From white-balanced linear RGB.
    pub fn from_linear(linear: [f32; 3]) -> Self {
        Self { linear, lab: linear_to_lab(linear) }
    }

    /// Its relative luminance (Y).
    pub fn luminance(&self) -> f32 {
        luminance(self.linear)
    }
}

/// The decoding table: `(v / 255)^2.2` for 8-bit values.
pub fn decode_lut() -> &'static [f32; 256] {
    static L: OnceLock<[f32; 256]> = OnceLock::new();
    L.get_or_init(|| {
        let mut t = [0f32; 256];
        for (v, slot) in t.iter_mut().enumerate() {
            *slot = (v as f32 / 255.0).powf(2.2);
        }
        t
    })
}

/// An 8-bit colour decoded with [`decode_lut`].
pub fn decode(rgb: [u8; 3]) -> [f32; 3] {
    let l = decode_lut();
    [l[rgb[0] as usize], l[rgb[1] as usize], l[rgb[2] as usize]]
}

/// Relative luminance (Y) of linear sRGB.
pub fn luminance(c: [f32; 3]) -> f32 {
    0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]
}

/// The palette with linear values and Lab, computed once.
pub fn palette() -> &'static [NamedColour] {
    static P: OnceLock<Vec<NamedColour>> = OnceLock::new();
    P.get_or_init(|| {
        PALETTE
            .iter()
            .map(|(name, rgb)| {
                let linear = decode(*rgb);
                NamedColour { name, linear, luminance: luminance(linear), lab: linear_to_lab(linear) }
            })
            .collect()
    })
}

/// The palette entry of a colour name.
pub fn named(name: &str) -> Option<&'static NamedColour> {
    palette().iter().find(|c| c.name == name)
}

/// Distance between a segment's colour and a palette colour (see the module docs).
pub fn distance(seg: &SegmentColour, c: &NamedColour) -> f32 {
    let k = seg.luminance() / c.luminance.max(1e-6);
    let scaled = linear_to_lab([c.linear[0] * k, c.linear[1] * k, c.linear[2] * k]);
    let (da, db) = (seg.lab.a - scaled.a, seg.lab.b - scaled.b);
    let dl = (seg.lab.l - c.lab.l) * LIGHTNESS_WEIGHT;
    (da * da + db * db + dl * dl).sqrt()
}

/// Distance to a named palette colour; `None` for a name not in the palette.
pub fn distance_to(seg: &SegmentColour, name: &str) -> Option<f32> {
    named(name).map(|c| distance(seg, c))
}

/// The nearest palette name and its distance, and the second nearest.
pub fn nearest(seg: &SegmentColour) -> ((&'static str, f32), (&'static str, f32)) {
    let mut all: Vec<(&'static str, f32)> = palette().iter().map(|c| (c.name, distance(seg, c))).collect();
    all.sort_by(|a, b| a.1.total_cmp(&b.1));
    let second = all.get(1).copied().unwrap_or(("none", f32::INFINITY));
    (all.first().copied().unwrap_or(("none", f32::INFINITY)), second)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shaded_palette_colour_is_still_its_name() {
        for c in palette() {
            for k in [0.05f32, 0.3, 1.0] {
                let seg = SegmentColour::from_linear(c.linear.map(|v| v * k));
                let ((name, d), _) = nearest(&seg);
                if !matches!(c.name, "white" | "gray" | "black") {
                    assert_eq!(name, c.name, "{} at {k}: {d}", c.name);
                }
                assert!(distance(&seg, c) < 12.0, "{} at {k}: {}", c.name, distance(&seg, c));
            }
        }
    }
}
