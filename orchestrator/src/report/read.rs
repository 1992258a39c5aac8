//! Reading `episodes.jsonl` and `report.json`.

use std::path::Path;

use super::model::{Report, ReportError};
use crate::episode::{EpisodeLine, EPISODE_LINE_VERSION};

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
