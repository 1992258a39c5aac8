//! The robot silhouette: the robot's primitive geometry (posed in the base frame by
//! forward kinematics) projected with the camera calibration and scan-filled into a
//! mask at image resolution, then measured per grid cell.
//!
//! Every primitive is convex, so its image is the convex hull of the projected vertices
//! of a convex polytope that holds it: a box's 8 corners, a cylinder's two rim polygons
//! (circumscribing its end circles), a sphere's tangent circle (the rim seen from the
//! camera). Geometry closer to the camera than [`NEAR_PLANE_M`] is clipped away: the
//! polytope's edges are cut by that plane, which keeps the image of the part in front.
//! A pixel counts as covered when its centre lies inside a filled hull.

use gam_core::camera::Intrinsics;
use gam_core::nalgebra::{Isometry3, Point3, Vector3};
use gam_core::robot::{PosedShape, Shape};

/// Camera-frame depth (metres) in front of which robot geometry is clipped.
pub(super) const NEAR_PLANE_M: f64 = 0.01;
/// Sides of the polygons that stand in for circles (cylinder rims, sphere outlines).
const CIRCLE_SEGMENTS: usize = 32;
/// Latitude rings and sectors of the polytope for a sphere that crosses the near plane.
const SPHERE_RINGS: usize = 8;
const SPHERE_SECTORS: usize = 16;

/// A reusable silhouette mask and the scratch buffers that fill it.
#[derive(Debug, Default)]
pub(super) struct SilhouetteRaster {
    width: usize,
    height: usize,
    /// 1 where a pixel centre is covered, row-major.
    mask: Vec<u8>,
    /// Rows `[first, last]` that may hold a 1 (cleared lazily on the next draw).
    touched: Option<(usize, usize)>,
    verts: Vec<Vector3<f64>>,
    edges: Vec<(usize, usize)>,
    points: Vec<[f64; 2]>,
    hull: Vec<[f64; 2]>,
}

impl SilhouetteRaster {
    /// Clears the mask for an image of `width` x `height` (re-using the buffer).
    pub(super) fn reset(&mut self, width: usize, height: usize) {
        if self.width != width || self.height != height || self.mask.len() != width * height {
            self.width = width;
            self.height = height;
            self.mask.clear();
            self.mask.resize(width * height, 0);
        } else if let Some((r0, r1)) = self.touched {
            self.mask[r0 * width..(r1 + 1) * width].fill(0);
        }
        self.touched = None;
    }

    /// The mask of the last draw, row-major, 1 = covered.
    #[cfg(test)]
    pub(super) fn mask(&self) -> &[u8] {
        &self.mask
    }

    /// Adds the silhouettes of `shapes` (posed in the base frame) to the mask.
    pub(super) fn draw(&mut self, intrinsics: &Intrinsics, T_camera_base: &Isometry3<f64>, shapes: &[PosedShape]) {
        for s in shapes {
            let T_camera_shape = T_camera_base * s.T_base_shape;
            self.draw_shape(intrinsics, &T_camera_shape, &s.shape);
        }
    }

    fn draw_shape(&mut self, intrinsics: &Intrinsics, T_camera_shape: &Isometry3<f64>, shape: &Shape) {
        self.verts.clear();
        self.edges.clear();
        self.points.clear();
        match *shape {
            Shape::Box { size_m } => {
                let h = [0.5 * size_m[0], 0.5 * size_m[1], 0.5 * size_m[2]];
                for i in 0..8usize {
                    let s = |bit: usize, v: f64| if i & bit == 0 { -v } else { v };
                    self.verts.push((T_camera_shape * Point3::new(s(1, h[0]), s(2, h[1]), s(4, h[2]))).coords);
                    for bit in [1, 2, 4] {
                        if i & bit == 0 {
                            self.edges.push((i, i | bit));
                        }
                    }
                }
                self.project_clipped(intrinsics);
            }
            Shape::Cylinder { radius_m, length_m } => {
                let n = CIRCLE_SEGMENTS;
                // Circumscribe the rim circles so the prism holds the cylinder.
                let r = radius_m / (std::f64::consts::PI / n as f64).cos();
                let hz = 0.5 * length_m;
                for z in [-hz, hz] {
                    for k in 0..n {
                        let a = std::f64::consts::TAU * k as f64 / n as f64;
                        self.verts.push((T_camera_shape * Point3::new(r * a.cos(), r * a.sin(), z)).coords);
                    }
                }
                for k in 0..n {
                    let next = (k + 1) % n;
                    self.edges.extend([(k, next), (n + k, n + next), (k, n + k)]);
                }
                self.project_clipped(intrinsics);
            }
            Shape::Sphere { radius_m } => {
                let c = T_camera_shape.translation.vector;
                let d2 = c.norm_squared();
                if c.z - radius_m > NEAR_PLANE_M && d2 > radius_m * radius_m {
                    // Wholly in front: the outline is the image of the tangent circle.
                    let d = d2.sqrt();
                    let centre = c * (1.0 - radius_m * radius_m / d2);
                    let rho = radius_m * (d2 - radius_m * radius_m).sqrt() / d;
                    let rho = rho / (std::f64::consts::PI / CIRCLE_SEGMENTS as f64).cos();
                    let axis = c / d;
                    let helper = if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
                    let u = axis.cross(&helper).normalize();
                    let v = axis.cross(&u);
                    for k in 0..CIRCLE_SEGMENTS {
                        let a = std::f64::consts::TAU * k as f64 / CIRCLE_SEGMENTS as f64;
                        let p = centre + u * (rho * a.cos()) + v * (rho * a.sin());
                        self.push_projected(intrinsics, &p);
                    }
                } else {
                    self.sphere_polytope(T_camera_shape, radius_m);
                    self.project_clipped(intrinsics);
                }
            }
        }
        self.fill_hull();
    }

    /// A latitude-longitude polytope around a sphere (poles, then rings of sectors).
    fn sphere_polytope(&mut self, T_camera_shape: &Isometry3<f64>, radius_m: f64) {
        let r = radius_m / (std::f64::consts::PI / SPHERE_SECTORS as f64).cos();
        self.verts.push((T_camera_shape * Point3::new(0.0, 0.0, radius_m)).coords);
        self.verts.push((T_camera_shape * Point3::new(0.0, 0.0, -radius_m)).coords);
        for ring in 1..SPHERE_RINGS {
            let polar = std::f64::consts::PI * ring as f64 / SPHERE_RINGS as f64;
            for k in 0..SPHERE_SECTORS {
                let a = std::f64::consts::TAU * k as f64 / SPHERE_SECTORS as f64;
                let p = Point3::new(r * polar.sin() * a.cos(), r * polar.sin() * a.sin(), radius_m * polar.cos());
                self.verts.push((T_camera_shape * p).coords);
            }
        }
        let idx = |ring: usize, k: usize| 2 + (ring - 1) * SPHERE_SECTORS + k % SPHERE_SECTORS;
        for k in 0..SPHERE_SECTORS {
            self.edges.push((0, idx(1, k)));
            self.edges.push((1, idx(SPHERE_RINGS - 1, k)));
            for ring in 1..SPHERE_RINGS {
                self.edges.push((idx(ring, k), idx(ring, k + 1)));
                if ring + 1 < SPHERE_RINGS {
                    self.edges.push((idx(ring, k), idx(ring + 1, k)));
                }
            }
        }
    }

    fn push_projected(&mut self, intrinsics: &Intrinsics, p: &Vector3<f64>) {
        let x = intrinsics.fx_px * p.x / p.z + intrinsics.cx_px;
        let y = intrinsics.fy_px * p.y / p.z + intrinsics.cy_px;
        if x.is_finite() && y.is_finite() {
            self.points.push([x, y]);
        }
    }

    /// Projects the polytope in `verts`/`edges` after clipping it at the near plane:
    /// the vertices in front, plus the points where edges cross the plane.
    fn project_clipped(&mut self, intrinsics: &Intrinsics) {
        let verts = std::mem::take(&mut self.verts);
        let edges = std::mem::take(&mut self.edges);
        for v in &verts {
            if v.z >= NEAR_PLANE_M {
                self.push_projected(intrinsics, v);
            }
        }
        for &(a, b) in &edges {
            let (va, vb) = (verts[a], verts[b]);
            if (va.z >= NEAR_PLANE_M) != (vb.z >= NEAR_PLANE_M) {
                let t = (NEAR_PLANE_M - va.z) / (vb.z - va.z);
                let mut p = va + (vb - va) * t;
                p.z = NEAR_PLANE_M;
                self.push_projected(intrinsics, &p);
            }
        }
        self.verts = verts;
        self.edges = edges;
    }

    /// Convex hull of `points` (Andrew's monotone chain) into `hull`, then scan-fill it.
    fn fill_hull(&mut self) {
        let pts = &mut self.points;
        if pts.is_empty() {
            return;
        }
        pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
        pts.dedup();
        let hull = &mut self.hull;
        hull.clear();
        let cross =
            |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
        for &p in pts.iter() {
            while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
                hull.pop();
            }
            hull.push(p);
        }
        let lower_len = hull.len() + 1;
        for &p in pts.iter().rev().skip(1) {
            while hull.len() >= lower_len && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
                hull.pop();
            }
            hull.push(p);
        }
        if hull.len() > 1 {
            hull.pop(); // the first point, repeated
        }
        self.fill_convex();
    }

    /// Marks every pixel whose centre lies inside the convex polygon `hull`.
    fn fill_convex(&mut self) {
        let (w, h) = (self.width, self.height);
        if self.hull.is_empty() || w == 0 || h == 0 {
            return;
        }
        let (mut ymin, mut ymax) = (f64::INFINITY, f64::NEG_INFINITY);
        for p in &self.hull {
            ymin = ymin.min(p[1]);
            ymax = ymax.max(p[1]);
        }
        let r0 = ymin.ceil().max(0.0);
        let r1 = ymax.floor().min((h - 1) as f64);
        if r0 > r1 {
            return;
        }
        // Both bounds are clamped to [0, h - 1] above.
        let (r0, r1) = (r0 as usize, r1 as usize);
        let n = self.hull.len();
        let mut any = false;
        for row in r0..=r1 {
            let y = row as f64;
            let (mut xl, mut xr) = (f64::INFINITY, f64::NEG_INFINITY);
            for i in 0..n {
                let p = self.hull[i];
                let q = self.hull[(i + 1) % n];
                let (lo, hi) = if p[1] <= q[1] { (p, q) } else { (q, p) };
                if y < lo[1] || y > hi[1] {
                    continue;
                }
                if hi[1] - lo[1] <= f64::EPSILON * (1.0 + hi[1].abs()) {
                    xl = xl.min(lo[0].min(hi[0]));
                    xr = xr.max(lo[0].max(hi[0]));
                } else {
                    let x = lo[0] + (y - lo[1]) * (hi[0] - lo[0]) / (hi[1] - lo[1]);
                    xl = xl.min(x);
                    xr = xr.max(x);
                }
            }
            let c0 = xl.ceil().max(0.0);
            let c1 = xr.floor().min((w - 1) as f64);
            if c0 <= c1 {
                // Both bounds are clamped to [0, w - 1].
                let (c0, c1) = (c0 as usize, c1 as usize);
                self.mask[row * w + c0..=row * w + c1].fill(1);
                any = true;
            }
        }
        if any {
            self.touched = Some(match self.touched {
                Some((a, b)) => (a.min(r0), b.max(r1)),
                None => (r0, r1),
            });
        }
    }

    /// Per-cell fraction of pixel centres covered, `grid` x `grid` row-major, into `out`.
    /// A pixel belongs to the cell that holds its centre.
    pub(super) fn cell_cover(&self, grid: usize, out: &mut Vec<f64>) {
        out.clear();
        out.resize(grid * grid, 0.0);
        let (w, h) = (self.width, self.height);
        let Some((r0, r1)) = self.touched else {
            return;
        };
        let mut counts = vec![0u32; grid * grid];
        let cols: Vec<usize> = (0..=grid).map(|c| cell_pixel_start(c, w, grid)).collect();
        for r in 0..grid {
            let (y0, y1) = (cell_pixel_start(r, h, grid).max(r0), cell_pixel_start(r + 1, h, grid).min(r1 + 1));
            for row in y0..y1 {
                let line = &self.mask[row * w..(row + 1) * w];
                for c in 0..grid {
                    let seg = &line[cols[c]..cols[c + 1]];
                    counts[r * grid + c] += seg.iter().map(|&v| u32::from(v)).sum::<u32>();
                }
            }
        }
        for r in 0..grid {
            let rows = cell_pixel_start(r + 1, h, grid) - cell_pixel_start(r, h, grid);
            for c in 0..grid {
                let pixels = rows * (cols[c + 1] - cols[c]);
                if pixels > 0 {
                    out[r * grid + c] = f64::from(counts[r * grid + c]) / pixels as f64;
                }
            }
        }
    }
}

/// First pixel (column or row) of cell `cell` along an axis of `dim` pixels split into
/// `grid` cells: the first pixel whose centre lies in the cell. `cell = grid` gives `dim`.
pub(super) fn cell_pixel_start(cell: usize, dim: usize, grid: usize) -> usize {
    if grid == 0 {
        return 0;
    }
    let s = (cell as f64 * dim as f64 / grid as f64 - 0.5).ceil().max(0.0);
    // Clamped to [0, dim].
    (s as usize).min(dim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gam_core::nalgebra::{Translation3, UnitQuaternion};

    fn intrinsics() -> Intrinsics {
        Intrinsics::from_hfov(640, 480, 60f64.to_radians())
    }

    fn shape(shape: Shape, x: f64, y: f64, z: f64, rot: UnitQuaternion<f64>) -> PosedShape {
        PosedShape { link: "test".into(), shape, T_base_shape: Isometry3::from_parts(Translation3::new(x, y, z), rot) }
    }

    /// Mask pixels covered after drawing `shapes` with the camera at the base origin.
    fn covered(shapes: &[PosedShape]) -> (usize, Vec<f64>) {
        let mut r = SilhouetteRaster::default();
        r.reset(640, 480);
        r.draw(&intrinsics(), &Isometry3::identity(), shapes);
        let mut cover = Vec::new();
        r.cell_cover(16, &mut cover);
        (r.mask().iter().filter(|v| **v == 1).count(), cover)
    }

    #[test]
    fn primitives_in_front_fill_their_image() {
        let f = intrinsics().fx_px;
        let id = UnitQuaternion::identity();
        // Sphere on the optical axis: a disc of radius f r / sqrt(d^2 - r^2).
        let (n, _) = covered(&[shape(Shape::Sphere { radius_m: 0.2 }, 0.0, 0.0, 2.0, id)]);
        let rad = f * 0.2 / (4.0f64 - 0.04).sqrt();
        let want = std::f64::consts::PI * rad * rad;
        assert!((n as f64 / want - 1.0).abs() < 0.02, "{n} vs {want}");
        // A box facing the camera: a rectangle f w / z_front by f h / z_front.
        let (n, _) = covered(&[shape(Shape::Box { size_m: [0.2, 0.1, 0.2] }, 0.0, 0.0, 2.1, id)]);
        let want = (f * 0.2 / 2.0) * (f * 0.1 / 2.0);
        assert!((n as f64 / want - 1.0).abs() < 0.03, "{n} vs {want}");
        // A cylinder along camera x, seen from the side.
        let along_x = UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2, 0.0);
        let (n, _) = covered(&[shape(Shape::Cylinder { radius_m: 0.05, length_m: 0.4 }, 0.0, 0.0, 2.0, along_x)]);
        let want = (f * 0.4 / 2.0) * (f * 0.1 / 2.0);
        assert!((n as f64 / want - 1.0).abs() < 0.05, "{n} vs {want}");
    }

    #[test]
    fn geometry_behind_the_camera_is_clipped() {
        let id = UnitQuaternion::identity();
        // Wholly behind: nothing.
        for s in [
            Shape::Box { size_m: [0.3; 3] },
            Shape::Cylinder { radius_m: 0.1, length_m: 0.3 },
            Shape::Sphere { radius_m: 0.1 },
        ] {
            let (n, cover) = covered(&[shape(s, 0.0, 0.0, -1.0, id)]);
            assert_eq!(n, 0, "{s:?}");
            assert!(cover.iter().all(|v| *v == 0.0));
        }
        // Around the camera (straddling the near plane): the part in front fills the view.
        for s in [
            Shape::Box { size_m: [1.0; 3] },
            Shape::Cylinder { radius_m: 0.6, length_m: 1.0 },
            Shape::Sphere { radius_m: 0.5 },
        ] {
            let (n, cover) = covered(&[shape(s, 0.0, 0.0, 0.0, id)]);
            assert_eq!(n, 640 * 480, "{s:?}");
            assert!(cover.iter().all(|v| *v == 1.0));
        }
        // Half behind, reaching into the right half of the view.
        let (n, cover) = covered(&[shape(Shape::Box { size_m: [1.0, 3.0, 2.0] }, 0.5, 0.0, 0.0, id)]);
        assert!(n > 640 * 480 / 2 - 480 && n < 640 * 480 / 2 + 2 * 480, "{n}");
        assert_eq!(cover[0], 0.0);
        assert_eq!(cover[15], 1.0);
    }

    #[test]
    fn reset_clears_the_previous_mask() {
        let id = UnitQuaternion::identity();
        let mut r = SilhouetteRaster::default();
        r.reset(640, 480);
        r.draw(&intrinsics(), &Isometry3::identity(), &[shape(Shape::Sphere { radius_m: 0.2 }, 0.0, 0.0, 2.0, id)]);
        assert!(r.mask().contains(&1));
        r.reset(640, 480);
        assert!(r.mask().iter().all(|v| *v == 0));
        let mut cover = Vec::new();
        r.cell_cover(16, &mut cover);
        assert!(cover.iter().all(|v| *v == 0.0));
        r.reset(64, 48);
        assert_eq!(r.mask().len(), 64 * 48);
    }
}
