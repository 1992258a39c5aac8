//! End-to-end tests across crates and processes, in one test binary (one link instead
//! of one per file). Each test that needs a server starts it itself (`gam serve world`,
//! `gam serve skill`, ... on free loopback ports, from the `gam` binary cargo built for
//! this package) and stops it when the test ends, also on failure.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

mod eval_runs;
mod eval_scale;
mod faults;
mod lease;
mod mmdit_head;
mod molmo2_eval;
mod molmo2_http;
mod molmo2_literal;
mod operator_page;
mod physics_world;
mod planner_doctor;
mod planner_over_zenoh;
mod recording;
mod remote_grounder;
mod report_in_browser;
mod robot_like;
mod skill_over_zenoh;
mod tracker_over_zenoh;
mod trust;
mod vision_without_truth;
mod world_over_zenoh;
