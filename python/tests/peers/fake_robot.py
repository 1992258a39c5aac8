"""A robot-like world for in-process tests of the WorldServer: a flat grey camera, a
state that follows the targets, no simulator keys."""

from __future__ import annotations

import threading

import numpy as np

from gam_peer import messages as m
from gam_peer import panda
from gam_peer.errors import ErrorCode, ProtocolError
from gam_peer.world import WorldServer

READY = list(panda.READY_Q_RAD)
INTRINSICS = m.Intrinsics(fx_px=20.0, fy_px=20.0, cx_px=7.5, cy_px=5.5, width_px=16, height_px=12)
POSE = panda.DEFAULT_T_BASE_CAMERA


class FakeRobot(WorldServer):
    """Executes every target at once; refuses a gripper width of exactly 0.05 m as
    `invalid-state` (to test errors raised by a bridge)."""

    def __init__(self) -> None:
        self.seq = 0
        self.stamp_s = 0.0
        self.q = list(READY)
        self.gripper = 0.08
        self.frame_seq = 0
        self.calls: list[str] = []
        self.active = 0
        self.max_active = 0
        self._lock = threading.Lock()

    def info(self) -> m.RobotInfo:
        return panda.robot_info("fake", intrinsics=INTRINSICS)

    def state(self) -> m.RobotState:
        return m.RobotState(seq=self.seq, stamp_s=self.stamp_s, q_rad=list(self.q), gripper_width_m=self.gripper)

    def frame(self, instance: bool = False) -> m.Frame:
        self.calls.append(f"frame instance={instance}")
        h, w = INTRINSICS.height_px, INTRINSICS.width_px
        header = m.FrameHeader(
            camera="front", seq=self.frame_seq, stamp_s=self.stamp_s, intrinsics=INTRINSICS, T_base_camera=POSE
        )
        # Always with instance ids: the server must leave them out unless asked.
        return m.Frame(
            header=header,
            rgb=np.full((h, w, 3), 128, np.uint8),
            depth=np.full((h, w), 1.5, np.float32),
            instance=np.ones((h, w), np.uint16),
        )

    def execute(self, targets: list[m.ActionTarget]) -> int:
        with self._lock:
            self.active += 1
            self.max_active = max(self.max_active, self.active)
        try:
            if any(t.gripper_width_m == 0.05 for t in targets):
                raise ProtocolError(ErrorCode.INVALID_STATE, "the gripper is busy", "targets")
            import time

            time.sleep(0.05)
            for t in targets:
                self.q = list(t.q_rad)
                self.gripper = t.gripper_width_m
                self.seq += 1
                self.stamp_s += 0.1
            self.frame_seq += 1
            return len(targets)
        finally:
            with self._lock:
                self.active -= 1
