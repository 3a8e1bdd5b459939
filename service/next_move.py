"""One robot frame through the active policy: vision → observation → policy step → stored session.

The policy (:mod:`service.active`) is a pure state machine; this module does the I/O around it: decode,
detect, pick the session's target face, score it against the gallery, render and score exactly the
synthesized views the policy asks for, and persist the session with optimistic concurrency.
"""

from __future__ import annotations

import dataclasses
import secrets
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import FrameOutOfOrder, SessionDone, SessionSettingsConflict, Unprocessable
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
from service.sessions import REPLAY_WINDOW, SessionRecord, SessionStore, owned
from service.vision.pipeline import AnalyzedFace

__all__ = [
    "NextMoveOutcome",
    "NextMoveRequest",
    "NextMoveResult",
    "NextMoveService",
    "calibrated_options",
    "public_decision",
    "session_defaults",
]


def public_decision(decision: Mapping[str, Any]) -> dict[str, Any]:
    """A decision (``Decision.to_dict``) as the API may show it: ``identity`` only when it is named.

    The policy's ``identity`` is the most likely person even for a stranger (``recognized`` false);
    ``/v1/next-move`` answers ``identity: null`` then, and a session's ``last_decision`` (which a robot
    reads after a failover as "the answer to my frame") must not name anyone that answer did not.
    """
    public = dict(decision)
    if not public.get("recognized"):
        public["identity"] = None
    return public


# Candidate persons kept per view: enough for fusion across frames without bloating session state.
CANDIDATES_PER_VIEW = SCORED_PERSONS


def session_defaults(settings: Settings) -> dict[str, Any]:
    """The policy options a session gets unless its first frame says otherwise."""
    return {
        "theta": settings.theta_deg,
        "pitch_theta": settings.pitch_theta_deg,
        "max_steps": settings.max_steps,
        "threshold_t": settings.threshold_t,
        "fusion": settings.fusion,
        "stop": settings.stop,
        "unknown_below": settings.unknown_below,
        "liveness": settings.liveness,
        "liveness_threshold": settings.liveness_threshold,
        "liveness_move": settings.liveness_move_deg,
    }


def calibrated_options(recognizer: Recognizer) -> dict[str, Any]:
    """The options only the calibration sets (never a client): the operating point and the evidence
    fusion's constants. The evaluation harness uses the same two functions, so it runs what the
    service runs."""
    return {
        "min_confidence": recognizer.operating_point.min_confidence,
        "session_min_confidence": recognizer.operating_point.session_min_confidence,
        "evidence_weight": recognizer.model.evidence_weight,
        "prior": recognizer.person_prior(),
    }


@dataclass(frozen=True, slots=True, kw_only=True)
class NextMoveRequest:
    """A frame and what the robot reports about the move it was asked to make."""

    data: bytes
    media_type: str | None = None
    session_id: str | None = None
    moved_deg: float | None = None
    moved_pitch_deg: float | None = None
    could_not_move: bool = False
    # The n-th frame of a session carries seq=n (first frame 1): a retried frame is answered again
    # instead of applied twice. None: no replay protection (the frame is applied).
    seq: int | None = None
    # Key id of the caller: a new session belongs to it, an existing one must.
    owner: str = "anonymous"
    # Set by the first frame: policy and its options (theta, max_steps, threshold_t, fusion, side, axes,
    # ...); a later frame may repeat them (checked against the session) or omit them.
    policy: str | None = None
    options: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclass(frozen=True, slots=True, kw_only=True)
class NextMoveResult:
    session_id: str
    seq: int
    policy: str
    decision: Decision
    face: AnalyzedFace | None
    face_score: ViewScore | None
    faces_in_frame: int
    synth_reasons: dict[float, str]
    timings_ms: dict[str, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class NextMoveOutcome:
    """The answer to send (``reply``, JSON-ready) and the result behind it; ``result`` is ``None`` when
    the frame was already applied and ``reply`` is its stored answer, replayed."""

    reply: dict[str, Any]
    result: NextMoveResult | None

    @property
    def replayed(self) -> bool:
        return self.result is None


#: Builds the JSON answer to a frame; it is stored with the session, so a retry gets the same bytes.
Render = Callable[[NextMoveResult], dict[str, Any]]


def _check_same_settings(request: NextMoveRequest, record: SessionRecord) -> None:
    """A later frame may repeat the settings its session's first frame fixed (a client that sends its
    options with every frame), never change them: a session runs one policy from start to end."""
    given = dict(request.options)
    if request.policy is not None:
        given["policy"] = request.policy
    fixed = {**record.config, "policy": record.policy}
    differ = {
        name: {"given": value, "session": fixed.get(name)}
        for name, value in given.items()
        if fixed.get(name) != value
    }
    if differ:
        raise SessionSettingsConflict(
            f"session {record.id} was started with other settings ({', '.join(sorted(differ))}); "
            "they are fixed by its first frame: omit them or start a new session",
            detail={"settings": differ},
        )


class NextMoveService:
    """Drive robot sessions.

    Usage::

        service = NextMoveService(core=core, sessions=MemorySessionStore(ttl_s=300))
        first = service.handle(NextMoveRequest(data=jpeg_bytes, seq=1), render=to_json)
        sid = first.reply["session_id"]
        move = NextMoveRequest(data=next_jpeg, session_id=sid, seq=2, moved_deg=-15)
        second = service.handle(move, render=to_json)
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
            if request.seq is not None and request.seq != 1:
                raise FrameOutOfOrder(
                    f"a session's first frame is seq 1, got {request.seq}", detail={"applied": 0}
                )
            # Nothing was asked yet, so a reported move is a client bug; counted, it would show up in
            # the session's totals (a first frame with moved_deg=90 answered total_yaw_change_deg=90).
            reported = [
                name for name in ("moved_deg", "moved_pitch_deg") if getattr(request, name) is not None
            ]
            if reported:
                raise Unprocessable(
                    f"a session's first frame reports no move, but {' and '.join(reported)} was given",
                    detail={"fields": reported},
                )
            name, config = self._new_config(request)
            policy = policy_from_config(name, config)
            return None, policy, policy.start(seed=secrets.randbits(32))
        record = owned(self.sessions.get(session_id=request.session_id), key_id=request.owner)
        _check_same_settings(request, record)
        policy = policy_from_config(record.policy, PolicyConfig.from_dict(record.config))
        state = SessionState.from_dict(record.state)
        if state.done:
            raise SessionDone(
                f"session {record.id} has already answered; start a new session",
                detail={
                    "last_decision": public_decision(record.last_decision) if record.last_decision else None
                },
            )
        return record, policy, state

    # -- the step ----------------------------------------------------------------------------------

    def _replay(self, request: NextMoveRequest) -> dict[str, Any] | None:
        """The stored answer when ``request.seq`` names a frame already applied; ``None`` to apply it."""
        if request.session_id is None or request.seq is None:
            return None
        record = owned(self.sessions.get(session_id=request.session_id), key_id=request.owner)
        if request.seq > record.seq + 1:
            raise FrameOutOfOrder(
                f"frame seq {request.seq} skips frames: this session has applied {record.seq}",
                detail={"applied": record.seq},
            )
        if request.seq <= record.seq:
            reply = record.replies.get(str(request.seq))
            if reply is None:
                raise FrameOutOfOrder(
                    f"frame seq {request.seq} was applied long ago; only the last {REPLAY_WINDOW} are kept",
                    detail={"applied": record.seq},
                )
            return reply
        return None

    def handle(self, request: NextMoveRequest, *, render: Render) -> NextMoveOutcome:
        """Apply one frame, or answer a retried one again (see :class:`NextMoveRequest`'s ``seq``)."""
        replay = self._replay(request)
        if replay is not None:
            return NextMoveOutcome(reply=replay, result=None)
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
        # A yaw-only session never asks a pitch move and answers exactly as before the pitch axis: a
        # pitch report is ignored (documented on the field). Ignored, not refused, because whether it
        # applies depends on the session, which the request's schema cannot know.
        moved_pitch = request.moved_pitch_deg if policy.config.moves_pitch else None
        t1 = time.perf_counter()
        if face is None:
            observation = Observation.no_face(
                moved_deg=request.moved_deg,
                could_not_move=request.could_not_move,
                moved_pitch_deg=moved_pitch,
            )
        else:
            observation = Observation(
                real=self.core.recognizer.score_faces([face])[0],
                yaw=face.pose.yaw,
                pitch=face.pose.pitch,
                moved_deg=request.moved_deg,
                could_not_move=request.could_not_move,
                moved_pitch_deg=moved_pitch,
                landmarks=tuple((float(x), float(y)) for x, y in face.detection.landmarks),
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
        session_id = record.id if record else secrets.token_hex(16)
        seq = (record.seq if record else 0) + 1
        result = NextMoveResult(
            session_id=session_id,
            seq=seq,
            policy=policy.name,
            decision=decision,
            face=face,
            face_score=observation.real if face is not None else None,
            faces_in_frame=len(analysis.faces),
            synth_reasons=synth_reasons,
            timings_ms=timings,
        )
        reply = render(result)
        # The answer is written with the state it belongs to, in one store write, so a frame is never
        # applied without its answer being replayable (and never replayable without being applied).
        replies = dict(record.replies) if record else {}
        replies[str(seq)] = reply
        for old in [k for k in replies if int(k) <= seq - REPLAY_WINDOW]:
            del replies[old]
        stored = SessionRecord(
            id=session_id,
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
            frame_embeddings=[
                *(record.frame_embeddings if record else []),
                *([face.embedding.astype(float).tolist()] if face is not None else []),
            ],
            last_decision=public_decision(decision.to_dict()),
            owner=record.owner if record else request.owner,
            seq=seq,
            replies=replies,
        )
        if record is None:
            self.sessions.create(record=stored)
        else:
            self.sessions.update(record=stored, expected_version=record.version)
        return NextMoveOutcome(reply=reply, result=result)
