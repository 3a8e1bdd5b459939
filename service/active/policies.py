"""The active policies (paper's ``synthesis`` and the baselines) and their registry.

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
from collections.abc import Mapping, Sequence
from dataclasses import replace
from types import MappingProxyType
from typing import ClassVar, Literal

from service.active.config import (
    DEFAULT_MAX_STEPS,
    DEFAULT_PITCH_THETA,
    DEFAULT_THETA,
    DEFAULT_THRESHOLD_T,
    Axes,
    Fusion,
    PolicyConfig,
    Side,
    Stop,
)
from service.active.direction import action_for, pitch_action_for
from service.active.fusion import Fused, fuse
from service.active.learned import STAY, LearnedParameters, features, packaged_parameters, yaw_change
from service.active.liveness import assess
from service.active.observation import Decision, Observation, Reason, ViewScore, delta_key
from service.active.state import RealView, SessionState

__all__ = [
    "POLICIES",
    "FrontalJumpPolicy",
    "LearnedPolicy",
    "Policy",
    "PolicyName",
    "PoseStepsPolicy",
    "RandomPolicy",
    "StaticPolicy",
    "StaticSyntheticPolicy",
    "SynthesisPolicy",
    "SyntheticFrontalPolicy",
    "get_policy",
    "policy_from_config",
    "policy_names",
]

_MASK64 = 2**64 - 1
_Axis = Literal["yaw", "pitch"]
# A reported move smaller than this is no move (robots report small float noise when blocked).
_NO_MOVE_DEG = 1e-6


def _splitmix64(x: int) -> tuple[int, int]:
    """One step of splitmix64: (next state, output). Tiny, portable and serialisable as one int,
    unlike ``random.Random`` whose state is a 625-word tuple."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x, z ^ (z >> 31)


def _towards_frontal(yaw: float | None, theta: float) -> int | None:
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


class StaticPolicy(Policy):
    """Baseline: recognise the first real frame only, never move.

    Usage: ``get_policy("static")``; one :meth:`step` answers with reason ``static``.
    """

    name = "static"

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        return self._finish(state, obs, Reason.STATIC)


class SynthesisPolicy(Policy):
    """The paper's policy: move where a synthesized view says recognition gets better.

    Step 0: compare the real frame's FRC with views synthesized at Δ = -θ and +θ. If the real
    frame is at least as good as both (argmax is the real frame; ties keep it) → done
    (``real_best``); else move θ towards the better side. When both sides tie, the side towards the
    estimated frontal view wins, and without a pose Δ = -θ (an arbitrary but fixed choice).

    After each move: the new real FRC > t → ``confident``; N moves made → ``max_steps``; else a view
    synthesized θ further in the same direction from the new frame: its FRC < the real FRC →
    ``synth_not_better``, otherwise move again (``synth_better``).

    Options: ``side`` (how step 0 picks the side), ``early_stop`` (stop at step 0 when the real
    FRC > t) and ``fusion``; see :class:`PolicyConfig`.

    Usage::

        policy = get_policy("synthesis", theta=15, max_steps=4, side="combined")
    """

    name = "synthesis"

    def _views(self, state: SessionState, obs: Observation) -> Sequence[float]:
        cfg, theta = self._config, self._config.theta
        if state.moves == 0:
            if cfg.max_steps == 0 or (cfg.early_stop and self._frc_confident(obs)):
                return ()
            if cfg.side == "pose":
                side = _towards_frontal(obs.yaw, theta)
                return () if side is None else (side * theta,)
            return (-theta, theta)
        if self._frc_confident(obs) or state.moves >= cfg.max_steps:
            return ()
        return (state.direction * theta,)

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        cfg, theta, real = self._config, self._config.theta, obs.real.frc
        if state.moves > 0:
            if self._frc_confident(obs):
                return self._finish(state, obs, Reason.CONFIDENT)
            if state.moves >= cfg.max_steps:
                return self._finish(state, obs, Reason.MAX_STEPS)
            delta = state.direction * theta
            if self._synth_frc(obs, delta) < real:
                return self._finish(state, obs, Reason.SYNTH_NOT_BETTER)
            return self._move(state, obs, delta, Reason.SYNTH_BETTER)

        if cfg.max_steps == 0:
            return self._finish(state, obs, Reason.MAX_STEPS)
        if cfg.early_stop and self._frc_confident(obs):
            return self._finish(state, obs, Reason.CONFIDENT)
        frontal = _towards_frontal(obs.yaw, theta)
        if cfg.side == "pose":
            if frontal is None:
                return self._finish(state, obs, Reason.NO_POSE if obs.yaw is None else Reason.NEAR_FRONTAL)
            if self._synth_frc(obs, frontal * theta) > real:
                return self._move(state, obs, frontal * theta, Reason.SYNTH_BETTER)
            return self._finish(state, obs, Reason.REAL_BEST)

        synth = {side: self._synth_frc(obs, side * theta) for side in (-1, 1)}
        better = [side for side in (-1, 1) if synth[side] > real]
        if not better:
            return self._finish(state, obs, Reason.REAL_BEST)
        if len(better) == 1:
            side = better[0]
        elif cfg.side == "combined" and frontal is not None:
            # Both sides look better: synthesized FRC differences are noisy, the frontal prior is not.
            side = frontal
        elif synth[-1] != synth[1]:
            side = -1 if synth[-1] > synth[1] else 1
        else:
            side = frontal if frontal is not None else (1 if obs.yaw is not None and obs.yaw < 0 else -1)
        fallback = -side * theta if -side in better else None
        return self._move(state, obs, side * theta, Reason.SYNTH_BETTER, fallback=fallback)


class RandomPolicy(Policy):
    """Baseline: a random side, then exactly N moves of θ that way; identity from the best real frame.

    The side is drawn from a splitmix64 generator kept in the state (``start(seed=...)``), so a
    session replays identically. If the first move is refused the other side is tried once.

    Usage: ``get_policy("random", max_steps=2).start(seed=query_index)``.
    """

    name = "random"

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        theta = self._config.theta
        if state.moves >= self._config.max_steps:
            return self._finish(state, obs, Reason.MAX_STEPS)
        if state.direction == 0:
            rng, value = _splitmix64(state.rng)
            side = 1 if value >> 63 else -1
            state = replace(state, rng=rng)
            return self._move(state, obs, side * theta, Reason.RANDOM_MOVE, fallback=-side * theta)
        return self._move(state, obs, state.direction * theta, Reason.RANDOM_MOVE)


class FrontalJumpPolicy(Policy):
    """Baseline: one move by the estimated -yaw, rounded to a multiple of θ, capped at N·θ.

    Rounding is half away from zero (yaw 22.5 with θ = 15 → 2θ), |yaw| < θ/2 → no move
    (``near_frontal``). After the move the session ends (``jumped``).

    Usage: ``get_policy("frontal-jump", theta=15, max_steps=2)``: yaw +40 → Δ = -30 ("right").
    """

    name = "frontal-jump"

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        if state.moves > 0:
            return self._finish(state, obs, Reason.JUMPED)
        cfg = self._config
        if cfg.max_steps == 0:
            return self._finish(state, obs, Reason.MAX_STEPS)
        if obs.yaw is None:
            return self._finish(state, obs, Reason.NO_POSE)
        # Capped before the floor: a yaw/θ beyond float range must not reach math.floor (OverflowError).
        multiples = math.floor(min(abs(obs.yaw) / cfg.theta + 0.5, cfg.max_steps))
        if multiples == 0:
            return self._finish(state, obs, Reason.NEAR_FRONTAL)
        delta = -math.copysign(multiples * cfg.theta, obs.yaw)
        return self._move(state, obs, delta, Reason.JUMP)


class PoseStepsPolicy(Policy):
    """Baseline: steps of θ towards the estimated frontal view, re-estimating the pose each frame.

    Stops on the first of: real FRC > t (``confident``), no pose (``no_pose``), |yaw| < θ/2
    (``near_frontal``), N moves (``max_steps``).

    With ``axes="yaw,pitch"`` it also steps θp in pitch towards frontal (``pitch_step``), one axis per
    answer: the axis further from frontal in units of its own dead zone (θ/2, θp/2) moves first, yaw
    on a tie, and the other axis is the fallback if the robot cannot make that move
    (``try_other_axis``). ``near_frontal`` then needs both axes within their dead zones; a missing
    pitch estimate just leaves pitch alone. With ``axes="yaw"`` every answer is today's.

    Usage: ``get_policy("pose-steps", theta=15, max_steps=4)``;
    ``get_policy("pose-steps", axes="yaw,pitch", pitch_theta=20)``.
    """

    name = "pose-steps"
    uses_pitch = True

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        cfg = self._config
        if self._frc_confident(obs):
            return self._finish(state, obs, Reason.CONFIDENT)
        side = _towards_frontal(obs.yaw, cfg.theta)
        pitch_side = _towards_frontal(obs.pitch, cfg.pitch_theta) if cfg.moves_pitch else None
        if side is None and pitch_side is None:
            return self._finish(state, obs, Reason.NO_POSE if obs.yaw is None else Reason.NEAR_FRONTAL)
        if state.moves >= cfg.max_steps:
            return self._finish(state, obs, Reason.MAX_STEPS)
        yaw_move = None if side is None else side * cfg.theta
        pitch_move = None if pitch_side is None else pitch_side * cfg.pitch_theta
        if pitch_move is not None and (
            yaw_move is None or _excess(obs.pitch, cfg.pitch_theta) > _excess(obs.yaw, cfg.theta)
        ):
            return self._move(state, obs, pitch_move, Reason.PITCH_STEP, axis="pitch", fallback=yaw_move)
        assert yaw_move is not None  # side or pitch_side is set, and pitch did not win
        return self._move(state, obs, yaw_move, Reason.POSE_STEP, fallback_pitch=pitch_move)


def _excess(angle: float | None, theta: float) -> float:
    """How far ``angle`` is from frontal in units of its dead zone θ/2 (0 when unknown)."""
    # 2|angle|/θ, not |angle|/(θ/2): halving a subnormal θ gives 0 (PolicyConfig keeps θ ≥ 1° anyway).
    return 0.0 if angle is None else 2 * abs(angle) / theta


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


class _SyntheticAnswer(Policy):
    """Shared by the no-move baselines that may answer from a synthesized view.

    These baselines are DEFINED as "recognise the best of real and synthesized views", so their
    identity may come from a synthetic view (``Decision.from_synthetic``); every other policy
    decides on real frames only. With a pooling fusion, synthesized views are pooled too, and
    ``from_synthetic`` is then always True.
    """

    synthetic_identity = True

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        deltas = [delta_key(d) for d in self._views(state, obs)]
        if not deltas:
            return self._finish(state, obs, Reason.NO_POSE)
        scores: list[ViewScore] = [v.score for v in state.views] + [obs.synth[d] for d in deltas]
        fused = self._fused(scores)
        n_real = len(state.views)
        synthetic_won = fused is not None and fused.view >= n_real
        evidence = (
            fused,
            fused.view if fused is not None and not synthetic_won else None,
            fused is not None and (synthetic_won or self._config.fusion != "max"),
        )
        reason = Reason.SYNTH_BEST if synthetic_won else Reason.REAL_BEST
        return self._finish(state, obs, reason, evidence=evidence)


class SyntheticFrontalPolicy(_SyntheticAnswer):
    """Baseline: no move; answer with the better of the real frame and a view synthesized frontal
    (Δ = -yaw). Without a pose estimate it falls back to the real frame (``no_pose``).

    Usage: ``get_policy("synthetic-frontal")``; ``views_needed`` → ``(-yaw,)``.
    """

    name = "synthetic-frontal"

    def _views(self, state: SessionState, obs: Observation) -> Sequence[float]:
        return () if obs.yaw is None else (-obs.yaw,)


class StaticSyntheticPolicy(_SyntheticAnswer):
    """Baseline: no move; the real frame plus views synthesized at ±θ, ±2θ … ±kθ
    (k = ``synth_views``, default 4); the highest FRC (or the fused evidence) answers.

    Usage: ``get_policy("static+synthetic", theta=15)``; ``views_needed`` → ``(-15, 15, -30, …, 60)``.
    """

    name = "static+synthetic"

    def _views(self, state: SessionState, obs: Observation) -> Sequence[float]:
        theta = self._config.theta
        return tuple(s * k * theta for k in range(1, self._config.synth_views + 1) for s in (-1, 1))


#: Every registered policy's name (tests/service/active keeps it equal to :data:`POLICIES`), so a request
#: schema can list them as an enum.
PolicyName = Literal[
    "synthesis",
    "static",
    "random",
    "frontal-jump",
    "pose-steps",
    "synthetic-frontal",
    "static+synthetic",
    "learned",
]

POLICIES: Mapping[str, type[Policy]] = MappingProxyType(
    {
        cls.name: cls
        for cls in (
            SynthesisPolicy,
            StaticPolicy,
            RandomPolicy,
            FrontalJumpPolicy,
            PoseStepsPolicy,
            SyntheticFrontalPolicy,
            StaticSyntheticPolicy,
            LearnedPolicy,
        )
    }
)


def policy_names() -> tuple[str, ...]:
    """Registered policy names, paper's first."""
    return tuple(POLICIES)


def policy_from_config(name: str, config: PolicyConfig) -> Policy:
    """The policy registered as ``name`` with ``config``; ValueError for an unknown name."""
    try:
        cls = POLICIES[name]
    except KeyError:
        raise ValueError(f"unknown policy {name!r}; choose one of: {', '.join(POLICIES)}") from None
    return cls(config)


def get_policy(
    name: str,
    *,
    theta: float = DEFAULT_THETA,
    max_steps: int = DEFAULT_MAX_STEPS,
    threshold_t: float = DEFAULT_THRESHOLD_T,
    fusion: Fusion = "max",
    side: Side = "synthesis",
    early_stop: bool = False,
    no_face_retries: int = 1,
    synth_views: int = 4,
    seed: int = 0,
    min_confidence: float = 0.0,
    stop: Stop = "paper",
    unknown_below: float = 0.0,
    evidence_weight: float = 0.5,
    prior: float = 0.1,
    axes: Axes = "yaw",
    pitch_theta: float = DEFAULT_PITCH_THETA,
) -> Policy:
    """Look a policy up by name and configure it (options as in :class:`PolicyConfig`).

    Raises ValueError for an unknown name or an invalid option.

    >>> get_policy("synthesis", theta=15, max_steps=2).name
    'synthesis'
    """
    config = PolicyConfig(
        theta=theta,
        max_steps=max_steps,
        threshold_t=threshold_t,
        fusion=fusion,
        side=side,
        early_stop=early_stop,
        no_face_retries=no_face_retries,
        synth_views=synth_views,
        seed=seed,
        min_confidence=min_confidence,
        stop=stop,
        unknown_below=unknown_below,
        evidence_weight=evidence_weight,
        prior=prior,
        axes=axes,
        pitch_theta=pitch_theta,
    )
    return policy_from_config(name, config)
