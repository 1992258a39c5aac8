"""Not a module of the released GAM: the stand-in's own helpers (the scripted policy
behind the stand-in ``GAMRunner`` and the stand-in detector behind the stand-in
``PatchTokenExtractor``), kept apart so that the stand-in modules carry only upstream's
names.

- :func:`check_array`: the argument checks every stand-in entry makes (type, dtype,
  shape), raising ``TypeError`` / ``ValueError`` naming the argument.
- A Panda model (the published kinematic parameters: joint origins and axes, the hand
  rotated -45 degrees, the TCP 0.1034 m along the hand's z), its forward kinematics and
  a damped-least-squares IK.
- :func:`ground_click`: a tiny detector: the back-projected depth pixels around a click
  that stand above the table, their top and centre (what WildDet3D would box).
- :func:`pick_and_place_plan`: joint targets (7 joints + gripper command on the
  finger/0.04 scale) that take the TCP over the picked object, down, close, up, over the
  place, down, open and up, within the joints' velocity limits.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from typing import Any, Optional

import numpy as np

#: Every stand-in call is appended here (JSON lines) when the variable names a file.
LOG_ENV = "GAM_STANDIN_LOG"


def record(entry: dict[str, Any]) -> None:
    path = os.environ.get(LOG_ENV)
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(entry) + "\n")


def check_array(
    where: str,
    name: str,
    value: Any,
    dtype: Any,
    shape: Sequence[Optional[int]],
    *,
    finite: bool = False,
) -> np.ndarray:
    """``value`` must be a numpy array of ``dtype`` and ``shape`` (None: any size)."""
    if not isinstance(value, np.ndarray):
        raise TypeError(f"{where}: `{name}` must be a numpy array, got {type(value).__name__}")
    if value.dtype != np.dtype(dtype):
        raise TypeError(f"{where}: `{name}` must be {np.dtype(dtype)}, got {value.dtype}")
    if value.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, value.shape, strict=True)):
        want = str(tuple("N" if s is None else s for s in shape)).replace("'", "")
        raise ValueError(f"{where}: `{name}` must have shape {want}, got {value.shape}")
    if finite and not np.all(np.isfinite(value)):
        raise ValueError(f"{where}: `{name}` has non-finite values")
    return value


# ---------------------------------------------------------------------------------------
# The Panda

_HALF_PI = math.pi / 2
#: (xyz, rpy) of panda_joint1..7 (each turns about its own z).
_JOINTS = [
    ((0.0, 0.0, 0.333), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-_HALF_PI, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (_HALF_PI, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (_HALF_PI, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (-_HALF_PI, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (_HALF_PI, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (_HALF_PI, 0.0, 0.0)),
]
LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
VELOCITY = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
READY = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _tf(xyz: Sequence[float], rot: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = xyz
    return m


_FIXED = [_tf(xyz, _rpy(*rpy)) for xyz, rpy in _JOINTS]
#: panda_link7 -> panda_hand_tcp: the flange (0.107 m), the hand turned -45 degrees, the TCP.
_TCP = _tf((0.0, 0.0, 0.107), _rpy(0.0, 0.0, -math.pi / 4)) @ _tf((0.0, 0.0, 0.1034), np.eye(3))


def fk(q: Sequence[float]) -> np.ndarray:
    """T_base_tcp (4x4) at joint values ``q``."""
    m = np.eye(4)
    for fixed, angle in zip(_FIXED, q, strict=True):
        m = m @ fixed @ _tf((0.0, 0.0, 0.0), _rpy(0.0, 0.0, float(angle)))
    return m @ _TCP


def _rot_error(r_goal: np.ndarray, r: np.ndarray) -> np.ndarray:
    e = r_goal @ r.T
    angle = math.acos(max(-1.0, min(1.0, (np.trace(e) - 1.0) / 2.0)))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]]) / (2.0 * math.sin(angle))
    return axis * angle


def ik(p_goal: np.ndarray, r_goal: np.ndarray, seed: np.ndarray, iterations: int = 200) -> np.ndarray:
    """Damped least squares on position and orientation, from ``seed``; raises when it
    does not converge to 1 mm."""
    q = seed.astype(float).copy()
    for _ in range(iterations):
        m = fk(q)
        err = np.concatenate([p_goal - m[:3, 3], 0.5 * _rot_error(r_goal, m[:3, :3])])
        if np.linalg.norm(err[:3]) < 2e-4 and np.linalg.norm(err[3:]) < 1e-3:
            return q
        jac = np.zeros((6, 7))
        for j in range(7):
            dq = q.copy()
            dq[j] += 1e-6
            mj = fk(dq)
            jac[:3, j] = (mj[:3, 3] - m[:3, 3]) / 1e-6
            jac[3:, j] = 0.5 * _rot_error(mj[:3, :3], m[:3, :3]) / 1e-6
        lam = 0.02
        step = jac.T @ np.linalg.solve(jac @ jac.T + lam * lam * np.eye(6), err)
        q = np.clip(q + step, LOWER + 1e-3, UPPER - 1e-3)
    if np.linalg.norm(fk(q)[:3, 3] - p_goal) > 1e-3:
        raise ValueError(f"no IK solution for the TCP at {np.round(p_goal, 3).tolist()}")
    return q


# ---------------------------------------------------------------------------------------
# The stand-in detector


def back_project(depth: np.ndarray, K: np.ndarray, E: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """Base-frame points (N, 3) of the pixels in ``box`` (x0, y0, x1, y1) with depth > 0;
    ``E`` = [R|t] maps base to camera (OpenCV)."""
    x0, y0, x1, y1 = box
    d = depth[y0:y1, x0:x1].astype(float)
    vs, us = np.nonzero(d > 0)
    z = d[vs, us]
    u, v = us + x0, vs + y0
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    r, t = E[:, :3].astype(float), E[:, 3].astype(float)
    return (cam - t) @ r  # R^T (p - t), row-wise


def ground_click(
    click: Sequence[float], depth: np.ndarray, K: np.ndarray, E: np.ndarray, radius_m: float
) -> Optional[dict[str, Any]]:
    """The object under a click: the points above the table within ``radius_m`` (x, y)
    of the clicked point, re-centred twice; its top and centre. None when the click has
    no depth or lands on the bare table."""
    h, w = depth.shape
    u, v = int(round(click[0])), int(round(click[1]))
    if not (0 <= u < w and 0 <= v < h):
        return None
    half = 90
    box = (max(0, u - half), max(0, v - half), min(w, u + half + 1), min(h, v + half + 1))
    pts = back_project(depth, K, E, box)
    pts = pts[pts[:, 2] > 0.004]
    near = back_project(depth, K, E, (u, v, u + 1, v + 1))
    if near.shape[0] == 0 or pts.shape[0] == 0:
        return None
    centre = near[0, :2]
    sel = pts
    for _ in range(3):
        sel = pts[np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1]) < radius_m]
        if sel.shape[0] < 5:
            return None
        top = float(np.percentile(sel[:, 2], 98))
        upper = sel[sel[:, 2] > top - 0.006]
        centre = upper[:, :2].mean(axis=0) if radius_m < 0.05 else sel[:, :2].mean(axis=0)
    lo, hi = np.percentile(sel[:, :2], 2, axis=0), np.percentile(sel[:, :2], 98, axis=0)
    return {
        "p": [float(centre[0]), float(centre[1]), 0.5 * top],
        "extents": [float(hi[0] - lo[0]), float(hi[1] - lo[1]), top],
        "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
    }


# ---------------------------------------------------------------------------------------
# The scripted pick and place

_CART_STEP_M = 0.025
_VEL_SHARE = 0.8
CONTROL_PERIOD_S = 0.1


def _segment(q_from: np.ndarray, p_from: np.ndarray, p_to: np.ndarray, r: np.ndarray) -> list[np.ndarray]:
    """Joint targets moving the TCP on a straight line (IK every few centimetres), each
    step within the velocity limits."""
    out: list[np.ndarray] = []
    pieces = max(1, math.ceil(float(np.linalg.norm(p_to - p_from)) / _CART_STEP_M))
    q = q_from
    for k in range(1, pieces + 1):
        q_next = ik(p_from + (p_to - p_from) * k / pieces, r, q)
        steps = max(1, math.ceil(float(np.max(np.abs(q_next - q) / (VELOCITY * CONTROL_PERIOD_S * _VEL_SHARE)))))
        for s in range(1, steps + 1):
            out.append(q + (q_next - q) * s / steps)
        q = q_next
    return out


def pick_and_place_plan(q0: np.ndarray, pick: dict[str, Any], place: dict[str, Any]) -> np.ndarray:
    """Rows [q (7), gripper (finger/0.04: 1 open, 0 closed)], the first being ``q0``
    open. The hand keeps its orientation at ``q0``."""
    start = fk(q0)
    r = start[:3, :3]
    top = pick["extents"][2]
    grasp = np.array([pick["p"][0], pick["p"][1], max(top - 0.02, 0.012)])
    above_pick = grasp + [0.0, 0.0, 0.12]
    lift = np.array([grasp[0], grasp[1], 0.22])
    over = np.array([place["p"][0], place["p"][1], 0.22])
    release = np.array([place["p"][0], place["p"][1], place["extents"][2] + 0.045])
    rows: list[tuple[np.ndarray, float]] = [(q0, 1.0)]

    def go(p_from: np.ndarray, p_to: np.ndarray, grip: float) -> np.ndarray:
        for q in _segment(rows[-1][0], p_from, p_to, r):
            rows.append((q, grip))
        return p_to

    p = go(start[:3, 3], above_pick, 1.0)
    p = go(p, grasp, 1.0)
    p = go(p, grasp + [0.0, 0.0, 0.001], 0.0)  # close: rising a millimetre per step
    for k in range(2, 6):
        p = go(p, grasp + [0.0, 0.0, 0.001 * k], 0.0)
    p = go(p, lift, 0.0)
    p = go(p, over, 0.0)
    p = go(p, release, 0.0)
    for k in range(1, 6):  # open: rising a millimetre per step
        p = go(p, release + [0.0, 0.0, 0.001 * k], 1.0)
    go(p, p + [0.0, 0.0, 0.1], 1.0)
    return np.array([np.append(q, g) for q, g in rows], dtype=np.float32)
