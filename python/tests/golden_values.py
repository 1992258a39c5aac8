"""The values of the golden files (golden/README.md), built exactly as
core/tests/golden_codec.rs builds them."""

from __future__ import annotations

from typing import Optional

import numpy as np

from gam_peer import messages as m

FRONT_POSE = m.Pose(
    translation_m=[1.35, 0.0, 0.75],
    rotation_wxyz=[-0.29992315696504673, 0.640348420718065, 0.640348420718065, -0.29992315696504673],
)
POSE_B = m.Pose(translation_m=[0.1, -0.2, 1.5], rotation_wxyz=[1.0, 0.0, 0.0, 0.0])
INTRINSICS_4X3 = m.Intrinsics(
    fx_px=3.4641016151377544, fy_px=3.4641016151377544, cx_px=1.5, cy_px=1.0, width_px=4, height_px=3
)
INTRINSICS_5X2 = m.Intrinsics(
    fx_px=4.330127018922194, fy_px=4.330127018922194, cx_px=2.0, cy_px=0.5, width_px=5, height_px=2
)


def header(seq: int, stamp_s: float, intrinsics: m.Intrinsics, pose: m.Pose) -> m.FrameHeader:
    return m.FrameHeader(camera="front", seq=seq, stamp_s=stamp_s, intrinsics=intrinsics, T_base_camera=pose)


def pattern_frame(
    h: m.FrameHeader,
    rgb: tuple[int, int],
    depth: tuple[float, float],
    depth_nan: Optional[int],
    instance: Optional[tuple[int, int]],
) -> m.Frame:
    """rgb[i] = (i * a + b) % 256 over the flat [h, w, 3] array; depth[i] = i * s + o in
    f32 (NaN at one index); instance[i] = (i * a + b) % 65536."""
    w, hh = h.intrinsics.width_px, h.intrinsics.height_px
    n = w * hh
    i3 = np.arange(n * 3, dtype=np.int64)
    rgb_arr = ((i3 * rgb[0] + rgb[1]) % 256).astype(np.uint8).reshape(hh, w, 3)
    d = np.arange(n, dtype=np.float32) * np.float32(depth[0]) + np.float32(depth[1])
    if depth_nan is not None:
        d[depth_nan] = np.float32("nan")
    inst = None
    if instance is not None:
        i1 = np.arange(n, dtype=np.int64)
        inst = ((i1 * instance[0] + instance[1]) % 65536).astype(np.uint16).reshape(hh, w)
    return m.Frame(header=h, rgb=rgb_arr, depth=d.reshape(hh, w), instance=inst)


def frame_a() -> m.Frame:
    return pattern_frame(header(3, 1.6, INTRINSICS_4X3, FRONT_POSE), (37, 11), (0.125, 0.5), 5, (5000, 7))


def frame_c() -> m.Frame:
    return pattern_frame(header(1, 0.0, INTRINSICS_4X3, FRONT_POSE), (29, 3), (0.25, 1.0), 0, None)


def frame_b() -> m.Frame:
    return pattern_frame(header(9, 0.9, INTRINSICS_5X2, POSE_B), (53, 7), (0.5, -1.0), 3, (6553, 1))


def frame_d() -> m.Frame:
    return pattern_frame(header(1, 0.0, INTRINSICS_5X2, POSE_B), (17, 200), (0.25, 0.25), 9, None)


def frame_e() -> m.Frame:
    return pattern_frame(header(5, 7.2, INTRINSICS_5X2, POSE_B), (101, 0), (0.0625, 2.0), None, (13, 10))


def rust_execute_request() -> m.ExecuteRequest:
    return m.ExecuteRequest(
        targets=[
            m.ActionTarget(
                q_rad=[0.0, -0.7853981633974483, 1e-7, -2.356194490192345, 123456.789, 1.5707963267948966, 0.00001],
                gripper_width_m=0.08,
            ),
            m.ActionTarget(
                q_rad=[-0.0, 1e16, 1.2345678901234567e21, 5e-324, 1.7976931348623157e308, 1e15, 100.0],
                gripper_width_m=0.0,
            ),
        ]
    )


def python_execute_request() -> m.ExecuteRequest:
    return m.ExecuteRequest(
        targets=[
            m.ActionTarget(q_rad=[(k * 7 + j) * 0.0625 - 1.0 for j in range(7)], gripper_width_m=0.04 * k)
            for k in range(3)
        ]
    )


def rust_reset_request() -> m.ResetRequest:
    return m.ResetRequest(
        seed=2**64 - 1,
        scene=m.SceneSpec(
            objects=[
                m.ObjectSpec(
                    id="red_block",
                    kind="block",
                    color_rgb=[220, 30, 40],
                    size_m=[0.04, 0.04, 0.04],
                    position_m=[0.5, -0.1],
                    yaw_rad=0.3,
                ),
                m.ObjectSpec(
                    id="cup_a",
                    kind="cup",
                    color_rgb=[250, 250, 250],
                    size_m=[0.07, 0.07, 0.09],
                    position_m=[0.45, 0.2],
                    yaw_rad=0.0,
                ),
            ],
            appearance=m.Appearance(
                ambient=0.5,
                light_direction_base=[-0.3, 0.2, -1.0],
                light_intensity=0.8,
                light_rgb=[1.0, 0.95, 0.9],
                table=m.CheckerSurface(rgb_a=[200, 196, 188], rgb_b=[150, 140, 130], cell_m=0.05),
                background=m.NoiseSurface(rgb_a=[90, 96, 104], rgb_b=[60, 66, 70], scale_m=0.2, seed=3),
            ),
            robot_q_rad=[0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
            camera=None,
        ),
    )


def python_reset_request() -> m.ResetRequest:
    return m.ResetRequest(
        seed=12345678901234567890,
        scene=m.SceneSpec(
            objects=[
                m.ObjectSpec(
                    id="ball_1", kind="ball", color_rgb=[10, 200, 30], size_m=[0.05, 0.05, 0.05], position_m=[0.35, 0.0]
                ),
                m.ObjectSpec(
                    id="bowl_1",
                    kind="bowl",
                    color_rgb=[0, 0, 255],
                    size_m=[0.16, 0.16, 0.06],
                    position_m=[0.55, -0.25],
                    yaw_rad=-1.25,
                ),
            ],
            appearance=m.Appearance(
                table=m.StripesSurface(
                    rgb_a=[200, 196, 188], rgb_b=[180, 170, 160], period_m=0.1, angle_rad=0.7853981633974483
                )
            ),
            robot_q_rad=None,
            camera=m.CameraModel(
                name="front",
                intrinsics=m.Intrinsics(
                    fx_px=554.2562584220408,
                    fy_px=554.2562584220408,
                    cx_px=319.5,
                    cy_px=239.5,
                    width_px=640,
                    height_px=480,
                ),
                T_base_camera=FRONT_POSE,
            ),
        ),
    )


def rust_truth_request() -> m.TruthRequest:
    return m.TruthRequest(
        predicates=[
            m.Inside(object="red_block", container="bowl_1"),
            m.Near(object="red_block", position_m=[0.4, 0.1], tolerance_m=0.03),
            m.Covered(block="red_block"),
            m.Held(object="red_block"),
        ]
    )


def _query(role: str, text: str, form: str, referent: Optional[str]) -> m.TargetQuery:
    return m.TargetQuery(role=role, text=text, form=form, referent=referent, candidates=[], position_m=None)  # type: ignore[arg-type]


def rust_select_request() -> m.SelectRequest:
    return m.SelectRequest(
        step="red_block",
        instruction="put everything back where it was",
        queries=[
            _query("object", "the red block", "object", "red_block"),
            m.TargetQuery(
                role="destination",
                text="a free spot",
                form="free_spot",
                referent=None,
                candidates=["a", "b"],
                position_m=[0.4, -0.2],
            ),
        ],
        objects=[m.ObjectDescription(id="red_block", kind="block", color="red", size_m=[0.04, 0.04, 0.04])],
        frame=frame_a(),
        context=[m.ContextFrame(label="start", stamp_s=0.0, frame=frame_c())],
    )


def python_select_request() -> m.SelectRequest:
    return m.SelectRequest(
        step="restore_red",
        instruction="Put the objects back where they were at the start.",
        queries=[
            _query("destination", "where the red block was at the start", "start_position", "red_block"),
            _query("object", 'the red block "R" \u00e9', "object", "red_block"),
        ],
        objects=[
            m.ObjectDescription(id="red_block", kind="block", color="red", size_m=[0.04, 0.04, 0.04]),
            m.ObjectDescription(id="green_plate", kind="plate", color="green", size_m=[0.12, 0.12, 0.012]),
        ],
        frame=frame_b(),
        context=[
            m.ContextFrame(label="start", stamp_s=0.0, frame=frame_d()),
            m.ContextFrame(label="step:restore_red:end", stamp_s=7.2, frame=frame_e()),
        ],
    )
