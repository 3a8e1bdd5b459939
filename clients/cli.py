"""``activeface`` command line: serve, calibrate, eval, and SDK commands against a running service.

    activeface serve [--host 127.0.0.1] [--port 8080]
    activeface new-key --id robot-7 --role robot                         key, then its config line
    activeface calibrate DIR [--background DIR] [--target-far 0.001] [--out confidence.json]
    activeface reembed
    activeface augment [--progress-every 50]                           offline: add synthetic samples
    activeface eval [--dataset pointing04] [--protocol a] [--out out/eval]
    activeface import DIR [--new] [--force] [--concurrency N] [--report FILE] [--json]  DIR/<person>/<photos>
                                                        (``enroll`` is the same command's older name)
    activeface import FILE [--report FILE] [--json]      a gallery archive (admin key)
    activeface export FILE [--json]                      the whole gallery as an archive (admin key)
    activeface recognize IMAGE [--json]
    activeface persons [--json]
    activeface loadtest [--robots 2] (--duration S | --requests M) [--images DIR|GLOB]
                        [--scenario recognize|next-move] [--allow-remote] [--json]

The SDK commands take ``--url`` (default http://127.0.0.1:8080) and ``--api-key`` (default
``$ACTIVEFACE_API_KEY``) and talk to the service only through :mod:`clients.sdk`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import httpx

    from clients.sdk import ActiveFaceClient

__all__ = ["main"]

DEFAULT_URL = "http://127.0.0.1:8080"


def _cmd_serve(args: argparse.Namespace) -> int:
    from service.__main__ import main as serve

    argv = [*(["--host", args.host] if args.host else []), *(["--port", str(args.port)] if args.port else [])]
    serve(argv)
    return 0


def _cmd_new_key(args: argparse.Namespace) -> int:
    from service.auth import generate_key, hash_key_line

    key = generate_key()
    # The key goes to the client (shown once); only the salted HMAC line goes into the server's settings.
    print(key)
    print(hash_key_line(key_id=args.id, role=args.role, key=key))
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import datetime as dt

    from evaluation.calibrate import choose_threshold, pair_distances, refit_model
    from evaluation.face_table import folder_table
    from service.calibration import load_model
    from service.config import get_settings
    from service.core import build_pipeline

    settings = get_settings()
    pipeline = build_pipeline(settings)
    table, skipped = folder_table(pipeline, Path(args.folder))
    genuine, impostor = pair_distances(table.embeddings, table.identities.tolist())
    result = choose_threshold(genuine, impostor, target_far=args.target_far)
    background = folder_table(pipeline, Path(args.background))[0] if args.background else None
    model = refit_model(
        table,
        version=f"operator-{dt.date.today().isoformat()}",
        base=load_model(settings.confidence_model_path),
        background=background,
    )
    out = Path(args.out) if args.out else settings.data_dir / "confidence.json"
    model.save(out)
    report = {
        "images": table.images,
        "skipped_no_face": [str(p) for p in skipped],
        "threshold": round(result.threshold, 4),
        "tar": round(result.tar, 4),
        "far": round(result.far, 4),
        "balanced_accuracy": round(result.balanced_accuracy, 4),
        "eer": round(result.eer, 4),
        "genuine_pairs": result.genuine_pairs,
        "impostor_pairs": result.impostor_pairs,
        "confidence_model": str(out),
        "min_confidence_at_target_far": round(model.min_confidence(settings.target_far), 4),
        "session_min_confidence_at_target_far": round(model.session_min_confidence(settings.target_far), 4),
    }
    print(json.dumps(report, indent=2))
    print(f"\nexport ACTIVEFACE_CONFIDENCE_MODEL_PATH={out}", file=sys.stderr)
    print(f"export ACTIVEFACE_RECOGNITION_THRESHOLD={result.threshold:.4f}", file=sys.stderr)
    return 0


def _cmd_reembed(args: argparse.Namespace) -> int:
    """Offline (server stopped): recompute every stored face with the configured embedder, and render
    its synthetic samples again with the configured views."""
    from gallery.service import reembed_store
    from gallery.store import open_store
    from service.config import get_settings
    from service.core import build_pipeline
    from service.enrollment_views import ViewAugmenter, reembedder, view_renderer
    from service.vision.pose import HeadPoseEstimator

    settings = get_settings()
    pipeline = build_pipeline(settings)
    pose = pipeline.pose if isinstance(pipeline.pose, HeadPoseEstimator) else None
    augmenter = ViewAugmenter.from_settings(settings, pose_estimator=pose)
    store = open_store(settings.resolved_gallery_url)
    try:
        report = reembed_store(
            store=store,
            embed=reembedder(pipeline, settings),
            embedder_fingerprint=pipeline.embedder.fingerprint,
            dim=pipeline.embedder.dim,
            render=view_renderer(pipeline, settings, augmenter),
            renderer_fingerprint=augmenter.fingerprint,
        )
    finally:
        store.close()
    print(
        json.dumps(
            {
                "previous_fingerprint": report.previous_fingerprint,
                "fingerprint": report.fingerprint,
                "reembedded": report.reembedded,
                "synthetic_samples": report.synthetic,
                "deleted_without_image": list(report.without_image),
                "deleted_unembeddable": list(report.unembeddable),
                "persons_without_faces": list(report.persons_without_faces),
            },
            indent=2,
        )
    )
    return 0


def _cmd_augment(args: argparse.Namespace) -> int:
    """Offline: give every enrolled sample the synthetic samples the configured views call for."""
    from service.config import get_settings
    from service.core import build_pipeline
    from service.enrollment import augment_gallery

    settings = get_settings()
    report = augment_gallery(
        settings, pipeline=build_pipeline(settings), progress=_progress_printer(args.progress_every)
    )
    print(json.dumps(report.as_dict(), indent=2))
    return 0


def _progress_printer(every: int) -> Callable[[int, int], None]:
    def progress(done: int, total: int) -> None:
        if done == total or done % every == 0:
            print(f"augment: {done}/{total} enrolled samples", file=sys.stderr, flush=True)

    return progress


def _cmd_eval(args: argparse.Namespace) -> int:
    # The evaluation parses its own options (evaluation.cli), so this CLI loads it only when it runs.
    from evaluation.cli import main as run_eval

    return run_eval(args.eval_argv)


# -- SDK commands --------------------------------------------------------------------------------


def _client(args: argparse.Namespace) -> ActiveFaceClient:
    # Imported here so serve/calibrate/eval never load the SDK (and vice versa).
    from clients.sdk import ActiveFaceClient

    # ``_http_client`` is set only by main(http_client=...): tests drive the app in-process through it.
    http_client: httpx.Client | None = getattr(args, "_http_client", None)
    return ActiveFaceClient(args.url, api_key=args.api_key, http_client=http_client)


def _table(rows: Sequence[Sequence[object]], header: Sequence[str]) -> str:
    cells = [[str(c) for c in header], *([str(c) for c in row] for row in rows)]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in cells)


def _cmd_import(args: argparse.Namespace) -> int:
    source = Path(args.source)
    if source.is_dir():
        return _import_folder(args, source)
    if source.is_file():
        return _import_archive(args, source)
    print(f"activeface {args.command}: {source} is neither a folder nor a file", file=sys.stderr)
    return 2


_MIB = 1024 * 1024


def _import_archive(args: argparse.Namespace, path: Path) -> int:
    from clients.gallery_archive import import_from_file
    from clients.progress import ProgressBar

    if args.new or args.force or args.concurrency != 1:
        print(
            f"activeface {args.command}: --new, --force and --concurrency apply to a folder, not an archive",
            file=sys.stderr,
        )
        return 2
    bar = ProgressBar(total=path.stat().st_size, unit="MiB sent", scale=_MIB, every=64 * _MIB)
    with _client(args) as client:
        report = import_from_file(client, path, progress=lambda n: bar.advance("sent", n))
    bar.close()
    summary = report.model_dump(mode="json")
    if args.report:
        Path(args.report).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"{path}: {report.persons} persons ({report.persons_created} new, {report.persons_existing} "
            f"already here), {report.faces} samples: imported {report.faces_imported}, skipped "
            f"{report.faces_skipped} (already there), refused {report.faces_refused}"
            + ("; re-embedded with this service's model" if report.reembedded else "")
        )
        if report.refused:
            rows = [(r.person_id, r.image_digest[:12], r.code, r.message) for r in report.refused]
            print(_table(rows, ("person", "photo sha256", "code", "message")))
    return 1 if report.faces_refused else 0


def _cmd_export(args: argparse.Namespace) -> int:
    from clients.gallery_archive import export_to_file
    from clients.progress import ProgressBar

    path = Path(args.file)
    if path.is_dir():
        print(f"activeface export: {path} is a folder; name the archive file to write", file=sys.stderr)
        return 2
    bar = ProgressBar(total=None, unit="MiB", scale=_MIB, every=64 * _MIB)
    with _client(args) as client:
        size = export_to_file(client, path, progress=lambda n: bar.advance("received", n))
    bar.close()
    print(json.dumps({"archive": str(path), "bytes": size}) if args.json else f"{path}: {size} bytes")
    return 0


def _import_folder(args: argparse.Namespace, root: Path) -> int:
    from clients.folder_import import import_folder, person_folders
    from clients.progress import ProgressBar

    prog = f"activeface {args.command}"
    folders = person_folders(root)
    if not folders:
        print(f"{prog}: no <person>/<photos> folders under {root}", file=sys.stderr)
        return 2
    bar = ProgressBar(
        total=sum(len(photos) for _, photos in folders), unit="photos", every=args.progress_every
    )
    with _client(args) as client:
        report = import_folder(
            client,
            root,
            new=args.new,
            force=args.force,
            concurrency=args.concurrency,
            progress=bar,
            folders=folders,
        )
    bar.close()
    summary = report.as_dict()
    if args.report:
        Path(args.report).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        rows = [(p.name, p.person_id, p.status, p.imported, p.skipped, p.refused) for p in report.persons]
        print(_table(rows, ("person", "id", "status", "imported", "skipped", "refused")))
        print(
            f"\n{report.photos} photos: imported {report.imported}, "
            f"skipped {report.skipped} (already there), refused {len(report.refused)}; "
            f"{summary['persons_created']} persons created, "
            f"{summary['persons_found']} found; {report.seconds:.1f} s"
        )
        if report.refused:
            reasons = ", ".join(f"{code} {n}" for code, n in report.refused_by_reason().items())
            print(f"refused by reason: {reasons}")
            refused = [(r.photo, r.code, r.message) for r in report.refused]
            print(_table(refused, ("photo", "code", "message")))
    if report.aborted:
        print(f"{prog}: stopped after {bar.done}/{report.photos} photos: {report.aborted}", file=sys.stderr)
    return 1 if report.aborted or report.refused else 0


def _cmd_recognize(args: argparse.Namespace) -> int:
    if not Path(args.image).is_file():
        print(f"activeface recognize: {args.image} is not a file", file=sys.stderr)
        return 2
    with _client(args) as client:
        result = client.recognize(Path(args.image))
    if args.json:
        print(result.model_dump_json(indent=2))
        return 0
    rows = [
        (
            i,
            " ".join(f"{v:.0f}" for v in face.box),
            face.identity.name if face.identity else "unknown",
            face.identity.person_id if face.identity else "-",
            f"{face.distance:.3f}" if face.distance is not None else "-",
            f"{face.frc:.3f}",
            "-" if face.confidence is None else f"{face.confidence:.3f}",
            f"{face.pose.yaw:+.1f}",
        )
        for i, face in enumerate(result.faces)
    ]
    width, height = result.image_size
    print(f"{args.image}: {width}×{height}, {len(result.faces)} face(s), threshold {result.threshold:.3f}")
    if rows:
        print(_table(rows, ("#", "box x y w h", "name", "person id", "distance", "frc", "confidence", "yaw")))
    return 0


def _cmd_persons(args: argparse.Namespace) -> int:
    with _client(args) as client:
        persons = list(client.iter_persons())
    if args.json:
        print(json.dumps([p.model_dump(mode="json") for p in persons], indent=2))
        return 0
    rows = [(p.id, p.name, p.face_count, p.created_at.isoformat(timespec="seconds")) for p in persons]
    print(_table(rows, ("id", "name", "faces", "created")))
    print(f"{len(persons)} person(s)")
    return 0


def _cmd_loadtest(args: argparse.Namespace) -> int:
    import asyncio

    from clients.loadtest import LoadTestConfig, find_images, run_loadtest

    images = find_images(args.images)
    if not images:
        print(f"activeface loadtest: no images found at {args.images}", file=sys.stderr)
        return 2
    try:
        config = LoadTestConfig(
            url=args.url,
            api_key=args.api_key,
            robots=args.robots,
            duration_s=args.duration,
            requests=args.requests,
            images=images,
            scenario=args.scenario,
            allow_remote=args.allow_remote,
        )
    except ValueError as exc:
        print(f"activeface loadtest: {exc}", file=sys.stderr)
        return 2
    report = asyncio.run(run_loadtest(config))
    print(json.dumps(report.to_dict(), indent=2) if args.json else report.format_text())
    return 1 if report.errors else 0


def _sdk_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", default=DEFAULT_URL, help=f"service root (default {DEFAULT_URL})")
    parser.add_argument(
        "--api-key",
        default=os.environ.get("ACTIVEFACE_API_KEY"),
        help="API key (default $ACTIVEFACE_API_KEY)",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of tables")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def _add_sdk_commands(sub: Any) -> None:
    from clients.loadtest import DEFAULT_IMAGES, MAX_ROBOTS, SCENARIOS

    importer = sub.add_parser(
        "import",
        aliases=["enroll"],
        help="enrol a folder DIR/<person>/<photos>, or import a gallery archive FILE (resumable)",
        description="DIR: one sub-folder per person (named after it), each photo enrolled as a sample. "
        "A re-run skips the persons and photos already there; refused photos are listed with the reason. "
        "FILE: an archive written by `activeface export` (admin key); importing it again skips what is there "
        "already.",
    )
    importer.add_argument("source", metavar="DIR|FILE", help="DIR/<person>/<photos>, or an archive file")
    importer.add_argument(
        "--new",
        action="store_true",
        help="always create a new person (default: add to the oldest existing person of the folder's name)",
    )
    importer.add_argument(
        "--force",
        action="store_true",
        help="enrol photos below the service's quality bar too, flagged (default: refused as low_quality)",
    )
    importer.add_argument(
        "--concurrency", type=_positive_int, default=1, metavar="N", help="persons imported at once"
    )
    importer.add_argument("--report", metavar="FILE", help="also write the summary as JSON to FILE")
    importer.add_argument(
        "--progress-every",
        type=_positive_int,
        default=50,
        metavar="N",
        help="when stderr is not a terminal: a progress line every N photos",
    )
    _sdk_arguments(importer)
    importer.set_defaults(func=_cmd_import)

    exporter = sub.add_parser(
        "export", help="write the whole gallery (persons, samples, embeddings, photos) to an archive FILE"
    )
    exporter.add_argument("file", metavar="FILE", help="the archive to write (a tar; admin key)")
    _sdk_arguments(exporter)
    exporter.set_defaults(func=_cmd_export)

    recognize = sub.add_parser("recognize", help="recognize the faces in one image")
    recognize.add_argument("image")
    _sdk_arguments(recognize)
    recognize.set_defaults(func=_cmd_recognize)

    persons = sub.add_parser("persons", help="list enrolled persons")
    _sdk_arguments(persons)
    persons.set_defaults(func=_cmd_persons)

    loadtest = sub.add_parser("loadtest", help="N concurrent virtual robots against a service")
    _sdk_arguments(loadtest)
    loadtest.add_argument(
        "--robots", type=_positive_int, default=2, help=f"concurrent robots (max {MAX_ROBOTS})"
    )
    bound = loadtest.add_mutually_exclusive_group(required=True)
    bound.add_argument("--duration", type=_positive_float, metavar="S", help="run for S seconds")
    bound.add_argument("--requests", type=_positive_int, metavar="M", help="send M requests in total")
    loadtest.add_argument(
        "--images", default=str(DEFAULT_IMAGES), help="folder (recursive) or glob of frames"
    )
    loadtest.add_argument("--scenario", choices=SCENARIOS, default="recognize")
    loadtest.add_argument("--allow-remote", action="store_true", help="permit a non-loopback --url")
    loadtest.set_defaults(func=_cmd_loadtest)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="activeface", description="ActiveFace tools")
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="serve the HTTP API")
    serve.add_argument("--host")
    serve.add_argument("--port", type=int)
    serve.set_defaults(func=_cmd_serve)

    new_key = sub.add_parser("new-key", help="make an API key: prints the key, then its configuration line")
    new_key.add_argument("--id", required=True, help="key id shown in logs, e.g. robot-7")
    new_key.add_argument("--role", required=True, choices=["robot", "operator", "admin"])
    new_key.set_defaults(func=_cmd_new_key)

    calibrate = sub.add_parser(
        "calibrate", help="refit the confidence model (and report the threshold) on a labelled folder"
    )
    calibrate.add_argument("folder", help="DIR/<person>/<images>")
    calibrate.add_argument(
        "--background",
        default=None,
        help="DIR/<person>/<images> of other people (the site's usual strangers): the cohort background",
    )
    calibrate.add_argument("--target-far", type=float, default=None, help="max false-accept rate")
    calibrate.add_argument(
        "--out", default=None, help="where to write the refitted model (default <data_dir>/confidence.json)"
    )
    calibrate.set_defaults(func=_cmd_calibrate)

    reembed = sub.add_parser(
        "reembed", help="offline: re-embed the gallery's stored images with the configured embedder"
    )
    reembed.set_defaults(func=_cmd_reembed)

    augment = sub.add_parser(
        "augment",
        help="offline: add the configured synthetic samples (rendered views) to an existing gallery; "
        "idempotent",
    )
    augment.add_argument("--progress-every", type=_positive_int, default=50, help="samples per progress line")
    augment.set_defaults(func=_cmd_augment)

    evaluate = sub.add_parser(
        "eval",
        add_help=False,
        help="evaluate recognition policies on a manifest.csv dataset (activeface eval --help)",
    )
    evaluate.set_defaults(func=_cmd_eval)

    _add_sdk_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None, *, http_client: httpx.Client | None = None) -> int:
    """Run the CLI. ``http_client`` (tests, embedding) carries the SDK commands' calls, e.g. a TestClient.

    SDK errors are printed as one line (status, code, message, request id) with exit status 1.
    """
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s %(message)s")
    parser = build_parser()
    # Only eval takes options this parser does not know: they are the evaluation's own (evaluation.cli).
    args, extra = parser.parse_known_args(argv)
    if extra and args.command != "eval":
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    args.eval_argv = extra
    args._http_client = http_client
    try:
        return int(args.func(args))
    except Exception as exc:
        # Report SDK failures (service down, 404, ...) without a traceback; anything else is a bug.
        from clients.sdk import ActiveFaceError

        if not isinstance(exc, ActiveFaceError):
            raise
        print(f"activeface {args.command}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
