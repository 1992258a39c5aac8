//! The raster pass: camera-space triangle setup, near-plane and guard-band clipping, and
//! fixed-point edge-function scan conversion into a 1/z buffer that records, per pixel,
//! which shading record (triangle) is nearest.
//!
//! Depth is exact: each triangle's 1/z is the plane through its camera-space vertices,
//! written as a linear function of pixel coordinates, evaluated at the pixel centre. So a
//! hit pixel back-projected with its depth lies on the triangle's plane. Coverage uses
//! 10-bit sub-pixel fixed point with a top-left style tie rule: shared edges are drawn
//! exactly once (watertight), and a pixel centre counts when it lies inside the triangle.

use super::mesh::Mesh;

/// Near clipping plane, metres along the camera z axis.
pub(crate) const NEAR_M: f64 = 0.01;
/// Sub-pixel bits of the fixed-point vertex positions.
const SUB_BITS: u32 = 10;
const SUB: f64 = (1u32 << SUB_BITS) as f64;
/// Guard band, pixels: projected coordinates beyond it are clipped in 3D so that the
/// fixed-point edge functions stay far inside i64 (|x| < 2^18 px).
const GUARD_PX: f64 = 250_000.0;

/// Pinhole parameters in the form the raster pass needs.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

impl Pinhole {
    pub(crate) fn of(k: &gam_core::Intrinsics) -> Self {
        Self {
            fx: k.fx_px,
            fy: k.fy_px,
            cx: k.cx_px,
            cy: k.cy_px,
            width: k.width_px as usize,
            height: k.height_px as usize,
        }
    }
}

/// What the shading pass needs of the nearest triangle at a pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ShadeRecord {
    pub instance: u16,
    /// Albedo comes from the table texture at the hit point (else `k` is the colour).
    pub textured: bool,
    /// albedo x light colour (untextured), or the light colour (textured), 0..255 scale.
    pub k: [f32; 3],
    /// The lighting factor `s = z * (l0 * x + l1 * y + l2) + l3` at pixel (x, y) with
    /// camera depth z: the perspective-correct interpolation of the vertices' factors.
    pub light: [f32; 4],
}

/// Lighting of a mesh: ambient, directional intensity, unit vector towards the light in
/// the mesh's own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct MeshLighting {
    pub ambient: f64,
    pub intensity: f64,
    pub to_light_local: [f64; 3],
}

/// A 3x4 rigid transform, rows of [R | t].
pub(crate) type Affine = [[f64; 4]; 3];

// Outcode bits: outside the given plane.
const OUT_NEAR: u16 = 1;
const OUT_LEFT: u16 = 2;
const OUT_RIGHT: u16 = 4;
const OUT_TOP: u16 = 8;
const OUT_BOTTOM: u16 = 16;
const OUT_GUARD_LEFT: u16 = 32;
const OUT_GUARD_RIGHT: u16 = 64;
const OUT_GUARD_TOP: u16 = 128;
const OUT_GUARD_BOTTOM: u16 = 256;
const OUT_GUARD: u16 = OUT_GUARD_LEFT | OUT_GUARD_RIGHT | OUT_GUARD_TOP | OUT_GUARD_BOTTOM;

/// Most vertices a triangle can have after clipping against five planes.
const MAX_POLY: usize = 3 + 5;

type V3 = [f64; 3];

#[inline]
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline]
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The z buffer (as 1/z, 0 = nothing), the per-pixel shading record index, the records,
/// and scratch space for transformed vertices; all reused between frames.
#[derive(Clone, Default)]
pub(crate) struct Raster {
    pub cam: Pinhole,
    /// 1/z of the nearest surface per pixel; 0 where nothing was drawn.
    pub inv_z: Vec<f32>,
    /// Index into `records` per pixel; meaningful only where `inv_z > 0`.
    pub tri: Vec<u32>,
    pub records: Vec<ShadeRecord>,
    verts: Vec<V3>,
    screen: Vec<[f64; 2]>,
    codes: Vec<u16>,
    shade: Vec<f64>,
    /// Pixel rows and columns (first, last) that draws may have written since the last
    /// `begin`, `restore` or `mark_clean`; `None`: none.
    dirty: Option<[usize; 4]>,
}

impl std::fmt::Debug for Raster {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Raster").field("cam", &self.cam).field("records", &self.records.len()).finish()
    }
}

/// Planes (a, b, c, d) with a*x + b*y + c*z + d >= 0 inside, in camera coordinates.
fn plane(cam: &Pinhole, which: u16) -> [f64; 4] {
    let (w, h) = (cam.width as f64, cam.height as f64);
    match which {
        OUT_NEAR => [0.0, 0.0, 1.0, -NEAR_M],
        // x_px >= -0.5  <=>  fx x + (cx + 0.5) z >= 0
        OUT_LEFT => [cam.fx, 0.0, cam.cx + 0.5, 0.0],
        OUT_RIGHT => [-cam.fx, 0.0, (w - 0.5) - cam.cx, 0.0],
        OUT_TOP => [0.0, cam.fy, cam.cy + 0.5, 0.0],
        OUT_BOTTOM => [0.0, -cam.fy, (h - 0.5) - cam.cy, 0.0],
        OUT_GUARD_LEFT => [cam.fx, 0.0, cam.cx + GUARD_PX, 0.0],
        OUT_GUARD_RIGHT => [-cam.fx, 0.0, GUARD_PX - cam.cx, 0.0],
        OUT_GUARD_TOP => [0.0, cam.fy, cam.cy + GUARD_PX, 0.0],
        _ => [0.0, -cam.fy, GUARD_PX - cam.cy, 0.0],
    }
}

#[inline]
fn eval_plane(p: &[f64; 4], v: V3) -> f64 {
    p[0] * v[0] + p[1] * v[1] + p[2] * v[2] + p[3]
}

#[inline]
fn outcode(cam: &Pinhole, p: V3) -> u16 {
    let (w, h) = (cam.width as f64, cam.height as f64);
    let fxx = cam.fx * p[0];
    let fyy = cam.fy * p[1];
    let z = p[2];
    let mut c = 0;
    if z < NEAR_M {
        c |= OUT_NEAR;
    }
    if fxx + (cam.cx + 0.5) * z < 0.0 {
        c |= OUT_LEFT;
    }
    if -fxx + ((w - 0.5) - cam.cx) * z < 0.0 {
        c |= OUT_RIGHT;
    }
    if fyy + (cam.cy + 0.5) * z < 0.0 {
        c |= OUT_TOP;
    }
    if -fyy + ((h - 0.5) - cam.cy) * z < 0.0 {
        c |= OUT_BOTTOM;
    }
    if fxx + (cam.cx + GUARD_PX) * z < 0.0 {
        c |= OUT_GUARD_LEFT;
    }
    if -fxx + (GUARD_PX - cam.cx) * z < 0.0 {
        c |= OUT_GUARD_RIGHT;
    }
    if fyy + (cam.cy + GUARD_PX) * z < 0.0 {
        c |= OUT_GUARD_TOP;
    }
    if -fyy + (GUARD_PX - cam.cy) * z < 0.0 {
        c |= OUT_GUARD_BOTTOM;
    }
    // NaN coordinates compare false everywhere: mark them out of everything.
    if !(p[0].is_finite() && p[1].is_finite() && z.is_finite()) {
        c = u16::MAX;
    }
    c
}

impl Raster {
    /// Prepares the buffers for a frame of this camera and clears them.
    pub(crate) fn begin(&mut self, cam: Pinhole) {
        self.cam = cam;
        let n = cam.width * cam.height;
        if self.inv_z.len() != n {
            self.inv_z.resize(n, 0.0);
            self.tri.resize(n, 0);
        }
        self.inv_z.fill(0.0);
        self.records.clear();
        self.dirty = None;
    }

    /// The buffers as they are now are the state a later `restore` is given.
    pub(crate) fn mark_clean(&mut self) {
        self.dirty = None;
    }

    /// Starts a frame from a saved state of the buffers (the same camera's): as `begin`
    /// followed by the draws that left `inv_z`, `tri` and `records`. With `since_clean`
    /// (the buffers held that state, marked clean, before the draws since), only the
    /// pixels those draws may have written are copied back.
    pub(crate) fn restore(
        &mut self,
        cam: Pinhole,
        inv_z: &[f32],
        tri: &[u32],
        records: &[ShadeRecord],
        since_clean: bool,
    ) {
        let same = since_clean && self.cam == cam && self.inv_z.len() == inv_z.len() && self.tri.len() == tri.len();
        self.cam = cam;
        match self.dirty.take() {
            _ if !same => {
                self.inv_z.clear();
                self.inv_z.extend_from_slice(inv_z);
                self.tri.clear();
                self.tri.extend_from_slice(tri);
            }
            Some([r0, r1, c0, c1]) => {
                let w = cam.width;
                for row in r0..=r1 {
                    let span = row * w + c0..row * w + c1 + 1;
                    self.inv_z[span.clone()].copy_from_slice(&inv_z[span.clone()]);
                    self.tri[span.clone()].copy_from_slice(&tri[span]);
                }
            }
            None => {}
        }
        self.records.clear();
        self.records.extend_from_slice(records);
    }

    /// Whether a camera-frame sphere can touch the image (conservative).
    pub(crate) fn sphere_visible(&self, c: V3, r: f64) -> bool {
        for which in [OUT_NEAR, OUT_LEFT, OUT_RIGHT, OUT_TOP, OUT_BOTTOM] {
            let p = plane(&self.cam, which);
            let norm = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            if eval_plane(&p, c) < -r * norm {
                return false;
            }
        }
        true
    }

    /// Draws a closed mesh posed by `t_cam_local` with back faces culled. `base` gives the
    /// instance, colour factor and texturing of its shading records.
    pub(crate) fn draw_mesh(
        &mut self,
        mesh: &Mesh,
        t_cam_local: &Affine,
        lighting: &MeshLighting,
        instance: u16,
        textured: bool,
        k: [f32; 3],
    ) {
        if mesh.triangles.is_empty() {
            return;
        }
        let m = t_cam_local;
        let xf = |p: V3| -> V3 {
            [
                m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + m[0][3],
                m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + m[1][3],
                m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3],
            ]
        };
        if !self.sphere_visible(xf(mesh.center), mesh.radius) {
            return;
        }
        let cam = self.cam;
        self.verts.clear();
        self.screen.clear();
        self.codes.clear();
        self.shade.clear();
        for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
            let v = xf(*p);
            let code = outcode(&cam, v);
            let s = if code & (OUT_NEAR | OUT_GUARD) == 0 {
                [cam.fx * v[0] / v[2] + cam.cx, cam.fy * v[1] / v[2] + cam.cy]
            } else {
                [0.0, 0.0]
            };
            self.verts.push(v);
            self.screen.push(s);
            self.codes.push(code);
            let lambert = dot(*n, lighting.to_light_local).max(0.0);
            self.shade.push(lighting.ambient + lighting.intensity * lambert);
        }
        for t in &mesh.triangles {
            let [i0, i1, i2] = [t[0] as usize, t[1] as usize, t[2] as usize];
            let (c0, c1, c2) = (self.codes[i0], self.codes[i1], self.codes[i2]);
            if c0 & c1 & c2 != 0 {
                continue; // entirely outside one plane
            }
            let (p0, p1, p2) = (self.verts[i0], self.verts[i1], self.verts[i2]);
            let e1 = sub(p1, p0);
            let e2 = sub(p2, p0);
            let n = cross(e1, e2);
            let d = dot(n, p0);
            // Front faces have the camera (origin) on their outward side: d < 0. This
            // also drops edge-on triangles and NaN.
            if d.is_nan() || d >= 0.0 {
                continue;
            }
            // 1/z on the plane n.p = d along the ray (u, v, 1): (n . ray) / d.
            let (fx, fy, cx, cy) = (cam.fx, cam.fy, cam.cx, cam.cy);
            let depth_plane = [n[0] / (fx * d), n[1] / (fy * d), (n[2] - n[0] * cx / fx - n[1] * cy / fy) / d];
            if !depth_plane.iter().all(|v| v.is_finite()) {
                continue;
            }
            // Lighting factor as an affine function g.p + h on the plane.
            let (s0, s1, s2) = (self.shade[i0], self.shade[i1], self.shade[i2]);
            let (ds1, ds2) = (s1 - s0, s2 - s0);
            let light = if ds1.abs() < 1e-9 && ds2.abs() < 1e-9 {
                [0.0, 0.0, 0.0, s0 as f32]
            } else {
                let nn = dot(n, n);
                let a = cross(e2, n);
                let b = cross(n, e1);
                let g =
                    [(ds1 * a[0] + ds2 * b[0]) / nn, (ds1 * a[1] + ds2 * b[1]) / nn, (ds1 * a[2] + ds2 * b[2]) / nn];
                let h = s0 - dot(g, p0);
                [(g[0] / fx) as f32, (g[1] / fy) as f32, (g[2] - g[0] * cx / fx - g[1] * cy / fy) as f32, h as f32]
            };
            let rec = self.records.len() as u32;
            self.records.push(ShadeRecord { instance, textured, k, light });
            let plane32 = [depth_plane[0] as f32, depth_plane[1] as f32, depth_plane[2] as f32];
            let any = c0 | c1 | c2;
            let drawn = if any & (OUT_NEAR | OUT_GUARD) == 0 {
                let (a, b, c) = (self.screen[i0], self.screen[i1], self.screen[i2]);
                self.scan(a, b, c, rec, plane32)
            } else {
                self.clipped(p0, p1, p2, any & (OUT_NEAR | OUT_GUARD), rec, plane32)
            };
            if !drawn {
                self.records.pop();
            }
        }
    }

    /// Clips a camera-space triangle against the near plane and the violated guard planes,
    /// then scan-converts the resulting convex polygon as a fan.
    fn clipped(&mut self, p0: V3, p1: V3, p2: V3, planes: u16, rec: u32, depth_plane: [f32; 3]) -> bool {
        let mut poly = [[0.0; 3]; MAX_POLY];
        let mut tmp = [[0.0; 3]; MAX_POLY];
        poly[0] = p0;
        poly[1] = p1;
        poly[2] = p2;
        let mut len = 3;
        for which in [OUT_NEAR, OUT_GUARD_LEFT, OUT_GUARD_RIGHT, OUT_GUARD_TOP, OUT_GUARD_BOTTOM] {
            if planes & which == 0 {
                continue;
            }
            let pl = plane(&self.cam, which);
            let mut out = 0;
            for i in 0..len {
                let a = poly[i];
                let b = poly[(i + 1) % len];
                let (fa, fb) = (eval_plane(&pl, a), eval_plane(&pl, b));
                if fa >= 0.0 && out < MAX_POLY {
                    tmp[out] = a;
                    out += 1;
                }
                if (fa >= 0.0) != (fb >= 0.0) && out < MAX_POLY {
                    let t = fa / (fa - fb);
                    tmp[out] = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])];
                    out += 1;
                }
            }
            len = out;
            poly[..len].copy_from_slice(&tmp[..len]);
            if len < 3 {
                return false;
            }
        }
        let cam = self.cam;
        let mut screen = [[0.0; 2]; MAX_POLY];
        for (s, p) in screen.iter_mut().zip(&poly[..len]) {
            // Clipping leaves z >= NEAR_M up to rounding; keep it strictly positive.
            let z = p[2].max(0.5 * NEAR_M);
            *s = [cam.fx * p[0] / z + cam.cx, cam.fy * p[1] / z + cam.cy];
        }
        let mut drawn = false;
        for i in 1..len - 1 {
            drawn |= self.scan(screen[0], screen[i], screen[i + 1], rec, depth_plane);
        }
        drawn
    }

    /// Scan-converts one screen-space triangle (pixel units, pixel centres at integers)
    /// into the buffers; returns whether any pixel centre was covered.
    fn scan(&mut self, a: [f64; 2], b: [f64; 2], c: [f64; 2], rec: u32, depth_plane: [f32; 3]) -> bool {
        let fix = |v: f64| (v * SUB).round() as i64;
        let mut v = [[fix(a[0]), fix(a[1])], [fix(b[0]), fix(b[1])], [fix(c[0]), fix(c[1])]];
        let area = (v[1][0] - v[0][0]) * (v[2][1] - v[0][1]) - (v[1][1] - v[0][1]) * (v[2][0] - v[0][0]);
        if area == 0 {
            return false;
        }
        if area < 0 {
            v.swap(1, 2);
        }
        let (w, h) = (self.cam.width as i64, self.cam.height as i64);
        let min_x = v[0][0].min(v[1][0]).min(v[2][0]);
        let max_x = v[0][0].max(v[1][0]).max(v[2][0]);
        let min_y = v[0][1].min(v[1][1]).min(v[2][1]);
        let max_y = v[0][1].max(v[1][1]).max(v[2][1]);
        // Pixel centres (integers) inside the fixed-point bounding box.
        let x0 = (-((-min_x) >> SUB_BITS)).max(0);
        let x1 = (max_x >> SUB_BITS).min(w - 1);
        let y0 = (-((-min_y) >> SUB_BITS)).max(0);
        let y1 = (max_y >> SUB_BITS).min(h - 1);
        if x0 > x1 || y0 > y1 {
            return false;
        }
        let (bx0, bx1, by0, by1) = (x0 as usize, x1 as usize, y0 as usize, y1 as usize);
        self.dirty = Some(match self.dirty {
            Some([r0, r1, c0, c1]) => [r0.min(by0), r1.max(by1), c0.min(bx0), c1.max(bx1)],
            None => [by0, by1, bx0, bx1],
        });
        // Edge functions E(p) = dx (py - ay) - dy (px - ax), >= 0 inside. Ties (E = 0)
        // belong to the edge only for one of the two traversal directions, so an edge
        // shared by two triangles is drawn once.
        let mut e_row = [0i64; 3];
        let mut step_x = [0i64; 3];
        let mut step_y = [0i64; 3];
        let (px0, py0) = (x0 << SUB_BITS, y0 << SUB_BITS);
        for k in 0..3 {
            let (pa, pb) = (v[k], v[(k + 1) % 3]);
            let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
            let bias = if dy > 0 || (dy == 0 && dx < 0) { 0 } else { -1 };
            e_row[k] = dx * (py0 - pa[1]) - dy * (px0 - pa[0]) + bias;
            step_x[k] = -dy << SUB_BITS;
            step_y[k] = dx << SUB_BITS;
        }
        let span_max = x1 - x0;
        let width = self.cam.width;
        let [za, zb, zc] = depth_plane;
        let mut drawn = false;
        for y in y0..=y1 {
            let mut lo = 0i64;
            let mut hi = span_max;
            for k in 0..3 {
                let (e, s) = (e_row[k], step_x[k]);
                if s > 0 {
                    if e < 0 {
                        lo = lo.max((-e + s - 1) / s);
                    }
                } else if s < 0 {
                    if e < 0 {
                        hi = -1;
                    } else if e + s * span_max < 0 {
                        hi = hi.min(e / -s);
                    }
                } else if e < 0 {
                    hi = -1;
                }
            }
            for (e, s) in e_row.iter_mut().zip(&step_y) {
                *e += s;
            }
            if lo > hi {
                continue;
            }
            drawn = true;
            let (xa, xb) = ((x0 + lo) as usize, (x0 + hi) as usize);
            let row = y as usize * width;
            let iz_row = zb * y as f32 + zc;
            let zs = &mut self.inv_z[row + xa..=row + xb];
            let ts = &mut self.tri[row + xa..=row + xb];
            let mut xf = xa as f32;
            for (zp, tp) in zs.iter_mut().zip(ts.iter_mut()) {
                let iz = iz_row + za * xf;
                if iz > *zp {
                    *zp = iz;
                    *tp = rec;
                }
                xf += 1.0;
            }
        }
        drawn
    }
}
