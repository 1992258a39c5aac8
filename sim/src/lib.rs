//! gam-sim: the embedded tabletop world.
//!
//! A deterministic Franka Panda tabletop (robot, calibrated camera, table, blocks, bowls,
//! cups, bins, plates, distractors) with kinematic grasp-and-place rules, scripted human
//! events, ground-truth predicates and an RGB / depth / instance renderer, served over
//! zenoh exactly like a robot would be (see PROTOCOL.md). Simulated time advances only
//! when actions execute.

mod lease;
pub mod physics;
pub mod render;
pub mod scenes;
pub mod script;
pub mod server;
pub mod world;
