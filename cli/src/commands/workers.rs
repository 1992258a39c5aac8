//! The components of an eval's workers: the embedded worlds and skills it hosts (one per
//! worker, under `<namespace>/w<K>` when there are several), or the external groups it
//! connects to, and each worker's clients, planner, evaluator and recording.

use std::path::Path;

use anyhow::{Context, Result};
use gam_bus::skill::SkillClient;
use gam_bus::world::WorldClient;
use gam_bus::{self as bus, BusConfig};
use gam_core::keys::KeySpace;
use gam_orchestrator::evaluator::EvaluatorEnv;
use gam_orchestrator::executor::{Components, SinkStarter};
use gam_orchestrator::run_dir::RunDir;
use gam_planners::PlannerEnv;
use gam_rerun::{Recorder, RecordingTarget, RECORDING_FILE};
use gam_sim::server::WorldServer;
use gam_sim::world::{World, WorldConfig, WorldKind};

use gam_orchestrator::suite::{Recovery, WaitForReturn};

use super::operator_web::WebOperator;
use super::serve::SkillComponents;
use super::supervise::{free_loopback_port, Supervisor};

/// Options shared by `run` and `eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunOptions {
    /// Planner, `NAME` or `NAME=ARG` (--help lists them).
    #[arg(long, default_value = "vision", long_help = crate::help::planners())]
    pub planner: String,
    /// Evaluator (--help lists them).
    #[arg(long, default_value = "sim", long_help = crate::help::evaluators())]
    pub evaluator: String,
    #[command(flatten)]
    pub skill: SkillComponents,
    /// Use a world and skill already serving (connect with --connect) instead of the embedded ones.
    #[arg(long)]
    pub external: bool,
    /// Endpoints of external components: with --external the world and skill; without,
    /// other services the embedded skill uses (a tracker for `--tracker zenoh=NAME`).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    #[arg(long, default_value = "gam/panda")]
    pub namespace: String,
    /// Stream every episode live to a running rerun viewer (0.36.x), e.g.
    /// `rerun+http://127.0.0.1:9876/proxy`; as well as the file when recording to one.
    #[arg(long, value_name = "URL")]
    pub rerun_connect: Option<String>,
    /// Where `--evaluator operator-web` serves the operator page (`HOST:PORT`; port 0
    /// picks a free one, printed at start).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8088")]
    pub http: String,
    /// Run each embedded world and skill as its own child process (`gam serve world`,
    /// `gam serve skill`; logs in `<out>/logs/`), restarted when one dies: the episode it
    /// died in ends `world-lost` or `skill-lost` and the eval goes on.
    #[arg(long, conflicts_with = "external")]
    pub isolate: bool,
    /// How long a worker waits for a lost world or skill to be alive again before the
    /// eval stops (every finished episode written; `--resume` goes on).
    #[arg(long, value_name = "S", default_value_t = 30.0, value_parser = positive_s)]
    pub lost_wait_s: f64,
    /// How long one request to the world (state, frame, reset, truth) or to the tracker
    /// may take before the component is taken as lost; executes wait for
    /// `robot/info.execute_timeout_s` when the world gives a longer one.
    #[arg(long, value_name = "S", default_value_t = 10.0, value_parser = positive_s)]
    pub request_timeout_s: f64,
    /// A standard zenoh JSON5 config file for the eval's session (TLS, access control);
    /// `--connect` endpoints are added to it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<std::path::PathBuf>,
    /// The embedded world's rules: `physics` (rigid-body contacts: grasps hold by
    /// friction, objects tilt, roll and get pushed) or `kinematic` (a closed gripper
    /// carries rigidly, the arm passes through objects: the fast reference). Without it:
    /// the world the scenarios pin (`world = ...`), else physics.
    #[arg(long = "world", value_name = "KIND", env = "GAM_WORLD")]
    pub world_arg: Option<WorldKind>,
    /// The world the embedded workers run, once [`RunOptions::resolve_world`] decided it.
    #[arg(skip = WorldKind::Physics)]
    pub world: WorldKind,
}

/// The embedded world when neither `--world` nor a scenario says.
pub const DEFAULT_WORLD: WorldKind = WorldKind::Physics;

impl RunOptions {
    /// Decides the embedded world: `--world` (or `GAM_WORLD`), else the one the scenarios
    /// pin, else [`DEFAULT_WORLD`]. A scenario pinning another world than `--world`, or
    /// two scenarios pinning different ones, is an error naming the files and lines.
    pub fn resolve_world(&mut self, scenarios: &[gam_scenarios::Scenario]) -> Result<WorldKind> {
        if self.external {
            // The world is whatever answers; GAM_WORLD in the environment is no mistake.
            if let Some(w) = self.world_arg.filter(|_| std::env::var_os("GAM_WORLD").is_none()) {
                anyhow::bail!(
                    "--world {w} names the embedded world: with --external the world is the one that answers"
                );
            }
            return Ok(self.world);
        }
        let pins: Vec<(WorldKind, String)> = scenarios.iter().filter_map(|s| s.pinned_world()).collect();
        if let Some((kind, at)) = pins.first() {
            if let Some((other, other_at)) = pins.iter().find(|(k, _)| k != kind) {
                anyhow::bail!(
                    "{at} pins the {kind} world and {other_at} the {other} world: evaluate them in separate runs"
                );
            }
            if let Some(asked) = self.world_arg.filter(|w| w != kind) {
                anyhow::bail!("{at} pins the {kind} world; --world (or GAM_WORLD) asks for {asked}");
            }
        }
        self.world = self.world_arg.or(pins.first().map(|(k, _)| *k)).unwrap_or(DEFAULT_WORLD);
        Ok(self.world)
    }
}

fn positive_s(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        Ok(v) => Err(format!("must be a number of seconds > 0, got {v}")),
        Err(e) => Err(format!("`{s}`: {e}")),
    }
}

/// What the eval process hosts and holds open while it runs: the embedded worlds and
/// skills, and every session.
pub(crate) struct Hosted {
    /// The children of `--isolate`.
    supervisor: Option<std::sync::Arc<Supervisor>>,
    _worlds: Vec<WorldServer>,
    _skills: Vec<super::serve::ServedSkill>,
    /// The executors' controller tokens (the worlds' leases).
    _controllers: Vec<zenoh::liveliness::LivelinessToken>,
    served: Vec<tokio::task::JoinHandle<Result<(), gam_planners::PlannerError>>>,
    sessions: Vec<zenoh::Session>,
}

/// A planner served in every embedded worker's namespace, answering after a fixed delay
/// (`gam bench eval-scaling`): the workers reach it as `--planner zenoh=<name>`.
#[derive(Debug, Clone)]
pub struct Standin {
    /// The name it is served under.
    pub name: String,
    /// The planner behind it, as --planner takes it.
    pub spec: String,
    /// How long each selection takes at least.
    pub delay: std::time::Duration,
}

impl Hosted {
    /// What brings a worker's lost world or skill back: the supervisor of `--isolate`
    /// restarts it; otherwise the eval waits for it (someone else restarts it).
    pub(crate) fn recovery(&self, opts: &RunOptions) -> std::sync::Arc<dyn Recovery> {
        match &self.supervisor {
            Some(s) => s.clone(),
            None => std::sync::Arc::new(WaitForReturn { wait: std::time::Duration::from_secs_f64(opts.lost_wait_s) }),
        }
    }

    pub(crate) async fn close(self) -> Result<()> {
        for task in self.served {
            task.abort();
        }
        if let Some(s) = &self.supervisor {
            s.stop().await;
        }
        for s in self.sessions {
            s.close().await.map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
        }
        Ok(())
    }
}

/// Where episodes are recorded: to `episodes/<id>/episode.rrd` under `record_dir` and/or
/// to `--rerun-connect`; `None` when neither.
/// With an operator page, the page's view of each episode too.
fn recording(
    opts: &RunOptions,
    record_dir: Option<&Path>,
    robot: &gam_core::robot::RobotModel,
    control_period_s: f64,
    page: Option<std::sync::Arc<WebOperator>>,
) -> Result<Option<SinkStarter>> {
    let run_dir = record_dir.map(RunDir::new);
    let connect_url = opts.rerun_connect.clone();
    if run_dir.is_none() && connect_url.is_none() && page.is_none() {
        return Ok(None);
    }
    let record = run_dir.is_some() || connect_url.is_some();
    let robot = robot.clone();
    Ok(Some(Box::new(move |episode_id: &str| {
        let mut sinks: Vec<Box<dyn gam_memory::EpisodeSubscriber>> = Vec::new();
        if record {
            let target = RecordingTarget {
                file: run_dir.as_ref().map(|d| d.episode_dir(episode_id).join(RECORDING_FILE)),
                connect_url: connect_url.clone(),
            };
            let rec =
                Recorder::start(episode_id, &target, robot.clone(), control_period_s).map_err(|e| e.to_string())?;
            sinks.push(Box::new(rec));
        }
        if let Some(page) = &page {
            sinks.push(page.subscriber(episode_id));
        }
        Ok(Some(match sinks.len() {
            1 => sinks.remove(0),
            _ => Box::new(gam_memory::Fanout(sinks)) as Box<dyn gam_memory::EpisodeSubscriber>,
        }))
    })))
}

/// One world and skill group of `--external --worker namespace=NS,connect=E...`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkerSpec {
    pub namespace: String,
    pub connect: Vec<String>,
}

/// Parses `namespace=NS,connect=E[,connect=E...]`.
pub fn parse_worker(spec: &str) -> Result<WorkerSpec> {
    let mut namespace = None;
    let mut connect = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('=') {
            Some(("namespace", v)) => namespace = Some(v.to_owned()),
            Some(("connect", v)) => connect.push(v.to_owned()),
            _ => anyhow::bail!("--worker `{spec}`: `{part}` is not namespace=NS or connect=ENDPOINT"),
        }
    }
    let namespace = namespace.with_context(|| format!("--worker `{spec}`: namespace=NS is missing"))?;
    KeySpace::new(&namespace).with_context(|| format!("--worker `{spec}`"))?;
    Ok(WorkerSpec { namespace, connect })
}

/// `--workers-file FILE`: one `[[worker]]` table per world and skill group, with
/// `namespace` (required) and `connect` (a list of endpoints, may be empty). Errors name
/// the file, line and column.
pub fn read_workers_file(path: &Path) -> Result<Vec<WorkerSpec>> {
    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct File {
        worker: Vec<Entry>,
    }
    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Entry {
        namespace: String,
        #[serde(default)]
        connect: Vec<String>,
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let at = |offset: usize| {
        let before = &text[..offset.min(text.len())];
        (before.matches('\n').count() + 1, before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1)
    };
    let file: File = toml::from_str(&text).map_err(|e| {
        let (line, column) = e.span().map_or((1, 1), |s| at(s.start));
        anyhow::anyhow!("{}:{line}:{column}: {}", path.display(), e.message().trim())
    })?;
    if file.worker.is_empty() {
        anyhow::bail!("{}: no [[worker]] tables", path.display());
    }
    file.worker
        .into_iter()
        .enumerate()
        .map(|(i, w)| {
            KeySpace::new(&w.namespace)
                .with_context(|| format!("{}: [[worker]] number {}: namespace", path.display(), i + 1))?;
            Ok(WorkerSpec { namespace: w.namespace, connect: w.connect })
        })
        .collect()
}

/// Where a run writes: its directory (the operator's layouts go under `operator/`),
/// and where episodes are recorded (`None`: not recorded).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct RunDirs<'a> {
    pub out: Option<&'a Path>,
    pub record: Option<&'a Path>,
}

/// The components of `n` workers: embedded, one world and skill each on one session
/// (under `<namespace>/w<K>` when n > 1); external, one session per `--worker` group
/// (or the --connect/--namespace one for a single worker).
pub(crate) async fn workers(
    opts: &RunOptions,
    specs: &[WorkerSpec],
    n: usize,
    dirs: RunDirs<'_>,
    standin: Option<&Standin>,
) -> Result<(Vec<Components>, Hosted)> {
    if let Some(url) = &opts.rerun_connect {
        gam_rerun::check_viewer(url)?;
    }
    let mut hosted = Hosted {
        supervisor: None,
        _worlds: Vec::new(),
        _skills: Vec::new(),
        _controllers: Vec::new(),
        served: Vec::new(),
        sessions: Vec::new(),
    };
    // The controller the executors and the skills act as: the one given, else, for the
    // skills this eval hosts, one of its own (external skills are set up by whoever runs them).
    let mut skill_opts = opts.skill.clone();
    let config_file = opts.zenoh_config.clone();
    let mut groups: Vec<(zenoh::Session, KeySpace)> = Vec::with_capacity(n);
    if opts.external {
        let specs = if specs.is_empty() {
            vec![WorkerSpec { namespace: opts.namespace.clone(), connect: opts.connect.clone() }]
        } else {
            specs.to_vec()
        };
        for spec in specs.iter().take(n) {
            let session = bus::open(&BusConfig {
                connect: spec.connect.clone(),
                config_file: config_file.clone(),
                ..BusConfig::default()
            })
            .await
            .with_context(|| format!("opening the zenoh session of worker namespace {}", spec.namespace))?;
            hosted.sessions.push(session.clone());
            groups.push((session, KeySpace::new(&spec.namespace)?));
        }
    } else {
        let mut config = BusConfig { connect: opts.connect.clone(), config_file, ..BusConfig::default() };
        let eval_endpoint = match opts.isolate {
            true => Some(format!("tcp/127.0.0.1:{}", free_loopback_port()?)),
            false => None,
        };
        if let Some(e) = &eval_endpoint {
            config.listen = vec![e.clone()];
        }
        let session = bus::open(&config).await?;
        hosted.sessions.push(session.clone());
        if skill_opts.controller.is_none() {
            skill_opts.controller = Some(format!("gam-eval-{}", session.zid()));
        }
        let namespaces: Vec<String> =
            (0..n).map(|k| if n == 1 { opts.namespace.clone() } else { format!("{}/w{k}", opts.namespace) }).collect();
        if let Some(endpoint) = &eval_endpoint {
            let logs = dirs.out.map(|d| d.join("logs"));
            let wait = std::time::Duration::from_secs_f64(opts.lost_wait_s);
            let sup = Supervisor::start(
                &namespaces,
                endpoint,
                &opts.connect,
                &skill_opts,
                opts.world,
                logs.as_deref(),
                wait,
            )?;
            hosted.supervisor = Some(std::sync::Arc::new(sup));
        }
        for ns in &namespaces {
            let keys = KeySpace::new(ns)?;
            if eval_endpoint.is_none() {
                let world = World::new(WorldConfig { kind: opts.world, ..WorldConfig::panda()? });
                hosted._worlds.push(WorldServer::start(&session, world, keys.clone()).await?);
                hosted._skills.push(super::serve::start_gam_skill(&session, &keys, &skill_opts).await?);
            }
            if let Some(st) = standin {
                let env = PlannerEnv {
                    world: WorldClient::new(session.clone(), keys.clone(), gam_core::wire::DEFAULT_CAMERA),
                };
                let inner = gam_planners::builtin().build(&st.spec, &env)?;
                let server = gam_planners::remote::PlannerServer::new(
                    &env,
                    &st.name,
                    Box::new(gam_planners::Delayed::new(inner, st.delay)),
                )?;
                let alive = server.alive_key();
                hosted.served.push(tokio::spawn(server.serve()));
                bus::wait_alive(&session, &alive, std::time::Duration::from_secs(30))
                    .await
                    .with_context(|| format!("the stand-in planner under {ns} did not come up"))?;
            }
            groups.push((session.clone(), keys));
        }
    }
    let mut out = Vec::with_capacity(groups.len());
    for (session, keys) in groups {
        let c = components(opts, &session, keys, dirs, skill_opts.controller.clone()).await?;
        hosted._controllers.extend(c.world.declare_controller().await.context("--controller")?);
        out.push(c);
    }
    Ok((out, hosted))
}

/// One worker's components on `session` under `keys`.
async fn components(
    opts: &RunOptions,
    session: &zenoh::Session,
    keys: KeySpace,
    dirs: RunDirs<'_>,
    controller: Option<String>,
) -> Result<Components> {
    let record_dir = dirs.record;
    let ns = keys.namespace().to_owned();
    let world = WorldClient::new(session.clone(), keys.clone(), gam_core::wire::DEFAULT_CAMERA)
        .with_timeout(std::time::Duration::from_secs_f64(opts.request_timeout_s));
    world
        .wait_alive(std::time::Duration::from_secs(30))
        .await
        .with_context(|| format!("the world under {ns} is not alive"))?;
    let info = world.info_or_assumed(super::serve::INFO_TIMEOUT).await.context("asking the world for robot/info")?;
    let world = world.with_info(&info).with_controller(controller);
    let robot = super::serve::robot_model(&info, opts.skill.urdf.as_deref(), "the executor")?;
    let skill = SkillClient::new(session.clone(), keys, "gam");
    skill
        .wait_alive(std::time::Duration::from_secs(30))
        .await
        .with_context(|| format!("the skill under {ns} is not alive"))?;
    // What rules the world runs, when it is a simulator that says.
    let world_kind = if info.serves(gam_core::wire::optional_keys::SIM_INFO) {
        world.sim_info().await.ok().and_then(|i| i.world)
    } else {
        None
    };
    let planner = gam_planners::builtin().build(&opts.planner, &PlannerEnv { world: world.clone() })?;
    let page = if opts.evaluator == "operator-web" {
        Some(WebOperator::start(&opts.http, world.clone(), "gam", tokio::runtime::Handle::current())?)
    } else {
        None
    };
    let operator: std::sync::Arc<dyn gam_orchestrator::evaluator::Operator> = match &page {
        Some(p) => p.clone(),
        None => super::operator::terminal_operator(dirs.out),
    };
    let env = EvaluatorEnv { operator, info: info.clone(), view: Some(super::operator::view_renderer(&info, &robot)?) };
    let evaluator = gam_orchestrator::evaluator::builtin().build(&opts.evaluator, &env)?;
    let missing: Vec<&str> = evaluator.needs().iter().copied().filter(|k| !info.serves(k)).collect();
    if !missing.is_empty() {
        anyhow::bail!(
            "--evaluator {}: the world under {ns} does not serve {} (robot/info.serves: [{}]); a real robot needs \
             --evaluator operator",
            opts.evaluator,
            missing.join(", "),
            info.serves.join(", ")
        );
    }
    Ok(Components {
        world,
        skill,
        tracker: gam_skills::components::tracker_service_name(&opts.skill.tracker).to_owned(),
        planner,
        evaluator,
        grounder_name: opts.skill.grounder.clone(),
        world_kind,
        recording: recording(opts, record_dir, &robot, info.control_period_s, page)?,
        robot,
        control_period_s: info.control_period_s,
        info,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(name: &str, text: &str) -> std::path::PathBuf {
        let p = std::env::temp_dir().join(format!("gam-workers-{}-{name}.toml", std::process::id()));
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn worker_groups_from_flags_and_files() {
        let w = parse_worker("namespace=lab/arm1,connect=tcp/10.0.0.5:7447,connect=tcp/10.0.0.6:7447").unwrap();
        assert_eq!(w.namespace, "lab/arm1");
        assert_eq!(w.connect, ["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"]);
        assert!(parse_worker("connect=tcp/1.2.3.4:7447").unwrap_err().to_string().contains("namespace=NS is missing"));
        let p = file(
            "ok",
            "[[worker]]\nnamespace = \"lab/arm1\"\nconnect = [\"tcp/10.0.0.5:7447\"]\n\n[[worker]]\nnamespace = \"lab/arm2\"\n",
        );
        let got = read_workers_file(&p).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[1], WorkerSpec { namespace: "lab/arm2".into(), connect: Vec::new() });
        let p = file("typo", "[[worker]]\nnamespace = \"lab/arm1\"\nconect = []\n");
        let e = read_workers_file(&p).unwrap_err().to_string();
        assert!(e.contains(":3:") && e.contains("conect"), "{e}");
        let p = file("bad-ns", "[[worker]]\nnamespace = \"lab/*\"\n");
        let e = format!("{:#}", read_workers_file(&p).unwrap_err());
        assert!(e.contains("[[worker]] number 1: namespace"), "{e}");
    }
}
