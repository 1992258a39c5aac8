"""A Python world that forwards every call to another world (a Rust `gam serve world`
in another namespace) through the Python WorldClient: what gam's clients see of it is
what the Python WorldServer makes of the upstream world's answers.

    python -m gam_peer serve-world peers.proxy_world:ProxyWorld \
        --set upstream=tcp/127.0.0.1:UPSTREAM_PORT --set upstream_namespace=gam/upstream

(the tests give it free ports the OS picked)
"""

from __future__ import annotations

from gam_peer import messages as m
from gam_peer.cli import PeerEnv
from gam_peer.session import open_session
from gam_peer.world import WorldClient, WorldServer


class ProxyWorld(WorldServer):
    def __init__(self, env: PeerEnv) -> None:
        upstream = env.options["upstream"]
        namespace = env.options["upstream_namespace"]
        self._session = open_session(connect=[upstream])
        self.up = WorldClient(self._session, namespace)
        self.up.wait_alive(60.0)
        self.up.use_info(self.up.info())

    def close(self) -> None:
        self._session.close()

    def info(self) -> m.RobotInfo:
        return self.up.info()

    def frame(self, instance: bool = False) -> m.Frame:
        return self.up.frame(instance=instance)

    def state(self) -> m.RobotState:
        return self.up.state()

    def execute(self, targets: list[m.ActionTarget]) -> int:
        return self.up.execute(targets).executed_steps

    def reset(self, scene: m.SceneSpec, seed: int) -> m.WorldReply:
        return self.up.reset(scene, seed)

    def event(self, event: m.SimEvent) -> m.WorldReply:
        return self.up.event(event)

    def truth(self, predicates: list[m.Predicate]) -> m.TruthReply:
        return self.up.truth(predicates)

    def sim_info(self) -> m.SimInfo:
        return self.up.sim_info()
