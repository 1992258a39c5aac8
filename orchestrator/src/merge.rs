//! Shards back into one run: `gam report --merge OUT DIR...` checks that the shard
//! directories are the slices of one eval (same `run.json` but for `shard`, every slice
//! once, each complete) and writes OUT as the unsharded eval would have: the same
//! `run.json`, `episodes.jsonl` in plan order, the episode folders and the reports.
//! Also [`rebuild_report`], the report of any run directory from its files.

use std::path::{Path, PathBuf};

use crate::episode::EpisodeLine;
use crate::manifest::{ManifestError, RunManifest, RUN_JSON};
use crate::report::{self, Report, ReportError};
use crate::run_dir::{RunDir, RunDirError, EPISODES_DIR};

/// Why shards could not be merged.
#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    /// A `run.json` could not be read.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// A directory has no `run.json`.
    #[error("{}: no {RUN_JSON}: not a run directory written by `gam eval`", dir.display())]
    NoManifest {
        /// The directory.
        dir: PathBuf,
    },
    /// Two shards were not started with the same configuration.
    #[error("{} differs from {}:\n  {}", file.display(), reference.display(), fields.join("\n  "))]
    Differs {
        /// The shard's `run.json`.
        file: PathBuf,
        /// The first shard's `run.json`.
        reference: PathBuf,
        /// One line per differing field.
        fields: Vec<String>,
    },
    /// The shards are not every slice of one plan exactly once.
    #[error("{message}")]
    Shards {
        /// What is wrong.
        message: String,
    },
    /// A shard has not finished.
    #[error("{}: shard {shard} holds {have} of its {want} episodes; finish it with `gam eval --resume {}` (and the options it was started with)", dir.display(), dir.display())]
    Incomplete {
        /// The shard's directory.
        dir: PathBuf,
        /// `K/N`.
        shard: String,
        /// Lines in its `episodes.jsonl`.
        have: usize,
        /// Episodes in its slice.
        want: usize,
    },
    /// Reading or writing a run directory failed.
    #[error(transparent)]
    RunDir(#[from] RunDirError),
    /// Copying an episode folder failed.
    #[error("copying {}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The report could not be written.
    #[error(transparent)]
    Report(#[from] ReportError),
}

/// The report of the run directory `dir` from its `episodes.jsonl`, with the components,
/// seed and task order of its `run.json` when it has one (so an eval's own report comes
/// back byte for byte), else from the episodes, tasks by name.
pub fn rebuild_report(dir: &Path) -> Result<Report, MergeError> {
    let lines = RunDir::new(dir).read_episodes()?;
    Ok(match RunManifest::read(dir)? {
        Some(m) => report::build_with_task_order(&lines, &m.meta(), &m.task_order()),
        None => report::build(&lines, &report::RunMeta::default()),
    })
}

/// Merges the shard directories `dirs` into `out` (see the module docs); returns the
/// merged report, which is also written to `out`.
pub fn merge_shards(out: &Path, dirs: &[PathBuf]) -> Result<Report, MergeError> {
    let fail = |message: String| MergeError::Shards { message };
    if dirs.is_empty() {
        return Err(fail("no shard directories to merge".into()));
    }
    let mut shards = Vec::with_capacity(dirs.len());
    for dir in dirs {
        if same_dir(dir, out) {
            return Err(fail(format!("{}: the merged run cannot be written into one of its shards", out.display())));
        }
        let m = RunManifest::read(dir)?.ok_or_else(|| MergeError::NoManifest { dir: dir.clone() })?;
        shards.push((dir.clone(), m));
    }
    let (first_dir, first) = (&shards[0].0, &shards[0].1);
    let count = first.shard.map(|s| s.count).ok_or_else(|| {
        fail(format!(
            "{}: field `shard` is absent: the directory holds a whole run, not a shard",
            first_dir.join(RUN_JSON).display()
        ))
    })?;
    let mut by_index: Vec<Option<usize>> = vec![None; count as usize];
    for (i, (dir, m)) in shards.iter().enumerate() {
        let fields = first.differences(m, &["shard"]);
        if !fields.is_empty() {
            return Err(MergeError::Differs { file: dir.join(RUN_JSON), reference: first_dir.join(RUN_JSON), fields });
        }
        let shard = m.shard.ok_or_else(|| {
            fail(format!(
                "{}: field `shard` is absent: the directory holds a whole run, not a shard",
                dir.join(RUN_JSON).display()
            ))
        })?;
        if shard.count != count {
            return Err(fail(format!(
                "{}: field `shard` is {shard}, but {} is shard {}/{count}",
                dir.join(RUN_JSON).display(),
                first_dir.join(RUN_JSON).display(),
                first.shard.map_or(0, |s| s.index)
            )));
        }
        let slot = &mut by_index[(shard.index - 1) as usize];
        if let Some(other) = *slot {
            return Err(fail(format!(
                "shard {shard} is given twice: {} and {}",
                shards[other].0.display(),
                dir.display()
            )));
        }
        *slot = Some(i);
    }
    let missing: Vec<String> =
        by_index.iter().enumerate().filter(|(_, s)| s.is_none()).map(|(k, _)| format!("{}/{count}", k + 1)).collect();
    if !missing.is_empty() {
        return Err(fail(format!("shard {} of the {count} is missing", missing.join(", "))));
    }
    let order: Vec<usize> = by_index.into_iter().flatten().collect();
    let mut lines_of: Vec<std::vec::IntoIter<EpisodeLine>> = Vec::with_capacity(order.len());
    for &i in &order {
        let (dir, m) = &shards[i];
        let lines = RunDir::new(dir).read_episodes()?;
        let shard = m.shard.unwrap_or(crate::manifest::Shard { index: 1, count: 1 });
        let want = shard.len_of(m.plan_episodes);
        if lines.len() != want {
            return Err(MergeError::Incomplete { dir: dir.clone(), shard: shard.to_string(), have: lines.len(), want });
        }
        lines_of.push(lines.into_iter());
    }
    // Plan position i is in shard i % N, as that shard's next line.
    let mut merged = Vec::with_capacity(first.plan_episodes);
    for i in 0..first.plan_episodes {
        if let Some(line) = lines_of[i % count as usize].next() {
            merged.push(line);
        }
    }
    let out_dir = RunDir::new(out);
    out_dir.create()?;
    for &i in &order {
        copy_dir(&shards[i].0.join(EPISODES_DIR), &out.join(EPISODES_DIR))?;
    }
    let mut whole = first.clone();
    whole.shard = None;
    whole.write(out)?;
    let refs: Vec<&EpisodeLine> = merged.iter().collect();
    out_dir.replace_episodes(&refs)?;
    let rep = report::build_with_task_order(&merged, &whole.meta(), &whole.task_order());
    report::write_all(&rep, out)?;
    Ok(rep)
}

fn same_dir(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

/// Copies the folder `from` into `to` (created), recursively; a missing `from` copies
/// nothing. Written here because it is twenty lines of std and no crate is needed.
fn copy_dir(from: &Path, to: &Path) -> Result<(), MergeError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| MergeError::Io { path, source }
    };
    let entries = match std::fs::read_dir(from) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(source) => return Err(MergeError::Io { path: from.to_path_buf(), source }),
    };
    std::fs::create_dir_all(to).map_err(io(to))?;
    for entry in entries {
        let entry = entry.map_err(io(from))?;
        let src = entry.path();
        let dst = to.join(entry.file_name());
        if entry.file_type().map_err(io(&src))?.is_dir() {
            copy_dir(&src, &dst)?;
        } else {
            std::fs::copy(&src, &dst).map_err(io(&src))?;
        }
    }
    Ok(())
}
