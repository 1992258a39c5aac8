"""gam's trials as ``gam scenario trials`` prints them (one JSON object a line: the Rust
``Trial`` of the scenarios crate), read strictly, and :class:`EpisodeCheck`: the
``sim/truth`` predicates that decide a trial's steps and how their values are read (as
gam's evaluator reads them; see the package's docstring)."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, Optional, Union

from .._schema import Tagged, WireMessage, decode_object, wire
from ..errors import ProtocolError
from ..messages import (
    CoverBlocks,
    Covered,
    Inside,
    Near,
    ObjectKind,
    ObjectTruth,
    Predicate,
    SceneSpec,
    SimEvent,
    TargetQuery,
)

#: A ``placed_near`` step's tolerance when the step names none (gam's default).
DEFAULT_PLACEMENT_TOLERANCE_M = 0.05


# ---------------------------------------------------------------------------------------
# The format (a trial's ``inside`` criterion is PROTOCOL's ``inside`` predicate)


@dataclass(kw_only=True)
class NearStartSuccess(WireMessage, Tagged):
    """The object rests within ``tolerance_m`` (x, y) of where it stood at the reset."""

    TAG: ClassVar[str] = "near_start"
    DENY_UNKNOWN: ClassVar[bool] = True
    object: str
    tolerance_m: float


@dataclass(kw_only=True)
class UncoveredSuccess(WireMessage, Tagged):
    """The block is not covered (and, with the trial's ``uncover_order``, no block later
    in the order was uncovered before it)."""

    TAG: ClassVar[str] = "uncovered"
    DENY_UNKNOWN: ClassVar[bool] = True
    block: str


@dataclass(kw_only=True)
class InsideCountSuccess(WireMessage, Tagged):
    """At least the step's ``repeat_max`` (1 when none) of ``objects`` are inside."""

    TAG: ClassVar[str] = "inside_count"
    DENY_UNKNOWN: ClassVar[bool] = True
    objects: list[str]
    container: str


@dataclass(kw_only=True)
class PlacedNearSuccess(WireMessage, Tagged):
    """The step's placed object rests within ``tolerance_m`` of the step's spot
    (:func:`placement_target`)."""

    TAG: ClassVar[str] = "placed_near"
    DENY_UNKNOWN: ClassVar[bool] = True
    tolerance_m: float


Success = Union[Inside, NearStartSuccess, UncoveredSuccess, InsideCountSuccess, PlacedNearSuccess]


@dataclass(kw_only=True)
class TrialObject(WireMessage):
    """What a planner may be told about an object (the Rust ``ObjectInfo``)."""

    id: str
    kind: ObjectKind
    color: str
    size_m: list[float] = wire(length=3)
    distractor: bool


@dataclass(kw_only=True)
class TrialStep(WireMessage):
    """A step of a trial (the Rust ``Step``)."""

    id: str
    operation: str
    targets: list[TargetQuery] = wire(default_factory=list)
    context: Literal["none", "first_keyframe", "recent"] = "none"
    depends_on: list[str] = wire(default_factory=list)
    attempts: int = wire(default=1, uint=32)
    time_limit_s: float = 120.0
    on_failure: Literal["continue", "abort"] = "continue"
    repeat_max: Optional[int] = wire(default=None, uint=32)
    success: list[Success]


@dataclass(kw_only=True)
class TrialEvent(WireMessage):
    """A scripted event: ``when`` is ``"after_start"`` or ``{"before_step": STEP_ID}``
    (:func:`parse_trial` checks which)."""

    when: Any
    event: SimEvent

    def before_step(self) -> Optional[str]:
        """The step it comes before; None after the start."""
        return None if self.when == "after_start" else str(self.when["before_step"])


@dataclass(kw_only=True)
class Trial(WireMessage):
    """One trial as ``gam scenario trials`` prints it (the Rust ``Trial``)."""

    task: str
    variant: Literal["id", "ood"]
    trial: int = wire(uint=32)
    seed: int = wire(uint=64)
    instruction: str
    scene: SceneSpec
    objects: list[TrialObject] = wire(default_factory=list)
    events: list[TrialEvent] = wire(default_factory=list)
    steps: list[TrialStep]
    uncover_order: list[str] = wire(default_factory=list)
    #: The episode id `gam eval` gives it (``<task>_<variant>_<trial, 3 digits>``), as
    #: `gam scenario trials` prints it.
    episode: str = ""

    def step(self, step_id: str) -> tuple[int, TrialStep]:
        """The index and the step with id ``step_id``; ``KeyError`` naming the trial's steps."""
        for i, s in enumerate(self.steps):
            if s.id == step_id:
                return i, s
        raise KeyError(f"trial {self.name}: no step `{step_id}` (it has: {', '.join(s.id for s in self.steps)})")

    @property
    def name(self) -> str:
        """The episode id: ``episode``, else ``<task>_<variant>_<trial, 3 digits>``."""
        return self.episode or f"{self.task}_{self.variant}_{self.trial:03d}"


def parse_trial(obj: Any, where: str = "trial") -> Trial:
    """A trial from its JSON object; errors name ``where`` and the field."""
    try:
        trial = decode_object(Trial, obj)
    except ProtocolError as e:
        raise ValueError(f"{where}: `{e.field}`: {e.message}" if e.field else f"{where}: {e.message}") from None
    ids = [s.id for s in trial.steps]
    if not ids:
        raise ValueError(f"{where}: `steps`: a trial needs at least one step")
    for k, ev in enumerate(trial.events):
        w = ev.when
        ok = w == "after_start" or (
            isinstance(w, dict) and list(w) == ["before_step"] and isinstance(w["before_step"], str)
        )
        if not ok:
            raise ValueError(f'{where}: `events[{k}].when`: expected "after_start" or {{"before_step": ID}}, got {w!r}')
        s = ev.before_step()
        if s is not None and s not in ids:
            raise ValueError(f"{where}: `events[{k}].when.before_step`: no step `{s}` (steps: {', '.join(ids)})")
    return trial


def _parse_lines(text: str, source: str) -> list[Trial]:
    trials = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{source}: line {n}: not JSON: {e}") from None
        trials.append(parse_trial(obj, f"{source}: line {n}"))
    if not trials:
        raise ValueError(f"{source}: no trials")
    return trials


def read_trials(path: Union[str, Path]) -> list[Trial]:
    """The trials of a JSONL file (one per line, blank lines skipped)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"trials file {p}: cannot read: {e}") from None
    return _parse_lines(text, str(p))


def gam_scenario_trials(
    gam_bin: Union[str, Path],
    scenarios: Sequence[str] = (),
    tasks: Sequence[str] = (),
    split: Optional[str] = None,
    trials_id: Optional[int] = None,
    trials_ood: Optional[int] = None,
    seed: Optional[int] = None,
    timeout_s: float = 120.0,
) -> list[Trial]:
    """Runs ``gam scenario trials [SCENARIOS]... [--task NAME]... [--split S]
    [--trials-id N] [--trials-ood N] [--seed S]`` and parses what it prints."""
    args = [str(gam_bin), "scenario", "trials", *scenarios]
    for t in tasks:
        args += ["--task", t]
    for flag, value in (("--split", split), ("--trials-id", trials_id), ("--trials-ood", trials_ood)):
        if value is not None:
            args += [flag, str(value)]
    if seed is not None:
        args += ["--seed", str(seed)]
    cmd = " ".join(args)
    try:
        out = subprocess.run(args, capture_output=True, text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise ValueError(f"`{cmd}` did not run: {e}") from None
    if out.returncode != 0:
        raise ValueError(f"`{cmd}` failed (exit {out.returncode}): {out.stderr.strip()[-2000:]}")
    return _parse_lines(out.stdout, f"`{cmd}`")


# ---------------------------------------------------------------------------------------
# Success


@dataclass(frozen=True)
class Placement:
    """Where a step places a known object: its id, the spot (base x, y), the tolerance."""

    object: str
    xy_m: tuple[float, float]
    tolerance_m: float


def _xy(o: ObjectTruth) -> tuple[float, float]:
    return (o.pose.translation_m[0], o.pose.translation_m[1])


def placement_target(trial: Trial, step: TrialStep, start: Sequence[ObjectTruth]) -> Optional[Placement]:
    """The placement ``step`` makes (gam's rule): the object is the ``object`` target's
    referent (``object`` form) or the cup the trial's ``cover_blocks`` event put over it
    (``covering_cup``); the spot is a ``start_position`` target's referent at the reset
    or a ``free_spot`` target's ``position_m``; the tolerance the step's ``placed_near``
    or the object's ``near_start`` one, else 0.05 m. None when any of it is missing."""
    query = next((t for t in step.targets if t.role == "object"), None)
    if query is None or query.referent is None:
        return None
    obj: Optional[str] = None
    if query.form == "object":
        obj = query.referent
    elif query.form == "covering_cup":
        covers = [c for e in trial.events if isinstance(e.event, CoverBlocks) for c in e.event.covers]
        obj = next((c.cup for c in covers if c.block == query.referent), None)
    if obj is None:
        return None
    at_start = {o.id: o for o in start}
    spot: Optional[tuple[float, float]] = None
    for t in step.targets:
        if t.form == "start_position" and t.referent in at_start:
            spot = _xy(at_start[t.referent])
        elif t.form == "free_spot" and t.position_m is not None:
            spot = (t.position_m[0], t.position_m[1])
        if spot is not None:
            break
    if spot is None:
        return None
    tolerance = DEFAULT_PLACEMENT_TOLERANCE_M
    for c in step.success:
        if isinstance(c, PlacedNearSuccess) or (isinstance(c, NearStartSuccess) and c.object == obj):
            tolerance = c.tolerance_m
            break
    return Placement(obj, spot, tolerance)


#: A step now: achieved, not (yet), or an ``uncovered`` step done out of the trial's order.
Achieved = Literal["yes", "no", "wrong-order"]


@dataclass
class _Term:
    kind: Literal["all", "none", "count"]
    indices: list[int]
    need: int = 1
    #: For an ``uncovered`` block in the trial's order: the indices of the ``covered``
    #: predicates of the blocks after it (one uncovered: the order was broken).
    later: Optional[list[int]] = None


class EpisodeCheck:
    """The ``sim/truth`` predicates of some steps of ``trial`` and how to read their
    values; ``start`` is the truth at the reset (before the trial's events)."""

    def __init__(self, trial: Trial, steps: Sequence[TrialStep], start: Sequence[ObjectTruth]) -> None:
        self.step_ids = [s.id for s in steps]
        self.predicates: list[Predicate] = []
        self._terms: list[list[_Term]] = []
        at_start = {o.id: o for o in start}
        order: list[int] = []

        def add(p: Predicate) -> int:
            self.predicates.append(p)
            return len(self.predicates) - 1

        for s in steps:
            terms: list[_Term] = []
            for k, c in enumerate(s.success):
                where = f"trial {trial.name}, step `{s.id}`: success[{k}]"
                if isinstance(c, Inside):
                    terms.append(_Term("all", [add(Inside(object=c.object, container=c.container))]))
                elif isinstance(c, NearStartSuccess):
                    o = at_start.get(c.object)
                    if o is None:
                        raise ValueError(f"{where}: `object`: the scene has no `{c.object}` at the reset")
                    near = Near(object=c.object, position_m=list(_xy(o)), tolerance_m=c.tolerance_m)
                    terms.append(_Term("all", [add(near)]))
                elif isinstance(c, PlacedNearSuccess):
                    p = placement_target(trial, s, start)
                    if p is None:
                        raise ValueError(f"{where}: placed_near needs an object target and a spot target")
                    near = Near(object=p.object, position_m=list(p.xy_m), tolerance_m=p.tolerance_m)
                    terms.append(_Term("all", [add(near)]))
                elif isinstance(c, UncoveredSuccess):
                    if trial.uncover_order and not order:
                        order = [add(Covered(block=b)) for b in trial.uncover_order]
                    later = None
                    if c.block in trial.uncover_order:
                        later = order[trial.uncover_order.index(c.block) + 1 :]
                    terms.append(_Term("none", [add(Covered(block=c.block))], later=later))
                else:
                    idx = [add(Inside(object=o, container=c.container)) for o in c.objects]
                    terms.append(_Term("count", idx, s.repeat_max if s.repeat_max is not None else 1))
            self._terms.append(terms)

    def achieved(self, values: Sequence[bool]) -> list[Achieved]:
        """Per step, from the world's values of :attr:`predicates`: ``yes`` when all its
        criteria hold, ``wrong-order`` when a block later in the uncover order is already
        uncovered, else ``no``."""
        if len(values) != len(self.predicates):
            raise ValueError(f"sim/truth: `values` has {len(values)} entries for {len(self.predicates)} predicates")
        out: list[Achieved] = []
        for terms in self._terms:
            ok, wrong = True, False
            for t in terms:
                vs = [bool(values[i]) for i in t.indices]
                if t.kind == "all":
                    ok &= all(vs)
                elif t.kind == "none":
                    ok &= not any(vs)
                else:
                    ok &= sum(vs) >= t.need
                wrong |= t.later is not None and not all(bool(values[i]) for i in t.later)
            out.append("wrong-order" if wrong else "yes" if ok else "no")
        return out
