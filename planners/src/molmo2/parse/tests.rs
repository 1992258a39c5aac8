use super::*;
use proptest::prelude::*;

fn one(w: u32, h: u32) -> Vec<ImageInfo> {
    vec![ImageInfo::current(w, h)]
}

fn near(p: PixelPoint, x_px: f64, y_px: f64) -> bool {
    (p.x_px - x_px).abs() < 1e-9 && (p.y_px - y_px).abs() < 1e-9
}

#[test]
fn official_example_reads_two_points_on_the_single_image() {
    let a = parse_answer(r#"<points coords="1 1 900 400 2 911 800">mug</points>"#, &one(1000, 500));
    assert_eq!(a.format, Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Points, separator: None }));
    assert_eq!(a.format.map(|f| f.name()), Some("molmo2-points"));
    assert!(a.dropped.is_empty(), "{:?}", a.dropped);
    assert!(!a.none);
    assert_eq!(a.points.len(), 2);
    assert!(near(a.points[0].point, 899.5, 199.5), "{:?}", a.points[0]);
    assert!(near(a.points[1].point, 910.5, 399.5), "{:?}", a.points[1]);
    assert_eq!((a.points[0].object_id, a.points[1].object_id), (1, 2));
    assert!(a.points.iter().all(|p| p.label == "mug" && p.image == 1 && p.alt.is_none() && p.stamp_s.is_none()));
}

#[test]
fn official_none_answer_sets_none() {
    let a = parse_answer("There are none.", &one(640, 480));
    assert!(a.none);
    assert!(a.points.is_empty() && a.dropped.is_empty() && a.format.is_none());
    assert!(parse_answer("there are NONE in the image", &one(640, 480)).none);
    assert!(!parse_answer("There are 2 mugs.", &one(640, 480)).none);
}

#[test]
fn official_molmo1_point_reads_on_0_to_100() {
    let a = parse_answer(r#"<point x="61.5" y="40.6" alt="a mug">mug</point>"#, &one(640, 480));
    assert_eq!(a.format, Some(AnswerFormat::Molmo1Point));
    assert_eq!(a.points.len(), 1);
    let p = &a.points[0];
    assert!(near(p.point, 0.615 * 640.0 - 0.5, 0.406 * 480.0 - 0.5), "{p:?}");
    assert_eq!((p.object_id, p.label.as_str(), p.alt.as_deref()), (1, "mug", Some("a mug")));
}

#[test]
fn official_molmo1_points_read_each_index() {
    let text = r#"<points x1="10" y1="20" x2="30.5" y2="40" x3="50" y3="60.25" alt="blocks">blocks</points>"#;
    let a = parse_answer(text, &one(200, 100));
    assert_eq!(a.format, Some(AnswerFormat::Molmo1Points));
    let ids: Vec<u32> = a.points.iter().map(|p| p.object_id).collect();
    assert_eq!(ids, vec![1, 2, 3]);
    assert!(near(a.points[0].point, 19.5, 19.5));
    assert!(near(a.points[1].point, 60.5, 39.5));
    assert!(near(a.points[2].point, 99.5, 59.75));
    assert!(a.points.iter().all(|p| p.alt.as_deref() == Some("blocks")));
}

#[test]
fn several_points_keep_answer_order_and_ids() {
    let a =
        parse_answer(r#"<points coords="1 1 100 100 2 200 200 3 300 300 4 400 400">cubes</points>"#, &one(100, 100));
    let ids: Vec<u32> = a.points.iter().map(|p| p.object_id).collect();
    assert_eq!(ids, vec![1, 2, 3, 4]);
    assert!(near(a.points[3].point, 39.5, 39.5));
}

#[test]
fn alt_attribute_is_kept() {
    let a = parse_answer(r#"<points alt="the red block" coords="1 1 250 750">red block</points>"#, &one(400, 400));
    assert_eq!(a.points.len(), 1);
    assert_eq!(a.points[0].alt.as_deref(), Some("the red block"));
    assert_eq!(a.points[0].label, "red block");
    assert!(near(a.points[0].point, 99.5, 299.5));
    // A `>` inside the quoted alt does not end the tag.
    let a = parse_answer(r#"<points alt="a > b" coords="1 1 500 500">x</points>"#, &one(100, 100));
    assert_eq!(a.points.len(), 1);
    assert_eq!(a.points[0].alt.as_deref(), Some("a > b"));
}

fn context_then_current() -> Vec<ImageInfo> {
    vec![ImageInfo::context(320, 240), ImageInfo::context(320, 240), ImageInfo::current(640, 480)]
}

#[test]
fn html_v2_keeps_the_current_image_and_reports_context_points() {
    let text = r#"<points coords="1 1 100 100;3 2 500 500 3 250 750">cup</points>"#;
    let a = parse_answer(text, &context_then_current());
    assert_eq!(
        a.format,
        Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Points, separator: Some(GroupSeparator::Semicolon) })
    );
    assert_eq!(a.format.map(|f| f.name()), Some("molmo2-points-html-v2"));
    assert_eq!(a.points.len(), 2);
    assert!(a.points.iter().all(|p| p.image == 3));
    assert!(near(a.points[0].point, 319.5, 239.5));
    assert!(near(a.points[1].point, 159.5, 359.5));
    assert_eq!(a.dropped.len(), 1);
    let d = &a.dropped[0];
    assert_eq!(d.reason, DropReason::ContextImage { image: 1 });
    assert_eq!((d.image, d.object_id), (Some(1), Some(1)));
    assert!(near(d.point.unwrap(), 31.5, 23.5), "{d:?}");
    assert_eq!(d.raw, "1 100 100");
}

#[test]
fn html_v1_tab_groups_read_the_same() {
    let text = "<points coords=\"1 1 100 100\t2 2 200 200\t3 3 500 500\">cup</points>";
    let a = parse_answer(text, &context_then_current());
    assert_eq!(a.format, Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Points, separator: Some(GroupSeparator::Tab) }));
    assert_eq!(a.format.map(|f| f.name()), Some("molmo2-points-html-v1"));
    assert_eq!(a.points.len(), 1);
    assert_eq!((a.points[0].image, a.points[0].object_id), (3, 3));
    let reasons: Vec<DropReason> = a.dropped.iter().map(|d| d.reason).collect();
    assert_eq!(reasons, vec![DropReason::ContextImage { image: 1 }, DropReason::ContextImage { image: 2 }]);
}

#[test]
fn tracks_match_timestamps_to_frames() {
    let images = [ImageInfo::context(100, 100).with_stamp_s(0.0), ImageInfo::current(200, 100).with_stamp_s(0.5)];
    let text = "<tracks coords=\"0.0 1 100 200 2 300 400\t0.5 1 150 250\t2.0 1 500 500\">ball</tracks>";
    let a = parse_answer(text, &images);
    assert_eq!(a.format, Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Tracks, separator: Some(GroupSeparator::Tab) }));
    assert_eq!(a.points.len(), 1);
    let p = &a.points[0];
    assert_eq!((p.image, p.object_id, p.stamp_s), (2, 1, Some(0.5)));
    assert!(near(p.point, 29.5, 24.5));
    let reasons: Vec<DropReason> = a.dropped.iter().map(|d| d.reason).collect();
    assert_eq!(
        reasons,
        vec![
            DropReason::ContextImage { image: 1 },
            DropReason::ContextImage { image: 1 },
            DropReason::NoFrameAt { stamp_s: 2.0 }
        ]
    );
    // Timestamps in `<points>` (video pointing) work the same, with `;`.
    let a = parse_answer(r#"<points coords="0.5 1 500 500;0.0 2 100 100">ball</points>"#, &images);
    assert_eq!(a.points.len(), 1);
    assert_eq!(a.points[0].stamp_s, Some(0.5));
    // Frames without stamps match no timestamp.
    let a = parse_answer(r#"<tracks coords="0.5 1 500 500">ball</tracks>"#, &one(100, 100));
    assert_eq!(a.dropped[0].reason, DropReason::NoFrameAt { stamp_s: 0.5 });
}

#[test]
fn answers_wrapped_in_sentences_are_read() {
    let images = one(1000, 1000);
    let a = parse_answer(
        r#"Counting the <points coords="1 1 500 500 2 600 600">red blocks</points> shows a total of 2."#,
        &images,
    );
    assert_eq!(a.points.len(), 2);
    assert_eq!(a.points[0].label, "red blocks");
    let a = parse_answer(r#"There are 1 <points alt="cup" coords="1 1 010 020">cup</points>."#, &images);
    assert_eq!(a.points.len(), 1);
    assert!(near(a.points[0].point, 9.5, 19.5));
    let a = parse_answer("Sure!\nThe mug is here: <point x=\"50\" y=\"50\" alt=\"mug\">mug</point>. Done.", &images);
    assert_eq!(a.points.len(), 1);
    // Two tags in one answer: both read; the format is the first one's.
    let a = parse_answer(
        r#"<points coords="1 1 100 100">a</points> and <tracks coords="0.0 1 200 200">b</tracks>"#,
        &[ImageInfo::current(10, 10).with_stamp_s(0.0)],
    );
    assert_eq!(a.points.len(), 2);
    assert_eq!((a.points[0].label.as_str(), a.points[1].label.as_str()), ("a", "b"));
    assert_eq!(a.format, Some(AnswerFormat::Molmo2 { tag: Molmo2Tag::Points, separator: None }));
}

#[test]
fn points_outside_the_image_are_dropped() {
    let a = parse_answer(r#"<points coords="1 1 1200 400 2 500 1001 3 1000 000">x</points>"#, &one(100, 50));
    assert_eq!(a.points.len(), 1, "{a:?}");
    assert!(near(a.points[0].point, 99.0, 0.0), "the far edge clamps onto the last pixel: {:?}", a.points[0]);
    let reasons: Vec<DropReason> = a.dropped.iter().map(|d| d.reason).collect();
    assert_eq!(reasons, vec![DropReason::OutsideImage, DropReason::OutsideImage]);
    assert_eq!(a.dropped[0].object_id, Some(1));
    let a = parse_answer(
        r#"<point x="100.5" y="10">x</point><points x1="99" y1="101" x2="100" y2="0">y</points>"#,
        &one(10, 10),
    );
    assert_eq!(a.points.len(), 1);
    assert!(near(a.points[0].point, 9.0, 0.0));
    assert_eq!(a.dropped.len(), 2);
    assert!(a.dropped.iter().all(|d| d.reason == DropReason::OutsideImage));
    // An image of zero size holds no point.
    let a = parse_answer(r#"<points coords="1 1 500 500">x</points>"#, &one(0, 10));
    assert_eq!(a.dropped[0].reason, DropReason::OutsideImage);
}

#[test]
fn prefixes_naming_no_image_are_dropped() {
    let images = [ImageInfo::context(10, 10), ImageInfo::current(10, 10)];
    let a =
        parse_answer(r#"<points coords="3 1 500 500;0 2 500 500;99999999999999999999999 3 1 1">x</points>"#, &images);
    assert!(a.points.is_empty());
    assert_eq!(a.dropped.len(), 3);
    assert!(a.dropped.iter().all(|d| d.reason == DropReason::NoSuchImage), "{:?}", a.dropped);
    let a = parse_answer(r#"<points coords="1 1 500 500">x</points>"#, &[]);
    assert_eq!(a.dropped[0].reason, DropReason::NoSuchImage);
}

#[test]
fn a_single_image_group_without_prefix_is_read_when_unambiguous() {
    let a = parse_answer(r#"<points coords="1 900 400 2 100 200">mug</points>"#, &one(1000, 1000));
    assert_eq!(a.points.len(), 2, "{a:?}");
    assert!(near(a.points[0].point, 899.5, 399.5));
    assert_eq!(a.points[1].object_id, 2);
    // With several images the group keeps its prefix: image 1, a pair without an id.
    let images = [ImageInfo::context(10, 10), ImageInfo::current(10, 10)];
    let a = parse_answer(r#"<points coords="1 900 400">mug</points>"#, &images);
    assert!(a.points.is_empty());
    assert_eq!(a.dropped[0].reason, DropReason::ContextImage { image: 1 });
    // Ids not running 1, 2, ...: a truncated prefixed group, not prefix-less triples.
    let a = parse_answer(r#"<points coords="1 1 900 400 2 911">mug</points>"#, &one(1000, 1000));
    assert_eq!(a.points.len(), 1);
    assert_eq!(a.dropped.len(), 1);
    assert_eq!((a.dropped[0].reason, a.dropped[0].object_id), (DropReason::Malformed, Some(2)));
}

#[test]
fn molmo1_with_several_images_is_read_on_the_current_one() {
    let images = [ImageInfo::context(10, 10), ImageInfo::current(200, 100)];
    for text in [r#"<point x="50" y="50">mug</point>"#, r#"<point x="50" y="50" alt="mug"/>"#] {
        let a = parse_answer(text, &images);
        assert!(a.dropped.is_empty(), "{text}: {a:?}");
        assert_eq!((a.points.len(), a.points[0].image), (1, 2), "{text}");
        assert!(a.points[0].image_assumed);
        assert!(near(a.points[0].point, 99.5, 49.5), "{:?}", a.points[0]);
    }
    // Recorded as assumed; a point that names its image is not.
    let v = serde_json::to_value(parse_answer(r#"<point x="50" y="50">m</point>"#, &images)).unwrap();
    assert_eq!(v["points"][0]["image_assumed"], true);
    let v = serde_json::to_value(parse_answer(r#"<points coords="2 1 500 500">m</points>"#, &images)).unwrap();
    assert!(v["points"][0].get("image_assumed").is_none(), "{v}");
    // With no current image, or two, the point names no image.
    let none_current = [ImageInfo::context(10, 10), ImageInfo::context(10, 10)];
    let two_current = [ImageInfo::current(10, 10), ImageInfo::current(10, 10)];
    for images in [&none_current[..], &two_current[..]] {
        let a = parse_answer(r#"<point x="50" y="50">mug</point>"#, images);
        assert!(a.points.is_empty());
        assert_eq!(a.dropped[0].reason, DropReason::NoImageIndex);
    }
}

#[test]
fn image_then_pairs_without_ids_are_read() {
    let images = [ImageInfo::context(1000, 1000), ImageInfo::current(1000, 1000)];
    let a = parse_answer(r#"<points coords="2 313 576">mug</points>"#, &images);
    assert!(a.dropped.is_empty(), "{a:?}");
    assert_eq!((a.points.len(), a.points[0].image, a.points[0].object_id), (1, 2, 1));
    assert!(near(a.points[0].point, 312.5, 575.5), "{:?}", a.points[0]);
    // Two pairs (5 numbers); with groups per image.
    let a = parse_answer(r#"<points coords="1 100 100;2 313 576 600 700">m</points>"#, &images);
    let ids: Vec<u32> = a.points.iter().map(|p| p.object_id).collect();
    assert_eq!(ids, vec![1, 2]);
    assert!(near(a.points[1].point, 599.5, 699.5));
    assert_eq!(a.dropped[0].reason, DropReason::ContextImage { image: 1 });
    // 1 + 6 numbers are two triples, not three pairs.
    let a = parse_answer(r#"<points coords="2 1 100 100 2 200 200">m</points>"#, &images);
    assert_eq!(a.points.iter().map(|p| p.object_id).collect::<Vec<_>>(), vec![1, 2]);
    assert!(near(a.points[1].point, 199.5, 199.5));
    // Unpadded numbers stay a truncated triple.
    let a = parse_answer(r#"<points coords="2 31 57">m</points>"#, &images);
    assert!(a.points.is_empty());
    assert_eq!(a.dropped[0].reason, DropReason::Malformed);
}

#[test]
fn four_digit_coordinates_are_read() {
    let a = parse_answer(r#"<points coords="1 1 0512 1000">m</points>"#, &one(1000, 1000));
    assert!(a.dropped.is_empty(), "{a:?}");
    assert!(near(a.points[0].point, 511.5, 999.0), "{:?}", a.points[0]);
    let a = parse_answer(r#"<points coords="1 1 1001 0100">m</points>"#, &one(1000, 1000));
    assert_eq!(a.dropped[0].reason, DropReason::OutsideImage);
}

#[test]
fn malformed_and_partial_tags_are_reported_not_read() {
    let images = one(100, 100);
    let cases: &[(&str, usize)] = &[
        (r#"<points coords="1 1 900 40"#, 1),            // truncated inside the attribute
        (r#"<points coords="1 1 900 400""#, 1),          // truncated before `>`
        (r#"<points coords="1 1 900">mug</points>"#, 1), // incomplete triple
        (r#"<points coords="1">mug</points>"#, 1),       // a prefix alone
        (r#"<points>mug</points>"#, 1),                  // no coordinates
        (r#"<points coords="1 1 abc 400">m</points>"#, 1),
        (r#"<points coords="1 x 100 400">m</points>"#, 1),
        (r#"<points coords="x 1 100 400">m</points>"#, 1),
        (r#"<tracks coords="x.y 1 100 400">m</tracks>"#, 1),
        (r#"<point x="nan" y="inf">m</point>"#, 1),
        (r#"<point x="-5" y="1e3">m</point>"#, 1),
        (r#"<point x="5">m</point>"#, 1),
        (r#"<tracks x="5" y="5">m</tracks>"#, 1),
    ];
    for &(text, n) in cases {
        let a = parse_answer(text, &images);
        assert!(a.points.is_empty(), "{text}: {a:?}");
        assert_eq!(a.dropped.len(), n, "{text}: {a:?}");
        assert!(a.dropped.iter().all(|d| d.reason == DropReason::Malformed), "{text}: {a:?}");
    }
    // Not pointing tags at all.
    for text in ["<pointer x=\"5\" y=\"5\">", "<p>points</p>", "< points coords=\"1 1 1 1\">", "a < b", "<", ""] {
        let a = parse_answer(text, &images);
        assert!(a.points.is_empty() && a.dropped.is_empty() && a.format.is_none(), "{text}: {a:?}");
    }
    // A tag without its closing tag still reads; a self-closing one too.
    let a = parse_answer(r#"<points coords="1 1 500 500">mug"#, &images);
    assert_eq!((a.points.len(), a.points[0].label.as_str()), (1, ""));
    let a = parse_answer(r#"<points coords="1 1 500 500"/> and <points coords="1 1 100 100"/>"#, &images);
    assert_eq!(a.points.len(), 2);
    // Long raw text is clipped in the record.
    let long = format!("<points coords=\"1 1 {}", "5".repeat(1000));
    assert_eq!(parse_answer(&long, &images).dropped[0].raw.chars().count(), RAW_CHARS);
}

#[test]
fn the_record_serialises_and_reads_back() {
    let a = parse_answer(
        r#"<points alt="c" coords="1 1 100 100;2 2 500 500;7 3 1 1">cup</points> There are none."#,
        &[ImageInfo::context(10, 10), ImageInfo::current(10, 10)],
    );
    let json = serde_json::to_value(&a).unwrap();
    assert_eq!(json["format"]["kind"], "molmo2");
    assert_eq!(json["dropped"][0]["reason"]["reason"], "context_image");
    assert_eq!(json["dropped"][1]["reason"]["reason"], "no_such_image");
    let back: ParsedAnswer = serde_json::from_value(json).unwrap();
    assert_eq!(back, a);
}

#[test]
fn format_points_writes_the_official_form() {
    let cur = [PixelPoint::new(899.5, 199.5), PixelPoint::new(910.5, 399.5)];
    let g = [ImagePoints { image: 1, width_px: 1000, height_px: 500, points: &cur }];
    assert_eq!(
        format_points("mug", None, &g, GroupSeparator::Semicolon),
        r#"<points coords="1 1 900 400 2 911 800">mug</points>"#
    );
    let ctx = [PixelPoint::new(0.0, 0.0)];
    let g = [
        ImagePoints { image: 1, width_px: 10, height_px: 10, points: &ctx },
        ImagePoints { image: 2, width_px: 1000, height_px: 500, points: &cur },
    ];
    assert_eq!(
        format_points("mug", Some("a mug"), &g, GroupSeparator::Tab),
        "<points alt=\"a mug\" coords=\"1 1 050 050\t2 2 900 400 3 911 800\">mug</points>"
    );
    assert_eq!(format_points("mug", None, &[], GroupSeparator::Tab), "There are none.");
}

/// Text made of the answer grammar's pieces, to reach deep into the parser.
fn answerish() -> impl Strategy<Value = String> {
    let piece = prop_oneof![
        Just("<points".to_owned()),
        Just("<tracks".to_owned()),
        Just("<point".to_owned()),
        Just(" coords=\"".to_owned()),
        Just(" alt=\"".to_owned()),
        Just(" x=\"".to_owned()),
        Just(" y=\"".to_owned()),
        Just(" x1=\"".to_owned()),
        Just(" y1=\"".to_owned()),
        Just(" x2=\"".to_owned()),
        Just(" y2=\"".to_owned()),
        Just("<point x=\"50\" y=\"50\"/>".to_owned()),
        Just("<points coords=\"2 313 576\">".to_owned()),
        Just("\"".to_owned()),
        Just(">".to_owned()),
        Just("/>".to_owned()),
        Just("</points>".to_owned()),
        Just("</tracks>".to_owned()),
        Just("</point>".to_owned()),
        Just(" ".to_owned()),
        Just(";".to_owned()),
        Just("\t".to_owned()),
        Just(".".to_owned()),
        Just("There are none.".to_owned()),
        "[0-9]{1,5}",
        "[0-9 ;\t.]{1,12}",
        "\\PC{1,3}",
    ];
    prop::collection::vec(piece, 0..40).prop_map(|v| v.concat())
}

fn images_strategy() -> impl Strategy<Value = Vec<ImageInfo>> {
    let image =
        (0u32..3000, 0u32..3000, any::<bool>(), prop::option::of(0.0f64..5.0)).prop_map(|(w, h, current, s)| {
            ImageInfo { width_px: w, height_px: h, current, stamp_s: s.map(|s| (s * 10.0).round() / 10.0) }
        });
    prop::collection::vec(image, 0..4)
}

fn check_inside(a: &ParsedAnswer, images: &[ImageInfo]) -> Result<(), TestCaseError> {
    for p in &a.points {
        let info = p.image.checked_sub(1).and_then(|i| images.get(i));
        prop_assert!(info.is_some(), "{p:?} names no image");
        let info = info.unwrap();
        prop_assert!(info.current, "{p:?} is on a context image");
        prop_assert!(p.point.is_inside(info.width_px, info.height_px), "{p:?} lies outside {info:?}");
        prop_assert!(p.point.pixel(info.width_px, info.height_px).is_some());
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(
        std::env::var("GAM_PROPTEST_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(2000)
    ))]

    #[test]
    fn parsing_never_panics_on_arbitrary_strings(text in "\\PC*", images in images_strategy()) {
        let a = parse_answer(&text, &images);
        check_inside(&a, &images)?;
    }

    #[test]
    fn parsing_never_panics_on_answer_like_text(text in answerish(), images in images_strategy()) {
        let a = parse_answer(&text, &images);
        check_inside(&a, &images)?;
    }

    #[test]
    fn returned_points_lie_inside_the_image(
        values in prop::collection::vec((0u32..10, 0u32..1500, 0u32..1500), 1..8),
        prefix in 0usize..4,
        images in images_strategy(),
    ) {
        let coords: Vec<String> = values.iter().map(|(id, x, y)| format!("{id} {x:03} {y:03}")).collect();
        let text = format!("<points coords=\"{prefix} {}\">x</points>", coords.join(" "));
        let a = parse_answer(&text, &images);
        check_inside(&a, &images)?;
        prop_assert_eq!(a.points.len() + a.dropped.len(), values.len());
    }

    #[test]
    fn image_then_pairs_give_one_point_or_drop_each(
        pairs in prop::collection::vec((0u32..1500, 0u32..1500), 1..8),
        prefix in 0usize..4,
        images in images_strategy(),
    ) {
        // 2k numbers after the prefix with 2k not a multiple of 3 are pairs: k = 3j loses one.
        let mut pairs = pairs;
        if pairs.len() % 3 == 0 {
            pairs.pop();
        }
        let coords: Vec<String> = pairs.iter().map(|(x, y)| format!("{x:03} {y:03}")).collect();
        let text = format!("<points coords=\"{prefix} {}\">x</points>", coords.join(" "));
        let a = parse_answer(&text, &images);
        check_inside(&a, &images)?;
        // On a single image, "1 X Y" may also read as prefix-less triples; the count holds.
        if !(images.len() == 1 && pairs.len() == 1) {
            prop_assert_eq!(a.points.len() + a.dropped.len(), pairs.len(), "{}", text);
        }
    }

    #[test]
    fn formatted_points_parse_back_within_a_pixel(
        w in 1u32..=1000,
        h in 1u32..=1000,
        fractions in prop::collection::vec((0.0f64..1.0, 0.0f64..1.0), 1..6),
        context in prop::collection::vec((0.0f64..1.0, 0.0f64..1.0), 0..3),
        html_v2 in any::<bool>(),
    ) {
        let to_px = |v: &[(f64, f64)], w: u32, h: u32| -> Vec<PixelPoint> {
            v.iter().map(|(fx, fy)| PixelPoint::new(fx * f64::from(w) - 0.5, fy * f64::from(h) - 0.5)).collect()
        };
        let cur = to_px(&fractions, w, h);
        let ctx = to_px(&context, 320, 240);
        let groups = [
            ImagePoints { image: 1, width_px: 320, height_px: 240, points: &ctx },
            ImagePoints { image: 2, width_px: w, height_px: h, points: &cur },
        ];
        let sep = if html_v2 { GroupSeparator::Semicolon } else { GroupSeparator::Tab };
        let text = format!("Counting the {} shows a total of {}.", format_points("it", None, &groups, sep), cur.len());
        let images = [ImageInfo::context(320, 240), ImageInfo::current(w, h)];
        let a = parse_answer(&text, &images);
        prop_assert_eq!(a.points.len(), cur.len(), "{}", text);
        prop_assert_eq!(a.dropped.len(), ctx.len(), "{}", text);
        for (got, want) in a.points.iter().zip(&cur) {
            prop_assert!((got.point.x_px - want.x_px).abs() <= 1.0, "{:?} vs {:?} in {}", got, want, text);
            prop_assert!((got.point.y_px - want.y_px).abs() <= 1.0, "{:?} vs {:?} in {}", got, want, text);
        }
        check_inside(&a, &images)?;
    }
}
