"""Golden bytes both ways (golden/README.md): the Rust codec's files decode here to every
value, and re-encoding those values gives their bytes again; the Python codec still
writes the python_* files byte for byte (GAM_WRITE_GOLDEN=1 rewrites them; the Rust
test core/tests/golden_codec.rs decodes them)."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from gam_peer import messages as m

import golden_values as gv

GOLDEN = Path(__file__).parent / "golden"
WRITING = os.environ.get("GAM_WRITE_GOLDEN") == "1"


def read(name: str) -> bytes:
    return (GOLDEN / name).read_bytes()


def assert_frame_equal(got: m.Frame, want: m.Frame, what: str) -> None:
    assert got.header == want.header, what
    assert got.rgb.dtype == np.uint8 and np.array_equal(got.rgb, want.rgb), what
    assert got.depth.dtype == np.float32 and got.depth.shape == want.depth.shape, what
    # Bit for bit: NaN where it should be, every other value exact.
    assert np.array_equal(got.depth.view(np.uint32), want.depth.view(np.uint32)), what
    if want.instance is None:
        assert got.instance is None, what
    else:
        assert got.instance is not None and got.instance.dtype == np.uint16, what
        assert np.array_equal(got.instance, want.instance), what


def float_bits(values: list[float]) -> list[str]:
    return [v.hex() if not (v == 0.0 and math.copysign(1.0, v) < 0) else "-0" for v in values]


def test_rust_control_messages_decode_to_every_value_and_reencode_to_their_bytes() -> None:
    cases: list[tuple[str, type, Callable[[], object]]] = [
        ("rust_execute_request.json", m.ExecuteRequest, gv.rust_execute_request),
        ("rust_reset_request.json", m.ResetRequest, gv.rust_reset_request),
        ("rust_truth_request.json", m.TruthRequest, gv.rust_truth_request),
    ]
    for name, cls, values in cases:
        data = read(name)
        got = m.decode(cls, data)
        assert got == values(), name
        assert m.encode(got) == data, f"{name}: decoding and re-encoding changed the bytes"
        assert m.encode(values()) == data, f"{name}: Python writes other bytes than Rust for the same values"
    got = m.decode(m.ExecuteRequest, read("rust_execute_request.json"))
    want = gv.rust_execute_request()
    assert [float_bits(t.q_rad) for t in got.targets] == [float_bits(t.q_rad) for t in want.targets]
    assert math.copysign(1.0, got.targets[1].q_rad[0]) < 0, "-0.0 kept its sign"
    assert m.decode(m.ResetRequest, read("rust_reset_request.json")).seed == 2**64 - 1


def test_rust_frames_decode_to_every_value_and_reencode_to_their_bytes() -> None:
    data = read("rust_frame.gamb")
    got = m.Frame.decode(data)
    assert_frame_equal(got, gv.frame_a(), "rust_frame.gamb")
    assert got.encode(instance=True) == data
    assert gv.frame_a().encode(instance=True) == data
    plain = read("rust_frame_no_instance.gamb")
    got = m.Frame.decode(plain)
    assert_frame_equal(got, gv.frame_a().without_instance(), "rust_frame_no_instance.gamb")
    assert gv.frame_a().encode(instance=False) == plain


def test_rust_select_request_decodes_to_every_value_and_reencodes_to_its_bytes() -> None:
    data = read("rust_select_request.gamb")
    got = m.SelectRequest.decode(data)
    want = gv.rust_select_request()
    assert (got.step, got.instruction, got.queries, got.objects, got.v) == (
        want.step,
        want.instruction,
        want.queries,
        want.objects,
        want.v,
    )
    assert_frame_equal(got.frame, want.frame, "frame")
    assert len(got.context) == 1
    assert (got.context[0].label, got.context[0].stamp_s) == ("start", 0.0)
    assert_frame_equal(got.context[0].frame, want.context[0].frame, "context[0]")
    assert got.encode() == data
    assert want.encode() == data


PYTHON_FILES: list[tuple[str, Callable[[], bytes]]] = [
    ("python_execute_request.json", lambda: m.encode(gv.python_execute_request())),
    ("python_reset_request.json", lambda: m.encode(gv.python_reset_request())),
    ("python_frame.gamb", lambda: gv.frame_b().encode(instance=True)),
    ("python_select_request.gamb", lambda: gv.python_select_request().encode()),
]


@pytest.mark.parametrize("name,make", PYTHON_FILES, ids=[n for n, _ in PYTHON_FILES])
def test_python_still_writes_its_golden_bytes(name: str, make: Callable[[], bytes]) -> None:
    data = make()
    if WRITING:
        (GOLDEN / name).write_bytes(data)
        return
    assert (GOLDEN / name).exists(), f"{name} is missing: GAM_WRITE_GOLDEN=1 pytest writes it"
    assert data == read(name), f"the Python codec no longer writes the bytes of {name}"


def test_python_files_decode_back_to_their_values() -> None:
    assert m.decode(m.ExecuteRequest, read("python_execute_request.json")) == gv.python_execute_request()
    assert m.decode(m.ResetRequest, read("python_reset_request.json")) == gv.python_reset_request()
    assert_frame_equal(m.Frame.decode(read("python_frame.gamb")), gv.frame_b(), "python_frame.gamb")
    got = m.SelectRequest.decode(read("python_select_request.gamb"))
    want = gv.python_select_request()
    assert got.queries == want.queries and got.objects == want.objects
    assert len(got.context) == len(want.context)
    for g, w in zip(got.context, want.context, strict=True):
        assert (g.label, g.stamp_s) == (w.label, w.stamp_s)
        assert_frame_equal(g.frame, w.frame, g.label)
