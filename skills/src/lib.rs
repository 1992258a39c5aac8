//! gam-skills: the GAM low-level skill.
//!
//! Per policy query: the tracked points (prompts) go to a grounder, which returns per
//! object a 2D box, a metric oriented 3D box and a score, plus the depth map; the
//! observation builder turns them into GAM's object-centric observation (image tokens,
//! detection tokens, state-history token); an action head maps it to a chunk of
//! absolute joint-position targets. [`gam::GamSkill`] implements `gam_bus::skill::Skill`,
//! so `gam_bus::skill::SkillServer` serves it over zenoh (goal, feedback, result, cancel).
//!
//! The pixel-based components (the `vision` grounder, the `segment` tracker) build on
//! `gam-perception`: the robot self-filter (its pixels from the joint state), the table
//! plane, a shading-robust colour, region growing and the oriented box fit.
//! [`components`] holds the registries of grounders, heads and trackers.

pub mod components;
pub mod gam;
pub mod grounder;
pub mod head;
#[cfg(feature = "mmdit")]
pub mod mmdit_head;
pub mod observation;
pub mod tracker;
