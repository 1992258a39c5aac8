"""What tests/test_serve_commands.py serves with `python -m gam_peer serve-*`:

- :class:`ScriptedSkill` (``serve-skill peers.served:ScriptedSkill``): up to ``chunks``
  chunks (``--set chunks=N``, at most the goal's ``max_chunks``) of ``period_s`` each
  (``--set period_s=S``), a feedback after each, stopping at a cancel; its result's message names the served skill
  (``PeerEnv.name``) and the goal's operation;
- :func:`truth_grounder` (``serve-grounder peers.served:truth_grounder``): the truth
  grounder of tests/peers/truth_grounder.py, which takes a world client, over the world
  on the served session.
"""

from __future__ import annotations

import time

from gam_peer.cli import PeerEnv
from gam_peer.messages import RobotState
from gam_peer.skill import GoalContext, SkillFeedback, SkillGoal, SkillResult

from peers.truth_grounder import TruthGrounder


class ScriptedSkill:
    def __init__(self, env: PeerEnv) -> None:
        self.served = env.name or ""
        self.chunks = int(env.options.get("chunks", "3"))
        self.period_s = float(env.options.get("period_s", "0.02"))

    def run(self, goal: SkillGoal, ctx: GoalContext) -> SkillResult:
        t0 = time.monotonic()
        chunks = min(self.chunks, goal.limits.max_chunks)
        for i in range(chunks):
            if ctx.wait_cancelled(self.period_s):
                return SkillResult.failed(goal.goal_id, "cancelled", "cancelled", i, time.monotonic() - t0)
            state = RobotState(seq=i + 1, stamp_s=0.1 * (i + 1), q_rad=[0.0] * 7, gripper_width_m=0.08)
            ctx.feedback(SkillFeedback(goal_id=goal.goal_id, chunk_index=i, phase="approach", frame_seq=i, state=state))
        result = SkillResult.succeeded(goal.goal_id, chunks, time.monotonic() - t0)
        result.message = f"{self.served}: {goal.operation}"
        return result


def truth_grounder(env: PeerEnv) -> TruthGrounder:
    return TruthGrounder(env.world())
