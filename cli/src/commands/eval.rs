//! `gam eval`, `gam run`, `gam report`, `gam scenario`: scenarios on the embedded world
//! and skill (or on components reached over zenoh), step-completion reports.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use gam_bus::skill::SkillClient;
use gam_bus::world::WorldClient;
use gam_bus::{self as bus, BusConfig};
use gam_core::keys::KeySpace;
use gam_orchestrator::episode::EpisodeLine;
use gam_orchestrator::evaluator::{EvaluatorEnv, Operator};
use gam_orchestrator::executor::{run_episode, Components, SinkStarter, Trace};
use gam_orchestrator::manifest::{RunManifest, Shard};
use gam_orchestrator::report;
use gam_orchestrator::run_dir::RunDir;
use gam_orchestrator::suite::{self, Progress, SuiteRun};
use gam_planners::PlannerEnv;
use gam_rerun::{Recorder, RecordingTarget, RECORDING_FILE};
use gam_scenarios::{Scenario, Variant};
use gam_sim::server::WorldServer;
use gam_sim::world::{World, WorldConfig};

use super::serve::SkillComponents;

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
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Scenario files or directories; the four paper scenarios when none.
    pub scenarios: Vec<PathBuf>,
    #[command(flatten)]
    pub run: RunOptions,
    /// ID trials per task (the scenario's count when absent).
    #[arg(long)]
    pub trials_id: Option<u32>,
    /// OOD trials per task (the scenario's count when absent).
    #[arg(long)]
    pub trials_ood: Option<u32>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run directory: episodes.jsonl, report.{json,md,csv}, episodes/<id>/.
    #[arg(long, default_value = "runs/eval")]
    pub out: PathBuf,
    /// Run the 2 x 2 perception ablation (planner oracle|vision x grounder
    /// sim-truth|vision), one run directory each under --out, and write the side-by-side
    /// report to OUT/ablation.md. --planner and --grounder are then ignored.
    #[arg(long)]
    pub ablation: bool,
    /// Write a rerun recording of every episode to episodes/<id>/episode.rrd.
    #[arg(long)]
    pub record: bool,
    /// Episodes run at once, each worker on its own world and skill (embedded: under
    /// `<namespace>/w<K>` when N > 1; with --external: one --worker each). The files
    /// written are the same for any N.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub workers: u32,
    /// With --external: one world and skill group per worker, `namespace=NS,connect=ENDPOINT`
    /// (connect repeatable within it, e.g. `namespace=lab/arm1,connect=tcp/10.0.0.5:7447`);
    /// repeat the option once per worker.
    #[arg(long = "worker", value_name = "namespace=NS,connect=ENDPOINT")]
    pub worker: Vec<String>,
    /// Run only slice K of N of the plan (the episodes at plan positions i with
    /// i mod N = K-1) into --out; `gam report --merge` joins the slices.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<String>,
    /// Go on with the killed or stopped eval in DIR: its finished episodes are kept,
    /// the others run again from their seeds. The other options must be the ones it was
    /// started with (run.json); --out is DIR.
    #[arg(long, value_name = "DIR", conflicts_with = "ablation")]
    pub resume: Option<PathBuf>,
    /// Run the suite once per seed (comma-separated, e.g. `0,1,2`) into OUT/seed-<S>/,
    /// and write the pooled report to OUT and the per-seed side by side to OUT/seeds.md.
    #[arg(long, value_name = "S,S,...", value_delimiter = ',', conflicts_with_all = ["seed", "ablation", "resume", "shard"])]
    pub seeds: Vec<u64>,
}

/// The planner x grounder pairs of `gam eval --ablation`, in report order.
pub const ABLATION: [(&str, &str); 4] =
    [("oracle", "sim-truth"), ("oracle", "vision"), ("vision", "sim-truth"), ("vision", "vision")];

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// A scenario file, or the name of a built-in scenario (sort_into_bowls, clear_the_table, uncover_rgb, restore_layout).
    pub scenario: String,
    #[command(flatten)]
    pub run: RunOptions,
    #[arg(long, default_value = "id", value_parser = parse_variant)]
    pub variant: Variant,
    #[arg(long, default_value_t = 0)]
    pub trial: u32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value = "runs/run")]
    pub out: PathBuf,
    /// Do not write the episode's rerun recording (episodes/<id>/episode.rrd).
    #[arg(long)]
    pub no_record: bool,
}

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// Run directories (each with episodes.jsonl); each gets its reports rebuilt. With
    /// --merge: the shard directories to merge.
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Merge the shard directories (`gam eval --shard K/N`) into one run directory OUT,
    /// the same files the unsharded eval writes.
    #[arg(long, value_name = "OUT")]
    pub merge: Option<PathBuf>,
    /// With several directories: where the side-by-side report.md and report.svg (one
    /// group of bars per run) go.
    #[arg(long, value_name = "DIR", default_value = "report-side-by-side")]
    pub out: PathBuf,
}

/// The chart of several runs, one pair of bars per run in every group.
fn side_by_side_svg(runs: &[(String, report::Report)]) -> Result<String> {
    let refs: Vec<(String, &report::Report)> = runs.iter().map(|(l, r)| (l.clone(), r)).collect();
    Ok(gam_orchestrator::report::chart::render_svg(&refs)?)
}

fn parse_variant(s: &str) -> Result<Variant, String> {
    match s {
        "id" => Ok(Variant::Id),
        "ood" => Ok(Variant::Ood),
        other => Err(format!("unknown variant `{other}` (id, ood)")),
    }
}

/// Loads scenarios, or the built-in four; any error stops before anything runs.
pub fn load_scenarios(paths: &[PathBuf]) -> Result<Vec<Scenario>> {
    if paths.is_empty() {
        return gam_scenarios::builtin().map_err(|e| anyhow::anyhow!("{e}"));
    }
    let mut out = Vec::new();
    for p in paths {
        out.extend(gam_scenarios::load_path(p).map_err(|e| anyhow::anyhow!("{e}"))?);
    }
    Ok(out)
}

/// The operator of `--evaluator operator`: a person at this terminal (questions on
/// stderr, answers from stdin).
struct TerminalOperator;

impl Operator for TerminalOperator {
    fn ask(&self, question: &str) -> Result<String, String> {
        use std::io::{BufRead, Write};
        let mut err = std::io::stderr();
        let _ = write!(err, "{question} ");
        let _ = err.flush();
        let mut line = String::new();
        std::io::stdin().lock().read_line(&mut line).map_err(|e| format!("reading the terminal: {e}"))?;
        Ok(line.trim().to_lowercase())
    }
}

/// What the eval process hosts and holds open while it runs: the embedded worlds and
/// skills, and every session.
struct Hosted {
    _worlds: Vec<WorldServer>,
    _skills: Vec<(gam_bus::skill::SkillServer, Option<gam_bus::tracker::TrackerServer>)>,
    sessions: Vec<zenoh::Session>,
}

impl Hosted {
    async fn close(self) -> Result<()> {
        for s in self.sessions {
            s.close().await.map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
        }
        Ok(())
    }
}

/// Where episodes are recorded: to `episodes/<id>/episode.rrd` under `record_dir` and/or
/// to `--rerun-connect`; `None` when neither.
fn recording(opts: &RunOptions, record_dir: Option<&Path>, control_period_s: f64) -> Result<Option<SinkStarter>> {
    let run_dir = record_dir.map(RunDir::new);
    let connect_url = opts.rerun_connect.clone();
    if run_dir.is_none() && connect_url.is_none() {
        return Ok(None);
    }
    let robot = gam_core::robot::RobotModel::panda()?;
    Ok(Some(Box::new(move |episode_id: &str| {
        let target = RecordingTarget {
            file: run_dir.as_ref().map(|d| d.episode_dir(episode_id).join(RECORDING_FILE)),
            connect_url: connect_url.clone(),
        };
        let rec = Recorder::start(episode_id, &target, robot.clone(), control_period_s).map_err(|e| e.to_string())?;
        Ok(Some(Box::new(rec) as Box<dyn gam_memory::EpisodeSubscriber>))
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

/// The components of `n` workers: embedded, one world and skill each on one session
/// (under `<namespace>/w<K>` when n > 1); external, one session per `--worker` group
/// (or the --connect/--namespace one for a single worker).
async fn workers(
    opts: &RunOptions,
    specs: &[WorkerSpec],
    n: usize,
    record_dir: Option<&Path>,
) -> Result<(Vec<Components>, Hosted)> {
    if let Some(url) = &opts.rerun_connect {
        gam_rerun::check_viewer(url)?;
    }
    let mut hosted = Hosted { _worlds: Vec::new(), _skills: Vec::new(), sessions: Vec::new() };
    let mut groups: Vec<(zenoh::Session, KeySpace)> = Vec::with_capacity(n);
    if opts.external {
        let specs = if specs.is_empty() {
            vec![WorkerSpec { namespace: opts.namespace.clone(), connect: opts.connect.clone() }]
        } else {
            specs.to_vec()
        };
        for spec in specs.iter().take(n) {
            let session = bus::open(&BusConfig { connect: spec.connect.clone(), ..BusConfig::default() })
                .await
                .with_context(|| format!("opening the zenoh session of worker namespace {}", spec.namespace))?;
            hosted.sessions.push(session.clone());
            groups.push((session, KeySpace::new(&spec.namespace)?));
        }
    } else {
        let session = bus::open(&BusConfig { connect: opts.connect.clone(), ..BusConfig::default() }).await?;
        hosted.sessions.push(session.clone());
        for k in 0..n {
            let ns = if n == 1 { opts.namespace.clone() } else { format!("{}/w{k}", opts.namespace) };
            let keys = KeySpace::new(&ns)?;
            hosted._worlds.push(WorldServer::start(&session, World::new(WorldConfig::panda()?), keys.clone()).await?);
            hosted._skills.push(super::serve::start_gam_skill(&session, &keys, &opts.skill).await?);
            groups.push((session.clone(), keys));
        }
    }
    let mut out = Vec::with_capacity(groups.len());
    for (session, keys) in groups {
        out.push(components(opts, &session, keys, record_dir).await?);
    }
    Ok((out, hosted))
}

/// One worker's components on `session` under `keys`.
async fn components(
    opts: &RunOptions,
    session: &zenoh::Session,
    keys: KeySpace,
    record_dir: Option<&Path>,
) -> Result<Components> {
    let ns = keys.namespace().to_owned();
    let world = WorldClient::new(session.clone(), keys.clone(), gam_core::wire::DEFAULT_CAMERA);
    world
        .wait_alive(std::time::Duration::from_secs(30))
        .await
        .with_context(|| format!("the world under {ns} is not alive"))?;
    let info = world.info_or_assumed(super::serve::INFO_TIMEOUT).await.context("asking the world for robot/info")?;
    let world = world.with_camera(info.camera_name());
    let skill = SkillClient::new(session.clone(), keys, "gam");
    skill
        .wait_alive(std::time::Duration::from_secs(30))
        .await
        .with_context(|| format!("the skill under {ns} is not alive"))?;
    let planner = gam_planners::builtin().build(&opts.planner, &PlannerEnv { world: world.clone() })?;
    let evaluator = gam_orchestrator::evaluator::builtin()
        .build(&opts.evaluator, &EvaluatorEnv { operator: std::sync::Arc::new(TerminalOperator) })?;
    Ok(Components {
        world,
        skill,
        tracker: gam_skills::components::tracker_service_name(&opts.skill.tracker).to_owned(),
        planner,
        evaluator,
        grounder_name: opts.skill.grounder.clone(),
        robot: gam_core::robot::RobotModel::panda()?,
        control_period_s: info.control_period_s,
        recording: recording(opts, record_dir, info.control_period_s)?,
    })
}

struct Printer;

impl Trace for Printer {
    #[allow(clippy::print_stdout)]
    fn line(&mut self, text: &str) {
        println!("  {text}");
    }
}

/// Trace lines go to the debug log while a progress bar shows the suite (each line
/// carries its worker's id, from the worker's span).
struct Quiet;

impl Trace for Quiet {
    fn line(&mut self, text: &str) {
        tracing::debug!("{text}");
    }
}

/// One bar for the whole eval: episodes done, elapsed, ETA, and what each worker runs.
struct Bar {
    bar: indicatif::ProgressBar,
    states: Vec<String>,
}

impl Bar {
    fn new(len: usize, workers: usize) -> Self {
        let bar = indicatif::ProgressBar::new(len as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} episodes, {elapsed} elapsed, ETA {eta} [{msg}]",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        Self { bar, states: vec!["starting".into(); workers] }
    }

    fn show(&self) {
        let msg: Vec<String> = self.states.iter().enumerate().map(|(k, s)| format!("w{k}: {s}")).collect();
        self.bar.set_message(msg.join(" | "));
    }
}

impl Progress for Bar {
    fn started(&mut self, worker: usize, label: &str) {
        if let Some(s) = self.states.get_mut(worker) {
            label.clone_into(s);
        }
        self.show();
    }

    fn finished(&mut self, _worker: Option<usize>, _line: &EpisodeLine) {
        self.bar.inc(1);
    }

    fn idle(&mut self, worker: usize) {
        if let Some(s) = self.states.get_mut(worker) {
            "done".clone_into(s);
        }
        self.show();
    }
}

#[allow(clippy::print_stdout)]
pub fn eval(mut args: EvalArgs) -> Result<()> {
    if let Some(dir) = &args.resume {
        args.out = dir.clone();
    }
    if args.workers > 1 && args.run.evaluator.starts_with("operator") {
        anyhow::bail!("--evaluator operator asks one person at this terminal: it runs with --workers 1 only");
    }
    let scenarios = load_scenarios(&args.scenarios)?;
    if !args.seeds.is_empty() {
        return eval_seeds(&scenarios, &args);
    }
    if !args.ablation {
        let (rep, n, wall_s) = eval_one(&scenarios, &args, &args.run, &args.out)?;
        println!("{}", report::render_markdown(&rep));
        println!(
            "eval: {n} episodes in {wall_s:.1} s wall, {:.2} episodes/s; results in {}",
            n as f64 / wall_s.max(1e-9),
            args.out.display()
        );
        return Ok(());
    }
    let mut runs = Vec::new();
    for (planner, grounder) in ABLATION {
        let mut run = args.run.clone();
        run.planner = planner.to_owned();
        run.skill.grounder = grounder.to_owned();
        let label = format!("{planner}+{grounder}");
        let out = args.out.join(&label);
        let (rep, n, wall_s) = eval_one(&scenarios, &args, &run, &out)?;
        println!("eval {label}: {n} episodes in {wall_s:.1} s wall; results in {}", out.display());
        runs.push((label, rep));
    }
    let text = report::render_side_by_side(&runs);
    let path = args.out.join("ablation.md");
    std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
    let svg_path = args.out.join("ablation.svg");
    std::fs::write(&svg_path, side_by_side_svg(&runs)?).with_context(|| format!("writing {}", svg_path.display()))?;
    println!("{text}");
    println!("ablation: side-by-side report in {} and {}", path.display(), svg_path.display());
    Ok(())
}

/// `--seeds`: the suite once per seed into OUT/seed-<S>/, the pooled report in OUT and
/// the per-seed side by side in OUT/seeds.md.
#[allow(clippy::print_stdout)]
fn eval_seeds(scenarios: &[Scenario], args: &EvalArgs) -> Result<()> {
    let mut runs = Vec::new();
    let mut pooled = Vec::new();
    for &seed in &args.seeds {
        let out = args.out.join(format!("seed-{seed}"));
        let one = EvalArgs { seed, seeds: Vec::new(), ..clone_eval_args(args) };
        let (rep, n, wall_s) = eval_one(scenarios, &one, &args.run, &out)?;
        println!("eval seed {seed}: {n} episodes in {wall_s:.1} s wall; results in {}", out.display());
        pooled.extend(RunDir::new(&out).read_episodes()?);
        runs.push((format!("seed-{seed}"), rep));
    }
    let meta = report::RunMeta {
        planner: gam_orchestrator::manifest::redact_spec(&args.run.planner),
        grounder: gam_orchestrator::manifest::redact_spec(&args.run.skill.grounder),
        tracker: gam_orchestrator::manifest::redact_spec(&args.run.skill.tracker),
        seed: args.seeds.first().copied().unwrap_or(0),
    };
    let order: Vec<String> = scenarios.iter().map(|s| s.name().to_owned()).collect();
    let rep = report::build_with_task_order(&pooled, &meta, &order);
    report::write_all(&rep, &args.out)?;
    let text = report::render_side_by_side(&runs);
    let path = args.out.join("seeds.md");
    std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
    println!("{}", report::render_markdown(&rep));
    println!("{text}");
    println!(
        "seeds {:?}: pooled report in {}, per seed in {}",
        args.seeds,
        args.out.join("report.md").display(),
        path.display()
    );
    Ok(())
}

fn clone_eval_args(a: &EvalArgs) -> EvalArgs {
    EvalArgs {
        scenarios: a.scenarios.clone(),
        run: a.run.clone(),
        trials_id: a.trials_id,
        trials_ood: a.trials_ood,
        seed: a.seed,
        out: a.out.clone(),
        ablation: a.ablation,
        record: a.record,
        workers: a.workers,
        worker: a.worker.clone(),
        shard: a.shard.clone(),
        resume: a.resume.clone(),
        seeds: a.seeds.clone(),
    }
}

/// What `run.json` records of an eval with `run`'s components.
fn manifest(
    scenarios: &[Scenario],
    args: &EvalArgs,
    run: &RunOptions,
    plan_episodes: usize,
    shard: Option<Shard>,
) -> RunManifest {
    use gam_orchestrator::manifest::{redact_spec, ScenarioRef, RUN_MANIFEST_VERSION};
    let k = &run.skill;
    let mut skill = vec![
        format!("head={}", redact_spec(&k.head)),
        format!("box_sigma_m={}", k.box_sigma_m),
        format!("n_exec={}", k.n_exec),
        format!("skill_seed={}", k.skill_seed),
    ];
    if let Some([x, y, z]) = k.box_offset_m {
        skill.insert(1, format!("box_offset_m={x},{y},{z}"));
    }
    RunManifest {
        v: RUN_MANIFEST_VERSION,
        gam_version: env!("CARGO_PKG_VERSION").to_owned(),
        git_revision: env!("GAM_GIT_REVISION").to_owned(),
        scenarios: scenarios
            .iter()
            .map(|s| ScenarioRef { name: s.name().to_owned(), source: s.source.clone(), sha256: s.sha256.clone() })
            .collect(),
        trials_id: args.trials_id,
        trials_ood: args.trials_ood,
        seed: args.seed,
        planner: redact_spec(&run.planner),
        grounder: redact_spec(&k.grounder),
        tracker: redact_spec(&k.tracker),
        evaluator: redact_spec(&run.evaluator),
        skill,
        world: if run.external { "external" } else { "embedded" }.to_owned(),
        record: args.record,
        plan_episodes,
        shard,
    }
}

/// Runs the planned episodes of `scenarios` (this shard's, those not yet finished when
/// resuming) with `run`'s components on `--workers` workers into `out`; returns the
/// report, the episodes run and the wall time.
fn eval_one(
    scenarios: &[Scenario],
    args: &EvalArgs,
    run: &RunOptions,
    out: &Path,
) -> Result<(report::Report, usize, f64)> {
    let shard = args.shard.as_deref().map(Shard::parse).transpose()?;
    let whole = suite::plan(scenarios, args.trials_id, args.trials_ood);
    let plan: Vec<_> =
        whole.iter().enumerate().filter(|(i, _)| shard.is_none_or(|s| s.contains(*i))).map(|(_, p)| *p).collect();
    let m = manifest(scenarios, args, run, whole.len(), shard);
    let specs: Vec<WorkerSpec> = args.worker.iter().map(|w| parse_worker(w)).collect::<Result<_>>()?;
    let n_workers = if run.external && !specs.is_empty() {
        if args.workers > 1 && args.workers as usize != specs.len() {
            anyhow::bail!(
                "--workers {} but {} --worker groups: give one --worker per worker",
                args.workers,
                specs.len()
            );
        }
        specs.len()
    } else if run.external && args.workers > 1 {
        anyhow::bail!(
            "--external with --workers {} needs {} --worker namespace=NS,connect=ENDPOINT options, one world and skill per worker",
            args.workers,
            args.workers
        );
    } else {
        args.workers as usize
    };
    let dir = RunDir::new(out);
    let ids: Vec<String> = plan.iter().map(|p| suite::planned_id(scenarios, p)).collect();
    let (mut writer, done) = if args.resume.is_some() {
        let recorded = RunManifest::read(out)?.with_context(|| {
            format!(
                "{}: no {}: not a run directory that `gam eval` started",
                out.display(),
                gam_orchestrator::manifest::RUN_JSON
            )
        })?;
        let diffs = recorded.differences(&m, &[]);
        if !diffs.is_empty() {
            anyhow::bail!(
                "{}: refusing to resume: the run was started with another configuration:\n  {}",
                out.join(gam_orchestrator::manifest::RUN_JSON).display(),
                diffs.join("\n  ")
            );
        }
        dir.resume(&ids)?
    } else {
        let w = dir.create()?;
        m.write(out)?;
        (w, Default::default())
    };
    let todo = ids.iter().filter(|id| !done.contains_key(*id)).count();
    if args.resume.is_some() {
        tracing::info!(kept = done.len(), to_run = todo, "resuming {}", out.display());
    }
    let n_workers = n_workers.min(todo).max(1);
    let started = Instant::now();
    let scenarios_arc: std::sync::Arc<[Scenario]> = scenarios.to_vec().into();
    let lines = super::runtime()?.block_on(async {
        let (workers, hosted) = workers(run, &specs, n_workers, args.record.then_some(out)).await?;
        let mut progress = Bar::new(plan.len(), workers.len());
        let suite_run = SuiteRun { scenarios: scenarios_arc, plan: &plan, seed: args.seed, done };
        let result = suite::run_suite(suite_run, workers, &mut writer, &|_| Box::new(Quiet), &mut progress).await;
        progress.bar.finish_and_clear();
        hosted.close().await?;
        let (lines, _) = result?;
        anyhow::Ok(lines)
    })?;
    let wall_s = started.elapsed().as_secs_f64();
    let rep = suite::write_suite_report(&lines, &m.meta(), scenarios, &writer)?;
    Ok((rep, todo, wall_s))
}

#[allow(clippy::print_stdout)]
pub fn run(args: RunArgs) -> Result<()> {
    let scenario = if Path::new(&args.scenario).exists() {
        gam_scenarios::load_file(Path::new(&args.scenario)).map_err(|e| anyhow::anyhow!("{e}"))?
    } else {
        let all = gam_scenarios::builtin().map_err(|e| anyhow::anyhow!("{e}"))?;
        let names: Vec<String> = all.iter().map(|s| s.name().to_owned()).collect();
        all.into_iter().find(|s| s.name() == args.scenario).with_context(|| {
            format!("no scenario file or built-in scenario `{}` (built-in: {})", args.scenario, names.join(", "))
        })?
    };
    let seed = scenario.trial_seed(args.seed, args.variant, args.trial);
    let trial = scenario.trial(args.variant, args.trial, seed).map_err(|e| anyhow::anyhow!("{e}"))?;
    println!(
        "{} ({} trial {}, seed {seed}): {}",
        scenario.name(),
        args.variant.as_str(),
        args.trial,
        trial.instruction
    );
    std::fs::create_dir_all(&args.out)?;
    super::runtime()?.block_on(async {
        let (mut all, hosted) = workers(&args.run, &[], 1, (!args.no_record).then_some(args.out.as_path())).await?;
        let mut c = all.pop().context("no components were started")?;
        let mut run = run_episode(&trial, &mut c, &mut Printer).await?;
        let rel = RunDir::new(&args.out).save_episode(&mut run)?;
        let done = run.line.steps.iter().filter(|s| s.completed).count();
        println!(
            "{done}/{} steps completed; episode record in {}",
            run.line.steps.len(),
            args.out.join(&rel).display()
        );
        let rrd = args.out.join(&rel).join(RECORDING_FILE);
        if rrd.exists() {
            println!("recording: {} (open with `rerun {}`, rerun 0.36)", rrd.display(), rrd.display());
        }
        std::fs::write(args.out.join("episode.json"), serde_json::to_string_pretty(&run.line)? + "\n")?;
        hosted.close().await?;
        anyhow::Ok(())
    })
}

#[allow(clippy::print_stdout)]
pub fn report_cmd(args: ReportArgs) -> Result<()> {
    if let Some(out) = &args.merge {
        let rep = gam_orchestrator::merge::merge_shards(out, &args.dirs)?;
        println!("{}", report::render_markdown(&rep));
        println!("merged {} shards into {}", args.dirs.len(), out.display());
        return Ok(());
    }
    let mut runs = Vec::new();
    for dir in &args.dirs {
        let rep = gam_orchestrator::merge::rebuild_report(dir)?;
        report::write_all(&rep, dir)?;
        let label =
            dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string());
        runs.push((label, rep));
    }
    if runs.len() == 1 {
        println!("{}", report::render_markdown(&runs[0].1));
    } else {
        let text = report::render_side_by_side(&runs);
        std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
        for (name, content) in [("report.md", text.clone()), ("report.svg", side_by_side_svg(&runs)?)] {
            let path = args.out.join(name);
            std::fs::write(&path, content).with_context(|| format!("writing {}", path.display()))?;
        }
        println!("{text}");
        println!(
            "side by side: {} and {}",
            args.out.join("report.md").display(),
            args.out.join("report.svg").display()
        );
    }
    Ok(())
}

#[derive(Debug, clap::Subcommand)]
pub enum ScenarioCmd {
    /// Print the JSON schema of scenario files.
    Schema,
    /// Validate scenario files.
    Check { files: Vec<PathBuf> },
}

#[allow(clippy::print_stdout)]
pub fn scenario(cmd: ScenarioCmd) -> Result<()> {
    match cmd {
        ScenarioCmd::Schema => println!("{}", gam_scenarios::json_schema()),
        ScenarioCmd::Check { files } => {
            let all = load_scenarios(&files)?;
            for s in all {
                println!(
                    "{}: ok ({} steps per trial)",
                    s.source,
                    s.trial(Variant::Id, 0, 0).map(|t| t.steps_total()).unwrap_or(0)
                );
            }
        }
    }
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct BenchRecordArgs {
    /// ID trials per task (the scenarios' counts when absent: the default suite).
    #[arg(long)]
    pub trials_id: Option<u32>,
    /// OOD trials per task (the scenarios' counts when absent).
    #[arg(long)]
    pub trials_ood: Option<u32>,
    /// Where the two runs go (`plain/`, `recorded/`).
    #[arg(long, default_value = "runs/bench-record")]
    pub out: PathBuf,
}

/// `gam bench record`: the default suite with and without `--record`, the wall time of
/// each and the overhead of recording (target: at most 20%).
#[allow(clippy::print_stdout)]
pub fn bench_record(args: BenchRecordArgs) -> Result<()> {
    use clap::Parser as _;
    let scenarios = load_scenarios(&[])?;
    #[derive(clap::Parser)]
    struct Defaults {
        #[command(flatten)]
        run: RunOptions,
    }
    let run = Defaults::try_parse_from(["gam"])?.run;
    let mut walls = Vec::new();
    for (label, record) in [("plain", false), ("recorded", true)] {
        let eval_args = EvalArgs {
            scenarios: Vec::new(),
            run: run.clone(),
            trials_id: args.trials_id,
            trials_ood: args.trials_ood,
            seed: 0,
            out: args.out.join(label),
            ablation: false,
            record,
            workers: 1,
            worker: Vec::new(),
            shard: None,
            resume: None,
            seeds: Vec::new(),
        };
        let (_, n, wall_s) = eval_one(&scenarios, &eval_args, &run, &eval_args.out)?;
        println!("{label}: {n} episodes in {wall_s:.1} s wall");
        walls.push((n, wall_s));
    }
    let mut bytes = 0u64;
    let mut files = 0usize;
    let episodes = args.out.join("recorded/episodes");
    for e in std::fs::read_dir(&episodes).with_context(|| format!("reading {}", episodes.display()))? {
        let f = e?.path().join(RECORDING_FILE);
        if let Ok(m) = std::fs::metadata(&f) {
            bytes += m.len();
            files += 1;
        }
    }
    let (n, plain_s) = walls[0];
    let recorded_s = walls[1].1;
    let overhead = (recorded_s / plain_s.max(1e-9) - 1.0) * 100.0;
    println!(
        "record: {n} episodes, {plain_s:.1} s without --record, {recorded_s:.1} s with: overhead {overhead:+.1}% (target <= 20%); {files} recordings, {:.1} MB in all, {:.2} MB per episode",
        bytes as f64 / 1e6,
        bytes as f64 / 1e6 / files.max(1) as f64
    );
    Ok(())
}
