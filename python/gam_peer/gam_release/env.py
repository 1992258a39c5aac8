""":class:`GamWorldEnv`: upstream's environment adapter protocol over a gam world, one
episode per trial, and its config :class:`EnvConfig` (the ``gam_peer:`` section); see
the package's docstring."""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from ..errors import ErrorCode, RemoteError
from ..session import open_session
from ..world import WorldClient
from .conventions import ActionMapper, action_array, observation
from .trials import EpisodeCheck, Trial, TrialEvent, TrialStep, gam_scenario_trials, read_trials

log = logging.getLogger(__name__)

#: The keys of the ``gam_peer:`` section.
ENV_KEYS = (
    "connect",
    "namespace",
    "trials_file",
    "scenarios",
    "task",
    "split",
    "trials_id",
    "trials_ood",
    "seed",
    "gam_bin",
    "step",
    "max_steps",
    "clamp",
    "timeout_s",
)
#: The keys that choose what `gam scenario trials` prints (not with ``trials_file``).
_COMMAND_KEYS = ("scenarios", "task", "split", "trials_id", "trials_ood", "seed")
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_NAMESPACE = "gam/panda"


def _opt_int(sec: Mapping[str, Any], key: str, least: int = 0) -> Optional[int]:
    v = sec.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < least:
        want = "a non-negative integer" if least == 0 else f"an integer >= {least}"
        raise ValueError(f"gam_peer.{key}: expected {want}, got {v!r}")
    return v


def _opt_str(sec: Mapping[str, Any], key: str) -> Optional[str]:
    v = sec.get(key)
    if v is not None and not (isinstance(v, str) and v):
        raise ValueError(f"gam_peer.{key}: expected a non-empty string, got {v!r}")
    return v


def _names(sec: Mapping[str, Any], key: str, what: str) -> list[str]:
    """A string or a list of non-empty strings (absent: none)."""
    v = sec.get(key)
    names = [] if v is None else [v] if isinstance(v, str) else v
    if not isinstance(names, list) or not all(isinstance(t, str) and t for t in names):
        raise ValueError(f"gam_peer.{key}: expected {what} or a list of them, got {v!r}")
    return list(names)


@dataclass
class EnvConfig:
    """The ``gam_peer:`` section of the config (see the package's docstring)."""

    connect: list[str] = field(default_factory=lambda: [DEFAULT_CONNECT])
    namespace: str = DEFAULT_NAMESPACE
    trials_file: Optional[str] = None
    scenarios: list[str] = field(default_factory=list)
    tasks: list[str] = field(default_factory=list)
    split: Optional[str] = None
    trials_id: Optional[int] = None
    trials_ood: Optional[int] = None
    seed: Optional[int] = None
    gam_bin: str = "gam"
    step: Optional[str] = None
    max_steps: Optional[int] = None
    clamp: bool = True
    timeout_s: float = 30.0

    @classmethod
    def from_cfg(cls, cfg: Any) -> "EnvConfig":
        """From the whole config upstream passes; errors name ``gam_peer.<key>``."""
        if not isinstance(cfg, Mapping):
            raise ValueError(f"GamWorldEnv: the config must be a mapping (the whole yaml), got {type(cfg).__name__}")
        sec = cfg.get("gam_peer")
        if not isinstance(sec, Mapping):
            raise ValueError(
                "GamWorldEnv: the config has no `gam_peer:` mapping (it needs at least `trials_file` or `task`)"
            )
        for k in sec:
            if k not in ENV_KEYS:
                raise ValueError(f"gam_peer.{k}: unknown key (known: {', '.join(ENV_KEYS)})")
        given = [k for k in _COMMAND_KEYS if sec.get(k) is not None]
        if sec.get("trials_file") is not None and given:
            raise ValueError(
                f"gam_peer: {', '.join(given)} choose what `gam scenario trials` prints; "
                "they do not go with `trials_file`"
            )
        split = _opt_str(sec, "split")
        if split is not None and split not in ("id", "ood"):
            raise ValueError(f"gam_peer.split: expected `id` or `ood`, got {split!r}")
        clamp = sec.get("clamp", True)
        if not isinstance(clamp, bool):
            raise ValueError(f"gam_peer.clamp: expected true or false, got {clamp!r}")
        timeout = sec.get("timeout_s", cls.timeout_s)
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout < math.inf:
            raise ValueError(f"gam_peer.timeout_s: expected a positive number, got {timeout!r}")
        connect = _names(sec, "connect", "an endpoint") if "connect" in sec else [DEFAULT_CONNECT]
        if not connect:
            raise ValueError("gam_peer.connect: expected an endpoint or a list of them, got []")
        return cls(
            connect=connect,
            namespace=_opt_str(sec, "namespace") or DEFAULT_NAMESPACE,
            trials_file=_opt_str(sec, "trials_file"),
            scenarios=_names(sec, "scenarios", "a scenario file or directory"),
            tasks=_names(sec, "task", "a task name"),
            split=split,
            trials_id=_opt_int(sec, "trials_id"),
            trials_ood=_opt_int(sec, "trials_ood"),
            seed=_opt_int(sec, "seed"),
            gam_bin=_opt_str(sec, "gam_bin") or os.environ.get("GAM_BIN") or "gam",
            step=_opt_str(sec, "step"),
            max_steps=_opt_int(sec, "max_steps", least=1),
            clamp=clamp,
            timeout_s=float(timeout),
        )

    def load_trials(self) -> list[Trial]:
        """The trials file's trials, else what `gam scenario trials` prints."""
        if self.trials_file is not None:
            return read_trials(self.trials_file)
        return gam_scenario_trials(
            self.gam_bin, self.scenarios, self.tasks, self.split, self.trials_id, self.trials_ood, self.seed
        )


class GamWorldEnv:
    """Upstream's environment adapter over a gam world; see the package's docstring.
    :attr:`episode` describes the episode so far (trial, instruction, steps, budget,
    per-step achievement, clamped actions, the error that ended it, and ``wrong_order``:
    the steps done out of the trial's uncover order, when that ended it)."""

    def __init__(self, cfg: Mapping[str, Any]) -> None:
        self.config = EnvConfig.from_cfg(cfg)
        self.trials = self.config.load_trials()
        if self.config.step is not None:
            for i, t in enumerate(self.trials):
                try:
                    t.step(self.config.step)
                except KeyError as e:
                    raise ValueError(f"gam_peer.step: episode {i}: {e.args[0]}") from None
        self.n_episodes = len(self.trials)
        self.session = open_session(connect=self.config.connect)
        try:
            self.world = WorldClient(self.session, self.config.namespace)
            self.world.wait_alive(self.config.timeout_s)
            self.info = self.world.info(timeout_s=self.config.timeout_s)
            self.world.use_info(self.info)
            needed = ["sim/reset", "sim/truth"] + (["sim/event"] if any(t.events for t in self.trials) else [])
            missing = [k for k in needed if not self.info.serves_key(k)]
            if missing:
                raise ValueError(
                    f"the world under `{self.config.namespace}` does not serve {', '.join(missing)} "
                    "(GamWorldEnv needs a simulator: gam serve world)"
                )
            self.mapper = ActionMapper(self.info, self.config.clamp)
        except BaseException:
            self.session.close()  # type: ignore[no-untyped-call]
            raise
        self._closed = False
        self._trial: Optional[Trial] = None
        self._check: Optional[EpisodeCheck] = None
        self._pending: list[tuple[int, TrialEvent]] = []
        self._q: list[float] = []
        self._done = False
        self.episode: dict[str, Any] = {}
        log.info("GamWorldEnv: %d episodes, world `%s`", self.n_episodes, self.config.namespace)

    def _budget(self, steps: Sequence[TrialStep]) -> int:
        if self.config.max_steps is not None:
            return self.config.max_steps
        seconds = sum(s.time_limit_s * s.attempts * (s.repeat_max or 1) for s in steps)
        return max(1, math.ceil(seconds / self.info.control_period_s - 1e-9))

    def reset(self, episode: int) -> str:
        """Resets the world to trial ``episode``; returns the instruction."""
        if isinstance(episode, bool) or not isinstance(episode, (int, np.integer)):
            raise TypeError(f"GamWorldEnv.reset: `episode` must be an int, got {type(episode).__name__}")
        if not 0 <= int(episode) < self.n_episodes:
            raise IndexError(f"GamWorldEnv.reset: episode {episode} is not in [0, {self.n_episodes})")
        trial = self.trials[int(episode)]
        reply = self.world.reset(trial.scene, trial.seed)
        if self.config.step is not None:
            index, step = trial.step(self.config.step)
            steps, instruction = [step], step.operation
            first = {s.id for s in trial.steps[: index + 1]}
        else:
            steps, instruction = list(trial.steps), trial.instruction
            first = {trial.steps[0].id}
        self._check = EpisodeCheck(trial, steps, reply.objects)
        self._pending = []
        order = {s.id: i for i, s in enumerate(trial.steps)}
        for ev in trial.events:
            before = ev.before_step()
            if before is None or before in first:
                self.world.event(ev.event)
            else:
                self._pending.append((order[before], ev))
        self._trial, self._q, self._done = trial, list(reply.state.q_rad), False
        self.episode = {
            "trial": trial.name,
            "instruction": instruction,
            "steps": 0,
            "budget": self._budget(steps),
            "achieved": dict.fromkeys(self._check.step_ids, False),
            "clamped": 0,
            "error": None,
        }
        if self._pending:
            self._evaluate()  # the events whose earlier steps hold already
        log.info("episode %d: %s (%s), budget %d steps", episode, trial.name, instruction, self.episode["budget"])
        return instruction

    def observe(self) -> dict[str, np.ndarray]:
        """The world's frame and state as upstream's observation."""
        if self._trial is None:
            raise RuntimeError("GamWorldEnv.observe: reset(episode) first")
        frame = self.world.frame()
        state = self.world.state()
        return observation(frame, state)

    def _evaluate(self) -> Optional[bool]:
        """True when every considered step is achieved now, False when not yet, None when
        a step was done out of the trial's uncover order (the episode has failed).
        Without ``step``, the events that come before a step whose earlier steps are all
        achieved are performed first (then the steps are judged again)."""
        assert self._check is not None and self._trial is not None
        while True:
            truth = self.world.truth(self._check.predicates)
            achieved = self._check.achieved(truth.values)
            pairs = list(zip(self._check.step_ids, achieved, strict=True))
            self.episode["achieved"] = {sid: a == "yes" for sid, a in pairs}
            wrong = [sid for sid, a in pairs if a == "wrong-order"]
            if wrong:
                self.episode["wrong_order"] = wrong
                return None
            done_ids = {sid for sid, a in pairs if a == "yes"}
            due = [(i, ev) for i, ev in self._pending if all(s.id in done_ids for s in self._trial.steps[:i])]
            if not due:
                return all(a == "yes" for a in achieved)
            for item in due:
                log.info("performing the event before step `%s`", item[1].before_step())
                self.world.event(item[1].event)
                self._pending.remove(item)

    def step(self, action: Any) -> tuple[bool, bool]:
        """Executes one action (a one-target chunk); returns (done, success)."""
        if self._trial is None:
            raise RuntimeError("GamWorldEnv.step: reset(episode) first")
        if self._done:
            raise RuntimeError("GamWorldEnv.step: the episode is done; reset(episode) starts the next")
        a = action_array(action, "GamWorldEnv.step")
        target, clamped = self.mapper.target(a, self._q)
        if clamped:
            if self.episode["clamped"] == 0:
                log.warning("an action was clamped into the joint position or velocity limits (counted per episode)")
            self.episode["clamped"] += 1
        try:
            reply = self.world.execute([target])
        except RemoteError as e:
            if e.code != ErrorCode.SAFETY_REJECTED.value:
                raise
            log.warning("episode %s: the world refused an action: %s", self._trial.name, e)
            return self._fail(str(e))
        self._q = list(reply.state.q_rad)
        self.episode["steps"] += 1
        success = self._evaluate()
        if success is None:
            wrong = ", ".join(self.episode["wrong_order"])
            log.warning("episode %s: step(s) %s done out of the trial's uncover order", self._trial.name, wrong)
            return self._fail(f"wrong order: step(s) {wrong}: a block later in the uncover order was uncovered first")
        self._done = success or self.episode["steps"] >= self.episode["budget"]
        return self._done, success

    def _fail(self, error: str) -> tuple[bool, bool]:
        self.episode["error"] = error
        self._done = True
        return True, False

    def close(self) -> None:
        """Closes the session (once)."""
        if not self._closed:
            self._closed = True
            self.session.close()  # type: ignore[no-untyped-call]
