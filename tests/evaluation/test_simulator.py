"""The virtual robot over a grid dataset, and the evaluation loop driving a policy on it."""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path

import pytest

from evaluation.datasets import Dataset, DatasetImage, load_manifest
from evaluation.episode import run_episode
from evaluation.simulator import VirtualRobot
from service.active import Candidate, Observation, ViewScore, get_policy, policy_names


@pytest.fixture
def dataset(tmp_path: Path) -> Dataset:
    """Two people, yaw -60..60 step 15 at tilt 0; at tilt 30 only yaw 0. Pointing'04 sign (pan = -yaw)."""
    manifest = tmp_path / "grid" / "manifest.csv"
    manifest.parent.mkdir()
    with manifest.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "identity", "pan_deg", "tilt_deg", "series", "nose_points_to"])
        for person in ("p1", "p2"):
            for yaw in range(-60, 61, 15):
                nose = "frontal" if yaw == 0 else "image_right" if yaw > 0 else "image_left"
                writer.writerow([f"{person}_{yaw}.jpg", person, -yaw, 0, "1", nose])
            writer.writerow([f"{person}_up.jpg", person, 0, 30, "1", "frontal"])
    return load_manifest(manifest)


def at(ds: Dataset, yaw: float, person: str = "p1", tilt: float = 0) -> DatasetImage:
    img = ds.lookup(person, "1", tilt_deg=tilt, yaw_deg=yaw)
    assert img is not None
    return img


class TestVirtualRobot:
    def test_a_grid_move(self, dataset: Dataset) -> None:
        robot = VirtualRobot(dataset, start=at(dataset, 30))
        result = robot.move(-15.0)
        assert (result.could_not_move, result.moved_deg, result.image.yaw_deg) == (False, -15.0, 15.0)
        assert robot.current == at(dataset, 15) and robot.offset_deg == -15.0

    def test_an_off_grid_request_snaps_and_reports_the_real_angle(self, dataset: Dataset) -> None:
        robot = VirtualRobot(dataset, start=at(dataset, 0))
        result = robot.move(8.0)
        assert (result.requested_deg, result.moved_deg, robot.current.yaw_deg) == (8.0, 15.0, 15.0)
        assert robot.move(5.0).could_not_move  # snaps back to where it is: no move

    def test_no_image_there_means_could_not_move(self, dataset: Dataset) -> None:
        robot = VirtualRobot(dataset, start=at(dataset, 60))
        result = robot.move(15.0)
        assert (result.could_not_move, result.moved_deg, result.image) == (True, 0.0, at(dataset, 60))
        assert robot.history == (at(dataset, 60),)
        tilted = VirtualRobot(dataset, start=at(dataset, 0, tilt=30))
        assert tilted.move(-15.0).could_not_move
        assert robot.move(-30.0).image.yaw_deg == 30.0 and robot.history[-1].yaw_deg == 30.0

    def test_stays_with_the_identity_and_tilt(self, dataset: Dataset) -> None:
        robot = VirtualRobot(dataset, start=at(dataset, -15, person="p2"))
        assert robot.move(15.0).image == at(dataset, 0, person="p2")

    def test_refuses_a_start_outside_the_dataset(self, dataset: Dataset, tmp_path: Path) -> None:
        stranger = DatasetImage(tmp_path / "x.jpg", "p9", "1", 0.0, 0.0, 0.0, "frontal")
        with pytest.raises(ValueError, match="not in dataset"):
            VirtualRobot(dataset, start=stranger)
        with pytest.raises(ValueError, match="snap_tolerance_deg"):
            VirtualRobot(dataset, start=at(dataset, 0), snap_tolerance_deg=-1)


class FrontalIsBest:
    """A fake vision stack: recognition is best frontal; synthesized views are a bit worse than real."""

    def __init__(self, *, faceless: frozenset[float] = frozenset()) -> None:
        self.faceless = faceless
        self.rendered: list[tuple[float, tuple[float, ...]]] = []

    @staticmethod
    def _score(identity: str, yaw: float, penalty: float = 0.0) -> ViewScore:
        frc = max(0.0, 1.0 - abs(yaw) / 80.0 - penalty)
        other = "p2" if identity == "p1" else "p1"
        return ViewScore((Candidate(identity, identity, 1 - frc, frc), Candidate(other, other, 0.95, 0.05)))

    def observe(self, image: DatasetImage) -> Observation:
        if image.yaw_deg in self.faceless:
            return Observation.no_face()
        return Observation(real=self._score(image.identity, image.yaw_deg), yaw=image.yaw_deg)

    def synthesize(self, image: DatasetImage, deltas: tuple[float, ...]) -> Mapping[float, ViewScore]:
        self.rendered.append((image.yaw_deg, deltas))
        return {d: self._score(image.identity, image.yaw_deg + d, penalty=0.05) for d in deltas}


def test_synthesis_walks_towards_frontal(dataset: Dataset) -> None:
    scorer = FrontalIsBest()
    robot = VirtualRobot(dataset, start=at(dataset, 60))
    episode = run_episode(get_policy("synthesis", max_steps=4, threshold_t=0.7), robot, scorer)
    # yaw 60 → 45 → 30 → 15: the FRC there (0.81) exceeds t.
    assert [img.yaw_deg for img in episode.images] == [60.0, 45.0, 30.0, 15.0]
    assert all(d.action == "right" for d in episode.decisions[:-1])
    assert (episode.final.reason, episode.final.step, episode.final.total_yaw_change_deg) == (
        "confident",
        3,
        -45.0,
    )
    assert episode.final.identity is not None and episode.final.identity.person_id == "p1"
    assert scorer.rendered == [(60.0, (-15.0, 15.0)), (45.0, (-15.0,)), (30.0, (-15.0,))]
    assert episode.best_image == at(dataset, 15) and len(episode.view_images) == len(episode.state.views)


def test_a_blocked_move_is_reported_to_the_policy(dataset: Dataset) -> None:
    # Recognition improves to the robot's left, but the grid ends there.
    class LeftIsBest(FrontalIsBest):
        def observe(self, image: DatasetImage) -> Observation:
            return Observation(real=self._score(image.identity, 90 - image.yaw_deg), yaw=image.yaw_deg)

        def synthesize(self, image: DatasetImage, deltas: tuple[float, ...]) -> Mapping[float, ViewScore]:
            return {d: self._score(image.identity, 90 - image.yaw_deg - d) for d in deltas}

    episode = run_episode(get_policy("synthesis"), VirtualRobot(dataset, start=at(dataset, 60)), LeftIsBest())
    assert [d.reason.value for d in episode.decisions] == ["synth_better", "cannot_move"]
    assert episode.final.step == 0


def test_a_faceless_frame_is_retried_then_abandoned(dataset: Dataset) -> None:
    scorer = FrontalIsBest(faceless=frozenset({45.0}))
    episode = run_episode(
        get_policy("synthesis", max_steps=4), VirtualRobot(dataset, start=at(dataset, 60)), scorer
    )
    assert [d.reason.value for d in episode.decisions] == ["synth_better", "no_face_retry", "no_face"]
    assert episode.final.frc == pytest.approx(0.25) and episode.final.step == 1
    assert episode.images[1:] == (at(dataset, 45), at(dataset, 45)) and episode.view_images == (
        at(dataset, 60),
    )
    assert episode.best_image == at(dataset, 60)


@pytest.mark.parametrize("name", policy_names())
def test_every_policy_runs_to_completion(dataset: Dataset, name: str) -> None:
    episode = run_episode(
        get_policy(name, max_steps=4), VirtualRobot(dataset, start=at(dataset, -45)), FrontalIsBest(), seed=1
    )
    assert episode.final.done and episode.state.done
    assert episode.final.identity is not None and episode.final.identity.person_id == "p1"


def test_random_episodes_replay_with_the_same_seed(dataset: Dataset) -> None:
    def yaws(seed: int) -> list[float]:
        robot = VirtualRobot(dataset, start=at(dataset, 0))
        episode = run_episode(get_policy("random", max_steps=3), robot, FrontalIsBest(), seed=seed)
        return [img.yaw_deg for img in episode.images]

    assert yaws(4) == yaws(4)
    assert {yaws(s)[1] for s in range(16)} == {-15.0, 15.0}
