//! Object shapes and materials: a rapier shape per object kind, with the default mass,
//! friction and restitution of each kind, and the checks that keep a scene simulable.

use super::{BodySpec, PhysicsError, WALL_SEGMENTS};
use crate::render::BOWL_BOTTOM_FRACTION;
use gam_core::wire::ObjectKind;
pub use gam_core::wire::{FRICTION_RANGE, MASS_RANGE_KG};
use rapier3d::prelude::*;

/// The mass of a kind of object when the scene does not give one, kilograms (the objects
/// of a tabletop set: wooden blocks, a ceramic bowl, a plastic cup).
pub fn default_mass_kg(kind: ObjectKind, size_m: [f64; 3]) -> f64 {
    // Solids by volume and a density; hollow kinds by a fixed mass scaled by size.
    let volume = size_m[0] * size_m[1] * size_m[2];
    let m = match kind {
        // Beech wood, 700 kg/m^3: a 4 cm cube weighs 45 g.
        ObjectKind::Block => 700.0 * volume,
        ObjectKind::Cylinder => 700.0 * volume * std::f64::consts::FRAC_PI_4,
        // A rubber ball, 400 kg/m^3.
        ObjectKind::Ball => 400.0 * volume * std::f64::consts::FRAC_PI_6,
        ObjectKind::Plate => 1200.0 * volume * std::f64::consts::FRAC_PI_4,
        ObjectKind::Bowl => 0.25 * (size_m[0] / 0.15).powi(2),
        ObjectKind::Cup => 0.06 * (size_m[0] / 0.08).powi(2),
        ObjectKind::Bin => 0.5 * (size_m[0] * size_m[1] / 0.06),
    };
    m.clamp(MASS_RANGE_KG[0], MASS_RANGE_KG[1])
}

/// The friction coefficient of a kind when the scene does not give one.
pub fn default_friction(kind: ObjectKind) -> f64 {
    match kind {
        ObjectKind::Block | ObjectKind::Cylinder => 0.6,
        ObjectKind::Ball => 0.8,
        ObjectKind::Bowl | ObjectKind::Plate => 0.4,
        ObjectKind::Cup | ObjectKind::Bin => 0.5,
    }
}

/// The restitution of a kind.
pub fn default_restitution(kind: ObjectKind) -> f64 {
    match kind {
        ObjectKind::Ball => 0.5,
        _ => 0.1,
    }
}

/// Checks what the physics needs of an object (sizes, mass, friction finite and in range).
pub(super) fn check(i: usize, b: &BodySpec) -> Result<(), PhysicsError> {
    let err = |field: &'static str, message: String| PhysicsError { message, object: Some(i), field: Some(field) };
    if b.size_m.iter().any(|s| !s.is_finite() || *s <= 0.0) {
        return Err(err("size_m", format!("object {i}: size {:?} m must be positive", b.size_m)));
    }
    if !b.mass_kg.is_finite() || b.mass_kg < MASS_RANGE_KG[0] || b.mass_kg > MASS_RANGE_KG[1] {
        return Err(err(
            "mass_kg",
            format!("object {i}: mass {} kg is outside [{}, {}]", b.mass_kg, MASS_RANGE_KG[0], MASS_RANGE_KG[1]),
        ));
    }
    if !b.friction.is_finite() || b.friction < FRICTION_RANGE[0] || b.friction > FRICTION_RANGE[1] {
        return Err(err(
            "friction",
            format!("object {i}: friction {} is outside [{}, {}]", b.friction, FRICTION_RANGE[0], FRICTION_RANGE[1]),
        ));
    }
    let pose_ok =
        b.pose.translation.vector.iter().all(|v| v.is_finite()) && b.pose.rotation.coords.iter().all(|v| v.is_finite());
    if !pose_ok {
        return Err(err("position_m", format!("object {i}: pose is not finite")));
    }
    Ok(())
}

fn cuboid_at(half: [f64; 3], pose: Pose) -> (Pose, SharedShape) {
    (pose, SharedShape::cuboid(half[0] as f32, half[1] as f32, half[2] as f32))
}

/// A ring of `WALL_SEGMENTS` wall boxes around local z: the wall's midline runs from
/// radius `r_bottom` at z = `z0` to `r_top` at z = `z1`, `wall` thick.
fn ring(r_bottom: f64, r_top: f64, z0: f64, z1: f64, wall: f64) -> Vec<(Pose, SharedShape)> {
    let n = WALL_SEGMENTS as f64;
    let (dr, dz) = (r_top - r_bottom, z1 - z0);
    let length = dr.hypot(dz);
    // Leaning outward by this much from vertical.
    let lean = dr.atan2(dz);
    let r_mid = 0.5 * (r_bottom + r_top);
    // Segments a little wider than their share of the circle, so no gap opens between them.
    let half_width = 1.1 * std::f64::consts::PI * (r_mid + 0.5 * wall) / n;
    (0..WALL_SEGMENTS)
        .map(|k| {
            let theta = 2.0 * std::f64::consts::PI * k as f64 / n;
            let rot = Rotation::from_rotation_z(theta as f32) * Rotation::from_rotation_y(lean as f32);
            let centre =
                Vector::new((r_mid * theta.cos()) as f32, (r_mid * theta.sin()) as f32, (0.5 * (z0 + z1)) as f32);
            cuboid_at([0.5 * wall, half_width, 0.5 * length], Pose::from_parts(centre, rot))
        })
        .collect()
}

/// The shape of an object and its pose in the body frame (the footprint centre at the
/// object's bottom).
pub(super) fn object_shape(b: &BodySpec) -> (SharedShape, Pose) {
    let s = b.size_m;
    let up = |z: f64| Pose::from_translation(Vector::new(0.0, 0.0, z as f32));
    let whole = |shape: SharedShape| (shape, Pose::IDENTITY);
    match b.kind {
        ObjectKind::Block => {
            (SharedShape::cuboid((0.5 * s[0]) as f32, (0.5 * s[1]) as f32, (0.5 * s[2]) as f32), up(0.5 * s[2]))
        }
        ObjectKind::Cylinder | ObjectKind::Plate => (
            SharedShape::cylinder((0.5 * s[2]) as f32, (0.5 * s[0]) as f32),
            Pose::from_parts(
                Vector::new(0.0, 0.0, (0.5 * s[2]) as f32),
                Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
            ),
        ),
        ObjectKind::Ball => (SharedShape::ball((0.5 * s[0]) as f32), up(0.5 * s[0])),
        ObjectKind::Bowl => {
            let r = 0.5 * s[0];
            let w = b.wall_m.min(0.45 * s[2]);
            let rb = BOWL_BOTTOM_FRACTION * r;
            let mut parts = vec![(
                Pose::from_parts(
                    Vector::new(0.0, 0.0, (0.5 * w) as f32),
                    Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
                ),
                SharedShape::cylinder((0.5 * w) as f32, rb as f32),
            )];
            parts.extend(ring(rb - 0.5 * w, r - 0.5 * w, 0.0, s[2], w));
            whole(SharedShape::compound(parts))
        }
        ObjectKind::Cup => {
            // Upside down: open at the bottom, closed at the top.
            let r = 0.5 * s[0];
            let w = b.wall_m.min(0.45 * s[2]);
            let mut parts = vec![(
                Pose::from_parts(
                    Vector::new(0.0, 0.0, (s[2] - 0.5 * w) as f32),
                    Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
                ),
                SharedShape::cylinder((0.5 * w) as f32, r as f32),
            )];
            parts.extend(ring(r - 0.5 * w, r - 0.5 * w, 0.0, s[2] - w, w));
            whole(SharedShape::compound(parts))
        }
        ObjectKind::Bin => {
            let (hx, hy, h) = (0.5 * s[0], 0.5 * s[1], s[2]);
            let w = b.wall_m.min(0.45 * hx).min(0.45 * hy).min(0.45 * h);
            let at = |x: f64, y: f64, z: f64| Pose::from_translation(Vector::new(x as f32, y as f32, z as f32));
            whole(SharedShape::compound(vec![
                cuboid_at([hx, hy, 0.5 * w], at(0.0, 0.0, 0.5 * w)),
                cuboid_at([0.5 * w, hy, 0.5 * h], at(hx - 0.5 * w, 0.0, 0.5 * h)),
                cuboid_at([0.5 * w, hy, 0.5 * h], at(-hx + 0.5 * w, 0.0, 0.5 * h)),
                cuboid_at([hx, 0.5 * w, 0.5 * h], at(0.0, hy - 0.5 * w, 0.5 * h)),
                cuboid_at([hx, 0.5 * w, 0.5 * h], at(0.0, -hy + 0.5 * w, 0.5 * h)),
            ]))
        }
    }
}
