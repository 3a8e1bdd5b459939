"""What every active policy shares: the driving loop and the messy-robot rules (:class:`Policy`).

The policies themselves: :mod:`~service.active.paper` (the paper's ``synthesis``),
:mod:`~service.active.baselines`, :mod:`~service.active.synthetic_answer`, :mod:`~service.active.learned`;
looked up by name in :mod:`~service.active.registry`.

Every policy is a pure state machine with the same surface::

    policy = get_policy("synthesis", theta=15, max_steps=2, threshold_t=0.5)
    state = policy.start()
    while True:
        obs = Observation(real=score(frame), yaw=pose(frame), moved_deg=reported)  # real frame only
        deltas = policy.views_needed(state, obs)        # Δs to synthesize from THIS frame
        obs = obs.with_synth({d: score(synthesize(frame, d)) for d in deltas})
        state, decision = policy.step(state, obs)
        if decision.done:
            break
        frame, reported = robot.move(decision.yaw_change_deg)   # or robot.go(decision.action)

Policies keep no session data: everything lives in the immutable :class:`SessionState`, so the same
policy object serves any number of concurrent sessions and a session can be stored between frames.

Messy robots, handled the same way by every policy:

* **Could not move** (``could_not_move`` or a reported ``moved_deg`` of 0; for a pitch move
  ``moved_pitch_deg`` of 0): the position is unchanged and no move is counted. The frame is still
  real evidence if it shows the face. If the policy left a fallback (``synthesis``/``combined`` at
  step 0 when the other synthesized side also beat the real frame; ``random`` at step 0; two-axis
  ``pose-steps``: the other axis when it is also off frontal) it asks for that move once
  (``try_other_side`` / ``try_other_axis``), else it finishes with ``cannot_move``. Mid-chain, a
  blocked move always finishes: going back only revisits seen views.
* **Moved a different angle**: ``moved_deg`` (``moved_pitch_deg``) is added to ``offset_deg``
  (``pitch_offset_deg``) instead of the asked value and the move counts; the next synthesized view
  is rendered θ further from the NEW frame, as in the paper, so the error does not accumulate in the
  policy's reasoning.
* **No face** in the frame: not recorded as a view. The policy answers ``stay`` /
  ``no_face_retry`` (send another frame from the same spot) up to ``no_face_retries`` times in a
  row, then finishes with ``no_face`` and the best evidence so far (identity None if there is none).
  A move reported with the faceless frame still counts.
* **Several faces**: the caller picks the target with :func:`service.active.target.select_target`
  (a None result is a "no face" frame for the policy).
* ``could_not_move`` / ``moved_deg`` when no move was asked (first frame, after ``stay``): not a
  refusal; a reported angle is added to ``offset_deg`` without counting a move.

Liveness (:mod:`service.active.liveness`): every answer carries the session's liveness. With
``liveness="required"`` a name needs a ``live`` decision: when a policy would finish naming someone while
the liveness is still undecided (no yaw move large enough), it asks one move of ``liveness_move`` degrees
instead (reason ``liveness_move``; towards frontal, the other side as fallback) and finishes on the next
frame showing the face (``liveness_checked``). An ``attack`` (or, when the robot could not move or the
frames are too far from frontal, ``undecided``) session names nobody.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import replace
from typing import ClassVar, Literal

from service.active.config import (
    PolicyConfig,
)
from service.active.direction import action_for, pitch_action_for
from service.active.fusion import Fused, fuse
from service.active.liveness import assess
from service.active.observation import Decision, Observation, Reason, ViewScore, delta_key
from service.active.state import RealView, SessionState

__all__ = ["Policy", "splitmix64", "towards_frontal"]


_Axis = Literal["yaw", "pitch"]
# A reported move smaller than this is no move (robots report small float noise when blocked).
_NO_MOVE_DEG = 1e-6


_MASK64 = 2**64 - 1


def splitmix64(x: int) -> tuple[int, int]:
    """One step of splitmix64: (next state, output). Tiny, portable and serialisable as one int,
    unlike ``random.Random`` whose state is a 625-word tuple."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x, z ^ (z >> 31)


def towards_frontal(yaw: float | None, theta: float) -> int | None:
    """Sign of the yaw change that makes the view more frontal; None when unknown or |yaw| < θ/2."""
    if yaw is None or abs(yaw) < theta / 2:
        return None
    return -1 if yaw > 0 else 1


class Policy(ABC):
    """Base of every policy: the bookkeeping shared by all (moves, offsets, messy robots, answers).

    Subclasses only say which views they need (``_views``) and what to do with a frame that shows
    the face (``_decide``). See the module docstring for the driving loop.

    Usage::

        policy = SynthesisPolicy(PolicyConfig(max_steps=4))
        state = policy.start()
        deltas = policy.views_needed(state, obs)      # (-15.0, 15.0) at step 0
    """

    name: ClassVar[str]
    #: True for the baselines whose answer may come from a synthesized view.
    synthetic_identity: ClassVar[bool] = False
    #: True for the policies that move in pitch when the robot declares ``axes="yaw,pitch"``.
    uses_pitch: ClassVar[bool] = False

    def __init__(self, config: PolicyConfig | None = None) -> None:
        self._config = config if config is not None else PolicyConfig()

    @property
    def config(self) -> PolicyConfig:
        return self._config

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._config!r})"

    def start(self, *, seed: int | None = None) -> SessionState:
        """A fresh session. ``seed`` overrides ``config.seed`` (give each evaluation query its own)."""
        chosen = self._config.seed if seed is None else seed
        return SessionState(policy=self.name, rng=chosen & _MASK64)

    def views_needed(self, state: SessionState, obs: Observation) -> tuple[float, ...]:
        """Yaw changes Δ to synthesize from ``obs``'s real frame before calling :meth:`step`.

        ``obs`` needs only its real-frame fields (``synth`` is ignored): knowing the real FRC lets
        the policy skip renders whose result could not change its answer.
        """
        state, blocked = self._account(state, obs)
        # The frame after a liveness move ends the session whatever it shows: nothing to render.
        if blocked is not None or not obs.face_found or state.liveness_probe:
            return ()
        return tuple(delta_key(d) for d in self._views(state, obs))

    def step(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        """Consume one observation; returns the next state and the answer for the robot.

        Raises ValueError if ``state`` belongs to another policy or is done, or if ``obs.synth``
        lacks a view :meth:`views_needed` asked for.
        """
        state, blocked = self._account(state, obs)
        if blocked is not None:
            return self._on_blocked(state, obs, blocked)
        if not obs.face_found:
            return self._on_no_face(state, obs)
        needed = () if state.liveness_probe else tuple(delta_key(d) for d in self._views(state, obs))
        missing = [d for d in needed if d not in obs.synth]
        if missing:
            raise ValueError(f"observation lacks synthesized views for Δ = {missing} (see views_needed)")
        state = self._record(state, obs)
        settled = None if state.liveness_probe else self._settled(state)
        if state.liveness_probe:
            state, decision = self._finish(state, obs, Reason.LIVENESS_CHECKED)
        elif settled is not None:
            state, decision = self._finish(state, obs, settled)
        else:
            state, decision = self._decide(state, obs)
        if decision.done and self._needs_liveness_move(state, decision):
            state, decision = self._liveness_move(state, obs)
        synth_frc = tuple((d, obs.synth[d].frc) for d in sorted(needed))
        return state, replace(decision, synth_frc=synth_frc)

    # --- what subclasses define -------------------------------------------------------------------

    def _views(self, state: SessionState, obs: Observation) -> Sequence[float]:
        """Δs needed to decide on ``obs`` (``state`` already accounts for the reported move)."""
        return ()

    @abstractmethod
    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        """Answer a frame showing the face; ``state`` already holds it as its last view."""

    # --- shared machinery --------------------------------------------------------------------------

    def _fused(self, views: Sequence[ViewScore]) -> Fused | None:
        cfg = self._config
        return fuse(views, cfg.fusion, evidence_weight=cfg.evidence_weight, prior=cfg.prior)

    def _settled(self, state: SessionState) -> Reason | None:
        """``stop="settled"``: CONFIDENT when the session names someone, SETTLED_UNKNOWN when it
        confidently names nobody; None while a move may still change the answer (or with max_steps 0,
        where there is nothing to decide)."""
        cfg = self._config
        if cfg.stop != "settled" or cfg.max_steps == 0 or self.synthetic_identity:
            return None
        fused = self._fused([v.score for v in state.views])
        if fused is None:
            return None
        if fused.frc > 0.0 and fused.confidence >= cfg.naming_point(_pooled(state)):
            return Reason.CONFIDENT
        # "Nobody" only on strong evidence against the best person (its likelihood ratio), not on a low
        # posterior: in a large gallery even a weak view has a low posterior, and a weak view asks for
        # a move.
        if fused.evidence < math.log(max(cfg.unknown_below, 1e-300)):
            return Reason.SETTLED_UNKNOWN
        return None

    def _needs_liveness_move(self, state: SessionState, decision: Decision) -> bool:
        """A name is about to be given in a session that requires liveness but cannot tell yet."""
        return (
            self._config.liveness_required
            and not state.liveness_probe
            and decision.identified
            and decision.liveness.decision == "undecided"
        )

    def _liveness_move(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        """Reopen a finished session for one move of ``liveness_move``, towards frontal (it keeps both
        frames near frontal, where the landmarks measure liveness, for any start within
        ``liveness_move`` of frontal; without a pose: towards the image's right); the other side is the
        fallback."""
        size = self._config.liveness_move
        side = -1 if obs.yaw is not None and obs.yaw > 0 else 1
        state = replace(state, done=False, liveness_probe=True)
        return self._move(state, obs, side * size, Reason.LIVENESS_MOVE, fallback=-side * size)

    def _account(self, state: SessionState, obs: Observation) -> tuple[SessionState, _Axis | None]:
        """Apply the robot's report to ``state``; also returns the axis of the asked move if it was
        refused (None: not refused, or nothing asked)."""
        if state.policy != self.name:
            raise ValueError(f"state belongs to policy {state.policy!r}, not {self.name!r}")
        if state.done:
            raise ValueError("the session is already done; start a new one")
        offset, pitch_offset = state.offset_deg, state.pitch_offset_deg
        moves, pitch_moves = state.moves, state.pitch_moves
        blocked: _Axis | None = None
        yaw_report, pitch_report = obs.moved_deg, obs.moved_pitch_deg
        if state.pending_deg is not None:
            moved = state.pending_deg if yaw_report is None else yaw_report
            if obs.could_not_move or abs(moved) < _NO_MOVE_DEG:
                blocked = "yaw"
            else:
                offset, moves = offset + moved, moves + 1
            yaw_report = None
        elif state.pending_pitch_deg is not None:
            moved = state.pending_pitch_deg if pitch_report is None else pitch_report
            if obs.could_not_move or abs(moved) < _NO_MOVE_DEG:
                blocked = "pitch"
            else:
                pitch_offset, moves, pitch_moves = pitch_offset + moved, moves + 1, pitch_moves + 1
            pitch_report = None
        # Unasked motion (the robot was nudged, or reported the other axis): not a policy move, but
        # track where we are.
        if yaw_report is not None:
            offset += yaw_report
        if pitch_report is not None:
            pitch_offset += pitch_report
        return (
            replace(
                state,
                frames=state.frames + 1,
                offset_deg=offset,
                moves=moves,
                pending_deg=None,
                # The fallback belongs to the move just asked; it is only usable if that was refused.
                fallback_deg=state.fallback_deg if blocked is not None else None,
                pitch_offset_deg=pitch_offset,
                pitch_moves=pitch_moves,
                pending_pitch_deg=None,
                fallback_pitch_deg=state.fallback_pitch_deg if blocked is not None else None,
            ),
            blocked,
        )

    def _record(self, state: SessionState, obs: Observation) -> SessionState:
        view = RealView(
            score=obs.real,
            yaw=obs.yaw,
            offset_deg=state.offset_deg,
            pitch=obs.pitch,
            pitch_offset_deg=state.pitch_offset_deg,
            landmarks=obs.landmarks,
        )
        return replace(state, views=(*state.views, view), no_face_streak=0)

    def _on_blocked(
        self, state: SessionState, obs: Observation, axis: _Axis
    ) -> tuple[SessionState, Decision]:
        if obs.face_found:
            state = self._record(state, obs)
        # The fallback move is asked without a fallback of its own (_move clears both).
        if state.fallback_deg is not None:
            reason = Reason.TRY_OTHER_SIDE if axis == "yaw" else Reason.TRY_OTHER_AXIS
            return self._move(state, obs, state.fallback_deg, reason)
        if state.fallback_pitch_deg is not None:
            return self._move(state, obs, state.fallback_pitch_deg, Reason.TRY_OTHER_AXIS, axis="pitch")
        return self._finish(state, obs, Reason.CANNOT_MOVE)

    def _on_no_face(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        state = replace(state, no_face_streak=state.no_face_streak + 1)
        if state.no_face_streak <= self._config.no_face_retries:
            return state, self._answer(state, obs, Reason.NO_FACE_RETRY, done=False)
        return self._finish(state, obs, Reason.NO_FACE)

    def _move(
        self,
        state: SessionState,
        obs: Observation,
        delta: float,
        reason: Reason,
        *,
        axis: _Axis = "yaw",
        fallback: float | None = None,
        fallback_pitch: float | None = None,
    ) -> tuple[SessionState, Decision]:
        """Ask a move of ``delta`` on ``axis``; ``fallback`` / ``fallback_pitch`` is the yaw / pitch move
        to try if it is refused. ``direction`` is the yaw chain's: a pitch move leaves it as it is."""
        state = replace(state, fallback_deg=fallback, fallback_pitch_deg=fallback_pitch)
        if axis == "pitch":
            state = replace(state, pending_pitch_deg=delta)
            return state, self._answer(state, obs, reason, done=False, pitch_delta=delta)
        state = replace(state, pending_deg=delta, direction=1 if delta > 0 else -1)
        return state, self._answer(state, obs, reason, done=False, delta=delta)

    def _finish(
        self,
        state: SessionState,
        obs: Observation,
        reason: Reason,
        *,
        evidence: tuple[Fused | None, int | None, bool] | None = None,
    ) -> tuple[SessionState, Decision]:
        state = replace(
            state,
            done=True,
            pending_deg=None,
            fallback_deg=None,
            pending_pitch_deg=None,
            fallback_pitch_deg=None,
        )
        return state, self._answer(state, obs, reason, done=True, evidence=evidence)

    def _answer(
        self,
        state: SessionState,
        obs: Observation,
        reason: Reason,
        *,
        done: bool,
        delta: float = 0.0,
        pitch_delta: float = 0.0,
        evidence: tuple[Fused | None, int | None, bool] | None = None,
    ) -> Decision:
        if evidence is None:
            fused = self._fused([v.score for v in state.views])
            evidence = (fused, fused.view if fused else None, False)
        fused, best_view, from_synthetic = evidence
        return Decision(
            action=action_for(delta) if delta else pitch_action_for(pitch_delta),
            yaw_change_deg=delta,
            pitch_change_deg=pitch_delta,
            total_pitch_change_deg=state.pitch_offset_deg,
            done=done,
            reason=reason,
            identity=fused.identity if fused else None,
            frc=fused.frc if fused else 0.0,
            distance=fused.distance if fused else None,
            step=state.moves,
            real_frc=obs.real.frc if obs.face_found else None,
            best_view=best_view,
            from_synthetic=from_synthetic,
            total_yaw_change_deg=state.offset_deg,
            confidence=fused.confidence if fused else 0.0,
            min_confidence=self._config.naming_point(_pooled(state)),
            candidates=fused.ranking if fused else (),
            liveness=assess(state.views, threshold=self._config.liveness_threshold),
            liveness_required=self._config.liveness_required,
        )

    def _frc_confident(self, obs: Observation) -> bool:
        """The paper's stop rule (real FRC > t); with ``stop="settled"`` the calibrated rule replaces it."""
        return self._config.stop == "paper" and obs.real.frc > self._config.threshold_t

    def _synth_frc(self, obs: Observation, delta: float) -> float:
        return obs.synth[delta_key(delta)].frc


def _pooled(state: SessionState) -> int:
    """Real views the session's answer pools (a view without candidates adds no evidence)."""
    return sum(1 for v in state.views if v.score.candidates)
