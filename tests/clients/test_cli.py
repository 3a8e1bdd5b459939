"""``activeface`` SDK commands (import DIR, recognize, persons, loadtest guard) against the app in-process."""

from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients.cli import build_parser, main
from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import P04_FIXTURE, app_client, fixture_image


@pytest.fixture
def enroll_dir(tmp_path: Path) -> Path:
    root = tmp_path / "people"
    for person, names in {
        "Person01": ["person01146+0+0.jpg", "person01145+0-15.jpg"],
        "Person02": ["person02146+0+0.jpg", "person02147+0+15.jpg"],
    }.items():
        (root / person).mkdir(parents=True)
        for name in names:
            shutil.copy(P04_FIXTURE / person / name, root / person / name)
    cv2.imwrite(str(root / "Person02" / "blank.png"), np.full((120, 120, 3), 90, np.uint8))
    (root / "Person02" / "notes.txt").write_text("not an image")
    (root / "Empty").mkdir()
    return root


def test_import_folder_reports_refusals_then_skips_what_is_there(
    client: TestClient, enroll_dir: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    report_file = tmp_path / "report.json"
    code = main(
        ["import", str(enroll_dir), "--progress-every", "2", "--report", str(report_file)], http_client=client
    )
    out, err = capsys.readouterr()
    assert code == 1, "a refused photo makes the exit status 1"
    # stderr is not a terminal here: the bar is printed as a line every 2 photos, and once at the end.
    assert "[#########---------------] 2/5 photos  imported 2" in err
    assert "[########################] 5/5 photos  imported 4  refused 1" in err
    assert "5 photos: imported 4, skipped 0 (already there), refused 1; 2 persons created, 0 found" in out
    assert "refused by reason: no_face 1" in out
    refused_line = next(line for line in out.splitlines() if "blank.png" in line)
    assert "no_face" in refused_line
    assert "notes.txt" not in out and "Empty" not in out
    written = json.loads(report_file.read_text())
    assert (written["imported"], written["skipped"], written["refused"]) == (4, 0, 1)
    assert written["refused_photos"][0]["photo"] == "Person02/blank.png"

    # A second run (the older name of the command) finds the persons by name and skips the photos they
    # already have without uploading them; the refused photo is tried again and refused again.
    code = main(["enroll", str(enroll_dir), "--json"], http_client=client)
    summary = json.loads(capsys.readouterr().out)
    assert code == 1
    assert [
        (p["name"], p["status"], p["imported"], p["skipped"], p["refused"]) for p in summary["persons"]
    ] == [
        ("Person01", "found", 0, 2, 0),
        ("Person02", "found", 0, 2, 1),
    ]
    assert summary["refused_photos"] == [
        {
            "photo": "Person02/blank.png",
            "person": "Person02",
            "code": "no_face",
            "message": summary["refused_photos"][0]["message"],
        }
    ]
    assert summary["refused_by_reason"] == {"no_face": 1}
    assert summary["aborted"] is None

    assert main(["persons", "--json"], http_client=client) == 0
    persons = json.loads(capsys.readouterr().out)
    assert sorted((p["name"], p["face_count"]) for p in persons) == [("Person01", 2), ("Person02", 2)]
    assert main(["persons"], http_client=client) == 0
    assert "2 person(s)" in capsys.readouterr().out

    assert main(["recognize", str(fixture_image("person01246+0+0.jpg"))], http_client=client) == 0
    out = capsys.readouterr().out
    assert "1 face(s)" in out and "Person01" in out
    assert main(["recognize", str(fixture_image("person02246+0+0.jpg")), "--json"], http_client=client) == 0
    assert json.loads(capsys.readouterr().out)["faces"][0]["identity"]["name"] == "Person02"


def test_import_clean_folder_exits_zero(client: TestClient, tmp_path: Path) -> None:
    (tmp_path / "solo").mkdir()
    shutil.copy(fixture_image("person03146+0+0.jpg"), tmp_path / "solo" / "a.jpg")
    assert main(["enroll", str(tmp_path)], http_client=client) == 0


def test_import_new_creates_a_second_person_of_the_same_name(client: TestClient, tmp_path: Path) -> None:
    (tmp_path / "solo").mkdir()
    shutil.copy(fixture_image("person03146+0+0.jpg"), tmp_path / "solo" / "a.jpg")
    assert main(["enroll", str(tmp_path)], http_client=client) == 0
    assert main(["enroll", str(tmp_path)], http_client=client) == 0  # reused; the image is already there
    assert len(client.get("/v1/persons").json()["items"]) == 1
    assert main(["enroll", str(tmp_path), "--new"], http_client=client) == 0
    names = [p["name"] for p in client.get("/v1/persons").json()["items"]]
    assert names == ["solo", "solo"]


def test_usage_and_service_errors(
    client: TestClient, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["import", str(tmp_path / "missing")], http_client=client) == 2
    assert "neither a folder nor a file" in capsys.readouterr().err
    assert main(["recognize", str(tmp_path / "missing.jpg")], http_client=client) == 2
    assert "not a file" in capsys.readouterr().err
    pdf = tmp_path / "doc.pdf"
    pdf.write_bytes(b"%PDF-1.4")
    # An SDK error is one line with status and code, exit status 1, no traceback.
    assert main(["recognize", str(pdf)], http_client=client) == 1
    assert "activeface recognize: 415 unsupported_media_type" in capsys.readouterr().err


def test_unreachable_service_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as probe:  # a port that was just free: connecting is refused at once
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    assert main(["persons", "--url", f"http://127.0.0.1:{port}"]) == 1
    assert "activeface persons:" in capsys.readouterr().err


def test_loadtest_refuses_remote_urls(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["loadtest", "--url", "http://10.1.2.3:8080", "--requests", "1"]) == 2
    assert "--allow-remote" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["loadtest", "--duration", "1", "--requests", "1"])  # one bound, not both


def test_existing_commands_still_parse(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ACTIVEFACE_API_KEY", "from-env")
    parser = build_parser()
    serve = parser.parse_args(["serve", "--port", "9000"])
    assert serve.command == "serve" and serve.port == 9000
    calibrate = parser.parse_args(["calibrate", "dir", "--target-far", "0.01"])
    assert calibrate.folder == "dir" and calibrate.target_far == 0.01
    assert parser.parse_args(["eval"]).command == "eval"
    enroll = parser.parse_args(["enroll", "d"])
    assert enroll.url == "http://127.0.0.1:8080" and enroll.progress_every == 50 and not enroll.new
    assert enroll.api_key == "from-env" and enroll.concurrency == 1 and enroll.source == "d"


def test_robot_example_drives_a_session_to_done(
    client: TestClient, capsys: pytest.CaptureFixture[str]
) -> None:
    from clients.robot_example import control_loop
    from clients.sdk import ActiveFaceClient
    from evaluation.datasets import load_manifest
    from evaluation.simulator import VirtualRobot

    dataset = load_manifest(P04_FIXTURE / "manifest.csv")
    with ActiveFaceClient("http://testserver", http_client=client) as sdk:
        for name in ("person01", "person02"):
            person = sdk.create_person(name)
            sdk.add_face(person.id, P04_FIXTURE / name.capitalize() / f"{name}146+0+0.jpg")
        start = dataset.lookup("person02", "1", tilt_deg=0, yaw_deg=45)
        assert start is not None
        final = control_loop(sdk, VirtualRobot(dataset, start=start))
    assert final.done and final.identity is not None and final.identity.name == "person02"
    lines = capsys.readouterr().out.splitlines()
    assert lines and lines[0].startswith("person02143") and "reason=" in lines[-1]


def test_new_key_prints_a_key_and_the_line_that_accepts_it(capsys: pytest.CaptureFixture[str]) -> None:
    from service.auth import KeyRing, Role

    assert main(["new-key", "--id", "robot-7", "--role", "robot"]) == 0
    key, line = capsys.readouterr().out.split()
    principal = KeyRing.from_lines([line]).authenticate(key)
    assert (principal.key_id, principal.role) == ("robot-7", Role.robot)


def test_import_lists_photos_below_the_quality_bar_and_force_enrols_them(
    settings: Settings, pipeline: VisionPipeline, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "solo").mkdir()
    shutil.copy(fixture_image("person03146+0+0.jpg"), tmp_path / "solo" / "a.jpg")
    strict = settings.model_copy(update={"enrollment_min_eye_distance_px": 500.0})
    with app_client(strict, pipeline) as (client, _):
        assert main(["import", str(tmp_path), "--json"], http_client=client) == 1
        [refused] = json.loads(capsys.readouterr().out)["refused_photos"]
        assert refused["code"] == "low_quality" and "eye_distance_px" in refused["message"]
        assert main(["import", str(tmp_path), "--force"], http_client=client) == 0
        [person] = client.get("/v1/persons").json()["items"]
        [face] = client.get(f"/v1/persons/{person['id']}/faces").json()["items"]
        assert face["quality"]["flagged"] is True


def test_export_then_import_an_archive_into_another_installation(
    client: TestClient,
    enroll_dir: Path,
    tmp_path: Path,
    model_cache: Path,
    pipeline: VisionPipeline,
    capsys: pytest.CaptureFixture[str],
) -> None:
    main(["import", str(enroll_dir)], http_client=client)
    archive = tmp_path / "gallery.tar"
    assert main(["export", str(archive)], http_client=client) == 0
    out, err = capsys.readouterr()
    assert archive.is_file() and f"{archive}: {archive.stat().st_size} bytes" in out
    assert not archive.with_name("gallery.tar.part").exists()
    assert "MiB" in err, "a progress line on stderr"
    assert main(["export", str(tmp_path)], http_client=client) == 2, "a folder is not an archive file"

    settings = Settings(data_dir=tmp_path / "other", model_cache_dir=model_cache, threads=1)
    with app_client(settings, pipeline) as (other, _):
        report_file = tmp_path / "import.json"
        assert main(["import", str(archive), "--report", str(report_file)], http_client=other) == 0
        out = capsys.readouterr().out
        assert (
            "2 persons (2 new, 0 already here), 4 samples: imported 4, skipped 0 (already there), refused 0"
            in out
        )
        assert json.loads(report_file.read_text())["faces_imported"] == 4
        assert main(["import", str(archive), "--json"], http_client=other) == 0
        again = json.loads(capsys.readouterr().out)
        assert (again["persons_existing"], again["faces_skipped"]) == (2, 4)
        names = sorted(p["name"] for p in other.get("/v1/persons").json()["items"])
        assert names == ["Person01", "Person02"]

        broken = tmp_path / "broken.tar"
        broken.write_bytes(archive.read_bytes()[:2000])
        assert main(["import", str(broken)], http_client=other) == 1
        assert "400 invalid_archive" in capsys.readouterr().err
