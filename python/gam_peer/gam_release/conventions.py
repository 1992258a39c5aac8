"""What both adapters share: how gam's messages become what upstream's runner reads
(``rgb``, ``depth``, ``K``, ``E``, ``state``), how upstream's actions become gam's
``ActionTarget`` s, and the lazy import of upstream (see the package's docstring)."""

from __future__ import annotations

import importlib
import logging
from collections.abc import Sequence
from types import ModuleType
from typing import Any

import numpy as np

from ..errors import GamPeerError
from ..messages import ActionTarget, Frame, Intrinsics, Pose, RobotInfo, RobotState

log = logging.getLogger(__name__)

#: The finger position (m) a state's and an action's gripper value 1.0 stands for.
FINGER_SCALE_M = 0.04
#: The arm joints upstream's Franka checkpoints drive.
ARM_JOINTS = 7
#: 7 arm joints + the gripper.
STATE_DIM = ARM_JOINTS + 1
ACTION_DIM = ARM_JOINTS + 1
#: How the released GAM is installed (it is not on PyPI).
UPSTREAM_INSTALL = 'pip install "git+https://github.com/CloudEngineHub/Grounded-Action-Model"'
#: What each step's joint change is held under, as a share of the velocity limit x the
#: control period (the safety filter passes the limit itself, and rounding must not push
#: a clamped step over it).
VELOCITY_MARGIN = 1.0 - 1e-3


class UpstreamMissingError(ImportError):
    """The released GAM (or a package it needs to be driven here) is not importable."""


class UpstreamMismatchError(GamPeerError):
    """The installed GAM does not have the interface this package was written for."""


def import_upstream(module: str) -> ModuleType:
    """``importlib.import_module(module)``, or :class:`UpstreamMissingError` saying how
    to install the released GAM."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise UpstreamMissingError(
            f"the released GAM is needed (`import {module}` failed: {e}); install it with {UPSTREAM_INSTALL} "
            "and its requirements (PyTorch with CUDA)"
        ) from e


def intrinsics_matrix(intrinsics: Intrinsics) -> np.ndarray:
    """K (3, 3) float32."""
    i = intrinsics
    return np.array([[i.fx_px, 0.0, i.cx_px], [0.0, i.fy_px, i.cy_px], [0.0, 0.0, 1.0]], dtype=np.float32)


def extrinsics_matrix(T_base_camera: Pose) -> np.ndarray:
    """E (3, 4) float32 = [R | t] mapping base to camera (OpenCV axes): the inverse of
    ``T_base_camera``, ``[R_bc^T | -R_bc^T t_bc]``."""
    m = T_base_camera.matrix()
    r, t = m[:3, :3], m[:3, 3]
    e = np.empty((3, 4))
    e[:, :3] = r.T
    e[:, 3] = -r.T @ t
    return e.astype(np.float32)


def upstream_depth(depth: np.ndarray) -> np.ndarray:
    """Metres, float32, unknown (NaN, infinite, not positive) as 0."""
    d = np.asarray(depth, dtype=np.float32)
    return np.ascontiguousarray(np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0)), dtype=np.float32)


def upstream_state(state: RobotState) -> np.ndarray:
    """(8,) float32: the 7 joints, then the finger position (half the gap) over 0.04 m."""
    if len(state.q_rad) != ARM_JOINTS:
        raise ValueError(f"state.q_rad: {len(state.q_rad)} joints; the released GAM's state has {ARM_JOINTS}")
    return np.array([*state.q_rad, 0.5 * state.gripper_width_m / FINGER_SCALE_M], dtype=np.float32)


def observation(frame: Frame, state: RobotState) -> dict[str, np.ndarray]:
    """Upstream's observation dict from a gam frame and the state it shows."""
    h = frame.header
    return {
        "rgb": np.ascontiguousarray(frame.rgb, dtype=np.uint8),
        "depth": upstream_depth(frame.depth),
        "K": intrinsics_matrix(h.intrinsics),
        "E": extrinsics_matrix(h.T_base_camera),
        "state": upstream_state(state),
    }


def action_array(action: Any, where: str) -> np.ndarray:
    """``action`` as a finite (8,) float64 array; ``ValueError`` naming ``where`` else."""
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: the action is not numeric: {e}") from None
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"{where}: an action must have shape ({ACTION_DIM},) (7 joints + gripper), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: the action has non-finite values: {a.tolist()}")
    return a


class ActionMapper:
    """Upstream actions -> gam ``ActionTarget`` s within a robot's limits: the gripper
    value (finger / 0.04 m) back to a width, and with ``clamp`` the joints into their
    position limits and each step's change under the velocity limit."""

    def __init__(self, info: RobotInfo, clamp: bool = True) -> None:
        if len(info.joints) != ARM_JOINTS:
            raise ValueError(f"robot/info: `joints` lists {len(info.joints)} joints; the released GAM drives 7")
        self.lower = np.array([j.lower_rad for j in info.joints])
        self.upper = np.array([j.upper_rad for j in info.joints])
        self.max_step = np.array([j.velocity_rad_s for j in info.joints]) * info.control_period_s * VELOCITY_MARGIN
        self.min_width = info.gripper_min_width_m
        self.max_width = info.gripper_max_width_m
        self.clamp = clamp

    def width(self, gripper: float) -> float:
        """The opening for a gripper value: ``clip(g, 0, 1) x 2 x 0.04`` m, within the
        robot's opening range."""
        w = max(0.0, min(1.0, gripper)) * 2.0 * FINGER_SCALE_M
        return float(min(self.max_width, max(self.min_width, w)))

    def target(self, action: np.ndarray, previous_q: Sequence[float]) -> tuple[ActionTarget, bool]:
        """The target for ``action`` after ``previous_q``; whether it was clamped."""
        q = np.asarray(action[:ARM_JOINTS], dtype=np.float64)
        clamped = False
        if self.clamp:
            prev = np.asarray(previous_q, dtype=np.float64)
            c = np.clip(q, prev - self.max_step, prev + self.max_step)
            c = np.clip(c, self.lower, self.upper)
            clamped = bool(np.any(np.abs(c - q) > 1e-12))
            q = c
        width = self.width(float(action[ARM_JOINTS]))
        return ActionTarget(q_rad=[float(x) for x in q], gripper_width_m=width), clamped

    def chunk(self, actions: Sequence[np.ndarray], start_q: Sequence[float]) -> tuple[list[ActionTarget], int]:
        """Targets for ``actions`` from ``start_q``; how many were clamped."""
        out: list[ActionTarget] = []
        prev: Sequence[float] = start_q
        n = 0
        for a in actions:
            t, c = self.target(a, prev)
            out.append(t)
            prev = t.q_rad
            n += int(c)
        return out, n
