//! What the renderer draws: solids and their shapes.

use gam_core::nalgebra::Isometry3;

/// The shape of a solid, in its own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SolidGeometry {
    /// A box centred on its frame; full side lengths.
    Box { size_m: [f64; 3] },
    /// A cylinder along local z, centred on its frame (URDF convention).
    Cylinder { radius_m: f64, length_m: f64 },
    /// A sphere centred on its frame.
    Sphere { radius_m: f64 },
    /// A bowl open at the top: frame origin at the centre of its bottom face. The outer
    /// wall flares from 0.7 x `outer_radius_m` at the bottom to `outer_radius_m` at the
    /// rim; walls and floor are `wall_m` thick.
    Bowl { outer_radius_m: f64, height_m: f64, wall_m: f64 },
    /// An upside-down cup: closed at the top (local z = `height_m`), open at the bottom
    /// (local z = 0); frame origin at the centre of its bottom rim. It hides what it covers.
    Cup { radius_m: f64, height_m: f64, wall_m: f64 },
    /// An open-top box with walls and floor `wall_m` thick; frame origin at the centre of
    /// its bottom face.
    Bin { size_m: [f64; 3], wall_m: f64 },
}

/// One solid of the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Solid {
    /// Written into the instance image where this solid is nearest.
    pub instance_id: u16,
    /// Albedo.
    pub color_rgb: [u8; 3],
    /// Shape and size, in the solid's own frame.
    pub geometry: SolidGeometry,
    /// The solid's frame in the robot base frame.
    pub T_base_solid: Isometry3<f64>,
}
