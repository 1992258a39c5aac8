//! `gam bench record`, `gam bench eval-scaling` and `gam bench soak`: whole evals, timed
//! or watched.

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
    let defaults = default_eval_args(&scenarios)?;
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

/// `gam eval`'s options as they are when none is given (the world too: `GAM_WORLD`, else
/// the default), for `scenarios` (the built-in tasks).
fn default_eval_args(scenarios: &[gam_scenarios::Scenario]) -> Result<EvalArgs> {
    use clap::Parser as _;
    #[derive(clap::Parser)]
    struct Defaults {
        #[command(flatten)]
        eval: EvalArgs,
    }
    let mut args = Defaults::try_parse_from(["gam"])?.eval;
    args.run.resolve_world(scenarios)?;
    Ok(args)
}

/// `gam bench eval-scaling`: episodes per second of the four built-in tasks for each
/// worker count, on the embedded defaults and with a planner that answers after a fixed
/// delay (the oracle behind `gam_planners::Delayed`, served over zenoh in each worker's
/// namespace); the speed-up over one worker; and whether every worker count wrote the
/// same report.json and episodes.jsonl; also the CPU-seconds per episode and the ceiling
/// they put on episodes/s with every core busy.
#[allow(clippy::print_stdout)]
pub fn bench_eval_scaling(args: BenchEvalScalingArgs) -> Result<()> {
    let scenarios = load_scenarios(&[])?;
    let defaults = default_eval_args(&scenarios)?;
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

#[derive(Debug, clap::Args)]
pub struct BenchSoakArgs {
    /// Episodes to run in all (whole rounds of the default suite, the last one cut short
    /// by its trial counts when needed).
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// Sample the process every this many episodes.
    #[arg(long, default_value_t = 50)]
    pub sample_every: usize,
    /// Where each round's run directory goes (`round-NNN/`, removed once read).
    #[arg(long, default_value = "runs/bench-soak")]
    pub out: PathBuf,
}

/// What the process holds at one moment (Linux: from `/proc/self`).
#[derive(Debug, Clone, Copy)]
struct ProcessSample {
    rss_kb: Option<u64>,
    /// The allocator's bytes in use and from the system (glibc).
    heap: Option<crate::memory::Heap>,
    fds: Option<usize>,
    sockets: Option<usize>,
    threads: Option<u64>,
}

impl ProcessSample {
    fn now() -> Self {
        let status = std::fs::read_to_string("/proc/self/status").ok();
        let field = |name: &str| -> Option<u64> {
            let line = status.as_deref()?.lines().find(|l| l.starts_with(name))?;
            line[name.len()..].split_whitespace().next()?.parse().ok()
        };
        let links: Option<Vec<String>> = std::fs::read_dir("/proc/self/fd").ok().map(|d| {
            d.filter_map(|e| e.ok())
                .filter_map(|e| std::fs::read_link(e.path()).ok())
                .map(|p| p.to_string_lossy().into_owned())
                .collect()
        });
        Self {
            rss_kb: field("VmRSS:"),
            heap: crate::memory::heap(),
            // Less the one `read_dir` itself holds open.
            fds: links.as_ref().map(|l| l.len().saturating_sub(1)),
            sockets: links.as_ref().map(|l| l.iter().filter(|p| p.starts_with("socket:")).count()),
            threads: field("Threads:"),
        }
    }
}

/// Lines of `episodes.jsonl` under `out`: the episodes this round has finished.
fn finished_in(out: &std::path::Path) -> usize {
    std::fs::read_to_string(out.join("episodes.jsonl")).map_or(0, |t| t.lines().count())
}

/// `gam bench soak`: the default suite again and again in one process (each round with
/// fresh embedded worlds, skills and sessions, as `gam eval` makes them), sampling the
/// process's resident memory, the allocator's heap, open file descriptors, sockets and
/// threads every `sample_every` episodes and after each round; the growth from the first
/// sample to the last (target: RSS under 10%), the highest sample, and every episode that
/// ended in an error.
#[allow(clippy::print_stdout)]
pub fn bench_soak(args: BenchSoakArgs) -> Result<()> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::{Arc, Mutex};
    anyhow::ensure!(args.episodes > 0 && args.sample_every > 0, "--episodes and --sample-every must be at least 1");
    let scenarios = load_scenarios(&[])?;
    let defaults = default_eval_args(&scenarios)?;
    let per_round = gam_orchestrator::suite::plan(&scenarios, None, None).len();
    anyhow::ensure!(per_round > 0, "the default suite has no episodes");
    let run = defaults.run.clone();
    // The sampler: every 100 ms, the episodes finished so far; a sample at each multiple.
    let before = Arc::new(AtomicUsize::new(0));
    let current: Arc<Mutex<Option<PathBuf>>> = Arc::default();
    let samples: Arc<Mutex<Vec<(usize, ProcessSample)>>> = Arc::default();
    let stop = Arc::new(AtomicBool::new(false));
    let sampler = {
        let (before, current, samples, stop) = (before.clone(), current.clone(), samples.clone(), stop.clone());
        let every = args.sample_every;
        std::thread::spawn(move || {
            let mut next = every;
            while !stop.load(Ordering::Relaxed) {
                let now = before.load(Ordering::Relaxed)
                    + current.lock().ok().and_then(|c| c.as_deref().map(finished_in)).unwrap_or(0);
                if now >= next {
                    if let Ok(mut s) = samples.lock() {
                        s.push((now, ProcessSample::now()));
                    }
                    next = (now / every + 1) * every;
                }
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        })
    };
    let started = std::time::Instant::now();
    let mut errors = Vec::new();
    let mut between: Vec<(usize, ProcessSample)> = Vec::new();
    let mut done = 0;
    let mut round = 0;
    let result = (|| -> Result<()> {
        while done < args.episodes {
            let out = args.out.join(format!("round-{round:03}"));
            let _ = std::fs::remove_dir_all(&out);
            let left = args.episodes - done;
            // A last round shorter than the suite: fewer trials per task and variant.
            let counts = if left >= per_round {
                super::eval::TrialCounts { trials_id: None, trials_ood: None }
            } else {
                let per_cell = u32::try_from(left.div_ceil(scenarios.len() * 2)).unwrap_or(u32::MAX).max(1);
                super::eval::TrialCounts { trials_id: Some(per_cell), trials_ood: Some(per_cell) }
            };
            let eval_args = EvalArgs { counts, out: out.clone(), ..defaults.clone() };
            if let Ok(mut c) = current.lock() {
                *c = Some(out.clone());
            }
            let (report, n, wall_s) = eval_one(&scenarios, &eval_args, &run, &out)?;
            let text = std::fs::read_to_string(out.join("episodes.jsonl"))
                .with_context(|| format!("reading {}", out.join("episodes.jsonl").display()))?;
            // Steps that ended because something broke (not because the task failed).
            for line in text.lines() {
                let v: serde_json::Value = serde_json::from_str(line).context("an episodes.jsonl line")?;
                for step in v["steps"].as_array().into_iter().flatten() {
                    if let Some(cause @ ("internal" | "lost" | "world-lost" | "skill-lost")) = step["cause"].as_str() {
                        errors.push(format!(
                            "round {round}: {} {} trial {}: {cause}",
                            v["task"], v["variant"], v["trial"]
                        ));
                    }
                }
            }
            before.fetch_add(n, Ordering::Relaxed);
            if let Ok(mut c) = current.lock() {
                *c = None;
            }
            done += n;
            let pct = |v: Option<f64>| v.map_or_else(|| "n/a".to_owned(), |v| format!("{:.1}%", v * 100.0));
            println!(
                "round {round}: {n} episodes in {wall_s:.1} s, step completion ID {} OOD {}; {done} episodes in all",
                pct(report.average.id),
                pct(report.average.ood)
            );
            std::fs::remove_dir_all(&out).with_context(|| format!("removing {}", out.display()))?;
            // Between rounds nothing is in flight and the round's components are closed:
            // what the process holds then is what it keeps, the same moment in every round.
            crate::memory::trim();
            between.push((done, ProcessSample::now()));
            round += 1;
        }
        Ok(())
    })();
    stop.store(true, Ordering::Relaxed);
    let _ = sampler.join();
    result?;
    let samples = samples.lock().map(|s| s.clone()).unwrap_or_default();
    let show = |v: Option<u64>| v.map_or_else(|| "n/a".to_owned(), |v| v.to_string());
    println!("soak: {done} episodes in {:.1} s, one process", started.elapsed().as_secs_f64());
    let mb = |b: u64| format!("{:.1}", b as f64 / (1024.0 * 1024.0));
    let rss_mb = |s: &ProcessSample| s.rss_kb.map_or_else(|| "n/a".to_owned(), |kb| mb(kb * 1024));
    let in_use_mb = |s: &ProcessSample| s.heap.map_or_else(|| "n/a".to_owned(), |h| mb(h.in_use_bytes));
    println!("| episodes | RSS MB | heap in use MB | heap from the system MB | open fds | sockets | threads |");
    println!("|---|---|---|---|---|---|---|");
    for (n, s) in &samples {
        println!(
            "| {n} | {} | {} | {} | {} | {} | {} |",
            rss_mb(s),
            in_use_mb(s),
            s.heap.map_or_else(|| "n/a".to_owned(), |h| mb(h.system_bytes)),
            show(s.fds.map(|v| v as u64)),
            show(s.sockets.map(|v| v as u64)),
            show(s.threads)
        );
    }
    if let (Some((n0, first)), Some((n1, last))) = (samples.first(), samples.last()) {
        if let (Some(a), Some(b)) = (first.rss_kb, last.rss_kb) {
            let growth = (b as f64 / a.max(1) as f64 - 1.0) * 100.0;
            println!("RSS from episode {n0} to {n1}: {growth:+.1}% (target: under 10%)");
            // The last sample may fall between rounds, when a round's threads and buffers
            // are gone: the highest one says what a round holds at worst.
            if let Some((n_max, kb_max)) =
                samples.iter().filter_map(|(n, s)| s.rss_kb.map(|kb| (*n, kb))).max_by_key(|(_, kb)| *kb)
            {
                let over = (kb_max as f64 / a.max(1) as f64 - 1.0) * 100.0;
                println!("highest RSS: {} MB at episode {n_max}, {over:+.1}% over episode {n0}", mb(kb_max * 1024));
            }
        }
        if let (Some(h0), Some(h1)) = (first.heap, last.heap) {
            let growth = (h1.in_use_bytes as f64 / h0.in_use_bytes.max(1) as f64 - 1.0) * 100.0;
            println!(
                "heap in use from episode {n0} to {n1}: {} -> {} MB ({growth:+.1}%): what is live; RSS above it is memory the allocator keeps",
                mb(h0.in_use_bytes),
                mb(h1.in_use_bytes)
            );
        }
        println!(
            "open fds from episode {n0} to {n1}: {} -> {}; sockets {} -> {}",
            show(first.fds.map(|v| v as u64)),
            show(last.fds.map(|v| v as u64)),
            show(first.sockets.map(|v| v as u64)),
            show(last.sockets.map(|v| v as u64))
        );
    }
    println!("after each round (no episode in flight, its components closed, freed pages given back):");
    println!("| episodes | RSS MB | heap in use MB | threads |");
    println!("|---|---|---|---|");
    for (n, s) in &between {
        println!("| {n} | {} | {} | {} |", rss_mb(s), in_use_mb(s), show(s.threads));
    }
    if let (Some((n0, Some(a))), Some((n1, Some(b)))) =
        (between.first().map(|(n, s)| (n, s.rss_kb)), between.last().map(|(n, s)| (n, s.rss_kb)))
    {
        let growth = (b as f64 / a.max(1) as f64 - 1.0) * 100.0;
        println!("RSS between rounds, after episode {n0} to after episode {n1}: {growth:+.1}%");
    }
    println!("steps that ended `internal` or `lost` (something broke): {}", errors.len());
    for e in errors.iter().take(20) {
        println!("  {e}");
    }
    Ok(())
}
