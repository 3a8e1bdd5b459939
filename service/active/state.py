"""The immutable, JSON-serialisable state of one active-recognition session."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from service.active.liveness import Landmarks, check_landmarks
from service.active.observation import ViewScore

__all__ = ["STATE_VERSION", "RealView", "SessionState"]

# Bump when the dict layout changes, so a session store never feeds an old layout to new code.
# 2 added the pitch axis (issue 15); a version-1 dict (yaw only) still reads, its pitch fields at rest.
# 3 added the views' landmarks and the liveness probe (issue 22); a version-1/2 view has no landmarks,
# so such a session's liveness stays undecided.
STATE_VERSION = 3
_READABLE_VERSIONS = (1, 2, STATE_VERSION)


@dataclass(frozen=True, slots=True)
class RealView:
    """A real frame in which the target face was found: its scores, estimated yaw and pitch, and where
    it was taken (``offset_deg`` / ``pitch_offset_deg``: observed-yaw / -pitch change since the
    session's first frame). ``landmarks`` are the face's 5 detector landmarks in that frame
    (:data:`service.active.liveness.Landmarks`; None when unknown), which the liveness check compares
    across frames.

    Usage: ``state.views[decision.best_view].offset_deg`` is where the answering photo was taken.
    """

    score: ViewScore
    yaw: float | None
    offset_deg: float
    pitch: float | None = None
    pitch_offset_deg: float = 0.0
    landmarks: Landmarks | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionState:
    """Everything a policy remembers between two frames. Create it with :meth:`Policy.start`.

    A session store persists it with ``to_dict()`` (plain JSON types only) and restores it with
    ``from_dict()``; the policy never keeps session data itself.

    Attributes:
        policy: name of the policy that owns it (a policy refuses another policy's state).
        views: the real frames with a face seen so far, oldest first.
        moves: moves the robot has made (reported or assumed), not counting refused ones; both axes.
        pitch_moves: how many of ``moves`` were pitch moves.
        direction: sign of the yaw change of the current chain of moves (-1, +1; 0 before any).
        offset_deg: observed-yaw change made since the first frame (sum of the moves made).
        pending_deg: the yaw change asked in the last answer, awaiting the robot's report.
        fallback_deg: the move to try if ``pending_deg`` turns out impossible (None: give up).
        pitch_offset_deg, pending_pitch_deg, fallback_pitch_deg: the pitch twins of the three above
            (at most one of ``pending_deg`` / ``pending_pitch_deg`` is set: one axis per answer; a
            fallback may be on either axis).
        no_face_streak: consecutive frames without the target face.
        frames: observations consumed.
        rng: ``random`` policy's generator state (splitmix64), so a replay draws the same sides.
        done: the session is over.
        liveness_probe: a move was asked only to check liveness (``liveness="required"``); the next frame
            showing the face ends the session.

    Usage::

        state = policy.start()
        stored = json.dumps(state.to_dict())
        state = SessionState.from_dict(json.loads(stored))
    """

    policy: str
    views: tuple[RealView, ...] = ()
    moves: int = 0
    direction: int = 0
    offset_deg: float = 0.0
    pending_deg: float | None = None
    fallback_deg: float | None = None
    no_face_streak: int = 0
    frames: int = 0
    rng: int = 0
    done: bool = False
    pitch_moves: int = 0
    pitch_offset_deg: float = 0.0
    pending_pitch_deg: float | None = None
    fallback_pitch_deg: float | None = None
    liveness_probe: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": STATE_VERSION,
            "policy": self.policy,
            "views": [
                {
                    "yaw": v.yaw,
                    "offset_deg": v.offset_deg,
                    "pitch": v.pitch,
                    "pitch_offset_deg": v.pitch_offset_deg,
                    "landmarks": [list(p) for p in v.landmarks] if v.landmarks is not None else None,
                    **v.score.to_dict(),
                }
                for v in self.views
            ],
            "moves": self.moves,
            "direction": self.direction,
            "offset_deg": self.offset_deg,
            "pending_deg": self.pending_deg,
            "fallback_deg": self.fallback_deg,
            "no_face_streak": self.no_face_streak,
            "frames": self.frames,
            "rng": self.rng,
            "done": self.done,
            "pitch_moves": self.pitch_moves,
            "pitch_offset_deg": self.pitch_offset_deg,
            "pending_pitch_deg": self.pending_pitch_deg,
            "fallback_pitch_deg": self.fallback_pitch_deg,
            "liveness_probe": self.liveness_probe,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SessionState:
        """Restore a state (this layout or version 1's or 2's); raises ValueError on a foreign version or a
        malformed dict."""
        version = data.get("version")
        if version not in _READABLE_VERSIONS:
            raise ValueError(
                f"session state version {version!r} is not one of {', '.join(map(str, _READABLE_VERSIONS))}"
            )
        # Version 1 had no pitch fields: such a session never moved in pitch.
        pitch = data if version != 1 else _PITCH_AT_REST
        current = version == STATE_VERSION
        try:
            views = tuple(
                RealView(
                    score=ViewScore.from_dict(v),
                    yaw=_opt_float(v["yaw"]),
                    offset_deg=float(v["offset_deg"]),
                    pitch=_opt_float(v["pitch"]) if version != 1 else None,
                    pitch_offset_deg=float(v["pitch_offset_deg"]) if version != 1 else 0.0,
                    landmarks=_opt_landmarks(v["landmarks"]) if current else None,
                )
                for v in data["views"]
            )
            state = cls(
                policy=str(data["policy"]),
                views=views,
                moves=int(data["moves"]),
                direction=int(data["direction"]),
                offset_deg=float(data["offset_deg"]),
                pending_deg=_opt_float(data["pending_deg"]),
                fallback_deg=_opt_float(data["fallback_deg"]),
                no_face_streak=int(data["no_face_streak"]),
                frames=int(data["frames"]),
                rng=int(data["rng"]),
                done=_bool(data["done"]),
                pitch_moves=int(pitch["pitch_moves"]),
                pitch_offset_deg=float(pitch["pitch_offset_deg"]),
                pending_pitch_deg=_opt_float(pitch["pending_pitch_deg"]),
                fallback_pitch_deg=_opt_float(pitch["fallback_pitch_deg"]),
                liveness_probe=_bool(data["liveness_probe"]) if current else False,
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed session state: {exc!r}") from exc
        if state.direction not in (-1, 0, 1) or state.moves < 0 or not math.isfinite(state.offset_deg):
            raise ValueError("malformed session state: direction, moves or offset out of range")
        if not 0 <= state.pitch_moves <= state.moves or not math.isfinite(state.pitch_offset_deg):
            raise ValueError("malformed session state: pitch moves or pitch offset out of range")
        if state.pending_deg is not None and state.pending_pitch_deg is not None:
            raise ValueError("malformed session state: a move pending on both axes")
        return state


_PITCH_AT_REST: Mapping[str, Any] = MappingProxyType(
    {"pitch_moves": 0, "pitch_offset_deg": 0.0, "pending_pitch_deg": None, "fallback_pitch_deg": None}
)


def _opt_float(value: Any) -> float | None:
    return None if value is None else float(value)


def _opt_landmarks(value: Any) -> Landmarks | None:
    return None if value is None else check_landmarks(value)


def _bool(value: Any) -> bool:
    # bool("false") is True: refuse anything but a real JSON boolean.
    if not isinstance(value, bool):
        raise TypeError(f"expected a boolean, got {value!r}")
    return value
