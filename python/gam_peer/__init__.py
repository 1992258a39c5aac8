"""gam-peer: a Python peer of the gam robot protocol (PROTOCOL.md, version 2).

- :mod:`gam_peer.codec`: JSON control messages and the ``GAMB`` bulk framing;
- :mod:`gam_peer.messages`: the world and planner messages as dataclasses;
- :mod:`gam_peer.keys`: the key expressions of a namespace;
- :mod:`gam_peer.session`: zenoh sessions with the protocol's defaults;
- :mod:`gam_peer.world`: :class:`WorldClient` and the :class:`WorldServer` base class;
- :mod:`gam_peer.planner`: :class:`PlannerServer` and :class:`PlannerClient`;
- :mod:`gam_peer.skill`: :class:`SkillServer` and :class:`SkillClient` (goal, feedback,
  result, cancel; both goal forms; lost skills noticed);
- :mod:`gam_peer.tracker`: :class:`TrackerServer`, :class:`TrackerService` (gam's reinit
  and keep rules around a per-frame tracker) and :class:`TrackerClient`;
- :mod:`gam_peer.grounder`: :class:`GrounderServer` and :class:`GrounderClient` (the
  WildDet3D-style remote grounder);
- :mod:`gam_peer.pointing`: the Molmo2 / Molmo 1 pointing-answer parser;
- :mod:`gam_peer.chat`: an OpenAI-compatible chat-completions client with retries, and
  frames as image data URLs.
"""

from .codec import PROTOCOL_VERSION
from .errors import ErrorCode, GamPeerError, NoReplyError, NotAliveError, ProtocolError, RemoteError
from .grounder import Detection, GrounderClient, GrounderPrompt, GrounderReply, GrounderRequest, GrounderServer
from .keys import KeySpace
from .messages import (
    ActionTarget,
    ContextFrame,
    Frame,
    RobotInfo,
    RobotState,
    SelectAnswer,
    Selection,
    SelectRequest,
)
from .planner import PlannerClient, PlannerServer
from .session import open_session
from .skill import (
    FrameRef,
    GoalContext,
    GoalHandle,
    SkillClient,
    SkillFeedback,
    SkillGoal,
    SkillLimits,
    SkillLostError,
    SkillResult,
    SkillServer,
    SkillTarget,
)
from .tracker import LabelledPoint, TrackerClient, TrackerServer, TrackerService, TrackReply, TrackRequest
from .world import WorldClient, WorldServer

__version__ = "0.1.0"

__all__ = [
    "PROTOCOL_VERSION",
    "ErrorCode",
    "GamPeerError",
    "NoReplyError",
    "NotAliveError",
    "ProtocolError",
    "RemoteError",
    "KeySpace",
    "ActionTarget",
    "ContextFrame",
    "Frame",
    "RobotInfo",
    "RobotState",
    "SelectAnswer",
    "SelectRequest",
    "Selection",
    "PlannerClient",
    "PlannerServer",
    "open_session",
    "Detection",
    "GrounderClient",
    "GrounderPrompt",
    "GrounderReply",
    "GrounderRequest",
    "GrounderServer",
    "FrameRef",
    "GoalContext",
    "GoalHandle",
    "SkillClient",
    "SkillFeedback",
    "SkillGoal",
    "SkillLimits",
    "SkillLostError",
    "SkillResult",
    "SkillServer",
    "SkillTarget",
    "LabelledPoint",
    "TrackerClient",
    "TrackerServer",
    "TrackerService",
    "TrackReply",
    "TrackRequest",
    "WorldClient",
    "WorldServer",
    "__version__",
]
