"""Liveness from the robot's moves (issue 22): APCER at BPCER = 1 % per attack kind, move size and
degradation, and what ``liveness=required`` costs in moves, through the HTTP API.

    python bench/liveness.py --fit        # series 1: fit the score's weights and the operating point
    python bench/liveness.py              # series 2: the report (docs/results/liveness.md)
    python bench/liveness.py --url http://127.0.0.1:8080 --api-key KEY   # against a running service

Bona fide presentations are Pointing'04 sessions on the virtual robot (:mod:`evaluation.simulator`: a move
brings the robot to the same person's image at the new yaw). Attacks show the robot the session's first
image as a life-size print or screen (``bench/_presentation_attacks.py``: exact perspective at 1 m, f =
500 px; ``flat``, ``bent``, ``screen``, and ``follow``, which the attacker keeps square-on to the robot).
Each degradation of the suite (:mod:`evaluation.degradations`) is applied to every frame the
robot sees, after rendering (it is the camera's).

Liveness sessions (the APCER tables): policy ``static`` with ``liveness=required``, so a first frame the
service would name gets exactly the one move the product asks (``ACTIVEFACE_LIVENESS_MOVE_DEG``, towards
frontal), judged on the frame after it; a first frame it would not name gets no move and no name (counted
apart). Move sizes 30° and 45° (one in-process service per size; with ``--url`` the server's own). Starts,
all from series 2 and all 15 persons, cut to keep the run near 20 minutes on one core: 30° on clean
frames at tilts −15/0/+15 and |yaw| ≤ 45 (315 starts); 45° on clean frames at tilt 0 (105 starts); 30°
under each of the nine degradations at tilt 0 and yaw −30/0/+30 (45 starts). Move cost: the service's
default policy (``pose-steps``, ``stop=settled``) on clean starts at tilt 0, |yaw| ≤ 75 (165) with
``liveness=optional`` and ``required``: the extra moves, real people no longer named, and how often a
flat print still gets a name.

``--fit`` (series 1, same starts and moves, in-process: the same pipeline and feature code as the
service, without HTTP) picks the score's two scales on a grid (the smallest worst-of-flat-and-screen
APCER at 1 % BPCER among the decided sessions; bent and follow are held out) and the operating point at
1 % BPCER on its decided bona fide, and prints them for ``service/active/liveness.py`` ``SCALES`` and
``DEFAULT_LIVENESS_THRESHOLD`` (``Settings.liveness_threshold``).

The gallery: each identity's most frontal series-1 image (protocol (b)'s), so attacks use an enrolled
person's photo. ISO/IEC 30107-3 terms: APCER = share of attack presentations accepted as bona fide
(``live``), BPCER = share of bona fide presentations rejected (``attack`` or ``undecided``).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
import zlib
from collections import defaultdict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from tempfile import TemporaryDirectory

import cv2
import numpy as np
from _presentation_attacks import ATTACKS, DISTANCE_M, FOCAL_PX, render_attack

from clients.sdk import ActiveFaceClient
from evaluation.analysis import labelled_box
from evaluation.datasets import Dataset, DatasetImage, load_dataset
from evaluation.degradations import DEGRADATIONS
from evaluation.simulator import VirtualRobot
from service.active.liveness import MAX_ABS_YAW_DEG, LivenessFeatures, liveness_features, liveness_score
from service.config import Settings

BONA_FIDE = "bona fide"
MOVES = (30.0, 45.0)
TILTS = (-15.0, 0.0, 15.0)
MAX_START_YAW = 45.0
COST_MAX_START_YAW = 75.0
DEGRADED_YAWS = (-30.0, 0.0, 30.0)
BPCER_TARGET = 0.01
_FIT_ATTACKS = ("flat", "screen")
_SCALE_GRID = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0)


def dataset_root() -> Path:
    default = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
    return Path(os.environ.get("ACTIVEFACE_DATASETS", default))


def starts(ds: Dataset, series: str, *, tilts: Sequence[float], max_yaw: float) -> list[DatasetImage]:
    """Session starts: ``series``, those tilts, |yaw| ≤ ``max_yaw``, sorted."""
    chosen = [
        im for im in ds.images if im.series == series and im.tilt_deg in tilts and abs(im.yaw_deg) <= max_yaw
    ]
    return sorted(chosen, key=lambda im: (im.identity, im.tilt_deg, im.yaw_deg))


def _read(image: DatasetImage) -> np.ndarray:
    pixels = cv2.imread(str(image.path), cv2.IMREAD_COLOR)
    if pixels is None:
        raise FileNotFoundError(f"cannot read {image.path}")
    return np.asarray(pixels)


def _seed(*parts: object) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32("|".join(map(str, parts)).encode()))


class Presenter:
    """The frames a robot sees: the person (virtual robot) or an attack built from the first image."""

    def __init__(self, ds: Dataset, start: DatasetImage, kind: str, degradation: str) -> None:
        self.kind, self.degradation, self.start = kind, degradation, start
        self.robot = VirtualRobot(ds, start=start) if kind == BONA_FIDE else None
        self.photo = _read(start)
        self.offset = 0.0
        self.frames = 0

    def frame(self) -> np.ndarray:
        if self.robot is not None:
            image = self.robot.current
            pixels = _read(image)
            box = labelled_box(image)
        else:
            pixels = render_attack(self.photo, self.kind, yaw_change_deg=self.offset)  # type: ignore[arg-type]
            box = labelled_box(self.start)  # the print's face stays about where it was
        self.frames += 1
        if self.degradation != "clean":
            rng = _seed(self.degradation, self.kind, self.start.path.name, self.frames)
            pixels = DEGRADATIONS[self.degradation](pixels, rng, box=box)
        return pixels

    def move(self, yaw_change_deg: float) -> float | None:
        """Make the move; the reported observed-yaw change, or None when it could not be made."""
        if self.robot is not None:
            result = self.robot.move(yaw_change_deg)
            return None if result.could_not_move else result.moved_deg
        self.offset += yaw_change_deg  # nothing stops a robot circling a print
        return yaw_change_deg


def _png(pixels: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".png", pixels)
    if not ok:
        raise ValueError("cannot encode a frame")
    return np.asarray(encoded).tobytes()


@dataclass(frozen=True, slots=True)
class Session:
    kind: str
    degradation: str
    move: float
    score: float | None
    decision: str
    moves: int
    named: bool
    correct: bool
    probed: bool  # a liveness move was asked


def run_session(
    client: ActiveFaceClient,
    presenter: Presenter,
    *,
    person_id: str | None,
    policy: str | None,
    move: float,
    max_steps: int | None,
    liveness: str,
) -> Session:
    reply = client.next_move(_png(presenter.frame()), policy=policy, max_steps=max_steps, liveness=liveness)
    probed = False
    for _ in range(16):
        if reply.done:
            break
        probed = probed or reply.reason == "liveness_move"
        moved = presenter.move(reply.yaw_change_deg)
        reply = client.next_move(
            _png(presenter.frame()),
            session_id=reply.session_id,
            moved_deg=moved if moved is not None else 0.0,
            moved=moved is not None,
        )
    else:
        raise RuntimeError(f"session {reply.session_id} not done after 16 frames")
    named = reply.identity is not None
    if reply.liveness is None:
        raise RuntimeError("the service answered without liveness: it predates issue 22")
    return Session(
        kind=presenter.kind,
        degradation=presenter.degradation,
        move=move,
        score=reply.liveness.score,
        decision=reply.liveness.decision,
        moves=reply.step,
        named=named,
        correct=named and reply.identity is not None and reply.identity.person_id == person_id,
        probed=probed,
    )


# --- the fit (series 1, in-process) ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _View:
    yaw: float | None
    offset_deg: float
    landmarks: tuple[tuple[float, float], ...] | None


def fit(ds: Dataset) -> None:
    from service.core import build_pipeline

    with TemporaryDirectory() as tmp:
        pipeline = build_pipeline(Settings(data_dir=Path(tmp), threads=1))

        def view(pixels: np.ndarray, offset: float) -> _View | None:
            faces = pipeline.analyze(pixels).faces
            if not faces:
                return None
            face = max(faces, key=lambda f: f.detection.box[2] * f.detection.box[3])
            marks = tuple((float(x), float(y)) for x, y in face.detection.landmarks)
            return _View(face.pose.yaw, offset, marks)

        rows: list[tuple[str, float, list[_View]]] = []
        for start in starts(ds, "1", tilts=TILTS, max_yaw=MAX_START_YAW):
            for move in MOVES:
                for kind in (BONA_FIDE, *ATTACKS):
                    presenter = Presenter(ds, start, kind, "clean")
                    first = view(presenter.frame(), 0.0)
                    if first is None:
                        rows.append((kind, move, []))
                        continue
                    # The service's liveness move: towards frontal by the first frame's estimated yaw.
                    side = -1.0 if first.yaw is not None and first.yaw > 0 else 1.0
                    moved = presenter.move(side * move)
                    if moved is None:
                        moved = presenter.move(-side * move)
                    later = view(presenter.frame(), moved) if moved is not None else None
                    rows.append((kind, move, [first] if later is None else [first, later]))
    # Grid over the two scales; rates over decided sessions (BPCER 1 % among the bona fide the check
    # decides): the smallest worst flat/screen APCER. (The frames' yaw limit, MAX_ABS_YAW_DEG, was chosen
    # on series 1 before: wider limits let in near-profile real pairs whose landmarks move like a plane.)
    features = [(k, m, liveness_features(v)) for k, m, v in rows]
    candidates = []
    for scales in ((g, p) for g in _SCALE_GRID for p in _SCALE_GRID):
        bona = [liveness_score(f, scales) for k, _, f in features if k == BONA_FIDE and f is not None]
        cut = _threshold(bona)
        worst = max(_apcer(features, a, scales, cut) for a in _FIT_ATTACKS)
        candidates.append((worst, scales, cut))
    worst, scales, cut = min(candidates)
    limit = MAX_ABS_YAW_DEG
    print(f"series 1, {len(rows)} sessions: MAX_ABS_YAW_DEG = {limit:g}; SCALES = {scales};", end=" ")
    print(f"liveness_threshold = {cut:.4f} (BPCER {BPCER_TARGET:.0%} of the decided bona fide)")
    print()
    print("| presentation | move | sessions | undecided | live at the operating point (of the decided) |")
    print("|---|---|---|---|---|")
    for kind in (BONA_FIDE, *ATTACKS):
        for move in MOVES:
            got = [f for k, m, f in features if k == kind and m == move]
            decided = [liveness_score(f, scales) >= cut for f in got if f is not None]
            share_undecided = _share([f is None for f in got])
            print(f"| {kind} | {move:g}° | {len(got)} | {share_undecided} | {_share(decided)} |")


def _apcer(
    features: Sequence[tuple[str, float, LivenessFeatures | None]],
    kind: str,
    scales: Sequence[float],
    cut: float,
) -> float:
    """Share of the decided ``kind`` attacks scored live at ``cut``."""
    scores = [liveness_score(f, scales) for k, _, f in features if k == kind and f is not None]
    return sum(s >= cut for s in scores) / len(scores) if scores else 0.0


def _threshold(bona_scores: Sequence[float]) -> float:
    """The highest threshold that rejects at most BPCER_TARGET of ``bona_scores`` (rejected: score < it)."""
    ranked = sorted(bona_scores)
    return ranked[math.floor(BPCER_TARGET * len(ranked))] if ranked else 0.0


def _share(flags: Sequence[bool]) -> str:
    return f"{100 * sum(flags) / len(flags):.1f} %" if flags else "–"


# --- the report (series 2, HTTP) ---------------------------------------------------------------------------


@contextmanager
def service_client(url: str | None, api_key: str | None, *, move: float) -> Iterator[ActiveFaceClient]:
    """The service at ``url``, or one built in-process on a temporary gallery whose liveness move is
    ``move`` (driven over HTTP)."""
    if url is not None:
        with ActiveFaceClient(url, api_key=api_key) as client:
            yield client
        return
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp), threads=1, liveness_move_deg=move)
        with (
            TestClient(create_app(settings)) as http,
            ActiveFaceClient("http://testserver", http_client=http) as client,
        ):
            yield client


def enroll(client: ActiveFaceClient, ds: Dataset) -> dict[str, str]:
    """Each identity's most frontal series-1 image; identity → person id."""
    person_of: dict[str, str] = {}
    for identity in sorted({im.identity for im in ds.images}):
        own = [im for im in ds.images if im.identity == identity and im.series == "1"]
        best = min(own, key=lambda im: (abs(im.yaw_deg), abs(im.tilt_deg)))
        person = client.create_person(f"liveness-{identity}")
        client.add_face(person.id, best.path)
        person_of[identity] = person.id
    return person_of


def report(ds: Dataset, *, url: str | None, api_key: str | None, persons: int | None) -> None:
    t0 = time.perf_counter()
    chosen_ids = sorted({im.identity for im in ds.images})[:persons]

    def of(images: list[DatasetImage]) -> list[DatasetImage]:
        return [im for im in images if im.identity in chosen_ids]

    clean = of(starts(ds, "2", tilts=TILTS, max_yaw=MAX_START_YAW))
    level = of(starts(ds, "2", tilts=(0.0,), max_yaw=MAX_START_YAW))
    degraded = [im for im in level if im.yaw_deg in DEGRADED_YAWS]
    costly = of(starts(ds, "2", tilts=(0.0,), max_yaw=COST_MAX_START_YAW))
    sessions: list[Session] = []
    costs: list[tuple[str, str, Session]] = []
    for move in MOVES if url is None else (Settings().liveness_move_deg,):
        main = move == MOVES[0] or url is not None
        with service_client(url, api_key, move=move) as client:
            person_of = enroll(client, ds)
            try:
                plan = [("clean", clean if main else level)]
                if main:
                    plan += [(d, degraded) for d in DEGRADATIONS if d != "clean"]
                for degradation, chosen in plan:
                    for start in chosen:
                        for kind in (BONA_FIDE, *ATTACKS):
                            session = run_session(
                                client,
                                Presenter(ds, start, kind, degradation),
                                person_id=person_of[start.identity],
                                policy="static",
                                move=move,
                                max_steps=None,
                                liveness="required",
                            )
                            sessions.append(session)
                if main:
                    for start in costly:
                        for kind in (BONA_FIDE, "flat"):
                            for mode in ("optional", "required"):
                                session = run_session(
                                    client,
                                    Presenter(ds, start, kind, "clean"),
                                    person_id=person_of[start.identity],
                                    policy=None,
                                    move=move,
                                    max_steps=None,
                                    liveness=mode,
                                )
                                costs.append((kind, mode, session))
            finally:
                for person_id in person_of.values():
                    client.delete_person(person_id)
    print_report(sessions, costs, threshold=Settings().liveness_threshold)
    print(f"\n{len(sessions) + len(costs)} sessions in {time.perf_counter() - t0:.0f} s")


def print_report(
    sessions: Sequence[Session], costs: Sequence[tuple[str, str, Session]], *, threshold: float
) -> None:
    groups: dict[tuple[str, float], dict[str, list[Session]]] = defaultdict(lambda: defaultdict(list))
    for s in sessions:
        if s.probed:
            groups[(s.degradation, s.move)][s.kind].append(s)
    unprobed: dict[tuple[str, float], int] = defaultdict(int)
    totals: dict[tuple[str, float], int] = defaultdict(int)
    for s in sessions:
        totals[(s.degradation, s.move)] += 1
        unprobed[(s.degradation, s.move)] += not s.probed
    print(f"Attacks rendered at {DISTANCE_M:g} m, f = {FOCAL_PX:g} px.", end=" ")
    print("Sessions: policy static, liveness=required;")
    print("only sessions whose first frame would be named get the liveness move (the others are named nobody")
    print("and are left out of the rates; 'no move' counts them over all presentations of the row).\n")
    print(f"APCER at BPCER = {BPCER_TARGET:.0%} (threshold set on that row's decided bona fide scores; an")
    print("undecided attack is not accepted):\n")
    print("| degradation | move | bona fide | no move | bona fide undecided | " + " | ".join(ATTACKS) + " |")
    print("|---|---|---|---|---|" + "---|" * len(ATTACKS))
    for key, by_kind in groups.items():
        degradation, move = key
        bona = by_kind[BONA_FIDE]
        cut = _threshold([s.score for s in bona if s.score is not None])
        cells = [_share([s.score is not None and s.score >= cut for s in by_kind[k]]) for k in ATTACKS]
        undecided = _share([s.score is None for s in bona])
        print(
            f"| {degradation} | {move:g}° | {len(bona)} | {unprobed[key]}/{totals[key]} | {undecided} | "
            + " | ".join(cells)
            + " |"
        )
    print(f"\nAt the service's operating point (ACTIVEFACE_LIVENESS_THRESHOLD = {threshold:g},", end=" ")
    print("fitted on series 1); BPCER over the decided bona fide:\n")
    print("| degradation | move | BPCER | " + " | ".join(f"APCER {k}" for k in ATTACKS) + " |")
    print("|---|---|---|" + "---|" * len(ATTACKS))
    for (degradation, move), by_kind in groups.items():
        bpcer = _share([s.decision == "attack" for s in by_kind[BONA_FIDE] if s.score is not None])
        cells = [_share([s.decision == "live" for s in by_kind[k]]) for k in ATTACKS]
        print(f"| {degradation} | {move:g}° | {bpcer} | " + " | ".join(cells) + " |")
    print("\nMove cost of liveness=required (default policy, clean series 2, tilt 0, |yaw| ≤ 75):\n")
    print("| presentation | liveness | sessions | mean moves | named | named correctly | decision live |")
    print("|---|---|---|---|---|---|---|")
    for kind in (BONA_FIDE, "flat"):
        for mode in ("optional", "required"):
            got = [s for k, m, s in costs if k == kind and m == mode]
            if not got:
                continue
            moves = statistics.fmean(s.moves for s in got)
            print(
                f"| {kind} | {mode} | {len(got)} | {moves:.2f} | {_share([s.named for s in got])} | "
                f"{_share([s.correct for s in got])} | {_share([s.decision == 'live' for s in got])} |"
            )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--fit", action="store_true", help="fit weights and operating point on series 1")
    parser.add_argument("--url", help="a running service (default: one built in-process)")
    parser.add_argument("--api-key", help="robot key for --url")
    parser.add_argument("--persons", type=int, help="starts of the first N persons only (a quick check)")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    ds = load_dataset("pointing04", root=dataset_root())
    if args.fit:
        fit(ds)
    else:
        report(ds, url=args.url, api_key=args.api_key, persons=args.persons)


if __name__ == "__main__":
    main()
