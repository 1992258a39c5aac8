"""A pybullet robot bridge serving gam's world role (PROTOCOL.md), written from the
protocol alone: a third party's simulator behind the same keys as ``gam serve world``.

    python python/examples/pybullet_world.py --listen tcp/127.0.0.1:7447 [--namespace gam/panda] [--gui]
    gam-peer serve-world python/examples/pybullet_world.py:PybulletWorld --listen tcp/127.0.0.1:7447

What it simulates (pybullet, physics at ``1/240`` s, 24 substeps per 0.1 s control period):

- the Franka Panda of the ``pybullet_data`` wheel (``franka_panda/panda.urdf``), base fixed at
  the origin; the table a static box whose top is the base frame's z = 0 plane
  (x in [-0.25, 1.0] m, y in [-0.7, 0.7] m, 5 cm thick, as gam's embedded world); a floor at
  z = -0.75 m seen as background (instance 0, depth NaN, as gam's renderer);
- the scene's objects as pybullet bodies (``block`` a box, ``cylinder`` / ``plate`` cylinders,
  ``ball`` a sphere, ``bowl`` and ``bin`` open containers and ``cup`` an upside-down cup built
  from box segments with the protocol's wall thicknesses), each settled in list order on the
  highest support under its footprint centre and then left to the physics;
- ``robot/execute`` in lockstep: each target held for one control period of simulated time,
  the arm by position-controlled joint motors (the URDF's efforts as force limits) along the
  straight line from the previous target, the gripper by the two finger joints with a force
  limit of 20 N each, the commanded gap moving at 0.2 m/s; an object is held only because
  the fingers squeeze it and friction carries it: a grasp that misses closes on nothing, a
  slipping object falls;
- frames from pybullet's renderer (CPU "tiny" renderer, no shadows): 640x480 RGB, depth as
  camera z in metres (NaN on the floor and where nothing is hit), instance ids from the
  segmentation mask (0 nothing, 1 table, 2 robot, 10 + i the i-th object);
- ``sim/truth`` computed from pybullet state: poses and boxes from the bodies, ``held`` as
  contact with both fingers, ``resting_on`` from the contacts under an object, ``covered_by``
  and the predicates from the bodies' geometry, with PROTOCOL.md's definitions;
  ``robot_contact_periods`` counts the control periods in which any robot link touched the
  object (checked after every substep), and ``released_at_m`` is its box centre at the end
  of the period in which the fingers stopped holding it.

Kinematics. The arm joints of ``pybullet_data``'s panda.urdf have the same origins and axes as
``core/assets/panda.urdf`` (the embedded Panda the skill plans with); the hand is rotated
-45 degrees about link 8 in both, the fingers' joints sit 0.0584 m along the hand's z in
both; only the joint limits differ (pybullet's are wider) and the meshes. So the bridge
simulates pybullet's model and advertises ``core/assets/panda.urdf`` inline in
``robot/info`` (with its SHA-256), exactly as the embedded world does, and the embedded
world's joint limits: gam's clients plan with the kinematics that the simulated arm really
has and never command outside the narrower limits, and the skill does not warn about a
missing URDF. The pybullet finger meshes reach about 13 mm past the embedded TCP (0.1034 m
along ``panda_hand`` z; their bounding box, collision margin included), the embedded finger
boxes 8 mm and the protocol's fingertip point 7 mm: at the expert's lowest grasp (TCP 12 mm
above the table) the pybullet fingertips are just clear of the table top.

Appearance: the table's surface is a texture on its top (``plain``, ``checker`` and
``stripes`` as PROTOCOL.md defines them; ``noise`` as smooth value noise of the same scale
and colours, not gam's pixels); the background is one colour (a textured background's two
colours averaged); the light's direction, colour, ambient and intensity go to pybullet's
renderer, whose shading is not gam's. A scene ``camera`` is honoured (pose, intrinsics,
resolution).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.metadata
import json
import logging
import math
import random
import shutil
import signal
import struct
import sys
import tempfile
import threading
import zlib
from pathlib import Path
from typing import Any, Optional

import numpy as np
import pybullet as pb  # type: ignore[import-untyped,import-not-found,unused-ignore]
import pybullet_data  # type: ignore[import-untyped,import-not-found,unused-ignore]

from gam_peer import messages as m
from gam_peer import panda
from gam_peer.errors import ErrorCode, ProtocolError
from gam_peer.world import WorldServer, event_duration_s

log = logging.getLogger("pybullet_world")

REPO = Path(__file__).resolve().parent.parent.parent
#: The embedded Panda's URDF: advertised because its kinematics are the simulated arm's.
PANDA_URDF = REPO / "core" / "assets" / "panda.urdf"

READY_Q = list(panda.READY_Q_RAD)
#: The embedded world's joint limits (core/assets/panda.urdf): name, lower, upper, velocity.
LIMITS = panda.JOINTS
ARM_FORCES_N = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
CONTROL_PERIOD_S = panda.CONTROL_PERIOD_S
PHYSICS_DT_S = 1.0 / 240.0
SUBSTEPS = int(round(CONTROL_PERIOD_S / PHYSICS_DT_S))
GRIPPER_MAX_M = panda.GRIPPER_MAX_WIDTH_M
GRIPPER_SPEED_M_S = 0.2
FINGER_FORCE_N = 20.0
#: The embedded TCP, along panda_hand z, and the protocol's fingertip point past it.
TCP_ALONG_HAND_M = 0.1034
FINGERTIP_PAST_TCP_M = 0.007

TABLE_X_M = (-0.25, 1.0)
TABLE_Y_M = (-0.7, 0.7)
TABLE_THICKNESS_M = 0.05
FLOOR_Z_M = -0.75

INSTANCE_TABLE = 1
INSTANCE_ROBOT = 2
FIRST_OBJECT_INSTANCE = 10

WALL_M = {"bowl": 0.006, "cup": 0.004, "bin": 0.008}
ROUND = ("cylinder", "ball", "bowl", "cup", "plate")
#: Density of solid objects (wood-like) and of container walls (plastic), kg/m^3.
SOLID_DENSITY = 600.0
SHELL_DENSITY = 1000.0
OBJECT_FRICTION = 1.0
FINGER_FRICTION = 1.5
SEGMENTS = 20

#: The embedded world's default camera.
DEFAULT_INTRINSICS = panda.DEFAULT_INTRINSICS
DEFAULT_POSE = panda.DEFAULT_T_BASE_CAMERA
NEAR_M = 0.01
FAR_M = 10.0


def _quat_wxyz_to_matrix(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _xyzw_to_wxyz(q: Any) -> list[float]:
    return [float(q[3]), float(q[0]), float(q[1]), float(q[2])]


def _yaw_xyzw(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)]


def _rot_xyzw(q: Any) -> np.ndarray:
    return np.array(pb.getMatrixFromQuaternion(q), dtype=float).reshape(3, 3)


def _surface_rgb(s: m.Surface) -> list[int]:
    """A surface's one colour: its own, or the mean of its two."""
    if isinstance(s, m.PlainSurface):
        return [int(c) for c in s.rgb]
    a, b = s.rgb_a, s.rgb_b
    return [int(round(0.5 * (x + y))) for x, y in zip(a, b, strict=True)]


#: Texture resolution of the table top, metres per pixel.
TEXTURE_PX_M = 0.0025


def _surface_image(s: m.Surface, x_m: tuple[float, float], y_m: tuple[float, float]) -> np.ndarray:
    """The surface over the table top as an RGB image: column j at x = x0 + (j + 0.5) px,
    row r at y = y0 + (r + 0.5) px (base frame)."""
    w = int(math.ceil((x_m[1] - x_m[0]) / TEXTURE_PX_M))
    h = int(math.ceil((y_m[1] - y_m[0]) / TEXTURE_PX_M))
    x = x_m[0] + (np.arange(w) + 0.5) * TEXTURE_PX_M
    y = y_m[0] + (np.arange(h) + 0.5) * TEXTURE_PX_M
    xx, yy = np.meshgrid(x, y)
    if isinstance(s, m.PlainSurface):
        return np.broadcast_to(np.array(s.rgb, np.uint8), (h, w, 3)).copy()
    a = np.array(s.rgb_a, float)
    b = np.array(s.rgb_b, float)
    if isinstance(s, m.CheckerSurface):
        t = ((np.floor(xx / s.cell_m) + np.floor(yy / s.cell_m)) % 2).astype(float)
    elif isinstance(s, m.StripesSurface):
        along = xx * math.cos(s.angle_rad) + yy * math.sin(s.angle_rad)
        t = (np.floor(2.0 * along / s.period_m) % 2).astype(float)
    elif isinstance(s, m.NoiseSurface):
        # Value noise: random values on a grid of scale_m, smoothly interpolated (the
        # same kind of pattern as gam's, not the same pixels).
        gx = (xx - x_m[0]) / s.scale_m
        gy = (yy - y_m[0]) / s.scale_m
        rng = np.random.default_rng(s.seed)
        grid = rng.random((int(gy.max()) + 2, int(gx.max()) + 2))
        ix, iy = np.floor(gx).astype(int), np.floor(gy).astype(int)
        fx, fy = gx - ix, gy - iy
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        top = grid[iy, ix] * (1 - fx) + grid[iy, ix + 1] * fx
        bottom = grid[iy + 1, ix] * (1 - fx) + grid[iy + 1, ix + 1] * fx
        t = top * (1 - fy) + bottom * fy
    else:
        t = np.zeros_like(xx)
    img = a[None, None, :] * (1 - t[..., None]) + b[None, None, :] * t[..., None]
    out: np.ndarray = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return out


def _write_png(path: Path, img: np.ndarray) -> None:
    """An 8-bit RGB PNG (no imaging library needed)."""
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    )


def _rgba(rgb: list[int]) -> list[float]:
    return [rgb[0] / 255.0, rgb[1] / 255.0, rgb[2] / 255.0, 1.0]


@dataclasses.dataclass
class _Shape:
    """One primitive of a body, in the body's frame (its box centre)."""

    kind: int
    half_extents: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    radius: float = 0.0
    length: float = 0.0
    position: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    orientation: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])
    volume: float = 0.0


def _box(hx: float, hy: float, hz: float, pos: list[float], yaw: float = 0.0) -> _Shape:
    return _Shape(pb.GEOM_BOX, [hx, hy, hz], position=pos, orientation=_yaw_xyzw(yaw), volume=8 * hx * hy * hz)


def _ring(r_out: float, wall: float, z0: float, z1: float) -> list[_Shape]:
    """A cylindrical wall from z0 to z1 as SEGMENTS boxes."""
    r_mid = r_out - 0.5 * wall
    half_len = r_out * math.tan(math.pi / SEGMENTS) + 0.001
    hz = 0.5 * (z1 - z0)
    out = []
    for k in range(SEGMENTS):
        a = 2 * math.pi * k / SEGMENTS
        out.append(_box(0.5 * wall, half_len, hz, [r_mid * math.cos(a), r_mid * math.sin(a), 0.5 * (z0 + z1)], a))
    return out


def _shapes(spec: m.ObjectSpec) -> list[_Shape]:
    """The primitives of an object, in its frame (the box centre, z up)."""
    sx, sy, sz = spec.size_m
    h = 0.5 * sz
    if spec.kind == "block":
        return [_box(0.5 * sx, 0.5 * sy, h, [0.0, 0.0, 0.0])]
    if spec.kind in ("cylinder", "plate"):
        r = 0.5 * sx
        return [_Shape(pb.GEOM_CYLINDER, radius=r, length=sz, volume=math.pi * r * r * sz)]
    if spec.kind == "ball":
        r = 0.5 * sx
        return [_Shape(pb.GEOM_SPHERE, radius=r, volume=4.0 / 3.0 * math.pi * r**3)]
    r = 0.5 * sx
    wall = WALL_M[spec.kind]
    if spec.kind == "bowl":
        floor = _Shape(
            pb.GEOM_CYLINDER, radius=r, length=wall, position=[0.0, 0.0, -h + 0.5 * wall], volume=math.pi * r * r * wall
        )
        return [floor, *_ring(r, wall, -h + wall, h)]
    if spec.kind == "cup":  # upside down: the closed end on top
        top = _Shape(
            pb.GEOM_CYLINDER, radius=r, length=wall, position=[0.0, 0.0, h - 0.5 * wall], volume=math.pi * r * r * wall
        )
        return [top, *_ring(r, wall, -h, h - wall)]
    # bin: a floor and four walls
    hx, hy = 0.5 * sx, 0.5 * sy
    zc = 0.5 * wall
    return [
        _box(hx, hy, 0.5 * wall, [0.0, 0.0, -h + 0.5 * wall]),
        _box(0.5 * wall, hy, h - zc, [hx - 0.5 * wall, 0.0, zc]),
        _box(0.5 * wall, hy, h - zc, [-hx + 0.5 * wall, 0.0, zc]),
        _box(hx - wall, 0.5 * wall, h - zc, [0.0, hy - 0.5 * wall, zc]),
        _box(hx - wall, 0.5 * wall, h - zc, [0.0, -hy + 0.5 * wall, zc]),
    ]


@dataclasses.dataclass
class _Obj:
    spec: m.ObjectSpec
    instance_id: int
    body: int
    mass_kg: float
    #: Control periods since the reset in which a link or finger of the robot touched it.
    robot_contact_periods: int = 0
    #: Its box centre when the fingers last let go of it (None until then).
    released_at_m: Optional[list[float]] = None


class PybulletWorld(WorldServer):
    """gam's world role served from pybullet (see the module docstring).

    Built with no argument, with a ``gam_peer.cli.PeerEnv`` (``--set gui=true``), or
    ``PybulletWorld(gui=True)``."""

    def __init__(self, env: Optional[Any] = None, *, gui: bool = False) -> None:
        options: dict[str, str] = dict(getattr(env, "options", {}) or {})
        gui = gui or options.get("gui", "false").lower() in ("1", "true", "yes")
        self._lock = threading.RLock()
        self.client = int(pb.connect(pb.GUI if gui else pb.DIRECT))
        # A second, kinematics-only client for the safety filter's forward kinematics.
        self.kin = int(pb.connect(pb.DIRECT))
        self.engine = f"pybullet {importlib.metadata.version('pybullet')}"
        urdf_text = PANDA_URDF.read_text() if PANDA_URDF.is_file() else None
        self.urdf = (
            m.UrdfRef(sha256=hashlib.sha256(urdf_text.encode()).hexdigest(), text=urdf_text) if urdf_text else None
        )
        if urdf_text is None:
            log.warning(
                "%s is missing: robot/info carries no URDF (gam then plans with its embedded Panda)", PANDA_URDF
            )
        self.camera = m.CameraModel(name="front", intrinsics=DEFAULT_INTRINSICS, T_base_camera=DEFAULT_POSE)
        self.appearance = m.Appearance()
        self.objects: list[_Obj] = []
        self.seq = 0
        self.time_s = 0.0
        self.frame_seq = 0
        self.version = 0
        self._frame_cache: Optional[tuple[int, m.Frame]] = None
        self._tmp = Path(tempfile.mkdtemp(prefix="gam-pybullet-"))
        self._textures: dict[str, int] = {}
        self._arm_cmd = list(READY_Q)
        self._gap_cmd = GRIPPER_MAX_M
        self._gap_target = GRIPPER_MAX_M
        self._build_static()
        self._kin_robot = self._load_panda(self.kin)
        self._kin_joints = self._joint_indices(self.kin, self._kin_robot)
        self._reset_robot(READY_Q)

    # --- the static world ------------------------------------------------------------

    def _load_panda(self, client: int) -> int:
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        return int(
            pb.loadURDF(
                "franka_panda/panda.urdf",
                [0.0, 0.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                useFixedBase=True,
                flags=pb.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=client,
            )
        )

    @staticmethod
    def _joint_indices(client: int, body: int) -> dict[str, int]:
        out = {}
        for j in range(pb.getNumJoints(body, physicsClientId=client)):
            info = pb.getJointInfo(body, j, physicsClientId=client)
            out[info[1].decode()] = j
            out["link:" + info[12].decode()] = j
        return out

    def _build_static(self) -> None:
        c = self.client
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=PHYSICS_DT_S, numSolverIterations=80, numSubSteps=0, physicsClientId=c
        )
        hx, hy = 0.5 * (TABLE_X_M[1] - TABLE_X_M[0]), 0.5 * (TABLE_Y_M[1] - TABLE_Y_M[0])
        ht = 0.5 * TABLE_THICKNESS_M
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[hx, hy, ht], physicsClientId=c)
        # The box's faces are drawn 0.5 mm low, under the textured top (a quad at z = 0).
        vis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=[hx, hy, ht], visualFramePosition=[0.0, 0.0, -0.0005], physicsClientId=c
        )
        centre = [0.5 * (TABLE_X_M[0] + TABLE_X_M[1]), 0.5 * (TABLE_Y_M[0] + TABLE_Y_M[1]), -ht]
        self.table = int(pb.createMultiBody(0.0, col, vis, centre, physicsClientId=c))
        (x0, x1), (y0, y1) = TABLE_X_M, TABLE_Y_M
        top = pb.createVisualShape(
            pb.GEOM_MESH,
            vertices=[[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]],
            indices=[0, 1, 2, 0, 2, 3],
            # pybullet reads texture rows bottom-up: v = 1 at the image's first row.
            uvs=[[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]],
            normals=[[0.0, 0.0, 1.0]] * 4,
            physicsClientId=c,
        )
        self.table_top = int(pb.createMultiBody(0.0, -1, top, [0.0, 0.0, 0.0], physicsClientId=c))
        pb.changeDynamics(self.table, -1, lateralFriction=OBJECT_FRICTION, physicsClientId=c)
        fvis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[20.0, 20.0, 0.01], physicsClientId=c)
        self.floor = int(pb.createMultiBody(0.0, -1, fvis, [0.0, 0.0, FLOOR_Z_M - 0.01], physicsClientId=c))
        self.robot = self._load_panda(c)
        self.joints = self._joint_indices(c, self.robot)
        self.arm = [self.joints[f"panda_joint{k}"] for k in range(1, 8)]
        self.fingers = [self.joints["panda_finger_joint1"], self.joints["panda_finger_joint2"]]
        self.hand_link = self.joints["link:panda_hand"]
        for f in self.fingers:
            pb.changeDynamics(
                self.robot,
                f,
                lateralFriction=FINGER_FRICTION,
                spinningFriction=0.01,
                frictionAnchor=True,
                physicsClientId=c,
            )
        for link in (-1, 0):  # the base stands on the table top
            pb.setCollisionFilterPair(self.robot, self.table, link, -1, 0, physicsClientId=c)
        self._apply_appearance()

    def _apply_appearance(self) -> None:
        c = self.client
        pb.changeVisualShape(self.table, -1, rgbaColor=_rgba(_surface_rgb(self.appearance.table)), physicsClientId=c)
        key = json.dumps(self.appearance.table.to_json(), sort_keys=True)
        tex = self._textures.get(key)
        if tex is None:
            path = self._tmp / f"table-{len(self._textures)}.png"
            _write_png(path, _surface_image(self.appearance.table, TABLE_X_M, TABLE_Y_M))
            tex = int(pb.loadTexture(str(path), physicsClientId=c))
            self._textures[key] = tex
        pb.changeVisualShape(self.table_top, -1, textureUniqueId=tex, rgbaColor=[1.0, 1.0, 1.0, 1.0], physicsClientId=c)
        pb.changeVisualShape(
            self.floor, -1, rgbaColor=_rgba(_surface_rgb(self.appearance.background)), physicsClientId=c
        )

    def _reset_robot(self, q: list[float]) -> None:
        c = self.client
        for j, v in zip(self.arm, q, strict=True):
            pb.resetJointState(self.robot, j, v, 0.0, physicsClientId=c)
        for f in self.fingers:
            pb.resetJointState(self.robot, f, 0.5 * GRIPPER_MAX_M, 0.0, physicsClientId=c)
        self._arm_cmd = list(q)
        self._gap_cmd = GRIPPER_MAX_M
        self._gap_target = GRIPPER_MAX_M
        self._command(list(q), GRIPPER_MAX_M, [0.0] * 7)

    def _command(self, q: list[float], gap: float, qd: list[float]) -> None:
        c = self.client
        pb.setJointMotorControlArray(
            self.robot,
            self.arm,
            pb.POSITION_CONTROL,
            targetPositions=q,
            targetVelocities=qd,
            forces=ARM_FORCES_N,
            positionGains=[0.6] * 7,
            velocityGains=[1.0] * 7,
            physicsClientId=c,
        )
        pb.setJointMotorControlArray(
            self.robot,
            self.fingers,
            pb.POSITION_CONTROL,
            targetPositions=[0.5 * gap, 0.5 * gap],
            forces=[FINGER_FORCE_N, FINGER_FORCE_N],
            positionGains=[0.3, 0.3],
            physicsClientId=c,
        )

    # --- the role's keys --------------------------------------------------------------

    def info(self) -> m.RobotInfo:
        return m.RobotInfo(
            robot="panda",
            control_period_s=CONTROL_PERIOD_S,
            cameras=[m.CameraInfo(name="front", intrinsics=DEFAULT_INTRINSICS, T_base_camera=DEFAULT_POSE)],
            joints=[m.JointLimit(name=n, lower_rad=lo, upper_rad=hi, velocity_rad_s=v) for n, lo, hi, v in LIMITS],
            gripper_min_width_m=0.0,
            gripper_max_width_m=GRIPPER_MAX_M,
            gripper_speed_m_s=GRIPPER_SPEED_M_S,
            urdf=self.urdf,
            execute_timeout_s=30.0,
            simulated=True,
        )

    def sim_info(self) -> m.SimInfo:
        return m.SimInfo(engine=self.engine, true_cameras=[self.camera], camera_offset_m=[0.0, 0.0, 0.0])

    def state(self) -> m.RobotState:
        c = self.client
        q = [float(s[0]) for s in pb.getJointStates(self.robot, self.arm, physicsClientId=c)]
        gap = sum(float(s[0]) for s in pb.getJointStates(self.robot, self.fingers, physicsClientId=c))
        return m.RobotState(seq=self.seq, stamp_s=self.time_s, q_rad=q, gripper_width_m=min(max(gap, 0.0), 0.08))

    def frame(self, instance: bool = False) -> m.Frame:
        if self._frame_cache is not None and self._frame_cache[0] == self.version:
            return self._frame_cache[1]
        f = self._render()
        self._frame_cache = (self.version, f)
        return f

    def execute(self, targets: list[m.ActionTarget]) -> int:
        self._check_table(targets)
        c = self.client
        held = self._held_index()
        index_of = {o.body: i for i, o in enumerate(self.objects)}
        for t in targets:
            touched: set[int] = set()
            start = list(self._arm_cmd)
            goal = list(t.q_rad)
            qd = [(g - s) / CONTROL_PERIOD_S for g, s in zip(goal, start, strict=True)]
            gap_now = self.state().gripper_width_m
            if t.gripper_width_m > self._gap_cmd and t.gripper_width_m > gap_now:
                # Opening: from where the fingers really are (they stopped on an object).
                self._gap_cmd = max(self._gap_cmd, gap_now)
            for k in range(1, SUBSTEPS + 1):
                a = k / SUBSTEPS
                q = [s + a * (g - s) for s, g in zip(start, goal, strict=True)]
                step = GRIPPER_SPEED_M_S * PHYSICS_DT_S
                if t.gripper_width_m < self._gap_cmd:
                    self._gap_cmd = max(t.gripper_width_m, self._gap_cmd - step)
                else:
                    self._gap_cmd = min(t.gripper_width_m, self._gap_cmd + step)
                self._command(q, self._gap_cmd, qd)
                pb.stepSimulation(physicsClientId=c)
                touched.update(index_of[b] for b in self._bodies_robot_touches() if b in index_of)
            for i in touched:
                self.objects[i].robot_contact_periods += 1
            now = self._held_index()
            if held is not None and now != held:
                pos, _ = pb.getBasePositionAndOrientation(self.objects[held].body, physicsClientId=c)
                self.objects[held].released_at_m = [float(x) for x in pos]
            held = now
            self._arm_cmd = goal
            self.seq += 1
            self.time_s += CONTROL_PERIOD_S
        self._command(self._arm_cmd, self._gap_cmd, [0.0] * 7)
        self.version += 1
        return len(targets)

    # --- the table-top rule of the safety filter --------------------------------------

    def _fk_hand(self, q: list[float]) -> tuple[np.ndarray, np.ndarray]:
        for name, v in zip((n for n, *_ in LIMITS), q, strict=True):
            pb.resetJointState(self._kin_robot, self._kin_joints[name], v, physicsClientId=self.kin)
        s = pb.getLinkState(
            self._kin_robot,
            self._kin_joints["link:panda_hand"],
            computeForwardKinematics=True,
            physicsClientId=self.kin,
        )
        return np.array(s[4], dtype=float), _rot_xyzw(s[5])

    def _check_table(self, targets: list[m.ActionTarget]) -> None:
        """The fingertip point, and the held object's box corners carried with the hand,
        at z >= -0.002 m at every target (PROTOCOL.md "Safety filter")."""
        held = self._held_index()
        corners_hand: Optional[np.ndarray] = None
        if held is not None:
            log.debug("execute: holding `%s`", self.objects[held].spec.id)
            p, r = self._fk_hand(self.state().q_rad)
            corners_hand = (self._corners(held) - p) @ r
        for i, t in enumerate(targets):
            p, r = self._fk_hand(list(t.q_rad))
            tip = p + r @ np.array([0.0, 0.0, TCP_ALONG_HAND_M + FINGERTIP_PAST_TCP_M])
            if tip[2] < -0.002:
                raise ProtocolError(
                    ErrorCode.SAFETY_REJECTED.value,
                    f"step {i}: the fingertip would be at z = {tip[2]:.4f} m, below the table top",
                    f"targets[{i}].q_rad",
                )
            if corners_hand is not None:
                low = float((corners_hand @ r.T + p)[:, 2].min())
                if low < -0.002:
                    raise ProtocolError(
                        ErrorCode.SAFETY_REJECTED.value,
                        f"step {i}: the held object would reach z = {low:.4f} m, below the table top",
                        f"targets[{i}].q_rad",
                    )

    def _corners(self, i: int) -> np.ndarray:
        pos, orn = pb.getBasePositionAndOrientation(self.objects[i].body, physicsClientId=self.client)
        r = _rot_xyzw(orn)
        h = 0.5 * np.array(self.objects[i].spec.size_m)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        out: np.ndarray = (signs * h) @ r.T + np.array(pos)
        return out

    # --- rendering -------------------------------------------------------------------

    def _render(self) -> m.Frame:
        c = self.client
        cam = self.camera
        w, h = cam.intrinsics.width_px, cam.intrinsics.height_px
        t = np.eye(4)
        t[:3, :3] = _quat_wxyz_to_matrix(cam.T_base_camera.rotation_wxyz)
        t[:3, 3] = cam.T_base_camera.translation_m
        gl = t @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL's
        view = np.linalg.inv(gl)
        k = cam.intrinsics
        proj = np.array(
            [
                [2 * k.fx_px / w, 0.0, 1.0 - 2 * (k.cx_px + 0.5) / w, 0.0],
                [0.0, 2 * k.fy_px / h, 2 * (k.cy_px + 0.5) / h - 1.0, 0.0],
                [0.0, 0.0, -(FAR_M + NEAR_M) / (FAR_M - NEAR_M), -2 * FAR_M * NEAR_M / (FAR_M - NEAR_M)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )
        a = self.appearance
        to_light = -np.array(a.light_direction_base, dtype=float)
        to_light /= max(float(np.linalg.norm(to_light)), 1e-9)
        _, _, rgba, depth_buf, seg = pb.getCameraImage(
            w,
            h,
            viewMatrix=view.T.flatten().tolist(),
            projectionMatrix=proj.T.flatten().tolist(),
            lightDirection=(to_light * 10.0).tolist(),
            lightColor=[float(x) for x in a.light_rgb],
            lightAmbientCoeff=a.ambient,
            lightDiffuseCoeff=a.light_intensity,
            lightSpecularCoeff=0.0,
            shadow=0,
            renderer=pb.ER_TINY_RENDERER,
            physicsClientId=c,
        )
        rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3])
        d = np.asarray(depth_buf, dtype=np.float64).reshape(h, w)
        z = FAR_M * NEAR_M / (FAR_M - (FAR_M - NEAR_M) * d)
        seg_ids = np.asarray(seg, dtype=np.int64).reshape(h, w)
        inst = np.zeros((h, w), np.uint16)
        inst[(seg_ids == self.table) | (seg_ids == self.table_top)] = INSTANCE_TABLE
        inst[seg_ids == self.robot] = INSTANCE_ROBOT
        for o in self.objects:
            inst[seg_ids == o.body] = o.instance_id
        depth = z.astype(np.float32)
        depth[(seg_ids < 0) | (seg_ids == self.floor)] = np.nan
        self.frame_seq += 1
        header = m.FrameHeader(
            camera=cam.name, seq=self.frame_seq, stamp_s=self.time_s, intrinsics=k, T_base_camera=cam.T_base_camera
        )
        return m.Frame(header=header, rgb=rgb, depth=depth, instance=inst)

    # --- scenes ----------------------------------------------------------------------

    def reset(self, scene: m.SceneSpec, seed: int) -> m.WorldReply:
        self._validate(scene)
        c = self.client
        for o in self.objects:
            pb.removeBody(o.body, physicsClientId=c)
        self.objects = []
        self.appearance = scene.appearance
        self._apply_appearance()
        if scene.camera is not None:
            self.camera = scene.camera
        else:
            self.camera = m.CameraModel(name="front", intrinsics=DEFAULT_INTRINSICS, T_base_camera=DEFAULT_POSE)
        self._reset_robot(list(scene.robot_q_rad) if scene.robot_q_rad is not None else list(READY_Q))
        for i, spec in enumerate(scene.objects):
            body, mass = self._make_body(spec)
            self.objects.append(_Obj(spec=spec, instance_id=FIRST_OBJECT_INSTANCE + i, body=body, mass_kg=mass))
            self._place(i, spec.position_m, spec.yaw_rad)
            self._settle(0.15)
        self._settle(0.3)
        log.debug("reset: %s", scene.to_json())
        self.seq = 0
        self.time_s = 0.0
        self.version += 1
        return self._world_reply()

    def _validate(self, scene: m.SceneSpec) -> None:
        seen: dict[str, int] = {}
        for i, o in enumerate(scene.objects):
            f = f"scene.objects[{i}]"
            if not o.id:
                raise ProtocolError(ErrorCode.BAD_REQUEST.value, f"object {i} has an empty id", f"{f}.id")
            if o.id in seen:
                raise ProtocolError(
                    ErrorCode.BAD_REQUEST.value,
                    f"object id `{o.id}` is used by objects {seen[o.id]} and {i}",
                    f"{f}.id",
                )
            seen[o.id] = i
            for k, s in enumerate(o.size_m):
                if not (math.isfinite(s) and 0.0 < s <= 1.0):
                    raise ProtocolError(
                        ErrorCode.BAD_REQUEST.value,
                        f"object `{o.id}`: size {s} m must be in (0, 1]",
                        f"{f}.size_m[{k}]",
                    )
            x, y = o.position_m
            if not (TABLE_X_M[0] <= x <= TABLE_X_M[1] and TABLE_Y_M[0] <= y <= TABLE_Y_M[1]):
                raise ProtocolError(
                    ErrorCode.BAD_REQUEST.value,
                    f"object `{o.id}`: position ({x}, {y}) is off the table (x in {list(TABLE_X_M)}, y in "
                    f"{list(TABLE_Y_M)})",
                    f"{f}.position_m",
                )
            if o.kind in ("bowl", "cup", "bin") and min(o.size_m[0], o.size_m[1]) <= 2 * WALL_M[o.kind] + 1e-3:
                raise ProtocolError(
                    ErrorCode.BAD_REQUEST.value,
                    f"object `{o.id}`: a {o.kind} narrower than its walls",
                    f"{f}.size_m",
                )
        if scene.robot_q_rad is not None:
            for j, (q, (name, lo, hi, _)) in enumerate(zip(scene.robot_q_rad, LIMITS, strict=True)):
                if not lo <= q <= hi:
                    raise ProtocolError(
                        ErrorCode.BAD_REQUEST.value,
                        f"joint {j} (`{name}`): {q} rad is outside [{lo}, {hi}]",
                        f"scene.robot_q_rad[{j}]",
                    )

    def _make_body(self, spec: m.ObjectSpec) -> tuple[int, float]:
        c = self.client
        shapes = _shapes(spec)
        density = SOLID_DENSITY if spec.kind in ("block", "cylinder", "ball", "plate") else SHELL_DENSITY
        mass = max(0.02, density * sum(s.volume for s in shapes))
        kw: dict[str, Any] = dict(
            shapeTypes=[s.kind for s in shapes],
            radii=[s.radius for s in shapes],
            halfExtents=[s.half_extents for s in shapes],
            lengths=[s.length for s in shapes],
            physicsClientId=c,
        )
        col = pb.createCollisionShapeArray(
            collisionFramePositions=[s.position for s in shapes],
            collisionFrameOrientations=[s.orientation for s in shapes],
            **kw,
        )
        vis = pb.createVisualShapeArray(
            visualFramePositions=[s.position for s in shapes],
            visualFrameOrientations=[s.orientation for s in shapes],
            **kw,
        )
        body = int(pb.createMultiBody(mass, col, vis, [0.0, 0.0, -5.0], physicsClientId=c))
        pb.changeVisualShape(body, -1, rgbaColor=_rgba(list(spec.color_rgb)), physicsClientId=c)
        pb.changeDynamics(
            body,
            -1,
            lateralFriction=OBJECT_FRICTION,
            spinningFriction=0.002,
            rollingFriction=0.0005 if spec.kind == "ball" else 0.0,
            restitution=0.0,
            physicsClientId=c,
        )
        return body, mass

    def _settle(self, seconds: float) -> None:
        self._command(self._arm_cmd, self._gap_cmd, [0.0] * 7)
        for _ in range(int(round(seconds / PHYSICS_DT_S))):
            pb.stepSimulation(physicsClientId=self.client)

    def _pose_of(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        pos, orn = pb.getBasePositionAndOrientation(self.objects[i].body, physicsClientId=self.client)
        return np.array(pos, dtype=float), _rot_xyzw(orn)

    def _bottom_xy(self, i: int) -> tuple[np.ndarray, float]:
        """The footprint centre (x, y) and the bottom z of object i."""
        pos, r = self._pose_of(i)
        bottom = pos - r @ np.array([0.0, 0.0, 0.5 * self.objects[i].spec.size_m[2]])
        return bottom[:2], float(bottom[2])

    def _footprint_contains(self, j: int, xy: np.ndarray, margin: float, inner: bool = False) -> bool:
        o = self.objects[j]
        pos, r = self._pose_of(j)
        local = r.T @ (np.array([xy[0], xy[1], pos[2]]) - pos)
        wall = WALL_M.get(o.spec.kind, 0.0) if inner else 0.0
        if o.spec.kind in ROUND:
            return bool(math.hypot(local[0], local[1]) <= 0.5 * o.spec.size_m[0] - wall - margin)
        return bool(
            abs(local[0]) <= 0.5 * o.spec.size_m[0] - wall - margin
            and abs(local[1]) <= 0.5 * o.spec.size_m[1] - wall - margin
        )

    def _support_z(self, i: int, xy: list[float], exclude: set[int]) -> float:
        """The highest support under (x, y) for object i: the table, an object's top, a
        container's floor when inside its inner footprint (PROTOCOL.md "ResetRequest")."""
        best = 0.0
        me = self.objects[i]
        for j, o in enumerate(self.objects):
            if j == i or j in exclude or o.spec.kind == "ball":
                continue
            p = np.array(xy, dtype=float)
            if not self._footprint_contains(j, p, 0.0):
                continue
            _, bottom = self._bottom_xy(j)
            if bottom < -1.0:
                continue
            if o.spec.kind in ("bowl", "bin") and self._footprint_contains(j, p, 0.0, inner=True):
                top = bottom + WALL_M[o.spec.kind]
            elif o.spec.kind == "cup" and me.spec.kind == "cup":
                continue
            else:
                top = bottom + o.spec.size_m[2]
            if me.spec.kind == "cup" and self._fits_under_cup(j, i, p):
                continue
            best = max(best, top)
        return best

    def _fits_under_cup(self, j: int, cup: int, at_xy: np.ndarray, tol: float = 0.0) -> bool:
        o, c = self.objects[j], self.objects[cup]
        if o.spec.kind == "cup":
            return False
        inner_r = 0.5 * c.spec.size_m[0] - WALL_M["cup"]
        xy, _ = self._bottom_xy(j)
        if o.spec.kind in ROUND:
            fr = 0.5 * o.spec.size_m[0]
        else:
            fr = 0.5 * math.hypot(o.spec.size_m[0], o.spec.size_m[1])
        d = float(np.hypot(*(xy - at_xy)))
        return d + fr <= inner_r + tol and o.spec.size_m[2] <= c.spec.size_m[2] - WALL_M["cup"] + tol

    def _place(self, i: int, xy: list[float], yaw: float, exclude: Optional[set[int]] = None) -> None:
        """Puts object i upright at (x, y) on the highest support there (1 mm above it)."""
        z = self._support_z(i, xy, exclude or set())
        h = 0.5 * self.objects[i].spec.size_m[2]
        pb.resetBasePositionAndOrientation(
            self.objects[i].body, [xy[0], xy[1], z + h + 0.001], _yaw_xyzw(yaw), physicsClientId=self.client
        )
        pb.resetBaseVelocity(self.objects[i].body, [0.0] * 3, [0.0] * 3, physicsClientId=self.client)

    # --- events ----------------------------------------------------------------------

    def _index(self, oid: str, field: str) -> int:
        for i, o in enumerate(self.objects):
            if o.spec.id == oid:
                return i
        known = ", ".join(o.spec.id for o in self.objects)
        raise ProtocolError(ErrorCode.UNKNOWN_OBJECT.value, f"unknown object `{oid}` (the scene has: {known})", field)

    def event(self, event: m.SimEvent) -> m.WorldReply:
        held = self._held_index()
        if isinstance(event, m.CoverBlocks):
            pairs = []
            for k, cv in enumerate(event.covers):
                cup = self._index(cv.cup, f"event.covers[{k}].cup")
                block = self._index(cv.block, f"event.covers[{k}].block")
                if self.objects[cup].spec.kind != "cup":
                    raise ProtocolError(
                        ErrorCode.INVALID_STATE.value,
                        f"`{cv.cup}` is a {self.objects[cup].spec.kind}, not a cup",
                        f"event.covers[{k}].cup",
                    )
                for idx, name in ((cup, "cup"), (block, "block")):
                    if idx == held:
                        raise ProtocolError(
                            ErrorCode.INVALID_STATE.value,
                            f"`{self.objects[idx].spec.id}` is held by the gripper",
                            f"event.covers[{k}].{name}",
                        )
                bxy, _ = self._bottom_xy(block)
                if not self._fits_under_cup(block, cup, bxy):
                    raise ProtocolError(
                        ErrorCode.INVALID_STATE.value,
                        f"cup `{cv.cup}` is too small to cover `{cv.block}`",
                        f"event.covers[{k}]",
                    )
                pairs.append((cup, block))
            if event.shuffle_blocks:
                blocks = [b for _, b in pairs]
                places = [(list(self._bottom_xy(b)[0]), self._yaw(b)) for b in blocks]
                order = list(range(len(blocks)))
                random.Random(event.seed).shuffle(order)
                for b in blocks:
                    self._park(b)
                for k, b in enumerate(blocks):
                    xy, yaw = places[order[k]]
                    self._place(b, xy, yaw)
                self._settle(0.1)
            for cup, block in pairs:
                bxy, bz = self._bottom_xy(block)
                h = 0.5 * self.objects[cup].spec.size_m[2]
                pb.resetBasePositionAndOrientation(
                    self.objects[cup].body,
                    [float(bxy[0]), float(bxy[1]), bz + h + 0.001],
                    _yaw_xyzw(self._yaw(cup)),
                    physicsClientId=self.client,
                )
                pb.resetBaseVelocity(self.objects[cup].body, [0.0] * 3, [0.0] * 3, physicsClientId=self.client)
            self._settle(0.3)
        elif isinstance(event, m.MoveObjects):
            moved: list[int] = []
            for k, mv in enumerate(event.moves):
                i = self._index(mv.id, f"event.moves[{k}].id")
                if i == held:
                    raise ProtocolError(
                        ErrorCode.INVALID_STATE.value, f"`{mv.id}` is held by the gripper", f"event.moves[{k}].id"
                    )
                x, y = mv.position_m
                if not (TABLE_X_M[0] <= x <= TABLE_X_M[1] and TABLE_Y_M[0] <= y <= TABLE_Y_M[1]):
                    raise ProtocolError(
                        ErrorCode.BAD_REQUEST.value,
                        f"`{mv.id}`: position ({x}, {y}) is off the table",
                        f"event.moves[{k}].position_m",
                    )
                moved.append(i)
            for mv, i in zip(event.moves, moved, strict=True):
                riders = self._riders(i)
                old_xy, old_z = self._bottom_xy(i)
                old_yaw = self._yaw(i)
                self._park(i)
                for r in riders:
                    self._park(r)
                self._place(i, list(mv.position_m), mv.yaw_rad)
                new_xy, new_z = self._bottom_xy(i)
                dyaw = mv.yaw_rad - old_yaw
                rot = np.array([[math.cos(dyaw), -math.sin(dyaw)], [math.sin(dyaw), math.cos(dyaw)]])
                for r, (rxy, rz, ryaw) in riders.items():
                    nxy = new_xy + rot @ (rxy - old_xy)
                    h = 0.5 * self.objects[r].spec.size_m[2]
                    pb.resetBasePositionAndOrientation(
                        self.objects[r].body,
                        [float(nxy[0]), float(nxy[1]), rz - old_z + new_z + h + 0.001],
                        _yaw_xyzw(ryaw + dyaw),
                        physicsClientId=self.client,
                    )
                self._settle(0.2)
        else:
            raise ProtocolError(ErrorCode.BAD_REQUEST.value, f"unknown event {type(event).__name__}", "event")
        # The person doing it takes time (PROTOCOL.md, EventRequest).
        self.time_s += event_duration_s(event)
        self.version += 1
        return self._world_reply()

    def _park(self, i: int) -> None:
        pb.resetBasePositionAndOrientation(
            self.objects[i].body, [0.0, 0.0, -3.0 - i], [0.0, 0.0, 0.0, 1.0], physicsClientId=self.client
        )

    def _yaw(self, i: int) -> float:
        _, r = self._pose_of(i)
        return math.atan2(r[1, 0], r[0, 0])

    def _riders(self, i: int) -> dict[int, tuple[np.ndarray, float, float]]:
        """Objects resting (transitively) on object i: their footprint centre, bottom, yaw."""
        out: dict[int, tuple[np.ndarray, float, float]] = {}
        rest = self._resting_on()
        frontier = {i}
        while frontier:
            nxt = {j for j, s in enumerate(rest) if s in frontier and j not in out and j != i}
            for j in nxt:
                xy, z = self._bottom_xy(j)
                out[j] = (xy, z, self._yaw(j))
            frontier = nxt
        return out

    # --- truth -----------------------------------------------------------------------

    def _finger_contacts(self, body: int) -> tuple[float, float]:
        c = self.client
        forces = []
        for f in self.fingers:
            pts = pb.getContactPoints(self.robot, body, f, -1, physicsClientId=c)
            forces.append(sum(float(p[9]) for p in pts))
        return forces[0], forces[1]

    def _bodies_robot_touches(self) -> set[int]:
        """The bodies any link or finger of the robot is in contact with now (one query)."""
        return {int(p[2]) for p in pb.getContactPoints(bodyA=self.robot, physicsClientId=self.client)}

    def _held_index(self) -> Optional[int]:
        """The object both fingers press on (the harder pressed one when several)."""
        best: Optional[tuple[float, int]] = None
        for i, o in enumerate(self.objects):
            a, b = self._finger_contacts(o.body)
            if a > 0.5 and b > 0.5:
                f = min(a, b)
                if best is None or f > best[0]:
                    best = (f, i)
        return None if best is None else best[1]

    def _resting_on(self) -> list[Optional[int]]:
        """Per object, the object under it it touches (None: the table, or nothing)."""
        c = self.client
        held = self._held_index()
        out: list[Optional[int]] = []
        for i, o in enumerate(self.objects):
            if i == held:
                out.append(None)
                continue
            _, bottom = self._bottom_xy(i)
            best: Optional[tuple[float, int]] = None
            for j, other in enumerate(self.objects):
                if j == i:
                    continue
                pts = pb.getContactPoints(o.body, other.body, physicsClientId=c)
                # Contacts on i's lower part, pushing i up.
                below = [p for p in pts if float(p[5][2]) < bottom + 0.3 * o.spec.size_m[2] and float(p[7][2]) > 0.5]
                if below:
                    _, ob = self._bottom_xy(j)
                    top = ob + other.spec.size_m[2]
                    if best is None or top > best[0]:
                        best = (top, j)
            out.append(None if best is None else best[1])
        return out

    def _covered_by(self, held: Optional[int]) -> list[Optional[int]]:
        out: list[Optional[int]] = [None] * len(self.objects)
        for c, cup in enumerate(self.objects):
            if cup.spec.kind != "cup" or c == held:
                continue
            pos, r = self._pose_of(c)
            if r[2, 2] < 0.9:  # fallen over: covers nothing
                continue
            cxy, cbottom = self._bottom_xy(c)
            for j, o in enumerate(self.objects):
                if j == c or j == held:
                    continue
                _, ob = self._bottom_xy(j)
                under = ob >= cbottom - 0.005 and ob + o.spec.size_m[2] <= cbottom + cup.spec.size_m[2] + 0.002
                if under and self._fits_under_cup(j, c, cxy, tol=0.003):
                    out[j] = c
        return out

    def _inside(self, i: int, c: int, held: Optional[int]) -> bool:
        if i == c or held in (i, c) or self.objects[c].spec.kind not in ("bowl", "bin"):
            return False
        xy, bottom = self._bottom_xy(i)
        _, cb = self._bottom_xy(c)
        return (
            self._footprint_contains(c, xy, 0.0, inner=True)
            and cb - 0.002 <= bottom < cb + self.objects[c].spec.size_m[2]
        )

    def _truths(self) -> tuple[list[m.ObjectTruth], Optional[int]]:
        held = self._held_index()
        rest = self._resting_on()
        cover = self._covered_by(held)
        out = []
        for i, o in enumerate(self.objects):
            below, cup = rest[i], cover[i]
            pos, orn = pb.getBasePositionAndOrientation(o.body, physicsClientId=self.client)
            r = _rot_xyzw(orn)
            bottom = np.array(pos) - r @ np.array([0.0, 0.0, 0.5 * o.spec.size_m[2]])
            wxyz = _xyzw_to_wxyz(orn)
            out.append(
                m.ObjectTruth(
                    id=o.spec.id,
                    kind=o.spec.kind,
                    instance_id=o.instance_id,
                    color_rgb=list(o.spec.color_rgb),
                    size_m=list(o.spec.size_m),
                    pose=m.Pose(translation_m=[float(x) for x in bottom], rotation_wxyz=wxyz),
                    box_base=m.OrientedBox3(
                        center_m=[float(x) for x in pos], extents_m=list(o.spec.size_m), rotation_wxyz=wxyz
                    ),
                    resting_on=None if below is None else self.objects[below].spec.id,
                    held=i == held,
                    covered_by=None if cup is None else self.objects[cup].spec.id,
                    robot_contact_periods=o.robot_contact_periods,
                    released_at_m=o.released_at_m,
                )
            )
        return out, held

    def _world_reply(self) -> m.WorldReply:
        objects, _ = self._truths()
        return m.WorldReply(state=self.state(), objects=objects, camera=self.camera, control_period_s=CONTROL_PERIOD_S)

    def truth(self, predicates: list[m.Predicate]) -> m.TruthReply:
        objects, held = self._truths()
        values = []
        for k, p in enumerate(predicates):
            f = f"predicates[{k}]"
            if isinstance(p, m.Inside):
                i = self._index(p.object, f"{f}.object")
                c = self._index(p.container, f"{f}.container")
                values.append(self._inside(i, c, held))
            elif isinstance(p, m.Near):
                i = self._index(p.object, f"{f}.object")
                if not (math.isfinite(p.tolerance_m) and p.tolerance_m >= 0):
                    raise ProtocolError(ErrorCode.BAD_REQUEST.value, "tolerance must be >= 0", f"{f}.tolerance_m")
                xy, _ = self._bottom_xy(i)
                d = math.hypot(float(xy[0]) - p.position_m[0], float(xy[1]) - p.position_m[1])
                values.append(i != held and d <= p.tolerance_m)
            elif isinstance(p, m.Covered):
                i = self._index(p.block, f"{f}.block")
                values.append(objects[i].covered_by is not None)
            elif isinstance(p, m.Held):
                i = self._index(p.object, f"{f}.object")
                values.append(i == held)
            else:
                raise ProtocolError(ErrorCode.BAD_REQUEST.value, f"unknown predicate {type(p).__name__}", f)
        return m.TruthReply(
            sim_time_s=self.time_s,
            state=self.state(),
            objects=objects,
            held=None if held is None else self.objects[held].spec.id,
            values=values,
        )

    def close(self) -> None:
        for c in (self.client, self.kin):
            try:
                pb.disconnect(physicsClientId=c)
            except pb.error:
                pass
        shutil.rmtree(self._tmp, ignore_errors=True)


def main(argv: Optional[list[str]] = None) -> int:
    from gam_peer.keys import KeySpace
    from gam_peer.session import open_session

    p = argparse.ArgumentParser(description="Serve gam's world role from pybullet (a Franka Panda at a table).")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="default tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--namespace", default="gam/panda")
    p.add_argument("--gui", action="store_true", help="open pybullet's window")
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    session = open_session(listen=args.listen or ["tcp/127.0.0.1:7447"], connect=args.connect)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    world = PybulletWorld(gui=args.gui)
    try:
        world.start(session, KeySpace(args.namespace))
        log.info("%s serving `%s` on %s", world.engine, args.namespace, args.listen or ["tcp/127.0.0.1:7447"])
        while not stop.wait(0.5):
            pass
    finally:
        world.stop()
        world.close()
        session.close()  # type: ignore[no-untyped-call]
    return 0


if __name__ == "__main__":
    sys.exit(main())
