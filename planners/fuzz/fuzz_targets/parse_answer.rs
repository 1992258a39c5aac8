//! Fuzzes the Molmo2 answer parser: any bytes, read as lossy UTF-8, with a few prompt
//! layouts; it must never panic, and every point it returns must lie on its image.
#![no_main]

use gam_planners::molmo2::{parse_answer, ImageInfo};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let layouts: [&[ImageInfo]; 4] = [
        &[ImageInfo::current(640, 480)],
        &[ImageInfo::context(320, 240).with_stamp_s(0.0), ImageInfo::current(1280, 720).with_stamp_s(0.5)],
        &[ImageInfo::current(1, 1), ImageInfo::context(0, 0)],
        &[],
    ];
    for images in layouts {
        let parsed = parse_answer(&text, images);
        for p in &parsed.points {
            let info = images.get(p.image - 1).expect("a kept point names an image of the prompt");
            assert!(info.current, "a kept point is on a current image");
            assert!(p.point.is_inside(info.width_px, info.height_px), "{p:?} lies outside {info:?}");
        }
    }
});
