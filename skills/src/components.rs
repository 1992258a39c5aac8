//! The skill's plug-ins, in the one plug-in pattern (`gam_core::plugin::Registry`): the
//! registries of grounders ([`grounders`]), action heads ([`heads`]) and point trackers
//! ([`trackers`]), and what their constructors are given. A spec on the command line
//! (`--grounder remote=KEY`, `--head mmdit=DIR`, `--tracker zenoh=NAME`) names an entry;
//! users add their own with `register`.

use std::sync::Arc;
use std::time::Duration;

use gam_bus::world::WorldClient;
use gam_core::plugin::{Arg, PluginError, Registry};
use gam_core::robot::RobotModel;

use crate::gam::HeadFactory;
use crate::grounder::{Grounder, GroundingNoise, RemoteGrounder, SimTruthGrounder, VisionGrounder};
use crate::head::{ExpertConfig, ExpertHead};
use crate::observation::ObservationConfig;
use crate::tracker::{LkConfig, LkTracker, SegmentTracker, SimTruthTracker, Tracker};

/// A component spec that names an entry but cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum ComponentError {
    /// Unknown name, missing or unexpected argument.
    #[error(transparent)]
    Spec(#[from] PluginError),
    /// The constructor failed (a head directory that does not load).
    #[error("{kind} `{spec}`: {message}")]
    Failed { kind: &'static str, spec: String, message: String },
}

/// What a grounder constructor is given.
#[derive(Debug, Clone)]
pub struct GrounderEnv {
    /// The skill's session (a remote grounder queries on it).
    pub session: zenoh::Session,
    /// The world (the sim-truth grounder asks its truth).
    pub world: WorldClient,
    /// Noise on the sim-truth grounder's boxes.
    pub noise: GroundingNoise,
    /// How long one request to a remote grounder may take.
    pub remote_timeout: Duration,
}

/// The grounders: `vision`, `sim-truth`, `remote=KEY`.
pub fn grounders() -> Registry<Arc<dyn Grounder>, GrounderEnv, ComponentError> {
    let mut r: Registry<Arc<dyn Grounder>, GrounderEnv, ComponentError> = Registry::new("grounder");
    r.register(
        VisionGrounder::NAME,
        Arg::None,
        "pixels and depth, the robot's pixels left out (the default)",
        |_, _| Ok(Arc::new(VisionGrounder::default()) as Arc<dyn Grounder>),
    );
    r.register(
        "sim-truth",
        Arg::None,
        "the simulator's instance ids and truth, with --box-offset-m/--box-sigma-m noise",
        |env, _| Ok(Arc::new(SimTruthGrounder::new(env.world.clone(), env.noise.clone())) as Arc<dyn Grounder>),
    );
    r.register("remote", Arg::Required("KEY"), "a WildDet3D-style grounder served on a zenoh key", |env, key| {
        let key = key.unwrap_or_default();
        Ok(Arc::new(RemoteGrounder::new(env.session.clone(), key, env.remote_timeout)) as Arc<dyn Grounder>)
    });
    r
}

/// What a head constructor is given.
#[derive(Debug, Clone)]
pub struct HeadEnv {
    /// The robot the head acts for (its limits, its kinematics).
    pub robot: RobotModel,
    /// The skill's observation settings (a learned head must fit them).
    pub observation: ObservationConfig,
}

/// The action heads: `expert`, and with the `mmdit` feature `mmdit=DIR`.
pub fn heads() -> Registry<HeadFactory, HeadEnv, ComponentError> {
    let mut r: Registry<HeadFactory, HeadEnv, ComponentError> = Registry::new("head");
    r.register("expert", Arg::None, "scripted from the grounded observation (the default)", |env, _| {
        let robot = env.robot.clone();
        Ok(Box::new(move || {
            Box::new(ExpertHead::new(robot.clone(), ExpertConfig::default())) as Box<dyn crate::head::ActionHead>
        }) as HeadFactory)
    });
    #[cfg(feature = "mmdit")]
    r.register(
        "mmdit",
        Arg::Required("DIR"),
        "the MM-DiT network from a head directory (config.json, model.safetensors, stats.json, embeddings.json)",
        |env, dir| mmdit(env, dir.unwrap_or_default()),
    );
    r
}

#[cfg(feature = "mmdit")]
fn mmdit(env: &HeadEnv, dir: &str) -> Result<HeadFactory, ComponentError> {
    let failed = |message: String| ComponentError::Failed { kind: "head", spec: format!("mmdit={dir}"), message };
    let files = gam_mmdit::HeadFiles::load(std::path::Path::new(dir))
        .map_err(|e| failed(format!("loading the MM-DiT head from {dir}: {e}")))?;
    let files = Arc::new(files);
    crate::mmdit_head::check_observation(&files, &env.observation)
        .map_err(|e| failed(format!("the MM-DiT head in {dir} does not fit this skill: {e}")))?;
    tracing::info!(dir, depth = files.model.config().depth, width = files.model.config().width, "MM-DiT head loaded");
    let robot = env.robot.clone();
    Ok(Box::new(move || {
        Box::new(crate::mmdit_head::MmditHead::new(files.clone(), robot.clone())) as Box<dyn crate::head::ActionHead>
    }))
}

/// What a tracker spec names: a tracker to embed in the skill, or a tracker service.
pub enum TrackerChoice {
    /// A tracker in the skill's process.
    Embedded(Box<dyn Tracker>),
    /// A tracker served as `<ns>/tracker/<name>/...` (e.g. `gam serve tracker`).
    Service(String),
}

impl std::fmt::Debug for TrackerChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Embedded(t) => f.debug_tuple("Embedded").field(&t.name()).finish(),
            Self::Service(name) => f.debug_tuple("Service").field(name).finish(),
        }
    }
}

/// The trackers: `segment`, `lk`, `sim-truth`, `zenoh=NAME`.
pub fn trackers() -> Registry<TrackerChoice, (), ComponentError> {
    let mut r: Registry<TrackerChoice, (), ComponentError> = Registry::new("tracker");
    r.register(
        SegmentTracker::NAME,
        Arg::None,
        "colour and depth segments, robot self-filtered (the default)",
        |_, _| Ok(TrackerChoice::Embedded(Box::new(SegmentTracker::default()))),
    );
    r.register(LkTracker::NAME, Arg::None, "pyramidal Lucas-Kanade on the pixels", |_, _| {
        Ok(TrackerChoice::Embedded(Box::new(LkTracker::new(LkConfig::default()))))
    });
    r.register(SimTruthTracker::NAME, Arg::None, "the simulator's instance ids (ablations)", |_, _| {
        Ok(TrackerChoice::Embedded(Box::new(SimTruthTracker::new())))
    });
    r.register(
        "zenoh",
        Arg::Required("NAME"),
        "a tracker service on <ns>/tracker/NAME (gam serve tracker)",
        |_, name| Ok(TrackerChoice::Service(name.unwrap_or_default().to_owned())),
    );
    r
}

/// The name the tracker of `spec` is served under (`<ns>/tracker/<name>/...`): the
/// built-in tracker's own name, or NAME of `zenoh=NAME`.
pub fn tracker_service_name(spec: &str) -> &str {
    spec.strip_prefix("zenoh=").unwrap_or(spec)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn the_registries_hold_the_built_ins_and_name_bad_specs() {
        assert_eq!(grounders().names(), ["remote", "sim-truth", "vision"]);
        let mut heads_known = vec!["expert"];
        if cfg!(feature = "mmdit") {
            heads_known.push("mmdit");
        }
        assert_eq!(heads().names(), heads_known);
        assert_eq!(trackers().names(), ["lk", "segment", "sim-truth", "zenoh"]);
        let err = trackers().build("cotracker", &()).unwrap_err().to_string();
        assert_eq!(err, "unknown tracker `cotracker` (known: lk, segment, sim-truth, zenoh)");
        assert!(
            matches!(trackers().build("zenoh=cotracker3", &()).unwrap(), TrackerChoice::Service(n) if n == "cotracker3")
        );
        assert!(matches!(trackers().build("lk", &()).unwrap(), TrackerChoice::Embedded(t) if t.name() == "lk"));
        assert_eq!(tracker_service_name("zenoh=cotracker3"), "cotracker3");
        assert_eq!(tracker_service_name("segment"), "segment");
        let env = HeadEnv { robot: RobotModel::panda().unwrap(), observation: ObservationConfig::default() };
        if cfg!(feature = "mmdit") {
            let err = heads().build("mmdit=/nonexistent/head", &env).err().unwrap().to_string();
            assert!(err.starts_with("head `mmdit=/nonexistent/head`: loading the MM-DiT head"), "{err}");
        }
        assert_eq!(
            heads().build("mmdit", &env).err().unwrap().to_string(),
            if cfg!(feature = "mmdit") {
                "head `mmdit` needs an argument: mmdit=DIR"
            } else {
                "unknown head `mmdit` (known: expert)"
            }
        );
    }
}
