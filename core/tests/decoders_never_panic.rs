//! Every decoder a peer's bytes reach gives a value or an error, never a panic: arbitrary
//! bytes, a real framed frame with bytes changed, and framed headers whose sizes lie (the
//! inputs `core/fuzz` runs for minutes, here a few thousand per property in every test
//! run). `GAM_PROPTEST_CASES` sets the count.

#![allow(clippy::unwrap_used)]

#[path = "support/decoders.rs"]
mod decoders;

use decoders::decode_all;
use gam_core::wire::{Frame, FrameHeader, PROTOCOL_VERSION};
use gam_core::{DepthImage, InstanceImage, Intrinsics, Pose, Rgb8Image};
use proptest::prelude::*;

fn small_frame() -> Vec<u8> {
    let (w, h) = (4, 3);
    Frame {
        header: FrameHeader {
            v: PROTOCOL_VERSION,
            camera: "front".into(),
            seq: 7,
            stamp_s: 0.7,
            intrinsics: Intrinsics::from_hfov(w, h, 1.0),
            T_base_camera: Pose::identity(),
        },
        rgb: Rgb8Image::filled(w, h, 9),
        depth: DepthImage::filled(w, h, 1.25),
        instance: Some(InstanceImage::filled(w, h, 3)),
    }
    .encode()
}

fn cases() -> u32 {
    std::env::var("GAM_PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(2000)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases()))]

    #[test]
    fn arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        decode_all(&bytes);
    }

    #[test]
    fn a_frame_with_bytes_changed(edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8)) {
        let mut bytes = small_frame();
        for (at, b) in edits {
            let i = at.index(bytes.len());
            bytes[i] = b;
        }
        decode_all(&bytes);
    }

    #[test]
    fn framed_headers_whose_sizes_lie(
        shape in proptest::collection::vec(any::<usize>(), 0..4),
        offset in any::<usize>(),
        nbytes in any::<usize>(),
        width_px in any::<u32>(),
        height_px in any::<u32>(),
    ) {
        let header = serde_json::json!({
            "v": PROTOCOL_VERSION, "camera": "front", "seq": 0, "stamp_s": 0.0,
            "intrinsics": {"width_px": width_px, "height_px": height_px, "fx_px": 1.0, "fy_px": 1.0, "cx_px": 0.5, "cy_px": 0.5},
            "T_base_camera": {"translation_m": [0.0, 0.0, 0.0], "rotation_wxyz": [1.0, 0.0, 0.0, 0.0]},
            "blobs": [{"name": "rgb", "dtype": "u8", "shape": shape, "offset": offset, "nbytes": nbytes}],
        });
        let header = serde_json::to_vec(&header).unwrap();
        let mut bytes = b"GAMB".to_vec();
        bytes.extend_from_slice(&(header.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&header);
        bytes.extend_from_slice(&[0; 64]);
        decode_all(&bytes);
    }
}

/// The framed frame above decodes: the properties start from a valid message.
#[test]
fn the_starting_frame_is_valid() {
    let f = Frame::decode(&small_frame()).unwrap();
    assert_eq!((f.rgb.width_px, f.depth.data[0], f.instance.unwrap().data[0]), (4, 1.25, 3));
}
