//! The layout of GAM's object-centric observation, shared by the observation builder
//! (which fills it) and the action heads (which read it): the width of the point-cloud
//! feature slot, the state-history token, the fields of a detection descriptor `z_i`,
//! the channels of the sim grounders' pixel features, and the sizes a head's weights fix.

use crate::robot::ARM_DOF;

/// Width of the point-cloud feature slot `φ(P_i)` in the descriptor.
pub const POINT_FEATURE_DIM: usize = 512;

/// Length of the state-history token: current and previous joints and gripper width.
pub const STATE_HISTORY_LEN: usize = 2 * (ARM_DOF + 1);

/// Channels of the pixel features the embedded grounders give: mean R, G, B and depth.
pub const PIXEL_FEATURE_CHANNELS: usize = 4;

/// Offsets of the fields of the descriptor `z_i` for `F` Fourier frequencies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DescriptorLayout {
    /// Normalized 2D box, 4 values.
    pub box_2d: usize,
    /// Centre `c_i`, 3 values.
    pub center: usize,
    /// Fourier features, `6F` values.
    pub fourier: usize,
    /// Point-cloud feature slot, [`POINT_FEATURE_DIM`] values.
    pub point_feature: usize,
    /// Extents `e_i`, 3 values.
    pub extents: usize,
    /// 6D rotation `r_i`, 6 values.
    pub rotation_6d: usize,
    /// Total length.
    pub len: usize,
}

impl DescriptorLayout {
    /// The layout for `fourier_freqs` frequencies.
    pub const fn new(fourier_freqs: usize) -> Self {
        let fourier = 7;
        let point_feature = fourier + 6 * fourier_freqs;
        let extents = point_feature + POINT_FEATURE_DIM;
        let rotation_6d = extents + 3;
        Self { box_2d: 0, center: 4, fourier, point_feature, extents, rotation_6d, len: rotation_6d + 6 }
    }
}

/// Length of the descriptor `z_i`: `4 + 3 + 3*2*F + 512 + 3 + 6` (576 for `F` = 8).
pub const fn descriptor_len(fourier_freqs: usize) -> usize {
    DescriptorLayout::new(fourier_freqs).len
}

/// The sizes of an observation that a head's weights fix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObservationShape {
    /// Grid side `G` (`G^2` image tokens).
    pub grid: usize,
    /// Object slots `N`.
    pub max_objects: usize,
    /// Points sampled per object `P`.
    pub points_per_object: usize,
    /// Fourier frequencies of the descriptor.
    pub fourier_freqs: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_papers_descriptor_is_576_long() {
        assert_eq!(descriptor_len(8), 576);
        let l = DescriptorLayout::new(8);
        assert_eq!((l.point_feature, l.extents, l.rotation_6d), (55, 567, 570));
        assert_eq!(STATE_HISTORY_LEN, 16);
    }
}
