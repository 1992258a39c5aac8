//! Fuzzes every decoder a peer's bytes reach: the JSON control messages of each role and
//! the framed (`GAMB`) frame, track and select requests. Any input must give a value or an
//! error, never a panic, an overflow or an allocation the input did not pay for.
#![no_main]

use libfuzzer_sys::fuzz_target;

#[path = "../../tests/support/decoders.rs"]
mod decoders;

use decoders::decode_all as all;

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
