//! The "lk" tracker: pyramidal Lucas-Kanade (Bouguet's formulation) on the gray image.
//!
//! Written by hand rather than taken from a crate: we need per-point visibility with an
//! honest loss (forward-backward consistency, photometric error after alignment, leaving
//! the image), it is small, deterministic and single-threaded, and imageproc has no
//! pyramidal LK (OpenCV would be a heavy C++ dependency for one function).
//!
//! Per frame the tracker converts RGB to gray with integer weights and builds a Gaussian
//! pyramid once; it keeps the previous frame's pyramid and tracks each visible point from
//! the previous frame into the new one, coarse to fine, then back again.
//!
//! Lost-point rules: a point is lost when, on an update,
//! - its window has too little texture to be tracked (the smaller eigenvalue of the
//!   window's gradient matrix, per pixel, is below [`LkConfig::min_eigen`]) in the
//!   previous frame (forward) or in the new frame (backward), or the solve diverges;
//! - it leaves the image;
//! - the mean absolute gray difference of its window after alignment exceeds
//!   [`LkConfig::max_photometric_error`], or the window's normalised cross-correlation
//!   after alignment is below [`LkConfig::min_ncc`];
//! - tracking it back from the new frame misses its previous position by more than
//!   [`LkConfig::max_fb_error_px`].
//!
//! A lost point reports `visible = false` at its last good position and stays lost (it
//! is no longer tracked) until the next reinit.

use gam_core::wire::Frame;
use gam_core::{PixelPoint, Rgb8Image};
use serde::{Deserialize, Serialize};

use super::{check_points_inside, check_rgb, LabelledPoint, TrackedPoint, Tracker, TrackerError};

/// Settings of the [`LkTracker`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LkConfig {
    /// Side of the square window, pixels; an even side is rounded up to the next odd one
    /// and sides below 3 count as 3.
    pub window_px: u32,
    /// Pyramid levels including the full-resolution image (at least 1); levels smaller
    /// than the window are not built.
    pub levels: u32,
    /// Gauss-Newton iterations per level at most.
    pub max_iterations: u32,
    /// An iteration whose step is shorter than this (level pixels) ends the level.
    pub epsilon_px: f32,
    /// Smallest accepted eigenvalue of the window's gradient matrix divided by the
    /// window's pixel count, (gray levels / pixel)^2; flatter windows are lost.
    pub min_eigen: f32,
    /// Smallest accepted normalised cross-correlation (-1..1) of the window between the
    /// previous and the new frame after alignment; it catches a window that slid onto
    /// something else (such as an occluder's corner) whose gray levels happen to be close.
    pub min_ncc: f32,
    /// Largest accepted forward-backward round-trip error, pixels.
    pub max_fb_error_px: f32,
    /// Largest accepted mean absolute gray difference (0..255) of the window between
    /// the previous and the new frame after alignment.
    pub max_photometric_error: f32,
}

impl Default for LkConfig {
    fn default() -> Self {
        Self {
            window_px: 21,
            levels: 4,
            max_iterations: 20,
            epsilon_px: 0.01,
            min_eigen: 1.0,
            min_ncc: 0.85,
            max_fb_error_px: 1.0,
            max_photometric_error: 20.0,
        }
    }
}

impl LkConfig {
    /// Half the window side: the window spans `-half..=half` around the point.
    fn half(&self) -> usize {
        (self.window_px as usize / 2).max(1)
    }
}

/// Pyramidal Lucas-Kanade point tracker ("lk"); see the module rules for when a point
/// is lost.
#[derive(Debug)]
pub struct LkTracker {
    config: LkConfig,
    /// The pyramid of the latest frame (the tracks are on it).
    prev: Pyramid,
    /// Buffers for the next frame's pyramid, swapped with `prev` after an update.
    next: Pyramid,
    initialised: bool,
    tracks: Vec<TrackedPoint>,
    scratch: Scratch,
}

impl LkTracker {
    /// The tracker's name.
    pub const NAME: &'static str = "lk";

    /// A tracker with `config`, without tracks.
    pub fn new(config: LkConfig) -> Self {
        Self {
            config,
            prev: Pyramid::default(),
            next: Pyramid::default(),
            initialised: false,
            tracks: Vec::new(),
            scratch: Scratch::default(),
        }
    }

    /// The tracker's settings.
    pub fn config(&self) -> &LkConfig {
        &self.config
    }
}

impl Default for LkTracker {
    fn default() -> Self {
        Self::new(LkConfig::default())
    }
}

impl Tracker for LkTracker {
    fn name(&self) -> &str {
        Self::NAME
    }

    fn reinit(&mut self, frame: &Frame, points: &[LabelledPoint]) -> Result<(), TrackerError> {
        check_rgb(frame)?;
        check_points_inside(points, frame.rgb.width_px, frame.rgb.height_px)?;
        self.prev.build(&frame.rgb, &self.config);
        self.tracks = points
            .iter()
            .map(|p| TrackedPoint { label: p.label.clone(), point: p.point, visible: true, error: 0.0 })
            .collect();
        self.initialised = true;
        Ok(())
    }

    fn update(&mut self, frame: &Frame) -> Result<Vec<TrackedPoint>, TrackerError> {
        if !self.initialised {
            return Err(TrackerError::NotInitialised { tracker: Self::NAME.to_string() });
        }
        check_rgb(frame)?;
        let (width, height) = (frame.rgb.width_px, frame.rgb.height_px);
        let (pw, ph) = self.prev.size();
        if (pw, ph) != (width as usize, height as usize) {
            return Err(TrackerError::FrameSizeChanged {
                expected_width_px: pw as u32,
                expected_height_px: ph as u32,
                width_px: width,
                height_px: height,
            });
        }
        self.next.build(&frame.rgb, &self.config);
        for track in self.tracks.iter_mut().filter(|t| t.visible) {
            let p = [track.point.x_px as f32, track.point.y_px as f32];
            match follow(&self.config, &self.prev, &self.next, p, &mut self.scratch) {
                Ok((q, error)) => {
                    track.point = PixelPoint::new(f64::from(q[0]), f64::from(q[1]));
                    track.error = error;
                }
                Err(lost) => {
                    tracing::debug!(label = %track.label, stage = lost.stage, reason = ?lost.reason, "lk: point lost");
                    track.visible = false;
                    if let Some(error) = lost.error {
                        track.error = error;
                    }
                }
            }
        }
        std::mem::swap(&mut self.prev, &mut self.next);
        Ok(self.tracks.clone())
    }

    fn points(&self) -> Vec<TrackedPoint> {
        self.tracks.clone()
    }
}

/// Why a point was lost.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Loss {
    /// The window is too flat to solve for a motion.
    LowTexture,
    /// The point left the image.
    LeftImage,
    /// The solve gave a non-finite step.
    Diverged,
    /// The window differs too much after alignment.
    Photometric,
    /// The window's normalised cross-correlation after alignment is too low.
    Correlation { ncc: f32 },
    /// The backward track misses the start.
    ForwardBackward { error_px: f32 },
}

/// A lost point: where and why, and its photometric error if it was measured.
#[derive(Debug)]
struct Lost {
    stage: &'static str,
    reason: Loss,
    error: Option<f32>,
}

/// Tracks `p` from `from` into `to` and back; the new position and its photometric
/// error, or why the point is lost.
fn follow(cfg: &LkConfig, from: &Pyramid, to: &Pyramid, p: [f32; 2], s: &mut Scratch) -> Result<([f32; 2], f32), Lost> {
    let q = track(cfg, from, to, p, p, s).map_err(|reason| Lost { stage: "forward", reason, error: None })?;
    let (w, h) = to.size();
    if !PixelPoint::new(f64::from(q[0]), f64::from(q[1])).is_inside(w as u32, h as u32) {
        return Err(Lost { stage: "forward", reason: Loss::LeftImage, error: None });
    }
    // `s.i` still holds the previous frame's full-resolution window around `p`.
    let half = cfg.half();
    sample_patch(&to.levels[0], q[0], q[1], half, &mut s.j);
    let error = s.i.iter().zip(&s.j).map(|(a, b)| (a - b).abs()).sum::<f32>() / s.i.len().max(1) as f32;
    if error > cfg.max_photometric_error || !error.is_finite() {
        return Err(Lost { stage: "forward", reason: Loss::Photometric, error: error.is_finite().then_some(error) });
    }
    let ncc = ncc(&s.i, &s.j);
    if ncc.is_nan() || ncc < cfg.min_ncc {
        return Err(Lost { stage: "forward", reason: Loss::Correlation { ncc }, error: Some(error) });
    }
    let back =
        track(cfg, to, from, q, q, s).map_err(|reason| Lost { stage: "backward", reason, error: Some(error) })?;
    let error_px = ((back[0] - p[0]).powi(2) + (back[1] - p[1]).powi(2)).sqrt();
    if error_px.is_nan() || error_px > cfg.max_fb_error_px {
        return Err(Lost { stage: "backward", reason: Loss::ForwardBackward { error_px }, error: Some(error) });
    }
    Ok((q, error))
}

/// Normalised cross-correlation of two windows of the same size, -1..1; 0 when either
/// is flat.
fn ncc(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len()).max(1) as f32;
    let (ma, mb) = (a.iter().sum::<f32>() / n, b.iter().sum::<f32>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0f32, 0.0f32, 0.0f32);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (x - ma, y - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    let den = (saa * sbb).sqrt();
    if den > 0.0 {
        sab / den
    } else {
        0.0
    }
}

/// Bouguet's pyramidal LK: the position in `to` of the point at `p` in `from`, starting
/// from the full-resolution guess `guess`. On success `s.i` holds `from`'s window
/// around `p` at full resolution.
fn track(
    cfg: &LkConfig,
    from: &Pyramid,
    to: &Pyramid,
    p: [f32; 2],
    guess: [f32; 2],
    s: &mut Scratch,
) -> Result<[f32; 2], Loss> {
    let levels = from.levels.len().min(to.levels.len());
    if levels == 0 {
        return Err(Loss::LeftImage);
    }
    let top = levels - 1;
    let top_scale = 1.0 / (1u32 << top) as f32;
    let mut next = [guess[0] * top_scale, guess[1] * top_scale];
    for level in (0..levels).rev() {
        let scale = 1.0 / (1u32 << level) as f32;
        let pl = [p[0] * scale, p[1] * scale];
        next = track_level(cfg, &from.levels[level], &to.levels[level], pl, next, level == 0, s)?;
        if level > 0 {
            next = [next[0] * 2.0, next[1] * 2.0];
        }
    }
    Ok(next)
}

/// One pyramid level: refines `next` (level pixels) for the point `p` (level pixels).
/// A level whose window is too flat is skipped, except the last (full-resolution) one.
fn track_level(
    cfg: &LkConfig,
    from: &Plane,
    to: &Plane,
    p: [f32; 2],
    mut next: [f32; 2],
    last: bool,
    s: &mut Scratch,
) -> Result<[f32; 2], Loss> {
    let half = cfg.half();
    let [gxx, gxy, gyy] = gradient_patch(from, p, half, s);
    let n = s.i.len() as f32;
    let det = gxx * gyy - gxy * gxy;
    let min_eig = (gxx + gyy - ((gxx - gyy).powi(2) + 4.0 * gxy * gxy).sqrt()) / (2.0 * n);
    if min_eig.is_nan() || min_eig < cfg.min_eigen || det.is_nan() || det <= 0.0 || !det.is_finite() {
        return if last { Err(Loss::LowTexture) } else { Ok(next) };
    }
    let margin = half as f32;
    let eps2 = cfg.epsilon_px * cfg.epsilon_px;
    let mut prev_delta = [0.0f32; 2];
    for k in 0..cfg.max_iterations {
        if !next[0].is_finite() || !next[1].is_finite() {
            return Err(Loss::Diverged);
        }
        if next[0] < -margin
            || next[1] < -margin
            || next[0] > to.w as f32 - 1.0 + margin
            || next[1] > to.h as f32 - 1.0 + margin
        {
            return Err(Loss::LeftImage);
        }
        sample_patch(to, next[0], next[1], half, &mut s.j);
        let (mut bx, mut by) = (0.0f32, 0.0f32);
        for ((i, j), (ix, iy)) in s.i.iter().zip(&s.j).zip(s.ix.iter().zip(&s.iy)) {
            let d = i - j;
            bx += d * ix;
            by += d * iy;
        }
        let delta = [(gyy * bx - gxy * by) / det, (gxx * by - gxy * bx) / det];
        if !delta[0].is_finite() || !delta[1].is_finite() {
            return Err(Loss::Diverged);
        }
        next = [next[0] + delta[0], next[1] + delta[1]];
        if delta[0] * delta[0] + delta[1] * delta[1] <= eps2 {
            break;
        }
        // Oscillating between two positions: settle in the middle.
        if k > 0 && (delta[0] + prev_delta[0]).abs() < 0.01 && (delta[1] + prev_delta[1]).abs() < 0.01 {
            next = [next[0] - 0.5 * delta[0], next[1] - 0.5 * delta[1]];
            break;
        }
        prev_delta = delta;
    }
    if !next[0].is_finite() || !next[1].is_finite() {
        return Err(Loss::Diverged);
    }
    Ok(next)
}

/// Samples the window around `p` of `img` into `s.i` and its Scharr gradients into
/// `s.ix`, `s.iy`; returns the gradient matrix `[sum ix², sum ix iy, sum iy²]`.
fn gradient_patch(img: &Plane, p: [f32; 2], half: usize, s: &mut Scratch) -> [f32; 3] {
    let side = 2 * half + 1;
    let ext_side = side + 2;
    sample_patch(img, p[0], p[1], half + 1, &mut s.ext);
    s.i.clear();
    s.ix.clear();
    s.iy.clear();
    let (mut gxx, mut gxy, mut gyy) = (0.0f32, 0.0f32, 0.0f32);
    let e = &s.ext;
    for r in 1..=side {
        let up = &e[(r - 1) * ext_side..r * ext_side];
        let mid = &e[r * ext_side..(r + 1) * ext_side];
        let down = &e[(r + 1) * ext_side..(r + 2) * ext_side];
        for c in 1..=side {
            let ix =
                (3.0 * (up[c + 1] - up[c - 1]) + 10.0 * (mid[c + 1] - mid[c - 1]) + 3.0 * (down[c + 1] - down[c - 1]))
                    / 32.0;
            let iy =
                (3.0 * (down[c - 1] - up[c - 1]) + 10.0 * (down[c] - up[c]) + 3.0 * (down[c + 1] - up[c + 1])) / 32.0;
            s.i.push(mid[c]);
            s.ix.push(ix);
            s.iy.push(iy);
            gxx += ix * ix;
            gxy += ix * iy;
            gyy += iy * iy;
        }
    }
    [gxx, gxy, gyy]
}

/// Samples the `(2 half + 1)²` window of `img` centred on (`cx`, `cy`) by bilinear
/// interpolation, row by row, replicating the border outside the image.
fn sample_patch(img: &Plane, cx: f32, cy: f32, half: usize, out: &mut Vec<f32>) {
    out.clear();
    if img.w == 0 || img.h == 0 {
        return;
    }
    let (fx, fy) = (cx.floor(), cy.floor());
    let (ax, ay) = (cx - fx, cy - fy);
    let (w00, w01, w10, w11) = ((1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay);
    // Saturating casts: far-away points only take the slow, clamped path.
    let (x0, y0) = (fx as i64 - half as i64, fy as i64 - half as i64);
    let side = 2 * half + 1;
    let (w, h) = (img.w as i64, img.h as i64);
    let d = &img.data;
    if x0 >= 0 && y0 >= 0 && x0 + (side as i64) < w && y0 + (side as i64) < h {
        let (x0, y0) = (x0 as usize, y0 as usize);
        for r in 0..side {
            let top = &d[(y0 + r) * img.w + x0..(y0 + r) * img.w + x0 + side + 1];
            let bottom = &d[(y0 + r + 1) * img.w + x0..(y0 + r + 1) * img.w + x0 + side + 1];
            for c in 0..side {
                out.push(w00 * top[c] + w01 * top[c + 1] + w10 * bottom[c] + w11 * bottom[c + 1]);
            }
        }
    } else {
        let at = |x: i64, y: i64| d[y.clamp(0, h - 1) as usize * img.w + x.clamp(0, w - 1) as usize];
        for r in 0..side as i64 {
            for c in 0..side as i64 {
                let (x, y) = (x0.saturating_add(c), y0.saturating_add(r));
                out.push(
                    w00 * at(x, y)
                        + w01 * at(x.saturating_add(1), y)
                        + w10 * at(x, y.saturating_add(1))
                        + w11 * at(x.saturating_add(1), y.saturating_add(1)),
                );
            }
        }
    }
}

/// Reused buffers of one point's windows.
#[derive(Debug, Default)]
struct Scratch {
    /// The window with a one-pixel border, for the gradients.
    ext: Vec<f32>,
    /// The previous frame's window.
    i: Vec<f32>,
    /// Its x gradient.
    ix: Vec<f32>,
    /// Its y gradient.
    iy: Vec<f32>,
    /// The new frame's window.
    j: Vec<f32>,
}

/// A gray image, row-major, gray levels 0..255 as `f32`.
#[derive(Debug, Clone, Default)]
struct Plane {
    w: usize,
    h: usize,
    data: Vec<f32>,
}

/// A Gaussian pyramid: level 0 is the full-resolution gray image; pixel `i` of level
/// `l` lies at `2^l i` in full-resolution pixels (pixel centres at integers).
#[derive(Debug, Default)]
struct Pyramid {
    levels: Vec<Plane>,
    /// Buffer of the horizontal pass.
    tmp: Vec<f32>,
}

impl Pyramid {
    /// The full-resolution size.
    fn size(&self) -> (usize, usize) {
        self.levels.first().map_or((0, 0), |l| (l.w, l.h))
    }

    /// Rebuilds the pyramid from `rgb`, reusing the buffers. `rgb` must hold as many
    /// values as its size says.
    fn build(&mut self, rgb: &Rgb8Image, cfg: &LkConfig) {
        let side = 2 * cfg.half() + 1;
        let wanted = cfg.levels.max(1) as usize;
        if self.levels.is_empty() {
            self.levels.push(Plane::default());
        }
        to_gray(rgb, &mut self.levels[0]);
        let mut count = 1;
        while count < wanted {
            let (w, h) = (self.levels[count - 1].w, self.levels[count - 1].h);
            if w.div_ceil(2) < side || h.div_ceil(2) < side {
                break;
            }
            if self.levels.len() <= count {
                self.levels.push(Plane::default());
            }
            let (done, rest) = self.levels.split_at_mut(count);
            downsample(&done[count - 1], &mut rest[0], &mut self.tmp);
            count += 1;
        }
        self.levels.truncate(count);
    }
}

/// RGB to gray with integer weights (ITU-R BT.601: 77, 150, 29 of 256).
fn to_gray(rgb: &Rgb8Image, out: &mut Plane) {
    out.w = rgb.width_px as usize;
    out.h = rgb.height_px as usize;
    out.data.clear();
    out.data.resize(rgb.data.len() / 3, 0.0);
    for (o, px) in out.data.iter_mut().zip(rgb.data.chunks_exact(3)) {
        let g = (77 * u32::from(px[0]) + 150 * u32::from(px[1]) + 29 * u32::from(px[2]) + 128) >> 8;
        *o = g as f32;
    }
}

/// Halves `src` into `dst`: a separable [1 4 6 4 1]/16 Gaussian, kept at even pixels,
/// border replicated. `dst` is `ceil(w/2)` x `ceil(h/2)`.
fn downsample(src: &Plane, dst: &mut Plane, tmp: &mut Vec<f32>) {
    let (sw, sh) = (src.w, src.h);
    let (dw, dh) = (sw.div_ceil(2), sh.div_ceil(2));
    tmp.clear();
    tmp.resize(dw * sh, 0.0);
    if dw > 0 {
        for (row, out) in src.data.chunks_exact(sw).zip(tmp.chunks_exact_mut(dw)) {
            let at = |x: isize| row[x.clamp(0, sw as isize - 1) as usize];
            for (i, o) in out.iter_mut().enumerate() {
                let c = 2 * i;
                *o = if c >= 2 && c + 2 < sw {
                    let v = &row[c - 2..c + 3];
                    v[0] + v[4] + 4.0 * (v[1] + v[3]) + 6.0 * v[2]
                } else {
                    let c = c as isize;
                    at(c - 2) + at(c + 2) + 4.0 * (at(c - 1) + at(c + 1)) + 6.0 * at(c)
                };
            }
        }
    }
    dst.w = dw;
    dst.h = dh;
    dst.data.clear();
    dst.data.resize(dw * dh, 0.0);
    if dw == 0 {
        return;
    }
    let row = |y: isize| {
        let y = y.clamp(0, sh as isize - 1) as usize;
        &tmp[y * dw..(y + 1) * dw]
    };
    for (j, out) in dst.data.chunks_exact_mut(dw).enumerate() {
        let r = 2 * j as isize;
        let (a, b, c, d, e) = (row(r - 2), row(r - 1), row(r), row(r + 1), row(r + 2));
        for (i, o) in out.iter_mut().enumerate() {
            *o = (a[i] + e[i] + 4.0 * (b[i] + d[i]) + 6.0 * c[i]) * (1.0 / 256.0);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests;
