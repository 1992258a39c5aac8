"""A simple planner for `gam eval --planner zenoh=py`: it asks the world's `sim/truth`
where the objects are and projects points into the current frame with the frame's
intrinsics and `T_base_camera`:

- `object`: the centre of the referent's box now;
- `start_position`: where the referent stood (its footprint centre) at the episode's
  begin, which comes after the start keyframe and before any event;
- any other form: `none`.

    python -m gam_peer serve-planner peers.truth_planner:TruthPlanner --name py --connect WORLD
"""

from __future__ import annotations

from typing import Optional

from gam_peer import messages as m
from gam_peer.cli import PeerEnv
from gam_peer.messages import project


class TruthPlanner:
    name = "truth-planner"
    needs_instance_ids = False

    def __init__(self, env: PeerEnv) -> None:
        self.world = env.world()
        self.episode: Optional[str] = None
        self.start: dict[str, list[float]] = {}

    def begin(self, episode: str) -> None:
        self.episode = episode
        self.start = {o.id: list(o.pose.translation_m) for o in self.world.truth().objects}

    def select(self, request: m.SelectRequest) -> m.SelectAnswer:
        truth = self.world.truth()
        header = request.frame.header
        selections = []
        said = []
        for q in request.queries:
            point: Optional[list[float]] = None
            if q.form == "object" and q.referent is not None:
                point = list(truth.object(q.referent).box_base.center_m)
            elif q.form == "start_position" and q.referent in self.start:
                point = self.start[q.referent]
            px = project(header.intrinsics, header.T_base_camera, point) if point is not None else None
            if px is None:
                selections.append(m.Selection(role=q.role, points=[], none=True))
                said.append(f"{q.role}: none")
            else:
                selections.append(m.Selection(role=q.role, points=[px], none=False))
                said.append(f"{q.role}: ({px.x_px:.1f}, {px.y_px:.1f})")
        raw = f"truth-planner {self.episode} frame {header.seq}: " + "; ".join(said)
        return m.SelectAnswer(selections=selections, raw=raw)
