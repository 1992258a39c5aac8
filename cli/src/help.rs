//! The long `--help` of every component option, listing what its registry holds (so
//! that the help never lists components by hand).

use gam_core::plugin::Registry;

fn known<T, Env: ?Sized, E: From<gam_core::plugin::PluginError>>(what: &str, r: &Registry<T, Env, E>) -> String {
    format!("{what}, as NAME or NAME=ARG. Known {}s:\n{}", r.kind(), r.help())
}

pub fn planners() -> String {
    known("The planner that selects targets as points", &gam_planners::builtin())
}

pub fn grounders() -> String {
    known("The skill's grounder (prompt points to 2D and 3D boxes)", &gam_skills::components::grounders())
}

pub fn heads() -> String {
    known("The skill's action head", &gam_skills::components::heads())
}

pub fn trackers() -> String {
    known("The skill's point tracker", &gam_skills::components::trackers())
}

pub fn evaluators() -> String {
    known("How steps are scored", &gam_orchestrator::evaluator::builtin())
}
