"""Active recognition core: pure state machines that decide where the robot should move.

No FastAPI, ONNX or I/O here: the caller scores frames (see :mod:`service.active.observation`) and
feeds the numbers to a policy (see :mod:`service.active.policy` for the driving loop, the
messy-robot rules and the baselines). :mod:`service.active.direction` maps yaw changes to the
robot's "left"/"right" and pitch changes to its camera's "up"/"down".
"""

from service.active.baselines import FrontalJumpPolicy, PoseStepsPolicy, RandomPolicy, StaticPolicy
from service.active.config import (
    AXES,
    DEFAULT_MAX_STEPS,
    DEFAULT_PITCH_THETA,
    DEFAULT_THETA,
    DEFAULT_THRESHOLD_T,
    FUSIONS,
    MAX_MAX_STEPS,
    MAX_STEP_DEG,
    MIN_STEP_DEG,
    SIDES,
    STOPS,
    Axes,
    Fusion,
    PolicyConfig,
    Side,
    Stop,
)
from service.active.direction import (
    ACTIONS,
    Action,
    action_for,
    pitch_action_for,
    pitch_change_sign,
    yaw_change_sign,
)
from service.active.fusion import Fused, fuse
from service.active.learned import LearnedPolicy
from service.active.liveness import (
    LIVENESS_DECISIONS,
    LIVENESS_MODES,
    Liveness,
    LivenessDecision,
    LivenessMode,
    assess,
)
from service.active.observation import (
    Candidate,
    Decision,
    Identity,
    Observation,
    Reason,
    ViewScore,
    delta_key,
    frc_from_distance,
)
from service.active.paper import SynthesisPolicy
from service.active.policy import Policy
from service.active.registry import POLICIES, PolicyName, get_policy, policy_from_config, policy_names
from service.active.state import RealView, SessionState
from service.active.synthetic_answer import StaticSyntheticPolicy, SyntheticFrontalPolicy
from service.active.target import Box, DetectedFace, box_iou, select_target

__all__ = [
    "ACTIONS",
    "AXES",
    "DEFAULT_MAX_STEPS",
    "DEFAULT_PITCH_THETA",
    "DEFAULT_THETA",
    "DEFAULT_THRESHOLD_T",
    "FUSIONS",
    "LIVENESS_DECISIONS",
    "LIVENESS_MODES",
    "MAX_MAX_STEPS",
    "MAX_STEP_DEG",
    "MIN_STEP_DEG",
    "POLICIES",
    "SIDES",
    "STOPS",
    "Action",
    "Axes",
    "Box",
    "Candidate",
    "Decision",
    "DetectedFace",
    "FrontalJumpPolicy",
    "Fused",
    "Fusion",
    "Identity",
    "LearnedPolicy",
    "Liveness",
    "LivenessDecision",
    "LivenessMode",
    "Observation",
    "Policy",
    "PolicyConfig",
    "PolicyName",
    "PoseStepsPolicy",
    "RandomPolicy",
    "RealView",
    "Reason",
    "SessionState",
    "Side",
    "StaticPolicy",
    "StaticSyntheticPolicy",
    "Stop",
    "SynthesisPolicy",
    "SyntheticFrontalPolicy",
    "ViewScore",
    "action_for",
    "assess",
    "box_iou",
    "delta_key",
    "frc_from_distance",
    "fuse",
    "get_policy",
    "pitch_action_for",
    "pitch_change_sign",
    "policy_from_config",
    "policy_names",
    "select_target",
    "yaw_change_sign",
]
