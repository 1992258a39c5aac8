//! Reading a recording back: its entities and components, chunk by chunk.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use crate::rr;
use crate::{RecordingError, TIMELINE_SIM, TIMELINE_STEP};

/// What a recording file holds for one entity.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EntitySummary {
    /// Component identifiers logged (`Points2D:positions`, ...).
    pub components: BTreeSet<String>,
    /// Rows logged, static ones included.
    pub rows: usize,
    /// Whether some of it was logged static.
    pub has_static: bool,
    /// The `step` timeline values it has data at.
    pub steps: BTreeSet<i64>,
    /// The `sim_time` values it has data at, nanoseconds.
    pub sim_times_ns: BTreeSet<i64>,
}

/// What a recording file holds: its entities, read back chunk by chunk.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordingSummary {
    /// The recording (episode) ids found.
    pub recording_ids: BTreeSet<String>,
    /// Entity path -> what it holds.
    pub entities: BTreeMap<String, EntitySummary>,
    /// Chunks read.
    pub chunks: usize,
}

impl RecordingSummary {
    /// The largest `step` value of the recording.
    pub fn last_step(&self) -> Option<i64> {
        self.entities.values().filter_map(|e| e.steps.iter().next_back().copied()).max()
    }
}

/// Reads a `.rrd` file back and summarises its chunks per entity (paths without the
/// leading `/`, as the module docs write them). A file without chunks is an error.
pub fn inspect(path: &Path) -> Result<RecordingSummary, RecordingError> {
    use re_log_encoding::DecoderApp;
    use rr::log::{Chunk, LogMsg};
    let read_err = |reason: String| RecordingError::Read { path: path.to_owned(), reason };
    let file = std::fs::File::open(path).map_err(|e| read_err(e.to_string()))?;
    let decoder = DecoderApp::decode_eager(std::io::BufReader::new(file)).map_err(|e| read_err(e.to_string()))?;
    let mut out = RecordingSummary::default();
    let step_tl = rr::TimelineName::from(TIMELINE_STEP);
    let sim_tl = rr::TimelineName::from(TIMELINE_SIM);
    for msg in decoder {
        let msg = msg.map_err(|e| read_err(e.to_string()))?;
        let LogMsg::ArrowMsg(store, arrow) = msg else { continue };
        out.recording_ids.insert(store.recording_id().to_string());
        let chunk = Chunk::from_arrow_msg(&arrow).map_err(|e| read_err(e.to_string()))?;
        out.chunks += 1;
        let entity = chunk.entity_path().to_string();
        let e = out.entities.entry(entity.trim_start_matches('/').to_owned()).or_default();
        e.rows += chunk.num_rows();
        e.has_static |= chunk.is_static();
        for d in chunk.component_descriptors() {
            e.components.insert(d.component.to_string());
        }
        if let Some(col) = chunk.timelines().get(&step_tl) {
            e.steps.extend(col.times_raw().iter().copied());
        }
        if let Some(col) = chunk.timelines().get(&sim_tl) {
            e.sim_times_ns.extend(col.times_raw().iter().copied());
        }
    }
    if out.chunks == 0 {
        return Err(read_err("no data in it: not a rerun recording, or an empty one".into()));
    }
    Ok(out)
}
