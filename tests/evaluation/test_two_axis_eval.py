"""Issue 15 in the evaluation: the virtual robot's pitch moves, protocols (g)/(h), per-axis move stats."""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path

import pytest

from evaluation.datasets import Dataset, DatasetImage, load_manifest
from evaluation.episode import reported, run_episode
from evaluation.metrics import Outcome, move_summary
from evaluation.protocols import PROTOCOLS, select
from evaluation.simulator import NO_VIEW_THAT_WAY, VirtualRobot
from evaluation.specs import DEFAULT_POLICIES, two_axis_twins
from service.active import Candidate, Observation, ViewScore, get_policy

TILTS = (-90, -60, -30, -15, 0, 15, 30, 60, 90)
YAWS = range(-90, 91, 15)


@pytest.fixture
def dataset(tmp_path: Path) -> Dataset:
    """Pointing'04's grid for four people × two series: every tilt at every pan, ±90 only at pan 0."""
    manifest = tmp_path / "p04" / "manifest.csv"
    manifest.parent.mkdir()
    with manifest.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "identity", "pan_deg", "tilt_deg", "series", "nose_points_to"])
        for person in ("p1", "p2", "p3", "p4"):
            for series in ("1", "2"):
                for tilt in TILTS:
                    for yaw in [0] if abs(tilt) == 90 else YAWS:
                        nose = "frontal" if yaw == 0 else "image_right" if yaw > 0 else "image_left"
                        writer.writerow(
                            [f"{person}_{series}_{tilt}_{yaw}.jpg", person, -yaw, tilt, series, nose]
                        )
    return load_manifest(manifest)


def at(ds: Dataset, yaw: float, tilt: float, person: str = "p1", series: str = "2") -> DatasetImage:
    img = ds.lookup(person, series, tilt_deg=tilt, yaw_deg=yaw)
    assert img is not None
    return img


def test_pitch_moves_go_to_the_nearest_recorded_tilt_that_way(dataset: Dataset) -> None:
    robot = VirtualRobot(dataset, start=at(dataset, 30, 60))
    result = robot.move_pitch(-15.0)  # 45 is not recorded: the nearest tilt below 60 is 30
    assert (result.axis, result.moved_deg, result.could_not_move) == ("pitch", -30.0, False)
    assert robot.current == at(dataset, 30, 30) and robot.pitch_offset_deg == -30.0
    assert robot.move_pitch(-20.0).image.tilt_deg == 15.0  # 10 → nearest below 30 is 15
    assert robot.move(-15.0).image == at(dataset, 15, 15)  # yaw moves stay at the new tilt
    assert robot.pitch_offset_deg == -45.0 and robot.offset_deg == -15.0


def test_no_recorded_view_that_way_is_said_and_refused(dataset: Dataset) -> None:
    robot = VirtualRobot(dataset, start=at(dataset, 30, 60))
    refused = robot.move_pitch(+15.0)  # tilt 90 exists only at pan 0
    assert refused.could_not_move and refused.note == NO_VIEW_THAT_WAY and refused.moved_deg == 0.0
    assert robot.history == (at(dataset, 30, 60),)
    obs = reported(refused, Observation())
    assert (obs.could_not_move, obs.moved_deg, obs.moved_pitch_deg) == (True, None, None)
    frontal = VirtualRobot(dataset, start=at(dataset, 0, 60))
    assert frontal.move_pitch(+15.0).image.tilt_deg == 90.0
    assert frontal.move_pitch(+15.0).note == NO_VIEW_THAT_WAY
    assert VirtualRobot(dataset, start=at(dataset, 0, 0)).move_pitch(0.0).could_not_move


class _PoseScorer:
    """Scores every frame the same (never confident) and reports the labelled pose as the estimate."""

    def observe(self, image: DatasetImage) -> Observation:
        score = ViewScore((Candidate(image.identity, image.identity, 0.9, 0.2),))
        return Observation(real=score, yaw=image.yaw_deg, pitch=image.tilt_deg)

    def synthesize(self, image: DatasetImage, deltas: tuple[float, ...]) -> Mapping[float, ViewScore]:
        return {d: ViewScore() for d in deltas}


def test_a_two_axis_episode_fixes_tilt_and_yaw(dataset: Dataset) -> None:
    policy = get_policy("pose-steps", axes="yaw,pitch", pitch_theta=20, max_steps=4)
    robot = VirtualRobot(dataset, start=at(dataset, 15, -60))
    episode = run_episode(policy, robot, _PoseScorer())
    # Pitch first (-60 is 6 dead zones off, yaw 15 is 2), down to -30 (3) and -15 (1.5); then yaw
    # (2 > 1.5) to 0, then pitch to 0.
    path = [(i.yaw_deg, i.tilt_deg) for i in robot.history]
    assert path == [(15, -60), (15, -30), (15, -15), (0, -15), (0, 0)]
    assert [d.action for d in episode.decisions] == ["down", "down", "right", "down", "stay"]
    assert episode.state.pitch_moves == 3 and episode.final.total_pitch_change_deg == 60.0
    # The same start, yaw only: the tilt stays.
    yaw_only = VirtualRobot(dataset, start=at(dataset, 15, -60))
    run_episode(get_policy("pose-steps", max_steps=4), yaw_only, _PoseScorer())
    assert {i.tilt_deg for i in yaw_only.history} == {-60}


def test_moves_per_axis_and_share_more_frontal() -> None:
    both = Outcome(15, True, True, True, 3, (15, 15, 0, 15), "max_steps", path_tilts=(-60, -30, -30, -30))
    assert (both.pitch_moves, both.towards, both.away) == (1, 2, 1)
    yaw_only = Outcome(45, True, True, True, 1, (45, 30), "confident")
    summary = move_summary([both, yaw_only], max_moves=4)
    assert (summary.mean, summary.mean_pitch, summary.mean_yaw) == (2.0, 0.5, 1.5)
    assert summary.towards_pct == 75.0


def test_protocols_g_and_h(dataset: Dataset) -> None:
    g, h = select(PROTOCOLS["g"], dataset), select(PROTOCOLS["h"], dataset)
    for split in (g, h):
        assert {q.tilt_deg for q in split.queries} == {-60, 60}
        assert {q.yaw_deg for q in split.queries} == set(YAWS)
        assert {q.series for q in split.queries} == {"2"}
        assert {i.identity for i in split.gallery} == {"p1", "p3"}  # every other identity
    assert all(abs(i.yaw_deg) <= 15 and abs(i.tilt_deg) <= 15 and i.series == "1" for i in g.gallery)
    assert [(i.yaw_deg, i.tilt_deg) for i in h.gallery] == [(0, 0), (0, 0)]


def test_two_axis_twins() -> None:
    specs = two_axis_twins(DEFAULT_POLICIES)
    twins = specs[len(DEFAULT_POLICIES) :]
    assert [t.label for t in twins] == ["pose-steps +pitch"]  # the only policy that moves in pitch
    assert all(t.option_dict()["axes"] == "yaw,pitch" for t in twins)
