//! The one parameter set of the pixel perception that the vision grounder and the
//! segment tracker share: what counts as the table, how colours compare, how far a
//! region may grow, and the sphere around a closed hand.

use crate::segment::GrowParams;

/// Settings the vision grounder and the segment tracker share (each keeps only its own
/// settings beside it). The defaults are the values both were tuned with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerceptionParams {
    /// Pixels within this height of the table plane are the table, metres.
    pub table_tol_m: f32,
    /// Largest shading-robust colour distance ([`crate::ShadedColor::distance`]) to
    /// the model colour.
    pub color_threshold: f32,
    /// The colour threshold is this many times larger when the pixel or the model is
    /// saturated (a face lit past the sensor's range loses its chroma).
    pub clipped_factor: f32,
    /// Lightness weight of the colour distance.
    pub l_weight: f32,
    /// Largest camera-depth jump between neighbouring pixels of a region, metres.
    pub max_step_m: f32,
    /// Largest (x, y) distance of a region's pixel from its first seed, metres (the
    /// largest objects are about 15 cm from their centre).
    pub max_radius_m: f32,
    /// Largest region, pixels.
    pub max_pixels: usize,
    /// With the gripper closed, what the hand holds lies within this distance of the
    /// TCP, and every other region leaves out the sphere of this radius around it, metres.
    pub held_radius_m: f32,
    /// A seed this close to a closed gripper's TCP is on what the hand holds, metres.
    pub held_seed_m: f32,
}

impl Default for PerceptionParams {
    fn default() -> Self {
        Self {
            table_tol_m: 0.003,
            color_threshold: 18.0,
            clipped_factor: 2.0,
            l_weight: 0.2,
            max_step_m: 0.015,
            max_radius_m: 0.2,
            max_pixels: 40_000,
            held_radius_m: 0.065,
            held_seed_m: 0.055,
        }
    }
}

impl PerceptionParams {
    /// The limits of one region growing from a seed, before any per-call origin or
    /// sphere.
    pub fn grow_params(&self) -> GrowParams {
        GrowParams {
            color_threshold: self.color_threshold,
            clipped_factor: self.clipped_factor,
            l_weight: self.l_weight,
            max_step_m: self.max_step_m,
            max_radius_m: self.max_radius_m,
            max_pixels: self.max_pixels,
            origin_xy_m: None,
            exclude_sphere: None,
            include_sphere: None,
        }
    }
}
