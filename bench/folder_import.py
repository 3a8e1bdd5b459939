"""``activeface import DIR`` against a local server: wall time, imported / refused (by reason), and a re-run.

    OMP_NUM_THREADS=1 python -m bench.folder_import [--people 1000] [--concurrency 1,2] [--dataset DIR]

Picks the first ``--people`` person folders of LFW (``$ACTIVEFACE_DATASETS/lfw_deepfunneled``, sorted by
name), links them into one folder, and for each ``--concurrency`` value starts a fresh ``python -m
service`` (SQLite gallery in a temporary directory, one onnxruntime thread, loopback port), then runs the
real CLI twice: the import (its progress bar goes to this script's stderr) and the same command again,
which must skip every photo already stored. Prints one markdown table row per run and the refusals by
reason; ``--reports DIR`` keeps each run's ``--report`` JSON there.

``--archive`` then moves that gallery to another installation: ``activeface export FILE`` from the last
server, ``activeface import FILE`` into a fresh one, and the same import again (everything skipped),
with the archive's size and each server's peak resident memory (``VmHWM``), which must stay far below
the archive's size (both sides stream).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.scaleout.harness import REPO, Replica, prepare_models

ACTIVEFACE = Path(sys.executable).with_name("activeface")


def _datasets() -> Path:
    return Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))


def _link_people(source: Path, people: int, into: Path) -> tuple[int, int]:
    folders = sorted(p for p in source.iterdir() if p.is_dir())[:people]
    into.mkdir(parents=True)
    for folder in folders:
        (into / folder.name).symlink_to(folder.resolve(), target_is_directory=True)
    return len(folders), sum(1 for f in folders for p in f.iterdir() if p.is_file())


def _run_import(url: str, folder: Path, *, concurrency: int, report: Path) -> tuple[float, dict[str, Any]]:
    command = [
        str(ACTIVEFACE),
        "import",
        str(folder),
        "--url",
        url,
        "--concurrency",
        str(concurrency),
        "--report",
        str(report),
        "--progress-every",
        "200",
    ]
    started = time.perf_counter()
    # stdout (the per-person table) is not needed here; the bar goes through to stderr.
    done = subprocess.run(command, stdout=subprocess.DEVNULL, check=False)
    wall = time.perf_counter() - started
    if done.returncode not in (0, 1):  # 1: some photos were refused
        raise SystemExit(f"activeface import exited {done.returncode}")
    summary: dict[str, Any] = json.loads(report.read_text())
    if summary["aborted"]:
        raise SystemExit(f"the import stopped: {summary['aborted']}")
    return wall, summary


def _peak_rss_mb(pid: int | None) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmHWM for process {pid}")


def _cli(*args: str) -> tuple[float, str]:
    started = time.perf_counter()
    done = subprocess.run([str(ACTIVEFACE), *args], stdout=subprocess.PIPE, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"activeface {args[0]} exited {done.returncode}: {done.stdout[-500:]}")
    return time.perf_counter() - started, done.stdout


def _archive_round_trip(source: Replica, run_dir: Path, models: Path) -> list[tuple[str, float, str]]:
    archive = run_dir / "gallery.tar"
    rows = []
    wall, _ = _cli("export", str(archive), "--url", source.url)
    size_mb = archive.stat().st_size / 2**20
    rows.append(
        (
            "export",
            wall,
            f"{size_mb:.1f} MiB archive; source server peak RSS {_peak_rss_mb(source.pid):.0f} MB",
        )
    )
    target = Replica("target", run_dir=run_dir, models_dir=models, env={"OMP_NUM_THREADS": "1"})
    target.start()
    try:
        target.wait_ready()
        before = _peak_rss_mb(target.pid)
        for run in ("import", "import again"):
            wall, out = _cli("import", str(archive), "--url", target.url, "--json")
            report = json.loads(out)
            rows.append(
                (
                    run,
                    wall,
                    f"{report['persons_created']} persons created, {report['persons_existing']} found; "
                    f"samples imported {report['faces_imported']}, skipped {report['faces_skipped']}, "
                    f"refused {report['faces_refused']}; target peak RSS {_peak_rss_mb(target.pid):.0f} MB "
                    f"({before:.0f} MB before)",
                )
            )
    finally:
        target.stop()
    return rows


def _print_folder_rows(rows: list[tuple[int, str, float, dict[str, Any]]]) -> None:
    header = (
        "concurrency",
        "run",
        "wall s",
        "photos",
        "imported",
        "skipped",
        "refused",
        "photos/s",
        "persons new / found",
    )
    print("| " + " | ".join(header) + " |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---|")
    for level, run, wall, s in rows:
        print(
            f"| {level} | {run} | {wall:.1f} | {s['photos']} | {s['imported']} | {s['skipped']} "
            f"| {s['refused']} | {s['photos'] / wall:.1f} | {s['persons_created']} / {s['persons_found']} |"
        )
    print()
    print("| concurrency | run | refused by reason |")
    print("|---:|---|---|")
    for level, run, _, s in rows:
        reasons = ", ".join(f"`{code}` {n}" for code, n in s["refused_by_reason"].items()) or "-"
        print(f"| {level} | {run} | {reasons} |")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--people", type=int, default=1000)
    parser.add_argument("--concurrency", default="1", help="comma-separated values, a fresh server each")
    parser.add_argument(
        "--dataset", type=Path, default=None, help="default $ACTIVEFACE_DATASETS/lfw_deepfunneled"
    )
    parser.add_argument("--reports", type=Path, default=None, help="keep each run's --report JSON here")
    parser.add_argument(
        "--archive", action="store_true", help="then export the gallery and import it elsewhere"
    )
    args = parser.parse_args()
    source = args.dataset or _datasets() / "lfw_deepfunneled"
    levels = [int(v) for v in args.concurrency.split(",")]
    rows = []
    archive_rows: list[tuple[str, float, str]] = []
    printed = False
    with tempfile.TemporaryDirectory(prefix="bench-import-") as tmp:
        run_dir = Path(tmp)
        people, photos = _link_people(source, args.people, run_dir / "people")
        print(f"{people} persons, {photos} photos from {source}", file=sys.stderr)
        models = prepare_models(run_dir / "models")
        reports = args.reports or run_dir / "reports"
        reports.mkdir(parents=True, exist_ok=True)
        for level in levels:
            replica = Replica(
                f"server-c{level}", run_dir=run_dir, models_dir=models, env={"OMP_NUM_THREADS": "1"}
            )
            replica.start()
            try:
                replica.wait_ready()
                for run in ("first", "re-run"):
                    report = reports / f"import-c{level}-{run}.json"
                    wall, summary = _run_import(
                        replica.url, run_dir / "people", concurrency=level, report=report
                    )
                    rows.append((level, run, wall, summary))
                if args.archive and level == levels[-1]:
                    _print_folder_rows(rows)  # printed first: the archive step may still fail
                    printed = True
                    archive_rows = _archive_round_trip(replica, run_dir, models)
            finally:
                replica.stop()
    if not printed:
        _print_folder_rows(rows)
    if archive_rows:
        print()
        print("| archive step | wall s | what |")
        print("|---|---:|---|")
        for step, wall, what in archive_rows:
            print(f"| {step} | {wall:.1f} | {what} |")


if __name__ == "__main__":
    main()
