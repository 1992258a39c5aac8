//! `gam bench record` and `gam bench eval-scaling`: whole evals, timed.

use std::path::PathBuf;

use anyhow::{Context, Result};
use gam_rerun::RECORDING_FILE;

use super::eval::{eval_one, eval_with, load_scenarios, EvalArgs};
use super::workers::Standin;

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
    let scenarios = load_scenarios(&[])?;
    let defaults = default_eval_args()?;
    let run = defaults.run.clone();
    let mut walls = Vec::new();
    for (label, record) in [("plain", false), ("recorded", true)] {
        let eval_args = EvalArgs {
            counts: super::eval::TrialCounts { trials_id: args.trials_id, trials_ood: args.trials_ood },
            out: args.out.join(label),
            record,
            ..defaults.clone()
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

#[derive(Debug, clap::Args)]
pub struct BenchEvalScalingArgs {
    /// ID trials per task.
    #[arg(long, default_value_t = 5)]
    pub trials_id: u32,
    /// OOD trials per task.
    #[arg(long, default_value_t = 3)]
    pub trials_ood: u32,
    /// Worker counts on the embedded defaults.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    pub embedded_workers: Vec<u32>,
    /// Worker counts with the stand-in planner.
    #[arg(long, value_delimiter = ',', default_value = "1,4,8")]
    pub standin_workers: Vec<u32>,
    /// How long the stand-in planner takes per selection, milliseconds.
    #[arg(long, default_value_t = 300)]
    pub delay_ms: u64,
    /// Where the runs go (`embedded-w<N>/`, `standin-w<N>/`).
    #[arg(long, default_value = "runs/bench-eval-scaling")]
    pub out: PathBuf,
}

/// `gam eval`'s options as they are when none is given.
fn default_eval_args() -> Result<EvalArgs> {
    use clap::Parser as _;
    #[derive(clap::Parser)]
    struct Defaults {
        #[command(flatten)]
        eval: EvalArgs,
    }
    Ok(Defaults::try_parse_from(["gam"])?.eval)
}

/// `gam bench eval-scaling`: episodes per second of the four built-in tasks for each
/// worker count, on the embedded defaults and with a planner that answers after a fixed
/// delay (the oracle behind `gam_planners::Delayed`, served over zenoh in each worker's
/// namespace); the speed-up over one worker; and whether every worker count wrote the
/// same report.json and episodes.jsonl; also the CPU-seconds per episode and the ceiling
/// they put on episodes/s with every core busy.
#[allow(clippy::print_stdout)]
pub fn bench_eval_scaling(args: BenchEvalScalingArgs) -> Result<()> {
    let defaults = default_eval_args()?;
    let scenarios = load_scenarios(&[])?;
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get);
    let standin = Standin {
        name: "standin".into(),
        spec: "oracle".into(),
        delay: std::time::Duration::from_millis(args.delay_ms),
    };
    let groups = [
        ("embedded", "embedded defaults (vision planner and grounder)", &args.embedded_workers, None, 1.7, 2),
        ("standin", "planner answering after a fixed delay", &args.standin_workers, Some(&standin), 6.0, 8),
    ];
    for (label, what, counts, standin, goal, goal_n) in groups {
        let mut run = defaults.run.clone();
        if let Some(st) = standin {
            run.planner = format!("zenoh={}", st.name);
        }
        let what = match standin {
            Some(st) => format!("{what} ({} ms, {} behind zenoh={})", st.delay.as_millis(), st.spec, st.name),
            None => what.to_owned(),
        };
        println!("eval-scaling, {what}:");
        let mut first: Option<(f64, Vec<u8>, Vec<u8>)> = None;
        let mut identical = true;
        for &n in counts.iter() {
            let out = args.out.join(format!("{label}-w{n}"));
            let eval_args = EvalArgs {
                run: run.clone(),
                counts: super::eval::TrialCounts { trials_id: Some(args.trials_id), trials_ood: Some(args.trials_ood) },
                out: out.clone(),
                workers: n,
                ..defaults.clone()
            };
            let cpu_before = cpu_time::ProcessTime::try_now().context("reading the process CPU time")?;
            let (_, episodes, wall_s) = eval_with(&scenarios, &eval_args, &run, &out, standin)?;
            let cpu_s = cpu_time::ProcessTime::try_now()
                .context("reading the process CPU time")?
                .as_duration()
                .saturating_sub(cpu_before.as_duration())
                .as_secs_f64();
            let cpu_per_episode_s = cpu_s / episodes.max(1) as f64;
            let rate = episodes as f64 / wall_s.max(1e-9);
            let files = (std::fs::read(out.join("report.json"))?, std::fs::read(out.join("episodes.jsonl"))?);
            let speedup = match &first {
                None => {
                    first = Some((rate, files.0, files.1));
                    1.0
                }
                Some((base, report, lines)) => {
                    identical &= *report == files.0 && *lines == files.1;
                    rate / base
                }
            };
            let target = if n == goal_n { format!(" (goal >= {goal:.1}x)") } else { String::new() };
            println!(
                "  N={n}: {episodes} episodes in {wall_s:.1} s, {rate:.2} episodes/s, {speedup:.2}x{target}; {cpu_per_episode_s:.2} CPU-s per episode"
            );
            if let Some((base, _, _)) = first.as_ref().filter(|_| n == counts[0]) {
                // What the CPU allows at any worker count: all cores busy on episodes.
                let ceiling = cores as f64 / cpu_per_episode_s.max(1e-9);
                println!(
                    "    CPU ceiling on {cores} cores at this CPU per episode: {ceiling:.2} episodes/s, {:.2}x of N={n}",
                    ceiling / base.max(1e-9)
                );
            }
        }
        println!(
            "  report.json and episodes.jsonl identical for N = {}: {}",
            counts.iter().map(u32::to_string).collect::<Vec<_>>().join(", "),
            if identical { "yes" } else { "NO" }
        );
    }
    Ok(())
}
