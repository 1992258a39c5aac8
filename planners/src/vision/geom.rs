//! Plane geometry of footprints (convex hull, minimum-area rectangle, point-to-polygon
//! distance) and a chamfer distance transform of a pixel mask.
//!
//! Hand-written rather than taken from `imageproc` 0.25: its `min_area_rect` and
//! `convex_hull` work on integer pixel points and panic on empty input, while footprints
//! here are metric base-frame points (f64) that may be empty; its distance transforms
//! work on whole `image` buffers, while we need one on a segment's bounding box of our
//! own label array. The code is short and tested below.

/// A point of the base frame's xy plane, metres.
pub type Xy = [f64; 2];

/// The xy of a point.
pub(crate) fn xy(p: &[f32; 3]) -> Xy {
    [f64::from(p[0]), f64::from(p[1])]
}

/// Cross product of (b - a) and (c - a).
fn cross(a: Xy, b: Xy, c: Xy) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Cross products below this (square metres) count as collinear.
const COLLINEAR_M2: f64 = 1e-14;

/// The convex hull, counter-clockwise, without repeated or collinear points (Andrew's
/// monotone chain, `gam_perception::convex_hull` with this module's collinearity bound).
pub fn convex_hull(points: &[Xy]) -> Vec<Xy> {
    gam_perception::convex_hull(points, COLLINEAR_M2)
}

/// The area of a simple polygon (shoelace), positive for counter-clockwise order.
pub fn polygon_area(poly: &[Xy]) -> f64 {
    let n = poly.len();
    if n < 3 {
        return 0.0;
    }
    let mut s = 0.0;
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        s += a[0] * b[1] - b[0] * a[1];
    }
    0.5 * s
}

/// An oriented rectangle in the base xy plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub centre_m: Xy,
    /// The longer side.
    pub length_m: f64,
    /// The shorter side.
    pub width_m: f64,
    /// Direction of the length axis, radians in (-pi/2, pi/2].
    pub yaw_rad: f64,
}

impl Rect {
    /// A point in the rectangle's own axes (u along the length, v along the width).
    pub fn to_local(&self, p: Xy) -> Xy {
        let (s, c) = self.yaw_rad.sin_cos();
        let (dx, dy) = (p[0] - self.centre_m[0], p[1] - self.centre_m[1]);
        [c * dx + s * dy, -s * dx + c * dy]
    }

    /// Whether `p` lies inside the rectangle grown by `margin_m` on every side.
    pub fn contains(&self, p: Xy, margin_m: f64) -> bool {
        let l = self.to_local(p);
        l[0].abs() <= 0.5 * self.length_m + margin_m && l[1].abs() <= 0.5 * self.width_m + margin_m
    }

    /// Its area, square metres.
    pub fn area_m2(&self) -> f64 {
        self.length_m * self.width_m
    }
}

/// The minimum-area enclosing rectangle of a convex hull (rotating calipers over the
/// hull's edge directions, `gam_perception::min_area_caliper`), its long side as the
/// length; `None` for an empty hull.
pub fn min_area_rect(hull: &[Xy]) -> Option<Rect> {
    let r = gam_perception::min_area_caliper(hull, 1e-12)?;
    let ([du, dv], [c, s]) = (r.extents, r.dir);
    let (length, width, mut yaw) = if du >= dv { (du, dv, s.atan2(c)) } else { (dv, du, c.atan2(-s)) };
    // Fold the axis direction into (-pi/2, pi/2].
    if yaw <= -std::f64::consts::FRAC_PI_2 {
        yaw += std::f64::consts::PI;
    } else if yaw > std::f64::consts::FRAC_PI_2 {
        yaw -= std::f64::consts::PI;
    }
    Some(Rect { centre_m: r.center, length_m: length, width_m: width, yaw_rad: yaw })
}

/// Distance from `p` to a convex polygon (counter-clockwise); 0 inside.
pub fn distance_to_convex(poly: &[Xy], p: Xy) -> f64 {
    match poly.len() {
        0 => return f64::INFINITY,
        1 => return (poly[0][0] - p[0]).hypot(poly[0][1] - p[1]),
        _ => {}
    }
    let n = poly.len();
    let inside = n >= 3 && (0..n).all(|i| cross(poly[i], poly[(i + 1) % n], p) >= 0.0);
    if inside {
        return 0.0;
    }
    (0..n).map(|i| distance_to_segment(poly[i], poly[(i + 1) % n], p)).fold(f64::INFINITY, f64::min)
}

/// Distance from `p` to the segment `a`-`b`.
fn distance_to_segment(a: Xy, b: Xy, p: Xy) -> f64 {
    let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
    let l2 = ex * ex + ey * ey;
    let t = if l2 < 1e-18 { 0.0 } else { (((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / l2).clamp(0.0, 1.0) };
    (a[0] + t * ex - p[0]).hypot(a[1] + t * ey - p[1])
}

/// The pixel of a mask farthest from its outside (two-pass 3-4 chamfer distance, in
/// thirds of a pixel), ties broken by the distance to `prefer` and then raster order.
/// `mask(col, row)` is evaluated on the box `[x0, x1) x [y0, y1)`; pixels outside the box
/// count as outside the mask. Returns `None` when the mask is empty there.
pub fn inscribed_centre(
    x0: u32,
    y0: u32,
    x1: u32,
    y1: u32,
    prefer: [f64; 2],
    mask: impl Fn(u32, u32) -> bool,
) -> Option<(u32, u32)> {
    if x1 <= x0 || y1 <= y0 {
        return None;
    }
    // A one-pixel frame of outside around the box.
    let (w, h) = ((x1 - x0) as usize + 2, (y1 - y0) as usize + 2);
    let mut d = vec![0u32; w * h];
    for r in 1..h - 1 {
        for c in 1..w - 1 {
            if mask(x0 + c as u32 - 1, y0 + r as u32 - 1) {
                d[r * w + c] = u32::MAX / 2;
            }
        }
    }
    for r in 1..h - 1 {
        for c in 1..w - 1 {
            let i = r * w + c;
            if d[i] == 0 {
                continue;
            }
            let m = (d[i - 1] + 3).min(d[i - w] + 3).min(d[i - w - 1] + 4).min(d[i - w + 1] + 4);
            d[i] = d[i].min(m);
        }
    }
    let mut best: Option<(u32, f64, usize)> = None;
    for r in (1..h - 1).rev() {
        for c in (1..w - 1).rev() {
            let i = r * w + c;
            if d[i] == 0 {
                continue;
            }
            let m = (d[i + 1] + 3).min(d[i + w] + 3).min(d[i + w + 1] + 4).min(d[i + w - 1] + 4);
            d[i] = d[i].min(m);
        }
    }
    for r in 1..h - 1 {
        for c in 1..w - 1 {
            let i = r * w + c;
            if d[i] == 0 {
                continue;
            }
            let (px, py) = (f64::from(x0) + (c - 1) as f64, f64::from(y0) + (r - 1) as f64);
            let dp = (px - prefer[0]).hypot(py - prefer[1]);
            let better = match best {
                None => true,
                Some((bd, bp, _)) => d[i] > bd || (d[i] == bd && dp < bp - 1e-9),
            };
            if better {
                best = Some((d[i], dp, i));
            }
        }
    }
    best.map(|(_, _, i)| (x0 + (i % w) as u32 - 1, y0 + (i / w) as u32 - 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_and_rect_of_a_rotated_square() {
        let yaw: f64 = 0.4;
        let (s, c) = yaw.sin_cos();
        let mut pts = Vec::new();
        for i in 0..=20 {
            for j in 0..=10 {
                let (u, v) = (-0.03 + 0.003 * f64::from(i), -0.015 + 0.003 * f64::from(j));
                pts.push([0.5 + c * u - s * v, 0.1 + s * u + c * v]);
            }
        }
        let hull = convex_hull(&pts);
        assert_eq!(hull.len(), 4, "{hull:?}");
        assert!((polygon_area(&hull) - 0.06 * 0.03).abs() < 1e-9);
        let r = min_area_rect(&hull).unwrap();
        assert!((r.length_m - 0.06).abs() < 1e-9 && (r.width_m - 0.03).abs() < 1e-9, "{r:?}");
        assert!((r.yaw_rad - yaw).abs() < 1e-9, "{r:?}");
        assert!((r.centre_m[0] - 0.5).abs() < 1e-9 && (r.centre_m[1] - 0.1).abs() < 1e-9);
        assert!(r.contains([0.5, 0.1], 0.0) && !r.contains([0.6, 0.1], 0.0));
        assert_eq!(distance_to_convex(&hull, [0.5, 0.1]), 0.0);
        assert!((distance_to_convex(&hull, [0.5 + c * 0.05, 0.1 + s * 0.05]) - 0.02).abs() < 1e-9);
        assert!(min_area_rect(&[]).is_none());
        assert!(convex_hull(&[[0.0, 0.0], [0.0, 0.0]]).len() == 1);
    }

    #[test]
    fn inscribed_centre_of_an_l_lies_in_its_thick_part() {
        // An L: a 20 x 6 bar along the top and a 12 x 12 block at the left end.
        let mask = |c: u32, r: u32| (r < 6 && c < 20) || (c < 12 && r < 12);
        let (c, r) = inscribed_centre(0, 0, 20, 12, [10.0, 3.0], mask).unwrap();
        assert!(mask(c, r));
        assert!((4..=7).contains(&c) && (4..=7).contains(&r), "({c}, {r})");
        assert!(inscribed_centre(0, 0, 5, 5, [0.0, 0.0], |_, _| false).is_none());
    }
}
