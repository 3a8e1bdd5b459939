"""The loop that runs one policy session on a :class:`~evaluation.simulator.VirtualRobot`, in process.

The policy is the service's own state machine (:mod:`service.active`); the caller's
:class:`FrameScorer` turns each frame the robot sees into the policy's observation.

Usage::

    robot = VirtualRobot(ds, start=ds.lookup("person01", "1", tilt_deg=0, yaw_deg=45))
    episode = run_episode(get_policy("synthesis"), robot, scorer, seed=7)
    episode.final.identity, episode.final.step
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Protocol

from evaluation.datasets import DatasetImage
from evaluation.simulator import MoveResult, VirtualRobot
from service.active import Decision, Observation, Policy, SessionState, ViewScore

__all__ = ["Episode", "FrameScorer", "reported", "run_episode"]


def reported(move: MoveResult, obs: Observation) -> Observation:
    """``obs`` with what a robot sends after ``move`` (odometry, not the request)."""
    moved = None if move.could_not_move else move.moved_deg
    return replace(
        obs,
        moved_deg=moved if move.axis == "yaw" else None,
        moved_pitch_deg=moved if move.axis == "pitch" else None,
        could_not_move=move.could_not_move,
    )


class FrameScorer(Protocol):
    """What :func:`run_episode` needs from the caller's vision stack (detector, pose, gallery)."""

    def observe(self, image: DatasetImage) -> Observation:
        """The real frame's fields (``real``, ``yaw``, ``face_found``); move fields are filled in."""
        ...

    def synthesize(self, image: DatasetImage, deltas: tuple[float, ...]) -> Mapping[float, ViewScore]:
        """Scores of views synthesized from ``image`` at each Δ in ``deltas``."""
        ...


@dataclass(frozen=True, slots=True)
class Episode:
    """One finished session: the frame scored at each step, the answers, and the final state.

    ``images[i]`` is the frame behind ``decisions[i]``; ``view_images[j]`` is the frame of
    ``state.views[j]`` (frames showing the face), so ``best_image`` is the photo that answered.

    Usage: ``episode.final.identity == query.identity``, ``episode.best_image.yaw_deg``.
    """

    images: tuple[DatasetImage, ...]
    decisions: tuple[Decision, ...]
    state: SessionState
    view_images: tuple[DatasetImage, ...]

    @property
    def final(self) -> Decision:
        return self.decisions[-1]

    @property
    def best_image(self) -> DatasetImage | None:
        """The real frame the final identity comes from (None if none, or if it was synthetic)."""
        index = self.final.best_view
        return None if index is None else self.view_images[index]


def run_episode(
    policy: Policy,
    robot: VirtualRobot,
    scorer: FrameScorer,
    *,
    seed: int | None = None,
    max_frames: int = 64,
) -> Episode:
    """Drive ``policy`` on ``robot`` until it is done; the evaluation's in-process loop.

    Raises RuntimeError if the policy is not done after ``max_frames`` frames (a policy bug).
    """
    state = policy.start(seed=seed)
    image = robot.current
    last: MoveResult | None = None
    images: list[DatasetImage] = []
    view_images: list[DatasetImage] = []
    decisions: list[Decision] = []
    for _ in range(max_frames):
        obs = scorer.observe(image)
        if last is not None:
            obs = reported(last, obs)
        deltas = policy.views_needed(state, obs)
        if deltas:
            obs = obs.with_synth(scorer.synthesize(image, deltas))
        state, decision = policy.step(state, obs)
        images.append(image)
        if obs.face_found:  # the policy records exactly these frames as views
            view_images.append(image)
        decisions.append(decision)
        if decision.done:
            return Episode(tuple(images), tuple(decisions), state, tuple(view_images))
        # The robot reports the snapped angle, as a real robot reports its odometry.
        last = robot.act(yaw_change_deg=decision.yaw_change_deg, pitch_change_deg=decision.pitch_change_deg)
        if last is not None:
            image = last.image
    raise RuntimeError(f"policy {policy.name!r} not done after {max_frames} frames")
