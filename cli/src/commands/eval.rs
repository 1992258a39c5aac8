//! `gam eval`, `gam run`, `gam report`, `gam scenario`: scenarios on the embedded world
//! and skill (or on components reached over zenoh), step-completion reports.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use gam_orchestrator::episode::EpisodeLine;
use gam_orchestrator::executor::{run_episode, Trace};
use gam_orchestrator::manifest::{RunManifest, Shard};
use gam_orchestrator::report;
use gam_orchestrator::run_dir::RunDir;
use gam_orchestrator::suite::{self, Progress, SuiteRun};
use gam_rerun::RECORDING_FILE;
use gam_scenarios::{Scenario, Variant};

pub use super::workers::RunOptions;
use super::workers::{parse_worker, read_workers_file, workers, RunDirs, Standin, WorkerSpec};

#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Scenario files or directories; the four paper scenarios when none.
    pub scenarios: Vec<PathBuf>,
    #[command(flatten)]
    pub run: RunOptions,
    #[command(flatten)]
    pub counts: TrialCounts,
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
    /// With --external: the world and skill groups of the workers from a TOML file, one
    /// `[[worker]]` table each (`namespace = "lab/arm1"`, `connect = ["tcp/HOST:7447"]`),
    /// before any --worker.
    #[arg(long, value_name = "FILE")]
    pub workers_file: Option<PathBuf>,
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

/// How many trials per task `gam eval` and `gam scenario trials` take.
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct TrialCounts {
    /// ID trials per task (the scenario's count when absent).
    #[arg(long)]
    pub trials_id: Option<u32>,
    /// OOD trials per task (the scenario's count when absent).
    #[arg(long)]
    pub trials_ood: Option<u32>,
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
        // The episode's frames are freed: give their pages back (see `memory.rs`).
        crate::memory::trim();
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
        anyhow::bail!(
            "--evaluator {} asks one person (at this terminal, or on one page): it runs with --workers 1 only",
            args.run.evaluator
        );
    }
    let scenarios = load_scenarios(&args.scenarios)?;
    args.run.resolve_world(&scenarios)?;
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
        let one = EvalArgs { seed, seeds: Vec::new(), ..args.clone() };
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
        trials_id: args.counts.trials_id,
        trials_ood: args.counts.trials_ood,
        seed: args.seed,
        planner: redact_spec(&run.planner),
        grounder: redact_spec(&k.grounder),
        tracker: redact_spec(&k.tracker),
        evaluator: redact_spec(&run.evaluator),
        skill,
        world: match (run.external, run.world) {
            (true, _) => "external",
            (false, gam_sim::world::WorldKind::Kinematic) => "embedded",
            (false, gam_sim::world::WorldKind::Physics) => "embedded-physics",
        }
        .to_owned(),
        record: args.record,
        plan_episodes,
        shard,
    }
}

/// Runs the planned episodes of `scenarios` (this shard's, those not yet finished when
/// resuming) with `run`'s components on `--workers` workers into `out`; returns the
/// report, the episodes run and the wall time.
pub(crate) fn eval_one(
    scenarios: &[Scenario],
    args: &EvalArgs,
    run: &RunOptions,
    out: &Path,
) -> Result<(report::Report, usize, f64)> {
    eval_with(scenarios, args, run, out, None)
}

/// [`eval_one`], with a stand-in planner hosted in each embedded worker's namespace.
pub(crate) fn eval_with(
    scenarios: &[Scenario],
    args: &EvalArgs,
    run: &RunOptions,
    out: &Path,
    standin: Option<&Standin>,
) -> Result<(report::Report, usize, f64)> {
    let shard = args.shard.as_deref().map(Shard::parse).transpose()?;
    let whole = suite::plan(scenarios, args.counts.trials_id, args.counts.trials_ood);
    let plan: Vec<_> =
        whole.iter().enumerate().filter(|(i, _)| shard.is_none_or(|s| s.contains(*i))).map(|(_, p)| *p).collect();
    let m = manifest(scenarios, args, run, whole.len(), shard);
    let mut specs: Vec<WorkerSpec> = match &args.workers_file {
        Some(f) => read_workers_file(f)?,
        None => Vec::new(),
    };
    for w in &args.worker {
        specs.push(parse_worker(w)?);
    }
    let n_workers = if run.external && !specs.is_empty() {
        if args.workers > 1 && args.workers as usize != specs.len() {
            anyhow::bail!(
                "--workers {} but {} --worker groups: give one group (--worker, or [[worker]] in --workers-file) per worker",
                args.workers,
                specs.len()
            );
        }
        specs.len()
    } else if run.external && args.workers > 1 {
        anyhow::bail!(
            "--external with --workers {} needs {} world and skill groups, one per worker: --worker namespace=NS,connect=ENDPOINT or [[worker]] tables in --workers-file",
            args.workers,
            args.workers
        );
    } else {
        args.workers as usize
    };
    if n_workers > 1 && run.planner.strip_prefix("zenoh=").is_some_and(|key| key.contains('/')) {
        anyhow::bail!(
            "--planner {} with --workers {n_workers}: a served planner answers one episode at a time; use a bare name (zenoh=NAME, resolved in each worker's namespace) and serve one per worker",
            run.planner
        );
    }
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
        let (workers, hosted) =
            workers(run, &specs, n_workers, RunDirs { out: Some(out), record: args.record.then_some(out) }, standin)
                .await?;
        let mut progress = Bar::new(plan.len(), workers.len());
        let recovery = hosted.recovery(run);
        let suite_run = SuiteRun { scenarios: scenarios_arc, plan: &plan, seed: args.seed, done, recovery };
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
pub fn run(mut args: RunArgs) -> Result<()> {
    let scenario = if Path::new(&args.scenario).exists() {
        gam_scenarios::load_file(Path::new(&args.scenario)).map_err(|e| anyhow::anyhow!("{e}"))?
    } else {
        let all = gam_scenarios::builtin().map_err(|e| anyhow::anyhow!("{e}"))?;
        let names: Vec<String> = all.iter().map(|s| s.name().to_owned()).collect();
        all.into_iter().find(|s| s.name() == args.scenario).with_context(|| {
            format!("no scenario file or built-in scenario `{}` (built-in: {})", args.scenario, names.join(", "))
        })?
    };
    args.run.resolve_world(std::slice::from_ref(&scenario))?;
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
        let (mut all, hosted) = workers(
            &args.run,
            &[],
            1,
            RunDirs { out: Some(&args.out), record: (!args.no_record).then_some(&args.out) },
            None,
        )
        .await?;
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
    /// Print the trials `gam eval` would run, one JSON object per line: the scene to
    /// reset, the events, the steps with their success predicates.
    Trials(TrialsArgs),
}

#[derive(Debug, clap::Args)]
pub struct TrialsArgs {
    /// Scenario files or directories; the four paper scenarios when none.
    pub scenarios: Vec<PathBuf>,
    /// Only these tasks (repeatable; by scenario name).
    #[arg(long = "task", value_name = "NAME")]
    pub tasks: Vec<String>,
    /// Only this split (`id` or `ood`); both when absent.
    #[arg(long, value_parser = parse_variant)]
    pub split: Option<Variant>,
    #[command(flatten)]
    pub counts: TrialCounts,
    /// The run seed, as for `gam eval --seed`: the same seed gives the same trials.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// The trials of `args` with their episode ids, in `gam eval`'s order (its plan): task by
/// task, ID before OOD.
pub fn trials(args: &TrialsArgs) -> Result<Vec<(String, gam_scenarios::Trial)>> {
    let all = load_scenarios(&args.scenarios)?;
    for t in &args.tasks {
        if !all.iter().any(|s| s.name() == t) {
            let names: Vec<&str> = all.iter().map(Scenario::name).collect();
            anyhow::bail!("--task {t}: no such scenario (have: {})", names.join(", "));
        }
    }
    let chosen: Vec<Scenario> =
        all.into_iter().filter(|s| args.tasks.is_empty() || args.tasks.iter().any(|t| t == s.name())).collect();
    let mut out = Vec::new();
    for p in suite::plan(&chosen, args.counts.trials_id, args.counts.trials_ood) {
        if args.split.is_some_and(|v| v != p.variant) {
            continue;
        }
        let s = &chosen[p.scenario];
        let trial = s
            .trial(p.variant, p.trial, s.trial_seed(args.seed, p.variant, p.trial))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        out.push((suite::planned_id(&chosen, &p), trial));
    }
    Ok(out)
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
        ScenarioCmd::Trials(args) => {
            for (episode, trial) in trials(&args)? {
                let mut v = serde_json::to_value(&trial)?;
                if let Some(o) = v.as_object_mut() {
                    o.insert("episode".into(), episode.into());
                }
                println!("{}", serde_json::to_string(&v)?);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn args(tasks: &[&str], split: Option<Variant>) -> TrialsArgs {
        TrialsArgs {
            scenarios: Vec::new(),
            tasks: tasks.iter().map(|t| t.to_string()).collect(),
            split,
            counts: TrialCounts { trials_id: Some(2), trials_ood: Some(1) },
            seed: 3,
        }
    }

    #[test]
    fn trials_are_the_ones_eval_runs_in_its_order() {
        let all = trials(&args(&["uncover_rgb", "restore_layout"], None)).unwrap();
        let got: Vec<(String, Variant, u32)> = all.iter().map(|(_, t)| (t.task.clone(), t.variant, t.trial)).collect();
        // The scenarios' own order (built-in order), ID before OOD.
        let names: Vec<String> = gam_scenarios::builtin()
            .unwrap()
            .iter()
            .map(|s| s.name().to_owned())
            .filter(|n| n == "uncover_rgb" || n == "restore_layout")
            .collect();
        let mut want = Vec::new();
        for n in &names {
            want.extend([(n.clone(), Variant::Id, 0), (n.clone(), Variant::Id, 1), (n.clone(), Variant::Ood, 0)]);
        }
        assert_eq!(got, want);
        let s = gam_scenarios::builtin().unwrap().into_iter().find(|s| s.name() == "restore_layout").unwrap();
        let (id, t) = all.iter().find(|(_, t)| t.task == "restore_layout" && t.variant == Variant::Ood).unwrap();
        assert_eq!(id, "restore_layout_ood_000");
        assert_eq!(t.seed, s.trial_seed(3, Variant::Ood, 0));
        assert_eq!(*t, s.trial(Variant::Ood, 0, t.seed).unwrap());
        let ood = trials(&args(&["restore_layout"], Some(Variant::Ood))).unwrap();
        assert_eq!(ood.len(), 1);
    }

    #[test]
    fn an_unknown_task_is_named_with_the_known_ones() {
        let e = trials(&args(&["restore_layuot"], None)).unwrap_err().to_string();
        assert!(e.contains("--task restore_layuot") && e.contains("restore_layout"), "{e}");
    }
}
