"""The no-move baselines that may answer from a synthesized view: ``synthetic-frontal`` and
``static+synthetic``.
"""

from __future__ import annotations

from collections.abc import Sequence

from service.active.observation import Decision, Observation, Reason, ViewScore, delta_key
from service.active.policy import Policy
from service.active.state import SessionState

__all__ = ["StaticSyntheticPolicy", "SyntheticFrontalPolicy"]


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
