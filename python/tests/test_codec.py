"""The codec and the messages on their own: versions, refusals with the protocol's code
and the field's path, the bulk framing, and the float writer."""

from __future__ import annotations

import json
import math
import random
import struct

import numpy as np
import pytest

from gam_peer import codec
from gam_peer import messages as m
from gam_peer.errors import ProtocolError
from gam_peer.keys import KeySpace
from gam_peer.planner import planner_prefix

import golden_values as gv

READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]


def refused(fn, *args):  # type: ignore[no-untyped-def]
    with pytest.raises(ProtocolError) as e:
        fn(*args)
    return e.value


def execute(payload: object) -> bytes:
    return json.dumps(payload).encode()


# --- floats ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "value,text",
    [
        (0.0, "0.0"),
        (-0.0, "-0.0"),
        (1.0, "1.0"),
        (0.1, "0.1"),
        (-2.356, "-2.356"),
        (100.0, "100.0"),
        (1e15, "1000000000000000.0"),
        (1e16, "1e+16"),
        (1.5e300, "1.5e+300"),
        (0.00001, "0.00001"),
        (0.000012, "0.000012"),
        (1e-6, "1e-6"),
        (1.25e-7, "1.25e-7"),
        (5e-324, "5e-324"),
        (123456.789, "123456.789"),
        (0.30000000000000004, "0.30000000000000004"),
    ],
)
def test_floats_are_written_as_serde_json_writes_them(value: float, text: str) -> None:
    assert codec.format_f64(value) == text


def test_every_float_reads_back_as_itself() -> None:
    rng = random.Random(7)
    for _ in range(20000):
        x = struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]
        if not math.isfinite(x):
            continue
        assert float(codec.format_f64(x)) == x
        assert codec.dumps(x) == codec.format_f64(x)


# --- control messages --------------------------------------------------------------------


def test_versions_1_and_2_are_read_others_refused_naming_v() -> None:
    good = {"v": 2, "targets": [{"q_rad": READY, "gripper_width_m": 0.08}]}
    assert m.decode(m.ExecuteRequest, execute(good)).targets[0].q_rad == READY
    assert m.decode(m.ExecuteRequest, execute({**good, "v": 1})).v == 1
    e = refused(m.decode, m.ExecuteRequest, execute({**good, "v": 3}))
    assert (e.code, e.field) == ("unsupported-version", "v")
    for bad_v in ["2", 2.0, -1, True, None]:
        e = refused(m.decode, m.ExecuteRequest, execute({**good, "v": bad_v}))
        assert (e.code, e.field) == ("bad-request", "v"), bad_v
    e = refused(m.decode, m.ExecuteRequest, execute({"targets": []}))
    assert (e.code, e.field) == ("bad-request", "v")
    e = refused(m.decode, m.ExecuteRequest, b"")
    assert (e.code, e.field) == ("bad-request", "v")
    e = refused(m.decode, m.ExecuteRequest, b"[2]")
    assert (e.code, e.field) == ("bad-request", None)


def test_not_json_nan_tokens_and_out_of_range_numbers_are_bad_requests_without_field() -> None:
    for payload in [
        b"nope",
        b'{"v": 2, "targets": [{"q_rad": [NaN, 0, 0, 0, 0, 0, 0], "gripper_width_m": 0}]}',
        b'{"v": 2, "x": Infinity}',
        b'{"v": 2, "x": -Infinity}',
        b'{"v": 2, "x": 1e999}',
        b'\xff{"v": 2}',
        b'{"v": 2',
    ]:
        e = refused(codec.decode_json, payload)
        assert (e.code, e.field) == ("bad-request", None), payload


def test_a_null_number_is_refused_naming_it() -> None:
    q = [None, 0, 0, -1, 0, 1, 0]
    e = refused(m.decode, m.ExecuteRequest, execute({"v": 2, "targets": [{"q_rad": q, "gripper_width_m": 0.0}]}))
    assert (e.code, e.field) == ("bad-request", "targets[0].q_rad[0]")
    ok = {"q_rad": READY, "gripper_width_m": 0.0}
    e = refused(
        m.decode, m.ExecuteRequest, execute({"v": 2, "targets": [ok, {"q_rad": READY, "gripper_width_m": None}]})
    )
    assert e.field == "targets[1].gripper_width_m"


def test_mistyped_missing_and_misshapen_fields_are_named() -> None:
    e = refused(m.decode, m.ExecuteRequest, execute({"v": 2, "targets": [{"q_rad": READY[:6], "gripper_width_m": 0}]}))
    assert e.field == "targets[0].q_rad" and "length 6" in e.message
    e = refused(m.decode, m.ExecuteRequest, execute({"v": 2, "targets": [{"gripper_width_m": 0}]}))
    assert e.field == "targets[0].q_rad" and "missing" in e.message
    e = refused(
        m.decode,
        m.ExecuteRequest,
        execute({"v": 2, "targets": [{"q_rad": READY[:3] + ["x"] + READY[4:], "gripper_width_m": 0}]}),
    )
    assert e.field == "targets[0].q_rad[3]"
    e = refused(
        m.decode, m.RobotState, execute({"v": 2, "seq": -1, "stamp_s": 0, "q_rad": READY, "gripper_width_m": 0})
    )
    assert e.field == "seq"
    e = refused(
        m.decode, m.RobotState, execute({"v": 2, "seq": 1.0, "stamp_s": 0, "q_rad": READY, "gripper_width_m": 0})
    )
    assert e.field == "seq"
    # serde_json reads `-0` as -0.0: an integer field refuses it, a number field keeps the sign.
    e = refused(m.decode, m.RobotState, b'{"v":2,"seq":-0,"stamp_s":0,"q_rad":[0,0,0,0,0,0,0],"gripper_width_m":0}')
    assert e.field == "seq"
    s = m.decode(m.RobotState, b'{"v":2,"seq":0,"stamp_s":-0,"q_rad":[0,0,0,0,0,0,0],"gripper_width_m":0}')
    assert math.copysign(1.0, s.stamp_s) < 0


def test_unknown_fields_are_refused_in_scenes_events_and_predicates_and_ignored_elsewhere() -> None:
    obj = {"id": "a", "kind": "block", "color_rgb": [1, 2, 3], "size_m": [0.04, 0.04, 0.04], "position_m": [0.5, 0]}
    e = refused(m.decode, m.ResetRequest, execute({"v": 2, "scene": {"objects": [{**obj, "x": 1}]}}))
    assert (e.code, e.field) == ("bad-request", "scene.objects[0].x")
    e = refused(m.decode, m.ResetRequest, execute({"v": 2, "scene": {"objects": [], "lights": 2}}))
    assert e.field == "scene.lights"
    e = refused(m.decode, m.ResetRequest, execute({"v": 2, "scene": {"objects": [{**obj, "kind": "pyramid"}]}}))
    assert e.field == "scene.objects[0].kind"
    e = refused(m.decode, m.ResetRequest, execute({"v": 2, "scene": {"objects": [{**obj, "color_rgb": [1, 2, 300]}]}}))
    assert e.field == "scene.objects[0].color_rgb[2]"
    surface = {"type": "plain", "rgb": [1, 2, 3], "shiny": True}
    e = refused(m.decode, m.ResetRequest, execute({"v": 2, "scene": {"objects": [], "appearance": {"table": surface}}}))
    assert e.field == "scene.appearance.table.shiny"
    e = refused(
        m.decode, m.ResetRequest, execute({"v": 2, "scene": {"objects": [], "appearance": {"table": {"type": "wood"}}}})
    )
    assert e.field == "scene.appearance.table.type"
    ev = {"type": "cover_blocks", "covers": [{"cup": "c", "blok": "r"}]}
    e = refused(m.decode, m.EventRequest, execute({"v": 2, "event": ev}))
    assert e.field == "event.covers[0].blok"
    e = refused(m.decode, m.TruthRequest, execute({"v": 2, "predicates": [{"type": "held", "objet": "r"}]}))
    assert e.field == "predicates[0].objet"
    e = refused(m.decode, m.TruthRequest, execute({"v": 2, "predicates": [{"object": "r"}]}))
    assert e.field == "predicates[0].type"
    # Elsewhere readers ignore what they do not know (RobotInfo says so).
    req = m.decode(
        m.ExecuteRequest, execute({"v": 2, "targets": [{"q_rad": READY, "gripper_width_m": 0, "extra": 1}], "more": {}})
    )
    assert len(req.targets) == 1
    # Defaults: a partial appearance takes PROTOCOL.md's defaults for the rest.
    r = m.decode(m.ResetRequest, execute({"v": 2, "scene": {"objects": [obj], "appearance": {"ambient": 0.3}}}))
    assert r.scene.appearance.ambient == 0.3 and r.scene.appearance.table == m.PlainSurface(rgb=[200, 196, 188])
    assert r.seed == 0 and r.scene.objects[0].yaw_rad == 0.0 and r.scene.camera is None


def test_robot_info_of_version_1_serves_what_simulated_says() -> None:
    v1 = execute(
        {"v": 1, "control_period_s": 0.1, "cameras": [], "joints": [], "gripper_max_width_m": 0.08, "simulated": True}
    )
    info = m.decode(m.RobotInfo, v1)
    assert info.serves_key("sim/reset") and info.serves_key("sim/truth") and not info.serves_key("sim/info")
    assert info.camera_name() == "front" and info.gripper_min_width_m == 0.0 and info.urdf is None
    v2 = m.RobotInfo(
        control_period_s=0.1, cameras=[], joints=[], gripper_max_width_m=0.08, serves=["sim/reset"], simulated=True
    )
    assert v2.serves_key("sim/reset") and not v2.serves_key("sim/truth")
    text = m.encode(v2).decode()
    assert "gripper_speed_m_s" not in text and "urdf" not in text and "execute_timeout_s" not in text
    d = m.decode(
        m.RobotInfo,
        execute(
            {
                **json.loads(v1),
                "v": 2,
                "cameras": [
                    {
                        "name": "front",
                        "intrinsics": {"fx_px": 1, "fy_px": 1, "cx_px": 0, "cy_px": 0, "width_px": 2, "height_px": 2},
                        "T_base_camera": {"translation_m": [0, 0, 0], "rotation_wxyz": [1, 0, 0, 0]},
                        "distortion": {"model": "plumb-bob", "coefficients": [0.1, 0, 0, 0, 0]},
                    }
                ],
            }
        ),
    )
    assert d.cameras[0].distortion == m.PlumbBobDistortion(coefficients=[0.1, 0.0, 0.0, 0.0, 0.0])
    assert d.cameras[0].depth_registered is True


def test_encoding_refuses_what_json_cannot_carry_naming_the_field() -> None:
    bad = m.ExecuteRequest(targets=[m.ActionTarget(q_rad=[0.0, float("nan"), 0, 0, 0, 0, 0], gripper_width_m=0.0)])
    e = refused(m.encode, bad)
    assert e.field == "targets[0].q_rad[1]"
    e = refused(m.encode, m.ExecuteRequest(targets=[m.ActionTarget(q_rad=[0.0] * 6, gripper_width_m=0.0)]))
    assert e.field == "targets[0].q_rad"
    e = refused(codec.encode_json, {"no": "version"})
    assert e.field == "v"
    # Integers in number fields are written as numbers (0.0), as Rust writes an f64.
    assert m.encode(m.ExecuteRequest(targets=[m.ActionTarget(q_rad=[0] * 7, gripper_width_m=0)])) == (
        b'{"v":2,"targets":[{"q_rad":[0.0,0.0,0.0,0.0,0.0,0.0,0.0],"gripper_width_m":0.0}]}'
    )


# --- bulk messages -----------------------------------------------------------------------


def test_bulk_round_trip_any_dtype_and_the_header_is_sorted() -> None:
    arrays = {
        "a": np.arange(6, dtype=np.uint8).reshape(2, 3),
        "b": np.array([1.5, np.nan, -0.0], dtype=np.float32),
        "c": np.array([[65535, 1]], dtype=np.uint16),
        "d": np.array([math.pi], dtype=np.float64),
        "e": np.zeros((0, 3), dtype=np.uint8),
    }
    data = codec.encode_bulk({"v": 2, "zeta": 1, "alpha": {"y": 1, "x": 2}}, arrays)
    (n,) = struct.unpack("<I", data[4:8])
    assert data[:4] == b"GAMB"
    assert data[8 : 8 + n].startswith(
        b'{"alpha":{"x":2,"y":1},"blobs":[{"dtype":"u8","name":"a","nbytes":6,"offset":0,"shape":[2,3]}'
    )
    header, back = codec.decode_bulk(data)
    assert header == {"v": 2, "zeta": 1, "alpha": {"y": 1, "x": 2}}
    assert list(back) == list(arrays)
    for k in arrays:
        assert back[k].dtype == codec.DTYPES[codec._dtype_name(arrays[k])] and back[k].shape == arrays[k].shape
        assert back[k].tobytes() == arrays[k].tobytes()
    e = refused(codec.encode_bulk, {"v": 2}, {"x": np.zeros(2, dtype=np.int32)})
    assert "int32" in e.message


def test_bad_bulk_messages_name_the_blob() -> None:
    data = gv.frame_a().encode()
    e = refused(m.Frame.decode, data[:-2])
    assert (e.code, e.field) == ("bad-request", "blobs.instance")
    e = refused(m.Frame.decode, b"GAMB\xff\xff\x00\x00{}")
    assert (e.code, e.field) == ("bad-request", None)
    e = refused(m.Frame.decode, b"GAMX" + data[4:])
    assert e.code == "bad-request"
    header = gv.frame_a().header.to_json()

    def frame_with(blobs: object, v: int = 2) -> bytes:
        head = json.dumps({**header, "v": v, "blobs": blobs}).encode()
        return b"GAMB" + struct.pack("<I", len(head)) + head + bytes(200)

    e = refused(
        m.Frame.decode, frame_with([{"name": "rgb", "dtype": "i8", "shape": [3, 4, 3], "offset": 0, "nbytes": 36}])
    )
    assert e.field == "blobs[0].dtype"
    e = refused(
        m.Frame.decode, frame_with([{"name": "rgb", "dtype": "u8", "shape": [3, 4, 3], "offset": 0, "nbytes": 35}])
    )
    assert e.field == "blobs.rgb"
    e = refused(m.Frame.decode, frame_with([{"name": "rgb", "dtype": "u8", "shape": [3, 4, 3], "offset": 0}]))
    assert e.field == "blobs[0].nbytes"
    e = refused(
        m.Frame.decode, frame_with([{"name": "rgb", "dtype": "u8", "shape": [4, 3, 3], "offset": 0, "nbytes": 36}])
    )
    assert e.field == "blobs.rgb" and "expected u8 [3, 4, 3]" in e.message
    e = refused(
        m.Frame.decode, frame_with([{"name": "rgb", "dtype": "u8", "shape": [3, 4, 3], "offset": 0, "nbytes": 36}])
    )
    assert e.field == "blobs.depth" and "missing" in e.message
    e = refused(m.Frame.decode, frame_with([], v=9))
    assert (e.code, e.field) == ("unsupported-version", "v")


def test_bad_select_requests_name_the_field() -> None:
    req = gv.python_select_request()
    data = req.encode()
    e = refused(m.SelectRequest.decode, data[: len(data) - 10])
    assert e.field == "blobs.context[1].instance"
    no_depth = [(n, a) for n, a in req.frame.blobs("frame") if n != "frame.depth"]
    e = refused(m.SelectRequest.decode, codec.encode_bulk(req.header().to_json(), no_depth))
    assert e.field == "blobs.frame.depth"
    head = req.header().to_json()
    head["queries"][0]["form"] = "sideways"
    e = refused(m.SelectRequest.decode, codec.encode_bulk(head, []))
    assert e.field == "queries[0].form"
    e = refused(m.SelectRequest.decode, codec.encode_bulk(req.header().to_json(), []))
    assert e.field == "blobs.frame.rgb"
    e = refused(m.SelectRequest.decode, codec.encode_bulk({"v": 2, "step": "s", "instruction": 3}, []))
    assert e.field == "instruction"


def test_keys_of_a_namespace() -> None:
    k = KeySpace()
    assert k.camera_frame() == "gam/panda/camera/front/frame"
    assert k.alive("world") == "gam/panda/alive/world"
    assert KeySpace("lab/arm2").robot_execute() == "lab/arm2/robot/execute"
    assert k.planner_select("py") == "gam/panda/planner/py/select"
    assert planner_prefix(k, "py") == "gam/panda/planner/py"
    assert planner_prefix(k, "lab/arm2/planner/molmo/select") == "lab/arm2/planner/molmo"
    for bad in ["", "gam/*", "gam//x", "a b", "x/$y"]:
        with pytest.raises(ValueError):
            KeySpace(bad)
    with pytest.raises(ValueError):
        planner_prefix(k, "a/*")


def test_object_truth_contact_history_is_optional_and_checked() -> None:
    """``robot_contact_periods`` and ``released_at_m`` (a world with contacts) decode and
    round-trip; absent, they stay absent on the wire; a negative count names the field."""
    base = {
        "id": "a", "kind": "block", "instance_id": 10, "color_rgb": [1, 2, 3], "size_m": [0.04, 0.04, 0.04],
        "pose": {"translation_m": [0.0, 0.0, 0.0], "rotation_wxyz": [1.0, 0.0, 0.0, 0.0]},
        "box_base": {"center_m": [0.0, 0.0, 0.02], "extents_m": [0.04, 0.04, 0.04], "rotation_wxyz": [1.0, 0.0, 0.0, 0.0]},
        "resting_on": None, "held": False, "covered_by": None,
    }
    full = m.ObjectTruth.from_json(dict(base, robot_contact_periods=3, released_at_m=[0.1, 0.2, 0.3]))
    assert (full.robot_contact_periods, full.released_at_m) == (3, [0.1, 0.2, 0.3])
    assert full.to_json()["robot_contact_periods"] == 3
    plain = m.ObjectTruth.from_json(base).to_json()
    assert "robot_contact_periods" not in plain and "released_at_m" not in plain
    with pytest.raises(ProtocolError) as e:
        m.ObjectTruth.from_json(dict(base, robot_contact_periods=-1))
    assert e.value.field == "robot_contact_periods"
