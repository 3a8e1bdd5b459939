"""A virtual robot over a multi-view dataset (the in-process session loop on it: :mod:`evaluation.episode`).

The robot stands where a query image was taken. A move of Δ (observed-yaw change, the policy's
``yaw_change_deg``) brings it to the image of the same identity, series and tilt at ``yaw + Δ``,
snapped to the dataset's yaw grid; with no image there it reports "could not move" and stays put.
Snapping is how a real robot's inexact moves show up: ask +8° on a 15° grid and it moves +15°,
reported as ``moved_deg``.

In two axes (issue 15) a pitch move of Δp (``pitch_change_deg``, the sign of ``pose.pitch``) brings it
to the nearest recorded tilt that way at the same yaw (:meth:`Dataset.tilt_neighbour`; Pointing'04's
tilts are irregular), reported as ``moved_pitch_deg``; with no recorded view that way it says so
(:attr:`MoveResult.note`) and reports "could not move".

Images are never opened here: the caller's :class:`FrameScorer` turns an image into scores.

Usage::

    ds = load_dataset("pointing04")
    robot = VirtualRobot(ds, start=ds.lookup("person01", "1", tilt_deg=0, yaw_deg=45))
    robot.move(-15.0)        # MoveResult(image=<yaw 30>, moved_deg=-15.0, could_not_move=False, ...)
    robot.move_pitch(-20.0)  # from tilt 0 to the next recorded tilt down the pitch: -15
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from evaluation.datasets import Dataset, DatasetImage

__all__ = ["NO_VIEW_THAT_WAY", "MoveResult", "VirtualRobot"]

#: :attr:`MoveResult.note` of a refused move: the dataset has no view in the asked direction.
NO_VIEW_THAT_WAY = "no recorded view that way"


@dataclass(frozen=True, slots=True)
class MoveResult:
    """Outcome of one move: where the robot is now and the observed-yaw (``axis="yaw"``) or
    observed-pitch (``axis="pitch"``) change it really made.

    What a robot reports after it (odometry, not the request): :func:`evaluation.episode.reported`.
    """

    image: DatasetImage
    requested_deg: float
    moved_deg: float
    could_not_move: bool
    axis: Literal["yaw", "pitch"] = "yaw"
    note: str | None = None


class VirtualRobot:
    """A robot circling a dataset subject, one grid image per position.

    Parameters:
        dataset: the multi-view dataset.
        start: the query image (the robot's first view).
        snap_tolerance_deg: how far the target yaw may be from a grid yaw and still snap to it;
            default half the dataset's yaw step (so any in-range request snaps somewhere).

    Usage::

        robot = VirtualRobot(ds, start=query)
        result = robot.move(+15.0)
        result.could_not_move, robot.current.yaw_deg, robot.offset_deg
    """

    def __init__(
        self, dataset: Dataset, *, start: DatasetImage, snap_tolerance_deg: float | None = None
    ) -> None:
        if (
            dataset.lookup(start.identity, start.series, tilt_deg=start.tilt_deg, yaw_deg=start.yaw_deg)
            != start
        ):
            raise ValueError(f"start image {start.path} is not in dataset {dataset.name!r}")
        if snap_tolerance_deg is None:
            snap_tolerance_deg = dataset.yaw_step / 2 if dataset.yaw_step else 0.0
        if snap_tolerance_deg < 0:
            raise ValueError(f"snap_tolerance_deg must be >= 0, got {snap_tolerance_deg!r}")
        self._dataset = dataset
        self._tolerance = snap_tolerance_deg
        self._start = start
        self._current = start
        self._history: list[DatasetImage] = [start]

    @property
    def start(self) -> DatasetImage:
        return self._start

    @property
    def current(self) -> DatasetImage:
        return self._current

    @property
    def offset_deg(self) -> float:
        """Observed-yaw change made since the start."""
        return self._current.yaw_deg - self._start.yaw_deg

    @property
    def pitch_offset_deg(self) -> float:
        """Observed-pitch (tilt) change made since the start."""
        return self._current.tilt_deg - self._start.tilt_deg

    @property
    def history(self) -> tuple[DatasetImage, ...]:
        """Every position visited, starting image first (a refused move adds nothing)."""
        return tuple(self._history)

    def move(self, yaw_change_deg: float) -> MoveResult:
        """Change the observed yaw by ``yaw_change_deg`` (snapped); refused moves leave it in place."""
        target = self._dataset.neighbour(self._current, yaw_change_deg, tolerance_deg=self._tolerance)
        if target is None or target == self._current:
            return MoveResult(self._current, yaw_change_deg, 0.0, could_not_move=True, note=NO_VIEW_THAT_WAY)
        moved = target.yaw_deg - self._current.yaw_deg
        self._current = target
        self._history.append(target)
        return MoveResult(target, yaw_change_deg, moved, could_not_move=False)

    def move_pitch(self, pitch_change_deg: float) -> MoveResult:
        """Change the observed pitch by ``pitch_change_deg``: to the nearest recorded tilt that way."""
        target = self._dataset.tilt_neighbour(self._current, pitch_change_deg)
        if target is None:
            return MoveResult(
                self._current, pitch_change_deg, 0.0, could_not_move=True, axis="pitch", note=NO_VIEW_THAT_WAY
            )
        moved = target.tilt_deg - self._current.tilt_deg
        self._current = target
        self._history.append(target)
        return MoveResult(target, pitch_change_deg, moved, could_not_move=False, axis="pitch")

    def act(self, *, yaw_change_deg: float, pitch_change_deg: float) -> MoveResult | None:
        """Make the move an answer asks (one axis per answer: yaw if both are set); None when it asks
        none."""
        if yaw_change_deg != 0:
            return self.move(yaw_change_deg)
        if pitch_change_deg != 0:
            return self.move_pitch(pitch_change_deg)
        return None
