//! Run directories: what an evaluation writes, and how it is read back.
//!
//! ```text
//! run.json                       what the run was started with (crate::manifest)
//! episodes.jsonl                 one EpisodeLine per finished episode, flushed as written
//!                                (in the order episodes finish), rewritten in plan order
//!                                when the eval ends
//! episodes/<episode id>/         each episode's memory (episode.json, keyframes/) and recording
//! report.{json,md,csv,svg,html}  built from episodes.jsonl alone
//! ```
//!
//! An episode id is `<task>_<variant>_<trial, 3 digits>` ([`episode_id`], from
//! `episode`), e.g.
//! `uncover_rgb_ood_003`; the executor names memories and recordings with it and the
//! line's `record` field holds `episodes/<episode id>`.

use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};

pub use crate::episode::episode_id;
use crate::episode::EpisodeLine;
use crate::executor::EpisodeRun;
use crate::report::{self, ReportError};

/// The episode lines of a run directory.
pub const EPISODES_JSONL: &str = "episodes.jsonl";
/// The folder of the episode records.
pub const EPISODES_DIR: &str = "episodes";

/// What went wrong with a run directory.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    /// Creating or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// An episode's memory could not be saved.
    #[error("saving {rel}: {message}")]
    Save {
        /// The episode's folder, relative to the run directory.
        rel: String,
        /// Why.
        message: String,
    },
    /// An episode line could not be serialized (not expected to happen).
    #[error("serializing the episode line of {rel}: {message}")]
    Serialize {
        /// The episode's folder, relative to the run directory.
        rel: String,
        /// The serializer's message.
        message: String,
    },
    /// Reading the episode lines back failed.
    #[error(transparent)]
    Read(#[from] ReportError),
}

/// A run directory (it need not exist yet).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// The run directory at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// Its path.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The path of `episodes.jsonl`.
    pub fn episodes_jsonl(&self) -> PathBuf {
        self.root.join(EPISODES_JSONL)
    }

    /// `episodes/<episode id>`, relative to the run directory (an episode line's `record`).
    pub fn episode_rel(episode_id: &str) -> String {
        format!("{EPISODES_DIR}/{episode_id}")
    }

    /// The folder of episode `episode_id`.
    pub fn episode_dir(&self, episode_id: &str) -> PathBuf {
        self.root.join(EPISODES_DIR).join(episode_id)
    }

    /// Creates the directory and an empty `episodes.jsonl` (an earlier one is replaced).
    pub fn create(&self) -> Result<RunWriter, RunDirError> {
        std::fs::create_dir_all(&self.root).map_err(|source| RunDirError::Io { path: self.root.clone(), source })?;
        let path = self.episodes_jsonl();
        let file = File::create(&path).map_err(|source| RunDirError::Io { path, source })?;
        Ok(RunWriter { dir: self.clone(), file })
    }

    /// Opens a run directory to go on with: returns the finished episodes among `planned`
    /// (episode ids) found in `episodes.jsonl`, by id, and a writer that appends after
    /// them. The folders of planned episodes without a line (killed mid-episode) are
    /// removed, so that they are recorded again from the start. `episodes.jsonl` is first
    /// rewritten with only the kept lines, atomically (a truncated last line goes).
    pub fn resume(
        &self,
        planned: &[String],
    ) -> Result<(RunWriter, std::collections::BTreeMap<String, EpisodeLine>), RunDirError> {
        let mut kept = std::collections::BTreeMap::new();
        for line in self.read_episodes()? {
            let id = episode_id(&line.task, line.variant, line.trial);
            if planned.contains(&id) {
                kept.entry(id).or_insert(line);
            }
        }
        for id in planned.iter().filter(|id| !kept.contains_key(*id)) {
            let dir = self.episode_dir(id);
            match std::fs::remove_dir_all(&dir) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(source) => return Err(RunDirError::Io { path: dir, source }),
            }
        }
        let ordered: Vec<&EpisodeLine> = planned.iter().filter_map(|id| kept.get(id)).collect();
        self.replace_episodes(&ordered)?;
        let path = self.episodes_jsonl();
        let file =
            std::fs::OpenOptions::new().append(true).open(&path).map_err(|source| RunDirError::Io { path, source })?;
        Ok((RunWriter { dir: self.clone(), file }, kept))
    }

    /// Replaces `episodes.jsonl` with `lines`, atomically: written to a temporary file
    /// beside it, then renamed over it, so a kill at any moment leaves the old file or the
    /// new one.
    pub fn replace_episodes(&self, lines: &[&EpisodeLine]) -> Result<(), RunDirError> {
        let path = self.episodes_jsonl();
        let tmp = self.root.join(format!("{EPISODES_JSONL}.tmp"));
        let mut text = String::new();
        for line in lines {
            let id = episode_id(&line.task, line.variant, line.trial);
            let json = serde_json::to_string(line)
                .map_err(|e| RunDirError::Serialize { rel: Self::episode_rel(&id), message: e.to_string() })?;
            text.push_str(&json);
            text.push('\n');
        }
        let write = || -> std::io::Result<()> {
            let mut f = File::create(&tmp)?;
            f.write_all(text.as_bytes())?;
            f.sync_all()
        };
        write().map_err(|source| RunDirError::Io { path: tmp.clone(), source })?;
        std::fs::rename(&tmp, &path).map_err(|source| RunDirError::Io { path, source })
    }

    /// Saves an episode's memory under `episodes/<episode id>/` and sets its line's
    /// `record`; returns that relative folder.
    pub fn save_episode(&self, run: &mut EpisodeRun) -> Result<String, RunDirError> {
        let id = episode_id(&run.line.task, run.line.variant, run.line.trial);
        let rel = Self::episode_rel(&id);
        run.memory
            .save(&self.episode_dir(&id))
            .map_err(|e| RunDirError::Save { rel: rel.clone(), message: e.to_string() })?;
        run.line.record = Some(rel.clone());
        Ok(rel)
    }

    /// The episode lines written so far (see [`report::read_episodes`] for how a
    /// truncated last line is treated).
    pub fn read_episodes(&self) -> Result<Vec<EpisodeLine>, RunDirError> {
        Ok(report::read_episodes(&self.episodes_jsonl())?)
    }

    /// The ids of the episode folders present, sorted.
    pub fn list_episodes(&self) -> Result<Vec<String>, RunDirError> {
        let dir = self.root.join(EPISODES_DIR);
        let entries = match std::fs::read_dir(&dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(source) => return Err(RunDirError::Io { path: dir, source }),
        };
        let mut ids = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|source| RunDirError::Io { path: dir.clone(), source })?;
            if entry.path().is_dir() {
                ids.push(entry.file_name().to_string_lossy().into_owned());
            }
        }
        ids.sort();
        Ok(ids)
    }
}

/// Writes the episodes of a run, one line each, flushed as written: a run that is killed
/// keeps every finished episode.
#[derive(Debug)]
pub struct RunWriter {
    dir: RunDir,
    file: File,
}

impl RunWriter {
    /// The run directory.
    pub fn dir(&self) -> &RunDir {
        &self.dir
    }

    /// Saves the episode's memory ([`RunDir::save_episode`]) and appends its line.
    pub fn append(&mut self, run: &mut EpisodeRun) -> Result<(), RunDirError> {
        self.dir.save_episode(run)?;
        self.append_line(&run.line)
    }

    /// Appends an episode's line (its memory already saved), flushed.
    pub fn append_line(&mut self, line: &EpisodeLine) -> Result<(), RunDirError> {
        let rel = RunDir::episode_rel(&episode_id(&line.task, line.variant, line.trial));
        let json = serde_json::to_string(line).map_err(|e| RunDirError::Serialize { rel, message: e.to_string() })?;
        let path = self.dir.episodes_jsonl();
        writeln!(self.file, "{json}")
            .and_then(|()| self.file.flush())
            .map_err(|source| RunDirError::Io { path, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::Variant;

    #[test]
    fn episode_ids_pad_the_trial() {
        assert_eq!(episode_id("uncover_rgb", Variant::Ood, 3), "uncover_rgb_ood_003");
        assert_eq!(RunDir::episode_rel("a_id_012"), "episodes/a_id_012");
        let d = RunDir::new("/tmp/x");
        assert_eq!(d.episode_dir("a_id_012"), Path::new("/tmp/x/episodes/a_id_012"));
    }

    #[test]
    fn a_missing_episodes_folder_lists_nothing() {
        let d = RunDir::new(std::env::temp_dir().join(format!("gam-rundir-none-{}", std::process::id())));
        assert!(d.list_episodes().is_ok_and(|v| v.is_empty()));
    }
}
