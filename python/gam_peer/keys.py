"""The key expressions of one robot's namespace (PROTOCOL.md "Key expressions")."""

from __future__ import annotations

import re

__all__ = ["DEFAULT_NAMESPACE", "DEFAULT_CAMERA", "KeySpace", "valid_chunk"]

#: The default namespace, ``gam/<robot>`` for the Panda.
DEFAULT_NAMESPACE = "gam/panda"
#: The camera of the embedded world.
DEFAULT_CAMERA = "front"

_BAD_CHUNK = re.compile(r"[*$?#/\s]")


def valid_chunk(chunk: str) -> bool:
    """Whether ``chunk`` is one key chunk: non-empty, no ``*``, ``$``, ``?``, ``#``, ``/``
    or whitespace."""
    return bool(chunk) and not _BAD_CHUNK.search(chunk)


class KeySpace:
    """The keys under a namespace like ``gam/panda`` or ``lab/arm2``."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE) -> None:
        if not namespace:
            raise ValueError("namespace ``: is empty")
        if not all(valid_chunk(c) for c in namespace.split("/")):
            raise ValueError(
                f"namespace `{namespace}`: chunks must be non-empty and hold no `*`, `$`, `?`, `#` or spaces"
            )
        self._ns = namespace

    @classmethod
    def for_robot(cls, robot: str) -> "KeySpace":
        """``gam/<robot>``."""
        return cls(f"gam/{robot}")

    @property
    def namespace(self) -> str:
        return self._ns

    def __repr__(self) -> str:
        return f"KeySpace({self._ns!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, KeySpace) and other._ns == self._ns

    def __hash__(self) -> int:
        return hash(self._ns)

    def _key(self, rest: str) -> str:
        return f"{self._ns}/{rest}"

    @staticmethod
    def _chunk(kind: str, name: str) -> str:
        if not valid_chunk(name):
            raise ValueError(f"{kind} name `{name}` is not one key chunk (no `/`, wildcards or spaces)")
        return name

    # World
    def camera_frame(self, camera: str = DEFAULT_CAMERA) -> str:
        return self._key(f"camera/{self._chunk('camera', camera)}/frame")

    def robot_state(self) -> str:
        return self._key("robot/state")

    def robot_execute(self) -> str:
        return self._key("robot/execute")

    def robot_info(self) -> str:
        return self._key("robot/info")

    def sim_reset(self) -> str:
        return self._key("sim/reset")

    def sim_event(self) -> str:
        return self._key("sim/event")

    def sim_truth(self) -> str:
        return self._key("sim/truth")

    def sim_info(self) -> str:
        return self._key("sim/info")

    def test_reset(self) -> str:
        return self._key("test/reset")

    def test_event(self) -> str:
        return self._key("test/event")

    def relative(self, rest: str) -> str:
        """``<ns>/<rest>`` (``relative("sim/reset")``)."""
        return self._key(rest)

    # Skill
    def skill_goal(self, skill: str = "gam") -> str:
        return self._key(f"skill/{self._chunk('skill', skill)}/goal")

    def skill_cancel(self, skill: str = "gam") -> str:
        return self._key(f"skill/{self._chunk('skill', skill)}/cancel")

    def skill_goal_put(self, skill: str, client: str) -> str:
        return self._key(f"skill/{self._chunk('skill', skill)}/goals/{self._chunk('client', client)}")

    def skill_goal_puts(self, skill: str = "gam") -> str:
        return self._key(f"skill/{self._chunk('skill', skill)}/goals/*")

    def skill_replies(self, skill: str, client: str) -> str:
        return self._key(f"skill/{self._chunk('skill', skill)}/replies/{self._chunk('client', client)}")

    # Tracker
    def tracker_reinit(self, tracker: str) -> str:
        return self._key(f"tracker/{self._chunk('tracker', tracker)}/reinit")

    def tracker_track(self, tracker: str) -> str:
        return self._key(f"tracker/{self._chunk('tracker', tracker)}/track")

    def tracker_info(self, tracker: str) -> str:
        return self._key(f"tracker/{self._chunk('tracker', tracker)}/info")

    # Planner
    def planner_prefix(self, name: str) -> str:
        """``<ns>/planner/<name>``: its keys are ``<prefix>/begin`` and ``<prefix>/select``."""
        return self._key(f"planner/{self._chunk('planner', name)}")

    def planner_begin(self, name: str) -> str:
        return f"{self.planner_prefix(name)}/begin"

    def planner_select(self, name: str) -> str:
        return f"{self.planner_prefix(name)}/select"

    # Liveliness
    def alive_controller(self, controller: str) -> str:
        """The liveliness token of controller ``controller`` (the world's lease)."""
        if not valid_chunk(controller):
            raise ValueError(f"controller `{controller}` is not one key chunk (no `/`, wildcards or spaces)")
        return self._key(f"alive/controller/{controller}")

    def alive(self, component: str) -> str:
        """The liveliness token of a component: ``world``, ``skill/gam``, ``planner/py``."""
        if not all(valid_chunk(c) for c in component.split("/")):
            raise ValueError(f"component `{component}` is not a key (no wildcards or spaces)")
        return self._key(f"alive/{component}")
