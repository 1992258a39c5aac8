//! Step-completion reports (DESIGN.md §8): this module owns reading `episodes.jsonl`,
//! aggregating its lines into a [`Report`] (per-task ID/OOD step completion with Wilson 95%
//! intervals, retention, per-step rates, failure causes, suite averages), and writing it as
//! `report.json`, `report.md` and `report.csv`; plus the side-by-side markdown of several
//! runs for `gam report DIR DIR...`.
//!
//! Reports are deterministic: the same episodes, in any order of lines, give the same bytes.
//! Everything is sorted and there are no wall-clock times. Because the order of lines in
//! `episodes.jsonl` depends on worker scheduling, [`build`] orders tasks by name; a caller
//! that knows the suite's order (the eval runner) passes it to [`build_with_task_order`].

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::episode::{EpisodeLine, StepCause, Variant, EPISODE_LINE_VERSION};

/// Version of the `report.json` format.
pub const REPORT_VERSION: u32 = 1;

/// The z value of a two-sided 95% normal interval.
pub const Z95: f64 = 1.959964;

/// The cause key of a failed step whose line carries no cause.
pub const UNKNOWN_CAUSE: &str = "unknown";

/// The component name a report shows when its episodes disagree.
pub const MIXED: &str = "mixed";

/// Errors of reading episodes and writing reports.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A line (or a whole `report.json`, line 0) could not be parsed.
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number; 0 when the whole file is one document.
        line: usize,
        /// The parser's message.
        message: String,
    },
    /// The report could not be serialized (not expected to happen).
    #[error("serializing the report: {message}")]
    Serialize {
        /// The serializer's message.
        message: String,
    },
}

/// What the run was: the components and the run seed, as the runner or the command line knows
/// them. An empty component name is filled in from the episodes.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunMeta {
    /// The planner's name.
    pub planner: String,
    /// The grounder's name.
    pub grounder: String,
    /// The tracker's name.
    pub tracker: String,
    /// The run seed.
    pub seed: u64,
}

/// The content of `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// [`REPORT_VERSION`].
    pub v: u32,
    /// The planner, or [`MIXED`] when the episodes disagree.
    pub planner: String,
    /// The grounder, or [`MIXED`] when the episodes disagree.
    pub grounder: String,
    /// The tracker, or [`MIXED`] when the episodes disagree.
    pub tracker: String,
    /// The run seed.
    pub seed: u64,
    /// One entry per task.
    pub tasks: Vec<TaskReport>,
    /// Means of the per-task rates.
    pub average: Average,
    /// Every episode, ordered by task (as `tasks`), variant (ID first), trial.
    pub episodes: Vec<EpisodeSummary>,
    /// Failed steps per cause over all tasks and variants.
    pub causes_total: BTreeMap<String, u64>,
}

/// One task of a report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskReport {
    /// The scenario's name.
    pub task: String,
    /// The most steps any of the task's episodes has.
    pub steps_per_trial: u64,
    /// In-distribution trials; `None` when there were none.
    pub id: Option<VariantStats>,
    /// Out-of-distribution trials; `None` when there were none.
    pub ood: Option<VariantStats>,
    /// OOD step completion / ID step completion; `None` when a variant is missing or ID is 0.
    pub retention: Option<f64>,
    /// Completion rate of each step, in step order.
    pub per_step: Vec<StepRate>,
    /// Failed steps per cause and variant.
    pub causes: VariantCauses,
}

/// Step completion of one (task, variant).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VariantStats {
    /// Episodes.
    pub trials: u64,
    /// Scored steps over all trials.
    pub steps_total: u64,
    /// Completed steps over all trials.
    pub steps_completed: u64,
    /// `steps_completed / steps_total`, in [0, 1].
    pub step_completion: f64,
    /// Wilson 95% interval of `step_completion`.
    pub ci95: [f64; 2],
}

/// Completion rate of one step across a variant's trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRate {
    /// The step's id.
    pub id: String,
    /// Rate over the ID trials that scored this step; `None` when none did.
    pub id_rate: Option<f64>,
    /// Rate over the OOD trials that scored this step; `None` when none did.
    pub ood_rate: Option<f64>,
}

/// Failed-step counts per cause (keys sorted), for each variant.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VariantCauses {
    /// In-distribution trials.
    pub id: BTreeMap<String, u64>,
    /// Out-of-distribution trials.
    pub ood: BTreeMap<String, u64>,
}

/// Suite averages: means over tasks of the per-task rates; a task missing a variant is left
/// out of that variant's mean.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Average {
    /// Mean ID step completion; `None` when no task has ID trials.
    pub id: Option<f64>,
    /// Mean OOD step completion; `None` when no task has OOD trials.
    pub ood: Option<f64>,
    /// `ood / id` of the averages; `None` when either is missing or `id` is 0.
    pub retention: Option<f64>,
}

/// One episode, as the report lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// The scenario's name.
    pub task: String,
    /// ID or OOD.
    pub variant: Variant,
    /// 0-based trial index within (task, variant).
    pub trial: u32,
    /// The episode's seed.
    pub seed: u64,
    /// The scored steps.
    pub steps: Vec<StepSummary>,
}

/// One scored step of an [`EpisodeSummary`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepSummary {
    /// The step's id.
    pub id: String,
    /// Whether the step was completed.
    pub completed: bool,
    /// Why not, when not completed.
    pub cause: Option<StepCause>,
}

/// Reads `episodes.jsonl`: one [`EpisodeLine`] per line; blank lines are ignored.
///
/// A malformed line is an error naming the file and line. The one exception is a last line
/// without a trailing newline that does not parse: a run killed mid-write leaves that, so it
/// is skipped with a warning and every complete line is kept.
pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeLine>, ReportError> {
    let bytes = std::fs::read(path).map_err(|source| ReportError::Io { path: path.to_path_buf(), source })?;
    parse_episodes(&bytes, path)
}

fn parse_episodes(bytes: &[u8], path: &Path) -> Result<Vec<EpisodeLine>, ReportError> {
    let unterminated_tail = !bytes.is_empty() && !bytes.ends_with(b"\n");
    let segments: Vec<&[u8]> = bytes.split(|&b| b == b'\n').collect();
    let last = segments.len().saturating_sub(1);
    let mut episodes = Vec::new();
    for (index, segment) in segments.iter().enumerate() {
        let line = index + 1;
        let parsed = std::str::from_utf8(segment).map_err(|e| e.to_string()).and_then(|text| {
            let text = text.trim();
            if text.is_empty() {
                Ok(None)
            } else {
                serde_json::from_str::<EpisodeLine>(text).map(Some).map_err(|e| e.to_string())
            }
        });
        match parsed {
            Ok(Some(episode)) => {
                if episode.v > EPISODE_LINE_VERSION {
                    tracing::warn!(
                        file = %path.display(),
                        line,
                        v = episode.v,
                        "episode line has a newer format version than this build knows"
                    );
                }
                episodes.push(episode);
            }
            Ok(None) => {}
            Err(message) if index == last && unterminated_tail => {
                tracing::warn!(
                    file = %path.display(),
                    line,
                    error = %message,
                    "skipping a truncated last line (the run was probably killed mid-write)"
                );
            }
            Err(message) => return Err(ReportError::Parse { path: path.to_path_buf(), line, message }),
        }
    }
    Ok(episodes)
}

/// Reads a `report.json` written by [`write_all`].
pub fn read_report(path: &Path) -> Result<Report, ReportError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReportError::Io { path: path.to_path_buf(), source })?;
    serde_json::from_str(&text).map_err(|e| ReportError::Parse {
        path: path.to_path_buf(),
        line: e.line(),
        message: e.to_string(),
    })
}

/// Wilson score interval (z = [`Z95`]) of `successes / total`; `[0, 1]` when `total` is 0.
pub fn wilson_ci95(successes: u64, total: u64) -> [f64; 2] {
    if total == 0 {
        return [0.0, 1.0];
    }
    let successes = successes.min(total);
    let n = total as f64;
    let p = successes as f64 / n;
    let z2 = Z95 * Z95;
    let denominator = 1.0 + z2 / n;
    let center = (p + z2 / (2.0 * n)) / denominator;
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denominator;
    let lo = if successes == 0 { 0.0 } else { (center - half).max(0.0) };
    let hi = if successes == total { 1.0 } else { (center + half).min(1.0) };
    [lo, hi]
}

/// Builds the report of a run from its episodes, tasks ordered by name.
///
/// The component names come from `meta`; where the episodes disagree on one, the report says
/// [`MIXED`]; where `meta` leaves one empty, the episodes' name is used.
pub fn build(episodes: &[EpisodeLine], meta: &RunMeta) -> Report {
    build_with_task_order(episodes, meta, &[])
}

/// As [`build`], but tasks named in `task_order` come first, in that order (the suite's order,
/// as in the paper's table); the other tasks follow by name. Names not in the episodes are
/// ignored.
pub fn build_with_task_order(episodes: &[EpisodeLine], meta: &RunMeta, task_order: &[String]) -> Report {
    let mut sorted: Vec<&EpisodeLine> = episodes.iter().collect();
    // A total order on the lines' content, so that duplicates sort the same whatever the input.
    sorted.sort_by_cached_key(|e| {
        (e.task.clone(), e.variant, e.trial, e.seed, serde_json::to_string(e).unwrap_or_default())
    });

    let mut task_names: Vec<String> = Vec::new();
    for name in task_order {
        if !task_names.contains(name) && sorted.iter().any(|e| &e.task == name) {
            task_names.push(name.clone());
        }
    }
    let rest: BTreeSet<&String> = sorted.iter().map(|e| &e.task).filter(|t| !task_names.contains(t)).collect();
    task_names.extend(rest.into_iter().cloned());

    let mut tasks = Vec::with_capacity(task_names.len());
    let mut summaries = Vec::with_capacity(sorted.len());
    let mut causes_total: BTreeMap<String, u64> = BTreeMap::new();
    for name in &task_names {
        let of_task: Vec<&EpisodeLine> = sorted.iter().copied().filter(|e| &e.task == name).collect();
        warn_duplicates(&of_task);
        let task = task_report(name, &of_task);
        for map in [&task.causes.id, &task.causes.ood] {
            for (cause, count) in map {
                *causes_total.entry(cause.clone()).or_default() += count;
            }
        }
        summaries.extend(of_task.iter().map(|e| summarize(e)));
        tasks.push(task);
    }

    let average = average(&tasks);
    Report {
        v: REPORT_VERSION,
        planner: component(&meta.planner, episodes.iter().map(|e| e.planner.as_str())),
        grounder: component(&meta.grounder, episodes.iter().map(|e| e.grounder.as_str())),
        tracker: component(&meta.tracker, episodes.iter().map(|e| e.tracker.as_str())),
        seed: meta.seed,
        tasks,
        average,
        episodes: summaries,
        causes_total,
    }
}

fn component<'a>(meta: &str, names: impl Iterator<Item = &'a str>) -> String {
    let distinct: BTreeSet<&str> = names.collect();
    if distinct.len() > 1 {
        return MIXED.to_string();
    }
    match (meta.is_empty(), distinct.into_iter().next()) {
        (true, Some(name)) => name.to_string(),
        _ => meta.to_string(),
    }
}

fn warn_duplicates(of_task: &[&EpisodeLine]) {
    for pair in of_task.windows(2) {
        if let [a, b] = pair {
            if a.variant == b.variant && a.trial == b.trial {
                tracing::warn!(
                    task = %a.task,
                    variant = a.variant.as_str(),
                    trial = a.trial,
                    "episodes.jsonl holds this trial more than once; every line is counted"
                );
            }
        }
    }
}

fn summarize(e: &EpisodeLine) -> EpisodeSummary {
    EpisodeSummary {
        task: e.task.clone(),
        variant: e.variant,
        trial: e.trial,
        seed: e.seed,
        steps: e
            .steps
            .iter()
            .map(|s| StepSummary { id: s.id.clone(), completed: s.completed, cause: s.cause })
            .collect(),
    }
}

/// Counts of one (task, variant) while aggregating.
#[derive(Debug, Default)]
struct Tally {
    trials: u64,
    steps_total: u64,
    steps_completed: u64,
    /// step id -> (completed, scored).
    per_step: BTreeMap<String, (u64, u64)>,
    causes: BTreeMap<String, u64>,
}

impl Tally {
    fn add(&mut self, e: &EpisodeLine) {
        self.trials += 1;
        for step in &e.steps {
            self.steps_total += 1;
            let entry = self.per_step.entry(step.id.clone()).or_default();
            entry.1 += 1;
            if step.completed {
                self.steps_completed += 1;
                entry.0 += 1;
            } else {
                let cause = step.cause.map_or(UNKNOWN_CAUSE, StepCause::as_str);
                *self.causes.entry(cause.to_string()).or_default() += 1;
            }
        }
    }

    fn stats(&self) -> Option<VariantStats> {
        (self.trials > 0).then(|| VariantStats {
            trials: self.trials,
            steps_total: self.steps_total,
            steps_completed: self.steps_completed,
            step_completion: ratio(self.steps_completed, self.steps_total),
            ci95: wilson_ci95(self.steps_completed, self.steps_total),
        })
    }

    fn step_rate(&self, id: &str) -> Option<f64> {
        self.per_step.get(id).filter(|(_, scored)| *scored > 0).map(|(done, scored)| ratio(*done, *scored))
    }
}

fn ratio(numerator: u64, denominator: u64) -> f64 {
    if denominator == 0 {
        0.0
    } else {
        numerator as f64 / denominator as f64
    }
}

fn task_report(name: &str, of_task: &[&EpisodeLine]) -> TaskReport {
    let mut id = Tally::default();
    let mut ood = Tally::default();
    let mut step_ids: Vec<String> = Vec::new();
    let mut seen: BTreeSet<&str> = BTreeSet::new();
    let mut steps_per_trial = 0u64;
    for e in of_task {
        match e.variant {
            Variant::Id => id.add(e),
            Variant::Ood => ood.add(e),
        }
        steps_per_trial = steps_per_trial.max(e.steps.len() as u64);
        for step in &e.steps {
            if seen.insert(step.id.as_str()) {
                step_ids.push(step.id.clone());
            }
        }
    }
    let id_stats = id.stats();
    let ood_stats = ood.stats();
    let retention = match (&id_stats, &ood_stats) {
        (Some(i), Some(o)) if i.step_completion > 0.0 => Some(o.step_completion / i.step_completion),
        _ => None,
    };
    let per_step = step_ids
        .iter()
        .map(|step| StepRate { id: step.clone(), id_rate: id.step_rate(step), ood_rate: ood.step_rate(step) })
        .collect();
    TaskReport {
        task: name.to_string(),
        steps_per_trial,
        id: id_stats,
        ood: ood_stats,
        retention,
        per_step,
        causes: VariantCauses { id: id.causes, ood: ood.causes },
    }
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, count) = values.fold((0.0, 0u64), |(s, c), v| (s + v, c + 1));
    (count > 0).then(|| sum / count as f64)
}

fn average(tasks: &[TaskReport]) -> Average {
    let id = mean(tasks.iter().filter_map(|t| t.id.as_ref().map(|s| s.step_completion)));
    let ood = mean(tasks.iter().filter_map(|t| t.ood.as_ref().map(|s| s.step_completion)));
    let retention = match (id, ood) {
        (Some(i), Some(o)) if i > 0.0 => Some(o / i),
        _ => None,
    };
    Average { id, ood, retention }
}

/// Writes `report.json` (pretty, trailing newline), `report.md`, `report.csv`,
/// `report.svg` (the chart, [`crate::chart`]) and `report.html` (the page, with the
/// episode records under `dir`, [`crate::html`]) into `dir`, creating it if needed.
pub fn write_all(report: &Report, dir: &Path) -> Result<(), ReportError> {
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io { path: dir.to_path_buf(), source })?;
    let svg = crate::chart::render_svg(&[(String::new(), report)])?;
    let html = crate::html::render_html(report, &svg, dir)?;
    let files = [
        ("report.json", render_json(report)?),
        ("report.md", render_markdown(report)),
        ("report.csv", render_csv(report)),
        ("report.svg", svg),
        ("report.html", html),
    ];
    for (name, content) in files {
        let path = dir.join(name);
        std::fs::write(&path, content).map_err(|source| ReportError::Io { path, source })?;
    }
    Ok(())
}

/// The content of `report.json`: pretty JSON with a trailing newline.
pub fn render_json(report: &Report) -> Result<String, ReportError> {
    let mut text =
        serde_json::to_string_pretty(report).map_err(|e| ReportError::Serialize { message: e.to_string() })?;
    text.push('\n');
    Ok(text)
}

const DASH: &str = "—";

fn pct(rate: f64) -> String {
    format!("{:.1}%", rate * 100.0)
}

fn opt_pct(rate: Option<f64>) -> String {
    rate.map_or_else(|| DASH.to_string(), pct)
}

/// `68.8% [57.1, 78.4] (55/80)`, or a dash for a missing variant.
fn stats_cell(stats: Option<&VariantStats>) -> String {
    match stats {
        None => DASH.to_string(),
        Some(s) => format!(
            "{} [{:.1}, {:.1}] ({}/{})",
            pct(s.step_completion),
            s.ci95[0] * 100.0,
            s.ci95[1] * 100.0,
            s.steps_completed,
            s.steps_total
        ),
    }
}

/// Escapes text for a markdown table cell.
fn cell(text: &str) -> String {
    text.replace('\\', "\\\\").replace('|', "\\|").replace(['\n', '\r'], " ")
}

fn row(cells: &[String]) -> String {
    format!("| {} |\n", cells.join(" | "))
}

fn header(cells: &[String], right_aligned_from: usize) -> String {
    let rule: Vec<String> =
        (0..cells.len()).map(|i| if i < right_aligned_from { "---".to_string() } else { "---:".to_string() }).collect();
    format!("{}{}", row(cells), row(&rule))
}

fn strings(items: &[&str]) -> Vec<String> {
    items.iter().map(|s| s.to_string()).collect()
}

/// The content of `report.md`: the run, the step-completion table (as in the paper), a
/// per-step table per task, and the failure causes.
pub fn render_markdown(report: &Report) -> String {
    let mut out = String::new();
    out.push_str("# Step completion report\n\n");
    let _ = writeln!(
        out,
        "Planner `{}`, grounder `{}`, tracker `{}`, seed {}; {} episodes.\n",
        report.planner,
        report.grounder,
        report.tracker,
        report.seed,
        report.episodes.len()
    );

    out.push_str("## Step completion\n\n");
    out.push_str("Rates with Wilson 95% intervals and (completed/total steps).\n\n");
    out.push_str(&header(&strings(&["Task", "Steps", "ID", "OOD", "Retention"]), 1));
    for t in &report.tasks {
        out.push_str(&row(&[
            cell(&t.task),
            t.steps_per_trial.to_string(),
            stats_cell(t.id.as_ref()),
            stats_cell(t.ood.as_ref()),
            opt_pct(t.retention),
        ]));
    }
    out.push_str(&row(&[
        "Average".to_string(),
        String::new(),
        opt_pct(report.average.id),
        opt_pct(report.average.ood),
        opt_pct(report.average.retention),
    ]));

    out.push_str("\n## Per step\n");
    for t in &report.tasks {
        let _ = writeln!(out, "\n### {}\n", t.task);
        out.push_str(&header(&strings(&["Step", "ID", "OOD"]), 1));
        for s in &t.per_step {
            out.push_str(&row(&[cell(&s.id), opt_pct(s.id_rate), opt_pct(s.ood_rate)]));
        }
    }

    out.push_str("\n## Failure causes\n\n");
    out.push_str(&causes_table(report));
    out
}

fn causes_table(report: &Report) -> String {
    if report.causes_total.is_empty() {
        return "No failed steps.\n".to_string();
    }
    // Columns: every (task, variant) that has trials.
    let mut columns: Vec<(String, &BTreeMap<String, u64>)> = Vec::new();
    for t in &report.tasks {
        if t.id.is_some() {
            columns.push((format!("{} ID", cell(&t.task)), &t.causes.id));
        }
        if t.ood.is_some() {
            columns.push((format!("{} OOD", cell(&t.task)), &t.causes.ood));
        }
    }
    let mut causes: Vec<(&String, u64)> = report.causes_total.iter().map(|(c, n)| (c, *n)).collect();
    causes.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(b.0)));

    let mut head = vec!["Cause".to_string()];
    head.extend(columns.iter().map(|(name, _)| name.clone()));
    head.push("Total".to_string());
    let mut out = header(&head, 1);
    for (cause, total) in causes {
        let mut cells = vec![cell(cause)];
        cells.extend(columns.iter().map(|(_, map)| map.get(cause).copied().unwrap_or(0).to_string()));
        cells.push(total.to_string());
        out.push_str(&row(&cells));
    }
    out
}

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// The content of `report.csv`: one row per (task, variant), then one `average` row per
/// variant (its `step_completion` is the mean of the per-task rates; counts and interval are
/// empty). A variant without trials has `trials` 0 and empty rates.
pub fn render_csv(report: &Report) -> String {
    let mut out = String::from("task,variant,trials,steps_total,steps_completed,step_completion,ci95_lo,ci95_hi\n");
    for t in &report.tasks {
        for (variant, stats) in [(Variant::Id, &t.id), (Variant::Ood, &t.ood)] {
            let line = match stats {
                Some(s) => format!(
                    "{},{},{},{},{},{},{},{}\n",
                    csv_field(&t.task),
                    variant.as_str(),
                    s.trials,
                    s.steps_total,
                    s.steps_completed,
                    s.step_completion,
                    s.ci95[0],
                    s.ci95[1]
                ),
                None => format!("{},{},0,0,0,,,\n", csv_field(&t.task), variant.as_str()),
            };
            out.push_str(&line);
        }
    }
    for (variant, rate) in [(Variant::Id, report.average.id), (Variant::Ood, report.average.ood)] {
        let rate = rate.map(|r| r.to_string()).unwrap_or_default();
        let _ = writeln!(out, "average,{},,,,{rate},,", variant.as_str());
    }
    out
}

/// Markdown comparing runs side by side: one table with a column group (ID, OOD, retention)
/// per run, labelled by `label` (the run's directory name), and an average row; tasks in the
/// first run's order, then tasks only later runs have.
pub fn render_side_by_side(runs: &[(String, Report)]) -> String {
    let mut out = String::from("# Step completion, side by side\n\n");
    for (label, report) in runs {
        let _ = writeln!(
            out,
            "- `{}`: planner `{}`, grounder `{}`, tracker `{}`, seed {}; {} episodes",
            label,
            report.planner,
            report.grounder,
            report.tracker,
            report.seed,
            report.episodes.len()
        );
    }
    if runs.is_empty() {
        out.push_str("No runs.\n");
        return out;
    }
    out.push('\n');

    let mut task_names: Vec<&str> = Vec::new();
    for (_, report) in runs {
        for t in &report.tasks {
            if !task_names.contains(&t.task.as_str()) {
                task_names.push(&t.task);
            }
        }
    }

    let mut head = strings(&["Task", "Steps"]);
    for (label, _) in runs {
        let label = cell(label);
        head.push(format!("{label} ID"));
        head.push(format!("{label} OOD"));
        head.push(format!("{label} Ret."));
    }
    out.push_str(&header(&head, 1));
    for name in task_names {
        let found: Vec<Option<&TaskReport>> =
            runs.iter().map(|(_, report)| report.tasks.iter().find(|t| t.task == name)).collect();
        let steps = found.iter().flatten().map(|t| t.steps_per_trial).max().unwrap_or(0);
        let mut cells = vec![cell(name), steps.to_string()];
        for task in found {
            match task {
                Some(t) => {
                    cells.push(stats_cell(t.id.as_ref()));
                    cells.push(stats_cell(t.ood.as_ref()));
                    cells.push(opt_pct(t.retention));
                }
                None => cells.extend([DASH.to_string(), DASH.to_string(), DASH.to_string()]),
            }
        }
        out.push_str(&row(&cells));
    }
    let mut cells = vec!["Average".to_string(), String::new()];
    for (_, report) in runs {
        cells.push(opt_pct(report.average.id));
        cells.push(opt_pct(report.average.ood));
        cells.push(opt_pct(report.average.retention));
    }
    out.push_str(&row(&cells));
    for (label, report) in runs {
        let _ = write!(out, "\n## Failure causes: `{label}`\n\n");
        out.push_str(&causes_table(report));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::StepLine;
    use std::sync::atomic::{AtomicU64, Ordering};

    type Step<'a> = (&'a str, bool, Option<StepCause>);

    fn ep(task: &str, variant: Variant, trial: u32, steps: &[Step]) -> EpisodeLine {
        EpisodeLine {
            v: EPISODE_LINE_VERSION,
            task: task.to_string(),
            variant,
            trial,
            seed: 1000 + u64::from(trial) + if variant == Variant::Ood { 500 } else { 0 },
            planner: "scripted".to_string(),
            grounder: "oracle".to_string(),
            tracker: "oracle".to_string(),
            steps: steps
                .iter()
                .map(|(id, completed, cause)| StepLine {
                    id: id.to_string(),
                    completed: *completed,
                    cause: *cause,
                    attempts: 1,
                })
                .collect(),
            sim_time_s: 12.5,
            record: None,
        }
    }

    const OK: Option<StepCause> = None;

    /// Two tasks: `sort-bowls` (3 steps, 4 ID + 2 OOD trials) and `restore-layout`
    /// (2 steps, 2 ID trials, no OOD), with failures.
    fn fixture() -> Vec<EpisodeLine> {
        use StepCause::*;
        use Variant::{Id, Ood};
        let s = "sort-bowls";
        let r = "restore-layout";
        vec![
            ep(s, Id, 0, &[("a", true, OK), ("b", true, OK), ("c", true, OK)]),
            ep(s, Id, 1, &[("a", true, OK), ("b", true, OK), ("c", false, Some(GraspMissed))]),
            ep(s, Id, 2, &[("a", true, OK), ("b", false, Some(PlannerWrong)), ("c", false, Some(Skipped))]),
            ep(s, Id, 3, &[("a", true, OK), ("b", true, OK), ("c", true, OK)]),
            ep(s, Ood, 0, &[("a", true, OK), ("b", false, Some(TrackerLost)), ("c", false, Some(Skipped))]),
            ep(s, Ood, 1, &[("a", true, OK), ("b", true, OK), ("c", false, Some(Timeout))]),
            ep(r, Id, 0, &[("x", true, OK), ("y", true, OK)]),
            ep(r, Id, 1, &[("x", false, Some(Lost)), ("y", false, Some(Skipped))]),
        ]
    }

    fn meta() -> RunMeta {
        RunMeta { planner: "scripted".into(), grounder: "oracle".into(), tracker: "oracle".into(), seed: 7 }
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[allow(clippy::unwrap_used)]
    fn json(report: &Report) -> String {
        render_json(report).unwrap()
    }

    /// A unique path under the system temp dir.
    fn temp_path(name: &str) -> PathBuf {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        std::env::temp_dir().join(format!("gam-report-test-{}-{n}-{name}", std::process::id()))
    }

    #[allow(clippy::unwrap_used)]
    fn jsonl(episodes: &[EpisodeLine]) -> String {
        episodes.iter().map(|e| serde_json::to_string(e).unwrap() + "\n").collect()
    }

    #[test]
    fn wilson_known_values() {
        // Hand computation: p = 0.6875, z^2/n = 0.04801820, denominator 1.04801820,
        // center 0.67891, half-width 0.09959.
        let [lo, hi] = wilson_ci95(55, 80);
        assert!(close(lo, 0.579323, 1e-4), "{lo}");
        assert!(close(hi, 0.778497, 1e-4), "{hi}");
        // 0/10: lower bound exactly 0, upper z^2/n / (1 + z^2/n) = 0.277533.
        let [lo, hi] = wilson_ci95(0, 10);
        assert_eq!(lo, 0.0);
        assert!(close(hi, 0.277533, 1e-4), "{hi}");
        let [lo, hi] = wilson_ci95(10, 10);
        assert!(close(lo, 0.722467, 1e-4), "{lo}");
        assert_eq!(hi, 1.0);
        assert_eq!(wilson_ci95(0, 0), [0.0, 1.0]);
        // 1/2 is symmetric about 0.5.
        let [lo, hi] = wilson_ci95(1, 2);
        assert!(close(lo + hi, 1.0, 1e-12));
        assert!(close(lo, 0.094531, 1e-4), "{lo}");
    }

    #[test]
    fn build_totals_rates_retention_average_causes() {
        let report = build(&fixture(), &meta());
        assert_eq!(report.v, REPORT_VERSION);
        assert_eq!((report.planner.as_str(), report.grounder.as_str(), report.seed), ("scripted", "oracle", 7));
        let names: Vec<&str> = report.tasks.iter().map(|t| t.task.as_str()).collect();
        assert_eq!(names, ["restore-layout", "sort-bowls"]);

        let restore = &report.tasks[0];
        assert_eq!(restore.steps_per_trial, 2);
        let id = restore.id.as_ref().unwrap();
        assert_eq!((id.trials, id.steps_total, id.steps_completed), (2, 4, 2));
        assert!(close(id.step_completion, 0.5, 1e-12));
        assert_eq!(id.ci95, wilson_ci95(2, 4));
        assert!(restore.ood.is_none());
        assert!(restore.retention.is_none());
        assert_eq!(restore.per_step.len(), 2);
        assert_eq!(restore.per_step[0], StepRate { id: "x".into(), id_rate: Some(0.5), ood_rate: None });
        assert_eq!(restore.per_step[1], StepRate { id: "y".into(), id_rate: Some(0.5), ood_rate: None });
        let want: BTreeMap<String, u64> = [("lost".to_string(), 1), ("skipped".to_string(), 1)].into();
        assert_eq!(restore.causes.id, want);
        assert!(restore.causes.ood.is_empty());

        let sort = &report.tasks[1];
        assert_eq!(sort.steps_per_trial, 3);
        let id = sort.id.as_ref().unwrap();
        assert_eq!((id.trials, id.steps_total, id.steps_completed), (4, 12, 9));
        assert!(close(id.step_completion, 0.75, 1e-12));
        let ood = sort.ood.as_ref().unwrap();
        assert_eq!((ood.trials, ood.steps_total, ood.steps_completed), (2, 6, 3));
        assert!(close(ood.step_completion, 0.5, 1e-12));
        assert!(close(sort.retention.unwrap(), 2.0 / 3.0, 1e-12));
        let rates: Vec<(&str, Option<f64>, Option<f64>)> =
            sort.per_step.iter().map(|s| (s.id.as_str(), s.id_rate, s.ood_rate)).collect();
        assert_eq!(rates, [("a", Some(1.0), Some(1.0)), ("b", Some(0.75), Some(0.5)), ("c", Some(0.5), Some(0.0))]);
        let want_id: BTreeMap<String, u64> =
            [("grasp-missed".to_string(), 1), ("planner-wrong".to_string(), 1), ("skipped".to_string(), 1)].into();
        let want_ood: BTreeMap<String, u64> =
            [("skipped".to_string(), 1), ("timeout".to_string(), 1), ("tracker-lost".to_string(), 1)].into();
        assert_eq!(sort.causes.id, want_id);
        assert_eq!(sort.causes.ood, want_ood);

        // Averages: ID over both tasks, OOD over sort-bowls only.
        assert!(close(report.average.id.unwrap(), 0.625, 1e-12));
        assert!(close(report.average.ood.unwrap(), 0.5, 1e-12));
        assert!(close(report.average.retention.unwrap(), 0.8, 1e-12));

        let total: BTreeMap<String, u64> = [
            ("grasp-missed", 1),
            ("lost", 1),
            ("planner-wrong", 1),
            ("skipped", 3),
            ("timeout", 1),
            ("tracker-lost", 1),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        assert_eq!(report.causes_total, total);

        // Episodes: task order, then ID before OOD, then trial.
        let order: Vec<(&str, Variant, u32)> =
            report.episodes.iter().map(|e| (e.task.as_str(), e.variant, e.trial)).collect();
        assert_eq!(
            order,
            [
                ("restore-layout", Variant::Id, 0),
                ("restore-layout", Variant::Id, 1),
                ("sort-bowls", Variant::Id, 0),
                ("sort-bowls", Variant::Id, 1),
                ("sort-bowls", Variant::Id, 2),
                ("sort-bowls", Variant::Id, 3),
                ("sort-bowls", Variant::Ood, 0),
                ("sort-bowls", Variant::Ood, 1),
            ]
        );
        assert_eq!(report.episodes[3].steps[2].cause, Some(StepCause::GraspMissed));
    }

    #[test]
    fn build_task_order_mixed_components_and_missing_cause() {
        let mut episodes = fixture();
        episodes[0].planner = "molmo2".into();
        episodes[1].steps[2].cause = None;
        let order = ["sort-bowls".to_string(), "not-run".to_string()];
        let report = build_with_task_order(&episodes, &meta(), &order);
        let names: Vec<&str> = report.tasks.iter().map(|t| t.task.as_str()).collect();
        assert_eq!(names, ["sort-bowls", "restore-layout"]);
        assert_eq!(report.episodes[0].task, "sort-bowls");
        assert_eq!(report.planner, MIXED);
        assert_eq!(report.grounder, "oracle");
        assert_eq!(report.tasks[0].causes.id.get(UNKNOWN_CAUSE), Some(&1));

        // Empty meta names are filled from unanimous episodes.
        let report = build(&fixture(), &RunMeta { seed: 3, ..RunMeta::default() });
        assert_eq!((report.planner.as_str(), report.tracker.as_str(), report.seed), ("scripted", "oracle", 3));

        // No episodes: an empty report, averages null.
        let empty = build(&[], &meta());
        assert!(empty.tasks.is_empty());
        assert_eq!(empty.average, Average { id: None, ood: None, retention: None });
    }

    #[test]
    fn build_zero_id_rate_gives_null_retention() {
        let episodes = vec![
            ep("t", Variant::Id, 0, &[("a", false, Some(StepCause::Dropped))]),
            ep("t", Variant::Ood, 0, &[("a", true, OK)]),
        ];
        let report = build(&episodes, &meta());
        assert_eq!(report.tasks[0].retention, None);
        assert_eq!(report.average.retention, None);
        assert_eq!(report.average.ood, Some(1.0));
    }

    #[test]
    fn build_is_independent_of_line_order() {
        let episodes = fixture();
        let reference = json(&build(&episodes, &meta()));
        // Deterministic Fisher-Yates shuffles driven by an LCG.
        let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
        for _ in 0..20 {
            let mut shuffled = episodes.clone();
            for i in (1..shuffled.len()).rev() {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let j = (state >> 33) as usize % (i + 1);
                shuffled.swap(i, j);
            }
            assert_eq!(json(&build(&shuffled, &meta())), reference);
        }
        let mut reversed = episodes;
        reversed.reverse();
        assert_eq!(json(&build(&reversed, &meta())), reference);
    }

    #[test]
    fn json_round_trips() {
        let report = build(&fixture(), &meta());
        let back: Report = serde_json::from_str(&json(&report)).unwrap();
        assert_eq!(back, report);
        assert!(json(&report).ends_with("}\n"));
    }

    #[test]
    fn read_episodes_skips_truncated_last_line() {
        let episodes = fixture();
        let mut text = jsonl(&episodes);
        let partial = serde_json::to_string(&episodes[0]).unwrap();
        text.push_str(&partial[..partial.len() / 2]);
        let path = temp_path("truncated.jsonl");
        std::fs::write(&path, &text).unwrap();
        let read = read_episodes(&path);
        std::fs::remove_file(&path).unwrap();
        assert_eq!(read.unwrap(), episodes);
    }

    #[test]
    fn read_episodes_keeps_complete_unterminated_last_line() {
        let episodes = fixture();
        let text = jsonl(&episodes);
        let path = temp_path("unterminated.jsonl");
        std::fs::write(&path, text.trim_end()).unwrap();
        let read = read_episodes(&path);
        std::fs::remove_file(&path).unwrap();
        assert_eq!(read.unwrap(), episodes);
    }

    #[test]
    fn read_episodes_errors_on_malformed_middle_line() {
        let episodes = fixture();
        let lines: Vec<String> = episodes.iter().map(|e| serde_json::to_string(e).unwrap()).collect();
        let text = format!("{}\n{{\"v\": 1, \"task\": \n{}\n", lines[0], lines[1]);
        let path = temp_path("malformed.jsonl");
        std::fs::write(&path, &text).unwrap();
        let read = read_episodes(&path);
        std::fs::remove_file(&path).unwrap();
        match read {
            Err(ReportError::Parse { path: p, line, message }) => {
                assert_eq!(p, path);
                assert_eq!(line, 2);
                assert!(!message.is_empty());
            }
            other => panic!("expected a parse error, got {other:?}"),
        }
        // The message names file:line.
        let err = ReportError::Parse { path: PathBuf::from("run/episodes.jsonl"), line: 2, message: "eof".into() };
        assert_eq!(err.to_string(), "run/episodes.jsonl:2: eof");
    }

    #[test]
    fn read_episodes_errors_on_malformed_terminated_last_line() {
        let episodes = fixture();
        let text = format!("{}{{\"v\": 1\n", jsonl(&episodes[..1]));
        let path = temp_path("bad-last.jsonl");
        std::fs::write(&path, &text).unwrap();
        let read = read_episodes(&path);
        std::fs::remove_file(&path).unwrap();
        assert!(matches!(read, Err(ReportError::Parse { line: 2, .. })), "{read:?}");
    }

    #[test]
    fn read_episodes_ignores_blank_lines() {
        let episodes = fixture();
        let lines: Vec<String> = episodes.iter().map(|e| serde_json::to_string(e).unwrap()).collect();
        let text = format!("\n{}\n\n   \n{}\r\n\n", lines.join("\n"), "");
        let path = temp_path("blank.jsonl");
        std::fs::write(&path, &text).unwrap();
        let read = read_episodes(&path);
        std::fs::remove_file(&path).unwrap();
        assert_eq!(read.unwrap(), episodes);
    }

    #[test]
    fn read_episodes_missing_file_is_io_error() {
        let path = temp_path("missing.jsonl");
        assert!(matches!(read_episodes(&path), Err(ReportError::Io { path: p, .. }) if p == path));
    }

    #[test]
    fn write_all_writes_every_file() {
        let report = build(&fixture(), &meta());
        let dir = temp_path("out");
        write_all(&report, &dir).unwrap();
        let svg = std::fs::read_to_string(dir.join("report.svg")).unwrap();
        let html = std::fs::read_to_string(dir.join("report.html")).unwrap();
        assert!(svg.starts_with("<svg") && html.contains(&svg), "the page holds the chart");
        let json_text = std::fs::read_to_string(dir.join("report.json")).unwrap();
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        let csv = std::fs::read_to_string(dir.join("report.csv")).unwrap();
        let back = read_report(&dir.join("report.json")).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(json_text, json(&report));
        assert_eq!(md, render_markdown(&report));
        assert_eq!(csv, render_csv(&report));
        assert_eq!(back, report);
    }

    #[test]
    fn csv_quotes_awkward_task_names() {
        let episodes = vec![ep("a, \"b\"", Variant::Id, 0, &[("s", true, OK)])];
        let csv = render_csv(&build(&episodes, &meta()));
        assert!(csv.contains("\"a, \"\"b\"\"\",id,1,1,1,1,"), "{csv}");
        assert!(csv.contains("\"a, \"\"b\"\"\",ood,0,0,0,,,"), "{csv}");
    }

    #[test]
    fn snapshot_report_json() {
        insta::assert_snapshot!("report_json", json(&build(&fixture(), &meta())));
    }

    #[test]
    fn snapshot_report_markdown() {
        insta::assert_snapshot!("report_markdown", render_markdown(&build(&fixture(), &meta())));
    }

    #[test]
    fn snapshot_report_csv() {
        insta::assert_snapshot!("report_csv", render_csv(&build(&fixture(), &meta())));
    }

    #[test]
    fn snapshot_side_by_side() {
        let base = build(&fixture(), &meta());
        let mut other_episodes: Vec<EpisodeLine> = fixture()
            .into_iter()
            .filter(|e| e.task == "sort-bowls")
            .map(|e| EpisodeLine { planner: "molmo2".into(), ..e })
            .collect();
        other_episodes[2].steps[1] = StepLine { id: "b".into(), completed: true, cause: None, attempts: 2 };
        let mut clear =
            ep("clear-table", Variant::Id, 0, &[("p", true, OK), ("q", false, Some(StepCause::Unreachable))]);
        clear.planner = "molmo2".into();
        other_episodes.push(clear);
        let other = build(&other_episodes, &RunMeta { planner: "molmo2".into(), ..meta() });
        insta::assert_snapshot!(
            "side_by_side",
            render_side_by_side(&[("run-scripted".to_string(), base), ("run-molmo2".to_string(), other)])
        );
    }

    /// The text of every `<text>` element of an SVG, in order.
    fn svg_texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .filter_map(|t| t.split_once('>')?.1.split_once("</text>"))
            .map(|(t, _)| t.trim().to_owned())
            .collect()
    }

    #[test]
    fn snapshot_report_svg() {
        let report = build(&fixture(), &meta());
        let svg = crate::chart::render_svg(&[(String::new(), &report)]).unwrap();
        // One name per task and the average; two bars (ID, OOD) per task and average.
        let texts = svg_texts(&svg);
        for t in &report.tasks {
            assert!(texts.contains(&t.task), "{}: {texts:?}", t.task);
        }
        assert!(texts.iter().any(|t| t == "average") && texts.iter().any(|t| t.starts_with("retention ")), "{texts:?}");
        let bars = svg.matches("<rect").count();
        assert!(bars >= 2 * (report.tasks.len() + 1), "{bars} rects");
        insta::assert_snapshot!("report_svg", svg);
    }

    #[test]
    fn snapshot_report_html() {
        let report = build(&fixture(), &meta());
        let svg = crate::chart::render_svg(&[(String::new(), &report)]).unwrap();
        let html = crate::html::render_html(&report, &svg, Path::new("/nonexistent-run-dir")).unwrap();
        assert_eq!(html.matches("<tr class=\"task\">").count(), report.tasks.len());
        assert_eq!(html.matches("<tr class=\"episode\"").count(), report.episodes.len());
        // The chart is inline; it is already held by the SVG snapshot.
        let (before, rest) = html.split_once("<figure id=\"chart\">").unwrap();
        let (_, after) = rest.split_once("</figure>").unwrap();
        insta::assert_snapshot!("report_html", format!("{before}<figure id=\"chart\">[report.svg]</figure>{after}"));
    }

    #[test]
    fn snapshot_side_by_side_svg() {
        let base = build(&fixture(), &meta());
        let other = build(
            &fixture().into_iter().filter(|e| e.task == "sort-bowls").collect::<Vec<_>>(),
            &RunMeta { planner: "molmo2".into(), ..meta() },
        );
        let svg = crate::chart::render_svg(&[("run-scripted".to_string(), &base), ("run-molmo2".to_string(), &other)])
            .unwrap();
        let texts = svg_texts(&svg);
        assert!(
            texts.iter().any(|t| t == "run-scripted ID") && texts.iter().any(|t| t == "run-molmo2 OOD"),
            "{texts:?}"
        );
        insta::assert_snapshot!("side_by_side_svg", svg);
    }
}
