"""What the caller tells the policy (:class:`Observation`) and what the policy answers (:class:`Decision`).

The caller (HTTP route or evaluation) does all the vision: it detects the target face, embeds the
real frame and any synthesized views, searches the gallery and turns distances into FRCs with
:func:`frc_from_distance`. The policy only sees these numbers, which keeps it pure and testable.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from types import MappingProxyType
from typing import Any

from service.active.direction import Action
from service.active.liveness import UNDECIDED, Landmarks, Liveness, check_landmarks

__all__ = [
    "Candidate",
    "Decision",
    "Identity",
    "Observation",
    "Reason",
    "ViewScore",
    "delta_key",
    "frc_from_distance",
]


def frc_from_distance(distance: float, threshold: float) -> float:
    """Face-recognition confidence: ``1 - distance / threshold`` clamped to ``[0, 1]``.

    ``threshold`` is the embedder's match threshold on the same distance, so FRC 0 means "at or
    beyond the threshold" (not a match) and 1 means a perfect match.

    >>> frc_from_distance(0.2, 0.8)
    0.75
    """
    if not threshold > 0 or not math.isfinite(threshold):
        raise ValueError(f"threshold must be a positive finite number, got {threshold!r}")
    if math.isnan(distance):
        raise ValueError("distance is NaN")
    return min(1.0, max(0.0, 1.0 - distance / threshold))


def delta_key(delta_deg: float) -> float:
    """Normalise a synthesized-view yaw change so it can be used as a mapping key.

    Rounded to 1/1000 degree (so ``-yaw`` computed twice gives the same key) and ``-0.0`` folded
    into ``0.0``.
    """
    return round(float(delta_deg), 3) + 0.0


@dataclass(frozen=True, slots=True)
class Identity:
    """A gallery identity: stable ``person_id`` (as a string) and display ``name``.

    Usage: ``Identity("7", "Ada").to_dict()`` → ``{"person_id": "7", "name": "Ada"}``.
    """

    person_id: str
    name: str

    def to_dict(self) -> dict[str, str]:
        return {"person_id": self.person_id, "name": self.name}


@dataclass(frozen=True, slots=True)
class Candidate:
    """One gallery identity's score for one view: its ``distance``, the ``frc`` derived from it (the
    paper's number) and the calibrated ``confidence`` that it is the face's identity
    (:mod:`service.calibration`; 0 when the caller did not calibrate).

    Usage: ``Candidate("7", "Ada", 0.31, frc_from_distance(0.31, threshold), confidence=0.97)``.
    """

    person_id: str
    name: str
    distance: float
    frc: float
    confidence: float = 0.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.distance):
            raise ValueError(f"candidate {self.person_id!r}: distance must be finite, got {self.distance!r}")
        if not 0.0 <= self.frc <= 1.0:
            raise ValueError(f"candidate {self.person_id!r}: frc must be in [0, 1], got {self.frc!r}")
        if not 0.0 <= self.confidence <= 1.0:
            raise ValueError(
                f"candidate {self.person_id!r}: confidence must be in [0, 1], got {self.confidence!r}"
            )

    @property
    def identity(self) -> Identity:
        return Identity(self.person_id, self.name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "person_id": self.person_id,
            "name": self.name,
            "distance": self.distance,
            "frc": self.frc,
            "confidence": self.confidence,
        }


@dataclass(frozen=True, slots=True)
class ViewScore:
    """The gallery's answer for one view (real or synthesized): candidates, best first.

    Candidates are sorted by distance on construction and an identity listed twice keeps only its
    best entry (a gallery with several embeddings per person may return the same person twice), so
    per-identity fusion sees one number per identity and view. An empty tuple means "no candidate"
    (empty gallery); ``frc`` is then 0.

    Usage::

        score = ViewScore.from_distances([("7", "Ada", 0.31), ("9", "Bob", 0.74)], threshold=0.8)
        score.frc, score.identity    # (0.6125, Identity(person_id='7', name='Ada'))

    Pass the top-k (k ≥ 5 is a good start) rather than only the best match: the fusion options
    compare identities across views and treat an identity missing from a view pessimistically.
    """

    candidates: tuple[Candidate, ...] = ()

    def __post_init__(self) -> None:
        best: dict[str, Candidate] = {}
        for cand in sorted(self.candidates, key=lambda c: (c.distance, c.person_id)):
            best.setdefault(cand.person_id, cand)
        object.__setattr__(self, "candidates", tuple(best.values()))

    @classmethod
    def from_distances(
        cls,
        scores: Iterable[tuple[str, str, float]],
        *,
        threshold: float,
        confidences: Iterable[float] | None = None,
    ) -> ViewScore:
        """Build from ``(person_id, name, distance)`` triples, computing FRCs with ``threshold``;
        ``confidences`` (same order) are the calibrated probabilities, 0 when not given."""
        rows = list(scores)
        conf = list(confidences) if confidences is not None else [0.0] * len(rows)
        if len(conf) != len(rows):
            raise ValueError("one confidence per candidate")
        return cls(
            tuple(
                Candidate(p, n, d, frc_from_distance(d, threshold), c)
                for (p, n, d), c in zip(rows, conf, strict=True)
            )
        )

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates else None

    @property
    def frc(self) -> float:
        """FRC of the best candidate (0 when there is none)."""
        return self.candidates[0].frc if self.candidates else 0.0

    @property
    def confidence(self) -> float:
        """Calibrated confidence of the best candidate (0 when there is none)."""
        return self.candidates[0].confidence if self.candidates else 0.0

    @property
    def distance(self) -> float | None:
        return self.candidates[0].distance if self.candidates else None

    @property
    def identity(self) -> Identity | None:
        return self.candidates[0].identity if self.candidates else None

    def to_dict(self) -> dict[str, Any]:
        return {"candidates": [c.to_dict() for c in self.candidates]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ViewScore:
        try:
            return cls(
                tuple(
                    Candidate(
                        str(c["person_id"]),
                        str(c["name"]),
                        float(c["distance"]),
                        float(c["frc"]),
                        float(c.get("confidence", 0.0)),
                    )
                    for c in data["candidates"]
                )
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed view score: {exc!r}") from exc


def _frozen_synth(synth: Mapping[float, ViewScore]) -> Mapping[float, ViewScore]:
    return MappingProxyType({delta_key(k): v for k, v in synth.items()})


@dataclass(frozen=True, slots=True, kw_only=True)
class Observation:
    """One REAL frame as scored by the caller, plus what the robot reported about its last move.

    Parameters:
        real: gallery scores of the real frame's target face (empty when ``face_found`` is False).
        yaw: estimated observed yaw of that face in degrees (None when no pose estimate).
        pitch: estimated observed pitch (``pose.pitch``: > 0 when the face looks up); None when unknown.
        face_found: False when the target face was not found in the frame.
        synth: scores of synthesized views keyed by their yaw change Δ, for exactly the deltas
            :meth:`Policy.views_needed` asked for (extra keys are ignored).
        moved_deg: the observed-yaw change the robot actually made since the last frame;
            None means "as asked". A reported 0 when a move was asked counts as "could not move".
        moved_pitch_deg: the pitch twin of ``moved_deg`` (observed-pitch change actually made).
        could_not_move: the robot could not make the move it was asked for (position unchanged);
            one answer moves one axis, so this is about that axis.
        landmarks: the target face's 5 detector landmarks in this frame (image pixels, YuNet order);
            the liveness check (:mod:`service.active.liveness`) compares them across frames.

    Usage::

        obs = Observation(real=score, yaw=22.0)
        obs = obs.with_synth({d: score_view(render(frame, d)) for d in policy.views_needed(state, obs)})
    """

    real: ViewScore = ViewScore()
    yaw: float | None = None
    face_found: bool = True
    synth: Mapping[float, ViewScore] = field(default_factory=dict)
    moved_deg: float | None = None
    could_not_move: bool = False
    pitch: float | None = None
    moved_pitch_deg: float | None = None
    landmarks: Landmarks | None = None

    def __post_init__(self) -> None:
        if not self.face_found and self.real.candidates:
            raise ValueError("face_found is False but the real view has candidates")
        if self.landmarks is not None:
            object.__setattr__(self, "landmarks", check_landmarks(self.landmarks))
        if self.could_not_move and self.moved_deg not in (None, 0.0):
            raise ValueError(f"could_not_move is True but moved_deg is {self.moved_deg!r}")
        if self.could_not_move and self.moved_pitch_deg not in (None, 0.0):
            raise ValueError(f"could_not_move is True but moved_pitch_deg is {self.moved_pitch_deg!r}")
        for name, value in (
            ("yaw", self.yaw),
            ("moved_deg", self.moved_deg),
            ("pitch", self.pitch),
            ("moved_pitch_deg", self.moved_pitch_deg),
        ):
            if value is not None and not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        object.__setattr__(self, "synth", _frozen_synth(self.synth))

    @classmethod
    def no_face(
        cls,
        *,
        moved_deg: float | None = None,
        could_not_move: bool = False,
        moved_pitch_deg: float | None = None,
    ) -> Observation:
        """A frame in which the target face was not found."""
        return cls(
            face_found=False,
            moved_deg=moved_deg,
            could_not_move=could_not_move,
            moved_pitch_deg=moved_pitch_deg,
        )

    def with_synth(self, synth: Mapping[float, ViewScore]) -> Observation:
        """A copy carrying the scores of the synthesized views."""
        return replace(self, synth=synth)


class Reason(StrEnum):
    """Why the policy answered what it did (stable, machine-readable)."""

    # Not done: the robot should act and send the next frame.
    SYNTH_BETTER = "synth_better"  # a synthesized view beat the real one: move that way
    RANDOM_MOVE = "random_move"
    JUMP = "jump"  # frontal-jump's single move
    POSE_STEP = "pose_step"
    PITCH_STEP = "pitch_step"  # pose-steps with axes="yaw,pitch": a step of θp in pitch towards frontal
    LEARNED_MOVE = "learned_move"  # the learned policy's Q-values favour this move
    TRY_OTHER_SIDE = "try_other_side"  # the asked move was impossible; the other side is worth a try
    TRY_OTHER_AXIS = "try_other_axis"  # the asked move was impossible; the other axis is worth a try
    NO_FACE_RETRY = "no_face_retry"  # no target face: stay and send another frame
    LIVENESS_MOVE = "liveness_move"  # liveness="required": one move to tell a head from a picture
    # Done.
    REAL_BEST = "real_best"  # the real frame scored at least as well as every synthesized view
    CONFIDENT = "confident"  # real FRC > t, or (stop="settled") the session's confidence names someone
    SETTLED_UNKNOWN = "settled_unknown"  # stop="settled": confidently nobody we know
    MAX_STEPS = "max_steps"
    SYNTH_NOT_BETTER = "synth_not_better"
    CANNOT_MOVE = "cannot_move"
    NO_FACE = "no_face"
    NO_POSE = "no_pose"  # a pose-driven policy got no yaw estimate
    NEAR_FRONTAL = "near_frontal"  # |yaw| < θ/2 (pose-driven policies)
    JUMPED = "jumped"  # frontal-jump after its move
    STATIC = "static"
    LEARNED_STAY = "learned_stay"  # the learned policy's Q-values favour answering now
    SYNTH_BEST = "synth_best"  # synthetic baselines: a synthesized view gave the answer
    LIVENESS_CHECKED = "liveness_checked"  # the frame after the liveness move: answered


@dataclass(frozen=True, slots=True, kw_only=True)
class Decision:
    """The policy's answer to one observation.

    ``identity``/``frc``/``distance``/``confidence`` always describe the best REAL evidence of the
    session so far (fused per :attr:`PolicyConfig.fusion`), except for the ``synthetic-frontal`` and
    ``static+synthetic`` baselines whose definition lets a synthesized view win
    (``from_synthetic`` is then True). ``identity`` is the most likely gallery identity even when it
    is not named; :attr:`recognized` says whether it is named: its calibrated ``confidence`` reaches
    the session's operating point ``min_confidence`` (:attr:`PolicyConfig.min_confidence`) and, when
    the session requires liveness (``liveness_required``), the ``liveness`` decision is ``live``.

    Attributes:
        action: what the robot should do now ("stay" when done or when it should re-send a frame).
        yaw_change_deg: signed observed-yaw change to make (0 when not moving).
        done: the session is over; ``identity`` is final.
        reason: why (:class:`Reason`).
        step: moves the robot has made so far (not counting the one asked now).
        real_frc: FRC of this observation's real frame (None when no face).
        synth_frc: ``(Δ, FRC)`` of this observation's synthesized views that the decision used.
        best_view: index in ``SessionState.views`` of the real frame the identity comes from.
        total_yaw_change_deg: observed-yaw change made since the first frame (as reported).
        pitch_change_deg, total_pitch_change_deg: their pitch twins (0 unless the session declared
            ``axes="yaw,pitch"``). One answer moves one axis: at most one of the two changes is non-zero.
        liveness: the session's liveness so far (:func:`service.active.liveness.assess`).
        liveness_required: the session was started with ``liveness="required"``.

    Usage::

        state, decision = policy.step(state, obs)
        if decision.done:
            reply(identity=decision.identity if decision.recognized else None)
        else:
            robot.go(decision.action, abs(decision.yaw_change_deg))
    """

    action: Action
    yaw_change_deg: float
    done: bool
    reason: Reason
    identity: Identity | None
    frc: float
    distance: float | None
    step: int
    real_frc: float | None
    synth_frc: tuple[tuple[float, float], ...] = ()
    best_view: int | None = None
    from_synthetic: bool = False
    total_yaw_change_deg: float = 0.0
    confidence: float = 0.0
    min_confidence: float = 0.0
    candidates: tuple[Candidate, ...] = ()
    pitch_change_deg: float = 0.0
    total_pitch_change_deg: float = 0.0
    liveness: Liveness = UNDECIDED
    liveness_required: bool = False

    @property
    def recognized(self) -> bool:
        """True when the identity is named: calibrated confidence at the operating point, within the
        embedder threshold (FRC > 0: the paper's rule still bounds it) and, if the session requires
        liveness, a ``live`` decision (an ``attack`` or ``undecided`` session names nobody)."""
        return self.identified and (not self.liveness_required or self.liveness.decision == "live")

    @property
    def identified(self) -> bool:
        """:attr:`recognized` before the liveness requirement: the recognition alone would name someone."""
        return self.identity is not None and self.frc > 0.0 and self.confidence >= self.min_confidence

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe form (for HTTP replies and evaluation logs)."""
        return {
            "action": self.action,
            "yaw_change_deg": self.yaw_change_deg,
            "done": self.done,
            "reason": self.reason.value,
            "identity": self.identity.to_dict() if self.identity else None,
            "frc": self.frc,
            "distance": self.distance,
            "step": self.step,
            "real_frc": self.real_frc,
            "synth_frc": [{"delta_deg": d, "frc": f} for d, f in self.synth_frc],
            "best_view": self.best_view,
            "from_synthetic": self.from_synthetic,
            "total_yaw_change_deg": self.total_yaw_change_deg,
            "confidence": self.confidence,
            "min_confidence": self.min_confidence,
            "recognized": self.recognized,
            "candidates": [c.to_dict() for c in self.candidates],
            "pitch_change_deg": self.pitch_change_deg,
            "total_pitch_change_deg": self.total_pitch_change_deg,
            "liveness": {**self.liveness.to_dict(), "required": self.liveness_required},
        }
