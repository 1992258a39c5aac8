//! The world's software rasterizer: it owns turning a scene of primitive solids (robot
//! links, objects, the table) seen by a calibrated pinhole camera into an RGB8 image, a
//! metric depth image (camera z, metres; NaN where nothing is hit) and an instance-id
//! image (0 where nothing is hit).
//!
//! Written here rather than taken from a rendering crate: the world needs exact metric
//! depth at pixel centres, instance ids, byte-identical output for identical input (no
//! threads, clocks or randomness), and a few milliseconds per frame on one CPU core.
//!
//! Pipeline (deferred shading):
//! 1. Each solid's mesh is tessellated once and cached by its geometry (module `mesh`);
//!    its vertices are transformed into the camera frame once per frame. Every mesh is a
//!    closed, outward-wound surface: open solids (bowl, cup, bin) are thick shells with
//!    outer wall, rim, inner wall and floor, so culling back faces never makes them look
//!    hollow, and the inside of a bowl or bin is drawn by its own inward-facing faces.
//! 2. Front-facing triangles are clipped (near plane z = 0.01 m, and a guard band) and
//!    scan-converted with fixed-point edge functions into a 1/z buffer that keeps, per
//!    pixel, the nearest triangle's shading record (module `raster`). Depth is the
//!    triangle plane's z at the pixel centre, so a back-projected pixel lies on the
//!    surface; vertices lie on the true surface, so facets lie inside curved solids.
//! 3. One pass over the pixels shades the nearest surface: solids with their colour and
//!    Gouraud-interpolated Lambert lighting, the table with its texture at the hit point's
//!    base (x, y), and everything else with the background texture on a floor plane at
//!    z = -0.75 m (depth NaN, instance 0 there: the depth sensor's range ends first).

mod mesh;
mod raster;
mod solid;
mod texture;

use std::collections::HashMap;

use gam_core::nalgebra::{Isometry3, Matrix3, Translation3, Vector3};
use gam_core::wire::Appearance;
use gam_core::{CameraModel, DepthImage, InstanceImage, Rgb8Image};

pub(crate) use mesh::BOWL_BOTTOM_FRACTION;
pub use solid::{Solid, SolidGeometry};

use mesh::Mesh;
use raster::{Affine, MeshLighting, Pinhole, Raster};
use texture::{NoiseTables, Texture};

/// Height of the background floor plane in the base frame, metres.
pub const FLOOR_Z_M: f64 = -0.75;

/// Cached meshes beyond this count are dropped (scenes with ever-changing sizes).
const MESH_CACHE_LIMIT: usize = 512;

/// The table: a slab whose top is the plane z = 0, textured with `Appearance::table` in
/// base-frame (x, y) metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableSpec {
    /// Extent along base x, metres (min, max).
    pub x_range_m: [f64; 2],
    /// Extent along base y, metres (min, max).
    pub y_range_m: [f64; 2],
    /// Slab thickness below z = 0, metres.
    pub thickness_m: f64,
    /// Written into the instance image where the table is nearest.
    pub instance_id: u16,
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOutput {
    /// Shaded colour.
    pub rgb: Rgb8Image,
    /// Camera z of the nearest surface, metres; NaN where nothing (table or solid) is hit.
    pub depth: DepthImage,
    /// Instance id of the nearest surface; 0 where nothing is hit.
    pub instance: InstanceImage,
}

impl RenderOutput {
    /// An all-zero frame of the given size (depth 0, not NaN: every pixel gets rendered).
    pub fn zeroed(width_px: u32, height_px: u32) -> Self {
        let n = width_px as usize * height_px as usize;
        Self {
            rgb: Rgb8Image { width_px, height_px, data: vec![0; 3 * n] },
            depth: DepthImage { width_px, height_px, data: vec![0.0; n] },
            instance: InstanceImage { width_px, height_px, data: vec![0; n] },
        }
    }

    /// Becomes a copy of `other`, reusing its own buffers (no zeroing first).
    fn copy_from(&mut self, other: &RenderOutput) {
        fn copy<T: Copy>(dst: &mut Vec<T>, src: &[T]) {
            dst.clear();
            dst.extend_from_slice(src);
        }
        copy(&mut self.rgb.data, &other.rgb.data);
        copy(&mut self.depth.data, &other.depth.data);
        copy(&mut self.instance.data, &other.instance.data);
        (self.rgb.width_px, self.rgb.height_px) = (other.rgb.width_px, other.rgb.height_px);
        (self.depth.width_px, self.depth.height_px) = (other.depth.width_px, other.depth.height_px);
        (self.instance.width_px, self.instance.height_px) = (other.instance.width_px, other.instance.height_px);
    }

    fn reshape(&mut self, width_px: u32, height_px: u32) {
        let n = width_px as usize * height_px as usize;
        self.rgb.width_px = width_px;
        self.rgb.height_px = height_px;
        self.rgb.data.resize(3 * n, 0);
        self.depth.width_px = width_px;
        self.depth.height_px = height_px;
        self.depth.data.resize(n, 0.0);
        self.instance.width_px = width_px;
        self.instance.height_px = height_px;
        self.instance.data.resize(n, 0);
    }
}

/// The cache key of a tessellated geometry: its variant and parameter bit patterns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct MeshKey {
    tag: u8,
    params: [u64; 4],
}

impl MeshKey {
    fn of(g: &SolidGeometry) -> Self {
        let b = f64::to_bits;
        let (tag, params) = match *g {
            SolidGeometry::Box { size_m: s } => (0, [b(s[0]), b(s[1]), b(s[2]), 0]),
            SolidGeometry::Cylinder { radius_m, length_m } => (1, [b(radius_m), b(length_m), 0, 0]),
            SolidGeometry::Sphere { radius_m } => (2, [b(radius_m), 0, 0, 0]),
            SolidGeometry::Bowl { outer_radius_m, height_m, wall_m } => {
                (3, [b(outer_radius_m), b(height_m), b(wall_m), 0])
            }
            SolidGeometry::Cup { radius_m, height_m, wall_m } => (4, [b(radius_m), b(height_m), b(wall_m), 0]),
            SolidGeometry::Bin { size_m: s, wall_m } => (5, [b(s[0]), b(s[1]), b(s[2]), b(wall_m)]),
        };
        Self { tag, params }
    }
}

/// The renderer: reusable frame buffers and a cache of tessellated meshes. Rendering is
/// single-threaded and deterministic: the same inputs give byte-identical outputs, for a
/// fresh renderer or a reused one.
#[derive(Default)]
pub struct Renderer {
    meshes: HashMap<MeshKey, Mesh>,
    noise: NoiseTables,
    raster: Raster,
    /// The table and background alone, for the camera, table and appearance they were
    /// drawn with: each frame starts from it and shades only the pixels a solid covers.
    layer: Option<StaticLayer>,
    /// The raster holds the static layer plus the draws since (so a restore copies back
    /// only what those draws may have touched).
    on_layer: bool,
}

/// The frame of the static scene (table slab, background floor): the raster state after
/// the table was drawn, and its shaded output. A frame that starts from it is the same,
/// bit for bit, as one drawn from scratch: the solids are drawn onto the same z buffer,
/// and a pixel no solid wins keeps exactly the colour, depth and instance the full pass
/// would give it.
struct StaticLayer {
    camera: CameraModel,
    table: TableSpec,
    appearance: Appearance,
    inv_z: Vec<f32>,
    tri: Vec<u32>,
    records: Vec<raster::ShadeRecord>,
    out: RenderOutput,
}

impl StaticLayer {
    fn matches(&self, camera: &CameraModel, table: &TableSpec, appearance: &Appearance) -> bool {
        self.camera == *camera && self.table == *table && self.appearance == *appearance
    }
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer").field("cached_meshes", &self.meshes.len()).field("raster", &self.raster).finish()
    }
}

fn affine(iso: &Isometry3<f64>) -> Affine {
    let r: Matrix3<f64> = iso.rotation.to_rotation_matrix().into_inner();
    let t = iso.translation.vector;
    [
        [r[(0, 0)], r[(0, 1)], r[(0, 2)], t.x],
        [r[(1, 0)], r[(1, 1)], r[(1, 2)], t.y],
        [r[(2, 0)], r[(2, 1)], r[(2, 2)], t.z],
    ]
}

fn iso_is_finite(iso: &Isometry3<f64>) -> bool {
    let q = iso.rotation.quaternion();
    iso.translation.vector.iter().all(|v| v.is_finite()) && [q.w, q.i, q.j, q.k].iter().all(|v| v.is_finite())
}

#[inline]
fn to_u8(v: f32) -> u8 {
    // Non-negative after the max; `as` saturates above 255 and maps NaN to 0.
    (v.max(0.0) + 0.5) as u8
}

impl Renderer {
    /// A renderer with empty buffers and mesh cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// Renders one frame into freshly allocated images.
    pub fn render(
        &mut self,
        camera: &CameraModel,
        table: &TableSpec,
        solids: &[Solid],
        appearance: &Appearance,
    ) -> RenderOutput {
        // Empty buffers: `render_into` sizes and fills them (from the static layer).
        let mut out = RenderOutput::zeroed(0, 0);
        self.render_into(camera, table, solids, appearance, &mut out);
        out
    }

    /// Renders one frame into `out`, reusing its buffers (resized to the camera's image).
    /// Every pixel of `out` is overwritten.
    pub fn render_into(
        &mut self,
        camera: &CameraModel,
        table: &TableSpec,
        solids: &[Solid],
        appearance: &Appearance,
        out: &mut RenderOutput,
    ) {
        let k = &camera.intrinsics;
        let t_base_camera = camera.T_base_camera();
        let cam = Pinhole::of(k);
        let light = self.prepare(appearance);
        if !k.is_valid() || !iso_is_finite(&t_base_camera) {
            self.raster.begin(cam);
            self.on_layer = false;
            out.reshape(k.width_px, k.height_px);
            // Nothing can be seen: the background's base colour, no depth.
            let bg = Texture::new(&appearance.background, &self.noise).base();
            let c = light.color(bg, light.floor_factor);
            for px in out.rgb.data.chunks_exact_mut(3) {
                px.copy_from_slice(&c);
            }
            out.depth.data.fill(f32::NAN);
            out.instance.data.fill(0);
            return;
        }
        let t_camera_base = t_base_camera.inverse();

        // The static layer: the table slab drawn and shaded once per camera, table and
        // appearance; each frame restores its z buffer.
        match self.layer.take().filter(|l| l.matches(camera, table, appearance)) {
            Some(layer) => {
                self.raster.restore(cam, &layer.inv_z, &layer.tri, &layer.records, self.on_layer);
                self.layer = Some(layer);
            }
            None => {
                self.raster.begin(cam);
                self.draw_table(table, &t_camera_base, &light);
                self.raster.mark_clean();
                let mut static_out = RenderOutput::zeroed(k.width_px, k.height_px);
                let table_tex = Texture::new(&appearance.table, &self.noise);
                let bg_tex = Texture::new(&appearance.background, &self.noise);
                self.shade(&cam, &t_base_camera, &light, &table_tex, &bg_tex, &mut static_out, None);
                self.layer = Some(StaticLayer {
                    camera: camera.clone(),
                    table: *table,
                    appearance: appearance.clone(),
                    inv_z: self.raster.inv_z.clone(),
                    tri: self.raster.tri.clone(),
                    records: self.raster.records.clone(),
                    out: static_out,
                });
            }
        }
        let first_solid_record = self.raster.records.len() as u32;
        // From here on the raster holds the layer plus what the solids draw.
        self.on_layer = true;

        // Raster pass: every solid onto the table's z buffer.
        self.draw_solids(solids, &t_camera_base, &light);

        // Shading pass: the static layer's pixels as they are, the solids' shaded.
        if let Some(layer) = &self.layer {
            out.copy_from(&layer.out);
        } else {
            out.reshape(k.width_px, k.height_px);
        }
        let table_tex = Texture::new(&appearance.table, &self.noise);
        let bg_tex = Texture::new(&appearance.background, &self.noise);
        self.shade(&cam, &t_base_camera, &light, &table_tex, &bg_tex, out, Some(first_solid_record));
    }

    /// One frame in one pass, without the static layer: the reference it must equal.
    #[cfg(test)]
    fn render_in_one_pass(
        &mut self,
        camera: &CameraModel,
        table: &TableSpec,
        solids: &[Solid],
        appearance: &Appearance,
    ) -> RenderOutput {
        let k = &camera.intrinsics;
        let mut out = RenderOutput::zeroed(k.width_px, k.height_px);
        let t_base_camera = camera.T_base_camera();
        let cam = Pinhole::of(k);
        let light = self.prepare(appearance);
        let t_camera_base = t_base_camera.inverse();
        self.on_layer = false;
        self.raster.begin(cam);
        self.draw_table(table, &t_camera_base, &light);
        self.draw_solids(solids, &t_camera_base, &light);
        let table_tex = Texture::new(&appearance.table, &self.noise);
        let bg_tex = Texture::new(&appearance.background, &self.noise);
        self.shade(&cam, &t_base_camera, &light, &table_tex, &bg_tex, &mut out, None);
        out
    }

    /// The frame's light, with the noise tables of the table and floor textures ready.
    fn prepare(&mut self, appearance: &Appearance) -> Light {
        self.noise.prepare(&appearance.table);
        self.noise.prepare(&appearance.background);
        Light::new(appearance)
    }

    /// Draws every solid with a finite pose (after the table).
    fn draw_solids(&mut self, solids: &[Solid], t_camera_base: &Isometry3<f64>, light: &Light) {
        for s in solids.iter().filter(|s| iso_is_finite(&s.T_base_solid)) {
            let albedo = [f64::from(s.color_rgb[0]), f64::from(s.color_rgb[1]), f64::from(s.color_rgb[2])];
            let k_rgb = [
                (albedo[0] * light.rgb[0]) as f32,
                (albedo[1] * light.rgb[1]) as f32,
                (albedo[2] * light.rgb[2]) as f32,
            ];
            self.draw(&s.geometry, t_camera_base, &s.T_base_solid, light, s.instance_id, false, k_rgb);
        }
    }

    /// Draws the table slab (the first records of every frame).
    fn draw_table(&mut self, table: &TableSpec, t_camera_base: &Isometry3<f64>, light: &Light) {
        let [x0, x1] = table.x_range_m;
        let [y0, y1] = table.y_range_m;
        let thickness = if table.thickness_m.is_finite() { table.thickness_m.max(1e-3) } else { 1e-3 };
        if x1 > x0 && y1 > y0 {
            let geometry = SolidGeometry::Box { size_m: [x1 - x0, y1 - y0, thickness] };
            let pose = Isometry3::from_parts(
                Translation3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), -0.5 * thickness),
                Default::default(),
            );
            let k_rgb = [light.rgb[0] as f32, light.rgb[1] as f32, light.rgb[2] as f32];
            self.draw(&geometry, t_camera_base, &pose, light, table.instance_id, true, k_rgb);
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn draw(
        &mut self,
        geometry: &SolidGeometry,
        t_camera_base: &Isometry3<f64>,
        t_base_solid: &Isometry3<f64>,
        light: &Light,
        instance: u16,
        textured: bool,
        k_rgb: [f32; 3],
    ) {
        let key = MeshKey::of(geometry);
        if self.meshes.len() >= MESH_CACHE_LIMIT && !self.meshes.contains_key(&key) {
            self.meshes.clear();
        }
        let mesh = self.meshes.entry(key).or_insert_with(|| Mesh::build(geometry));
        let to_light_local = t_base_solid.rotation.inverse() * light.to_light_base;
        let lighting = MeshLighting {
            ambient: light.ambient,
            intensity: light.intensity,
            to_light_local: [to_light_local.x, to_light_local.y, to_light_local.z],
        };
        let t_camera_solid = t_camera_base * t_base_solid;
        self.raster.draw_mesh(mesh, &affine(&t_camera_solid), &lighting, instance, textured, k_rgb);
    }

    /// The per-pixel pass: depth and instance from the nearest record, colour from its
    /// lighting (and the table texture), or the lit background floor. With
    /// `only_from = Some(n)`, only the pixels whose nearest record is `n` or later are
    /// written (the rest of `out` already holds the static layer).
    #[allow(clippy::too_many_arguments)]
    fn shade(
        &self,
        cam: &Pinhole,
        t_base_camera: &Isometry3<f64>,
        light: &Light,
        table_tex: &Texture,
        bg_tex: &Texture,
        out: &mut RenderOutput,
        only_from: Option<u32>,
    ) {
        let r: Matrix3<f64> = t_base_camera.rotation.to_rotation_matrix().into_inner();
        let e = t_base_camera.translation.vector;
        let eye = [e.x, e.y, e.z];
        // Base-frame ray with camera-z 1 through pixel (x, y): row start + x * dx.
        let dx = [r[(0, 0)] / cam.fx, r[(1, 0)] / cam.fx, r[(2, 0)] / cam.fx];
        let lr = [light.rgb[0] as f32, light.rgb[1] as f32, light.rgb[2] as f32];
        let floor_s = light.floor_factor;
        let bg_base = light.color(bg_tex.base(), floor_s);
        let bg_plain = bg_tex.is_plain();
        let table_plain = table_tex.is_plain();
        let table_base = table_tex.base();
        let records = &self.raster.records;
        let w = cam.width;
        let rows = out
            .rgb
            .data
            .chunks_exact_mut(3 * w)
            .zip(out.depth.data.chunks_exact_mut(w))
            .zip(out.instance.data.chunks_exact_mut(w))
            .zip(self.raster.inv_z.chunks_exact(w).zip(self.raster.tri.chunks_exact(w)));
        for (y, (((rgb_row, depth_row), inst_row), (iz_row, tri_row))) in rows.enumerate() {
            let yf = y as f32;
            let (u0, v) = (-cam.cx / cam.fx, (y as f64 - cam.cy) / cam.fy);
            let row_ray: [f64; 3] = std::array::from_fn(|i| r[(i, 0)] * u0 + r[(i, 1)] * v + r[(i, 2)]);
            let pixels = rgb_row.chunks_exact_mut(3).zip(depth_row.iter_mut()).zip(inst_row.iter_mut());
            for (x, (((px, d), inst), (&iz, &tri))) in pixels.zip(iz_row.iter().zip(tri_row)).enumerate() {
                if only_from.is_some_and(|first| !(iz > 0.0 && tri >= first)) {
                    continue;
                }
                let (albedo, k, s) = if iz > 0.0 {
                    let z = 1.0 / iz;
                    let Some(rec) = records.get(tri as usize) else {
                        *d = f32::NAN;
                        *inst = 0;
                        px.copy_from_slice(&bg_base);
                        continue;
                    };
                    *d = z;
                    *inst = rec.instance;
                    let xf = x as f32;
                    let l = rec.light;
                    let s = z * (l[0] * xf + l[1] * yf + l[2]) + l[3];
                    let albedo = if !rec.textured {
                        [1.0; 3]
                    } else if table_plain {
                        table_base
                    } else {
                        let (xd, zd) = (x as f64, f64::from(z));
                        let px_ = eye[0] + zd * (row_ray[0] + xd * dx[0]);
                        let py_ = eye[1] + zd * (row_ray[1] + xd * dx[1]);
                        table_tex.eval(px_, py_)
                    };
                    (albedo, rec.k, s)
                } else {
                    *d = f32::NAN;
                    *inst = 0;
                    if bg_plain {
                        px.copy_from_slice(&bg_base);
                        continue;
                    }
                    let xd = x as f64;
                    let ray = [row_ray[0] + xd * dx[0], row_ray[1] + xd * dx[1], row_ray[2] + xd * dx[2]];
                    let t = (FLOOR_Z_M - eye[2]) / ray[2];
                    if t.is_nan() || t <= 0.0 || t.is_infinite() {
                        px.copy_from_slice(&bg_base);
                        continue;
                    }
                    (bg_tex.eval(eye[0] + t * ray[0], eye[1] + t * ray[1]), lr, floor_s)
                };
                px[0] = to_u8(albedo[0] * k[0] * s);
                px[1] = to_u8(albedo[1] * k[1] * s);
                px[2] = to_u8(albedo[2] * k[2] * s);
            }
        }
    }
}

/// The appearance's light, sanitised.
#[derive(Debug, Clone, Copy)]
struct Light {
    ambient: f64,
    intensity: f64,
    rgb: [f64; 3],
    /// Unit vector towards the light (opposite to the direction it travels), base frame.
    to_light_base: Vector3<f64>,
    /// Lighting factor of an upward-facing surface (the floor).
    floor_factor: f32,
}

impl Light {
    fn new(a: &Appearance) -> Self {
        let finite_or = |v: f64, d: f64| if v.is_finite() { v } else { d };
        let dir = Vector3::from(a.light_direction_base);
        let n = dir.norm();
        let (to_light_base, intensity) = if n.is_finite() && n > 1e-12 {
            (-dir / n, finite_or(a.light_intensity, 0.0).max(0.0))
        } else {
            (Vector3::z(), 0.0)
        };
        let ambient = finite_or(a.ambient, 0.0).max(0.0);
        let rgb = a.light_rgb.map(|c| finite_or(c, 1.0).max(0.0));
        let floor_factor = (ambient + intensity * to_light_base.z.max(0.0)) as f32;
        Self { ambient, intensity, rgb, to_light_base, floor_factor }
    }

    fn color(&self, albedo: [f32; 3], s: f32) -> [u8; 3] {
        [
            to_u8(albedo[0] * self.rgb[0] as f32 * s),
            to_u8(albedo[1] * self.rgb[1] as f32 * s),
            to_u8(albedo[2] * self.rgb[2] as f32 * s),
        ]
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
