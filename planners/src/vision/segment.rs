//! Scene segmentation of one RGB-D frame, from its pixels, depth and calibration only.
//!
//! 1. Every pixel with depth is back-projected to the base frame.
//! 2. The table height is estimated as the mode of z over the workspace (1 mm bins,
//!    refined by the mean around the mode): the calibration says z = 0, the estimate
//!    absorbs a small offset.
//! 3. Foreground: pixels inside the workspace box, more than a few millimetres above the
//!    table and below a ceiling (which leaves out the arm at its observation pose); the
//!    robot's base column lies behind the workspace's near edge.
//! 4. White balance: shades of gray (`gam_core::color::WhiteBalance`) over the pixels the
//!    configuration names (see [`WhiteBalancePixels`]).
//! 5. Objects: connected components (4-neighbours, union-find) of foreground pixels
//!    whose back-projected points are close in 3D (depth continuity) and whose
//!    white-balanced chromaticities are close (colour continuity, blind to lightness so
//!    that shading does not split a face). `imageproc`'s `connected_components` labels
//!    runs of equal pixel values only, so it cannot take this pairwise predicate.
//! 6. Small components are dropped; each kept one is described ([`super::describe`]).
//!    A container (concave segment) whose inner region holds something standing above its
//!    floor is split: the contents become a segment of their own (a red block in a red
//!    bowl has the bowl's colour and touches its floor).

use gam_core::color::WhiteBalance;
use gam_core::wire::Frame;
use gam_core::PixelPoint;

use super::colour::SegmentColour;
use super::describe::{self, Shape};
use super::geom::xy;

/// Which pixels the white balance is estimated from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WhiteBalancePixels {
    /// Every pixel of the frame.
    All,
    /// The workspace: table and objects (what the planner will name colours on).
    Workspace,
    /// Unsaturated pixels of the robot's base column (known to be white-gray), falling
    /// back to the workspace when too few are seen.
    Robot,
    /// No white balance.
    None,
}

/// Parameters of the segmentation.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentConfig {
    /// Workspace box in the base frame, metres.
    pub workspace_x_m: [f64; 2],
    pub workspace_y_m: [f64; 2],
    /// Foreground lies this far above the table at least...
    pub min_height_m: f64,
    /// ... and below this.
    pub max_height_m: f64,
    /// Neighbouring pixels farther apart in 3D than this are not connected.
    pub max_gap_m: f64,
    /// Chromaticity step allowed between neighbours (bright pixels)...
    pub max_chroma_step: f32,
    /// ... plus this over the darker pixel's linear intensity sum (noise of dark pixels).
    pub dark_chroma_slack: f32,
    /// Touching regions whose mean chromaticities differ by less than this merge.
    pub max_region_chroma_step: f32,
    /// Regions smaller than this merge with a same-coloured neighbour up to
    /// `fragment_gap_m` away in 3D.
    pub fragment_px: usize,
    pub fragment_gap_m: f64,
    /// Components with fewer pixels are dropped.
    pub min_area_px: usize,
    /// Minkowski norm of the shades-of-gray estimate.
    pub white_balance_p: f32,
    pub white_balance_pixels: WhiteBalancePixels,
    /// Region of the robot's base column (base frame x, y ranges; z above the table).
    pub robot_x_m: [f64; 2],
    pub robot_y_m: [f64; 2],
}

impl Default for SegmentConfig {
    /// The values the tests and the measurements in `select` were made with.
    fn default() -> Self {
        Self {
            workspace_x_m: [0.15, 1.0],
            workspace_y_m: [-0.7, 0.7],
            min_height_m: 0.004,
            max_height_m: 0.4,
            max_gap_m: 0.015,
            max_chroma_step: 0.035,
            dark_chroma_slack: 0.004,
            max_region_chroma_step: 0.05,
            fragment_px: 120,
            fragment_gap_m: 0.04,
            min_area_px: 30,
            white_balance_p: 6.0,
            white_balance_pixels: WhiteBalancePixels::Robot,
            robot_x_m: [-0.3, 0.12],
            robot_y_m: [-0.2, 0.2],
        }
    }
}

/// One object hypothesis: a connected region of the frame with its description.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Index in [`Segmentation::segments`]; its label in [`Segmentation::labels`] is `index + 1`.
    pub index: usize,
    pub area_px: usize,
    /// Bounding box in pixels, `[x0, y0, x1, y1)`.
    pub bbox_px: [u32; 4],
    /// A point on the segment: the centre of its largest inscribed disc.
    pub point: PixelPoint,
    pub colour: SegmentColour,
    pub shape: Shape,
    /// Whether it touches the image border (it may be cut off).
    pub touches_border: bool,
}

/// A segmented frame.
#[derive(Debug, Clone)]
pub struct Segmentation {
    pub width_px: u32,
    pub height_px: u32,
    /// Estimated table height in the base frame.
    pub table_z_m: f64,
    pub white_balance: WhiteBalance,
    /// Per pixel: 0 for no segment, `k` for `segments[k - 1]`.
    pub labels: Vec<u32>,
    pub segments: Vec<Segment>,
    /// Per pixel: base x, y and height above the table (NaN without depth).
    pub points: Vec<[f32; 3]>,
}

impl Segmentation {
    /// The segment at a pixel.
    pub fn segment_at(&self, p: PixelPoint) -> Option<&Segment> {
        let (c, r) = p.pixel(self.width_px, self.height_px)?;
        let l = *self.labels.get(r as usize * self.width_px as usize + c as usize)?;
        l.checked_sub(1).and_then(|i| self.segments.get(i as usize))
    }

    /// Height above the table at a pixel (NaN without depth).
    pub fn height_at(&self, p: PixelPoint) -> f32 {
        p.pixel(self.width_px, self.height_px)
            .and_then(|(c, r)| self.points.get(r as usize * self.width_px as usize + c as usize))
            .map_or(f32::NAN, |q| q[2])
    }
}

/// How two neighbouring pixels relate.
/// How two neighbouring pixels relate.
enum Link {
    /// Close in 3D and in colour: the same region.
    Same,
    /// Close in 3D, different in colour.
    Touching,
    /// A few centimetres apart in 3D (a fragment cut off at a grazing surface).
    Near,
    /// Apart in 3D.
    Apart,
}

/// Union-find over compact indices (path halving; the smaller root wins: deterministic).
struct Dsu {
    parent: Vec<u32>,
}

impl Dsu {
    /// `n` singletons.
    fn new(n: usize) -> Self {
        Self { parent: (0..n as u32).collect() }
    }

    /// The root of `x`.
    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let p = self.parent[x as usize];
            self.parent[x as usize] = self.parent[p as usize];
            x = self.parent[x as usize];
        }
        x
    }

    /// Joins the sets of `a` and `b`.
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }
}

/// The foreground in compact form: pixel indices, and per foreground pixel its
/// white-balanced linear RGB, chromaticity and whether a channel is clipped.
struct Foreground {
    pixels: Vec<u32>,
    lin: Vec<[f32; 3]>,
    /// (r, g) chromaticity and the linear intensity sum.
    chroma: Vec<[f32; 3]>,
    clipped: Vec<bool>,
}

/// Segments a frame (see the module docs).
pub fn segment(frame: &Frame, config: &SegmentConfig) -> Segmentation {
    let (w, h) = (frame.rgb.width_px, frame.rgb.height_px);
    let (wu, hu) = (w as usize, h as usize);
    let n = wu * hu;
    let mut points = back_project(frame);
    let ws = |p: &[f32; 3]| {
        let (x, y) = (f64::from(p[0]), f64::from(p[1]));
        x >= config.workspace_x_m[0]
            && x <= config.workspace_x_m[1]
            && y >= config.workspace_y_m[0]
            && y <= config.workspace_y_m[1]
    };
    let table_z = table_height(&points, &ws);
    // Heights above the table from here on; the foreground and its compact index.
    let tz = table_z as f32;
    let (lo, hi) = (config.min_height_m as f32, config.max_height_m as f32);
    let mut compact = vec![u32::MAX; n];
    let mut pixels: Vec<u32> = Vec::new();
    for (i, p) in points.iter_mut().enumerate() {
        p[2] -= tz;
        if p[2] > lo && p[2] < hi && ws(p) {
            compact[i] = pixels.len() as u32;
            pixels.push(i as u32);
        }
    }
    let wb = white_balance(frame, &points, &compact, config, &ws);
    let lut = super::colour::decode_lut();
    let rgb = &frame.rgb.data;
    let mut fgd = Foreground {
        lin: Vec::with_capacity(pixels.len()),
        chroma: Vec::with_capacity(pixels.len()),
        clipped: Vec::with_capacity(pixels.len()),
        pixels,
    };
    for &i in &fgd.pixels {
        let px = &rgb[3 * i as usize..3 * i as usize + 3];
        let c = [lut[px[0] as usize] * wb.gain[0], lut[px[1] as usize] * wb.gain[1], lut[px[2] as usize] * wb.gain[2]];
        let s = c[0] + c[1] + c[2];
        fgd.chroma.push(if s > 1e-6 { [c[0] / s, c[1] / s, s] } else { [1.0 / 3.0, 1.0 / 3.0, 0.0] });
        fgd.lin.push(c);
        fgd.clipped.push(px.iter().any(|&v| v >= 254));
    }
    let gap2 = (config.max_gap_m * config.max_gap_m) as f32;
    let near2 = (config.fragment_gap_m * config.fragment_gap_m) as f32;
    let similar = |a: usize, b: usize, ca: usize, cb: usize| -> Link {
        let (p, q) = (&points[a], &points[b]);
        let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
        if d2.is_nan() || d2 > near2 {
            return Link::Apart;
        }
        if d2 > gap2 {
            return Link::Near;
        }
        let (x, y) = (&fgd.chroma[ca], &fgd.chroma[cb]);
        let step = (x[0] - y[0]).hypot(x[1] - y[1]);
        if step <= config.max_chroma_step + config.dark_chroma_slack / x[2].min(y[2]).max(1e-3) {
            Link::Same
        } else {
            Link::Touching
        }
    };
    let mut dsu = Dsu::new(fgd.pixels.len());
    // Depth-continuous neighbours of different chromaticity (flag true), and fragments a
    // few centimetres apart (false): candidates for merging whole regions.
    let mut soft: Vec<(u32, u32, bool)> = Vec::new();
    for (ca, &pi) in fgd.pixels.iter().enumerate() {
        let i = pi as usize;
        let (c, r) = (i % wu, i / wu);
        let mut link = |j: usize| {
            let cb = compact[j];
            if cb == u32::MAX {
                return;
            }
            match similar(i, j, ca, cb as usize) {
                Link::Same => dsu.union(ca as u32, cb),
                Link::Touching => soft.push((ca as u32, cb, true)),
                Link::Near => soft.push((ca as u32, cb, false)),
                Link::Apart => {}
            }
        };
        if c + 1 < wu {
            link(i + 1);
        }
        if r + 1 < hu {
            link(i + wu);
        }
    }
    merge_regions(&mut dsu, &soft, &fgd, config.max_region_chroma_step, config.fragment_px);
    // Groups of pixel indices by root, in raster order of their first pixel; small ones
    // dropped.
    let m = fgd.pixels.len();
    let mut group_of_root = vec![u32::MAX; m];
    let mut groups: Vec<Vec<u32>> = Vec::new();
    let mut size = vec![0u32; m];
    for k in 0..m {
        let r = dsu.find(k as u32) as usize;
        size[r] += 1;
    }
    for k in 0..m {
        let r = dsu.find(k as u32) as usize;
        if (size[r] as usize) < config.min_area_px {
            continue;
        }
        if group_of_root[r] == u32::MAX {
            group_of_root[r] = groups.len() as u32;
            groups.push(Vec::with_capacity(size[r] as usize));
        }
        groups[group_of_root[r] as usize].push(fgd.pixels[k]);
    }
    let mut described: Vec<(Vec<u32>, Shape)> = groups
        .into_iter()
        .filter_map(|g| {
            let pts: Vec<[f32; 3]> = g.iter().map(|&i| points[i as usize]).collect();
            describe::shape(&pts).map(|s| (g, s))
        })
        .collect();
    split_contents(&mut described, &points, wu, config);
    // Segments, labels.
    let mut labels = vec![0u32; n];
    let mut segments = Vec::with_capacity(described.len());
    for (k, (pix, shape)) in described.into_iter().enumerate() {
        let label = k as u32 + 1;
        for &i in &pix {
            labels[i as usize] = label;
        }
        segments.push(describe_segment(k, &pix, shape, &labels, &compact, &fgd, rgb, w, h));
    }
    Segmentation { width_px: w, height_px: h, table_z_m: table_z, white_balance: wb, labels, segments, points }
}

/// Merges regions (see the module docs):
/// 1. regions whose mean chromaticities (of summed white-balanced linear RGB over their
///    unclipped pixels) differ by less than `max_step` and that touch (a
///    depth-continuous boundary pixel pair, flag true) or, when one of them has fewer
///    than `fragment_px` pixels, lie near each other;
/// 2. then regions mostly clipped (a channel at 254 or more: a face lit past the
///    sensor's range, whose colour is unknown) into the touching region they share the
///    longest boundary with (a block's glaring top joins its sides).
///
/// Pairs are visited in order of their first boundary pixel and ties go to the smaller
/// root, so the result is deterministic; sums follow the merges.
fn merge_regions(dsu: &mut Dsu, soft: &[(u32, u32, bool)], fgd: &Foreground, max_step: f32, fragment_px: usize) {
    if soft.is_empty() {
        return;
    }
    let m = fgd.pixels.len();
    // Per root: summed unclipped linear RGB, unclipped count, total count.
    let mut sum = vec![[0f64; 5]; m];
    for k in 0..m {
        let r = dsu.find(k as u32) as usize;
        if !fgd.clipped[k] {
            for (acc, v) in sum[r].iter_mut().zip(fgd.lin[k]) {
                *acc += f64::from(v);
            }
            sum[r][3] += 1.0;
        }
        sum[r][4] += 1.0;
    }
    let chroma = |s: &[f64; 5]| {
        let t = (s[0] + s[1] + s[2]).max(1e-9);
        [s[0] / t, s[1] / t]
    };
    let absorb = |dsu: &mut Dsu, sum: &mut Vec<[f64; 5]>, ra: u32, rb: u32| {
        dsu.union(ra, rb);
        let r = dsu.find(ra) as usize;
        let other = if r == ra as usize { rb as usize } else { ra as usize };
        let moved = std::mem::replace(&mut sum[other], [0.0; 5]);
        for (acc, v) in sum[r].iter_mut().zip(moved) {
            *acc += v;
        }
    };
    // 1. Passes until nothing merges (a merged pair may now agree with a region it did
    // not agree with before).
    for _pass in 0..8 {
        let mut merged = false;
        let mut seen = std::collections::HashSet::new();
        for &(a, b, touching) in soft {
            let (ra, rb) = (dsu.find(a), dsu.find(b));
            if ra == rb {
                continue;
            }
            let (sa, sb) = (&sum[ra as usize], &sum[rb as usize]);
            // Colour is known for regions with unclipped pixels only.
            if sa[3] < 1.0 || sb[3] < 1.0 {
                continue;
            }
            let small = sa[4].min(sb[4]) < fragment_px as f64;
            if !(touching || small) || !seen.insert((ra.min(rb), ra.max(rb))) {
                continue;
            }
            let (ca, cb) = (chroma(sa), chroma(sb));
            if ((ca[0] - cb[0]).hypot(ca[1] - cb[1]) as f32) < max_step {
                absorb(dsu, &mut sum, ra, rb);
                merged = true;
            }
        }
        if !merged {
            break;
        }
    }
    // 2. Mostly clipped regions join their longest touching neighbour.
    for _pass in 0..4 {
        let mut boundary: std::collections::BTreeMap<(u32, u32), u32> = std::collections::BTreeMap::new();
        for &(a, b, touching) in soft {
            let (ra, rb) = (dsu.find(a), dsu.find(b));
            if touching && ra != rb {
                *boundary.entry((ra, rb)).or_insert(0) += 1;
                *boundary.entry((rb, ra)).or_insert(0) += 1;
            }
        }
        let mut best: std::collections::BTreeMap<u32, (u32, u32)> = std::collections::BTreeMap::new();
        for (&(r, other), &count) in &boundary {
            let s = &sum[r as usize];
            if s[3] * 2.0 >= s[4] {
                continue;
            }
            let e = best.entry(r).or_insert((other, count));
            if count > e.1 {
                *e = (other, count);
            }
        }
        if best.is_empty() {
            break;
        }
        for (r, (other, _)) in best {
            let (ra, rb) = (dsu.find(r), dsu.find(other));
            if ra != rb {
                absorb(dsu, &mut sum, ra, rb);
            }
        }
    }
}

/// Base-frame points of every pixel (NaN where depth is missing).
fn back_project(frame: &Frame) -> Vec<[f32; 3]> {
    let (w, h) = (frame.depth.width_px as usize, frame.depth.height_px as usize);
    let k = &frame.header.intrinsics;
    let t = frame.header.T_base_camera.to_isometry();
    let m = t.rotation.to_rotation_matrix().into_inner();
    let e = t.translation.vector;
    let mut out = vec![[f32::NAN; 3]; w * h];
    // The base-frame ray of pixel (c, r) with camera z 1 is row(r) + c * dcol.
    let dcol = [m[(0, 0)] / k.fx_px, m[(1, 0)] / k.fx_px, m[(2, 0)] / k.fx_px];
    for r in 0..h {
        let v = (r as f64 - k.cy_px) / k.fy_px;
        let u0 = -k.cx_px / k.fx_px;
        let row: [f64; 3] = std::array::from_fn(|a| m[(a, 0)] * u0 + m[(a, 1)] * v + m[(a, 2)]);
        let depth = &frame.depth.data[r * w..(r + 1) * w];
        for (c, (&d, o)) in depth.iter().zip(&mut out[r * w..(r + 1) * w]).enumerate() {
            let d = f64::from(d);
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let cf = c as f64;
            *o = [
                (e.x + d * (row[0] + cf * dcol[0])) as f32,
                (e.y + d * (row[1] + cf * dcol[1])) as f32,
                (e.z + d * (row[2] + cf * dcol[2])) as f32,
            ];
        }
    }
    out
}

/// The table height: the mode of z over workspace points within 5 cm of z = 0 (1 mm
/// bins, every 3rd pixel), refined by the mean of those within 1.5 mm of the mode; 0
/// without any.
fn table_height(points: &[[f32; 3]], ws: &impl Fn(&[f32; 3]) -> bool) -> f64 {
    let mut hist = [0u32; 101];
    let near: Vec<f32> = points.iter().step_by(3).filter(|p| p[2].abs() < 0.05 && ws(p)).map(|p| p[2]).collect();
    for &z in &near {
        let b = ((z + 0.0505) * 1000.0) as usize;
        if let Some(slot) = hist.get_mut(b) {
            *slot += 1;
        }
    }
    let Some((best, _)) = hist.iter().enumerate().filter(|(_, &c)| c > 0).max_by_key(|(i, &c)| (c, usize::MAX - i))
    else {
        return 0.0;
    };
    let mode = best as f64 / 1000.0 - 0.05;
    let (mut s, mut k) = (0.0, 0usize);
    for &z in &near {
        if (f64::from(z) - mode).abs() < 0.0015 {
            s += f64::from(z);
            k += 1;
        }
    }
    if k == 0 {
        mode
    } else {
        s / k as f64
    }
}

/// The white balance from the configured pixels (every 4th pixel each way is used).
fn white_balance(
    frame: &Frame,
    points: &[[f32; 3]],
    compact: &[u32],
    config: &SegmentConfig,
    ws: &impl Fn(&[f32; 3]) -> bool,
) -> WhiteBalance {
    let w = frame.rgb.width_px as usize;
    let h = frame.rgb.height_px as usize;
    let sparse = |i: usize| (i % w) % 4 == 0 && (i / w) % 4 == 0;
    let data = &frame.rgb.data;
    let unsaturated = |i: usize| data[3 * i..3 * i + 3].iter().all(|&v| v < 250);
    let p = config.white_balance_p;
    let workspace = |i: usize| sparse(i) && points[i][2].is_finite() && ws(&points[i]) && unsaturated(i);
    match config.white_balance_pixels {
        WhiteBalancePixels::None => WhiteBalance::default(),
        WhiteBalancePixels::All => WhiteBalance::shades_of_gray(&frame.rgb, p, |i| sparse(i) && unsaturated(i)),
        WhiteBalancePixels::Workspace => WhiteBalance::shades_of_gray(&frame.rgb, p, workspace),
        WhiteBalancePixels::Robot => {
            let robot = |i: usize| {
                let q = &points[i];
                let (x, y) = (f64::from(q[0]), f64::from(q[1]));
                q[2] > 0.02
                    && x >= config.robot_x_m[0]
                    && x <= config.robot_x_m[1]
                    && y >= config.robot_y_m[0]
                    && y <= config.robot_y_m[1]
                    && compact[i] == u32::MAX
                    && unsaturated(i)
                    && data[3 * i..3 * i + 3].iter().all(|&v| v > 20)
            };
            // Count on the grid the estimate uses (every 2nd pixel each way).
            let seen = (0..h).step_by(2).flat_map(|r| (0..w).step_by(2).map(move |c| r * w + c)).filter(|&i| robot(i));
            if seen.count() >= 200 {
                WhiteBalance::shades_of_gray(&frame.rgb, p, robot)
            } else {
                WhiteBalance::shades_of_gray(&frame.rgb, p, workspace)
            }
        }
    }
}

/// Splits the contents off containers (see the module docs): in a concave group, the
/// largest 4-connected set of inner-region pixels standing above the floor becomes a
/// group of its own; both shapes are described again.
fn split_contents(groups: &mut Vec<(Vec<u32>, Shape)>, points: &[[f32; 3]], w: usize, config: &SegmentConfig) {
    let mut added = Vec::new();
    for (pix, shape) in groups.iter_mut() {
        if !shape.is_concave() {
            continue;
        }
        let floor = shape.floor_m as f32;
        let lift = (0.25 * shape.height_m as f32).max(0.012);
        // The floor of a bowl spans about 0.6 of its rim's diameter; a bin's floor nearly
        // all of its footprint: take the middle 60% (an ellipse for round footprints).
        let round = shape.roundness() > 0.5;
        let fp = shape.footprint;
        let inner = |p: &[f32; 3]| {
            let l = fp.to_local(xy(p));
            let (u, v) = (l[0] / (0.3 * fp.length_m), l[1] / (0.3 * fp.width_m));
            if round {
                u * u + v * v < 0.9
            } else {
                u.abs() < 1.0 && v.abs() < 1.0
            }
        };
        let contents: std::collections::BTreeSet<u32> = pix
            .iter()
            .copied()
            .filter(|&i| {
                let p = &points[i as usize];
                inner(p) && p[2] > floor + lift
            })
            .collect();
        if contents.len() < config.min_area_px || contents.len() * 10 > pix.len() * 6 {
            continue;
        }
        // The largest 4-connected part of the contents (the rest is noise).
        let mut best: Vec<u32> = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        for &start in &contents {
            if !seen.insert(start) {
                continue;
            }
            let mut part = vec![start];
            let mut k = 0;
            while k < part.len() {
                let i = part[k] as usize;
                k += 1;
                let (c, r) = (i % w, i / w);
                let nb = [(c > 0).then(|| i - 1), (c + 1 < w).then_some(i + 1), (r > 0).then(|| i - w), Some(i + w)];
                for j in nb.into_iter().flatten() {
                    let j = j as u32;
                    if contents.contains(&j) && seen.insert(j) {
                        part.push(j);
                    }
                }
            }
            if part.len() > best.len() {
                best = part;
            }
        }
        if best.len() < config.min_area_px {
            continue;
        }
        best.sort_unstable();
        let moved: std::collections::BTreeSet<u32> = best.iter().copied().collect();
        pix.retain(|i| !moved.contains(i));
        let rest: Vec<[f32; 3]> = pix.iter().map(|&i| points[i as usize]).collect();
        let part: Vec<[f32; 3]> = best.iter().map(|&i| points[i as usize]).collect();
        if let (Some(a), Some(b)) = (describe::shape(&rest), describe::shape(&part)) {
            *shape = a;
            added.push((best, b));
        }
    }
    groups.extend(added);
}

/// The segment of a group of pixels (already labelled `k + 1` in `labels`).
#[allow(clippy::too_many_arguments)]
fn describe_segment(
    k: usize,
    pix: &[u32],
    shape: Shape,
    labels: &[u32],
    compact: &[u32],
    fgd: &Foreground,
    rgb: &[u8],
    w: u32,
    h: u32,
) -> Segment {
    let colours: Vec<[f32; 3]> = pix.iter().map(|&i| fgd.lin[compact[i as usize] as usize]).collect();
    let raw: Vec<[u8; 3]> = pix
        .iter()
        .map(|&i| {
            let j = 3 * i as usize;
            [rgb[j], rgb[j + 1], rgb[j + 2]]
        })
        .collect();
    let colour = describe::median_colour(&colours, &raw);
    let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
    let (mut sx, mut sy) = (0.0, 0.0);
    for &i in pix {
        let (c, r) = (i % w, i / w);
        x0 = x0.min(c);
        y0 = y0.min(r);
        x1 = x1.max(c + 1);
        y1 = y1.max(r + 1);
        sx += f64::from(c);
        sy += f64::from(r);
    }
    let centroid = [sx / pix.len() as f64, sy / pix.len() as f64];
    let label = k as u32 + 1;
    let at = |c: u32, r: u32| labels[r as usize * w as usize + c as usize] == label;
    let (pc, pr) = super::geom::inscribed_centre(x0, y0, x1, y1, centroid, at).unwrap_or((x0, y0));
    Segment {
        index: k,
        area_px: pix.len(),
        bbox_px: [x0, y0, x1, y1],
        point: PixelPoint::new(f64::from(pc), f64::from(pr)),
        colour,
        shape,
        touches_border: x0 == 0 || y0 == 0 || x1 == w || y1 == h,
    }
}
