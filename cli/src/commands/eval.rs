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
use gam_orchestrator::report;
use gam_orchestrator::run_dir::RunDir;
use gam_orchestrator::suite::{self, Progress};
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
    /// Run directories (each with episodes.jsonl); each gets its reports rebuilt.
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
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

struct Hosted {
    _world: Option<WorldServer>,
    _skill: Option<(gam_bus::skill::SkillServer, Option<gam_bus::tracker::TrackerServer>)>,
    session: zenoh::Session,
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

async fn components(opts: &RunOptions, record_dir: Option<&Path>) -> Result<(Components, Hosted)> {
    if let Some(url) = &opts.rerun_connect {
        gam_rerun::check_viewer(url)?;
    }
    let keys = KeySpace::new(&opts.namespace)?;
    let (session, world_server, skill_server) = if opts.external {
        let cfg = BusConfig { connect: opts.connect.clone(), ..BusConfig::default() };
        (bus::open(&cfg).await?, None, None)
    } else {
        let session = bus::open(&BusConfig { connect: opts.connect.clone(), ..BusConfig::default() }).await?;
        let world = WorldServer::start(&session, World::new(WorldConfig::panda()?), keys.clone()).await?;
        let skill = super::serve::start_gam_skill(&session, &keys, &opts.skill).await?;
        (session, Some(world), Some(skill))
    };
    let world = WorldClient::new(session.clone(), keys.clone(), gam_core::wire::DEFAULT_CAMERA);
    world.wait_alive(std::time::Duration::from_secs(30)).await.context("the world is not alive")?;
    let info = world.info_or_assumed(super::serve::INFO_TIMEOUT).await.context("asking the world for robot/info")?;
    let world = world.with_camera(info.camera_name());
    let skill = SkillClient::new(session.clone(), keys, "gam");
    skill.wait_alive(std::time::Duration::from_secs(30)).await.context("the skill is not alive")?;
    let planner = gam_planners::builtin().build(&opts.planner, &PlannerEnv { world: world.clone() })?;
    let evaluator = gam_orchestrator::evaluator::builtin()
        .build(&opts.evaluator, &EvaluatorEnv { operator: std::sync::Arc::new(TerminalOperator) })?;
    Ok((
        Components {
            world,
            skill,
            tracker: gam_skills::components::tracker_service_name(&opts.skill.tracker).to_owned(),
            planner,
            evaluator,
            grounder_name: opts.skill.grounder.clone(),
            robot: gam_core::robot::RobotModel::panda()?,
            control_period_s: info.control_period_s,
            recording: recording(opts, record_dir, info.control_period_s)?,
        },
        Hosted { _world: world_server, _skill: skill_server, session },
    ))
}

struct Printer;

impl Trace for Printer {
    #[allow(clippy::print_stdout)]
    fn line(&mut self, text: &str) {
        println!("  {text}");
    }
}

/// Trace lines go to the debug log while a progress bar shows the suite.
struct Quiet;

impl Trace for Quiet {
    fn line(&mut self, text: &str) {
        tracing::debug!("{text}");
    }
}

struct Bar(indicatif::ProgressBar);

impl Progress for Bar {
    fn started(&mut self, label: &str) {
        self.0.set_message(label.to_owned());
    }

    fn finished(&mut self, _line: &EpisodeLine) {
        self.0.inc(1);
    }
}

#[allow(clippy::print_stdout)]
pub fn eval(args: EvalArgs) -> Result<()> {
    let scenarios = load_scenarios(&args.scenarios)?;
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

/// Runs every trial of `scenarios` with `run`'s components into `out`; returns the
/// report, the episode count and the wall time.
fn eval_one(
    scenarios: &[Scenario],
    args: &EvalArgs,
    run: &RunOptions,
    out: &Path,
) -> Result<(report::Report, usize, f64)> {
    let plan = suite::plan(scenarios, args.trials_id, args.trials_ood);
    let mut writer = RunDir::new(out).create()?;
    let started = Instant::now();
    let lines = super::runtime()?.block_on(async {
        let (mut c, hosted) = components(run, args.record.then_some(out)).await?;
        let bar = indicatif::ProgressBar::new(plan.len() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} episodes, {elapsed} [{msg}]")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let mut progress = Bar(bar.clone());
        let lines =
            suite::run_suite(scenarios, &plan, args.seed, &mut c, &mut writer, &mut Quiet, &mut progress).await?;
        bar.finish_and_clear();
        hosted.session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        anyhow::Ok(lines)
    })?;
    let wall_s = started.elapsed().as_secs_f64();
    let meta = report::RunMeta {
        planner: run.planner.clone(),
        grounder: run.skill.grounder.clone(),
        tracker: run.skill.tracker.clone(),
        seed: args.seed,
    };
    let rep = suite::write_suite_report(&lines, &meta, scenarios, &writer)?;
    Ok((rep, lines.len(), wall_s))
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
        let (mut c, hosted) = components(&args.run, (!args.no_record).then_some(args.out.as_path())).await?;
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
        hosted.session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        anyhow::Ok(())
    })
}

#[allow(clippy::print_stdout)]
pub fn report_cmd(args: ReportArgs) -> Result<()> {
    let mut runs = Vec::new();
    for dir in &args.dirs {
        let lines = RunDir::new(dir).read_episodes()?;
        let rep = report::build(&lines, &report::RunMeta::default());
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
