//! The per-frame pixel view (base-frame points, height above the table plane, shading-
//! robust colour, robot pixels) and seeded region growing on it: the one segmentation
//! that the vision grounder and the segment tracker share.

use gam_core::color::{linear_lut, linear_to_lab, LabColor, WhiteBalance};
use gam_core::nalgebra::{Matrix3, Vector3};
use gam_core::wire::Frame;

use super::robot::RobotMask;

/// A colour compared across shading: the CIELAB chroma (a, b) of the white-balanced
/// pixel brought to a fixed brightness, and its own lightness. Lambert shading and the
/// light's intensity scale a surface's three channels by one factor (in the encoded
/// values as in linear light, up to the encoding's dark toe), which this chroma does not
/// see, so the faces of one object agree under any light, while the lightness (weighted
/// low, as shading changes it) keeps apart the achromatic colours.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ShadedColor {
    /// CIELAB lightness of the pixel, 0..100.
    pub l: f32,
    /// CIELAB a of the white-balanced pixel brought to a fixed brightness (its brightest
    /// encoded channel at 0.8).
    pub a_n: f32,
    /// CIELAB b, likewise.
    pub b_n: f32,
    /// A channel is saturated (>= 250): the chroma of the true colour is not known, only
    /// that it is this colour brightened past the sensor's range.
    pub clipped: bool,
    /// The encoded pixel (before white balance), for saturation checks.
    pub raw: [u8; 3],
    /// The encoded pixel scaled to its brightest channel (1).
    pub raw_n: [f32; 3],
    /// The brightest channel's level (of a summary: its 90th percentile).
    pub raw_max: f32,
}

/// An encoded value at least this is saturated.
const CLIPPED: u8 = 250;

/// Levels (of 255) by which a saturated pixel may miss the model brightened to it.
pub const SATURATION_TOL: f32 = 20.0;

/// Brightest a face of one object is against its typical bright face under one light
/// (a ratio of shading factors), as a factor on the encoded values.
const MAX_BRIGHTEN: f32 = 4.5;

/// How far the saturated encoded pixel `p` is from the unsaturated colour `m` brightened
/// by the factor that fits `p`'s unsaturated channels best: the largest channel miss,
/// levels, where a saturated channel of `p` misses by what the brightened colour lacks of
/// saturating; 255 when the factor is not a brightening of at most [`MAX_BRIGHTEN`]. A
/// pixel saturated in all channels is some bright, weakly coloured surface: it fits a
/// bright enough model whose channels are all at least 0.55 of its brightest.
fn saturation_error(p: [u8; 3], m: &ShadedColor) -> f32 {
    let m_n = m.raw_n;
    let m_max = m.raw_max.max(1.0);
    let sat = p.map(|v| v >= CLIPPED);
    let (mut num, mut den) = (0f32, 0f32);
    for k in 0..3 {
        if !sat[k] {
            num += f32::from(p[k]) * m_n[k];
            den += m_n[k] * m_n[k];
        }
    }
    if den < 1e-6 {
        let bright = f32::from(CLIPPED) <= MAX_BRIGHTEN * m_max;
        return if sat.iter().all(|s| *s) && bright && m_n.iter().all(|v| *v >= 0.55) { 0.0 } else { 255.0 };
    }
    let k = num / den;
    if !(m_max * 0.9..=m_max * MAX_BRIGHTEN).contains(&k) {
        return 255.0;
    }
    (0..3)
        .map(|c| {
            let pred = k * m_n[c];
            if sat[c] {
                (f32::from(CLIPPED) - pred).max(0.0)
            } else {
                (pred.min(255.0) - f32::from(p[c])).abs()
            }
        })
        .fold(0.0, f32::max)
}

/// The brightest channel of a pixel brought to a fixed brightness, 0..1 encoded.
const REFERENCE_MAX: f32 = 0.8;

impl ShadedColor {
    /// From an sRGB pixel with per-channel gains on the encoded values (`enc_gain`) and
    /// on linear light (`lin_gain`, for the lightness), through the sRGB-to-linear `lut`.
    fn from_srgb(rgb: [u8; 3], enc_gain: [f32; 3], lin_gain: [f32; 3], lut: &[f32; 256]) -> Self {
        let lin = [
            lut[rgb[0] as usize] * lin_gain[0],
            lut[rgb[1] as usize] * lin_gain[1],
            lut[rgb[2] as usize] * lin_gain[2],
        ];
        let y = 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2];
        let l = if y > 0.008_856 { 116.0 * y.cbrt() - 16.0 } else { 903.3 * y };
        let clipped = rgb.iter().any(|&v| v >= CLIPPED);
        let rmax = f32::from(rgb[0].max(rgb[1]).max(rgb[2])).max(1.0);
        let raw_n = rgb.map(|v| f32::from(v) / rmax);
        let e = [f32::from(rgb[0]) * enc_gain[0], f32::from(rgb[1]) * enc_gain[1], f32::from(rgb[2]) * enc_gain[2]];
        let max = e[0].max(e[1]).max(e[2]);
        if max < 2.0 {
            return Self { l, a_n: 0.0, b_n: 0.0, clipped, raw: rgb, raw_n, raw_max: rmax };
        }
        let k = REFERENCE_MAX / max;
        let decode = |v: f32| if v <= 0.040_45 { v / 12.92 } else { ((v + 0.055) / 1.055).powf(2.4) };
        let lab = linear_to_lab(e.map(|v| decode(v * k)));
        Self { l, a_n: lab.a, b_n: lab.b, clipped, raw: rgb, raw_n, raw_max: rmax }
    }

    /// Whether this pixel colour may be `model` under the same light: the distance below
    /// `threshold`, or, when one of the two is saturated, the saturated one is the other
    /// brightened until its channels clip (within [`SATURATION_TOL`] levels); two
    /// saturated colours compare with the threshold times `clipped_factor`.
    pub fn matches(&self, model: &ShadedColor, l_weight: f32, threshold: f32, clipped_factor: f32) -> bool {
        match (self.clipped, model.clipped) {
            (false, false) => self.distance(model, l_weight) <= threshold,
            (true, false) => saturation_error(self.raw, model) <= SATURATION_TOL,
            (false, true) => saturation_error(model.raw, self) <= SATURATION_TOL,
            (true, true) => self.distance(model, l_weight) <= threshold * clipped_factor,
        }
    }

    /// The typical colour of `colors`: component-wise medians over the unsaturated ones
    /// when at least a tenth are, else over all (then saturated, with the median raw
    /// pixel). `None` for none.
    pub fn summarize(colors: &[ShadedColor]) -> Option<ShadedColor> {
        if colors.is_empty() {
            return None;
        }
        let unclipped: Vec<&ShadedColor> = colors.iter().filter(|c| !c.clipped).collect();
        let use_all = unclipped.len() * 10 < colors.len() || unclipped.is_empty();
        let set: Vec<&ShadedColor> = if use_all { colors.iter().collect() } else { unclipped };
        let med = |f: &dyn Fn(&ShadedColor) -> f32| {
            let mut v: Vec<f32> = set.iter().map(|c| f(c)).collect();
            median(&mut v)
        };
        let raw = [0, 1, 2].map(|k| med(&|c| f32::from(c.raw[k])).round().clamp(0.0, 255.0) as u8);
        Some(ShadedColor {
            l: med(&|c| c.l),
            a_n: med(&|c| c.a_n),
            b_n: med(&|c| c.b_n),
            clipped: use_all && set.iter().any(|c| c.clipped),
            raw,
            raw_n: [0, 1, 2].map(|k| med(&|c| c.raw_n[k])),
            raw_max: {
                let mut v: Vec<f32> = set.iter().map(|c| c.raw_max).collect();
                percentile(&mut v, 0.9)
            },
        })
    }

    /// [`LabColor::distance`] on the brightness-free chroma, the pixel's lightness weighted
    /// by `l_weight`.
    pub fn distance(&self, other: &ShadedColor, l_weight: f32) -> f32 {
        let a = LabColor { l: self.l, a: self.a_n, b: self.b_n };
        let b = LabColor { l: other.l, a: other.a_n, b: other.b_n };
        a.distance(&b, l_weight)
    }
}

/// A white balance with its sRGB-to-linear table: pixels to [`ShadedColor`].
#[derive(Debug, Clone)]
pub struct ColorSpace {
    pub white_balance: WhiteBalance,
    /// The white balance's gains on encoded values (the linear gains to the power 1/2.2).
    enc_gain: [f32; 3],
    lut: [f32; 256],
}

impl ColorSpace {
    /// With the given white balance.
    pub fn new(white_balance: WhiteBalance) -> Self {
        let enc_gain = white_balance.gain.map(|g| if g.is_finite() && g > 0.0 { g.powf(1.0 / 2.2) } else { 1.0 });
        Self { white_balance, enc_gain, lut: linear_lut() }
    }

    /// Shades of gray (p = 6) over every fourth pixel in each direction with valid depth
    /// that is not the robot's.
    pub fn estimate(frame: &Frame, robot: Option<&RobotMask>) -> Self {
        let w = frame.rgb.width_px as usize;
        let depth = &frame.depth.data;
        let wb = WhiteBalance::shades_of_gray(&frame.rgb, 6.0, |i| {
            let (x, y) = (i % w.max(1), i / w.max(1));
            x % 4 == 0
                && y % 4 == 0
                && depth.get(i).is_some_and(|d| d.is_finite())
                && !robot.is_some_and(|m| m.covers(i))
        });
        Self::new(wb)
    }

    /// The colour of one sRGB pixel.
    pub fn color(&self, rgb: [u8; 3]) -> ShadedColor {
        ShadedColor::from_srgb(rgb, self.enc_gain, self.white_balance.gain, &self.lut)
    }
}

/// The table top seen in a frame: a plane `z = a x + b y + c` in the base frame (metres),
/// fitted to the lowest large horizontal surface, with its inlier samples for local
/// height estimates.
#[derive(Debug, Clone, PartialEq)]
pub struct TablePlane {
    pub a: f32,
    pub b: f32,
    pub c: f32,
    /// Inlier samples `[x, y, residual]`, metres.
    samples: Vec<[f32; 3]>,
}

/// Side of the histogram bins of sample heights, metres.
const PLANE_BIN_M: f32 = 0.002;
/// Lowest and highest sample height binned, metres.
const PLANE_Z_RANGE_M: [f32; 2] = [-0.5, 1.0];
/// Samples at least this many (and this share of the largest bin) make a surface.
const PLANE_MIN_SAMPLES: usize = 60;
const PLANE_MIN_SHARE: f32 = 0.3;

impl TablePlane {
    /// A horizontal plane at `z_m`.
    pub fn horizontal(z_m: f32) -> Self {
        Self { a: 0.0, b: 0.0, c: z_m, samples: Vec::new() }
    }

    /// Fits the table plane to every fourth pixel in each direction with valid depth that
    /// is not the robot's: the lowest well-supported mode of the sample heights (the
    /// table is the lowest large surface; nothing in view rests below it), then a least
    /// squares plane through the samples near it, refitted on its own inliers. `None`
    /// when no surface has enough samples.
    pub fn estimate(frame: &Frame, robot: Option<&RobotMask>) -> Option<Self> {
        let cam = CameraF32::of(frame);
        let (w, h) = (frame.depth.width_px as usize, frame.depth.height_px as usize);
        let mut pts: Vec<[f32; 3]> = Vec::with_capacity((w / 4 + 1) * (h / 4 + 1));
        for y in (0..h).step_by(4) {
            for x in (0..w).step_by(4) {
                let i = y * w + x;
                let d = frame.depth.data.get(i).copied().unwrap_or(f32::NAN);
                if !(d.is_finite() && d > 0.0) || robot.is_some_and(|m| m.covers(i)) {
                    continue;
                }
                pts.push(cam.backproject(x, y, d));
            }
        }
        let nbins = ((PLANE_Z_RANGE_M[1] - PLANE_Z_RANGE_M[0]) / PLANE_BIN_M) as usize;
        let mut hist = vec![0usize; nbins];
        let bin_of = |z: f32| {
            let b = ((z - PLANE_Z_RANGE_M[0]) / PLANE_BIN_M).floor();
            (b >= 0.0 && (b as usize) < nbins).then_some(b as usize)
        };
        for p in &pts {
            if let Some(b) = bin_of(p[2]) {
                hist[b] += 1;
            }
        }
        // Counts over three bins, so that a surface straddling a bin edge counts whole.
        let smooth: Vec<usize> = (0..nbins)
            .map(|b| hist[b] + if b > 0 { hist[b - 1] } else { 0 } + hist.get(b + 1).copied().unwrap_or(0))
            .collect();
        let max = smooth.iter().copied().max().unwrap_or(0);
        let need = PLANE_MIN_SAMPLES.max((PLANE_MIN_SHARE * max as f32) as usize);
        let peak = (0..nbins).find(|&b| {
            smooth[b] >= need
                && (b == 0 || smooth[b] >= smooth[b - 1])
                && smooth.get(b + 1).is_none_or(|n| smooth[b] >= *n)
        })?;
        let z0 = PLANE_Z_RANGE_M[0] + (peak as f32 + 0.5) * PLANE_BIN_M;
        let mut plane = Self::horizontal(z0);
        for tol in [0.006f32, 0.003] {
            let inliers: Vec<[f32; 3]> =
                pts.iter().copied().filter(|p| (p[2] - plane.z_at(p[0], p[1])).abs() < tol).collect();
            if inliers.len() < PLANE_MIN_SAMPLES {
                break;
            }
            plane = Self::fit(&inliers).filter(|p| p.a.abs() < 0.1 && p.b.abs() < 0.1).unwrap_or_else(|| {
                let mut z: Vec<f32> = inliers.iter().map(|p| p[2]).collect();
                Self::horizontal(median(&mut z))
            });
        }
        plane.samples = pts
            .iter()
            .filter_map(|p| {
                let r = p[2] - plane.z_at(p[0], p[1]);
                (r.abs() < 0.003).then_some([p[0], p[1], r])
            })
            .collect();
        Some(plane)
    }

    /// Least squares `z = a x + b y + c`.
    fn fit(pts: &[[f32; 3]]) -> Option<Self> {
        let n = pts.len() as f64;
        let (mx, my, mz) = pts
            .iter()
            .fold((0.0, 0.0, 0.0), |s, p| (s.0 + f64::from(p[0]), s.1 + f64::from(p[1]), s.2 + f64::from(p[2])));
        let (mx, my, mz) = (mx / n, my / n, mz / n);
        let mut m = Matrix3::<f64>::zeros();
        let mut v = Vector3::<f64>::zeros();
        for p in pts {
            let (x, y, z) = (f64::from(p[0]) - mx, f64::from(p[1]) - my, f64::from(p[2]) - mz);
            m[(0, 0)] += x * x;
            m[(0, 1)] += x * y;
            m[(1, 1)] += y * y;
            v[0] += x * z;
            v[1] += y * z;
        }
        m[(1, 0)] = m[(0, 1)];
        m[(2, 2)] = 1.0;
        let s = m.lu().solve(&v)?;
        let (a, b) = (s[0], s[1]);
        let c = mz - a * mx - b * my;
        (a.is_finite() && b.is_finite() && c.is_finite()).then(|| Self {
            a: a as f32,
            b: b as f32,
            c: c as f32,
            samples: Vec::new(),
        })
    }

    /// The plane's height at (x, y).
    pub fn z_at(&self, x: f32, y: f32) -> f32 {
        self.a * x + self.b * y + self.c
    }

    /// The table's height at (x, y) from the inlier samples within `radius_m` (their
    /// median residual added to the plane), the plane alone when fewer than 20 are there.
    pub fn local_z_at(&self, x: f32, y: f32, radius_m: f32) -> f32 {
        let r2 = radius_m * radius_m;
        let mut res: Vec<f32> =
            self.samples.iter().filter(|s| (s[0] - x).powi(2) + (s[1] - y).powi(2) <= r2).map(|s| s[2]).collect();
        let base = self.z_at(x, y);
        if res.len() < 20 {
            base
        } else {
            base + median(&mut res)
        }
    }
}

/// The median of `v` (reordered), 0 for none.
pub fn median(v: &mut [f32]) -> f32 {
    percentile(v, 0.5)
}

/// The value at fraction `q` (0..1) of the sorted `v` (nearest rank; `v` is reordered),
/// 0 for none.
pub fn percentile(v: &mut [f32], q: f32) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let k = ((v.len() - 1) as f32 * q.clamp(0.0, 1.0)).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    *x
}

/// The camera in f32 for per-pixel work: intrinsics and `T_base_camera`.
#[derive(Debug, Clone, Copy)]
pub struct CameraF32 {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    rot: [[f32; 3]; 3],
    t: [f32; 3],
}

impl CameraF32 {
    pub fn of(frame: &Frame) -> Self {
        let i = frame.header.intrinsics;
        let iso = frame.header.T_base_camera.to_isometry();
        let r = iso.rotation.to_rotation_matrix().into_inner();
        let tv = iso.translation.vector;
        Self {
            fx: i.fx_px as f32,
            fy: i.fy_px as f32,
            cx: i.cx_px as f32,
            cy: i.cy_px as f32,
            rot: std::array::from_fn(|a| std::array::from_fn(|b| r[(a, b)] as f32)),
            t: [tv.x as f32, tv.y as f32, tv.z as f32],
        }
    }

    /// The base-frame point at pixel centre (x, y) with camera depth `d`.
    #[inline]
    pub fn backproject(&self, x: usize, y: usize, d: f32) -> [f32; 3] {
        let pc = [(x as f32 - self.cx) / self.fx * d, (y as f32 - self.cy) / self.fy * d, d];
        std::array::from_fn(|a| self.rot[a][0] * pc[0] + self.rot[a][1] * pc[1] + self.rot[a][2] * pc[2] + self.t[a])
    }

    /// Focal length along x, pixels.
    pub fn fx(&self) -> f32 {
        self.fx
    }
}

/// Pixel flags.
const VALID: u8 = 1;
const ROBOT: u8 = 2;
const TABLE: u8 = 4;

/// One pixel as the segmentation sees it.
#[derive(Debug, Clone, Copy, Default)]
pub struct PixelInfo {
    /// Base-frame point, metres (valid pixels).
    pub p: [f32; 3],
    /// Camera depth, metres (NaN invalid).
    pub depth_m: f32,
    /// Height above the table plane, metres (valid pixels; `INFINITY` without a plane).
    pub height_m: f32,
    pub color: ShadedColor,
    flags: u8,
}

impl PixelInfo {
    /// Finite, positive depth.
    pub fn valid(&self) -> bool {
        self.flags & VALID != 0
    }

    /// May show the robot (self-filter).
    pub fn robot(&self) -> bool {
        self.flags & ROBOT != 0
    }

    /// Valid, not the robot, and on the table plane.
    pub fn table(&self) -> bool {
        self.flags & TABLE != 0
    }

    /// Valid, not the robot and above the table: something that may be segmented.
    pub fn object(&self) -> bool {
        self.flags & (VALID | ROBOT | TABLE) == VALID
    }
}

/// Everything per frame the segmentation reads: the frame, the robot's pixels, the
/// colour space and the table plane.
#[derive(Debug, Clone)]
pub struct FrameView<'a> {
    pub frame: &'a Frame,
    pub robot: Option<&'a RobotMask>,
    pub colors: ColorSpace,
    pub plane: Option<TablePlane>,
    pub cam: CameraF32,
    /// Pixels within this height of the table plane are the table, metres.
    pub table_tol_m: f32,
    pub width: usize,
    pub height: usize,
}

impl<'a> FrameView<'a> {
    /// A view of `frame` with a given colour space and plane (a tracker keeps those of
    /// its reinit frame).
    pub fn new(
        frame: &'a Frame,
        robot: Option<&'a RobotMask>,
        colors: ColorSpace,
        plane: Option<TablePlane>,
        table_tol_m: f32,
    ) -> Self {
        let robot = robot.filter(|m| m.width_px() == frame.rgb.width_px && m.height_px() == frame.rgb.height_px);
        Self {
            frame,
            robot,
            colors,
            plane,
            cam: CameraF32::of(frame),
            table_tol_m,
            width: frame.rgb.width_px as usize,
            height: frame.rgb.height_px as usize,
        }
    }

    /// A view that estimates the white balance and the table plane from `frame`.
    pub fn estimate(frame: &'a Frame, robot: Option<&'a RobotMask>, table_tol_m: f32) -> Self {
        let colors = ColorSpace::estimate(frame, robot);
        let plane = TablePlane::estimate(frame, robot);
        Self::new(frame, robot, colors, plane, table_tol_m)
    }

    /// Computes one pixel (no cache).
    fn compute(&self, i: usize) -> PixelInfo {
        let (x, y) = (i % self.width, i / self.width);
        let d = self.frame.depth.data.get(i).copied().unwrap_or(f32::NAN);
        let rgb = self.frame.rgb.data.get(3 * i..3 * i + 3).map_or([0; 3], |c| [c[0], c[1], c[2]]);
        let mut info =
            PixelInfo { depth_m: d, height_m: f32::INFINITY, color: self.colors.color(rgb), ..Default::default() };
        if self.robot.is_some_and(|m| m.is_robot(i, d)) {
            info.flags |= ROBOT;
        }
        if d.is_finite() && d > 0.0 {
            info.flags |= VALID;
            info.p = self.cam.backproject(x, y, d);
            if let Some(pl) = &self.plane {
                info.height_m = info.p[2] - pl.z_at(info.p[0], info.p[1]);
                if info.height_m.abs() <= self.table_tol_m && info.flags & ROBOT == 0 {
                    info.flags |= TABLE;
                }
            }
        }
        info
    }

    /// Pixel `i`, through the cache in `s`.
    #[inline]
    pub fn pixel(&self, s: &mut Scratch, i: usize) -> PixelInfo {
        if s.stamp[i] != s.frame_gen {
            s.stamp[i] = s.frame_gen;
            s.info[i] = self.compute(i);
        }
        s.info[i]
    }

    /// Pixel index of integer pixel (x, y).
    pub fn index(&self, x: usize, y: usize) -> usize {
        y * self.width + x
    }
}

/// Buffers reused from frame to frame: the pixel cache and the region marks.
#[derive(Debug, Default)]
pub struct Scratch {
    stamp: Vec<u32>,
    frame_gen: u32,
    info: Vec<PixelInfo>,
    mark: Vec<u32>,
    mark_gen: u32,
    queue: Vec<u32>,
}

impl Scratch {
    /// Starts a new frame of `n` pixels: the pixel cache is invalidated.
    pub fn begin_frame(&mut self, n: usize) {
        if self.stamp.len() != n {
            self.stamp = vec![0; n];
            self.info = vec![PixelInfo::default(); n];
            self.mark = vec![0; n];
            self.frame_gen = 0;
            self.mark_gen = 0;
        }
        self.frame_gen = self.frame_gen.wrapping_add(1);
        if self.frame_gen == 0 {
            self.stamp.fill(0);
            self.frame_gen = 1;
        }
    }

    fn new_marks(&mut self) -> u32 {
        self.mark_gen = self.mark_gen.wrapping_add(1);
        if self.mark_gen == 0 {
            self.mark.fill(0);
            self.mark_gen = 1;
        }
        self.mark_gen
    }
}

/// Limits of one region growing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrowParams {
    /// Largest [`ShadedColor::distance`] to the model colour.
    pub color_threshold: f32,
    /// The threshold is this many times larger when the pixel or the model is saturated
    /// (a face lit past the sensor's range loses its chroma).
    pub clipped_factor: f32,
    /// Lightness weight of the colour distance.
    pub l_weight: f32,
    /// Largest camera-depth jump between 4-neighbours, metres.
    pub max_step_m: f32,
    /// Largest base-frame (x, y) distance from `origin_xy_m`, metres.
    pub max_radius_m: f32,
    /// Where the radius is measured from; the first admissible seed's point when `None`.
    pub origin_xy_m: Option<[f32; 2]>,
    /// Largest region, pixels.
    pub max_pixels: usize,
    /// Pixels within this distance of the point are left out (the hand and what it
    /// holds, when the region is not what it holds), base frame.
    pub exclude_sphere: Option<([f32; 3], f32)>,
    /// Only pixels within this distance of the point may join (what the hand holds),
    /// base frame.
    pub include_sphere: Option<([f32; 3], f32)>,
}

/// A grown region.
#[derive(Debug, Clone, Default)]
pub struct Segment {
    /// Pixel indices, in growing order.
    pub pixels: Vec<u32>,
    /// Their base-frame points.
    pub points: Vec<[f32; 3]>,
    /// Inclusive pixel bounds `[x0, y0, x1, y1]`.
    pub bounds: [usize; 4],
    /// Mean pixel position.
    pub centroid_px: [f64; 2],
    /// Typical colour ([`ShadedColor::summarize`]).
    pub color: ShadedColor,
    /// Whether a limit (radius or size) stopped the growing.
    pub limited: bool,
    /// Pixels with a 4-neighbour that is the robot's or in the excluded sphere: where the
    /// object may go on behind an occluder of the robot's.
    pub occluded_px: usize,
    /// The lowest base-frame z of the pixels with a 4-neighbour on a nearer surface
    /// (something in front of the object there); `INFINITY` for none.
    pub occluded_in_front_min_z_m: f32,
    /// Pixels with a 4-neighbour on the table plane within the depth step: where the
    /// object meets the table (an object in the air has none).
    pub table_contact_px: usize,
}

impl Segment {
    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }
}

/// Whether a valid pixel lies inside the sphere.
fn in_sphere(info: &PixelInfo, sphere: Option<([f32; 3], f32)>) -> bool {
    sphere.is_some_and(|(c, r)| {
        info.valid() && (info.p[0] - c[0]).powi(2) + (info.p[1] - c[1]).powi(2) + (info.p[2] - c[2]).powi(2) < r * r
    })
}

/// Whether pixel `info` may join a region of colour `model` under `p`.
fn admissible(info: &PixelInfo, model: &ShadedColor, p: &GrowParams, origin: [f32; 2]) -> bool {
    if !info.object() {
        return false;
    }
    if in_sphere(info, p.exclude_sphere) {
        return false;
    }
    if let Some((c, r)) = p.include_sphere {
        let d2 = (info.p[0] - c[0]).powi(2) + (info.p[1] - c[1]).powi(2) + (info.p[2] - c[2]).powi(2);
        if d2 > r * r {
            return false;
        }
    }
    if (info.p[0] - origin[0]).powi(2) + (info.p[1] - origin[1]).powi(2) > p.max_radius_m * p.max_radius_m {
        return false;
    }
    info.color.matches(model, p.l_weight, p.color_threshold, p.clipped_factor)
}

/// Whether pixel `i` may join a region of colour `model` (as [`grow`] decides, without
/// the neighbour continuity and the radius).
pub fn matches(view: &FrameView<'_>, s: &mut Scratch, i: usize, model: &ShadedColor, p: &GrowParams) -> bool {
    let info = view.pixel(s, i);
    let unbounded = GrowParams { max_radius_m: f32::INFINITY, ..*p };
    admissible(&info, model, &unbounded, [0.0, 0.0])
}

/// Grows a region from `seeds` (pixel indices; those not admissible are skipped): a
/// 4-neighbour joins when it is valid, not the robot, above the table, of a colour within
/// the threshold of `model`, within the radius of the origin (the first admissible seed
/// unless given), outside the excluded sphere, and its depth differs from its
/// neighbour's by at most the step.
pub fn grow(view: &FrameView<'_>, s: &mut Scratch, seeds: &[usize], model: &ShadedColor, p: &GrowParams) -> Segment {
    let gen = s.new_marks();
    let mut seg = Segment {
        bounds: [usize::MAX, usize::MAX, 0, 0],
        occluded_in_front_min_z_m: f32::INFINITY,
        ..Default::default()
    };
    let mut queue = std::mem::take(&mut s.queue);
    queue.clear();
    let mut origin: Option<[f32; 2]> = p.origin_xy_m;
    for &i in seeds {
        if i >= s.mark.len() || s.mark[i] == gen {
            continue;
        }
        let info = view.pixel(s, i);
        let o = origin.unwrap_or([info.p[0], info.p[1]]);
        if admissible(&info, model, p, o) {
            origin = Some(o);
            s.mark[i] = gen;
            queue.push(i as u32);
        }
    }
    let Some(origin) = origin.filter(|_| !queue.is_empty()) else {
        s.queue = queue;
        return Segment::default();
    };
    let (w, h) = (view.width, view.height);
    let (mut sx, mut sy) = (0f64, 0f64);
    let mut colors: Vec<ShadedColor> = Vec::new();
    let mut head = 0;
    while head < queue.len() {
        let i = queue[head] as usize;
        head += 1;
        let info = view.pixel(s, i);
        let (x, y) = (i % w, i / w);
        seg.pixels.push(i as u32);
        seg.points.push(info.p);
        seg.bounds = [seg.bounds[0].min(x), seg.bounds[1].min(y), seg.bounds[2].max(x), seg.bounds[3].max(y)];
        sx += x as f64;
        sy += y as f64;
        colors.push(info.color);
        if seg.pixels.len() >= p.max_pixels {
            seg.limited = true;
            break;
        }
        let (mut occluded, mut in_front, mut contact) = (false, false, false);
        let mut visit = |j: usize, s: &mut Scratch, queue: &mut Vec<u32>, seg: &mut Segment| {
            if s.mark[j] == gen {
                return;
            }
            let n = view.pixel(s, j);
            if n.robot() || in_sphere(&n, p.exclude_sphere) {
                occluded = true;
                return;
            }
            if (n.depth_m - info.depth_m).abs() > p.max_step_m {
                in_front |= n.valid() && n.depth_m < info.depth_m;
                return;
            }
            if n.table() {
                contact = true;
                return;
            }
            if !admissible_radius(&n, model, p, origin, seg) {
                return;
            }
            s.mark[j] = gen;
            queue.push(j as u32);
        };
        if x > 0 {
            visit(i - 1, s, &mut queue, &mut seg);
        }
        if x + 1 < w {
            visit(i + 1, s, &mut queue, &mut seg);
        }
        if y > 0 {
            visit(i - w, s, &mut queue, &mut seg);
        }
        if y + 1 < h {
            visit(i + w, s, &mut queue, &mut seg);
        }
        seg.occluded_px += usize::from(occluded);
        seg.table_contact_px += usize::from(contact);
        if in_front {
            seg.occluded_in_front_min_z_m = seg.occluded_in_front_min_z_m.min(info.p[2]);
        }
    }
    let n = seg.pixels.len().max(1) as f64;
    seg.centroid_px = [sx / n, sy / n];
    seg.color = ShadedColor::summarize(&colors).unwrap_or_default();
    s.queue = queue;
    seg
}

/// [`admissible`] with the radius, noting on `seg` when the radius alone refused it.
fn admissible_radius(n: &PixelInfo, model: &ShadedColor, p: &GrowParams, origin: [f32; 2], seg: &mut Segment) -> bool {
    let unbounded = GrowParams { max_radius_m: f32::INFINITY, ..*p };
    if !admissible(n, model, &unbounded, origin) {
        return false;
    }
    let inside = (n.p[0] - origin[0]).powi(2) + (n.p[1] - origin[1]).powi(2) <= p.max_radius_m * p.max_radius_m;
    if !inside {
        seg.limited = true;
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shaded_color_ignores_shading_and_separates_the_palette() {
        let cs = ColorSpace::new(WhiteBalance::default());
        let shade = |c: [u8; 3], s: f32| c.map(|v| (f32::from(v) * s).round().min(255.0) as u8);
        let (mut max_within, mut min_between) = (0f32, f32::INFINITY);
        for (n, c) in gam_core::color::PALETTE {
            let lit = cs.color(c);
            for s in [0.3f32, 0.45, 0.6, 0.8, 1.2] {
                let d = lit.distance(&cs.color(shade(c, s)), 0.2);
                max_within = max_within.max(d);
                assert!(d < 13.0, "{n} shaded by {s}: {d}");
            }
            for (m, e) in gam_core::color::PALETTE {
                let achromatic = |x: &str| matches!(x, "white" | "gray" | "black");
                if m <= n || (achromatic(n) && achromatic(m)) {
                    continue;
                }
                let d = lit.distance(&cs.color(e), 0.2);
                min_between = min_between.min(d);
                let need = if (n, m) == ("brown", "orange") { 16.0 } else { 25.0 };
                assert!(d > need, "{n} vs {m}: {d}");
            }
        }
        eprintln!("largest distance under shading {max_within:.1}, smallest between palette colours {min_between:.1}");
    }
}
