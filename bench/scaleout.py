"""Scale-out scenarios on this machine: several replicas sharing one PostgreSQL and one Redis.

    python -m bench.scaleout [--robots 16] [--sessions 3] [--trials 20] [--repeat 3] [--only NAME,...]

Needs PostgreSQL (``ACTIVEFACE_TEST_POSTGRES_URL``, default postgresql://postgres@127.0.0.1:5432/test),
Redis (``ACTIVEFACE_TEST_REDIS_URL``, default redis://127.0.0.1:6379/0) and the ``redis-server`` binary.
Every run uses a schema and a key prefix of its own, dropped at the end; the Redis that is stopped is a
private ``redis-server`` on another port, and PostgreSQL is "stopped" for a replica by cutting a TCP proxy
between the two (the shared servers are never stopped). Scenarios (``--only``):

* ``consistency`` — ``--robots`` virtual robots, ``--sessions`` sessions each, over 3 replicas, each
  frame to the next replica: the decisions must equal those of one embedded process (SQLite, in-memory).
* ``propagation`` — enroll through replica 1, time until replicas 2 and 3 recognize; delete through 3,
  time until 1 and 2 no longer do (must be < 1 s).
* ``kill`` — SIGKILL replica 2 a third into the same load: robots fail over, no session is lost, the
  decisions still match; the killed replica restarts and serves.
* ``nginx`` — the same kill, with every robot talking to ONE URL: nginx running ``deploy/nginx.conf``
  (upstreams rewritten to the local replicas). Skipped unless an nginx binary is found (``--nginx``).
* ``redis`` / ``postgres`` — the backend outages (status and Retry-After of every endpoint, recovery).
* ``durability`` — ``--trials`` times: SIGKILL one server during a burst of enrollments, restart, check
  every acknowledged write (SQLite, then PostgreSQL).
* ``throughput`` — the same robots on 1 replica and on 3 (after a warm-up, ``--repeat`` times each).

Run it as a module from the repository root (``-m`` puts the root on ``sys.path``: the scenarios live in
the ``tests.scaleout`` package, which the suite runs in reduced form). Prints one markdown table per
scenario; exits 1 if any check failed (2 if a backend is missing). Replica logs stay in the run
directory (printed first) when a check fails or with ``--keep``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

# The replica harness lives in tests/ (a package of the checkout, not of the install). ``python -m bench.X``
# from the checkout has it on sys.path; ``python bench/X.py`` has only bench/, so add the checkout.
if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.datasets import Dataset
from tests.scaleout import scenarios as sc
from tests.scaleout.fleet import RobotSpec, Step, load_fixture_dataset, robot_specs
from tests.scaleout.harness import (
    POSTGRES_URL,
    REDIS_URL,
    BackendMissing,
    Nginx,
    check_postgres,
    check_redis,
    prepare_models,
)

SCENARIOS = ("consistency", "propagation", "kill", "nginx", "redis", "postgres", "durability", "throughput")
ON_CLUSTER = {"consistency", "propagation", "kill", "nginx", "throughput"}
NEEDS_REFERENCE = {"consistency", "kill", "nginx"}
ON_FAULT_CLUSTER = {"redis", "postgres"}


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    def cell(value: object) -> str:
        if isinstance(value, float):
            return "∞" if value == float("inf") else f"{value:.3f}" if value < 10 else f"{value:.1f}"
        return str(value)

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


@dataclass
class Run:
    """What every scenario needs, and the verdicts so far (each table is printed as it is made)."""

    args: argparse.Namespace
    run_dir: Path
    models: Path
    dataset: Dataset
    specs: list[RobotSpec]
    expected: dict[str, tuple[Step, ...]] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)

    def check(self, ok: bool, what: str) -> str:
        if not ok:
            self.failures.append(what)
        return "ok" if ok else "FAIL"

    def section(self, title: str, body: str) -> None:
        print(f"\n### {title}\n\n{body}", flush=True)

    def scenario(self, name: str, body: Callable[[], None]) -> None:
        """Run one scenario; an exception fails it (with its message) and the next one still runs."""
        try:
            body()
        except Exception as exc:  # a scenario that crashes is a failed check, not the end of the run
            self.failures.append(f"{name}: {type(exc).__name__}: {exc}")
            print(f"\n### {name}: ERROR\n\n    {type(exc).__name__}: {str(exc)[:2000]}", flush=True)

    @property
    def kill_after(self) -> int:
        """A third of the frames the kill scenario's sessions take in the single-process run."""
        plan = self.specs[: self.args.robots * self.args.sessions]
        return max(1, sum(len(self.expected[s.key]) for s in plan) // 3)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.scaleout", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=16)
    parser.add_argument("--sessions", type=int, default=3, help="sessions per robot (consistency, kill)")
    parser.add_argument("--trials", type=int, default=20, help="durability trials per backend")
    parser.add_argument("--rounds", type=int, default=5, help="propagation rounds")
    parser.add_argument("--repeat", type=int, default=3, help="throughput runs per replica count")
    parser.add_argument("--throughput-sessions", type=int, default=8, help="sessions per robot per run")
    parser.add_argument("--only", default=",".join(SCENARIOS), help=f"comma list of: {', '.join(SCENARIOS)}")
    parser.add_argument("--run-dir", type=Path, default=None, help="logs and data (default: a temp dir)")
    parser.add_argument("--keep", action="store_true", help="keep the run directory even if all passed")
    parser.add_argument("--nginx", default=shutil.which("nginx"), help="nginx binary (nginx scenario)")
    args = parser.parse_args(argv)
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    if only - set(SCENARIOS):
        parser.error(f"unknown scenarios: {', '.join(sorted(only - set(SCENARIOS)))}")
    try:
        check_postgres(POSTGRES_URL)
        check_redis(REDIS_URL)
    except BackendMissing as exc:
        print(f"scaleout: {exc}", file=sys.stderr)
        return 2
    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="activeface-scaleout-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"run directory: {run_dir}  (cores: {os.cpu_count()}, 1 onnxruntime thread per replica)")
    dataset = load_fixture_dataset()
    run = Run(
        args=args,
        run_dir=run_dir,
        models=prepare_models(run_dir / "models"),
        dataset=dataset,
        specs=robot_specs(dataset, 54),  # every (start, policy) pair of the fixture
    )
    started = time.perf_counter()
    if only & NEEDS_REFERENCE:
        t0 = time.perf_counter()
        run.expected = sc.baseline(run_dir=run_dir, models_dir=run.models, dataset=dataset, specs=run.specs)
        frames = sum(len(v) for v in run.expected.values())
        print(f"\nsingle-process reference: {len(run.expected)} sessions, {frames} frames, "
              f"{time.perf_counter() - t0:.1f} s")  # fmt: skip
    if only & ON_CLUSTER:
        with sc.start_cluster(run_dir=run_dir, models_dir=run.models, replicas=3, dataset=dataset) as cluster:
            print(f"3 replicas ready in {cluster.ready_s:.1f} s: {', '.join(map(repr, cluster.replicas))}")
            for name, body in (
                ("consistency", consistency),
                ("propagation", propagation),
                ("kill", kill),
                ("nginx", kill_behind_nginx),
                ("throughput", throughput),
            ):
                if name in only:
                    run.scenario(name, lambda body=body: body(run, cluster))  # type: ignore[misc]
    if only & ON_FAULT_CLUSTER:
        with sc.start_cluster(
            run_dir=run_dir,
            models_dir=run.models,
            replicas=2,
            dataset=dataset,
            private_redis=True,
            pg_proxies=True,
            name="fault",
        ) as cluster:
            if "redis" in only:
                run.scenario("redis", lambda: redis_outage(run, cluster))
            if "postgres" in only:
                run.scenario("postgres", lambda: postgres_outage(run, cluster))
    if "durability" in only:
        run.scenario("durability", lambda: durability(run))
    print(f"\ntotal {time.perf_counter() - started:.0f} s")
    if run.failures:
        print("\nFAILED: " + "; ".join(run.failures))
        print(f"logs kept in {run_dir}")
        return 1
    print("\nall checks passed")
    if not args.keep and args.run_dir is None:
        shutil.rmtree(run_dir, ignore_errors=True)
    return 0


# --- the scenarios' tables --------------------------------------------------------------------------------


def consistency(run: Run, cluster: sc.Cluster) -> None:
    r = sc.consistency(
        cluster,
        run.dataset,
        run.specs,
        run.expected,
        robots=run.args.robots,
        sessions_per_robot=run.args.sessions,
    )
    verdict = run.check(r.matching == r.sessions and r.round_robin_ok, "consistency")
    headers = [
        "robots", "replicas", "sessions", "frames", "frames per replica",
        "consecutive frames on different replicas", "same decisions as 1 process", "sessions in Redis", "s",
        "check",
    ]  # fmt: skip
    row = [
        r.robots, r.replicas, r.sessions, r.frames, "/".join(map(str, r.replicas_used)),
        "yes" if r.round_robin_ok else "NO", f"{r.matching}/{r.sessions}", r.sessions_in_redis, r.seconds,
        verdict,
    ]  # fmt: skip
    extra = "\n\nmismatched: " + ", ".join(r.mismatched) if r.mismatched else ""
    run.section("Round robin over 3 replicas vs one process", table(headers, [row]) + extra)


def propagation(run: Run, cluster: sc.Cluster) -> None:
    r = sc.propagation(cluster, rounds=run.args.rounds)
    verdict = run.check(r.max_enroll_s < 1.0 and r.max_delete_s < 1.0, "propagation")
    rows: list[list[object]] = []
    for name, values in (
        ("enroll via 1 → recognized by 2 and 3", r.enroll_to_visible_s),
        ("delete via 3 → gone on 1 and 2", r.delete_to_gone_s),
    ):
        stats = [statistics.mean(values), statistics.median(values), min(values), max(values)]
        rows.append([name, r.rounds, *stats, verdict])
    run.section(
        "Gallery change propagation (seconds, slowest of the other replicas per round)",
        table(["change", "rounds", "mean", "median", "min", "max", "check (< 1 s)"], rows),
    )


def _kill_ok(r: sc.KillResult) -> bool:
    return r.lost == 0 and not r.mismatched and r.completed == r.sessions and r.restarted_serves


def kill(run: Run, cluster: sc.Cluster) -> None:
    r = sc.replica_kill(
        cluster, run.dataset, run.specs, run.expected,
        robots=run.args.robots, sessions_per_robot=run.args.sessions, kill_after_frames=run.kill_after,
        victim=1,
    )  # fmt: skip
    verdict = run.check(_kill_ok(r), "kill -9 replica")
    headers = [
        "robots", "sessions", "completed", "lost", "decisions differ", "frames failed over",
        "answers recovered from Redis", "restart → ready s", "restarted replica serves", "check",
    ]  # fmt: skip
    row = [
        r.robots, r.sessions, r.completed, r.lost, len(r.mismatched), r.failovers, r.recovered,
        r.restart_ready_s, "yes" if r.restarted_serves else "NO", verdict,
    ]  # fmt: skip
    extra = "\n\nmismatched/lost: " + "; ".join(r.mismatched) if r.mismatched else ""
    title = (
        f"kill -9 {r.victim} under load, robots round-robin themselves "
        f"(after {r.frames_before_kill} of {r.frames} frames)"
    )
    run.section(title, table(headers, [row]) + extra)


def kill_behind_nginx(run: Run, cluster: sc.Cluster) -> None:
    title = "kill -9 behind nginx (deploy/nginx.conf)"
    if not run.args.nginx:
        run.section(title, "skipped: no nginx binary (give --nginx PATH)")
        return
    upstreams = [u.removeprefix("http://") for u in cluster.urls]
    nginx = Nginx(binary=run.args.nginx, run_dir=run.run_dir, upstreams=upstreams)
    checked = nginx.test_config()
    if checked.returncode != 0:
        run.check(False, "nginx -t")
        run.section(title, f"nginx -t failed:\n\n    {checked.stderr}")
        return
    nginx.start()
    try:
        r = sc.replica_kill(
            cluster, run.dataset, run.specs, run.expected,
            robots=run.args.robots, sessions_per_robot=run.args.sessions, kill_after_frames=run.kill_after,
            victim=2, via=[nginx.url],
        )  # fmt: skip
    finally:
        nginx.stop()
    access = (nginx.dir / "stdout.log").read_text(errors="replace").splitlines()
    statuses = [
        line.split("upstream_status=", 1)[1].split(" ", 1)[0] for line in access if "upstream_status=" in line
    ]
    # "upstream_status=502, 200" in nginx's log = it passed the request on to another replica itself.
    passed_on = sum(
        1 for line in access if "upstream_status=" in line and ", " in line.split("upstream_status=")[1]
    )
    bad_gateway = sum(1 for line in access if '" 502 ' in line)
    verdict = run.check(_kill_ok(r), "kill -9 behind nginx")
    headers = [
        "robots", "sessions", "completed", "lost", "decisions differ", "requests via nginx",
        "passed on by nginx", "502 to the robot", "answers recovered from Redis", "check",
    ]  # fmt: skip
    row = [
        r.robots, r.sessions, r.completed, r.lost, len(r.mismatched), len(statuses), passed_on, bad_gateway,
        r.recovered, verdict,
    ]  # fmt: skip
    extra = "\n\nmismatched/lost: " + "; ".join(r.mismatched) if r.mismatched else ""
    run.section(
        f"kill -9 {r.victim} behind nginx (deploy/nginx.conf, nginx -t ok; after {r.frames_before_kill} of "
        f"{r.frames} frames)",
        table(headers, [row])
        + extra
        + "\n\nPassed on = nginx could not connect to the dead replica and sent the request to the next one "
        "(nothing had reached the dead one). A 502 = the replica died with the request in hand; nginx does "
        "not replay a POST, the robot asks GET /v1/sessions/{id} whether its frame was taken.",
    )


def throughput(run: Run, cluster: sc.Cluster) -> None:
    a = run.args
    # Warm-up: one session per robot on every replica, so no run pays first-request costs.
    sc.throughput(cluster.urls, run.dataset, run.specs, robots=a.robots, sessions_per_robot=1)
    runs: dict[int, list[sc.ThroughputResult]] = {1: [], 3: []}
    for _ in range(a.repeat):
        for n in (1, 3):  # interleaved, so drifting machine load hits both alike
            result = sc.throughput(
                cluster.urls[:n],
                run.dataset,
                run.specs,
                robots=a.robots,
                sessions_per_robot=a.throughput_sessions,
            )
            runs[n].append(result)
    rows = []
    for n, results in runs.items():
        fps = [r.frames_per_s for r in results]
        p50 = statistics.median(r.p50_ms for r in results)
        p95 = statistics.median(r.p95_ms for r in results)
        rows.append(
            [
                n,
                a.robots,
                results[0].frames,
                len(results),
                statistics.mean(fps),
                statistics.median(fps),
                min(fps),
                p50,
                p95,
            ]
        )
    headers = [
        "replicas",
        "robots",
        "frames per run",
        "runs",
        "mean fps",
        "median fps",
        "min fps",
        "p50 ms",
        "p95 ms",
    ]
    ratio = statistics.median(r.frames_per_s for r in runs[3]) / statistics.median(
        r.frames_per_s for r in runs[1]
    )
    run.section(
        f"Throughput, next-move frames/s ({os.cpu_count()} cores; same robots, 1 vs 3 replicas)",
        table(headers, rows)
        + f"\n\n3 replicas / 1 replica (median fps): {ratio:.2f}x. Both runs are CPU-bound on the same "
        "cores; what three processes can add is parallelism for the GIL-bound parts of a request "
        "(decoding, JSON, session handling), and what they cost is three copies of the models competing for "
        "cache. Machine load from other work shifts these numbers between runs; the point of this run is "
        "correctness, not speed-up.",
    )


def _probe_rows(
    run: Run, probes: Sequence[sc.Probe], expect: Callable[[sc.Probe], bool]
) -> list[list[object]]:
    return [
        [p.what, p.status, p.retry_after or "-", p.code or "-", run.check(expect(p), p.what)] for p in probes
    ]


def redis_outage(run: Run, cluster: sc.Cluster) -> None:
    r = sc.redis_outage(cluster, run.dataset)

    def expect(p: sc.Probe) -> bool:
        if "recognize" in p.what:
            return p.status == 200
        return p.status == 503 and p.retry_after is not None and p.code == "backend_unavailable"

    rows = _probe_rows(run, r.during, expect)
    name = r.recognize_identity_during
    rows.append(["recognize names the person during the outage", name or "-", "-", "-",
                 run.check(name == "person02", "recognize during Redis outage")])  # fmt: skip
    rows.append([f"redis-server restarted → first 200 from /v1/next-move after {r.recovered_after_s:.3f} s",
                 "-", "-", "-", run.check(r.recovered_after_s < 5, "Redis recovery")])  # fmt: skip
    for i, status in enumerate(r.metrics_during):
        rows.append([f"r{i + 1} GET /metrics", status, "-", "-", "known issue"])
    old = r.old_session_after
    rows.append(["session from before the outage, after restart (no persistence)", old.status, "-",
                 old.code or "-", run.check(old.status == 404, "old session 404")])  # fmt: skip
    run.section(
        "Redis stopped (private redis-server, SIGKILL)",
        table(["request", "status", "Retry-After", "code", "check"], rows)
        + "\n\nKnown issue: /metrics answers 503 while Redis is down (a gauge callback raises and fails the "
        "whole exposition); see deploy/README.md.",
    )


def postgres_outage(run: Run, cluster: sc.Cluster) -> None:
    r = sc.postgres_outage(cluster, run.dataset)

    def expect(p: sc.Probe) -> bool:
        if "recognize" in p.what or "next-move" in p.what:
            return p.status == 200
        return p.status == 503 and p.retry_after is not None and p.code == "backend_unavailable"

    rows = _probe_rows(run, r.during_all, expect)
    for i, name in enumerate(r.recognize_identity_during):
        rows.append([f"r{i + 1} recognize names the person (in-memory index)", name or "-", "-", "-",
                     run.check(name == "person03", f"r{i + 1} recognize, Postgres down")])  # fmt: skip
    for i, status in enumerate(r.readyz_during):
        # Reported, not checked (tests/scaleout/test_faults.py has the strict xfail): deploy/README.md.
        rows.append([f"r{i + 1} GET /readyz", status, "-", "-", "known issue"])
    for i, status in enumerate(r.metrics_during):
        rows.append([f"r{i + 1} GET /metrics", status, "-", "-", "known issue"])
    rows.append(["r2 link restored, r1 still cut: enroll a new person via r2",
                 201 if r.new_person_enrolled_via_other else "failed", "-", "-",
                 run.check(r.new_person_enrolled_via_other, "enroll via r2")])  # fmt: skip
    rows.append(["r1 (still cut) does not know that person yet", "yes" if r.stale_on_cut_replica else "no",
                 "-", "-", run.check(r.stale_on_cut_replica, "r1 stale while cut")])  # fmt: skip
    rows.append([f"r1 link restored → recognizes the new person after {r.catch_up_s:.3f} s", "-", "-", "-",
                 run.check(r.catch_up_s < 10, "r1 catch-up")])  # fmt: skip
    rows.append(["r1 enrollment after restore", r.enroll_after_restore, "-", "-",
                 run.check(r.enroll_after_restore == 201, "r1 enroll after restore")])  # fmt: skip
    run.section(
        "PostgreSQL stopped (every replica's link cut at its TCP proxy)",
        table(["request", "status", "Retry-After", "code", "check"], rows)
        + "\n\nKnown issues: /readyz answers 503 while the database is unreachable although recognition and "
        "sessions still work (it counts faces in the store), and /metrics answers 503 too; see "
        "deploy/README.md.",
    )


def durability(run: Run) -> None:
    rows = []
    for backend in ("sqlite", "postgres"):
        t0 = time.perf_counter()
        r = sc.durability(
            backend=backend,
            run_dir=run.run_dir,
            models_dir=run.models,
            dataset=run.dataset,
            trials=run.args.trials,
        )
        ok = not (r.lost or r.persons_lost or r.half_written or r.integrity_errors or r.index_mismatch)
        rows.append([
            backend, r.trials, r.acknowledged, r.present, r.lost, r.persons_acknowledged, r.persons_lost,
            r.unacknowledged_present, r.half_written, r.index_mismatch, "; ".join(r.integrity_errors) or "ok",
            time.perf_counter() - t0, run.check(ok, f"durability {backend}"),
        ])  # fmt: skip
    headers = [
        "backend", "trials", "acknowledged faces", "present after restart", "lost", "persons acked",
        "persons lost", "committed, not acked", "half-written", "index ≠ store", "integrity", "s", "check",
    ]  # fmt: skip
    run.section(
        "Durability: kill -9 during an enrollment burst (4 clients), restart, check",
        table(headers, rows)
        + "\n\nkill -9 of the server process shows that a 2xx is sent only after the commit and that no "
        "transaction is torn; it does not cut power, so it does not test fsync (synchronous=FULL / "
        "synchronous_commit=on) against an OS crash.",
    )


if __name__ == "__main__":
    raise SystemExit(main())
