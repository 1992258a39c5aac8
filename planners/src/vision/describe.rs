//! What a segment looks like: its colour, its footprint and shape cues from depth, and
//! how well it fits an object kind and a described size.
//!
//! Shape cues, from the segment's back-projected points (base x, y and height above the
//! table):
//! - footprint: the minimum-area rectangle of the points' xy hull (a camera looking down
//!   at the table sees each object's top, and its sides project inside the footprint);
//! - height: the 98th percentile of the heights;
//! - fill: hull area over rectangle area (about pi/4 for round footprints, 1 for boxes);
//! - top cover: the share of the footprint's grid cells whose highest point is near the
//!   object's height (a flat top covers it; a ball's cap or a container's rim does not);
//! - interior high: the share of the cells of the footprint's inner region (the middle
//!   60% each way) that hold a point above 60% of the height: closed objects fill it,
//!   open containers (bowls, bins) show their floor there or nothing at all;
//! - flatness: plates are thin and wide.

use gam_core::wire::ObjectKind;

use super::colour::SegmentColour;
use super::geom::{convex_hull, min_area_rect, polygon_area, xy, Rect, Xy};

/// Shape cues of a segment (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Shape {
    pub footprint: Rect,
    /// Convex hull of the points' xy, counter-clockwise.
    pub hull_m: Vec<Xy>,
    /// Height above the table (98th percentile).
    pub height_m: f64,
    /// The lowest visible part (3rd percentile of heights).
    pub bottom_m: f64,
    /// The floor: 10th percentile of the heights in the inner region (the bottom when it
    /// has no points).
    pub floor_m: f64,
    pub fill: f64,
    pub top_cover: f64,
    pub interior_high: f64,
}

/// The logistic function.
fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The `q` quantile (0..1) of `values` (reordered in place); NaN when empty.
fn percentile(values: &mut [f32], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let k = ((values.len() - 1) as f64 * q).round() as usize;
    let (_, v, _) = values.select_nth_unstable_by(k, f32::total_cmp);
    f64::from(*v)
}

impl Shape {
    /// Evidence of an open container (a bowl or a bin), 0..1.
    pub fn concavity(&self) -> f64 {
        if self.height_m < 0.02 {
            return 0.0;
        }
        sigmoid((0.5 - self.interior_high) / 0.08)
    }

    /// Whether it looks like an open container.
    pub fn is_concave(&self) -> bool {
        self.concavity() > 0.5
    }

    /// Evidence of a round footprint, 0..1.
    pub fn roundness(&self) -> f64 {
        sigmoid((0.89 - self.fill) / 0.025)
    }

    /// Evidence of a flat top covering the footprint, 0..1.
    pub fn capped(&self) -> f64 {
        sigmoid((self.top_cover - 0.82) / 0.03)
    }

    /// Evidence of a flat, wide object (a plate), 0..1.
    pub fn flatness(&self) -> f64 {
        let thin = sigmoid((0.028 - self.height_m) / 0.003);
        let wide = sigmoid((self.footprint.length_m - 2.5 * self.height_m) / 0.005);
        thin * wide
    }

    /// How well the cues fit a kind, 0..1 (sizes aside).
    pub fn kind_likelihood(&self, kind: ObjectKind) -> f64 {
        let (c, r, t, f) = (self.concavity(), self.roundness(), self.capped(), self.flatness());
        match kind {
            ObjectKind::Block => (1.0 - c) * (1.0 - r) * t * (1.0 - f),
            ObjectKind::Cylinder | ObjectKind::Cup => (1.0 - c) * r * t * (1.0 - f),
            ObjectKind::Ball => (1.0 - c) * r * (1.0 - t) * (1.0 - f),
            ObjectKind::Bowl => c * r * (1.0 - f),
            ObjectKind::Bin => c * (1.0 - r) * (1.0 - f),
            ObjectKind::Plate => f * (1.0 - c),
        }
    }

    /// The kind the cues fit best, with its likelihood.
    pub fn best_kind(&self) -> (ObjectKind, f64) {
        let mut best = (ObjectKind::Block, -1.0);
        for k in ObjectKind::ALL {
            if k == ObjectKind::Cup {
                continue; // a cup is a cylinder to the shape cues; sizes tell them apart.
            }
            let l = self.kind_likelihood(k);
            if l > best.1 {
                best = (k, l);
            }
        }
        best
    }

    /// Measured (length, width, height) against a described size for `kind`, 0..1: the
    /// product over the three of a Gaussian in the log ratio (sigma 0.25).
    pub fn size_fit(&self, kind: ObjectKind, size_m: [f64; 3]) -> f64 {
        let described = match kind {
            ObjectKind::Block | ObjectKind::Bin => [size_m[0].max(size_m[1]), size_m[0].min(size_m[1]), size_m[2]],
            _ => [size_m[0], size_m[0], size_m[2]],
        };
        let measured = [self.footprint.length_m, self.footprint.width_m, self.height_m];
        let mut s = 1.0;
        for (m, d) in measured.iter().zip(described) {
            let r = (m.max(1e-3) / d.max(1e-3)).ln();
            s *= (-(r * r) / (2.0 * 0.25 * 0.25)).exp();
        }
        s
    }
}

/// Footprints narrower than this are slivers, not objects.
pub const MIN_WIDTH_M: f64 = 0.004;

/// Shape cues of a set of points (base x, y, height); `None` for fewer than 3 points or
/// a sliver of a footprint.
pub fn shape(points: &[[f32; 3]]) -> Option<Shape> {
    if points.len() < 3 {
        return None;
    }
    let step = (points.len() / 4000).max(1);
    let xy: Vec<Xy> = points.iter().step_by(step).map(xy).collect();
    let hull = convex_hull(&xy);
    let footprint = min_area_rect(&hull)?;
    // A sliver (a wall seen edge-on, cut off at a grazing angle) is no object.
    if footprint.width_m < MIN_WIDTH_M {
        return None;
    }
    let mut hs: Vec<f32> = points.iter().map(|p| p[2]).collect();
    let height = percentile(&mut hs, 0.98);
    let bottom = percentile(&mut hs, 0.03);
    let fill =
        if footprint.area_m2() > 1e-9 { (polygon_area(&hull) / footprint.area_m2()).clamp(0.0, 1.0) } else { 1.0 };
    // A grid over the footprint, in its own axes.
    let cell = (footprint.length_m / 14.0).max(0.006);
    let nu = (footprint.length_m / cell).ceil() as usize + 1;
    let nv = (footprint.width_m / cell).ceil() as usize + 1;
    let mut top = vec![f32::NEG_INFINITY; nu * nv];
    let (hl, hw) = (0.5 * footprint.length_m, 0.5 * footprint.width_m);
    let inner = |l: Xy| l[0].abs() < 0.3 * footprint.length_m && l[1].abs() < 0.3 * footprint.width_m;
    let mut inner_heights: Vec<f32> = Vec::new();
    for p in points {
        let l = footprint.to_local(super::geom::xy(p));
        let iu = (((l[0] + hl) / cell).floor().max(0.0) as usize).min(nu - 1);
        let iv = (((l[1] + hw) / cell).floor().max(0.0) as usize).min(nv - 1);
        let t = &mut top[iu * nv + iv];
        *t = t.max(p[2]);
        if inner(l) {
            inner_heights.push(p[2]);
        }
    }
    let (mut any, mut high) = (0usize, 0usize);
    let (mut inner_cells, mut inner_high) = (0usize, 0usize);
    for iu in 0..nu {
        for iv in 0..nv {
            let t = f64::from(top[iu * nv + iv]);
            let centre = [(iu as f64 + 0.5) * cell - hl, (iv as f64 + 0.5) * cell - hw];
            if t.is_finite() {
                any += 1;
                if t >= 0.85 * height {
                    high += 1;
                }
            }
            if inner(centre) {
                inner_cells += 1;
                if t.is_finite() && t >= 0.6 * height {
                    inner_high += 1;
                }
            }
        }
    }
    let floor = if inner_heights.is_empty() { bottom } else { percentile(&mut inner_heights, 0.1) };
    Some(Shape {
        footprint,
        hull_m: hull,
        height_m: height,
        bottom_m: bottom,
        floor_m: floor,
        fill,
        top_cover: if any == 0 { 0.0 } else { high as f64 / any as f64 },
        interior_high: if inner_cells == 0 { 1.0 } else { inner_high as f64 / inner_cells as f64 },
    })
}

/// The median white-balanced colour of a segment's pixels. Clipped pixels (a `raw`
/// channel at 254 or more) and very dark ones are left out while at least a tenth of the
/// pixels (and 12) remain. Failing that, a segment clipped white in all three channels
/// is white; otherwise all its pixels are used.
pub fn median_colour(linear: &[[f32; 3]], raw: &[[u8; 3]]) -> SegmentColour {
    let clipped = |r: &[u8; 3]| r.iter().any(|&v| v >= 254);
    let good = |r: &[u8; 3]| !clipped(r) && r.iter().map(|&v| u32::from(v)).sum::<u32>() >= 24;
    let n_good = raw.iter().filter(|r| good(r)).count();
    let enough = n_good >= 12 && n_good * 10 >= raw.len();
    if !enough {
        let white = raw.iter().filter(|r| r.iter().all(|&v| v >= 254)).count();
        if white * 2 > raw.len() {
            return SegmentColour::from_linear([1.0; 3]);
        }
    }
    let mut ch: [Vec<f32>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    for (c, r) in linear.iter().zip(raw) {
        if !enough || good(r) {
            for k in 0..3 {
                ch[k].push(c[k]);
            }
        }
    }
    let med = |v: &mut Vec<f32>| if v.is_empty() { 0.0 } else { percentile(v, 0.5) as f32 };
    let [mut r, mut g, mut b] = ch;
    SegmentColour::from_linear([med(&mut r), med(&mut g), med(&mut b)])
}
