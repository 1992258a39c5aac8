//! Oriented 3D boxes from segment points: outlier rejection, the minimum-area rectangle
//! of the footprint (rotating calipers on the convex hull), and the height from the table
//! (or the lowest visible point, for a lifted object) to the visible top.

use gam_core::geometry::OrientedBox3;
use gam_core::nalgebra::{UnitQuaternion, Vector3};

use super::segment::{median, percentile, TablePlane};

/// Tunables of the box fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitParams {
    /// Points farther from the median (x, y) than the median distance plus this many
    /// scaled MADs (plus `outlier_margin_m`) are outliers.
    pub outlier_mads: f32,
    pub outlier_margin_m: f32,
    /// The visible top: this fraction of the heights (0..1).
    pub top_quantile: f32,
    /// The lowest visible point: this fraction of the heights.
    pub bottom_quantile: f32,
    /// A lowest visible point within this height of the table means the object stands on
    /// the table (its bottom is the table), metres.
    pub on_table_m: f32,
    /// Radius of the neighbourhood whose table samples give the local table height.
    pub table_radius_m: f32,
}

impl Default for FitParams {
    fn default() -> Self {
        Self {
            outlier_mads: 3.5,
            outlier_margin_m: 0.01,
            top_quantile: 0.98,
            bottom_quantile: 0.02,
            on_table_m: 0.01,
            table_radius_m: 0.15,
        }
    }
}

/// A rectangle in the plane: centre, side lengths along its axes, angle of the first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub center: [f64; 2],
    pub size: [f64; 2],
    pub angle_rad: f64,
}

/// Convex hull (Andrew's monotone chain), counter-clockwise, without repeats; a point
/// whose turn (cross product, square units) is at most `collinear` is left out (0: only
/// exactly collinear and reflex points; a small positive value also drops near-collinear
/// ones). Non-finite points are ignored.
pub fn convex_hull(points: &[[f64; 2]], collinear: f64) -> Vec<[f64; 2]> {
    let mut pts: Vec<[f64; 2]> = points.iter().copied().filter(|p| p[0].is_finite() && p[1].is_finite()).collect();
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * pts.len());
    for &p in &pts {
        while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= collinear {
            hull.pop();
        }
        hull.push(p);
    }
    let lower = hull.len() + 1;
    for &p in pts.iter().rev().skip(1) {
        while hull.len() >= lower && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= collinear {
            hull.pop();
        }
        hull.push(p);
    }
    hull.pop();
    hull
}

/// A rectangle found by rotating calipers: its centre, its extents along and across the
/// hull edge it lies on, and that edge's unit direction (`[1, 0]` for a single point).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaliperRect {
    pub center: [f64; 2],
    pub extents: [f64; 2],
    pub dir: [f64; 2],
}

/// The minimum-area rectangle around a convex hull (one side on a hull edge, checked
/// edge by edge); a later edge wins only if its area is smaller by more than `tie`.
/// `None` for an empty hull.
pub fn min_area_caliper(hull: &[[f64; 2]], tie: f64) -> Option<CaliperRect> {
    match hull.len() {
        0 => return None,
        1 => return Some(CaliperRect { center: hull[0], extents: [0.0, 0.0], dir: [1.0, 0.0] }),
        _ => {}
    }
    let mut best: Option<(f64, CaliperRect)> = None;
    for k in 0..hull.len() {
        let (p, q) = (hull[k], hull[(k + 1) % hull.len()]);
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        let len = dx.hypot(dy);
        if len < 1e-12 {
            continue;
        }
        let (ux, uy) = (dx / len, dy / len);
        let (mut u0, mut u1, mut v0, mut v1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for h in hull {
            let u = h[0] * ux + h[1] * uy;
            let v = -h[0] * uy + h[1] * ux;
            u0 = u0.min(u);
            u1 = u1.max(u);
            v0 = v0.min(v);
            v1 = v1.max(v);
        }
        let area = (u1 - u0) * (v1 - v0);
        if best.as_ref().is_none_or(|b| area < b.0 - tie) {
            let (cu, cv) = (0.5 * (u0 + u1), 0.5 * (v0 + v1));
            let rect = CaliperRect {
                center: [cu * ux - cv * uy, cu * uy + cv * ux],
                extents: [u1 - u0, v1 - v0],
                dir: [ux, uy],
            };
            best = Some((area, rect));
        }
    }
    best.map(|b| b.1)
}

/// The minimum-area rectangle around `points` (rotating calipers on their hull), `None`
/// for no points.
pub fn min_area_rect(points: &[[f64; 2]]) -> Option<Rect> {
    let r = min_area_caliper(&convex_hull(points, 0.0), 1e-15)?;
    Some(Rect { center: r.center, size: r.extents, angle_rad: r.dir[1].atan2(r.dir[0]) })
}

/// Folds a rectangle's angle into (-pi/4, pi/4], swapping its sides for quarter turns.
pub fn canonical(mut r: Rect) -> Rect {
    let q = std::f64::consts::FRAC_PI_2;
    while r.angle_rad > q / 2.0 {
        r.angle_rad -= q;
        r.size.swap(0, 1);
    }
    while r.angle_rad <= -q / 2.0 {
        r.angle_rad += q;
        r.size.swap(0, 1);
    }
    r
}

/// Indices of the points that are not (x, y) outliers: farther from the median point
/// than the median distance plus `outlier_mads` scaled MADs plus the margin.
pub fn inliers(points: &[[f32; 3]], p: &FitParams) -> Vec<usize> {
    let mut xs: Vec<f32> = points.iter().map(|q| q[0]).collect();
    let mut ys: Vec<f32> = points.iter().map(|q| q[1]).collect();
    let (mx, my) = (median(&mut xs), median(&mut ys));
    let d: Vec<f32> = points.iter().map(|q| (q[0] - mx).hypot(q[1] - my)).collect();
    let mut dd = d.clone();
    let md = median(&mut dd);
    let mut dev: Vec<f32> = d.iter().map(|v| (v - md).abs()).collect();
    let mad = median(&mut dev);
    let limit = md + p.outlier_mads * 1.4826 * mad + p.outlier_margin_m;
    (0..points.len()).filter(|&i| d[i] <= limit).collect()
}

/// What the segment's outline says about the object's support.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Support {
    /// The object meets the table (its outline is depth-continuous with the table).
    pub touches_table: bool,
    /// The lowest z where a nearer surface borders the segment (something in front hides
    /// the object's lower part there).
    pub hidden_below_z_m: Option<f32>,
}

/// The oriented box of a segment's base-frame points: footprint from the minimum-area
/// rectangle of the inliers' (x, y), grown by `pixel_m` (the footprint of one pixel, as
/// pixel centres lie inside the outline), yaw folded into (-pi/4, pi/4]; bottom at the
/// local table height when the lowest visible point is near it, when the object meets
/// the table, or when something in front hides its lowest visible part, else at that
/// point (an object in the air); top at the top quantile. `None` for fewer than 3
/// inliers.
pub fn fit_box(
    points: &[[f32; 3]],
    plane: Option<&TablePlane>,
    pixel_m: f32,
    support: Support,
    p: &FitParams,
) -> Option<OrientedBox3> {
    let keep = inliers(points, p);
    if keep.len() < 3 {
        return None;
    }
    let xy: Vec<[f64; 2]> = keep.iter().map(|&i| [f64::from(points[i][0]), f64::from(points[i][1])]).collect();
    let rect = canonical(min_area_rect(&xy)?);
    let mut z: Vec<f32> = keep.iter().map(|&i| points[i][2]).collect();
    let top = percentile(&mut z, p.top_quantile);
    let low = percentile(&mut z, p.bottom_quantile);
    let bottom = match plane {
        Some(pl) => {
            let table = pl.local_z_at(rect.center[0] as f32, rect.center[1] as f32, p.table_radius_m);
            let hidden_below = support.hidden_below_z_m.is_some_and(|z| z <= low + p.on_table_m);
            if low - table < p.on_table_m || support.touches_table || hidden_below {
                table
            } else {
                low
            }
        }
        None => low,
    };
    let (top, bottom) = (f64::from(top), f64::from(bottom));
    let height = (top - bottom).max(0.002);
    let grow = f64::from(pixel_m.max(0.0));
    Some(OrientedBox3::new(
        Vector3::new(rect.center[0], rect.center[1], bottom + 0.5 * height),
        Vector3::new(rect.size[0] + grow, rect.size[1] + grow, height),
        UnitQuaternion::from_euler_angles(0.0, 0.0, rect.angle_rad),
    ))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn min_area_rect_of_a_rotated_rectangle() {
        let (a, c) = (0.4f64, [0.3, -0.1]);
        let mut pts = Vec::new();
        for i in 0..=20 {
            for j in 0..=10 {
                let (u, v) = (-0.05 + 0.005 * f64::from(i), -0.025 + 0.005 * f64::from(j));
                pts.push([c[0] + u * a.cos() - v * a.sin(), c[1] + u * a.sin() + v * a.cos()]);
            }
        }
        let r = canonical(min_area_rect(&pts).unwrap());
        assert!((r.center[0] - c[0]).abs() < 1e-9 && (r.center[1] - c[1]).abs() < 1e-9, "{r:?}");
        assert!((r.angle_rad - a).abs() < 1e-9, "{r:?}");
        assert!((r.size[0] - 0.1).abs() < 1e-9 && (r.size[1] - 0.05).abs() < 1e-9, "{r:?}");
        assert!(min_area_rect(&[]).is_none());
        assert_eq!(convex_hull(&[[0.0, 0.0], [1.0, 0.0], [0.5, 0.0]], 0.0).len(), 2);
    }

    #[test]
    fn fit_box_rejects_outliers_and_stands_on_the_table() {
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let (x, y) = (0.4 + 0.002 * i as f32, 0.1 + 0.002 * j as f32);
                pts.push([x, y, 0.04]);
                pts.push([x, y, 0.005 + 0.0017 * j as f32]);
            }
        }
        pts.push([0.9, 0.5, 0.03]);
        let plane = TablePlane::horizontal(0.0);
        let b = fit_box(&pts, Some(&plane), 0.0, Support::default(), &FitParams::default()).unwrap();
        let c = b.center();
        assert!((c.x - 0.419).abs() < 1e-3 && (c.y - 0.119).abs() < 1e-3, "{c:?}");
        assert!((c.z - 0.02).abs() < 1e-3, "{c:?}");
        assert!((b.extents().x - 0.038).abs() < 1e-3 && (b.extents().z - 0.04).abs() < 1e-3, "{b:?}");
        // Lifted: the bottom is the lowest visible point.
        let lifted: Vec<[f32; 3]> = pts.iter().map(|p| [p[0], p[1], p[2] + 0.2]).collect();
        let b = fit_box(&lifted, Some(&plane), 0.0, Support::default(), &FitParams::default()).unwrap();
        assert!((b.center().z - 0.2225).abs() < 2e-3, "{b:?}");
        // Lifted-looking but hidden below by something in front: it stands on the table.
        let hidden = Support { touches_table: false, hidden_below_z_m: Some(0.206) };
        let b = fit_box(&lifted, Some(&plane), 0.0, hidden, &FitParams::default()).unwrap();
        assert!(b.extents().z > 0.23, "{b:?}");
        let touching = Support { touches_table: true, hidden_below_z_m: None };
        let b = fit_box(&lifted, Some(&plane), 0.0, touching, &FitParams::default()).unwrap();
        assert!(b.extents().z > 0.23, "{b:?}");
    }
}
