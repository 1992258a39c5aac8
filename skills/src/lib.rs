//! gam-skills: the GAM low-level skill.
//!
//! Per policy query: the tracked points (prompts) go to a grounder, which returns per
//! object a 2D box, a metric oriented 3D box and a score, plus the depth map; the
//! observation builder turns them into GAM's object-centric observation (image tokens,
//! detection tokens, state-history token); an action head maps it to a chunk of
//! absolute joint-position targets. The skill protocol (goal, feedback, result, cancel)
//! serves any [`Skill`](crate) over zenoh.

pub mod action;
pub mod gam;
pub mod grounder;
pub mod head;
pub mod observation;
pub mod tracker;
