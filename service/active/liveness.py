"""Liveness from the robot's own moves: a 3D head, or a flat photo or screen (issue 22)?

A real head seen after the robot has moved by Δ around it (the reported observed-yaw change) looks
turned by about Δ, and its nose tip, which stands well in front of the plane of the eyes and mouth
corners, shifts against that plane by about depth · sin Δ (motion parallax). A printed photo or a screen
IS a plane: however the robot moves, the face in it keeps the pose it was photographed with, and its
nose moves with the four other landmarks by one plane-to-plane map. For a face a hand-width or two
across at a robot's distance that map is affine within landmark noise, so the affine map fitted to the
four near-planar landmarks (eyes, mouth corners) predicts where a photo's nose goes, not a head's.

From the session's first real frame within :data:`MAX_ABS_YAW_DEG` of frontal (near a profile the far eye
is hidden and both the landmarks and the pose saturate) and each later such frame at least
:data:`MIN_MOVE_DEG` of reported yaw away, two numbers:

* ``pose_gain``: the change of the estimated yaw divided by the reported move (≈ 1 for a head, ≈ 0 for
  a picture, whose face keeps its pose);
* ``parallax``: the nose's distance from where the affine map of the other four landmarks puts it,
  along the eye line, signed by the move, divided by the eye-to-mouth distance (face size; unlike the
  eye distance it does not shrink with yaw) and by sin |Δ| (≈ the nose's relative depth for a head,
  ≈ 0 for a picture).

Both are pooled over the pairs, weighted by the size of each pair's move. The score asks both to look
like a head: each feature, divided by its scale (:data:`SCALES`), counts fully from 1 to 2 and falls
off linearly to 0 below 0 and above 3 (a picture gives ≈ 0; a screen's moiré and gloss can throw the
landmarks anywhere, a head does not turn by 3 × the move), and the score is the smaller of the two,
clipped to [0, 1]. The scales are fitted on Pointing'04 series 1 sessions and rendered attacks
(``bench/liveness.py --fit``), like the operating point (``Settings.liveness_threshold``): ``live`` at or
above it, ``attack`` below, ``undecided`` until such a pair exists. Pitch moves do not count (the
estimated pitch is compressed, see ``DEFAULT_PITCH_THETA``). Geometry only, no texture classifier: a
classifier trained on our own renderings would learn the renderer.

Usage::

    liveness = assess(state.views, threshold=0.5)
    liveness.decision, liveness.score     # ("live", 0.97)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np

__all__ = [
    "DEFAULT_LIVENESS_MOVE_DEG",
    "DEFAULT_LIVENESS_THRESHOLD",
    "LIVENESS_DECISIONS",
    "LIVENESS_MODES",
    "MAX_ABS_YAW_DEG",
    "MIN_MOVE_DEG",
    "SCALES",
    "UNDECIDED",
    "Landmarks",
    "Liveness",
    "LivenessDecision",
    "LivenessFeatures",
    "LivenessMode",
    "assess",
    "check_landmarks",
    "liveness_features",
    "liveness_score",
]

#: 5 (x, y) image points in YuNet's order: right eye, left eye, nose tip, right and left mouth corner.
Landmarks = tuple[tuple[float, float], ...]
LivenessDecision = Literal["live", "attack", "undecided"]
LIVENESS_DECISIONS: tuple[LivenessDecision, ...] = ("live", "attack", "undecided")
#: ``optional``: reported only; ``required``: a name needs a ``live`` decision (see PolicyConfig).
LivenessMode = Literal["optional", "required"]
LIVENESS_MODES: tuple[LivenessMode, ...] = ("optional", "required")

#: The smallest yaw change (degrees) between two frames that decides: in an exploration on Pointing'04
#: series 1 a 15° change drowned in landmark and pose noise (the worse of flat and screen APCER at 1 % BPCER
#: stayed near 25 % or above with every score tried), a 30° one did not.
MIN_MOVE_DEG = 25.0
#: Frames whose estimated |yaw| exceeds this are not used (past it YuNet's far-eye landmark and the pose
#: saturate; series 1 bona fide pairs beyond it looked flat).
MAX_ABS_YAW_DEG = 45.0
#: (pose_gain, parallax) at which each starts to count fully (bench/liveness.py --fit, series 1).
SCALES: tuple[float, float] = (0.8, 0.7)
#: The operating point: 1 % BPCER among the series-1 bona fide sessions the check decides
#: (bench/liveness.py --fit); ``Settings.liveness_threshold`` defaults to it.
DEFAULT_LIVENESS_THRESHOLD = 0.442
#: The move ``liveness="required"`` asks: the smallest multiple of the default θ (15°) past MIN_MOVE_DEG.
DEFAULT_LIVENESS_MOVE_DEG = 30.0

_PLANAR = (0, 1, 3, 4)  # eyes and mouth corners
_NOSE = 2


class _View(Protocol):
    """What :func:`liveness_features` reads of a real view (``service.active.state.RealView``)."""

    @property
    def yaw(self) -> float | None: ...

    @property
    def offset_deg(self) -> float: ...

    @property
    def landmarks(self) -> Landmarks | None: ...


def check_landmarks(value: Any) -> Landmarks:
    """``value`` as :data:`Landmarks` (5 finite (x, y) pairs); ValueError otherwise."""
    try:
        points = tuple((float(x), float(y)) for x, y in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"landmarks must be 5 (x, y) pairs, got {value!r}") from exc
    if len(points) != 5 or not all(math.isfinite(c) for p in points for c in p):
        raise ValueError(f"landmarks must be 5 finite (x, y) pairs, got {value!r}")
    return points


@dataclass(frozen=True, slots=True)
class LivenessFeatures:
    """The pooled geometry of a session's moves (see the module docstring); ``pairs`` frames used."""

    pose_gain: float
    parallax: float
    pairs: int


@dataclass(frozen=True, slots=True)
class Liveness:
    """A session's liveness: ``score`` in [0, 1] (None before a usable move) and its ``decision``.

    Usage: ``Liveness(0.93, "live").to_dict()`` → ``{"score": 0.93, "decision": "live"}``.
    """

    score: float | None
    decision: LivenessDecision

    def to_dict(self) -> dict[str, Any]:
        return {"score": self.score, "decision": self.decision}


#: The liveness of a session that has not moved (enough) yet.
UNDECIDED = Liveness(None, "undecided")


def _nose_parallax(a: np.ndarray, b: np.ndarray) -> tuple[float, float] | None:
    """The nose's transfer error from frame ``a`` to ``b`` along b's eye line (pixels), and b's
    eye-to-mouth distance; None for degenerate landmarks."""
    src = np.hstack([a[list(_PLANAR)], np.ones((4, 1))])
    affine, _, rank, _ = np.linalg.lstsq(src, b[list(_PLANAR)], rcond=None)
    if rank < 3:
        return None
    predicted = np.array([a[_NOSE, 0], a[_NOSE, 1], 1.0]) @ affine
    eye_line = b[1] - b[0]
    eye_mid, mouth_mid = (b[0] + b[1]) / 2.0, (b[3] + b[4]) / 2.0
    length, size = float(np.linalg.norm(eye_line)), float(np.linalg.norm(mouth_mid - eye_mid))
    if length < 1e-6 or size < 1e-6:
        return None
    return float((b[_NOSE] - predicted) @ (eye_line / length)), size


def liveness_features(views: Sequence[_View]) -> LivenessFeatures | None:
    """Pool the first usable view (pose and landmarks, |yaw| ≤ :data:`MAX_ABS_YAW_DEG`) against each
    later usable one at least :data:`MIN_MOVE_DEG` of reported yaw away; None when there is no such pair."""
    usable = [
        v for v in views if v.yaw is not None and v.landmarks is not None and abs(v.yaw) <= MAX_ABS_YAW_DEG
    ]
    if not usable:
        return None
    first = usable[0]
    assert first.yaw is not None and first.landmarks is not None  # usable
    a = np.asarray(first.landmarks, np.float64)
    turn = gain = parallax = sines = 0.0
    pairs = 0
    for view in usable[1:]:
        move = view.offset_deg - first.offset_deg
        if abs(move) < MIN_MOVE_DEG or view.yaw is None or view.landmarks is None:
            continue
        shift = _nose_parallax(a, np.asarray(view.landmarks, np.float64))
        if shift is None:
            continue
        error, size = shift
        sign = 1.0 if move > 0 else -1.0
        # Sums, not means of ratios: a 30° pair weighs twice a 15° one, as it measures twice the signal.
        gain += sign * (view.yaw - first.yaw)
        turn += abs(move)
        parallax += sign * error / size
        sines += math.sin(math.radians(min(abs(move), 90.0)))
        pairs += 1
    if pairs == 0:
        return None
    return LivenessFeatures(pose_gain=gain / turn, parallax=parallax / sines, pairs=pairs)


def _ramp(x: float) -> float:
    """0 at x ≤ 0, rising to 1 at 1, 1 up to 2, falling to 0 at 3 and below beyond."""
    return min(x, 1.0, 3.0 - x)


def liveness_score(features: LivenessFeatures, scales: Sequence[float] = SCALES) -> float:
    """In [0, 1]: how well both features look like a head's (1: fully; see the module docstring)."""
    gain_scale, parallax_scale = scales
    score = min(_ramp(features.pose_gain / gain_scale), _ramp(features.parallax / parallax_scale))
    return min(max(score, 0.0), 1.0)


def assess(views: Sequence[_View], *, threshold: float) -> Liveness:
    """The session's liveness at the operating point ``threshold`` (``Settings.liveness_threshold``)."""
    features = liveness_features(views)
    if features is None:
        return UNDECIDED
    score = liveness_score(features)
    return Liveness(score, "live" if score >= threshold else "attack")
