"""The paper's policy (Kakaletsis & Nikolaidis, ``synthesis``): move where a synthesized view says
recognition gets better.
"""

from __future__ import annotations

from collections.abc import Sequence

from service.active.observation import Decision, Observation, Reason
from service.active.policy import Policy, towards_frontal
from service.active.state import SessionState

__all__ = ["SynthesisPolicy"]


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
                side = towards_frontal(obs.yaw, theta)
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
        frontal = towards_frontal(obs.yaw, theta)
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
