//! Tessellation of the primitive solids into closed (watertight) triangle meshes with
//! outward winding and smooth per-vertex normals.
//!
//! Open shapes (bowl, cup, bin) are tessellated as thick closed shells: outer wall, rim,
//! inner wall and floor / ceiling, each facing out of the material. Backface culling is
//! therefore exact for every mesh, and an open solid never looks hollow from outside.
//! Every vertex lies on the true surface, so chords and facets lie inside it.

use std::f64::consts::TAU;

use super::solid::SolidGeometry;

/// Segments around curved surfaces of revolution (cylinders, bowls, cups). For a radius
/// of 0.1 m the chord sags at most 0.5 mm.
pub(crate) const ROUND_SEGMENTS: usize = 32;
/// Segments around a sphere's axis.
const SPHERE_SEGMENTS: usize = 24;
/// Latitude bands of a sphere, pole to pole.
const SPHERE_RINGS: usize = 16;
/// Bottom radius of a bowl as a fraction of its top (rim) radius.
pub(crate) const BOWL_BOTTOM_FRACTION: f64 = 0.7;

/// A triangle mesh in the solid's own frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Mesh {
    pub positions: Vec<[f64; 3]>,
    /// Unit outward normals, one per position.
    pub normals: Vec<[f64; 3]>,
    /// Counter-clockwise seen from outside (right-hand normal points out).
    pub triangles: Vec<[u32; 3]>,
    /// Bounding sphere centre and radius.
    pub center: [f64; 3],
    pub radius: f64,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize2(x: f64, y: f64) -> (f64, f64) {
    let n = x.hypot(y);
    if n > 0.0 {
        (x / n, y / n)
    } else {
        (0.0, 0.0)
    }
}

/// A point of a revolution profile: radius, height, and the (radial, axial) normal.
#[derive(Debug, Clone, Copy)]
struct ProfilePoint {
    r: f64,
    z: f64,
    nr: f64,
    nz: f64,
}

fn pp(r: f64, z: f64, n: (f64, f64)) -> ProfilePoint {
    let (nr, nz) = normalize2(n.0, n.1);
    ProfilePoint { r, z, nr, nz }
}

impl Mesh {
    fn vertex(&mut self, p: [f64; 3], n: [f64; 3]) -> u32 {
        self.positions.push(p);
        self.normals.push(n);
        (self.positions.len() - 1) as u32
    }

    /// Adds a triangle, oriented so that its face normal agrees with its vertex normals;
    /// degenerate triangles are dropped.
    fn tri(&mut self, a: u32, b: u32, c: u32) {
        let (pa, pb, pc) = (self.positions[a as usize], self.positions[b as usize], self.positions[c as usize]);
        let n = cross(sub(pb, pa), sub(pc, pa));
        let len2 = dot(n, n);
        let scale = dot(sub(pb, pa), sub(pb, pa)).max(dot(sub(pc, pa), sub(pc, pa)));
        if len2 <= 1e-24 * scale * scale || len2 == 0.0 {
            return;
        }
        let (na, nb, nc) = (self.normals[a as usize], self.normals[b as usize], self.normals[c as usize]);
        let avg = [na[0] + nb[0] + nc[0], na[1] + nb[1] + nc[1], na[2] + nb[2] + nc[2]];
        if dot(n, avg) < 0.0 {
            self.triangles.push([a, c, b]);
        } else {
            self.triangles.push([a, b, c]);
        }
    }

    /// A flat convex quad (corners in cyclic order) with one normal.
    fn quad(&mut self, p: [[f64; 3]; 4], n: [f64; 3]) {
        let v: Vec<u32> = p.iter().map(|&q| self.vertex(q, n)).collect();
        self.tri(v[0], v[1], v[2]);
        self.tri(v[0], v[2], v[3]);
    }

    /// The band swept by revolving the profile segment `a`-`b` around local z.
    fn band(&mut self, segments: usize, a: ProfilePoint, b: ProfilePoint) {
        let first = self.positions.len() as u32;
        for p in [a, b] {
            for i in 0..segments {
                let t = TAU * i as f64 / segments as f64;
                let (s, c) = t.sin_cos();
                self.vertex([p.r * c, p.r * s, p.z], [p.nr * c, p.nr * s, p.nz]);
            }
        }
        let n = segments as u32;
        for i in 0..n {
            let j = (i + 1) % n;
            let (a0, a1, b0, b1) = (first + i, first + j, first + n + i, first + n + j);
            self.tri(a0, a1, b1);
            self.tri(a0, b1, b0);
        }
    }

    /// Revolves a polyline profile (consecutive points form bands).
    fn revolve(&mut self, segments: usize, profile: &[ProfilePoint]) {
        for w in profile.windows(2) {
            self.band(segments, w[0], w[1]);
        }
    }

    /// An axis-aligned box between two corners.
    fn cuboid(&mut self, lo: [f64; 3], hi: [f64; 3]) {
        let [x0, y0, z0] = lo;
        let [x1, y1, z1] = hi;
        self.quad([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]], [0.0, 0.0, -1.0]);
        self.quad([[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], [0.0, 0.0, 1.0]);
        self.quad([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]], [0.0, -1.0, 0.0]);
        self.quad([[x0, y1, z0], [x1, y1, z0], [x1, y1, z1], [x0, y1, z1]], [0.0, 1.0, 0.0]);
        self.quad([[x0, y0, z0], [x0, y1, z0], [x0, y1, z1], [x0, y0, z1]], [-1.0, 0.0, 0.0]);
        self.quad([[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]], [1.0, 0.0, 0.0]);
    }

    fn finish(mut self) -> Self {
        if self.positions.is_empty() {
            return self;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &self.positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let c = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])];
        let r2 = self.positions.iter().map(|p| dot(sub(*p, c), sub(*p, c))).fold(0.0, f64::max);
        self.center = c;
        self.radius = r2.sqrt() * (1.0 + 1e-9) + 1e-9;
        self
    }

    /// Tessellates a geometry; non-finite or non-positive sizes give an empty mesh.
    pub(crate) fn build(geometry: &SolidGeometry) -> Mesh {
        let ok = |v: &[f64]| v.iter().all(|x| x.is_finite() && *x > 0.0);
        let mut m = Mesh::default();
        match *geometry {
            SolidGeometry::Box { size_m } => {
                if ok(&size_m) {
                    let h = [0.5 * size_m[0], 0.5 * size_m[1], 0.5 * size_m[2]];
                    m.cuboid([-h[0], -h[1], -h[2]], h);
                }
            }
            SolidGeometry::Cylinder { radius_m: r, length_m } => {
                if ok(&[r, length_m]) {
                    let h = 0.5 * length_m;
                    m.revolve(ROUND_SEGMENTS, &[pp(0.0, -h, (0.0, -1.0)), pp(r, -h, (0.0, -1.0))]);
                    m.revolve(ROUND_SEGMENTS, &[pp(r, -h, (1.0, 0.0)), pp(r, h, (1.0, 0.0))]);
                    m.revolve(ROUND_SEGMENTS, &[pp(r, h, (0.0, 1.0)), pp(0.0, h, (0.0, 1.0))]);
                }
            }
            SolidGeometry::Sphere { radius_m: r } => {
                if ok(&[r]) {
                    let ring = |k: usize| {
                        let phi = std::f64::consts::PI * k as f64 / SPHERE_RINGS as f64;
                        let (s, c) = phi.sin_cos();
                        pp(r * s, r * c, (s, c))
                    };
                    let profile: Vec<ProfilePoint> = (0..=SPHERE_RINGS).map(ring).collect();
                    m.revolve(SPHERE_SEGMENTS, &profile);
                }
            }
            SolidGeometry::Bowl { outer_radius_m: big_r, height_m: h, wall_m } => {
                if ok(&[big_r, h, wall_m]) {
                    let rb = BOWL_BOTTOM_FRACTION * big_r;
                    let w = wall_m.min(0.45 * rb).min(0.45 * h);
                    let k = (big_r - rb) / h;
                    let outer_n = (1.0, -k);
                    let inner_n = (-1.0, k);
                    let inner_floor_r = rb + k * w - w;
                    // Bottom disc, outer wall, rim, inner wall, inner floor.
                    m.revolve(ROUND_SEGMENTS, &[pp(0.0, 0.0, (0.0, -1.0)), pp(rb, 0.0, (0.0, -1.0))]);
                    m.revolve(ROUND_SEGMENTS, &[pp(rb, 0.0, outer_n), pp(big_r, h, outer_n)]);
                    m.revolve(ROUND_SEGMENTS, &[pp(big_r, h, (0.0, 1.0)), pp(big_r - w, h, (0.0, 1.0))]);
                    m.revolve(ROUND_SEGMENTS, &[pp(big_r - w, h, inner_n), pp(inner_floor_r, w, inner_n)]);
                    m.revolve(ROUND_SEGMENTS, &[pp(inner_floor_r, w, (0.0, 1.0)), pp(0.0, w, (0.0, 1.0))]);
                }
            }
            SolidGeometry::Cup { radius_m: r, height_m: h, wall_m } => {
                if ok(&[r, h, wall_m]) {
                    let w = wall_m.min(0.45 * r).min(0.45 * h);
                    // Outer wall, closed top, inner ceiling, inner wall, bottom rim.
                    m.revolve(ROUND_SEGMENTS, &[pp(r, 0.0, (1.0, 0.0)), pp(r, h, (1.0, 0.0))]);
                    m.revolve(ROUND_SEGMENTS, &[pp(r, h, (0.0, 1.0)), pp(0.0, h, (0.0, 1.0))]);
                    m.revolve(ROUND_SEGMENTS, &[pp(0.0, h - w, (0.0, -1.0)), pp(r - w, h - w, (0.0, -1.0))]);
                    m.revolve(ROUND_SEGMENTS, &[pp(r - w, h - w, (-1.0, 0.0)), pp(r - w, 0.0, (-1.0, 0.0))]);
                    m.revolve(ROUND_SEGMENTS, &[pp(r - w, 0.0, (0.0, -1.0)), pp(r, 0.0, (0.0, -1.0))]);
                }
            }
            SolidGeometry::Bin { size_m, wall_m } => {
                if ok(&size_m) && ok(&[wall_m]) {
                    let (ox, oy, h) = (0.5 * size_m[0], 0.5 * size_m[1], size_m[2]);
                    let w = wall_m.min(0.45 * ox).min(0.45 * oy).min(0.45 * h);
                    let (ix, iy) = (ox - w, oy - w);
                    // Outer bottom and sides.
                    m.quad([[-ox, -oy, 0.0], [ox, -oy, 0.0], [ox, oy, 0.0], [-ox, oy, 0.0]], [0.0, 0.0, -1.0]);
                    m.quad([[ox, -oy, 0.0], [ox, oy, 0.0], [ox, oy, h], [ox, -oy, h]], [1.0, 0.0, 0.0]);
                    m.quad([[-ox, -oy, 0.0], [-ox, oy, 0.0], [-ox, oy, h], [-ox, -oy, h]], [-1.0, 0.0, 0.0]);
                    m.quad([[-ox, oy, 0.0], [ox, oy, 0.0], [ox, oy, h], [-ox, oy, h]], [0.0, 1.0, 0.0]);
                    m.quad([[-ox, -oy, 0.0], [ox, -oy, 0.0], [ox, -oy, h], [-ox, -oy, h]], [0.0, -1.0, 0.0]);
                    // Rim: four trapezoids between the outer and inner top edges.
                    let up = [0.0, 0.0, 1.0];
                    m.quad([[ox, -oy, h], [ox, oy, h], [ix, iy, h], [ix, -iy, h]], up);
                    m.quad([[-ox, -oy, h], [-ox, oy, h], [-ix, iy, h], [-ix, -iy, h]], up);
                    m.quad([[-ox, oy, h], [ox, oy, h], [ix, iy, h], [-ix, iy, h]], up);
                    m.quad([[-ox, -oy, h], [ox, -oy, h], [ix, -iy, h], [-ix, -iy, h]], up);
                    // Inner walls (facing into the cavity) and inner floor.
                    m.quad([[ix, -iy, w], [ix, iy, w], [ix, iy, h], [ix, -iy, h]], [-1.0, 0.0, 0.0]);
                    m.quad([[-ix, -iy, w], [-ix, iy, w], [-ix, iy, h], [-ix, -iy, h]], [1.0, 0.0, 0.0]);
                    m.quad([[-ix, iy, w], [ix, iy, w], [ix, iy, h], [-ix, iy, h]], [0.0, -1.0, 0.0]);
                    m.quad([[-ix, -iy, w], [ix, -iy, w], [ix, -iy, h], [-ix, -iy, h]], [0.0, 1.0, 0.0]);
                    m.quad([[-ix, -iy, w], [ix, -iy, w], [ix, iy, w], [-ix, iy, w]], up);
                }
            }
        }
        m.finish()
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;

    /// Every directed edge appears once and its reverse once (closed, consistently wound),
    /// where vertices are merged by position.
    fn assert_closed(m: &Mesh, what: &str) {
        let key = |i: u32| {
            let p = m.positions[i as usize];
            [(p[0] * 1e7).round() as i64, (p[1] * 1e7).round() as i64, (p[2] * 1e7).round() as i64]
        };
        let mut edges: HashMap<([i64; 3], [i64; 3]), i32> = HashMap::new();
        for t in &m.triangles {
            for k in 0..3 {
                let (a, b) = (key(t[k]), key(t[(k + 1) % 3]));
                *edges.entry((a, b)).or_default() += 1;
            }
        }
        for ((a, b), n) in &edges {
            let back = edges.get(&(*b, *a)).copied().unwrap_or(0);
            assert_eq!((*n, back), (1, 1), "{what}: edge {a:?}->{b:?}");
        }
    }

    /// Signed volume by the divergence theorem (positive for outward winding).
    fn volume(m: &Mesh) -> f64 {
        m.triangles
            .iter()
            .map(|t| {
                let (a, b, c) = (m.positions[t[0] as usize], m.positions[t[1] as usize], m.positions[t[2] as usize]);
                dot(a, cross(b, c)) / 6.0
            })
            .sum()
    }

    #[test]
    fn meshes_are_closed_and_outward() {
        let cases = [
            (SolidGeometry::Box { size_m: [0.1, 0.2, 0.3] }, 0.006),
            (SolidGeometry::Cylinder { radius_m: 0.05, length_m: 0.2 }, std::f64::consts::PI * 0.05 * 0.05 * 0.2),
            (SolidGeometry::Sphere { radius_m: 0.1 }, 4.0 / 3.0 * std::f64::consts::PI * 1e-3),
            (SolidGeometry::Bowl { outer_radius_m: 0.075, height_m: 0.06, wall_m: 0.006 }, f64::NAN),
            (SolidGeometry::Cup { radius_m: 0.04, height_m: 0.09, wall_m: 0.004 }, f64::NAN),
            (SolidGeometry::Bin { size_m: [0.3, 0.2, 0.1], wall_m: 0.008 }, 0.3 * 0.2 * 0.1 - 0.284 * 0.184 * 0.092),
        ];
        for (g, expect) in cases {
            let m = Mesh::build(&g);
            assert!(!m.triangles.is_empty(), "{g:?}");
            assert_closed(&m, &format!("{g:?}"));
            let v = volume(&m);
            assert!(v > 0.0, "{g:?}: volume {v}");
            if expect.is_finite() {
                // Chords lie inside: slightly less volume than the true solid, never more.
                assert!(v <= expect * (1.0 + 1e-9) && v > 0.95 * expect, "{g:?}: {v} vs {expect}");
            }
            for n in &m.normals {
                assert!((dot(*n, *n) - 1.0).abs() < 1e-9);
            }
        }
        assert!(Mesh::build(&SolidGeometry::Sphere { radius_m: -1.0 }).triangles.is_empty());
        assert!(Mesh::build(&SolidGeometry::Box { size_m: [f64::NAN, 1.0, 1.0] }).triangles.is_empty());
    }
}
