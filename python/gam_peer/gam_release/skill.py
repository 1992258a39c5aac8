""":class:`RunnerSkill`: gam's skill protocol served around upstream's ``GAMRunner`` and
``ActionChunker``, with :class:`ClickHook` (the goal's points into the runner's per-frame
extractor) and :class:`GripperWatch` (the skill's own outcome from the gripper); see the
package's docstring."""

from __future__ import annotations

import contextlib
import inspect
import json
import logging
import math
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Literal, Optional, Union

import numpy as np

from ..errors import ErrorCode, GamPeerError, ProtocolError
from ..messages import Frame, OrientedBox3, PixelPoint, RobotState
from ..skill import (
    ROLES,
    FailureCause,
    GoalContext,
    GroundedTarget,
    Phase,
    PromptPoint,
    SkillFeedback,
    SkillGoal,
    SkillResult,
)
from ..tracker import LabelledPoint, TrackerClient, TrackReinit
from ..world import WorldClient
from .conventions import (
    ActionMapper,
    UpstreamMismatchError,
    UpstreamMissingError,
    action_array,
    import_upstream,
    observation,
)

if TYPE_CHECKING:
    from ..cli import PeerEnv


log = logging.getLogger(__name__)

#: ``--set`` options of :class:`RunnerSkill`.
SKILL_OPTIONS = ("cfg", "ckpt", "tracker", "seed", "settle_chunks")
#: PROTOCOL's words that make an operation a pick-and-place ("SkillGoal", `operation`).
PLACE_WORDS = ("place", "put", "move", "sort", "restore")
#: The slot of each target role: slot 0 the pick (``object``), slot 1 the place.
SLOT = {role: i for i, role in enumerate(ROLES)}
#: The most actions one chunk may take before the chunker asks for a query.
MAX_CHUNK_ACTIONS = 1000
#: A gripper narrower than this holds nothing.
EMPTY_WIDTH_M = 0.002
#: The opening speed assumed when ``robot/info`` gives no ``gripper_speed_m_s`` (the
#: embedded Panda's).
DEFAULT_GRIPPER_SPEED_M_S = 0.2

_BAD = ErrorCode.BAD_REQUEST.value

GripperEvent = Literal["holding", "grasped", "released", "dropped", "closed_empty", "free"]


class ClickHook:
    """Gives clicks to the extractor a runner module builds per frame: while
    :meth:`clicks` is active, the module's ``PatchTokenExtractor`` is a subclass (or a
    wrapper) whose ``clicks_px`` is replaced; :attr:`built` counts the extractors built
    meanwhile."""

    NAME = "PatchTokenExtractor"

    def __init__(self, module: ModuleType) -> None:
        original = getattr(module, self.NAME, None)
        if original is None or not callable(original):
            raise UpstreamMismatchError(
                f"`{module.__name__}` has no `{self.NAME}`: the goal's points cannot reach the released GAM's "
                "detector (this adapter was written for runner.py building one per frame)"
            )
        try:
            signature = inspect.signature(original)
        except (TypeError, ValueError) as e:
            raise UpstreamMismatchError(f"`{module.__name__}.{self.NAME}` has no readable signature: {e}") from None
        if "clicks_px" not in signature.parameters:
            raise UpstreamMismatchError(
                f"`{module.__name__}.{self.NAME}{signature}` takes no `clicks_px`: the goal's points cannot reach it"
            )
        self.module = module
        self.original: Any = original
        self.signature = signature
        self.built = 0
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def clicks(self, clicks: list[Optional[tuple[float, float]]]) -> Iterator[None]:
        """The module's extractor takes ``clicks`` as its ``clicks_px`` meanwhile."""
        hook, original, signature = self, self.original, self.signature

        def substituted(args: tuple[Any, ...], kwargs: dict[str, Any]) -> tuple[tuple[Any, ...], dict[str, Any]]:
            bound = signature.bind(*args, **kwargs)
            bound.arguments["clicks_px"] = list(clicks)
            hook.built += 1
            return bound.args, bound.kwargs

        replacement: Any
        base: Any = original
        if isinstance(original, type):

            def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
                a, k = substituted(args, kwargs)
                base.__init__(self, *a, **k)

            replacement = type(original.__name__, (original,), {"__init__": __init__})
        else:

            def replacement(*args: Any, **kwargs: Any) -> Any:
                a, k = substituted(args, kwargs)
                return original(*a, **k)

        with self._lock:
            setattr(self.module, self.NAME, replacement)
            try:
                yield
            finally:
                setattr(self.module, self.NAME, original)


class GripperWatch:
    """Tells from the gripper widths what happened in a chunk: the width the commands
    alone would give (the protocol's gripper model: the opening moves towards each
    command at ``speed_m_s``) against the width the robot reports."""

    def __init__(self, speed_m_s: float, period_s: float) -> None:
        self.step_m = speed_m_s * period_s
        self.holding = False
        self.held_width = 0.0

    def free_width(self, start: float, commands: Sequence[float]) -> float:
        """The width after ``commands`` from ``start`` with nothing between the fingers."""
        w = start
        for c in commands:
            w = max(w - self.step_m, c) if c < w else min(w + self.step_m, c)
        return w

    def update(self, start: float, commands: Sequence[float], end: float) -> GripperEvent:
        """What the chunk did: ``grasped`` (now blocked by something), ``holding`` (still),
        ``released`` (opened from a hold), ``dropped`` (the hold was lost without
        opening), ``closed_empty`` (closed to nothing), ``free``."""
        if not commands:
            return "holding" if self.holding else "free"
        last = commands[-1]
        blocked = end > EMPTY_WIDTH_M and last < end - 1e-3 and end > self.free_width(start, commands) + 1e-4
        was = self.holding
        self.holding = blocked
        if blocked:
            self.held_width = end
            return "holding" if was else "grasped"
        if was:
            return "released" if max(commands) > self.held_width + 0.002 else "dropped"
        if start > EMPTY_WIDTH_M and end <= EMPTY_WIDTH_M:
            return "closed_empty"
        return "free"


def load_config(path: Union[str, Path]) -> dict[str, Any]:
    """Upstream's config file: ``.yaml`` / ``.yml`` (PyYAML) or ``.json``."""
    p = Path(path)
    if p.suffix not in (".yaml", ".yml", ".json"):
        raise ValueError(f"config {p}: expected a .yaml, .yml or .json file")
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"config {p}: cannot read: {e}") from None
    if p.suffix == ".json":
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"config {p}: not JSON: {e}") from None
    else:
        try:
            import yaml  # type: ignore[import-untyped]
        except ImportError:
            raise UpstreamMissingError(f"config {p}: reading yaml needs PyYAML (pip install pyyaml)") from None
        try:
            obj = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"config {p}: not YAML: {e}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"config {p}: expected a mapping at the top")
    return obj


def n_slots(cfg: Mapping[str, Any]) -> int:
    """The runner's slots, from ``data.slots``: an int >= 1, or a list (its length);
    absent: 2 (the pick and the place)."""
    data = cfg.get("data")
    if data is None:
        return 2
    if not isinstance(data, Mapping):
        raise ValueError(f"config `data`: expected a mapping, got {data!r}")
    slots = data.get("slots", 2)
    if isinstance(slots, list) and slots:
        return len(slots)
    if isinstance(slots, int) and not isinstance(slots, bool) and slots >= 1:
        return slots
    raise ValueError(
        f"config `data.slots`: expected an int >= 1 or a non-empty list, got {slots!r} "
        "(RunnerSkill needs the checkpoint's slot count: set it explicitly)"
    )


def is_pick_and_place(goal: SkillGoal) -> bool:
    """PROTOCOL's rule: a placing word in the operation, or a destination target."""
    op = goal.operation.lower()
    return any(w in op for w in PLACE_WORDS) or any(t.role == "destination" for t in goal.targets)


def _quat_wxyz(r: np.ndarray) -> list[float]:
    """The unit quaternion [w, x, y, z] of a rotation matrix (3, 3)."""
    m = r
    t = float(np.trace(m))
    if t > 0:
        s = 2.0 * math.sqrt(t + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1e-12, 1.0 + m[i, i] - m[j, j] - m[k, k]))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    n = math.sqrt(sum(x * x for x in q))
    return [float(x / n) for x in q]


def _box_vector(box: Mapping[str, Any], key: str, size: int, where: str) -> np.ndarray:
    if key not in box:
        raise UpstreamMismatchError(f"{where}: no `{key}` (a box has slot, p, extents, R)")
    try:
        v = np.asarray(box[key], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise UpstreamMismatchError(f"{where}.{key}: not numeric: {e}") from None
    if v.shape != (size,) or not np.all(np.isfinite(v)):
        raise UpstreamMismatchError(f"{where}.{key}: expected {size} finite numbers, got {box[key]!r}")
    return v


def boxes_by_slot(boxes: Any) -> dict[int, OrientedBox3]:
    """The boxes ``GAMRunner.act`` returned, by slot; ``UpstreamMismatchError`` naming the
    box and key when one is not ``{slot, p, extents, R (row-major)}``."""
    if not isinstance(boxes, (list, tuple)):
        raise UpstreamMismatchError(f"GAMRunner.act: `boxes` must be a list, got {type(boxes).__name__}")
    out: dict[int, OrientedBox3] = {}
    for i, b in enumerate(boxes):
        where = f"GAMRunner.act: boxes[{i}]"
        if not isinstance(b, Mapping):
            raise UpstreamMismatchError(f"{where}: expected a dict, got {type(b).__name__}")
        slot = b.get("slot")
        if isinstance(slot, bool) or not isinstance(slot, (int, np.integer)):
            raise UpstreamMismatchError(f"{where}.slot: expected an int, got {slot!r}")
        r = _box_vector(b, "R", 9, where).reshape(3, 3)
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-3):
            raise UpstreamMismatchError(f"{where}.R: not a rotation: {r.tolist()}")
        out[int(slot)] = OrientedBox3(
            center_m=[float(x) for x in _box_vector(b, "p", 3, where)],
            extents_m=[float(x) for x in _box_vector(b, "extents", 3, where)],
            rotation_wxyz=_quat_wxyz(r),
        )
    return out


def _option(value: Any, options: Mapping[str, str], key: str, default: Any) -> Any:
    return value if value is not None else options.get(key, default)


def _count_option(value: Optional[int], options: Mapping[str, str], key: str, default: int) -> int:
    v = _option(value, options, key, default)
    try:
        number = int(v) if isinstance(v, str) else v
    except ValueError:
        number = None
    if isinstance(number, bool) or not isinstance(number, int):
        raise ValueError(f"RunnerSkill: `{key}` must be an integer, got {v!r}")
    if number < 0:
        raise ValueError(f"RunnerSkill: `{key}` must be >= 0, got {number}")
    return number


class RunnerSkill:
    """gam's skill around upstream's ``GAMRunner`` and ``ActionChunker``; see the
    package's docstring. ``env`` is what ``gam-peer serve-skill`` builds it with (its
    ``--set`` options and a world client on its session); in a program give ``world``
    and the options as keywords instead (``runner`` replaces ``GAMRunner(cfg, ckpt)``)."""

    def __init__(
        self,
        env: Optional["PeerEnv"] = None,
        *,
        world: Optional[WorldClient] = None,
        cfg: Union[str, Path, Mapping[str, Any], None] = None,
        ckpt: Optional[str] = None,
        tracker: Optional[str] = None,
        seed: Optional[int] = None,
        settle_chunks: Optional[int] = None,
        runner: Any = None,
    ) -> None:
        options = dict(env.options) if env is not None else {}
        for k in options:
            if k not in SKILL_OPTIONS:
                raise ValueError(f"--set {k}: unknown option (known: {', '.join(SKILL_OPTIONS)})")
        cfg = _option(cfg, options, "cfg", None)
        if cfg is None:
            raise ValueError("RunnerSkill needs `cfg` (upstream's config: --set cfg=PATH)")
        self.cfg: dict[str, Any] = load_config(cfg) if isinstance(cfg, (str, Path)) else dict(cfg)
        self.eval_cfg: Mapping[str, Any] = self.cfg.get("eval", {})
        if not isinstance(self.eval_cfg, Mapping):
            raise ValueError(f"config `eval`: expected a mapping (ActionChunker.from_config's), got {self.eval_cfg!r}")
        self.n_slots = n_slots(self.cfg)
        ckpt = _option(ckpt, options, "ckpt", None)
        tracker = _option(tracker, options, "tracker", "segment")
        self.tracker_name: Optional[str] = None if tracker in ("", "none") else str(tracker)
        self.seed = _count_option(seed, options, "seed", 0)
        self.settle_chunks = _count_option(settle_chunks, options, "settle_chunks", 2)
        if world is None:
            if env is None:
                raise ValueError("RunnerSkill needs a world client (`world=`) or a PeerEnv")
            world = env.world()
        self.world = world
        self.world.wait_alive(30.0)
        self.info = self.world.info()
        self.world.use_info(self.info)
        self.mapper = ActionMapper(self.info)
        speed = self.info.gripper_speed_m_s
        self._gripper_speed = speed if speed is not None else DEFAULT_GRIPPER_SPEED_M_S
        runner_mod = import_upstream("GAM.eval.runner")
        self._chunker_cls: Any = getattr(import_upstream("GAM.eval.chunker"), "ActionChunker", None)
        if self._chunker_cls is None:
            raise UpstreamMismatchError("`GAM.eval.chunker` has no `ActionChunker`")
        self.hook = ClickHook(runner_mod)
        if runner is None:
            if ckpt is None:
                raise ValueError("RunnerSkill needs `ckpt` (a checkpoint path or hf://...: --set ckpt=...)")
            runner_cls = getattr(runner_mod, "GAMRunner", None)
            if runner_cls is None:
                raise UpstreamMismatchError("`GAM.eval.runner` has no `GAMRunner`")
            runner = runner_cls(self.cfg, str(ckpt))
        self.runner: Any = runner
        self.tracker: Optional[TrackerClient] = (
            TrackerClient(self.world.session, self.world.keys, self.tracker_name) if self.tracker_name else None
        )
        self._tracker_instance: Optional[bool] = None
        self._goals = 0
        log.info(
            "RunnerSkill: the released GAM's runner, %d slots, tracker %s", self.n_slots, self.tracker_name or "none"
        )

    # --- the goal's rules --------------------------------------------------------------

    def validate(self, goal: SkillGoal) -> None:
        """PROTOCOL's rules the common checks leave to the skill: the camera, the
        points on the frame (``bad-request`` naming the field)."""
        cam = self.info.cameras[0] if self.info.cameras else None
        name = self.world.camera
        for i, t in enumerate(goal.targets):
            if t.frame.camera != name:
                raise ProtocolError(_BAD, f"unknown frame: camera `{t.frame.camera}`", f"targets[{i}].frame.camera")
            if cam is None:
                continue
            w, h = cam.intrinsics.width_px, cam.intrinsics.height_px
            for k, p in enumerate(t.points):
                if not (-0.5 <= p.x_px < w - 0.5 and -0.5 <= p.y_px < h - 0.5):
                    raise ProtocolError(
                        _BAD, f"point ({p.x_px}, {p.y_px}) is off the frame", f"targets[{i}].points[{k}]"
                    )

    def observation(self, frame: Frame, state: RobotState) -> dict[str, np.ndarray]:
        """What the runner is given (:func:`~gam_peer.gam_release.observation`)."""
        return observation(frame, state)

    # --- a goal ------------------------------------------------------------------------

    def _goal_points(self, goal: SkillGoal) -> dict[str, list[PixelPoint]]:
        out: dict[str, list[PixelPoint]] = {}
        for t in goal.targets:
            if t.points:
                out[t.role] = list(t.points)
            elif t.box is not None:
                b = t.box
                out[t.role] = [PixelPoint(x_px=0.5 * (b.x0_px + b.x1_px), y_px=0.5 * (b.y0_px + b.y1_px))]
        return out

    def _prompts(self, goal: SkillGoal, frame: Frame, state: RobotState, first: bool) -> list[PromptPoint]:
        points = self._goal_points(goal)
        if self.tracker is None:
            return [PromptPoint(role=r, point=p, visible=True) for r, ps in points.items() for p in ps]
        reinit = None
        if first:
            seq = next((t.frame.seq for t in goal.targets if t.frame.seq is not None), None)
            labelled = [LabelledPoint(label=r, point=p) for r, ps in points.items() for p in ps]
            reinit = TrackReinit(points=labelled, keep_seq=seq)
        reply = self.tracker.track(frame, state, reinit)
        return [PromptPoint(role=p.label, point=p.point, visible=p.visible) for p in reply.points]

    def _clicks(self, prompts: Sequence[PromptPoint]) -> list[Optional[tuple[float, float]]]:
        """One click per slot: the role's first visible point, else its first (a lost
        point keeps its last position, as upstream's tracker does); None without one."""
        clicks: list[Optional[tuple[float, float]]] = [None] * self.n_slots
        for role, slot in SLOT.items():
            mine = [p for p in prompts if p.role == role]
            best = next((p for p in mine if p.visible), mine[0] if mine else None)
            if best is not None and slot < self.n_slots:
                clicks[slot] = (float(best.point.x_px), float(best.point.y_px))
        return clicks

    @staticmethod
    def _grounded(role: str, label: str, boxes: Mapping[int, OrientedBox3]) -> GroundedTarget:
        box = boxes.get(SLOT.get(role, -1))
        return GroundedTarget(role=role, label=label, box_base=box, score=0.0 if box is None else 1.0)

    def _observe(self) -> tuple[Frame, RobotState]:
        if self.tracker is not None and self._tracker_instance is None:
            # Before the first frame: a tracker that needs instance ids gets them from it on.
            self._tracker_instance = self.tracker.info().needs_instance_ids
        return self.world.frame(instance=bool(self._tracker_instance)), self.world.state()

    def _query(
        self, obs: dict[str, np.ndarray], clicks: list[Optional[tuple[float, float]]], prefix: Optional[np.ndarray]
    ) -> tuple[Any, dict[int, OrientedBox3]]:
        """``runner.act`` with ``clicks`` as the extractor's; the chunk and the boxes by slot."""
        built = self.hook.built
        with self.hook.clicks(clicks):
            out = self.runner.act(obs["rgb"], obs["depth"], obs["K"], obs["E"], obs["state"], prefix=prefix)
        if self.hook.built == built:
            raise UpstreamMismatchError(
                "GAMRunner.act built no PatchTokenExtractor: the goal's points did not reach the detector"
            )
        if not (isinstance(out, tuple) and len(out) == 2):
            raise UpstreamMismatchError(f"GAMRunner.act: expected (chunk, boxes), got {type(out).__name__}")
        return out[0], boxes_by_slot(out[1])

    def _chunk(
        self, chunker: Any, obs: dict[str, np.ndarray], clicks: list[Optional[tuple[float, float]]]
    ) -> tuple[list[np.ndarray], dict[int, OrientedBox3]]:
        """The chunker's actions up to its next query, and the boxes of this query."""
        seen: dict[int, OrientedBox3] = {}

        def predict(prefix: Optional[np.ndarray] = None) -> Any:
            chunk, boxes = self._query(obs, clicks, prefix)
            seen.clear()
            seen.update(boxes)
            return chunk

        actions = [action_array(chunker.act(predict), "ActionChunker.act")]
        while not chunker.needs_query():
            if len(actions) >= MAX_CHUNK_ACTIONS:
                raise UpstreamMismatchError(
                    f"ActionChunker: {MAX_CHUNK_ACTIONS} actions without needs_query(): it never asks for a query"
                )
            actions.append(action_array(chunker.act(predict), "ActionChunker.act"))
        return actions, seen

    def run(self, goal: SkillGoal, ctx: GoalContext) -> SkillResult:
        t0 = time.monotonic()
        gid = goal.goal_id
        place = is_pick_and_place(goal)
        seed = self.seed + self._goals
        self._goals += 1
        self.runner.reset(goal.operation, seed)
        chunker = self._chunker_cls.from_config(self.eval_cfg)
        watch = GripperWatch(self._gripper_speed, self.info.control_period_s)
        chunks, settle = 0, -1
        phase: Phase = "approach"

        def result(cause: Optional[FailureCause], message: str) -> SkillResult:
            dt = time.monotonic() - t0
            if cause is None:
                return SkillResult.succeeded(gid, chunks, dt)
            return SkillResult.failed(gid, cause, message, chunks, dt)

        while True:
            if ctx.cancelled:
                return result("cancelled", f"cancelled after {chunks} chunks")
            if chunks >= goal.limits.max_chunks:
                return result("timeout", f"max_chunks ({goal.limits.max_chunks}) reached")
            if time.monotonic() - t0 >= goal.limits.max_duration_s:
                return result("timeout", f"max_duration_s ({goal.limits.max_duration_s} s) reached")
            try:
                frame, state = self._observe()
                prompts = self._prompts(goal, frame, state, chunks == 0)
            except GamPeerError as e:
                return result("internal", f"observing: {e}")
            actions, boxes = self._chunk(chunker, self.observation(frame, state), self._clicks(prompts))
            targets, clamped = self.mapper.chunk(actions, state.q_rad)
            if clamped:
                log.warning("goal `%s`, chunk %d: %d actions clamped into the limits", gid, chunks, clamped)
            try:
                reply = self.world.execute(targets)
            except GamPeerError as e:
                return result("internal", f"executing the chunk: {e}")
            executed = targets[: reply.executed_steps]
            event = watch.update(
                state.gripper_width_m, [t.gripper_width_m for t in executed], reply.state.gripper_width_m
            )
            chunks += 1
            if event in ("grasped", "holding"):
                phase = "transfer" if place else "lift"
            elif event == "released":
                phase = "retreat"
            elif phase == "approach" and executed and executed[-1].gripper_width_m < state.gripper_width_m:
                phase = "grasp"
            grounded = [self._grounded(t.role, t.label, boxes) for t in goal.targets]
            ctx.feedback(
                SkillFeedback(
                    goal_id=gid,
                    chunk_index=chunks - 1,
                    phase=phase,
                    grounded=grounded,
                    prompts=prompts,
                    frame_seq=frame.header.seq,
                    state=reply.state,
                    executed=executed,
                )
            )
            if event == "closed_empty":
                return result("grasp-missed", f"the gripper closed to {1000 * reply.state.gripper_width_m:.1f} mm")
            if event == "dropped" or (event == "released" and not place):
                return result("dropped", "the gripper let go of the object")
            if settle < 0 and ((place and event == "released") or (not place and event == "grasped")):
                settle = self.settle_chunks
            elif settle > 0 and not place and not watch.holding:
                return result("dropped", "the gripper let go of the object")
            elif settle > 0:
                settle -= 1
            if settle == 0:
                return result(None, "")

    def close(self) -> None:
        """Nothing to release (the runner lives as long as the process)."""
