"""The messages of the world and planner protocols (PROTOCOL.md "Messages", "Planner")
as dataclasses.

Every class has ``to_json()`` (a JSON object with the fields in the order gam's Rust
types write them) and ``from_json(obj)`` (refusing a missing or mistyped field with a
:class:`~gam_peer.errors.ProtocolError` naming its path). :func:`encode` and
:func:`decode` go to and from bytes (``decode`` checks the version first).

Unknown fields are ignored, except where PROTOCOL.md refuses them (``SceneSpec`` and
what it holds); the scripted events, the predicates and the lens distortion refuse them
too, as gam's world does. Construct messages with keywords: ``RobotState(seq=0,
stamp_s=0.0, q_rad=[...], gripper_width_m=0.08)``; ``v`` defaults to the protocol
version.

Bulk messages carry numpy arrays: :class:`Frame` (``rgb`` u8 [h, w, 3], ``depth`` f32
[h, w] metres with NaN unknown, ``instance`` u16 [h, w] or None) and
:class:`SelectRequest` (the planner's select request with its frames).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Optional, TypeVar, Union

import numpy as np

from . import codec
from ._schema import Tagged, WireMessage, decode_object, wire
from .codec import PROTOCOL_VERSION, index_path
from .errors import ErrorCode, ProtocolError

__all__ = [
    "ObjectKind",
    "QueryForm",
    "ErrorBody",
    "ErrorReply",
    "PixelPoint",
    "Pose",
    "Intrinsics",
    "CameraModel",
    "OrientedBox3",
    "RobotState",
    "ActionTarget",
    "ExecuteRequest",
    "ExecuteReply",
    "FrameHeader",
    "Frame",
    "JointLimit",
    "NoDistortion",
    "PlumbBobDistortion",
    "Distortion",
    "CameraInfo",
    "UrdfRef",
    "RobotInfo",
    "SimInfo",
    "ObjectSpec",
    "PlainSurface",
    "CheckerSurface",
    "StripesSurface",
    "NoiseSurface",
    "Surface",
    "Appearance",
    "SceneSpec",
    "ResetRequest",
    "ObjectTruth",
    "WorldReply",
    "Cover",
    "CoverBlocks",
    "ObjectMove",
    "MoveObjects",
    "SimEvent",
    "EventRequest",
    "Inside",
    "Near",
    "Covered",
    "Held",
    "Predicate",
    "TruthRequest",
    "TruthReply",
    "PlannerBeginRequest",
    "PlannerInfo",
    "TargetQuery",
    "ObjectDescription",
    "ContextFrameHeader",
    "PlannerSelectRequest",
    "ContextFrame",
    "SelectRequest",
    "Selection",
    "SelectAnswer",
    "PlannerSelectReply",
    "OPTIONAL_KEYS",
    "encode",
    "decode",
]

M = TypeVar("M", bound=WireMessage)

ObjectKind = Literal["block", "cylinder", "ball", "bowl", "cup", "bin", "plate"]
QueryForm = Literal["object", "covering_cup", "start_position", "any_remaining", "free_spot"]

#: The optional world keys a RobotInfo may list in ``serves``.
OPTIONAL_KEYS: tuple[str, ...] = ("sim/reset", "sim/event", "sim/truth", "sim/info")


def encode(message: WireMessage) -> bytes:
    """A control message's JSON bytes."""
    return codec.encode_json(message.to_json())


def decode(cls: type[M], data: Union[bytes, bytearray, memoryview]) -> M:
    """A control message of type ``cls`` from bytes: the version, then every field."""
    return cls.from_json(codec.decode_json(data))


# ---------------------------------------------------------------------------------------
# Errors


@dataclass(kw_only=True)
class ErrorBody(WireMessage):
    code: str
    message: str
    field: Optional[str] = wire(default=None, omit="none")


@dataclass(kw_only=True)
class ErrorReply(WireMessage):
    """The payload of an error reply: ``{"v": 2, "error": {"code", "message", "field"}}``."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    error: ErrorBody

    @classmethod
    def of(cls, code: Union[str, ErrorCode], message: str, field: Optional[str] = None) -> "ErrorReply":
        return cls(error=ErrorBody(code=str(code), message=message, field=field))


# ---------------------------------------------------------------------------------------
# Geometry


@dataclass(kw_only=True)
class PixelPoint(WireMessage):
    """A pixel position (the centre of the top-left pixel is (0, 0))."""

    x_px: float
    y_px: float


@dataclass(kw_only=True)
class Pose(WireMessage):
    """A rigid transform: ``translation_m`` [x, y, z] and ``rotation_wxyz`` [w, x, y, z];
    ``T_a_b`` maps b coordinates to a."""

    translation_m: list[float] = wire(length=3)
    rotation_wxyz: list[float] = wire(length=4)

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix."""
        w, x, y, z = self.rotation_wxyz
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if n == 0.0:
            raise ValueError("rotation_wxyz is the zero quaternion")
        w, x, y, z = w / n, x / n, y / n, z / n
        m = np.eye(4)
        m[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
        m[:3, 3] = self.translation_m
        return m


@dataclass(kw_only=True)
class Intrinsics(WireMessage):
    """Pinhole intrinsics in pixels and the image size they belong to."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int = wire(uint=32)
    height_px: int = wire(uint=32)


@dataclass(kw_only=True)
class CameraModel(WireMessage):
    """A calibrated camera: ``T_base_camera`` maps camera (OpenCV) coordinates to base."""

    name: str
    intrinsics: Intrinsics
    T_base_camera: Pose

    def project(self, p_base: Any) -> Optional[PixelPoint]:
        """The pixel of a base-frame point, or None behind the camera."""
        return project(self.intrinsics, self.T_base_camera, p_base)


def project(intrinsics: Intrinsics, T_base_camera: Pose, p_base: Any) -> Optional[PixelPoint]:
    """The pixel where the base-frame point ``p_base`` projects, or None when it is not in
    front of the camera."""
    m = T_base_camera.matrix()
    p = np.asarray(p_base, dtype=float) - m[:3, 3]
    c = m[:3, :3].T @ p
    if c[2] <= 1e-9:
        return None
    return PixelPoint(
        x_px=float(intrinsics.fx_px * c[0] / c[2] + intrinsics.cx_px),
        y_px=float(intrinsics.fy_px * c[1] / c[2] + intrinsics.cy_px),
    )


@dataclass(kw_only=True)
class OrientedBox3(WireMessage):
    """A box: centre, full side lengths along its own axes, and their rotation."""

    center_m: list[float] = wire(length=3)
    extents_m: list[float] = wire(length=3)
    rotation_wxyz: list[float] = wire(length=4)


# ---------------------------------------------------------------------------------------
# Robot


@dataclass(kw_only=True)
class RobotState(WireMessage):
    """``robot/state``: ``seq`` counts executed control steps; ``stamp_s`` is robot time."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    seq: int = wire(uint=64)
    stamp_s: float
    q_rad: list[float] = wire(length=7)
    gripper_width_m: float


@dataclass(kw_only=True)
class ActionTarget(WireMessage):
    """One control period's target: the 7 joints and the commanded gripper width."""

    q_rad: list[float] = wire(length=7)
    gripper_width_m: float


@dataclass(kw_only=True)
class ExecuteRequest(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    targets: list[ActionTarget]
    # Who sends it (the world's controller lease); absent: anonymous.
    controller: Optional[str] = wire(default=None, omit="none")


@dataclass(kw_only=True)
class ExecuteReply(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    state: RobotState
    executed_steps: int = wire(uint=32)
    control_period_s: float


# ---------------------------------------------------------------------------------------
# Frames


@dataclass(kw_only=True)
class FrameHeader(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    camera: str
    seq: int = wire(uint=64)
    stamp_s: float
    intrinsics: Intrinsics
    T_base_camera: Pose


def _frame_arrays(
    arrays: dict[str, np.ndarray], prefix: str, header: FrameHeader
) -> tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    h, w = header.intrinsics.height_px, header.intrinsics.width_px
    name = (lambda s: f"{prefix}.{s}") if prefix else (lambda s: s)
    rgb = codec.require_blob(arrays, name("rgb"), "u8", (h, w, 3))
    depth = codec.require_blob(arrays, name("depth"), "f32", (h, w))
    inst = codec.require_blob(arrays, name("instance"), "u16", (h, w), optional=True)
    assert rgb is not None and depth is not None
    return rgb, depth, inst


@dataclass
class Frame:
    """A camera frame: its header and arrays ``rgb`` (u8 [h, w, 3]), ``depth`` (f32
    [h, w], metres along the camera z axis, NaN unknown) and ``instance`` (u16 [h, w],
    simulator only; None when absent)."""

    header: FrameHeader
    rgb: np.ndarray
    depth: np.ndarray
    instance: Optional[np.ndarray] = None

    def check(self, what: str = "frame", prefix: str = "") -> None:
        """Refuses arrays that do not match the header's intrinsics (ProtocolError)."""
        h, w = self.header.intrinsics.height_px, self.header.intrinsics.width_px
        for name, arr, dt, shape in [
            ("rgb", self.rgb, "u8", (h, w, 3)),
            ("depth", self.depth, "f32", (h, w)),
            ("instance", self.instance, "u16", (h, w)),
        ]:
            if arr is None:
                continue
            a = np.asarray(arr)
            want = codec.DTYPES[dt]  # any byte order: the encoder writes little-endian
            if (a.dtype.kind, a.dtype.itemsize) != (want.kind, want.itemsize) or tuple(a.shape) != shape:
                raise ProtocolError(
                    ErrorCode.BAD_REQUEST.value,
                    f"{what}: `{name}` must be {dt} {list(shape)} (the header's intrinsics), "
                    f"got {a.dtype} {list(a.shape)}",
                    f"blobs.{prefix}.{name}" if prefix else f"blobs.{name}",
                )

    def blobs(self, prefix: str = "", *, instance: bool = True) -> list[tuple[str, np.ndarray]]:
        """The arrays as named blobs (``rgb``, or ``<prefix>.rgb`` in a message that
        carries frames beside a header), instance ids only when ``instance``."""
        self.check(prefix or "frame", prefix)
        name = (lambda s: f"{prefix}.{s}") if prefix else (lambda s: s)
        out = [(name("rgb"), self.rgb), (name("depth"), self.depth)]
        if instance and self.instance is not None:
            out.append((name("instance"), self.instance))
        return out

    def encode(self, *, instance: bool = True) -> bytes:
        """The bulk encoding, with the instance ids only when ``instance`` (and present)."""
        return codec.encode_bulk(self.header.to_json(), self.blobs(instance=instance))

    @classmethod
    def decode(cls, data: Union[bytes, bytearray, memoryview]) -> "Frame":
        """A frame from its bulk encoding; a missing or misshapen blob is named
        (``blobs.rgb``)."""
        header_obj, arrays = codec.decode_bulk(data)
        header = FrameHeader.from_json(header_obj)
        rgb, depth, inst = _frame_arrays(arrays, "", header)
        return cls(header=header, rgb=rgb, depth=depth, instance=inst)

    def without_instance(self) -> "Frame":
        return dataclasses.replace(self, instance=None)

    def camera(self) -> CameraModel:
        return CameraModel(
            name=self.header.camera, intrinsics=self.header.intrinsics, T_base_camera=self.header.T_base_camera
        )


# ---------------------------------------------------------------------------------------
# RobotInfo and SimInfo


@dataclass(kw_only=True)
class JointLimit(WireMessage):
    name: str
    lower_rad: float
    upper_rad: float
    velocity_rad_s: float


@dataclass(kw_only=True)
class NoDistortion(WireMessage, Tagged):
    """Frames are undistorted (or rectified)."""

    TAG_KEY: ClassVar[str] = "model"
    TAG: ClassVar[str] = "none"
    DENY_UNKNOWN: ClassVar[bool] = True


@dataclass(kw_only=True)
class PlumbBobDistortion(WireMessage, Tagged):
    """OpenCV's model, ``coefficients`` = [k1, k2, p1, p2, k3]."""

    TAG_KEY: ClassVar[str] = "model"
    TAG: ClassVar[str] = "plumb-bob"
    DENY_UNKNOWN: ClassVar[bool] = True
    coefficients: list[float] = wire(length=5)


Distortion = Union[NoDistortion, PlumbBobDistortion]


@dataclass(kw_only=True)
class CameraInfo(WireMessage):
    """A camera of RobotInfo: its calibration plus ``distortion`` and
    ``depth_registered`` (version 2)."""

    name: str
    intrinsics: Intrinsics
    T_base_camera: Pose
    distortion: Distortion = wire(default_factory=NoDistortion)
    depth_registered: bool = True

    def model(self) -> CameraModel:
        return CameraModel(name=self.name, intrinsics=self.intrinsics, T_base_camera=self.T_base_camera)


@dataclass(kw_only=True)
class UrdfRef(WireMessage):
    sha256: str
    text: Optional[str] = wire(default=None, omit="none")
    url: Optional[str] = wire(default=None, omit="none")


@dataclass(kw_only=True)
class RobotInfo(WireMessage):
    """``robot/info``: what the world is. Fields new in version 2 are optional."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    robot: str = ""
    control_period_s: float
    cameras: list[CameraInfo]
    joints: list[JointLimit]
    gripper_min_width_m: float = 0.0
    gripper_max_width_m: float
    gripper_speed_m_s: Optional[float] = wire(default=None, omit="none")
    urdf: Optional[UrdfRef] = wire(default=None, omit="none")
    serves: list[str] = wire(default_factory=list)
    execute_timeout_s: Optional[float] = wire(default=None, omit="none")
    simulated: bool

    def serves_key(self, key: str) -> bool:
        """Whether the optional key ``key`` (``sim/reset``, ...) is served; a version-1
        reply with ``simulated`` serves ``sim/reset``, ``sim/event`` and ``sim/truth``."""
        if key in self.serves:
            return True
        return self.v < 2 and self.simulated and key != "sim/info"

    def camera_name(self) -> str:
        """The camera to look through: the first, or ``front``."""
        return self.cameras[0].name if self.cameras else "front"


@dataclass(kw_only=True)
class SimInfo(WireMessage):
    """``sim/info`` (version 2): what only a simulator knows of itself."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    engine: str
    true_cameras: list[CameraModel]
    camera_offset_m: list[float] = wire(length=3)
    #: ``kinematic`` or ``physics`` (absent from simulators that do not say).
    world: Optional[str] = wire(default=None, omit="none")


# ---------------------------------------------------------------------------------------
# Scenes (sim/reset)


@dataclass(kw_only=True)
class ObjectSpec(WireMessage):
    DENY_UNKNOWN: ClassVar[bool] = True
    id: str
    kind: ObjectKind
    color_rgb: list[int] = wire(length=3, uint=8)
    size_m: list[float] = wire(length=3)
    position_m: list[float] = wire(length=2)
    yaw_rad: float = 0.0
    #: Mass and friction for a physics world (each kind has a default there).
    mass_kg: Optional[float] = wire(default=None, omit="none")
    friction: Optional[float] = wire(default=None, omit="none")


@dataclass(kw_only=True)
class PlainSurface(WireMessage, Tagged):
    TAG: ClassVar[str] = "plain"
    DENY_UNKNOWN: ClassVar[bool] = True
    rgb: list[int] = wire(length=3, uint=8)


@dataclass(kw_only=True)
class CheckerSurface(WireMessage, Tagged):
    TAG: ClassVar[str] = "checker"
    DENY_UNKNOWN: ClassVar[bool] = True
    rgb_a: list[int] = wire(length=3, uint=8)
    rgb_b: list[int] = wire(length=3, uint=8)
    cell_m: float


@dataclass(kw_only=True)
class StripesSurface(WireMessage, Tagged):
    TAG: ClassVar[str] = "stripes"
    DENY_UNKNOWN: ClassVar[bool] = True
    rgb_a: list[int] = wire(length=3, uint=8)
    rgb_b: list[int] = wire(length=3, uint=8)
    period_m: float
    angle_rad: float


@dataclass(kw_only=True)
class NoiseSurface(WireMessage, Tagged):
    TAG: ClassVar[str] = "noise"
    DENY_UNKNOWN: ClassVar[bool] = True
    rgb_a: list[int] = wire(length=3, uint=8)
    rgb_b: list[int] = wire(length=3, uint=8)
    scale_m: float
    seed: int = wire(uint=64)


Surface = Union[PlainSurface, CheckerSurface, StripesSurface, NoiseSurface]


@dataclass(kw_only=True)
class Appearance(WireMessage):
    """Lighting and backgrounds; each field has PROTOCOL.md's default."""

    DENY_UNKNOWN: ClassVar[bool] = True
    ambient: float = 0.45
    light_direction_base: list[float] = wire(default_factory=lambda: [-0.3, 0.2, -1.0], length=3)
    light_intensity: float = 0.7
    light_rgb: list[float] = wire(default_factory=lambda: [1.0, 1.0, 1.0], length=3)
    table: Surface = wire(default_factory=lambda: PlainSurface(rgb=[200, 196, 188]))
    background: Surface = wire(default_factory=lambda: PlainSurface(rgb=[90, 96, 104]))


@dataclass(kw_only=True)
class SceneSpec(WireMessage):
    """The scene a reset builds (unknown fields are refused)."""

    DENY_UNKNOWN: ClassVar[bool] = True
    objects: list[ObjectSpec]
    appearance: Appearance = wire(default_factory=Appearance)
    robot_q_rad: Optional[list[float]] = wire(default=None, length=7)
    camera: Optional[CameraModel] = None


@dataclass(kw_only=True)
class ResetRequest(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    scene: SceneSpec
    seed: int = wire(default=0, uint=64)


@dataclass(kw_only=True)
class ObjectTruth(WireMessage):
    id: str
    kind: ObjectKind
    instance_id: int = wire(uint=16)
    color_rgb: list[int] = wire(length=3, uint=8)
    size_m: list[float] = wire(length=3)
    pose: Pose
    box_base: OrientedBox3
    resting_on: Optional[str] = None
    held: bool
    covered_by: Optional[str] = None
    #: Control periods since the reset in which the robot touched it (a world with
    #: contacts); absent from a world without.
    robot_contact_periods: Optional[int] = wire(default=None, omit="none", uint=64)
    #: Where its centre was when the gripper last let go of it (base frame, metres).
    released_at_m: Optional[list[float]] = wire(default=None, omit="none", length=3)


@dataclass(kw_only=True)
class WorldReply(WireMessage):
    """The reply to ``sim/reset`` and ``sim/event``."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    state: RobotState
    objects: list[ObjectTruth]
    camera: CameraModel
    control_period_s: float


# ---------------------------------------------------------------------------------------
# Events (sim/event)


@dataclass(kw_only=True)
class Cover(WireMessage):
    DENY_UNKNOWN: ClassVar[bool] = True
    cup: str
    block: str


@dataclass(kw_only=True)
class CoverBlocks(WireMessage, Tagged):
    TAG: ClassVar[str] = "cover_blocks"
    DENY_UNKNOWN: ClassVar[bool] = True
    covers: list[Cover]
    shuffle_blocks: bool = False
    seed: int = wire(default=0, uint=64)


@dataclass(kw_only=True)
class ObjectMove(WireMessage):
    DENY_UNKNOWN: ClassVar[bool] = True
    id: str
    position_m: list[float] = wire(length=2)
    yaw_rad: float = 0.0


@dataclass(kw_only=True)
class MoveObjects(WireMessage, Tagged):
    TAG: ClassVar[str] = "move_objects"
    DENY_UNKNOWN: ClassVar[bool] = True
    moves: list[ObjectMove]


SimEvent = Union[CoverBlocks, MoveObjects]


@dataclass(kw_only=True)
class EventRequest(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    event: SimEvent


# ---------------------------------------------------------------------------------------
# Truth (sim/truth)


@dataclass(kw_only=True)
class Inside(WireMessage, Tagged):
    TAG: ClassVar[str] = "inside"
    DENY_UNKNOWN: ClassVar[bool] = True
    object: str
    container: str


@dataclass(kw_only=True)
class Near(WireMessage, Tagged):
    TAG: ClassVar[str] = "near"
    DENY_UNKNOWN: ClassVar[bool] = True
    object: str
    position_m: list[float] = wire(length=2)
    tolerance_m: float


@dataclass(kw_only=True)
class Covered(WireMessage, Tagged):
    TAG: ClassVar[str] = "covered"
    DENY_UNKNOWN: ClassVar[bool] = True
    block: str


@dataclass(kw_only=True)
class Held(WireMessage, Tagged):
    TAG: ClassVar[str] = "held"
    DENY_UNKNOWN: ClassVar[bool] = True
    object: str


Predicate = Union[Inside, Near, Covered, Held]


@dataclass(kw_only=True)
class TruthRequest(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    predicates: list[Predicate] = wire(default_factory=list)


@dataclass(kw_only=True)
class TruthReply(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    sim_time_s: float
    state: RobotState
    objects: list[ObjectTruth]
    held: Optional[str] = None
    values: list[bool]

    def object(self, object_id: str) -> ObjectTruth:
        """The object with this id (KeyError naming the ids there are)."""
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"no object `{object_id}` (the scene has: {', '.join(o.id for o in self.objects)})")


# ---------------------------------------------------------------------------------------
# Planner


@dataclass(kw_only=True)
class PlannerBeginRequest(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    episode: str


@dataclass(kw_only=True)
class PlannerInfo(WireMessage):
    """The reply to a begin request: the served planner's name and whether its frames
    must carry instance ids."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    name: str
    needs_instance_ids: bool


@dataclass(kw_only=True)
class TargetQuery(WireMessage):
    """One target query of a step; ``referent`` is for oracle planners only."""

    role: str
    text: str
    form: QueryForm
    referent: Optional[str] = None
    candidates: list[str]
    position_m: Optional[list[float]] = wire(default=None, length=2)


@dataclass(kw_only=True)
class ObjectDescription(WireMessage):
    id: str
    kind: ObjectKind
    color: str
    size_m: list[float] = wire(length=3)


@dataclass(kw_only=True)
class ContextFrameHeader(WireMessage):
    label: str
    stamp_s: float
    frame: FrameHeader


@dataclass(kw_only=True)
class PlannerSelectRequest(WireMessage):
    """The header of a select request (its frames travel as blobs: see SelectRequest)."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    step: str
    instruction: str
    queries: list[TargetQuery]
    objects: list[ObjectDescription]
    frame: FrameHeader
    context: list[ContextFrameHeader] = wire(default_factory=list)


@dataclass
class ContextFrame:
    """A frame from episode memory with its label (``start``) and stamp."""

    label: str
    stamp_s: float
    frame: Frame


@dataclass
class SelectRequest:
    """A select request with its frames: what a planner's ``select`` is given."""

    step: str
    instruction: str
    queries: list[TargetQuery]
    objects: list[ObjectDescription]
    frame: Frame
    context: list[ContextFrame] = dataclasses.field(default_factory=list)
    v: int = PROTOCOL_VERSION

    def header(self) -> PlannerSelectRequest:
        return PlannerSelectRequest(
            v=self.v,
            step=self.step,
            instruction=self.instruction,
            queries=self.queries,
            objects=self.objects,
            frame=self.frame.header,
            context=[ContextFrameHeader(label=c.label, stamp_s=c.stamp_s, frame=c.frame.header) for c in self.context],
        )

    def encode(self, *, instance: bool = True) -> bytes:
        """The bulk select request: blobs ``frame.rgb``, ``frame.depth``
        (``frame.instance``), then ``context[i].*`` per context frame."""
        blobs = self.frame.blobs("frame", instance=instance)
        for i, c in enumerate(self.context):
            blobs += c.frame.blobs(index_path("context", i), instance=instance)
        return codec.encode_bulk(self.header().to_json(), blobs)

    @classmethod
    def decode(cls, data: Union[bytes, bytearray, memoryview]) -> "SelectRequest":
        """A select request from its bulk encoding; a bad header field or a missing or
        misshapen blob is named (``queries[0].form``, ``blobs.frame.rgb``)."""
        header_obj, arrays = codec.decode_bulk(data)
        h = decode_object(PlannerSelectRequest, header_obj)
        rgb, depth, inst = _frame_arrays(arrays, "frame", h.frame)
        context = []
        for i, c in enumerate(h.context):
            crgb, cdepth, cinst = _frame_arrays(arrays, index_path("context", i), c.frame)
            context.append(ContextFrame(c.label, c.stamp_s, Frame(c.frame, crgb, cdepth, cinst)))
        return cls(
            step=h.step,
            instruction=h.instruction,
            queries=h.queries,
            objects=h.objects,
            frame=Frame(h.frame, rgb, depth, inst),
            context=context,
            v=h.v,
        )


@dataclass(kw_only=True)
class Selection(WireMessage):
    """The planner's choice for one role: points in pixels of the current frame, or
    ``none`` when there is no such target."""

    role: str
    points: list[PixelPoint]
    none: bool


@dataclass
class SelectAnswer:
    """What a planner's ``select`` returns: one selection per query role, its raw output
    and, optionally, a transcript of what it exchanged with a model."""

    selections: list[Selection]
    raw: str = ""
    transcript: list[dict[str, Any]] = dataclasses.field(default_factory=list)


@dataclass(kw_only=True)
class PlannerSelectReply(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    selections: list[Selection]
    raw: str
    transcript: list[dict[str, Any]] = wire(default_factory=list, omit="empty")
