"""The ``learned`` policy: fitted Q-values over what a session knows.

The policy itself (:class:`LearnedPolicy`) is a state machine like the others; the rest of this module
is what it is given: :class:`LearnedParameters` (read once from a JSON file, by default
the packaged ``assets/learned_policy.json`` that ``bench/train_policy.py`` writes) and
:func:`features`, the numbers the Q-values are linear in. Training and serving call the same
:func:`features`, so a retrained file is used exactly as it was fitted.

Moves are expressed in the frame of the CURRENT estimated pose, mirrored so that the face looks to
positive yaw: ``"yaw_towards"`` is Δ = -sign(yaw)·θ (towards the frontal view), ``"yaw_away"`` the
opposite. One linear model answers "stay" (the value of answering now), one per move and per moves
left (1 .. ``horizon``; more moves left use the ``horizon`` model). An action is a named record
(yaw and pitch in units of θ in that mirrored frame), so pitch moves can be added by retraining.

Usage::

    params = packaged_parameters()               # loaded once per process, immutable
    q = params.q_values(features(config, state, obs), moves_left=2)    # {"stay": .., "yaw_towards": ..}
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from service.active.config import PolicyConfig
from service.active.fusion import fuse
from service.active.observation import Decision, Observation, Reason
from service.active.policy import Policy
from service.active.state import SessionState

__all__ = [
    "FEATURES",
    "PACKAGED_PARAMETERS",
    "PARAMETERS_VERSION",
    "STAY",
    "LearnedAction",
    "LearnedParameters",
    "LearnedPolicy",
    "features",
    "frame_sign",
    "load_parameters",
    "packaged_parameters",
    "yaw_change",
]

#: Bump when the file layout changes (a file of another version is refused, not misread).
PARAMETERS_VERSION = 1
PACKAGED_PARAMETERS = Path(__file__).resolve().parent / "assets" / "learned_policy.json"
STAY = "stay"

#: What :func:`features` returns, in order. A parameters file names the features it was fitted on and
#: must list exactly these (a file fitted on another feature set is refused).
FEATURES: tuple[str, ...] = (
    "bias",
    # The session's fused calibrated confidence of its best person, minus the operating point. (Whether
    # that person is named is no feature: with stop="settled", the rule the policy is trained under, a
    # named answer has already stopped the session before the policy decides.)
    "above_operating_point",
    "margin",  # fused confidence of the best person minus the runner-up's
    "frc",  # fused FRC of the best person
    "frame_confidence",  # this frame's own best confidence
    "frame_frc",
    "abs_yaw",  # |estimated yaw| / 90 (0, as frontal, without a pose)
    "abs_yaw_sq",
    "moves",  # moves made / 4
    "last_move",  # previous move in the mirrored frame: -1 towards frontal, +1 away, 0 none
    "offset",  # total yaw change so far in the mirrored frame / 90
    "confidence_gain",  # fused confidence now minus before this frame (0 on the first view)
    "confidence_x_abs_yaw",
)


@dataclass(frozen=True, slots=True)
class LearnedAction:
    """One action of the learned policy: ``yaw``/``pitch`` in units of θ, in the mirrored frame
    (``yaw = -1``: towards the frontal view). ``stay`` is (0, 0)."""

    name: str
    yaw: int = 0
    pitch: int = 0


@dataclass(frozen=True, slots=True, kw_only=True)
class LearnedParameters:
    """Fitted Q-value weights (see the module docstring) and the record of how they were fitted.

    Attributes:
        actions: every action, ``stay`` first.
        horizon: the most moves-left the move models distinguish.
        stay: weights of Q(stay), one per feature.
        moves: ``moves[name][r - 1]``: weights of Q(move ``name``) with r moves left, r = 1..horizon.
        metadata: training split, objective and measurements (not used to decide).
    """

    features: tuple[str, ...]
    actions: tuple[LearnedAction, ...]
    horizon: int
    stay: tuple[float, ...]
    moves: Mapping[str, tuple[tuple[float, ...], ...]]
    metadata: Mapping[str, Any]

    def __post_init__(self) -> None:
        if self.features != FEATURES:
            raise ValueError(
                f"parameters fitted on features {list(self.features)}, this code computes {FEATURES}"
            )
        if not self.actions or self.actions[0] != LearnedAction(STAY):
            raise ValueError("the first action must be 'stay' (0, 0)")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        for action in self.actions[1:]:
            # A pitch move needs the robot protocol's pitch change (the two-axis work); until the policy
            # maps it, a file asking for one is refused rather than served as a yaw move of 0.
            if action.pitch != 0 or action.yaw == 0:
                raise ValueError(f"action {action.name!r}: only yaw moves (yaw != 0, pitch 0) are served")
        n = len(self.features)
        names = [a.name for a in self.actions[1:]]
        if sorted(names) != sorted(self.moves) or len(set(names)) != len(names):
            raise ValueError(f"move weights {sorted(self.moves)} do not match the move actions {names}")
        rows = [self.stay, *(w for per_r in self.moves.values() for w in per_r)]
        if any(len(per_r) != self.horizon for per_r in self.moves.values()):
            raise ValueError(f"each move needs {self.horizon} weight rows (one per moves-left)")
        if any(len(w) != n or not all(math.isfinite(x) for x in w) for w in rows):
            raise ValueError(f"every weight row needs {n} finite numbers")
        object.__setattr__(self, "moves", MappingProxyType(dict(self.moves)))

    @property
    def move_actions(self) -> tuple[LearnedAction, ...]:
        return self.actions[1:]

    def q_values(self, x: Sequence[float], *, moves_left: int) -> dict[str, float]:
        """Q of every action allowed with ``moves_left`` (only ``stay`` at 0), ``stay`` first."""
        out = {STAY: _dot(self.stay, x)}
        if moves_left > 0:
            r = min(moves_left, self.horizon) - 1
            for action in self.move_actions:
                out[action.name] = _dot(self.moves[action.name][r], x)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": PARAMETERS_VERSION,
            "features": list(self.features),
            "actions": [{"name": a.name, "yaw": a.yaw, "pitch": a.pitch} for a in self.actions],
            "horizon": self.horizon,
            "stay": [round(w, 6) for w in self.stay],
            "moves": {k: [[round(w, 6) for w in row] for row in v] for k, v in self.moves.items()},
            "metadata": dict(self.metadata),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LearnedParameters:
        """Parse a parameters file's JSON; ValueError on another version or a malformed file."""
        if data.get("version") != PARAMETERS_VERSION:
            raise ValueError(
                f"learned-policy parameters version {data.get('version')!r} is not {PARAMETERS_VERSION}"
            )
        try:
            return cls(
                features=tuple(str(f) for f in data["features"]),
                actions=tuple(
                    LearnedAction(str(a["name"]), int(a["yaw"]), int(a["pitch"])) for a in data["actions"]
                ),
                horizon=int(data["horizon"]),
                stay=tuple(float(w) for w in data["stay"]),
                moves={
                    str(k): tuple(tuple(float(w) for w in row) for row in v) for k, v in data["moves"].items()
                },
                metadata=dict(data.get("metadata", {})),
            )
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"malformed learned-policy parameters: {exc!r}") from exc


def _dot(w: Sequence[float], x: Sequence[float]) -> float:
    return math.fsum(a * b for a, b in zip(w, x, strict=True))


def load_parameters(path: Path) -> LearnedParameters:
    """Read a parameters file (``bench/train_policy.py`` writes them)."""
    return LearnedParameters.from_dict(json.loads(path.read_text(encoding="utf-8")))


@functools.cache
def packaged_parameters() -> LearnedParameters:
    """The shipped parameters, read once per process (they are immutable, so sharing them is safe)."""
    return load_parameters(PACKAGED_PARAMETERS)


def frame_sign(state: SessionState, obs: Observation) -> int:
    """+1 or -1: the sign that mirrors the current frame so the face looks to positive yaw.

    Without a pose (or exactly frontal) the previous move's direction stands in (a move that came
    from positive yaw keeps pointing the same way), and +1 before any move.
    """
    if obs.yaw is not None and obs.yaw != 0:
        return 1 if obs.yaw > 0 else -1
    return -state.direction if state.direction else 1


def yaw_change(action: LearnedAction, state: SessionState, obs: Observation, theta: float) -> float:
    """The observed-yaw change Δ (degrees) that ``action`` means on this frame (its mirrored frame)."""
    return action.yaw * frame_sign(state, obs) * theta


def features(config: PolicyConfig, state: SessionState, obs: Observation) -> tuple[float, ...]:
    """The :data:`FEATURES` of a frame showing the face; ``state`` already holds it as its last view."""
    views = [v.score for v in state.views]
    fused = fuse(views, config.fusion, evidence_weight=config.evidence_weight, prior=config.prior)
    before = (
        fuse(views[:-1], config.fusion, evidence_weight=config.evidence_weight, prior=config.prior)
        if len(views) > 1
        else None
    )
    confidence = fused.confidence if fused else 0.0
    frc = fused.frc if fused else 0.0
    ranking = fused.ranking if fused else ()
    margin = confidence - ranking[1].confidence if len(ranking) > 1 else confidence
    sign = frame_sign(state, obs)
    abs_yaw = abs(obs.yaw) / 90.0 if obs.yaw is not None else 0.0
    gain = confidence - before.confidence if before is not None else 0.0
    return (
        1.0,
        confidence - config.min_confidence,
        margin,
        frc,
        obs.real.confidence,
        obs.real.frc,
        abs_yaw,
        abs_yaw * abs_yaw,
        state.moves / 4.0,
        float(state.direction * sign),
        state.offset_deg * sign / 90.0,
        gain,
        confidence * abs_yaw,
    )


class LearnedPolicy(Policy):
    """Fitted Q-values (:mod:`service.active.learned`): stay, or move θ towards / away from frontal.

    Each frame showing the face is summarised by :func:`service.active.learned.features` (session
    confidence, margin, operating point, pose, moves so far, ...); the action with the highest Q among
    those allowed (moves only while fewer than N were made) is taken, ties going to ``stay``. It keeps
    every safety rule of the other policies: the identity comes from the real frames (the base class's
    fusion), it is named only at the operating point, and ``stop="settled"`` still stops first.

    ``parameters`` default to the packaged file, read once per process; the policy never reads disk
    while deciding. A refused move finishes the session (``cannot_move``), as mid-chain for the others.

    Usage: ``get_policy("learned", max_steps=2)`` or ``LearnedPolicy(config, parameters=load_parameters(p))``.
    """

    name = "learned"

    def __init__(
        self, config: PolicyConfig | None = None, *, parameters: LearnedParameters | None = None
    ) -> None:
        super().__init__(config)
        self._parameters = parameters if parameters is not None else packaged_parameters()

    @property
    def parameters(self) -> LearnedParameters:
        return self._parameters

    def q_values(self, state: SessionState, obs: Observation) -> dict[str, float]:
        """Q of each allowed action for a frame showing the face (``state`` holds it as its last view)."""
        moves_left = self._config.max_steps - state.moves
        return self._parameters.q_values(features(self._config, state, obs), moves_left=moves_left)

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        q = self.q_values(state, obs)
        best = max(q, key=lambda name: (q[name], name == STAY))
        if best == STAY:
            reason = Reason.MAX_STEPS if len(q) == 1 else Reason.LEARNED_STAY
            return self._finish(state, obs, reason)
        action = next(a for a in self._parameters.move_actions if a.name == best)
        return self._move(state, obs, yaw_change(action, state, obs, self._config.theta), Reason.LEARNED_MOVE)
