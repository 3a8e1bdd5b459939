"""Protocols select by yaw_deg, tilt and series only: both pan-sign conventions give the same split."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from evaluation.datasets import Dataset, DatasetImage, load_manifest
from evaluation.protocols import PROTOCOLS, DegreeRange, select

YAWS = range(-90, 91, 15)
TILTS = (-60, -30, 0, 30)


def _manifest(tmp_path: Path, *, pan_sign: int, single_series_person: bool = False) -> Dataset:
    """Two people × two series × TILTS × YAWS; ``pan = pan_sign * yaw`` (Pointing'04: -1)."""
    path = tmp_path / f"sign{pan_sign}" / "manifest.csv"
    path.parent.mkdir(parents=True)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "identity", "pan_deg", "tilt_deg", "series", "nose_points_to"])
        people: list[tuple[str, tuple[str, ...]]] = [("p1", ("1", "2")), ("p2", ("1", "2"))]
        if single_series_person:
            people.append(("p3", ("1",)))
        for person, series in people:
            for s in series:
                for tilt in TILTS:
                    for yaw in YAWS:
                        nose = "frontal" if yaw == 0 else "image_right" if yaw > 0 else "image_left"
                        name = f"{person}_{s}_{tilt}_{pan_sign * yaw}.jpg"
                        writer.writerow([name, person, pan_sign * yaw, tilt, s, nose])
    return load_manifest(path)


def _poses(images: tuple[DatasetImage, ...]) -> set[tuple[str, str, float, float]]:
    return {(i.identity, i.series, i.tilt_deg, i.yaw_deg) for i in images}


@pytest.fixture(params=[-1, 1], ids=["pan=-yaw", "pan=+yaw"])
def dataset(request: pytest.FixtureRequest, tmp_path: Path) -> Dataset:
    return _manifest(tmp_path, pan_sign=request.param)


def test_degree_range() -> None:
    assert 30.0 in DegreeRange(30, 90) and 90 in DegreeRange(30, 90)
    assert -45.0 not in DegreeRange(30, 90) and -45.0 in DegreeRange(30, 90, both_sides=True)
    assert "x" not in DegreeRange(0, 1)
    with pytest.raises(ValueError, match="empty"):
        DegreeRange(2, 1)


def test_paper_split(dataset: Dataset) -> None:
    split = select(PROTOCOLS["a"], dataset)
    # 2 people × 2 series × tilts {-30, 0, 30} × yaws {0, 15}.
    assert len(split.gallery) == 24
    assert {i.yaw_deg for i in split.gallery} == {0.0, 15.0}
    assert {i.tilt_deg for i in split.gallery} == {-30.0, 0.0, 30.0}
    assert len(split.queries) == 2 * 2 * 3 * 5
    assert {i.yaw_deg for i in split.queries} == {30.0, 45.0, 60.0, 75.0, 90.0}
    # Every query has the nose towards the image's right, whatever the dataset's pan sign.
    assert {i.nose_points_to for i in split.queries} == {"image_right"}
    assert not split.notes


def test_paper_split_matches_the_pointing04_definition(tmp_path: Path) -> None:
    """On a pan = -yaw dataset, (a) is the paper's 'gallery pan -15/0, queries pan -90..-30'."""
    split = select(PROTOCOLS["a"], _manifest(tmp_path, pan_sign=-1))
    assert {i.pan_deg for i in split.gallery} == {0.0, -15.0}
    assert {i.pan_deg for i in split.queries} == {-30.0, -45.0, -60.0, -75.0, -90.0}


def test_both_sign_conventions_select_the_same_poses(tmp_path: Path) -> None:
    a, b = _manifest(tmp_path, pan_sign=-1), _manifest(tmp_path, pan_sign=1)
    for protocol in PROTOCOLS.values():
        sa, sb = select(protocol, a), select(protocol, b)
        assert _poses(sa.gallery) == _poses(sb.gallery)
        assert _poses(sa.queries) == _poses(sb.queries)


def test_one_frontal_enrollment(dataset: Dataset) -> None:
    split = select(PROTOCOLS["b"], dataset)
    assert _poses(split.gallery) == {("p1", "1", 0.0, 0.0), ("p2", "1", 0.0, 0.0)}
    assert {i.series for i in split.queries} == {"2"}
    assert {i.yaw_deg for i in split.queries} == {30.0, 45.0, 60.0, 75.0, 90.0}
    assert {i.tilt_deg for i in split.queries} == {-30.0, 0.0, 30.0}
    assert len(split.queries) == 2 * 3 * 5


def test_downscaled_queries_are_the_same_images(dataset: Dataset) -> None:
    b, c = select(PROTOCOLS["b"], dataset), select(PROTOCOLS["c"], dataset)
    assert b.gallery == c.gallery and b.queries == c.queries
    assert PROTOCOLS["c"].query_scale == 0.25 and PROTOCOLS["b"].query_scale == 1.0


def test_both_sides(dataset: Dataset) -> None:
    split = select(PROTOCOLS["d"], dataset)
    yaws = {i.yaw_deg for i in split.queries}
    assert yaws == {-90.0, -75.0, -60.0, -45.0, -30.0, 30.0, 45.0, 60.0, 75.0, 90.0}
    assert len(split.queries) == 2 * len(select(PROTOCOLS["b"], dataset).queries)


def test_single_series_identity_is_queried_from_its_own_series_and_said(tmp_path: Path) -> None:
    split = select(PROTOCOLS["b"], _manifest(tmp_path, pan_sign=-1, single_series_person=True))
    p3 = [q for q in split.queries if q.identity == "p3"]
    assert p3 and {q.series for q in p3} == {"1"}
    assert not set(p3) & set(split.gallery)
    assert any("single series" in note and "p3" in note for note in split.notes)


def test_descriptions_state_the_ranges() -> None:
    assert "+30..+90" in PROTOCOLS["a"].describe() and "+0..+15" in PROTOCOLS["a"].describe()
    assert "|yaw| 30..90" in PROTOCOLS["d"].describe()
    assert "downscaled ×4" in PROTOCOLS["c"].describe()
