//! Fuzzes every decoder a peer's bytes reach: the JSON control messages of each role and
//! the framed (`GAMB`) frame, track and select requests. Any input must give a value or an
//! error, never a panic, an overflow or an allocation the input did not pay for.
#![no_main]

use gam_core::codec;
use gam_core::planner_wire::{decode_select_request, PlannerSelectReply};
use gam_core::robot_info::RobotInfo;
use gam_core::skill_wire::{decode_track_request, SkillGoal, SkillReply, TrackReply, TrackerReinit};
use gam_core::wire::{Frame, TruthReply};
use libfuzzer_sys::fuzz_target;

fn all(bytes: &[u8]) {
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

fuzz_target!(|data: &[u8]| {
    all(data);
    // The same bytes as the header of a framed message with a correct length, so that
    // the blob checks are reached without the fuzzer finding the framing first.
    if let Some(split) = data.iter().position(|&b| b == 0) {
        let (header, rest) = data.split_at(split);
        let mut framed = b"GAMB".to_vec();
        framed.extend_from_slice(&(header.len() as u32).to_le_bytes());
        framed.extend_from_slice(header);
        framed.extend_from_slice(&rest[1..]);
        all(&framed);
    }
});
