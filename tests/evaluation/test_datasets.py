"""The manifest loader: yaw from nose_points_to whatever the dataset's pan sign, grid look-ups."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest

from evaluation.datasets import DATASETS_ENV, ManifestError, dataset_root, load_dataset, load_manifest

HEADER = ["path", "identity", "pan_deg", "tilt_deg", "series", "nose_points_to"]
# Physical poses (nose side, |pan|) shared by both conventions below.
POSES = [("image_right", 30), ("image_right", 15), ("frontal", 0), ("image_left", 15), ("image_left", 30)]


def write(path: Path, rows: list[dict[str, object]], header: list[str] = HEADER) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=header)
        writer.writeheader()
        writer.writerows(rows)
    return path


def rows(pan_sign_of_image_right: int, *, people: tuple[str, ...] = ("p1", "p2")) -> list[dict[str, object]]:
    """Rows in a dataset where a nose to the image's right has pan sign ``pan_sign_of_image_right``."""
    out: list[dict[str, object]] = []
    for person in people:
        for nose, mag in POSES:
            pan = (
                0
                if nose == "frontal"
                else mag
                * (pan_sign_of_image_right if nose == "image_right" else -1 * pan_sign_of_image_right)
            )
            for tilt in (0, 15):
                out.append(
                    {
                        "path": f"{person}/{pan:+d}_{tilt:+d}.jpg",
                        "identity": person,
                        "pan_deg": pan,
                        "tilt_deg": tilt,
                        "series": "1",
                        "nose_points_to": nose,
                    }
                )
    return out


@pytest.mark.parametrize(("sign", "expected_pan_sign"), [(-1, -1), (1, 1)])
def test_both_pan_conventions_give_the_same_yaw(tmp_path: Path, sign: int, expected_pan_sign: int) -> None:
    # sign -1: Pointing'04 style (pan < 0 = nose to the image's right); +1: QMUL style.
    ds = load_manifest(write(tmp_path / "ds" / "manifest.csv", rows(sign)))
    assert ds.pan_sign == expected_pan_sign and ds.name == "ds" and len(ds) == 20
    assert ds.yaw_grid() == (-30.0, -15.0, 0.0, 15.0, 30.0) and ds.yaw_step == 15.0
    right = ds.lookup("p1", "1", tilt_deg=0, yaw_deg=30)
    assert right is not None and right.nose_points_to == "image_right" and right.pan_deg == 30 * sign
    assert right.path == tmp_path / "ds" / f"p1/{30 * sign:+d}_+0.jpg"
    assert ds.identities() == ("p1", "p2") and ds.series("p1") == ("1",) and ds.tilts() == (0.0, 15.0)


def test_grid_neighbours_and_snapping(tmp_path: Path) -> None:
    ds = load_manifest(write(tmp_path / "ds" / "manifest.csv", rows(-1)))
    start = ds.lookup("p2", "1", tilt_deg=15, yaw_deg=15)
    assert start is not None
    left = ds.neighbour(start, 15)
    assert left is not None and (left.identity, left.tilt_deg, left.yaw_deg) == ("p2", 15.0, 30.0)
    assert ds.neighbour(start, 30) is None  # off the grid's edge
    assert ds.neighbour(start, -8) is None  # not a grid yaw, and no tolerance
    snapped = ds.neighbour(start, -8, tolerance_deg=7.5)
    assert snapped is not None and snapped.yaw_deg == 0.0
    # Exactly half-way between two yaws: the more frontal one.
    midway = ds.nearest("p2", "1", tilt_deg=15, yaw_deg=7.5, tolerance_deg=7.5)
    assert midway is not None and midway.yaw_deg == 0.0
    assert ds.lookup("p3", "1", tilt_deg=0, yaw_deg=0) is None
    assert ds.yaw_grid("p1", "1", 0) == (-30.0, -15.0, 0.0, 15.0, 30.0)


def test_rows_that_disagree_on_the_pan_sign_are_refused(tmp_path: Path) -> None:
    bad = rows(-1, people=("p1",)) + rows(1, people=("p2",))
    with pytest.raises(ManifestError, match="opposite sign"):
        load_manifest(write(tmp_path / "manifest.csv", bad))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"nose_points_to": "frontal", "pan_deg": 15}, "frontal but pan_deg"),
        ({"nose_points_to": "image_left", "pan_deg": 0}, "pan_deg is 0"),
        ({"nose_points_to": "left"}, "nose_points_to must be one of"),
        ({"nose_points_to": ""}, "nose_points_to must be one of"),
        ({"pan_deg": "abc"}, "must be numbers"),
        ({"pan_deg": "nan"}, "finite"),
        ({"identity": ""}, "must not be empty"),
    ],
)
def test_bad_rows_name_the_line(tmp_path: Path, change: dict[str, object], message: str) -> None:
    data = rows(-1, people=("p1",))
    data[3] = {**data[3], **change}
    with pytest.raises(ManifestError, match=rf"manifest\.csv:5: .*{message}"):
        load_manifest(write(tmp_path / "manifest.csv", data))


def test_duplicate_pose_is_refused(tmp_path: Path) -> None:
    data = rows(-1, people=("p1",))
    data.append({**data[0], "path": "other.jpg"})
    with pytest.raises(ManifestError, match="two images at identity='p1'"):
        load_manifest(write(tmp_path / "manifest.csv", data))


def test_missing_columns(tmp_path: Path) -> None:
    header = ["path", "identity", "pan_deg"]
    with pytest.raises(ManifestError, match="missing column"):
        load_manifest(
            write(tmp_path / "manifest.csv", [{"path": "a", "identity": "x", "pan_deg": 0}], header)
        )


def test_without_nose_column_the_sign_must_be_given(tmp_path: Path) -> None:
    header = ["path", "identity", "pan_deg", "tilt_deg", "extra_col"]
    data: list[dict[str, object]] = [
        {"path": "a.jpg", "identity": "x", "pan_deg": -30, "tilt_deg": 0, "extra_col": "7"},
        {"path": "b.jpg", "identity": "x", "pan_deg": 0, "tilt_deg": 0, "extra_col": "8"},
    ]
    manifest = write(tmp_path / "manifest.csv", data, header)
    with pytest.raises(ManifestError, match="pass pan_sign"):
        load_manifest(manifest)
    ds = load_manifest(manifest, pan_sign=-1)
    img = ds.lookup("x", "", tilt_deg=0, yaw_deg=30)  # no series column → ""
    assert img is not None and img.nose_points_to == "image_right" and img.extra == {"extra_col": "7"}
    assert load_manifest(manifest, pan_sign=1).lookup("x", "", tilt_deg=0, yaw_deg=-30) is not None
    with pytest.raises(ValueError, match="pan_sign must be"):
        load_manifest(manifest, pan_sign=2)


def test_a_given_pan_sign_is_checked_against_the_nose_column(tmp_path: Path) -> None:
    manifest = write(tmp_path / "manifest.csv", rows(-1))
    assert load_manifest(manifest, pan_sign=-1).pan_sign == -1
    with pytest.raises(ManifestError, match="pan_sign argument"):
        load_manifest(manifest, pan_sign=1)


def test_absolute_paths_are_kept(tmp_path: Path) -> None:
    data = rows(-1, people=("p1",))
    data[0] = {**data[0], "path": str(tmp_path / "elsewhere.jpg")}
    ds = load_manifest(write(tmp_path / "ds" / "manifest.csv", data))
    assert ds.images[0].path == tmp_path / "elsewhere.jpg"


class TestLookupByName:
    def test_root_from_env_or_next_to_the_repository(self, tmp_path: Path) -> None:
        assert dataset_root({DATASETS_ENV: str(tmp_path)}) == tmp_path
        repo = Path(__file__).resolve().parents[2]
        assert dataset_root({}) == repo.parent / "shared" / "datasets"

    def test_load_by_name(self, tmp_path: Path) -> None:
        write(tmp_path / "tiny" / "manifest.csv", rows(1))
        ds = load_dataset("tiny", root=tmp_path)
        assert ds.name == "tiny" and ds.pan_sign == 1

    def test_unknown_name_lists_what_exists(self, tmp_path: Path) -> None:
        write(tmp_path / "tiny" / "manifest.csv", rows(1))
        with pytest.raises(FileNotFoundError, match=r"no dataset 'huge'.*\['tiny'\]"):
            load_dataset("huge", root=tmp_path)

    @pytest.mark.parametrize("name", ["", "..", "a/b", "../etc"])
    def test_names_cannot_escape_the_root(self, tmp_path: Path, name: str) -> None:
        with pytest.raises(ValueError, match="plain folder name"):
            load_dataset(name, root=tmp_path)


@pytest.mark.dataset
def test_pointing04_manifest() -> None:
    root = dataset_root()
    if not (root / "pointing04" / "manifest.csv").is_file():
        pytest.skip(f"pointing04 not found under {root} (set {DATASETS_ENV})")
    ds = load_dataset("pointing04")
    # Its README: pan < 0 means the nose points to the image's right.
    assert ds.pan_sign == -1 and len(ds) == 2790 and len(ds.identities()) == 15
    assert ds.yaw_grid() == tuple(float(y) for y in range(-90, 91, 15))
    img = ds.lookup("person01", "1", tilt_deg=0, yaw_deg=30)
    assert img is not None and img.pan_deg == -30 and img.nose_points_to == "image_right"
    assert os.path.isfile(img.path) and img.extra["face_width"].isdigit()
