"""The VLM planner example (python/examples/vlm_planner.py) against a fake
OpenAI-compatible server started here (http.server on a free loopback port).

The fake checks each request's shape (the endpoint, the model, one user message of
caption, image data URL, ..., prompt parts, the data URLs decodable PNGs of the frames'
sizes) and answers as Molmo2 does: it reads the colour word of the prompt's "Point to ..."
line, finds that colour's pixels in the last image it was sent (decoding the PNG with
zlib by hand), takes the one nearest their centroid and writes it on the 0-1000 scale
(`<points coords="N 1 XXX YYY">`). A wrong image, a wrong image index or a wrong scale
on the planner's side gives a point off the object.

- `gam eval --planner zenoh=py` (embedded world and skill, sim-truth grounder) against
  `gam-peer serve-planner python/examples/vlm_planner.py:VlmPlanner --set url=...` on a
  one-step scenario (the red block into the blue bowl): the step completes, the episode
  records the planner's points (those the fake computed, to the scale's rounding) and one
  `planner_exchange` per query from the reply's transcript.
- Served in this process and asked by a PlannerClient: a context frame and the current
  frame (the points on the context image are dropped), "There are none." (a `none`
  selection), and the errors: the endpoint down (`internal` naming the URL, after the
  retries), an HTTP 400 (not retried) and a 503 (retried), an answer without a point
  (asked again), one cut at max_tokens, one off the table by depth, the API key scrubbed.
- The prompts gam's Rust planner writes now: `{one_of}` names an any_remaining query's
  candidates, `{spot}` places a free spot in the image; a start_position answer on an
  earlier image of the same view is used (`mapped_from_image`), not when the camera moved,
  for another form or with `map_context_points=false` (the Rust unit tests' strings).
- `gam_peer.chat` on its own: completions read from text or parts, the backoff, image
  scaling and encoding, the API key's sources.
"""

from __future__ import annotations

import base64
import importlib.util
import json
import math
import re
import struct
import sys
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import ModuleType
from typing import Any, Optional

import numpy as np
import pytest

from gam_peer import chat
from gam_peer import messages as m
from gam_peer.errors import RemoteError
from gam_peer.planner import PlannerClient, PlannerServer
from gam_peer.session import open_session, wait_alive

from conftest import REPO, Procs, endpoint, free_port, run_gam

EXAMPLE = REPO / "python" / "examples" / "vlm_planner.py"


def _load_example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("vlm_planner", EXAMPLE)
    assert spec is not None and spec.loader is not None, EXAMPLE
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


vlm_planner = _load_example()

MODEL = "test/fake-molmo2"
NS = "test/py-vlm"

#: Pixel colour tests (the embedded world's flat shading of its named colours).
COLOURS = {
    "red": lambda r, g, b: (r > 120) & (g < 90) & (b < 90),
    "blue": lambda r, g, b: (b > 120) & (r < 90) & (g < 130),
    "green": lambda r, g, b: (g > 120) & (r < 90) & (b < 90),
}

SCENARIO = """\
name = "red_in_blue"
title = "Put the red block in the blue bowl"
kind = "long-horizon"
instruction = "Put the red block in the blue bowl."
trials = { id = 1, ood = 0 }
layout = { x_m = [0.36, 0.62], y_m = [-0.25, 0.25], spacing_m = 0.05 }

[[objects]]
id = "blue_bowl"
kind = "bowl"
color = "blue"
size_m = [0.15, 0.15, 0.06]

[[objects]]
id = "red_block"
kind = "block"
color = "red"
size_m = [0.04, 0.04, 0.04]

[[steps]]
id = "red_block"
operation = "pick up the red block and place it in the blue bowl"
targets.object = { text = "the red block", form = "object", ref = "red_block" }
targets.destination = { text = "the blue bowl", form = "object", ref = "blue_bowl" }
success = [{ inside = { object = "red_block", container = "blue_bowl" } }]
"""


def decode_png(data: bytes) -> np.ndarray:
    """An 8-bit RGB, non-interlaced PNG as u8 [h, w, 3] (every row filter)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, ihdr = 8, b"", b""
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        tag, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n : pos + 12 + n])
        assert zlib.crc32(tag + body) & 0xFFFFFFFF == crc, f"bad CRC in {tag!r}"
        if tag == b"IHDR":
            ihdr = body
        elif tag == b"IDAT":
            idat += body
        elif tag == b"IEND":
            break
        pos += 12 + n
    w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", ihdr)
    assert (depth, colour, interlace) == (8, 2, 0), f"PNG depth {depth}, colour type {colour}, interlace {interlace}"
    raw = zlib.decompress(idat)
    stride = 3 * w
    assert len(raw) == h * (stride + 1)
    out = np.zeros((h, stride), np.int32)
    prev = np.zeros(stride, np.int32)
    for y in range(h):
        ftype = raw[y * (stride + 1)]
        line = np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int32)
        if ftype == 0:
            cur = line
        elif ftype == 2:
            cur = (line + prev) & 0xFF
        else:  # sub, average, paeth: byte by byte
            cur = np.zeros(stride, np.int32)
            for i in range(stride):
                a = int(cur[i - 3]) if i >= 3 else 0
                b = int(prev[i])
                c = int(prev[i - 3]) if i >= 3 else 0
                if ftype == 1:
                    pred = a
                elif ftype == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[i] = (int(line[i]) + pred) & 0xFF
        out[y] = cur
        prev = cur
    return out.astype(np.uint8).reshape(h, w, 3)


def colour_point(rgb: np.ndarray, colour: str) -> Optional[tuple[int, int]]:
    """The pixel of ``colour`` nearest the centroid of all its pixels, or None."""
    r, g, b = (rgb[..., k].astype(np.int32) for k in range(3))
    rows, cols = np.nonzero(COLOURS[colour](r, g, b))
    if rows.size == 0:
        return None
    cx, cy = cols.mean(), rows.mean()
    k = int(np.argmin(np.hypot(cols - cx, rows - cy)))
    return int(cols[k]), int(rows[k])


def to_scale(v_px: float, size: int) -> int:
    return int(min(1000, max(0, round((v_px + 0.5) / size * 1000))))


@dataclass
class Seen:
    """One request the fake answered."""

    prompt: str
    images: int
    size: tuple[int, int]
    pixel: Optional[tuple[int, int]]
    answer: str
    authorization: Optional[str]
    follow_up: Optional[str] = None


@dataclass
class FakeVlm:
    """What the fake answers: ``mode`` is ``points`` (from the image), ``none``,
    ``chatter`` (text without a point), ``chatter-once`` (the same, unless asked again
    with a follow-up), ``context-too`` (points on image 1 as well), ``context-only``
    (the point on image 1 only); ``status`` an HTTP status to answer with. A prompt
    naming no colour is answered "There are none."."""

    mode: str = "points"
    status: int = 200
    #: The answers' `finish_reason`; `length` also cuts a pointing answer short.
    finish_reason: str = "stop"
    #: Error bodies quote the request's Authorization header (as a careless server might).
    echo_auth: bool = False
    seen: list[Seen] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    posts: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def answer(self, body: dict[str, Any], authorization: Optional[str]) -> str:
        def need(cond: bool, what: str) -> None:
            if not cond:
                raise ValueError(what)

        need(body.get("model") == MODEL, f"model {body.get('model')!r}")
        need(body.get("temperature") == 0.0 and body.get("max_tokens") == 256, "temperature / max_tokens")
        msgs = body.get("messages")
        need(isinstance(msgs, list) and len(msgs) == 1 and msgs[0].get("role") == "user", "one user message")
        parts = msgs[0]["content"]
        need(isinstance(parts, list) and len(parts) >= 3, f"{len(parts)} content parts")
        # Caption and image per image, the prompt, and a follow-up when asked again.
        n_images = sum(1 for p in parts if p.get("type") == "image_url")
        need(len(parts) in (2 * n_images + 1, 2 * n_images + 2), f"{len(parts)} parts for {n_images} images")
        follow_up = parts[2 * n_images + 1]["text"] if len(parts) == 2 * n_images + 2 else None
        images: list[np.ndarray] = []
        for i in range(0, 2 * n_images, 2):
            cap, img = parts[i], parts[i + 1]
            n = i // 2 + 1
            need(cap.get("type") == "text" and cap["text"].startswith(f"Image {n} is "), f"caption {n}: {cap}")
            need(img.get("type") == "image_url", f"part {i + 1} is {img.get('type')}")
            url = img["image_url"]["url"]
            prefix = "data:image/png;base64,"
            need(url.startswith(prefix), f"image {n} is not a PNG data URL: {url[:40]}")
            images.append(decode_png(base64.b64decode(url[len(prefix) :], validate=True)))
        last = parts[2 * n_images]
        need(last.get("type") == "text", "the prompt is text")
        prompt: str = last["text"]
        need(
            prompt.endswith("\nPlease say 'There are none.' if it is not in the image."),
            f"prompt {prompt!r}",
        )
        need(parts[-3 - (follow_up is not None)]["text"].startswith(f"Image {n_images} is the current"), "current last")
        colour = next((c for c in COLOURS if f"the {c} " in prompt), None)
        current = images[-1]
        h, w = current.shape[:2]
        # The current image's point, or the first image's for `context-only`.
        pixel = colour_point(images[0 if self.mode == "context-only" else -1], colour) if colour else None
        if self.mode == "none" or pixel is None:
            text = "There are none."
        elif self.mode == "chatter" or (self.mode == "chatter-once" and follow_up is None):
            text = f"I think {colour} is a nice colour."
        else:
            x, y = to_scale(pixel[0], w), to_scale(pixel[1], h)
            group = f"{len(images)} 1 {x:03d} {y:03d}"
            if self.mode == "context-too" and len(images) > 1:
                group = f"1 1 500 500;{len(images)} 2 {x:03d} {y:03d}"
            if self.mode == "context-only":
                group = f"1 1 {x:03d} {y:03d}"
            text = f'<points coords="{group}">{colour} thing</points>'
            if self.finish_reason == "length":
                text = text[:20]
        with self.lock:
            self.seen.append(Seen(prompt, len(images), (w, h), pixel, text, authorization, follow_up))
        return text


def start_fake(fake: FakeVlm) -> tuple[ThreadingHTTPServer, str]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, format: str, *args: Any) -> None:
            pass

        def reply(self, status: int, obj: dict[str, Any]) -> None:
            data = json.dumps(obj).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_POST(self) -> None:  # noqa: N802
            with fake.lock:
                fake.posts += 1
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            if self.path != "/v1/chat/completions":
                fake.errors.append(f"path {self.path}")
                return self.reply(404, {"error": {"message": f"no route {self.path}"}})
            if self.headers.get("Content-Type") != "application/json":
                fake.errors.append(f"content type {self.headers.get('Content-Type')}")
            if fake.status != 200:
                echo = f" to {self.headers.get('Authorization')}" if fake.echo_auth else ""
                return self.reply(fake.status, {"object": "error", "message": f"the fake says {fake.status}{echo}"})
            try:
                text = fake.answer(body, self.headers.get("Authorization"))
            except Exception as e:
                fake.errors.append(f"{type(e).__name__}: {e}")
                return self.reply(400, {"error": {"message": f"bad request: {e}", "type": "BadRequestError"}})
            self.reply(
                200,
                {
                    "id": "chatcmpl-1",
                    "model": MODEL,
                    "choices": [
                        {
                            "index": 0,
                            "message": {"role": "assistant", "content": text},
                            "finish_reason": fake.finish_reason,
                        }
                    ],
                    "usage": {"prompt_tokens": 100, "completion_tokens": 12, "total_tokens": 112},
                },
            )

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}"


@pytest.fixture
def fake() -> Iterator[tuple[FakeVlm, str]]:
    state = FakeVlm()
    server, url = start_fake(state)
    try:
        yield state, url
    finally:
        server.shutdown()
        server.server_close()


def test_gam_eval_with_the_served_vlm_planner(procs: Procs, tmp_path: Path, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    scenario = tmp_path / "red_in_blue.toml"
    scenario.write_text(SCENARIO)
    port = free_port()
    planner = procs.python_peer(
        "vlm-planner",
        "serve-planner",
        f"{EXAMPLE}:VlmPlanner",
        "--name",
        "py",
        "--set",
        f"url={url}",
        "--set",
        f"model={MODEL}",
        "--listen",
        endpoint(port),
        "--namespace",
        NS,
    )
    session = open_session(connect=endpoint(port))
    try:
        wait_alive(session, f"{NS}/alive/planner/py", 30.0)
    finally:
        session.close()

    out_dir = tmp_path / "run"
    args = [
        "eval",
        str(scenario),
        "--trials-id",
        "1",
        "--trials-ood",
        "0",
        "--planner",
        "zenoh=py?timeout_s=20",
        "--grounder",
        "sim-truth",
        "--namespace",
        NS,
        "--connect",
        endpoint(port),
        "--out",
        str(out_dir),
    ]
    out = run_gam(args, timeout_s=60)
    assert out.returncode == 0, out.stderr[-3000:]
    assert planner.running(), "the planner died"
    assert not state.errors, f"the fake refused requests: {state.errors}"

    (line,) = [json.loads(s) for s in (out_dir / "episodes.jsonl").read_text().splitlines() if s.strip()]
    assert line["planner"].startswith("zenoh=py")
    record = json.loads((out_dir / line["record"] / "episode.json").read_text())
    entries = [e["entry"] for e in record["entries"]]
    answers = [e for e in entries if e["type"] == "planner_answer"]
    exchanges = [e for e in entries if e["type"] == "planner_exchange"]
    assert answers, "no planner answer recorded"
    # One request per query of each answered step, in the step's query order.
    assert len(state.seen) == 2 * len(answers) == len(exchanges), (len(state.seen), len(answers), len(exchanges))
    for k, a in enumerate(answers):
        roles = {s["role"]: s for s in a["answer"]["selections"]}
        assert set(roles) == {"object", "destination"}
        said = []
        for e, seen in zip(exchanges[2 * k : 2 * k + 2], state.seen[2 * k : 2 * k + 2], strict=True):
            ex = e["exchange"]
            assert e["step"] == a["step"]
            assert seen.pixel is not None, f"the fake found no {ex['role']} in the image"
            assert seen.images == 1 and seen.size == (640, 480), (seen.images, seen.size)
            sel = roles[ex["role"]]
            assert not sel["none"] and len(sel["points"]) == 1, sel
            p = sel["points"][0]
            # The 0-1000 scale rounds by at most 0.32 px on 640 x 480.
            assert abs(p["x_px"] - seen.pixel[0]) <= 0.5 and abs(p["y_px"] - seen.pixel[1]) <= 0.5, (p, seen.pixel)
            assert ex["used"] == [p]
            said.append(f"{ex['role']}: {seen.answer}")
        assert a["answer"]["raw"] == "\n".join(said)
    for e, seen in zip(exchanges, state.seen, strict=True):
        ex = e["exchange"]
        assert ex["planner"] == "vlm" and ex["model"] == MODEL and ex["outcome"] == "points", ex
        assert ex["endpoint"] == f"{url}/v1/chat/completions"
        assert ex["answer"] == seen.answer and ex["prompt"].endswith(seen.prompt)
        assert ex["query"] in seen.prompt
        assert ex["images"][0]["mime"] == "image/png" and ex["images"][0]["sent_width_px"] == 640
        assert ex["request"]["messages"][0]["content"][1]["image_url"]["url"] == "<image 1>"
        assert [a["status"] for a in ex["attempts"]] == [200]
        assert ex["parsed"]["format"] == {"kind": "molmo2", "tag": "points", "separator": None}
        assert ex["bearer_token"] is False and seen.authorization is None
    assert [s["completed"] for s in line["steps"]] == [True], line["steps"]


# ---------------------------------------------------------------------------------------
# In this process: a PlannerServer around the VlmPlanner, asked by a PlannerClient.

W, H = 64, 48
INTRINSICS = m.Intrinsics(fx_px=50.0, fy_px=50.0, cx_px=31.5, cy_px=23.5, width_px=W, height_px=H)
#: Looking straight down from 0.75 m: a depth of 0.75 m is the table top.
POSE = m.Pose(translation_m=[0.5, 0.0, 0.75], rotation_wxyz=[0.0, 1.0, 0.0, 0.0])


def frame(
    seq: int, stamp_s: float, red_at: Optional[tuple[int, int]], red_depth_m: float = 0.72, pose: m.Pose = POSE
) -> m.Frame:
    """A grey table (depth 0.75 m) with a red square 5 px wide at ``red_at`` (3 cm high
    by default)."""
    rgb = np.full((H, W, 3), 200, np.uint8)
    depth = np.full((H, W), 0.75, np.float32)
    if red_at is not None:
        x, y = red_at
        rgb[y - 2 : y + 3, x - 2 : x + 3] = [220, 30, 40]
        depth[y - 2 : y + 3, x - 2 : x + 3] = red_depth_m
    header = m.FrameHeader(camera="front", seq=seq, stamp_s=stamp_s, intrinsics=INTRINSICS, T_base_camera=pose)
    return m.Frame(header=header, rgb=rgb, depth=depth)


def query(
    form: str = "object", text: str = "the red block", candidates: Optional[list[str]] = None, **kw: Any
) -> m.TargetQuery:
    return m.TargetQuery(role="object", text=text, form=form, referent=None, candidates=candidates or [], **kw)


def request(
    red_at: Optional[tuple[int, int]],
    context: bool = True,
    red_depth_m: float = 0.72,
    q: Optional[m.TargetQuery] = None,
    context_pose: m.Pose = POSE,
) -> m.SelectRequest:
    start = frame(1, 0.0, (10, 10), pose=context_pose)
    ctx = [m.ContextFrame(label="start", stamp_s=0.0, frame=start)] if context else []
    return m.SelectRequest(
        step="red_block",
        instruction="pick up the red block",
        queries=[q or query()],
        objects=[m.ObjectDescription(id="red_block", kind="block", color="red", size_m=[0.04] * 3)],
        frame=frame(7, 3.25, red_at, red_depth_m),
        context=ctx,
    )


class Served:
    def __init__(self) -> None:
        port = free_port()
        self.server_session = open_session(listen=endpoint(port))
        self.client_session = open_session(connect=endpoint(port))
        self.servers: list[PlannerServer] = []

    def serve(self, name: str, **options: str) -> PlannerClient:
        config = vlm_planner.VlmConfig.from_options({"model": MODEL, **options})
        server = PlannerServer(vlm_planner.VlmPlanner(config=config), self.server_session, NS, name).start()
        self.servers.append(server)
        wait_alive(self.client_session, server.alive_key, 10.0)
        return PlannerClient(self.client_session, NS, name, timeout_s=20)

    def close(self) -> None:
        for s in self.servers:
            s.stop()
        self.client_session.close()
        self.server_session.close()


@pytest.fixture(scope="module")
def served() -> Iterator[Served]:
    s = Served()
    try:
        yield s
    finally:
        s.close()


def test_points_on_the_current_image_are_the_selection(served: Served, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    state.mode = "context-too"
    client = served.serve("py-points", url=url + "/v1")
    assert client.begin("e1").needs_instance_ids is False
    reply = client.select(request((40, 30)))
    assert not state.errors, state.errors
    (seen,) = state.seen
    assert seen.images == 2 and seen.pixel == (40, 30)
    assert seen.prompt == "Point to the red block in image 2.\nPlease say 'There are none.' if it is not in the image."
    (sel,) = reply.selections
    assert not sel.none and len(sel.points) == 1
    p = sel.points[0]
    assert abs(p.x_px - 40) <= 0.5 and abs(p.y_px - 30) <= 0.5, p
    (ex,) = reply.transcript
    assert ex["outcome"] == "points" and len(ex["used"]) == 1
    assert [d["reason"] for d in ex["parsed"]["dropped"]] == [{"reason": "context_image", "image": 1}]
    assert ex["images"][0]["caption"] == (
        "Image 1 is an earlier image (`start`), taken at t = 0.0 s (3.2 s before the current image)."
    )
    assert ex["images"][1]["caption"] == "Image 2 is the current image, taken at t = 3.2 s."
    assert ex["parsed"]["format"]["separator"] == "semicolon"
    assert reply.raw == f"object: {seen.answer}"


def test_there_are_none_is_a_none_selection(served: Served, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    client = served.serve("py-none", url=url)
    reply = client.select(request(None, context=False))
    (sel,) = reply.selections
    assert sel.none and sel.points == [], sel
    assert reply.transcript[0]["outcome"] == "none"
    assert state.seen[0].prompt.startswith("Point to the red block.\n")


def test_an_endpoint_that_is_down_is_an_internal_error_naming_it(served: Served) -> None:
    port = free_port()  # nothing listens there
    url = f"http://127.0.0.1:{port}"
    client = served.serve("py-down", url=url, **{"http.retries": "1", "http.backoff_initial_s": "0.01"})
    with pytest.raises(RemoteError) as e:
        client.select(request((40, 30)))
    assert e.value.code == "internal", e.value
    msg = e.value.message
    assert msg.startswith(f"planner `vlm`: object: {url}/v1/chat/completions: cannot connect: "), msg
    assert msg.endswith("(after 2 attempts)"), msg


def test_a_dead_endpoint_opens_the_breaker_and_a_probe_closes_it(served: Served) -> None:
    port = free_port()  # nothing listens there yet
    url = f"http://127.0.0.1:{port}"
    options = {
        "http.retries": "0",
        "http.breaker_failures": "2",
        "http.breaker_probe_s": "0.05",
    }
    client = served.serve("py-breaker", url=url, **options)
    for _ in range(2):
        with pytest.raises(RemoteError) as e:
            client.select(request((40, 30)))
        assert "cannot connect" in e.value.message, e.value.message
    # Open: the call is not sent, and says why.
    with pytest.raises(RemoteError) as e:
        client.select(request((40, 30)))
    assert "the server is taken as down: 2 calls in a row" in e.value.message, e.value.message

    class Back(BaseHTTPRequestHandler):
        def log_message(self, format: str, *args: Any) -> None:
            pass

        def answer(self, obj: dict[str, Any]) -> None:
            body = json.dumps(obj).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:  # noqa: N802
            self.answer({"object": "list", "data": [{"id": MODEL}]})

        def do_POST(self) -> None:  # noqa: N802
            self.rfile.read(int(self.headers.get("Content-Length", "0")))
            message = {"role": "assistant", "content": "There are none."}
            self.answer({"choices": [{"index": 0, "message": message, "finish_reason": "stop"}]})

    back = ThreadingHTTPServer(("127.0.0.1", port), Back)
    threading.Thread(target=back.serve_forever, daemon=True).start()
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                answer = client.select(request((40, 30)))
                break
            except RemoteError as e:
                assert "taken as down" in e.message, e.message
                assert time.monotonic() < deadline, "the probe never closed the breaker"
                time.sleep(0.05)
        assert answer.selections[0].none
        assert answer.transcript[0]["breaker"].startswith("closed: the server answered a probe"), answer.transcript
    finally:
        back.shutdown()
        back.server_close()


@pytest.mark.parametrize(("status", "posts"), [(400, 1), (503, 3)])
def test_http_errors_fail_the_selection(served: Served, fake: tuple[FakeVlm, str], status: int, posts: int) -> None:
    state, url = fake
    state.status = status
    client = served.serve(f"py-{status}", url=url, **{"http.retries": "2", "http.backoff_initial_s": "0.01"})
    with pytest.raises(RemoteError) as e:
        client.select(request((40, 30)))
    assert e.value.code == "internal"
    want = f"object: {url}/v1/chat/completions: HTTP {status}: the fake says {status} (after {posts} attempt"
    assert want in e.value.message, e.value.message
    assert state.posts == posts, f"{status}: {state.posts} attempts, want {posts}"


def test_an_answer_without_a_point_is_asked_again_then_fails(served: Served, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    state.mode = "chatter"
    client = served.serve("py-chatter", url=url)
    with pytest.raises(RemoteError) as e:
        client.select(request((40, 30)))
    assert e.value.code == "internal"
    assert e.value.message == (
        "planner `vlm`: no usable answer: object: no point (after 3 asks): `I think red is a nice colour.`"
    ), e.value.message
    assert [s.follow_up is None for s in state.seen] == [True, False, False]
    assert state.seen[1].follow_up == (
        "Your previous answer was: `I think red is a nice colour.`. It cannot be used: no point. Answer again with "
        "a point on image 2 (the current image), or say 'There are none.' if it is not there."
    )
    # The planner keeps serving after a failure.
    state.mode = "points"
    assert not client.select(request((20, 12))).selections[0].none


def test_an_unusable_answer_asked_again_can_succeed(served: Served, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    state.mode = "chatter-once"
    client = served.serve("py-twice", url=url)
    reply = client.select(request((40, 30)))
    p = reply.selections[0].points[0]
    assert abs(p.x_px - 40) <= 0.5 and abs(p.y_px - 30) <= 0.5, p
    first, second = reply.transcript
    assert (first["attempt"], first["outcome"], "follow_up" in first) == (1, "no_usable_point", False)
    assert (second["attempt"], second["outcome"]) == (2, "points")
    assert second["follow_up"] == state.seen[1].follow_up and second["prompt"].endswith(second["follow_up"])
    assert second["request"]["messages"][0]["content"][-1] == {"type": "text", "text": second["follow_up"]}


def test_a_point_off_the_table_is_asked_again(served: Served, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    client = served.serve("py-off-table", url=url, retries_unusable="1")
    # The red square's depth puts it 0.75 m below the table top.
    with pytest.raises(RemoteError) as e:
        client.select(request((40, 30), red_depth_m=1.5))
    assert "no usable answer: object: the point (40, 30) is off the table (0.75 m below it) (after 2 asks)" in (
        e.value.message
    ), e.value.message
    assert len(state.seen) == 2


def test_the_api_key_is_sent_and_never_recorded(
    served: Served, fake: tuple[FakeVlm, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    state, url = fake
    monkeypatch.setenv("GAM_TEST_VLM_KEY", "sk-test-secret")
    client = served.serve("py-key", url=url, **{"auth.api_key_env": "GAM_TEST_VLM_KEY"})
    reply = client.select(request((40, 30)))
    assert state.seen[0].authorization == "Bearer sk-test-secret"
    assert reply.transcript[0]["bearer_token"] is True
    assert "sk-test-secret" not in json.dumps(reply.transcript)


def test_bad_options_are_named() -> None:
    with pytest.raises(ValueError, match=r"unknown key `http.retires`"):
        vlm_planner.VlmConfig.from_options({"url": "http://h", "http.retires": "2"})
    with pytest.raises(ValueError, match=r"`url`: give the server's URL"):
        vlm_planner.VlmConfig.from_options({})
    with pytest.raises(ValueError, match=r"`prompts.object`: unknown variable `\{qeury\}`"):
        vlm_planner.VlmConfig.from_options({"url": "http://h", "prompts.object": "Point to {qeury}."})
    with pytest.raises(ValueError, match=r"`map_context_points`: expected true or false, got `yes`"):
        vlm_planner.VlmConfig.from_options({"url": "http://h", "map_context_points": "yes"})
    assert not vlm_planner.VlmConfig.from_options({"url": "http://h", "map_context_points": "false"}).map_context_points
    example = vlm_planner.VlmConfig.from_options({"config": str(REPO / "planners" / "molmo2.example.toml")})
    # Every key but `url` (which the example must give) at its default.
    assert example.url.startswith("http://")
    assert example == vlm_planner.VlmConfig(url=example.url), "the example file holds the defaults"
    assert example.map_context_points is True and "{one_of}" in example.prompts["any_remaining"]


def test_the_example_runs_as_a_script(procs: Procs, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    port = free_port()
    procs.start(
        "vlm-script",
        [sys.executable, str(EXAMPLE), "--url", url, "--set", f"model={MODEL}", "--name", "py-script"]
        + ["--listen", endpoint(port), "--namespace", NS, "--log-level", "warning"],
    )
    session = open_session(connect=endpoint(port))
    try:
        wait_alive(session, f"{NS}/alive/planner/py-script", 30.0)
        client = PlannerClient(session, NS, "py-script", timeout_s=20)
        assert client.begin("e2").name == "vlm"
        (sel,) = client.select(request((12, 36))).selections
        assert abs(sel.points[0].x_px - 12) <= 0.5 and abs(sel.points[0].y_px - 36) <= 0.5, sel
        assert not state.errors, state.errors
    finally:
        session.close()


# ---------------------------------------------------------------------------------------
# What the prompts say ({one_of}, {spot}) and earlier images of the same view.


def test_a_start_position_on_an_earlier_image_of_the_same_view_is_used(
    served: Served, fake: tuple[FakeVlm, str]
) -> None:
    state, url = fake
    state.mode = "context-only"  # the red square on the start frame, at (10, 10)
    spot_query = query("start_position", "where the red block was")
    client = served.serve("py-map", url=url, retries_unusable="0")
    reply = client.select(request((40, 30), q=spot_query))
    assert state.seen[0].prompt.startswith(
        "Point to the spot on the table in image 2 that is where the red block was; the earlier images show it there.\n"
    ), state.seen[0].prompt
    (p,) = reply.selections[0].points
    assert abs(p.x_px - 10) <= 0.5 and abs(p.y_px - 10) <= 0.5, p
    (ex,) = reply.transcript
    assert (ex["mapped_from_image"], ex["outcome"]) == (1, "points") and ex["used"] == [p.to_json()]
    # A start frame from another pose: its pixels are not the current image's.
    moved = m.Pose(translation_m=[0.55, 0.0, 0.75], rotation_wxyz=POSE.rotation_wxyz)
    with pytest.raises(RemoteError) as e:
        client.select(request((40, 30), q=spot_query, context_pose=moved))
    assert "no usable answer: object: no point on the current image (1 dropped: ContextImage { image: 1 })" in (
        e.value.message
    ), e.value.message
    # Another form, or off by configuration: not used.
    with pytest.raises(RemoteError, match="no usable answer"):
        client.select(request((40, 30), q=query("object")))
    off = served.serve("py-map-off", url=url, retries_unusable="0", map_context_points="false")
    with pytest.raises(RemoteError, match="no usable answer"):
        off.select(request((40, 30), q=spot_query))


def test_prompts_name_the_candidates_and_place_the_free_spot(served: Served, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    client = served.serve("py-words", url=url)
    remaining = query("any_remaining", "an object on the table that is not in the bin", ["red_block", "purple_block"])
    reply = client.select(request((40, 30), q=remaining))
    assert state.seen[-1].prompt == (
        "Point to an object on the table that is not in the bin in image 2 (one of: the red block, the purple block; "
        "no other object counts).\nPlease say 'There are none.' if it is not in the image."
    )
    assert not reply.selections[0].none
    # Straight down from 0.75 m over (0.5, 0): base (0.75, 0.2) is pixel (48.2, 10.2) of 64 x 48.
    free = query("free_spot", "the free spot at the back left of the table", position_m=[0.75, 0.2])
    client.select(request((40, 30), q=free))
    assert state.seen[-1].prompt == (
        "Point to the free spot in the upper right part of the table in image 2.\n"
        "Please say 'There are none.' if it is not in the image."
    )
    # A spot outside the image: the query text.
    client.select(request((40, 30), q=query("free_spot", "the free spot far away", position_m=[3.0, 0.0])))
    assert state.seen[-1].prompt.startswith("Point to the free spot far away in image 2.\n"), state.seen[-1].prompt


def test_candidates_are_named_in_words() -> None:
    objects = [
        m.ObjectDescription(id="y", kind="block", color="yellow", size_m=[0.04] * 3),
        m.ObjectDescription(id="o", kind="cylinder", color="orange", size_m=[0.04] * 3),
    ]
    one_of = vlm_planner.one_of
    assert one_of(query("any_remaining", candidates=["y", "o", "purple_block"]), objects) == (
        " (one of: the yellow block, the orange cylinder, the purple block; no other object counts)"
    )
    assert one_of(query("any_remaining"), objects) == ""
    assert one_of(query("object", candidates=["y"]), objects) == ""


def _look_at(eye: list[float], target: list[float]) -> m.Pose:
    """gam's CameraModel::look_at: z towards the target, x = z x up, y = z x x."""
    z = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    r = np.column_stack([x, np.cross(z, x), z])
    w = math.sqrt(max(0.0, 1.0 + np.trace(r))) / 2
    q = [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)]
    return m.Pose(translation_m=list(eye), rotation_wxyz=[float(v) for v in q])


def test_free_spots_are_placed_in_image_terms() -> None:
    # The camera in front of the robot looking back at the table: the robot's front
    # right (x 0.3, y -0.3) is the image's top left.
    f = 0.5 * 640 / math.tan(math.radians(30))
    intrinsics = m.Intrinsics(fx_px=f, fy_px=f, cx_px=319.5, cy_px=239.5, width_px=640, height_px=480)
    pose = _look_at([1.35, 0.0, 0.75], [0.45, 0.0, 0.0])
    header = m.FrameHeader(camera="front", seq=0, stamp_s=0.0, intrinsics=intrinsics, T_base_camera=pose)
    nan = np.full((480, 640), np.nan, np.float32)
    cam = m.Frame(header=header, rgb=np.zeros((480, 640, 3), np.uint8), depth=nan)

    def spot_at(x: float, y: float, images: int, form: str = "free_spot") -> str:
        return str(vlm_planner.spot(query(form, position_m=[x, y]), cam, 2, images))

    # Without table pixels: thirds and halves of the whole image.
    assert spot_at(0.3, -0.3, 2) == "the free spot on the table in the upper left of image 2"
    # With the table (x -0.25..1.0, y -0.7..0.7 at z = 0) in the depth: its parts.
    T = pose.matrix()
    rows, cols = np.mgrid[0:480, 0:640]
    rays = T[:3, :3] @ np.stack([(cols - 319.5) / f, (rows - 239.5) / f, np.ones_like(cols, dtype=float)]).reshape(
        3, -1
    )
    eye = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = -eye[2] / rays[2]
    hit = eye[:, None] + rays * depth
    on = (rays[2] < 0) & (hit[0] >= -0.25) & (hit[0] <= 1.0) & (np.abs(hit[1]) <= 0.7)
    cam = m.Frame(header=header, rgb=cam.rgb, depth=np.where(on, depth, np.nan).reshape(480, 640).astype(np.float32))
    assert spot_at(0.3, -0.3, 2) == "the free spot in the upper left part of the table in image 2"
    assert spot_at(0.3, 0.3, 1) == "the free spot in the upper right part of the table in the image"
    assert spot_at(0.3, 0.0, 1) == "the free spot in the upper centre part of the table in the image"
    assert spot_at(0.66, 0.34, 1) == "the free spot in the lower right part of the table in the image"
    # Behind the camera or off the image, or another form: no spot phrase (the template falls back).
    assert spot_at(5.0, 0.0, 1) == "" and spot_at(0.3, 0.0, 1, "object") == ""


def test_templates_render_every_variable() -> None:
    words = vlm_planner.PromptWords(instruction="do it", one_of=" (o)", spot="")
    render = vlm_planner.render
    assert render("{{x}} {instruction} {images} {current} {nope", query="q", current=3, images=3, words=words) == (
        "{x} do it 3 3 {nope"
    )
    assert render("{one_of}|{spot}", query="q", current=3, images=3, words=words) == " (o)|q in image 3"
    words.spot = "the spot"
    assert render("{spot}", query="q", current=3, images=3, words=words) == "the spot"
    assert render(vlm_planner.DEFAULT_PROMPTS["object"], query="the red block", current=1, images=1) == (
        "Point to the red block.\nPlease say 'There are none.' if it is not in the image."
    )


def test_same_view_is_the_same_camera_and_pose() -> None:
    a = frame(1, 0.0, None).header
    flipped = m.Pose(translation_m=[0.5005, 0.0, 0.75], rotation_wxyz=[-v for v in POSE.rotation_wxyz])
    assert vlm_planner.same_view(a, frame(2, 1.0, None, pose=flipped).header), "1 mm off, the same rotation"
    moved = m.Pose(translation_m=[0.502, 0.0, 0.75], rotation_wxyz=POSE.rotation_wxyz)
    assert not vlm_planner.same_view(a, frame(2, 1.0, None, pose=moved).header)
    other = frame(2, 1.0, None).header
    other.camera = "wrist"
    assert not vlm_planner.same_view(a, other)


def test_an_answer_cut_at_max_tokens_is_named(served: Served, fake: tuple[FakeVlm, str]) -> None:
    state, url = fake
    state.finish_reason = "length"
    client = served.serve("py-cut", url=url, retries_unusable="1")
    with pytest.raises(RemoteError) as e:
        client.select(request((40, 30)))
    assert e.value.message == (
        "planner `vlm`: no usable answer: object: the answer was cut at max_tokens = 256: raise `max_tokens` in the "
        "planner's configuration (after 2 asks): `<points coords=\"2 1 `"
    ), e.value.message
    assert state.seen[1].follow_up is not None and "cut at max_tokens = 256" in state.seen[1].follow_up


def test_the_api_key_is_scrubbed_from_error_bodies(
    served: Served, fake: tuple[FakeVlm, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    state, url = fake
    state.status, state.echo_auth = 400, True
    monkeypatch.setenv("GAM_TEST_VLM_KEY2", "sk-echoed-secret")
    client = served.serve("py-echo", url=url, **{"auth.api_key_env": "GAM_TEST_VLM_KEY2"})
    with pytest.raises(RemoteError) as e:
        client.select(request((40, 30)))
    assert "HTTP 400: the fake says 400 to Bearer <api key> (after 1 attempt)" in e.value.message, e.value.message
    assert "sk-echoed-secret" not in e.value.message


# ---------------------------------------------------------------------------------------
# gam_peer.chat on its own


def test_chat_completions_are_read_from_text_or_parts() -> None:
    body = {"choices": [{"message": {"content": "hi"}, "finish_reason": "stop"}], "usage": {"total_tokens": 3}}
    c = chat.parse_completion(json.dumps(body))
    assert (c.text, c.finish_reason, c.usage) == ("hi", "stop", {"total_tokens": 3})
    parts = [{"type": "text", "text": "<point "}, {"type": "image_url"}, {"type": "text", "text": 'x="1" y="2"/>'}]
    body["choices"][0]["message"]["content"] = parts  # type: ignore[index]
    assert chat.parse_completion(json.dumps(body)).text == '<point x="1" y="2"/>'
    for bad, why in [
        ("not json", "the answer is not a chat completion: "),
        ('{"choices": []}', "`choices` is empty"),
        ('{"choices": [{"message": {"content": null}}]}', "`choices[0].message.content` is null"),
    ]:
        with pytest.raises(chat.ChatError, match=re.escape(why)):
            chat.parse_completion(bad)
    assert chat.chat_completions_url("http://h:8000/") == "http://h:8000/v1/chat/completions"
    assert chat.chat_completions_url("http://h/v1") == "http://h/v1/chat/completions"
    assert chat.chat_completions_url("http://h/x/chat/completions") == "http://h/x/chat/completions"


def test_the_backoff_doubles_up_to_its_cap_and_honours_retry_after() -> None:
    client = chat.ChatClient("http://127.0.0.1:9/v1/chat/completions", chat.HttpConfig(backoff_initial_s=1.0), None)
    for retry, full in [(1, 1.0), (2, 2.0), (3, 4.0), (4, 8.0), (9, 8.0)]:
        waits = [client.backoff_s(retry, None) for _ in range(50)]
        assert all(0.5 * full <= w <= full for w in waits), (retry, min(waits), max(waits))
    assert client.backoff_s(1, 30.0) == 30.0 and client.backoff_s(1, 61.0) <= 1.0


def test_images_are_scaled_to_the_longest_side_and_encoded() -> None:
    rgb = np.zeros((300, 600, 3), np.uint8)
    rgb[:, 300:] = [250, 10, 20]
    enc = chat.encode_image(rgb, chat.ImageConfig(max_side_px=100))
    assert (enc.width_px, enc.height_px, enc.mime) == (100, 50, "image/png")
    sent = decode_png(base64.b64decode(enc.data_url.split(",", 1)[1]))
    assert sent.shape == (50, 100, 3) and enc.bytes > 0
    assert (sent[:, :45] == 0).all() and (sent[:, 55:] == [250, 10, 20]).all(), "each half keeps its colour"
    same = chat.encode_image(rgb, chat.ImageConfig())
    assert (decode_png(base64.b64decode(same.data_url.split(",", 1)[1])) == rgb).all(), "not scaled: lossless"
    with pytest.raises(ValueError, match=r"expected a u8 \[h, w, 3\] image, got float32 \[4, 4\]"):
        chat.encode_image(np.zeros((4, 4), np.float32), chat.ImageConfig())
    if importlib.util.find_spec("PIL") is None:
        with pytest.raises(ValueError, match="image.encoding=jpeg needs Pillow"):
            chat.encode_image(rgb, chat.ImageConfig(encoding="jpeg"))
    else:
        jpeg = chat.encode_image(rgb, chat.ImageConfig(encoding="jpeg"))
        assert jpeg.mime == "image/jpeg" and base64.b64decode(jpeg.data_url.split(",", 1)[1])[:2] == b"\xff\xd8"


def test_the_api_key_comes_from_a_file_or_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAM_TEST_KEY_ENV", "  sk-env \n")
    assert chat.read_api_key("GAM_TEST_KEY_ENV") == "sk-env"
    monkeypatch.delenv("GAM_TEST_KEY_ENV")
    assert chat.read_api_key("GAM_TEST_KEY_ENV") is None
    key = tmp_path / "key"
    key.write_text("sk-file\n")
    assert chat.read_api_key("GAM_TEST_KEY_ENV", str(key)) == "sk-file"
    key.write_text("  \n")
    with pytest.raises(ValueError, match=r"`auth.api_key_file` .*key: the file is empty"):
        chat.read_api_key("GAM_TEST_KEY_ENV", str(key))
    with pytest.raises(ValueError, match=r"`auth.api_key_file` .*missing: cannot read"):
        chat.read_api_key("GAM_TEST_KEY_ENV", str(tmp_path / "missing"))
