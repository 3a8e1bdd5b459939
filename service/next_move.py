"""One robot frame through the active policy: vision → observation → policy step → stored session.

The policy (:mod:`service.active`) is a pure state machine; this module does the I/O around it: decode,
detect, pick the session's target face, score it against the gallery, render and score exactly the
synthesized views the policy asks for, and persist the session with optimistic concurrency.
"""

from __future__ import annotations

import dataclasses
import secrets
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import SessionDone, Unprocessable
from service.active import (
    Decision,
    DetectedFace,
    Observation,
    Policy,
    PolicyConfig,
    SessionState,
    ViewScore,
    policy_from_config,
    select_target,
)
from service.config import Settings
from service.core import Core
from service.recognition import SCORED_PERSONS, Recognizer
from service.sessions import SessionRecord, SessionStore
from service.vision.pipeline import AnalyzedFace

__all__ = ["NextMoveRequest", "NextMoveResult", "NextMoveService", "calibrated_options", "session_defaults"]

# Candidate persons kept per view: enough for fusion across frames without bloating session state.
CANDIDATES_PER_VIEW = SCORED_PERSONS


def session_defaults(settings: Settings) -> dict[str, Any]:
    """The policy options a session gets unless its first frame says otherwise."""
    return {
        "theta": settings.theta_deg,
        "max_steps": settings.max_steps,
        "threshold_t": settings.threshold_t,
        "fusion": settings.fusion,
        "stop": settings.stop,
        "unknown_below": settings.unknown_below,
    }


def calibrated_options(recognizer: Recognizer) -> dict[str, Any]:
    """The options only the calibration sets (never a client): the operating point and the evidence
    fusion's constants. The evaluation harness uses the same two functions, so it runs what the
    service runs."""
    return {
        "min_confidence": recognizer.operating_point.min_confidence,
        "evidence_weight": recognizer.model.evidence_weight,
        "prior": recognizer.model.prior,
    }


@dataclass(frozen=True, slots=True, kw_only=True)
class NextMoveRequest:
    """A frame and what the robot reports about the move it was asked to make."""

    data: bytes
    media_type: str | None = None
    session_id: str | None = None
    moved_deg: float | None = None
    could_not_move: bool = False
    # First frame only: policy and its options (theta, max_steps, threshold_t, fusion, side, ...).
    policy: str | None = None
    options: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclass(frozen=True, slots=True, kw_only=True)
class NextMoveResult:
    session_id: str
    policy: str
    decision: Decision
    face: AnalyzedFace | None
    face_score: ViewScore | None
    faces_in_frame: int
    synth_reasons: dict[float, str]
    timings_ms: dict[str, float]


class NextMoveService:
    """Drive robot sessions.

    Usage::

        service = NextMoveService(core=core, sessions=MemorySessionStore(ttl_s=300))
        result = service.handle(NextMoveRequest(data=jpeg_bytes))
        result = service.handle(NextMoveRequest(data=next_jpeg, session_id=result.session_id, moved_deg=-15))
    """

    def __init__(self, *, core: Core, sessions: SessionStore) -> None:
        self.core = core
        self.sessions = sessions

    # -- session setup -----------------------------------------------------------------------------

    def _new_config(self, request: NextMoveRequest) -> tuple[str, PolicyConfig]:
        settings = self.core.settings
        base = session_defaults(settings)
        base.update({k: v for k, v in request.options.items() if v is not None})
        base.update(calibrated_options(self.core.recognizer))
        name = request.policy or settings.policy
        try:
            config = PolicyConfig.from_dict(base)
            policy_from_config(name, config)
        except (ValueError, TypeError, KeyError) as exc:
            raise Unprocessable(f"invalid policy settings: {exc}", detail={"policy": name, **base}) from exc
        return name, config

    def _load(self, request: NextMoveRequest) -> tuple[SessionRecord | None, Policy, SessionState]:
        if request.session_id is None:
            name, config = self._new_config(request)
            policy = policy_from_config(name, config)
            return None, policy, policy.start(seed=secrets.randbits(32))
        record = self.sessions.get(session_id=request.session_id)
        if request.policy is not None or request.options:
            raise Unprocessable("policy settings can only be given on a session's first frame")
        policy = policy_from_config(record.policy, PolicyConfig.from_dict(record.config))
        state = SessionState.from_dict(record.state)
        if state.done:
            raise SessionDone(
                f"session {record.id} has already answered; start a new session",
                detail={"last_decision": record.last_decision},
            )
        return record, policy, state

    # -- the step ----------------------------------------------------------------------------------

    def handle(self, request: NextMoveRequest) -> NextMoveResult:
        record, policy, state = self._load(request)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        image = self.core.decode(request.data, media_type=request.media_type)
        timings["decode"] = (time.perf_counter() - t0) * 1e3
        analysis = self.core.pipeline.analyze(image.pixels)
        timings.update(analysis.timings_ms)
        previous_embedding = (
            np.asarray(record.target_embedding, np.float32) if record and record.target_embedding else None
        )
        previous_box = tuple(record.target_box) if record and record.target_box else None
        index = select_target(
            [DetectedFace(box=f.detection.box, embedding=f.embedding) for f in analysis.faces],
            previous_embedding,
            previous_box,  # type: ignore[arg-type]
        )
        face = analysis.faces[index] if index is not None else None
        t1 = time.perf_counter()
        if face is None:
            observation = Observation.no_face(
                moved_deg=request.moved_deg, could_not_move=request.could_not_move
            )
        else:
            observation = Observation(
                real=self.core.recognizer.score_faces([face])[0],
                yaw=face.pose.yaw,
                moved_deg=request.moved_deg,
                could_not_move=request.could_not_move,
            )
        timings["search"] = (time.perf_counter() - t1) * 1e3
        synth_reasons: dict[float, str] = {}
        deltas = policy.views_needed(state, observation)
        if deltas and face is not None:
            t2 = time.perf_counter()
            views = self.core.synthesizer.render_many(image.pixels, face.detection.landmarks, deltas)
            timings["synthesize"] = (time.perf_counter() - t2) * 1e3
            t3 = time.perf_counter()
            # A view that cannot be rendered carries no evidence: FRC 0, so it never wins.
            scores: dict[float, ViewScore] = {d: ViewScore() for d in deltas}
            rendered = [(d, v) for d, v in zip(deltas, views, strict=True) if v.ok]
            synth_reasons = {
                d: v.reason or "cannot synthesize" for d, v in zip(deltas, views, strict=True) if not v.ok
            }
            if rendered:
                views_scored = self.core.recognizer.score_rendered(
                    face, [(v.image, v.landmarks) for _, v in rendered]
                )
                for (delta, _), score in zip(rendered, views_scored, strict=True):
                    scores[delta] = score
            observation = observation.with_synth(scores)
            timings["synth_score"] = (time.perf_counter() - t3) * 1e3
        new_state, decision = policy.step(state, observation)
        stored = SessionRecord(
            id=record.id if record else secrets.token_hex(16),
            policy=policy.name,
            config=policy.config.to_dict(),
            state=new_state.to_dict(),
            target_embedding=(
                face.embedding.astype(float).tolist()
                if face is not None
                else (record.target_embedding if record else None)
            ),
            target_box=list(face.detection.box)
            if face is not None
            else (record.target_box if record else None),
            last_decision=decision.to_dict(),
        )
        if record is None:
            saved = self.sessions.create(record=stored)
        else:
            saved = self.sessions.update(record=stored, expected_version=record.version)
        return NextMoveResult(
            session_id=saved.id,
            policy=policy.name,
            decision=decision,
            face=face,
            face_score=observation.real if face is not None else None,
            faces_in_frame=len(analysis.faces),
            synth_reasons=synth_reasons,
            timings_ms=timings,
        )
