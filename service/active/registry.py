"""Every policy by name: :data:`POLICIES`, :func:`get_policy`, :func:`policy_from_config`."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Literal

from service.active.baselines import FrontalJumpPolicy, PoseStepsPolicy, RandomPolicy, StaticPolicy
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
from service.active.learned import (
    LearnedPolicy,
)
from service.active.paper import SynthesisPolicy
from service.active.policy import Policy
from service.active.synthetic_answer import StaticSyntheticPolicy, SyntheticFrontalPolicy

__all__ = ["POLICIES", "PolicyName", "get_policy", "policy_from_config", "policy_names"]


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
