//! Matching segments against targets, and the answer to each query form.

use gam_core::nalgebra::Point3;
use gam_core::wire::{Frame, ObjectKind};
use gam_core::PixelPoint;

use super::colour::{self, SegmentColour};
use super::geom::{distance_to_convex, Xy};
use super::query::Target;
use super::segment::{Segment, Segmentation};

/// Thresholds of the matching.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchConfig {
    /// A segment has a colour name when its distance to it is at most this...
    pub colour_max: f32,
    /// ... and at most this more than its distance to the nearest other palette colour
    /// (chromatic ones only, for white, gray and black), or at most `colour_relative`
    /// times that distance...
    pub colour_margin: f32,
    pub colour_relative: f32,
    /// ... and at most this many times that distance (plus one): dark segments are near
    /// every colour in absolute terms.
    pub colour_ratio: f32,
    /// Kinds fit below this likelihood are rejected.
    pub min_kind: f64,
    /// Sizes fit below this are rejected.
    pub min_size: f64,
    /// Clearance of a free spot from every segment's footprint, metres.
    pub free_clearance_m: f64,
    /// How far from the asked spot a free one is looked for, metres.
    pub free_search_m: f64,
    /// How far a covering cup's footprint may lie from where the block was, metres.
    pub cover_tolerance_m: f64,
}

impl Default for MatchConfig {
    /// The measured thresholds (see the comment inside).
    fn default() -> Self {
        // Measured by `tests::measure_colour_distances` (160 frames, ID and OOD light,
        // textured tables, hue shifts of +-12 degrees) and the scenario-like sweep:
        // hue-shifted task colours stay within 41 of their name (blue shifted towards
        // cyan is the farthest: CIELAB is stretched there), with at most 4.0 more than
        // the nearest other name or 1.32 times its distance (orange shifted towards
        // red); no exact palette colour of another name passes a margin of 4 or a ratio
        // up to 1.5 for a chromatic name, whatever the absolute bound (a margin of 6 lets
        // 2 to 9 in 800 pass for red, orange and purple). The absolute bound only rejects
        // colours far from every name.
        Self {
            colour_max: 45.0,
            colour_margin: 4.0,
            colour_relative: 1.4,
            colour_ratio: 2.5,
            min_kind: 0.25,
            min_size: 0.05,
            free_clearance_m: 0.05,
            free_search_m: 0.3,
            cover_tolerance_m: 0.02,
        }
    }
}

const ACHROMATIC: [&str; 3] = ["white", "gray", "black"];

/// The colour distance to `name` when the segment has that colour name (see
/// [`MatchConfig`]), else `Err` with the distance and the nearest name.
pub fn colour_match(c: &SegmentColour, name: &str, cfg: &MatchConfig) -> Result<f32, (f32, &'static str)> {
    let Some(d) = colour::distance_to(c, name) else { return Err((f32::INFINITY, "unknown")) };
    let achromatic = ACHROMATIC.contains(&name);
    let (mut other, mut other_name) = (f32::INFINITY, "none");
    for p in colour::palette() {
        if p.name == name || (achromatic && ACHROMATIC.contains(&p.name)) {
            continue;
        }
        let e = colour::distance(c, p);
        if e < other {
            (other, other_name) = (e, p.name);
        }
    }
    let near_enough =
        (d - other <= cfg.colour_margin && d <= cfg.colour_ratio * other + 1.0) || d <= cfg.colour_relative * other;
    if d <= cfg.colour_max && near_enough {
        Ok(d)
    } else {
        Err((d, if other < d { other_name } else { "none" }))
    }
}

/// How a segment fits a target.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub segment: usize,
    /// 0..1, higher is better.
    pub score: f64,
    pub colour_d: Option<f32>,
    pub kind: f64,
    pub size: Option<f64>,
}

/// The fit of a segment, or why it does not fit.
pub fn fit(s: &Segment, t: &Target, cfg: &MatchConfig) -> Result<Fit, String> {
    let mut score = 1.0;
    let mut colour_d = None;
    if let Some(name) = t.colour {
        match colour_match(&s.colour, name, cfg) {
            Ok(d) => {
                colour_d = Some(d);
                score *= f64::from((-(d / 15.0).powi(2)).exp());
            }
            Err((d, near)) if t.colour_required => return Err(format!("colour {d:.0} from {name} (nearer {near})")),
            Err((d, _)) => {
                colour_d = Some(d);
                score *= 0.5 * f64::from((-(d / 15.0).powi(2)).exp());
            }
        }
    }
    let mut kind = 1.0;
    let mut size = None;
    if let Some(k) = t.kind {
        kind = s.shape.kind_likelihood(k);
        if kind < cfg.min_kind {
            let (best, _) = s.shape.best_kind();
            return Err(format!("shape of a {} ({} {kind:.2})", best.name(), k.name()));
        }
        score *= kind;
        if let Some(sz) = t.size_m {
            let f = s.shape.size_fit(k, sz);
            if f < cfg.min_size {
                return Err(format!(
                    "size {:.3} x {:.3} x {:.3} m, described {:.3} x {:.3} x {:.3}",
                    s.shape.footprint.length_m, s.shape.footprint.width_m, s.shape.height_m, sz[0], sz[1], sz[2]
                ));
            }
            size = Some(f);
            score *= f;
        }
    }
    Ok(Fit { segment: s.index, score, colour_d, kind, size })
}

/// The best fitting segment (highest score, then lowest index), or a summary of why
/// none fits.
pub fn best(seg: &Segmentation, t: &Target, cfg: &MatchConfig, keep: impl Fn(&Segment) -> bool) -> Result<Fit, String> {
    let mut best: Option<Fit> = None;
    let mut near_miss: Option<(f64, String)> = None;
    for s in seg.segments.iter().filter(|s| keep(s)) {
        match fit(s, t, cfg) {
            Ok(f) => {
                if best.as_ref().is_none_or(|b| f.score > b.score) {
                    best = Some(f);
                }
            }
            Err(why) => {
                // Remember the largest rejected segment's reason.
                let a = s.area_px as f64;
                if near_miss.as_ref().is_none_or(|(b, _)| a > *b) {
                    near_miss =
                        Some((a, format!("segment {} at ({:.0}, {:.0}): {why}", s.index, s.point.x_px, s.point.y_px)));
                }
            }
        }
    }
    best.ok_or_else(|| match near_miss {
        Some((_, why)) => format!("no segment fits; the largest one rejected: {why}"),
        None => "no segment in view".to_owned(),
    })
}

/// A readable account of a fit.
pub fn describe_fit(seg: &Segmentation, f: &Fit) -> String {
    let s = &seg.segments[f.segment];
    let ((name, d), _) = colour::nearest(&s.colour);
    let (kind, _) = s.shape.best_kind();
    let mut out = format!(
        "segment {} ({name} {d:.0}, looks like a {}, {:.3} x {:.3} x {:.3} m; kind fit {:.2}",
        s.index,
        kind.name(),
        s.shape.footprint.length_m,
        s.shape.footprint.width_m,
        s.shape.height_m,
        f.kind
    );
    if let Some(c) = f.colour_d {
        out.push_str(&format!(", colour {c:.1}"));
    }
    if let Some(z) = f.size {
        out.push_str(&format!(", size fit {z:.2}"));
    }
    out.push_str(&format!(", score {:.2})", f.score));
    out
}

/// Whether a segment is an open container (bowl or bin).
pub fn is_container(s: &Segment) -> bool {
    s.shape.is_concave() && matches!(s.shape.best_kind().0, ObjectKind::Bowl | ObjectKind::Bin)
}

/// The container segment whose footprint holds `s`'s footprint centre, if any.
pub fn container_of<'a>(seg: &'a Segmentation, s: &Segment) -> Option<&'a Segment> {
    seg.segments.iter().find(|c| {
        c.index != s.index && is_container(c) && distance_to_convex(&c.shape.hull_m, s.shape.footprint.centre_m) == 0.0
    })
}

/// The pixel of a base-frame table point (x, y at the table's height) in the frame.
pub fn project_table_point(frame: &Frame, xy: Xy, table_z_m: f64) -> Option<PixelPoint> {
    let (px, _) = frame.camera().project_base(&Point3::new(xy[0], xy[1], table_z_m))?;
    px.is_inside(frame.rgb.width_px, frame.rgb.height_px).then_some(px)
}

/// The free table spot nearest `xy` (rings of 1 cm, 24 directions each): at least the
/// clearance from every segment's footprint, inside the workspace, and seen as bare
/// table at its pixel. Returns the spot and its pixel.
pub fn free_spot(
    frame: &Frame,
    seg: &Segmentation,
    xy: Xy,
    cfg: &MatchConfig,
    workspace: ([f64; 2], [f64; 2]),
) -> Option<(Xy, PixelPoint)> {
    let (wx, wy) = workspace;
    let free = |p: Xy| -> Option<PixelPoint> {
        let inside = p[0] >= wx[0] + 0.03 && p[0] <= wx[1] - 0.03 && p[1] >= wy[0] + 0.03 && p[1] <= wy[1] - 0.03;
        if !inside {
            return None;
        }
        if seg.segments.iter().any(|s| distance_to_convex(&s.shape.hull_m, p) < cfg.free_clearance_m) {
            return None;
        }
        let px = project_table_point(frame, p, seg.table_z_m)?;
        let bare = seg.segment_at(px).is_none() && seg.height_at(px).abs() < 0.004;
        bare.then_some(px)
    };
    let rings = (cfg.free_search_m / 0.01).round() as usize;
    for ring in 0..=rings {
        let r = ring as f64 * 0.01;
        let steps = if ring == 0 { 1 } else { 24 };
        for k in 0..steps {
            let a = k as f64 * std::f64::consts::TAU / steps as f64;
            let p = [xy[0] + r * a.cos(), xy[1] + r * a.sin()];
            if let Some(px) = free(p) {
                return Some((p, px));
            }
        }
    }
    None
}
