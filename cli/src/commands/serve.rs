//! `gam serve ...`: components as their own processes.

use std::path::PathBuf;

use crate::bus_args::BusArgs;
use anyhow::{Context, Result};
use gam_bus as bus;
use gam_core::robot::{ArmSpec, RobotModel};
use gam_sim::server::WorldServer;
use gam_sim::world::{World, WorldConfig, WorldKind};

#[derive(Debug, clap::Args)]
pub struct WorldArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// A robot URDF to use instead of the embedded Panda (same joint names).
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// Simulated seconds per action target.
    #[arg(long, default_value_t = 0.1)]
    pub control_period_s: f64,
    /// Do not serve `sim/truth`, as a real robot would not (the oracle planner, the
    /// sim-truth grounder and tracker, and the sim evaluator then cannot run).
    #[arg(long)]
    pub no_truth: bool,
    /// Serve no `sim/*` key at all, as a real robot: frames, state, execute and
    /// `robot/info` only. Episodes then need an operator evaluator to set the scene up.
    #[arg(long)]
    pub no_sim: bool,
    /// Also serve `test/reset` and `test/event` (the payloads of `sim/reset` and
    /// `sim/event`): the stand-in for the person at the table, for tests of `--no-sim`.
    #[arg(long)]
    pub test_hooks: bool,
    /// Advertise a wrong camera calibration: frame headers and `robot/info` carry the
    /// camera translated by `x,y,z` metres (base frame); frames are still rendered from
    /// the true camera (`sim/info` tells it).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_xyz, allow_hyphen_values = true)]
    pub camera_offset_m: Option<[f64; 3]>,
    /// Pace executes like a robot: each chunk's reply comes after its simulated duration
    /// divided by this factor (1: real time); as fast as possible without it.
    #[arg(long, value_name = "FACTOR")]
    pub real_time_factor: Option<f64>,
    /// The world's rules: `physics` (rigid-body contacts, rapier3d) or `kinematic` (a
    /// closed gripper carries rigidly, the arm passes through objects: the fast
    /// reference).
    #[arg(long, value_name = "KIND", env = "GAM_WORLD", default_value = "physics")]
    pub world: WorldKind,
    /// Started by `gam eval --isolate`: also stop when stdin closes.
    #[arg(long, hide = true)]
    pub supervised: bool,
}

/// Resolves when `gam serve ... --supervised` should stop: its stdin closed or cannot be
/// read (the eval that started it is gone).
pub async fn supervisor_gone() {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    std::thread::spawn(move || {
        use std::io::Read as _;
        let mut buf = [0u8; 64];
        let mut stdin = std::io::stdin();
        loop {
            match stdin.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
        }
        let _ = tx.send(());
    });
    let _ = rx.await;
}

/// Waits for Ctrl-C, or with `supervised` for stdin to close (the supervising eval is gone).
async fn until_stopped(supervised: bool) -> Result<()> {
    if supervised {
        tokio::select! {
            stop = tokio::signal::ctrl_c() => stop.context("waiting for Ctrl-C")?,
            () = supervisor_gone() => tracing::info!("stdin closed: the supervisor is gone; stopping"),
        }
    } else {
        tokio::signal::ctrl_c().await.context("waiting for Ctrl-C")?;
    }
    Ok(())
}

pub fn world(args: WorldArgs) -> Result<()> {
    let mut config = WorldConfig::panda()?;
    if let Some(path) = &args.urdf {
        config.robot = RobotModel::from_urdf_file(path, ArmSpec::panda())?;
    }
    anyhow::ensure!(
        args.control_period_s.is_finite() && args.control_period_s > 0.0,
        "--control-period-s must be > 0, got {}",
        args.control_period_s
    );
    config.control_period_s = args.control_period_s;
    if let Some(f) = args.real_time_factor {
        anyhow::ensure!(f.is_finite() && f > 0.0, "--real-time-factor must be > 0, got {f}");
    }
    config.camera_offset_m = args.camera_offset_m.unwrap_or([0.0; 3]);
    config.kind = args.world;
    let keys = args.bus.keys()?;
    let bus_config = args.bus.config(&format!("tcp/127.0.0.1:{}", bus::DEFAULT_PORT));
    super::runtime()?.block_on(async move {
        let session = bus::open(&bus_config).await.context("opening the zenoh session")?;
        let options = gam_sim::server::ServeOptions {
            truth: !args.no_truth,
            sim: !args.no_sim,
            test_hooks: args.test_hooks,
            real_time_factor: args.real_time_factor,
        };
        let server = WorldServer::start_with(&session, World::new(config), keys, options).await?;
        tracing::info!(listen = ?bus_config.listen, connect = ?bus_config.connect, "gam world ready; Ctrl-C stops it");
        until_stopped(args.supervised).await?;
        server.shutdown();
        session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok(())
    })
}

/// Which grounder, tracker and head the skill runs, and its noise.
#[derive(Debug, Clone, clap::Args)]
pub struct SkillComponents {
    /// Grounder, `NAME` or `NAME=ARG` (--help lists them). With `gam eval --external` the
    /// external skill grounds with its own: this then only names it in the records.
    #[arg(long, default_value = "vision", long_help = crate::help::grounders())]
    pub grounder: String,
    /// Point tracker; `zenoh=NAME` for a tracker service (--help lists them).
    #[arg(long, default_value = gam_skills::tracker::DEFAULT_TRACKER, long_help = crate::help::trackers())]
    pub tracker: String,
    /// Action head; `mmdit=DIR` for the MM-DiT network (`gam head init DIR` writes one
    /// with random weights; --help lists them).
    #[arg(long, default_value = "expert", long_help = crate::help::heads())]
    pub head: String,
    /// Offset added to every grounded 3D box centre, metres `x,y,z` (sim-truth grounder).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_xyz)]
    pub box_offset_m: Option<[f64; 3]>,
    /// Gaussian noise on grounded box centres, metres (sim-truth grounder).
    #[arg(long, default_value_t = 0.0)]
    pub box_sigma_m: f64,
    /// Actions executed per policy query.
    #[arg(long, default_value_t = 8)]
    pub n_exec: usize,
    /// Seed of the grounder's noise and the point sampler.
    #[arg(long, default_value_t = 0)]
    pub skill_seed: u64,
    /// The robot's URDF for IK, the safety margins and the self-mask, instead of the one
    /// `robot/info` carries (its SHA-256 must match the advertised one, when there is
    /// one); joint limits are still narrowed to those `robot/info` advertises.
    #[arg(long = "urdf", value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// The controller id the skill's executes carry (one key chunk): the world leases the
    /// arm to the first controller that executes, until its liveliness ends, and refuses
    /// the others `busy`. `gam eval` gives its embedded skills its own (one per run
    /// unless set); absent for `gam serve skill`: anonymous executes.
    #[arg(long, value_name = "ID")]
    pub controller: Option<String>,
}

/// The GAM skill as served: its server, its tracker's service (a built-in tracker) and
/// its controller token (with `--controller`); serving stops when it is dropped.
#[derive(Debug)]
pub struct ServedSkill {
    _server: gam_bus::skill::SkillServer,
    _tracker: Option<gam_bus::tracker::TrackerServer>,
    _controller: Option<zenoh::liveliness::LivelinessToken>,
}

fn parse_xyz(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> =
        s.split(',').map(|p| p.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|e| format!("`{s}`: {e}"))?;
    if v.iter().any(|x| !x.is_finite()) {
        return Err(format!("`{s}`: every number must be finite"));
    }
    <[f64; 3]>::try_from(v).map_err(|_| format!("`{s}`: expected three numbers x,y,z"))
}

/// The robot model `who` plans, masks or draws with, from the world's `robot/info` (or
/// `urdf`), with a warning for everything the world did not say.
pub fn robot_model(info: &gam_core::wire::RobotInfo, urdf: Option<&std::path::Path>, who: &str) -> Result<RobotModel> {
    let m = gam_core::robot_info::model_from_info(info, urdf)
        .with_context(|| format!("{who}: the robot model from robot/info"))?;
    for a in &m.assumed {
        tracing::warn!(who, "{a}");
    }
    for n in &m.narrowed {
        tracing::info!(who, "joint limit narrowed to the robot's: {n}");
    }
    tracing::debug!(who, source = m.source, robot = m.robot.name(), "robot model");
    Ok(m.robot)
}

/// How long a client waits for `robot/info` before it assumes the defaults (a bridge
/// that does not serve it answers nothing).
pub const INFO_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// How long the skill waits for a tracker service named by `--tracker zenoh=NAME`.
const TRACKER_ALIVE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(30);

/// How long one request to a tracker service may take.
const TRACKER_REQUEST_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// Starts the GAM skill on `session`, talking to the world under `keys`; with a built-in
/// tracker, also that tracker's service (returned with the skill's server).
pub async fn start_gam_skill(
    session: &zenoh::Session,
    keys: &gam_core::keys::KeySpace,
    c: &SkillComponents,
) -> Result<ServedSkill> {
    use gam_bus::world::WorldClient;
    use gam_skills::components::{self, GrounderEnv, HeadEnv, TrackerChoice};
    use gam_skills::grounder::GroundingNoise;
    use std::sync::Arc;

    let mut config = gam_skills::gam::GamConfig { n_exec: c.n_exec, ..Default::default() };
    config.observation.seed = c.skill_seed;
    // The tracker spec and the head before the world: a bad one fails before anything waits.
    let tracker = components::trackers().build(&c.tracker, &())?;
    // The --urdf file and the head spec before the world: a bad one fails before anything waits.
    let provisional = match &c.urdf {
        Some(path) => RobotModel::from_urdf_file(path, ArmSpec::panda())?,
        None => RobotModel::panda()?,
    };
    let mut head = components::heads()
        .build(&c.head, &HeadEnv { robot: provisional.clone(), observation: config.observation.clone() })?;
    let world = WorldClient::new(session.clone(), keys.clone(), gam_core::wire::DEFAULT_CAMERA);
    world.wait_alive(std::time::Duration::from_secs(30)).await.context("waiting for the world (robot) to be alive")?;
    let info = world.info_or_assumed(INFO_TIMEOUT).await.context("asking the world for robot/info")?;
    let robot = robot_model(&info, c.urdf.as_deref(), "the skill")?;
    if robot.urdf_text() != provisional.urdf_text() || robot.limits() != provisional.limits() {
        head = components::heads()
            .build(&c.head, &HeadEnv { robot: robot.clone(), observation: config.observation.clone() })?;
    }
    let world = world.with_info(&info).with_controller(c.controller.clone());
    let controller = world.declare_controller().await.context("--controller")?;
    config.camera = info.camera_name().to_owned();
    config.control_period_s = info.control_period_s;
    let grounder_env = GrounderEnv {
        session: session.clone(),
        world: world.clone(),
        noise: GroundingNoise {
            box_offset_m: c.box_offset_m.unwrap_or([0.0; 3]),
            box_sigma_m: c.box_sigma_m,
            depth_sigma_m: 0.0,
            seed: c.skill_seed,
        },
        remote_timeout: std::time::Duration::from_secs(10),
    };
    let grounder = components::grounders().build(&c.grounder, &grounder_env)?;
    let (tracker, service) = match tracker {
        TrackerChoice::Embedded(tracker) => {
            let slot = gam_skills::tracker::TrackerSlot::new(tracker);
            let backend = gam_skills::tracker::SlotBackend::new(slot.clone(), world.clone());
            let service = gam_bus::tracker::TrackerServer::start(session, keys, Arc::new(backend))
                .await
                .context("serving the skill's tracker")?;
            (gam_skills::gam::SkillTracker::Embedded(slot), Some(service))
        }
        TrackerChoice::Service(name) => {
            let client =
                gam_bus::tracker::TrackerClient::new(session.clone(), keys.clone(), &name, TRACKER_REQUEST_TIMEOUT);
            let tracker = gam_skills::gam::SkillTracker::remote(client, TRACKER_ALIVE_TIMEOUT)
                .await
                .with_context(|| format!("the tracker service `{name}` (--tracker {})", c.tracker))?;
            (tracker, None)
        }
    };
    let skill = gam_skills::gam::GamSkill::new(world, grounder, tracker, head, robot, config).await?;
    let server = gam_bus::skill::SkillServer::start(session, keys, "gam", Arc::new(skill)).await?;
    Ok(ServedSkill { _server: server, _tracker: service, _controller: controller })
}

#[derive(Debug, clap::Args)]
pub struct SkillArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    #[command(flatten)]
    pub components: SkillComponents,
    /// Started by `gam eval --isolate`: also stop when stdin closes.
    #[arg(long, hide = true)]
    pub supervised: bool,
}

pub fn skill(args: SkillArgs) -> Result<()> {
    let keys = args.bus.keys()?;
    let mut bus_config = args.bus.config("tcp/127.0.0.1:7448");
    if bus_config.connect.is_empty() && bus_config.config_file.is_none() {
        bus_config.connect = vec![format!("tcp/127.0.0.1:{}", bus::DEFAULT_PORT)];
    }
    super::runtime()?.block_on(async move {
        let session = bus::open(&bus_config).await.context("opening the zenoh session")?;
        let served = start_gam_skill(&session, &keys, &args.components).await?;
        tracing::info!(listen = ?bus_config.listen, connect = ?bus_config.connect, "gam skill ready; Ctrl-C stops it");
        until_stopped(args.supervised).await?;
        drop(served);
        session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok(())
    })
}

#[derive(Debug, clap::Args)]
pub struct TrackerArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The tracker to serve, a built-in one (--help lists them; not `zenoh=`).
    #[arg(long, default_value = gam_skills::tracker::DEFAULT_TRACKER, long_help = crate::help::trackers())]
    pub tracker: String,
    /// The name it is served under (`<ns>/tracker/<name>/...`); the tracker's own name by
    /// default. A skill uses it with `--tracker zenoh=<name>`.
    #[arg(long, value_name = "KEYNAME")]
    pub name: Option<String>,
    /// A robot URDF for the self-filter instead of the embedded Panda (same joint names).
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
}

/// `gam serve tracker`: a built-in tracker on `<ns>/tracker/<name>/{reinit,track,info}`.
pub fn tracker(args: TrackerArgs) -> Result<()> {
    use gam_skills::components::TrackerChoice;
    use gam_skills::tracker::{SlotBackend, TrackerSlot};
    use std::sync::Arc;

    let keys = args.bus.keys()?;
    let robot = match &args.urdf {
        Some(path) => RobotModel::from_urdf_file(path, ArmSpec::panda())?,
        None => RobotModel::panda()?,
    };
    let tracker = match gam_skills::components::trackers().build(&args.tracker, &())? {
        TrackerChoice::Embedded(tracker) => tracker,
        TrackerChoice::Service(name) => {
            anyhow::bail!("--tracker zenoh={name} names a tracker service; gam serve tracker serves a built-in one")
        }
    };
    let name = args.name.clone().unwrap_or_else(|| tracker.name().to_owned());
    let mut bus_config = args.bus.config("tcp/127.0.0.1:7450");
    if bus_config.connect.is_empty() && bus_config.config_file.is_none() {
        bus_config.connect = vec![format!("tcp/127.0.0.1:{}", bus::DEFAULT_PORT)];
    }
    super::runtime()?.block_on(async move {
        let session = bus::open(&bus_config).await.context("opening the zenoh session")?;
        let world = gam_bus::world::WorldClient::new(session.clone(), keys.clone(), gam_core::wire::DEFAULT_CAMERA);
        let slot = TrackerSlot::with_name(tracker, &name);
        if let Ok(mut s) = slot.lock() {
            s.set_robot(robot);
        }
        let server = gam_bus::tracker::TrackerServer::start(&session, &keys, Arc::new(SlotBackend::new(slot, world)))
            .await
            .context("serving the tracker")?;
        tracing::info!(?server, listen = ?bus_config.listen, connect = ?bus_config.connect, "gam tracker ready; Ctrl-C stops it");
        tokio::signal::ctrl_c().await.context("waiting for Ctrl-C")?;
        drop(server);
        session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok(())
    })
}

#[derive(Debug, clap::Args)]
pub struct PlannerArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The planner to serve, as `gam eval --planner` takes it (--help lists them).
    #[arg(long, long_help = crate::help::planners())]
    pub planner: String,
    /// The name it is served under (`<ns>/planner/<name>/...`); the planner's name (the
    /// part of --planner before `=`) by default.
    #[arg(long, value_name = "KEYNAME")]
    pub name: Option<String>,
    /// Answer each selection this many milliseconds after it was asked (at the earliest):
    /// a stand-in for a remote model's latency.
    #[arg(long, default_value_t = 0)]
    pub delay_ms: u64,
}

/// `gam serve planner`: any built-in planner on `<ns>/planner/<name>/{begin,select}`.
pub fn planner(args: PlannerArgs) -> Result<()> {
    use gam_bus::world::WorldClient;
    use gam_planners::remote::PlannerServer;
    use gam_planners::PlannerEnv;

    let keys = args.bus.keys()?;
    let name = args.name.clone().unwrap_or_else(|| args.planner.split('=').next().unwrap_or_default().to_owned());
    let mut bus_config = args.bus.config("tcp/127.0.0.1:7449");
    if bus_config.connect.is_empty() && bus_config.config_file.is_none() {
        bus_config.connect = vec![format!("tcp/127.0.0.1:{}", bus::DEFAULT_PORT)];
    }
    super::runtime()?.block_on(async move {
        let session = bus::open(&bus_config).await.context("opening the zenoh session")?;
        let world = WorldClient::new(session.clone(), keys, "front");
        let env = PlannerEnv { world: world.clone() };
        let mut planner = gam_planners::builtin().build(&args.planner, &env)?;
        if args.delay_ms > 0 {
            planner = Box::new(gam_planners::Delayed::new(planner, std::time::Duration::from_millis(args.delay_ms)));
        }
        if planner.needs_instance_ids() {
            // A simulator-only planner asks the world's truth: the world must be there.
            world
                .wait_alive(std::time::Duration::from_secs(30))
                .await
                .context("waiting for the world (a simulator-only planner asks its truth)")?;
        }
        let server = PlannerServer::new(&env, &name, planner)?;
        tracing::info!(
            prefix = server.prefix(),
            listen = ?bus_config.listen,
            connect = ?bus_config.connect,
            "gam planner ready; Ctrl-C stops it"
        );
        tokio::select! {
            served = server.serve() => served?,
            stop = tokio::signal::ctrl_c() => stop.context("waiting for Ctrl-C")?,
        }
        session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok(())
    })
}
