"""What an evaluation runs: the policies (with their options and labels) and the settings every
protocol shares (:class:`EvalConfig`).

Usage::

    config = EvalConfig(theta=15.0, threshold=1.128, policies=DEFAULT_POLICIES + two_axis_twins(...))
    [spec.label for spec in config.all_specs()]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from common.recognition import SFACE_L2_THRESHOLD
from evaluation.protocols import DEFAULT_STEPS
from gallery.service import Gallery
from service.active import (
    DEFAULT_THRESHOLD_T,
    POLICIES,
)
from service.config import Settings
from service.enrollment_views import ViewAugmenter
from service.next_move import calibrated_options, session_defaults
from service.recognition import Recognizer
from service.vision.pipeline import VisionPipeline
from service.vision.pose import HeadPoseEstimator

__all__ = [
    "DEFAULT_POLICIES",
    "TWO_AXIS_SUFFIX",
    "EvalConfig",
    "PolicySpec",
    "moves_pitch",
    "synthesis_variants",
    "two_axis_twins",
]


@dataclass(frozen=True, slots=True)
class PolicySpec:
    """One policy configuration to evaluate.

    ``options`` are :func:`service.active.get_policy` keywords (without ``theta``/``max_steps``, which
    the run sets). ``uses_steps`` is False for the policies that never move (static and the synthetic
    baselines): they run once and their result holds for every N.
    """

    label: str
    name: str
    options: tuple[tuple[str, Any], ...] = ()
    uses_steps: bool = True

    def option_dict(self) -> dict[str, Any]:
        return dict(self.options)


DEFAULT_POLICIES: tuple[PolicySpec, ...] = (
    PolicySpec("static", "static", uses_steps=False),
    PolicySpec("synthesis", "synthesis"),
    PolicySpec("random", "random"),
    PolicySpec("frontal-jump", "frontal-jump"),
    PolicySpec("pose-steps", "pose-steps"),
    PolicySpec("synthetic-frontal", "synthetic-frontal", uses_steps=False),
    PolicySpec("static+synthetic", "static+synthetic", uses_steps=False),
    PolicySpec("learned", "learned"),
)


def synthesis_variants(thresholds: Sequence[float] = (0.3, 0.5, 0.7)) -> tuple[PolicySpec, ...]:
    """The paper's policy with one option changed at a time, plus ``threshold_t`` × ``early_stop``.

    ``threshold_t`` only acts after a move (and at step 0 with ``early_stop``), so both are swept
    together; fusion and side are varied from the paper's defaults.
    """
    specs: list[PolicySpec] = [PolicySpec("synthesis (paper defaults)", "synthesis")]
    for fusion in ("mean_distance", "sum_similarity"):
        specs.append(PolicySpec(f"synthesis fusion={fusion}", "synthesis", (("fusion", fusion),)))
    for side in ("pose", "combined"):
        specs.append(PolicySpec(f"synthesis side={side}", "synthesis", (("side", side),)))
    for t in thresholds:
        if t != DEFAULT_THRESHOLD_T:
            specs.append(PolicySpec(f"synthesis t={t:g}", "synthesis", (("threshold_t", t),)))
    for t in thresholds:
        specs.append(
            PolicySpec(
                f"synthesis early_stop t={t:g}", "synthesis", (("early_stop", True), ("threshold_t", t))
            )
        )
    return tuple(specs)


#: The label suffix of a policy configuration run by a robot that also moves in pitch.
TWO_AXIS_SUFFIX = " +pitch"


def two_axis_twins(specs: Sequence[PolicySpec]) -> tuple[PolicySpec, ...]:
    """``specs`` followed by each one whose policy moves in pitch (:attr:`Policy.uses_pitch`) again
    with ``axes="yaw,pitch"`` (labelled ``"<label> +pitch"``): issue 15's pan-only vs two-axis
    comparison in one run. The other policies ignore the axis, so their two-axis run IS their row."""
    twins = tuple(
        PolicySpec(spec.label + TWO_AXIS_SUFFIX, spec.name, (*spec.options, ("axes", "yaw,pitch")))
        for spec in specs
        if spec.uses_steps and POLICIES[spec.name].uses_pitch
    )
    return (*specs, *twins)


def moves_pitch(spec: PolicySpec) -> bool:
    return spec.option_dict().get("axes") == "yaw,pitch"


@dataclass(frozen=True, slots=True, kw_only=True)
class EvalConfig:
    """What every protocol shares.

    Parameters:
        theta: the policies' step θ (degrees of observed yaw).
        threshold: recognition threshold on the L2 distance (FRC = 1 - d / threshold).
        steps: the N (max moves) values to evaluate.
        settings: the service settings whose session defaults (fusion, stop rule, ``unknown_below``,
            target FAR, confidence model) the episodes use, exactly as ``/v1/next-move`` would;
            None = read from the environment like the service.
        threads: worker threads of the precomputation.
        policies: the main table's policies.
        variants: extra configurations (options of ``synthesis``), reported in their own table.
        tradeoff: ``unknown_below`` values (the settled stop rule's knob) at which every moving policy
            is also run, for the accuracy-vs-moves curves.
        synth_views: ``static+synthetic``'s k (views at ±θ … ±kθ).
        by_yaw_steps: the N at which accuracy by start yaw is reported per policy.
    """

    theta: float
    threshold: float = SFACE_L2_THRESHOLD
    steps: tuple[int, ...] = DEFAULT_STEPS
    settings: Settings | None = None
    threads: int = 2
    policies: tuple[PolicySpec, ...] = DEFAULT_POLICIES
    variants: tuple[PolicySpec, ...] = ()
    synth_views: int = 4
    by_yaw_steps: int = 2
    tradeoff: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not self.steps or any(n < 1 for n in self.steps):
            raise ValueError(f"steps must be positive move counts, got {self.steps!r}")
        object.__setattr__(self, "steps", tuple(sorted(set(self.steps))))

    @property
    def max_steps(self) -> int:
        return max(self.steps)

    @property
    def service_settings(self) -> Settings:
        return self.settings if self.settings is not None else Settings()

    def enrollment_views(self, pipeline: VisionPipeline) -> ViewAugmenter:
        """The service's pose-augmented enrollment under these settings (``enrollment_view_*``)."""
        pose = pipeline.pose if isinstance(pipeline.pose, HeadPoseEstimator) else None
        return ViewAugmenter.from_settings(self.service_settings, pose_estimator=pose)

    def recognizer(self, *, pipeline: VisionPipeline, gallery: Gallery) -> Recognizer:
        """The service's scorer over ``gallery``, configured as the service would configure it."""
        return Recognizer.from_settings(
            self.service_settings, pipeline=pipeline, gallery=gallery, threshold=self.threshold
        )

    def policy_options(self, recognizer: Recognizer, spec: PolicySpec) -> dict[str, Any]:
        """A session's options as ``/v1/next-move`` builds them, with ``spec``'s overrides."""
        options = session_defaults(self.service_settings)
        options.update(spec.option_dict())
        options.update(calibrated_options(recognizer))
        options.update(theta=self.theta)
        return options

    def tradeoff_specs(self) -> tuple[PolicySpec, ...]:
        """Every moving policy once per ``tradeoff`` value (labelled ``"<label> u=<value>"``)."""
        return tuple(
            PolicySpec(f"{spec.label} u={u:g}", spec.name, (*spec.options, ("unknown_below", u)))
            for spec in self.policies
            if spec.uses_steps
            for u in self.tradeoff
        )

    def all_specs(self) -> tuple[PolicySpec, ...]:
        return self.policies + self.variants + self.tradeoff_specs()
