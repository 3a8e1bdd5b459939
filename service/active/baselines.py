"""The baselines the paper's policy is measured against: ``static`` (never move), ``random``, ``frontal-jump``
and ``pose-steps`` (towards the frontal view, θ at a time; the service's default).
"""

from __future__ import annotations

import math
from dataclasses import replace

from service.active.observation import Decision, Observation, Reason
from service.active.policy import Policy, splitmix64, towards_frontal
from service.active.state import SessionState

__all__ = ["FrontalJumpPolicy", "PoseStepsPolicy", "RandomPolicy", "StaticPolicy"]


class StaticPolicy(Policy):
    """Baseline: recognise the first real frame only, never move.

    Usage: ``get_policy("static")``; one :meth:`step` answers with reason ``static``.
    """

    name = "static"

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        return self._finish(state, obs, Reason.STATIC)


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
            rng, value = splitmix64(state.rng)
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
        side = towards_frontal(obs.yaw, cfg.theta)
        pitch_side = towards_frontal(obs.pitch, cfg.pitch_theta) if cfg.moves_pitch else None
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
