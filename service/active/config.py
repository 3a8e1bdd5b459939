"""The policy configuration: one typed, validated value object shared by every policy."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal, get_args

from service.active.liveness import (
    DEFAULT_LIVENESS_MOVE_DEG,
    DEFAULT_LIVENESS_THRESHOLD,
    LIVENESS_MODES,
    MIN_MOVE_DEG,
    LivenessMode,
)

__all__ = [
    "AXES",
    "DEFAULT_MAX_STEPS",
    "DEFAULT_PITCH_THETA",
    "DEFAULT_THETA",
    "DEFAULT_THRESHOLD_T",
    "FUSIONS",
    "MAX_MAX_STEPS",
    "MAX_STEP_DEG",
    "MIN_STEP_DEG",
    "SIDES",
    "STOPS",
    "Axes",
    "Fusion",
    "PolicyConfig",
    "Side",
    "Stop",
]

Fusion = Literal["max", "mean_distance", "sum_similarity", "evidence"]
Side = Literal["synthesis", "pose", "combined"]
Stop = Literal["paper", "settled"]
# The axes a robot can move: "yaw" (around the person, today's behaviour) or also "pitch" (camera up/down).
Axes = Literal["yaw", "yaw,pitch"]
AXES: tuple[str, ...] = get_args(Axes)
FUSIONS: tuple[str, ...] = get_args(Fusion)
SIDES: tuple[str, ...] = get_args(Side)
STOPS: tuple[str, ...] = get_args(Stop)

DEFAULT_THETA = 15.0
DEFAULT_MAX_STEPS = 2
# Placeholder until the evaluation tunes it on held-out data; FRC is in [0, 1].
DEFAULT_THRESHOLD_T = 0.5
MAX_MAX_STEPS = 8
#: Bounds of a step (θ, θp) in degrees. Below a degree a step is noise to the pose estimate and to any
#: robot's odometry; a θ of 1e-308 made frontal-jump's yaw/θ overflow and a θp of 5e-324 made θp/2 zero.
MIN_STEP_DEG = 1.0
MAX_STEP_DEG = 90.0
# Chosen on Pointing'04 series 1 (docs/results/two-axis.md §1): the estimated pitch is compressed (at
# tilt +60 it reads +11 on average, at -60 -35), so the pitch dead zone θp/2 must be much smaller than
# yaw's. The smallest θp that left the tilt-±30 protocols (e)/(f) unchanged (θp = 5 started moving
# their queries in pitch and named one stranger more) gained most on (g)/(h).
DEFAULT_PITCH_THETA = 7.5


@dataclass(frozen=True, slots=True, kw_only=True)
class PolicyConfig:
    """Settings of an active policy. Defaults reproduce the paper's "synthesis" policy.

    Parameters:
        theta: step θ in degrees of observed yaw, 1 ≤ θ ≤ 90 (:data:`MIN_STEP_DEG`, :data:`MAX_STEP_DEG`).
        max_steps: N, the most moves a session may make, 0..8 (0 = never move).
        threshold_t: t, stop once the real frame's FRC exceeds it, in [0, 1].
        fusion: how evidence from the visited real views is combined per identity:
            ``"max"`` (paper: the single real view with the highest FRC), ``"mean_distance"``
            (lowest mean distance over views), ``"sum_similarity"`` (highest sum of FRCs) or
            ``"evidence"`` (calibrated confidences pooled per person, see :mod:`service.active.fusion`).
        side: how ``synthesis`` picks the first side: ``"synthesis"`` (paper: best of the views
            synthesized at ±θ), ``"pose"`` (towards the estimated frontal view; only that side is
            synthesized, to check it beats the real frame) or ``"combined"`` (both synthesized;
            when both beat the real frame the one towards frontal wins).
        early_stop: ``synthesis`` only: stop at step 0 when the real FRC already exceeds t
            (the paper always compares with the synthesized views first).
        no_face_retries: frames without the target face the policy tolerates in a row, answering
            "stay" (send another frame) before giving up with the best evidence so far.
        synth_views: ``static+synthetic``: synthesize ±θ, ±2θ … ±kθ with k = synth_views (1..8).
        seed: ``random``: default RNG seed of a session (see :meth:`Policy.start`).
        min_confidence: the open-set operating point: the session names its identity only when the
            fused calibrated confidence reaches it (the service derives it from the target FAR).
        session_min_confidence: the operating point once the answer pools two or more real views
            (:meth:`naming_point`; the larger of the two applies). Pooling lets a stranger's later
            view lift an undecided first one, so the service fits this cut on virtual-robot
            episodes (:mod:`service.calibration.fit`) such that moving adds no false names there.
        stop: ``"paper"`` (each policy's own rule, FRC > t) or ``"settled"``: every moving policy
            also stops as soon as the answer is settled — named (confidence ≥ ``min_confidence``)
            or confidently nobody (the fused evidence, the best person's likelihood ratio against
            "someone else", below ``unknown_below``) — and otherwise follows its rule.
        unknown_below: ``stop="settled"``: the trade-off knob, a likelihood ratio. A higher value gives
            up sooner on faces that look like nobody enrolled (fewer moves, and fewer enrolled people
            found from bad first views); 0 never stops for "unknown". A ratio, not a posterior: in a
            large gallery even a weak view has a low posterior, and a weak view should move.
        evidence_weight, prior: the ``evidence`` fusion's α, and the prior of one enrolled person against
            "nobody" (from the calibration model and the gallery's size,
            :meth:`service.calibration.ConfidenceModel.person_prior`).
        axes: ``"yaw"`` (the robot only circles the person) or ``"yaw,pitch"`` (its camera can also
            move up/down). Only ``pose-steps`` uses pitch; the other policies ignore it.
        pitch_theta: the pitch step θp in degrees of observed pitch, 1 ≤ θp ≤ 90; a face whose
            |pitch| < θp/2 counts as frontal in pitch.
        liveness: ``"optional"`` (the answers report liveness, nothing else changes) or ``"required"``:
            a name needs a ``live`` decision, so when a session would name someone while its liveness is
            undecided it first asks one move of ``liveness_move`` (reason ``liveness_move``, towards
            frontal, the other side if refused) and answers on the next frame showing the face
            (``liveness_checked``).
        liveness_threshold, liveness_move: the liveness operating point (score ≥ it: ``live``) and the
            size in degrees of the move ``liveness="required"`` asks (at least
            :data:`service.active.liveness.MIN_MOVE_DEG`, so it decides); set by the service from
            ``Settings``, never by a client.

    Usage::

        config = PolicyConfig(theta=15, max_steps=4, fusion="sum_similarity")
        PolicyConfig.from_dict(config.to_dict()) == config    # True
    """

    theta: float = DEFAULT_THETA
    max_steps: int = DEFAULT_MAX_STEPS
    threshold_t: float = DEFAULT_THRESHOLD_T
    fusion: Fusion = "max"
    side: Side = "synthesis"
    early_stop: bool = False
    no_face_retries: int = 1
    synth_views: int = 4
    seed: int = 0
    min_confidence: float = 0.0
    session_min_confidence: float = 0.0
    stop: Stop = "paper"
    unknown_below: float = 0.0
    evidence_weight: float = 0.5
    prior: float = 0.1
    axes: Axes = "yaw"
    pitch_theta: float = DEFAULT_PITCH_THETA
    liveness: LivenessMode = "optional"
    liveness_threshold: float = DEFAULT_LIVENESS_THRESHOLD
    liveness_move: float = DEFAULT_LIVENESS_MOVE_DEG

    def __post_init__(self) -> None:
        # bool is an int subclass; refuse it where a count is meant, it is always a caller mistake.
        _check_step("theta", self.theta)
        _check_int("max_steps", self.max_steps, 0, MAX_MAX_STEPS)
        if isinstance(self.threshold_t, bool) or not isinstance(self.threshold_t, int | float):
            raise ValueError(f"threshold_t must be a number in [0, 1], got {self.threshold_t!r}")
        if not 0.0 <= self.threshold_t <= 1.0:
            raise ValueError(f"threshold_t must be in [0, 1], got {self.threshold_t!r}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion must be one of {', '.join(FUSIONS)}; got {self.fusion!r}")
        if self.side not in SIDES:
            raise ValueError(f"side must be one of {', '.join(SIDES)}; got {self.side!r}")
        if not isinstance(self.early_stop, bool):
            raise ValueError(f"early_stop must be a bool, got {self.early_stop!r}")
        _check_int("no_face_retries", self.no_face_retries, 0, 10)
        _check_int("synth_views", self.synth_views, 1, 8)
        _check_int("seed", self.seed, -(2**63), 2**64 - 1)
        if self.stop not in STOPS:
            raise ValueError(f"stop must be one of {', '.join(STOPS)}; got {self.stop!r}")
        for name, low, high, low_open in (
            ("min_confidence", 0.0, 1.0, False),
            ("session_min_confidence", 0.0, 1.0, False),
            ("unknown_below", 0.0, 1.0, False),
            ("evidence_weight", 0.0, 1.0, True),
            ("prior", 0.0, 1.0, True),
            ("liveness_threshold", 0.0, 1.0, False),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not (low < value if low_open else low <= value) or not value <= high:
                raise ValueError(f"{name} must be in {'(' if low_open else '['}{low}, {high}], got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.prior >= 1.0:
            raise ValueError(f"prior must be below 1, got {self.prior!r}")
        if self.axes not in AXES:
            raise ValueError(f"axes must be one of {', '.join(AXES)}; got {self.axes!r}")
        _check_step("pitch_theta", self.pitch_theta)
        if self.liveness not in LIVENESS_MODES:
            raise ValueError(f"liveness must be one of {', '.join(LIVENESS_MODES)}; got {self.liveness!r}")
        _check_step("liveness_move", self.liveness_move)
        if self.liveness_move < MIN_MOVE_DEG:
            raise ValueError(
                f"liveness_move must be at least {MIN_MOVE_DEG:g} degrees, got {self.liveness_move!r}"
            )
        object.__setattr__(self, "liveness_move", float(self.liveness_move))
        object.__setattr__(self, "theta", float(self.theta))
        object.__setattr__(self, "pitch_theta", float(self.pitch_theta))
        object.__setattr__(self, "threshold_t", float(self.threshold_t))

    def naming_point(self, views: int) -> float:
        """The confidence an answer pooled over ``views`` real views needs to be named.

        >>> PolicyConfig(min_confidence=0.5, session_min_confidence=0.8).naming_point(2)
        0.8
        """
        return self.min_confidence if views <= 1 else max(self.min_confidence, self.session_min_confidence)

    @property
    def liveness_required(self) -> bool:
        """Whether a name needs a ``live`` liveness decision."""
        return self.liveness == "required"

    @property
    def moves_pitch(self) -> bool:
        """Whether the robot declared it can move its camera in pitch."""
        return self.axes == "yaw,pitch"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown policy option(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        return cls(**data)


def _check_int(name: str, value: object, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{name} must be in {low}..{high}, got {value!r}")


def _check_step(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number of degrees, got {value!r}")
    if not (math.isfinite(value) and MIN_STEP_DEG <= value <= MAX_STEP_DEG):
        raise ValueError(f"{name} must be in [{MIN_STEP_DEG:g}, {MAX_STEP_DEG:g}] degrees, got {value!r}")
