"""The Franka Panda as gam's embedded world describes it in ``robot/info``: the ready
pose, the seven joints with the limits ``robot/execute`` enforces, the gripper, and the
default camera (640x480, 60 degrees across, in front of the robot looking back at the
table). A bridge or a test peer of a Panda starts from these numbers so that gam's skill,
which plans for the embedded Panda, agrees with it."""

from __future__ import annotations

from typing import Optional

from . import messages as m

__all__ = [
    "READY_Q_RAD",
    "JOINTS",
    "GRIPPER_MAX_WIDTH_M",
    "CONTROL_PERIOD_S",
    "DEFAULT_INTRINSICS",
    "DEFAULT_T_BASE_CAMERA",
    "joint_limits",
    "robot_info",
]

#: The ready pose, radians, joints 1-7.
READY_Q_RAD: tuple[float, ...] = (
    0.0,
    -0.7853981633974483,
    0.0,
    -2.356194490192345,
    0.0,
    1.5707963267948966,
    0.7853981633974483,
)

#: (name, lower_rad, upper_rad, velocity_rad_s) per joint, as the Panda's URDF gives them.
JOINTS: tuple[tuple[str, float, float, float], ...] = (
    ("panda_joint1", -2.8973, 2.8973, 2.175),
    ("panda_joint2", -1.7628, 1.7628, 2.175),
    ("panda_joint3", -2.8973, 2.8973, 2.175),
    ("panda_joint4", -3.0718, -0.0698, 2.175),
    ("panda_joint5", -2.8973, 2.8973, 2.61),
    ("panda_joint6", -0.0175, 3.7525, 2.61),
    ("panda_joint7", -2.8973, 2.8973, 2.61),
)

GRIPPER_MAX_WIDTH_M = 0.08
CONTROL_PERIOD_S = 0.1

#: 640x480, 60 degrees horizontal field of view, principal point at the centre.
DEFAULT_INTRINSICS = m.Intrinsics(
    fx_px=554.2562584220408, fy_px=554.2562584220408, cx_px=319.5, cy_px=239.5, width_px=640, height_px=480
)

#: At (1.35, 0, 0.75) m looking at (0.45, 0, 0) on the table, base +z up in the image.
DEFAULT_T_BASE_CAMERA = m.Pose(
    translation_m=[1.35, 0.0, 0.75],
    rotation_wxyz=[-0.29992315696504673, 0.640348420718065, 0.640348420718065, -0.29992315696504673],
)


def joint_limits() -> list[m.JointLimit]:
    """:data:`JOINTS` as ``robot/info`` joints."""
    return [m.JointLimit(name=n, lower_rad=lo, upper_rad=hi, velocity_rad_s=v) for n, lo, hi, v in JOINTS]


def robot_info(
    robot: str,
    *,
    intrinsics: Optional[m.Intrinsics] = None,
    T_base_camera: Optional[m.Pose] = None,
    camera: str = "front",
    simulated: bool = False,
) -> m.RobotInfo:
    """A ``robot/info`` for a Panda named ``robot`` with one camera (the default one unless
    given); optional fields left to their defaults."""
    return m.RobotInfo(
        robot=robot,
        control_period_s=CONTROL_PERIOD_S,
        cameras=[
            m.CameraInfo(
                name=camera,
                intrinsics=intrinsics or DEFAULT_INTRINSICS,
                T_base_camera=T_base_camera or DEFAULT_T_BASE_CAMERA,
            )
        ],
        joints=joint_limits(),
        gripper_max_width_m=GRIPPER_MAX_WIDTH_M,
        simulated=simulated,
    )
