//! gam-core: the vocabulary every gam crate speaks.
//!
//! It owns the shared types and nothing that runs on its own: geometry (pixel points,
//! 2D boxes, oriented 3D boxes, poses), images (RGB8, metric depth, instance ids), the
//! pinhole camera model, colour (the named palette, CIELAB, white balance), the robot
//! model (URDF through `urdf-rs` and `k`), the layout of GAM's observation, the wire
//! messages with their protocol version, the codec that carries them, the key
//! expressions of a namespace, and the plug-in registry every component kind uses. It
//! links no transport: zenoh sessions, clients and servers live in `gam-bus`.

pub mod camera;
pub mod codec;
pub mod color;
pub mod geometry;
pub mod image;
pub mod keys;
pub mod layout;
pub mod planner_wire;
pub mod plugin;
pub mod robot;
pub mod robot_info;
pub mod skill_wire;
pub mod wire;

pub use camera::{CameraModel, Intrinsics};
pub use geometry::{Box2, OrientedBox3, PixelPoint, Pose};
pub use image::{DepthImage, InstanceImage, Rgb8Image};
pub use keys::KeySpace;
pub use wire::PROTOCOL_VERSION;

/// The nalgebra that `k` is built on (0.30); re-exported so every crate uses the same one.
pub use k::nalgebra;
