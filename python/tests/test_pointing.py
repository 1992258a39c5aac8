"""gam_peer.pointing: the Molmo2 / Molmo 1 answer parser, on the answers gam's Rust
parser is tested with (planners/src/molmo2/parse/tests.rs), plus a randomised check
that it never raises and only returns points inside the current image."""

from __future__ import annotations

import random
from typing import Optional

import pytest

from gam_peer.pointing import RAW_CHARS, DropReason, ImageInfo, ParsedAnswer, parse_answer


def one(w: int, h: int) -> list[ImageInfo]:
    return [ImageInfo(w, h, True)]


def ctx(w: int, h: int, stamp_s: Optional[float] = None) -> ImageInfo:
    return ImageInfo(w, h, False, stamp_s)


def cur(w: int, h: int, stamp_s: Optional[float] = None) -> ImageInfo:
    return ImageInfo(w, h, True, stamp_s)


def near(a: ParsedAnswer, k: int, x_px: float, y_px: float) -> bool:
    p = a.points[k].point
    return abs(p.x_px - x_px) < 1e-9 and abs(p.y_px - y_px) < 1e-9


def reasons(a: ParsedAnswer) -> list[DropReason]:
    return [d.reason for d in a.dropped]


def test_the_official_example_reads_two_points_on_the_single_image() -> None:
    a = parse_answer('<points coords="1 1 900 400 2 911 800">mug</points>', one(1000, 500))
    assert a.format == {"kind": "molmo2", "tag": "points", "separator": None}
    assert a.dropped == [] and not a.none
    assert len(a.points) == 2 and near(a, 0, 899.5, 199.5) and near(a, 1, 910.5, 399.5), a.points
    assert [p.object_id for p in a.points] == [1, 2]
    assert all(p.label == "mug" and p.image == 1 and p.alt is None and p.stamp_s is None for p in a.points)


def test_there_are_none_sets_none() -> None:
    a = parse_answer("There are none.", one(640, 480))
    assert a.none and a.points == [] and a.dropped == [] and a.format is None
    assert parse_answer("there are NONE in the image", one(640, 480)).none
    assert not parse_answer("There are 2 mugs.", one(640, 480)).none


def test_molmo1_points_read_on_0_to_100() -> None:
    a = parse_answer('<point x="61.5" y="40.6" alt="a mug">mug</point>', one(640, 480))
    assert a.format == {"kind": "molmo1_point"}
    assert len(a.points) == 1 and near(a, 0, 0.615 * 640 - 0.5, 0.406 * 480 - 0.5)
    p = a.points[0]
    assert (p.object_id, p.label, p.alt) == (1, "mug", "a mug")
    text = '<points x1="10" y1="20" x2="30.5" y2="40" x3="50" y3="60.25" alt="blocks">blocks</points>'
    a = parse_answer(text, one(200, 100))
    assert a.format == {"kind": "molmo1_points"}
    assert [p.object_id for p in a.points] == [1, 2, 3]
    assert near(a, 0, 19.5, 19.5) and near(a, 1, 60.5, 39.5) and near(a, 2, 99.5, 59.75)
    assert all(p.alt == "blocks" for p in a.points)


def test_several_points_keep_answer_order_and_ids_and_alt() -> None:
    a = parse_answer('<points coords="1 1 100 100 2 200 200 3 300 300 4 400 400">cubes</points>', one(100, 100))
    assert [p.object_id for p in a.points] == [1, 2, 3, 4] and near(a, 3, 39.5, 39.5)
    a = parse_answer('<points alt="the red block" coords="1 1 250 750">red block</points>', one(400, 400))
    assert (a.points[0].alt, a.points[0].label) == ("the red block", "red block") and near(a, 0, 99.5, 299.5)
    # A `>` inside the quoted alt does not end the tag.
    a = parse_answer('<points alt="a > b" coords="1 1 500 500">x</points>', one(100, 100))
    assert len(a.points) == 1 and a.points[0].alt == "a > b"


def test_html_v2_keeps_the_current_image_and_reports_context_points() -> None:
    a = parse_answer(
        '<points coords="1 1 100 100;3 2 500 500 3 250 750">cup</points>', [ctx(320, 240)] * 2 + [cur(640, 480)]
    )
    assert a.format == {"kind": "molmo2", "tag": "points", "separator": "semicolon"}
    assert [p.image for p in a.points] == [3, 3] and near(a, 0, 319.5, 239.5) and near(a, 1, 159.5, 359.5)
    (d,) = a.dropped
    assert d.reason == DropReason("context_image", image=1) and (d.image, d.object_id) == (1, 1)
    assert d.point is not None and (d.point.x_px, d.point.y_px) == (31.5, 23.5) and d.raw == "1 100 100"
    assert d.to_json()["reason"] == {"reason": "context_image", "image": 1}


def test_html_v1_tab_groups_read_the_same() -> None:
    text = '<points coords="1 1 100 100\t2 2 200 200\t3 3 500 500">cup</points>'
    a = parse_answer(text, [ctx(320, 240)] * 2 + [cur(640, 480)])
    assert a.format == {"kind": "molmo2", "tag": "points", "separator": "tab"}
    assert [(p.image, p.object_id) for p in a.points] == [(3, 3)]
    assert reasons(a) == [DropReason("context_image", image=1), DropReason("context_image", image=2)]


def test_tracks_match_timestamps_to_frames() -> None:
    images = [ctx(100, 100, 0.0), cur(200, 100, 0.5)]
    text = '<tracks coords="0.0 1 100 200 2 300 400\t0.5 1 150 250\t2.0 1 500 500">ball</tracks>'
    a = parse_answer(text, images)
    assert a.format == {"kind": "molmo2", "tag": "tracks", "separator": "tab"}
    (p,) = a.points
    assert (p.image, p.object_id, p.stamp_s) == (2, 1, 0.5) and near(a, 0, 29.5, 24.5)
    assert reasons(a) == [
        DropReason("context_image", image=1),
        DropReason("context_image", image=1),
        DropReason("no_frame_at", stamp_s=2.0),
    ]
    # Timestamps in `<points>` (video pointing) work the same, with `;`.
    a = parse_answer('<points coords="0.5 1 500 500;0.0 2 100 100">ball</points>', images)
    assert [p.stamp_s for p in a.points] == [0.5]
    # Frames without stamps match no timestamp.
    a = parse_answer('<tracks coords="0.5 1 500 500">ball</tracks>', one(100, 100))
    assert reasons(a) == [DropReason("no_frame_at", stamp_s=0.5)]


def test_answers_wrapped_in_sentences_are_read() -> None:
    images = one(1000, 1000)
    text = 'Counting the <points coords="1 1 500 500 2 600 600">red blocks</points> shows a total of 2.'
    a = parse_answer(text, images)
    assert len(a.points) == 2 and a.points[0].label == "red blocks"
    a = parse_answer('There are 1 <points alt="cup" coords="1 1 010 020">cup</points>.', images)
    assert len(a.points) == 1 and near(a, 0, 9.5, 19.5)
    a = parse_answer('Sure!\nThe mug is here: <point x="50" y="50" alt="mug">mug</point>. Done.', images)
    assert len(a.points) == 1
    # Two tags in one answer: both read; the format is the first one's.
    text = '<points coords="1 1 100 100">a</points> and <tracks coords="0.0 1 200 200">b</tracks>'
    a = parse_answer(text, [cur(10, 10, 0.0)])
    assert [p.label for p in a.points] == ["a", "b"]
    assert a.format == {"kind": "molmo2", "tag": "points", "separator": None}


def test_points_outside_the_image_are_dropped() -> None:
    a = parse_answer('<points coords="1 1 1200 400 2 500 1001 3 1000 000">x</points>', one(100, 50))
    assert len(a.points) == 1 and near(a, 0, 99.0, 0.0), "the far edge clamps onto the last pixel"
    assert reasons(a) == [DropReason("outside_image")] * 2 and a.dropped[0].object_id == 1
    a = parse_answer(
        '<point x="100.5" y="10">x</point><points x1="99" y1="101" x2="100" y2="0">y</points>', one(10, 10)
    )
    assert len(a.points) == 1 and near(a, 0, 9.0, 0.0)
    assert reasons(a) == [DropReason("outside_image")] * 2
    # An image of zero size holds no point.
    assert reasons(parse_answer('<points coords="1 1 500 500">x</points>', one(0, 10))) == [DropReason("outside_image")]


def test_prefixes_naming_no_image_are_dropped() -> None:
    images = [ctx(10, 10), cur(10, 10)]
    a = parse_answer('<points coords="3 1 500 500;0 2 500 500;99999999999999999999999 3 1 1">x</points>', images)
    assert a.points == [] and reasons(a) == [DropReason("no_such_image")] * 3
    assert reasons(parse_answer('<points coords="1 1 500 500">x</points>', [])) == [DropReason("no_such_image")]


def test_a_single_image_group_without_prefix_is_read_when_unambiguous() -> None:
    a = parse_answer('<points coords="1 900 400 2 100 200">mug</points>', one(1000, 1000))
    assert len(a.points) == 2 and near(a, 0, 899.5, 399.5) and a.points[1].object_id == 2
    # With several images the group keeps its prefix: image 1, a pair without an id.
    a = parse_answer('<points coords="1 900 400">mug</points>', [ctx(10, 10), cur(10, 10)])
    assert a.points == [] and reasons(a) == [DropReason("context_image", image=1)]
    # Ids not running 1, 2, ...: a truncated prefixed group, not prefix-less triples.
    a = parse_answer('<points coords="1 1 900 400 2 911">mug</points>', one(1000, 1000))
    assert len(a.points) == 1
    assert [(d.reason, d.object_id) for d in a.dropped] == [(DropReason("malformed"), 2)]


@pytest.mark.parametrize("text", ['<point x="50" y="50">mug</point>', '<point x="50" y="50" alt="mug"/>'])
def test_molmo1_with_several_images_is_read_on_the_current_one(text: str) -> None:
    images = [ctx(10, 10), cur(200, 100)]
    a = parse_answer(text, images)
    assert a.dropped == [] and [p.image for p in a.points] == [2], a
    assert a.points[0].image_assumed and near(a, 0, 99.5, 49.5)
    # Recorded as assumed; a point that names its image is not.
    assert a.to_json()["points"][0]["image_assumed"] is True
    named = parse_answer('<points coords="2 1 500 500">m</points>', images).to_json()
    assert "image_assumed" not in named["points"][0], named
    # With no current image, or two, the point names no image.
    for images in ([ctx(10, 10), ctx(10, 10)], [cur(10, 10), cur(10, 10)]):
        a = parse_answer(text, images)
        assert a.points == [] and reasons(a) == [DropReason("no_image_index")]


def test_image_then_pairs_without_ids_are_read() -> None:
    images = [ctx(1000, 1000), cur(1000, 1000)]
    a = parse_answer('<points coords="2 313 576">mug</points>', images)
    assert a.dropped == [] and [(p.image, p.object_id) for p in a.points] == [(2, 1)]
    assert near(a, 0, 312.5, 575.5), a.points
    # Two pairs (5 numbers); with groups per image.
    a = parse_answer('<points coords="1 100 100;2 313 576 600 700">m</points>', images)
    assert [p.object_id for p in a.points] == [1, 2] and near(a, 1, 599.5, 699.5)
    assert reasons(a) == [DropReason("context_image", image=1)]
    # 1 + 6 numbers are two triples, not three pairs.
    a = parse_answer('<points coords="2 1 100 100 2 200 200">m</points>', images)
    assert [p.object_id for p in a.points] == [1, 2] and near(a, 1, 199.5, 199.5)
    # Unpadded numbers stay a truncated triple.
    a = parse_answer('<points coords="2 31 57">m</points>', images)
    assert a.points == [] and reasons(a) == [DropReason("malformed")]


def test_four_digit_coordinates_are_read() -> None:
    a = parse_answer('<points coords="1 1 0512 1000">m</points>', one(1000, 1000))
    assert a.dropped == [] and near(a, 0, 511.5, 999.0), a
    a = parse_answer('<points coords="1 1 1001 0100">m</points>', one(1000, 1000))
    assert reasons(a) == [DropReason("outside_image")]


@pytest.mark.parametrize(
    "text",
    [
        '<points coords="1 1 900 40',  # truncated inside the attribute
        '<points coords="1 1 900 400"',  # truncated before `>`
        '<points coords="1 1 900">mug</points>',  # incomplete triple
        '<points coords="1">mug</points>',  # a prefix alone
        "<points>mug</points>",  # no coordinates
        '<points coords="1 1 abc 400">m</points>',
        '<points coords="1 x 100 400">m</points>',
        '<points coords="x 1 100 400">m</points>',
        '<tracks coords="x.y 1 100 400">m</tracks>',
        '<point x="nan" y="inf">m</point>',
        '<point x="-5" y="1e3">m</point>',
        '<point x="5">m</point>',
        '<tracks x="5" y="5">m</tracks>',
    ],
)
def test_malformed_and_partial_tags_are_reported_not_read(text: str) -> None:
    a = parse_answer(text, one(100, 100))
    assert a.points == [] and reasons(a) == [DropReason("malformed")], a


def test_text_without_pointing_tags_reads_nothing_and_open_tags_still_read() -> None:
    images = one(100, 100)
    for text in ['<pointer x="5" y="5">', "<p>points</p>", '< points coords="1 1 1 1">', "a < b", "<", ""]:
        a = parse_answer(text, images)
        assert a.points == [] and a.dropped == [] and a.format is None, text
    # A tag without its closing tag still reads; a self-closing one too.
    a = parse_answer('<points coords="1 1 500 500">mug', images)
    assert [p.label for p in a.points] == [""]
    assert len(parse_answer('<points coords="1 1 500 500"/> and <points coords="1 1 100 100"/>', images).points) == 2
    # Long raw text is clipped in the record.
    long = '<points coords="1 1 ' + "5" * 1000
    assert len(parse_answer(long, images).dropped[0].raw) == RAW_CHARS


def test_the_record_names_every_reason() -> None:
    text = '<points alt="c" coords="1 1 100 100;2 2 500 500;7 3 1 1">cup</points> There are none.'
    v = parse_answer(text, [ctx(10, 10), cur(10, 10)]).to_json()
    assert v["format"]["kind"] == "molmo2" and v["none"] is True
    assert [d["reason"] for d in v["dropped"]] == [{"reason": "context_image", "image": 1}, {"reason": "no_such_image"}]
    assert v["points"][0]["point"] == {"x_px": 4.5, "y_px": 4.5}


PIECES = [
    "<points", "<tracks", "<point", ' coords="', ' alt="', ' x="', ' y="', ' x1="', ' y1="', ' x2="', ' y2="',
    '<point x="50" y="50"/>', '<points coords="2 313 576">', '"', ">", "/>", "</points>", "</tracks>",
    "</point>", " ", ";", "\t", ".", "There are none.", "0", "7", "313", "1000", "99999", "é", "<", "=",
]  # fmt: skip


def test_random_answer_like_text_never_raises_and_points_lie_inside() -> None:
    rng = random.Random(7)
    for _ in range(3000):
        text = "".join(rng.choice(PIECES) for _ in range(rng.randrange(40)))
        images = [
            ImageInfo(rng.randrange(3000), rng.randrange(3000), rng.random() < 0.5, rng.choice([None, 0.0, 0.5]))
            for _ in range(rng.randrange(4))
        ]
        a = parse_answer(text, images)
        for p in a.points:
            assert 1 <= p.image <= len(images), (text, p)
            info = images[p.image - 1]
            assert info.current, (text, p)
            assert -0.5 <= p.point.x_px < info.width_px - 0.5 and -0.5 <= p.point.y_px < info.height_px - 0.5
