"""The ``gam-peer`` command (also ``python -m gam_peer``):

- ``gam-peer info --connect E [--namespace NS]``: prints the world's ``robot/info``;
- ``gam-peer serve-world MODULE:CLASS``: serves a :class:`~gam_peer.world.WorldServer`
  subclass;
- ``gam-peer serve-planner MODULE:CLASS [--name N]``: serves a planner
  (:mod:`gam_peer.planner`);
- ``gam-peer serve-skill MODULE:CLASS [--name N]``: serves a skill (:mod:`gam_peer.skill`,
  default name ``gam``);
- ``gam-peer serve-tracker MODULE:CLASS --name N``: serves a tracker
  (:mod:`gam_peer.tracker`): a :class:`~gam_peer.tracker.Tracker` as it is, a per-frame
  :class:`~gam_peer.tracker.PointTracker` in a :class:`~gam_peer.tracker.TrackerService`
  reading the world on the same session;
- ``gam-peer serve-grounder MODULE:CLASS --key KEY``: serves a grounder on ``KEY``
  (:mod:`gam_peer.grounder`).

``MODULE`` is an importable module (``my_robot.bridge``) or a ``.py`` file. ``CLASS`` is
called with no argument when it takes none, else with one :class:`PeerEnv` (the session,
the namespace, a world client on the session, the ``--set KEY=VALUE`` options).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import inspect
import json
import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Callable, Optional, Protocol, Sequence

import zenoh

from .errors import GamPeerError
from .grounder import GrounderServer
from .keys import DEFAULT_CAMERA, DEFAULT_NAMESPACE, KeySpace
from .planner import PlannerServer
from .session import DEFAULT_PORT, loopback, open_session
from .skill import DEFAULT_SKILL, SkillServer
from .tracker import TrackerServer, TrackerService
from .world import INFO_TIMEOUT_S, WorldClient, WorldServer

__all__ = ["PeerEnv", "load_factory", "build", "tracker_service", "main"]

log = logging.getLogger("gam_peer.cli")


@dataclass
class PeerEnv:
    """What a served class may be built from."""

    session: zenoh.Session
    keys: KeySpace
    #: The ``--set KEY=VALUE`` options.
    options: dict[str, str] = field(default_factory=dict)
    #: The served name (``--name`` of serve-planner, serve-skill, serve-tracker), else
    #: None.
    name: Optional[str] = None

    def world(self, camera: str = "front") -> WorldClient:
        """A client of the world under the same namespace on the same session."""
        return WorldClient(self.session, self.keys, camera)


def load_factory(spec: str) -> Callable[..., Any]:
    """``MODULE:ATTR`` (a module name or a ``.py`` path) -> the attribute."""
    module_name, sep, attr = spec.rpartition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"`{spec}`: expected MODULE:CLASS (e.g. my_bridge:MyWorld or path/to/file.py:MyWorld)")
    if module_name.endswith(".py"):
        path = Path(module_name)
        if not path.is_file():
            raise ValueError(f"`{spec}`: {path} is not a file")
        mod_spec = importlib.util.spec_from_file_location(path.stem, path)
        if mod_spec is None or mod_spec.loader is None:
            raise ValueError(f"`{spec}`: cannot load {path}")
        module = importlib.util.module_from_spec(mod_spec)
        sys.modules[path.stem] = module
        mod_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(module_name)
    try:
        factory: Callable[..., Any] = getattr(module, attr)
    except AttributeError:
        raise ValueError(f"`{spec}`: module `{module_name}` has no `{attr}`") from None
    if not callable(factory):
        raise ValueError(f"`{spec}`: `{attr}` is not a class or function")
    return factory


def build(factory: Callable[..., Any], env: PeerEnv) -> Any:
    """``factory()`` when it takes no positional argument, else ``factory(env)``."""
    try:
        params = list(inspect.signature(factory).parameters.values())
    except (TypeError, ValueError):  # no signature to read: give it the env
        return factory(env)
    kinds = (
        inspect.Parameter.POSITIONAL_ONLY,
        inspect.Parameter.POSITIONAL_OR_KEYWORD,
        inspect.Parameter.VAR_POSITIONAL,
    )
    positional = [p for p in params if p.kind in kinds]
    required = [p for p in positional if p.default is p.empty and p.kind is not inspect.Parameter.VAR_POSITIONAL]
    if len(required) > 1:
        name = getattr(factory, "__name__", repr(factory))
        raise ValueError(f"{name} takes {len(required)} arguments; it must take none or one (a PeerEnv)")
    return factory(env) if positional else factory()


_TRACKER_METHODS = ("info", "reinit", "track")
_POINT_TRACKER_METHODS = ("reinit", "update", "points")


def _has_methods(obj: Any, names: Sequence[str]) -> bool:
    return all(callable(getattr(obj, n, None)) for n in names)


def tracker_service(tracker: Any, env: PeerEnv, name: str, camera: str = DEFAULT_CAMERA) -> Any:
    """What ``serve-tracker`` serves: ``tracker`` itself when it answers the protocol's
    requests (``info``/``reinit``/``track``), else a per-frame tracker
    (``reinit(frame, points)``/``update``/``points``) in a :class:`TrackerService` whose
    reinits read the world's ``camera`` on the env's session."""
    if _has_methods(tracker, _TRACKER_METHODS):
        return tracker
    if _has_methods(tracker, _POINT_TRACKER_METHODS):
        return TrackerService(tracker, env.world(camera), name)
    raise TypeError(
        f"{type(tracker).__name__} has neither info/reinit/track (a tracker server) nor "
        "reinit/update/points (a per-frame tracker)"
    )


def _options(pairs: Sequence[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for p in pairs:
        key, sep, value = p.partition("=")
        if not sep or not key:
            raise ValueError(f"--set `{p}`: expected KEY=VALUE")
        out[key] = value
    return out


def _bus_args(p: argparse.ArgumentParser, default_listen: Optional[str]) -> None:
    listen_help = "endpoint to listen on (repeatable)"
    if default_listen:
        listen_help += f"; default {default_listen}"
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help=listen_help)
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint of a peer or router to connect to (repeatable)",
    )
    p.add_argument(
        "--zenoh-config", metavar="FILE", help="a standard zenoh JSON5 config file; --listen/--connect are added to it"
    )
    p.add_argument("--mode", default="peer", choices=["peer", "client", "router"], help="zenoh mode (default peer)")
    p.add_argument(
        "--namespace", default=DEFAULT_NAMESPACE, help=f"key namespace of the robot (default {DEFAULT_NAMESPACE})"
    )
    p.set_defaults(default_listen=default_listen)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gam-peer", description="A Python peer of the gam protocol (PROTOCOL.md).")
    parser.add_argument(
        "--log-level",
        default=os.environ.get("GAM_PEER_LOG", "info"),
        help="logging level (default info, or $GAM_PEER_LOG)",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    info = sub.add_parser("info", help="print the world's robot/info (JSON)")
    _bus_args(info, None)
    info.add_argument("--timeout-s", type=float, default=10.0, help="how long to wait for the world (default 10 s)")
    info.add_argument("--brief", action="store_true", help="replace the URDF text by its length")

    world = sub.add_parser("serve-world", help="serve a WorldServer subclass MODULE:CLASS")
    world.add_argument("target", metavar="MODULE:CLASS")
    _bus_args(world, loopback(DEFAULT_PORT))
    world.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="an option for the class (PeerEnv.options)"
    )

    planner = sub.add_parser("serve-planner", help="serve a planner MODULE:CLASS on <ns>/planner/<name>")
    planner.add_argument("target", metavar="MODULE:CLASS")
    _bus_args(planner, loopback(DEFAULT_PORT))
    planner.add_argument("--name", help="the planner's key name (default: its `name`, else the class name)")
    planner.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="an option for the class (PeerEnv.options)"
    )

    skill = sub.add_parser("serve-skill", help="serve a skill MODULE:CLASS on <ns>/skill/<name>")
    skill.add_argument("target", metavar="MODULE:CLASS")
    _bus_args(skill, loopback(DEFAULT_PORT))
    skill.add_argument("--name", default=DEFAULT_SKILL, help=f"the skill's key name (default {DEFAULT_SKILL})")
    skill.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="an option for the class (PeerEnv.options)"
    )

    tracker = sub.add_parser("serve-tracker", help="serve a tracker MODULE:CLASS on <ns>/tracker/<name>")
    tracker.add_argument("target", metavar="MODULE:CLASS")
    _bus_args(tracker, loopback(DEFAULT_PORT))
    tracker.add_argument("--name", required=True, help="the tracker's key name")
    tracker.add_argument(
        "--camera",
        default=DEFAULT_CAMERA,
        help=f"the world camera a per-frame tracker's reinit reads (default {DEFAULT_CAMERA})",
    )
    tracker.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="an option for the class (PeerEnv.options)"
    )

    grounder = sub.add_parser("serve-grounder", help="serve a grounder MODULE:CLASS on KEY")
    grounder.add_argument("target", metavar="MODULE:CLASS")
    _bus_args(grounder, loopback(DEFAULT_PORT))
    grounder.add_argument(
        "--key", required=True, help="the key to serve (what --grounder remote=KEY asks, e.g. <ns>/grounder/py/detect)"
    )
    grounder.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="an option for the class (PeerEnv.options)"
    )
    return parser


def _session(args: argparse.Namespace) -> zenoh.Session:
    listen = args.listen or ([args.default_listen] if args.default_listen and not args.zenoh_config else [])
    return open_session(listen=listen, connect=args.connect, mode=args.mode, config_file=args.zenoh_config)


def _on_stop_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (from now on)."""
    stop = threading.Event()

    def on_signal(signum: int, frame: Optional[FrameType]) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop


def _wait_for_signal(stop: Optional[threading.Event] = None) -> None:
    stop = stop if stop is not None else _on_stop_signals()
    while not stop.wait(0.5):
        pass


class _Server(Protocol):
    def start(self) -> Any: ...

    def stop(self) -> None: ...


def _info(args: argparse.Namespace) -> int:
    session = _session(args)
    try:
        world = WorldClient(session, KeySpace(args.namespace))
        world.wait_alive(args.timeout_s)
        obj = world.info(timeout_s=max(INFO_TIMEOUT_S, args.timeout_s)).to_json()
        if args.brief and isinstance(obj.get("urdf"), dict) and "text" in obj["urdf"]:
            obj["urdf"]["text"] = f"<{len(obj['urdf']['text'])} characters>"
        sys.stdout.write(json.dumps(obj, indent=2, ensure_ascii=False) + "\n")
        return 0
    finally:
        session.close()  # type: ignore[no-untyped-call]


def _serve_world(args: argparse.Namespace) -> int:
    factory = load_factory(args.target)
    session = _session(args)
    try:
        keys = KeySpace(args.namespace)
        env = PeerEnv(session=session, keys=keys, options=_options(args.set))
        world = build(factory, env)
        if not isinstance(world, WorldServer):
            raise TypeError(f"{args.target} built a {type(world).__name__}, not a gam_peer.world.WorldServer")
        world.start(session, keys)
        try:
            _wait_for_signal()
        finally:
            world.stop()
            close = getattr(world, "close", None)
            if callable(close):
                close()
        return 0
    finally:
        session.close()  # type: ignore[no-untyped-call]


def _serve_role(args: argparse.Namespace, serve: Callable[[Any, PeerEnv], _Server]) -> int:
    """Builds ``args.target``, serves it with ``serve(obj, env)`` until SIGINT or SIGTERM,
    then stops the server (its liveliness token withdrawn) and closes the object."""
    factory = load_factory(args.target)
    session = _session(args)
    try:
        keys = KeySpace(args.namespace)
        env = PeerEnv(session=session, keys=keys, options=_options(args.set), name=getattr(args, "name", None))
        obj = build(factory, env)
        server = serve(obj, env)
        # From here on a signal stops the server cleanly, also one that comes as soon as
        # its token is seen.
        stop = _on_stop_signals()
        server.start()
        try:
            _wait_for_signal(stop)
        finally:
            server.stop()
            close = getattr(obj, "close", None)
            if callable(close):
                close()
        return 0
    finally:
        session.close()  # type: ignore[no-untyped-call]


def _serve_planner(args: argparse.Namespace) -> int:
    return _serve_role(args, lambda planner, env: PlannerServer(planner, env.session, env.keys, args.name))


def _serve_skill(args: argparse.Namespace) -> int:
    return _serve_role(args, lambda skill, env: SkillServer(skill, env.session, env.keys, args.name))


def _serve_tracker(args: argparse.Namespace) -> int:
    def serve(tracker: Any, env: PeerEnv) -> TrackerServer:
        return TrackerServer(tracker_service(tracker, env, args.name, args.camera), env.session, env.keys, args.name)

    return _serve_role(args, serve)


def _serve_grounder(args: argparse.Namespace) -> int:
    return _serve_role(args, lambda grounder, env: GrounderServer(grounder, env.session, args.key))


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    commands = {
        "info": _info,
        "serve-world": _serve_world,
        "serve-planner": _serve_planner,
        "serve-skill": _serve_skill,
        "serve-tracker": _serve_tracker,
        "serve-grounder": _serve_grounder,
    }
    try:
        return commands[args.command](args)
    except (GamPeerError, ValueError, TypeError, ImportError, zenoh.ZError) as e:
        sys.stderr.write(f"gam-peer {args.command}: {e}\n")
        return 1
