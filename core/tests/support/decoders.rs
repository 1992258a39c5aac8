//! Every decoder a peer's bytes reach, in one call: shared by the property test
//! (`core/tests/decoders_never_panic.rs`) and the fuzz target (`core/fuzz`).

use gam_core::codec;
use gam_core::planner_wire::{decode_select_request, PlannerSelectReply};
use gam_core::robot_info::RobotInfo;
use gam_core::skill_wire::{decode_track_request, SkillGoal, SkillReply, TrackReply, TrackerReinit};
use gam_core::wire::{Frame, TruthReply};

/// Decodes `bytes` as every message; each gives a value or an error (never a panic).
pub fn decode_all(bytes: &[u8]) {
    let _ = codec::decode_json::<SkillGoal>(bytes);
    let _ = codec::decode_json::<SkillReply>(bytes);
    let _ = codec::decode_json::<TrackerReinit>(bytes);
    let _ = codec::decode_json::<TrackReply>(bytes);
    let _ = codec::decode_json::<TruthReply>(bytes);
    let _ = codec::decode_json::<RobotInfo>(bytes);
    let _ = codec::decode_json::<PlannerSelectReply>(bytes);
    let _ = Frame::decode(bytes);
    let _ = decode_track_request(bytes);
    let _ = decode_select_request(bytes);
}
