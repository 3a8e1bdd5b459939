"""Hostile input against a live server: what a 1 GB body and a burst of huge decodes cost in memory,
and issue 20's probes (metrics, snapshots, models, disconnects, edge values) with their 5xx count.

    python bench/hostile_input.py [--body-mb 1024] [--decodes 8] [--side 6000] [--json]
                                  [--sections bodies,decodes,round3]

Starts ``python -m service`` (API keys configured) on a free loopback port with a temporary data dir and
measures the server's peak RSS (``VmHWM`` of ``/proc/<pid>/status``) around each attack:

1. **Keyless bodies.** ``--body-mb`` MB streamed without a key to every route that takes a body, once
   with ``Content-Length`` and once chunked. The server must answer 401 (413 for a declared length past
   the limit) before reading the body, so its peak RSS must not grow (target < 50 MB).
2. **A keyed chunked body past the limit** (``--body-mb`` MB to ``/v1/persons``): cut at the limit, 413.
3. **Concurrent huge decodes.** ``--decodes`` concurrent ``/v1/recognize`` uploads of a flat
   ``--side``×``--side`` JPEG (36 MP for 6000), once with the default decode memory budget (512 MB) and
   once with the budget effectively off (in a second server), side by side in one run.

4. **Issue 20's probes** (``round3``): 1,000 keyless made-up methods and paths (``/metrics`` must not
   grow), clients hanging up mid-body on the JSON frame routes (499, never 5xx), an operator watching a
   robot's session, moves reported where none was asked, a 5,000-character id, ``Accept`` q-values,
   invisible and bidi person names; then restarts over damaged index snapshots (each must answer ready
   and name person01's photo person01), and starts with a NaN confidence model and with bad settings
   (each must refuse, naming the file or the variables). Every answer's status is counted: the 5xx
   count, and the server's own 5xx series in ``/metrics``, must be 0.

Prints tables (or JSON). Loopback only; every server is stopped on exit.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import faiss
import httpx
import numpy as np

from service.auth import generate_key, hash_key_line

REPO = Path(__file__).resolve().parents[1]

HOST = "127.0.0.1"
ROUTES = ("/v1/persons", "/v1/persons/abc", "/v1/recognize", "/v1/next-move", "/v1/persons/abc/faces")
FIXTURES = REPO / "tests" / "fixtures" / "pointing04"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        return int(sock.getsockname()[1])


def _status_mb(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"{field} missing for pid {pid}")


def _environment(*, key: str, data: str, env: dict[str, str]) -> dict[str, str]:
    # One key per role, all derived from ``key``: the operator's is ``key`` itself.
    lines = [hash_key_line(key_id=role, role=role, key=_role_key(key, role)) for role in _ROLES]
    return {
        **os.environ,
        "ACTIVEFACE_DATA_DIR": data,
        "ACTIVEFACE_MODEL_CACHE_DIR": str(REPO / ".activeface" / "models"),
        "ACTIVEFACE_API_KEYS": json.dumps(lines),
        "ACTIVEFACE_LOG_LEVEL": "WARNING",
        "OMP_NUM_THREADS": "1",
        **env,
    }


_ROLES = ("robot", "operator", "admin")


def _role_key(key: str, role: str) -> str:
    return key if role == "operator" else f"{key}-{role}"


@contextmanager
def server(*, key: str, env: dict[str, str], data_dir: Path | None = None) -> Iterator[tuple[str, int]]:
    """``python -m service`` on a free port; over ``data_dir`` (kept) or a temporary one."""
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="activeface-hostile-") as scratch:
        data = str(data_dir or scratch)
        environment = _environment(key=key, data=data, env=env)
        process = subprocess.Popen(
            [sys.executable, "-m", "service", "--host", HOST, "--port", str(port)],
            cwd=REPO,
            env=environment,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            url = f"http://{HOST}:{port}"
            deadline = time.monotonic() + 180
            while True:
                try:
                    if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if process.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("the server did not start")
                time.sleep(0.3)
            yield url, process.pid
        finally:
            process.terminate()
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()


def _stream(port_url: str, path: str, *, megabytes: int, chunked: bool, headers: dict[str, str]) -> int:
    """Send a body of ``megabytes`` MB over a raw socket; returns the status the server answered."""
    host, port = port_url.removeprefix("http://").split(":")
    total = megabytes << 20
    lines = [f"POST {path} HTTP/1.1", f"Host: {host}", "Content-Type: application/json"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    lines.append("Transfer-Encoding: chunked" if chunked else f"Content-Length: {total}")
    block = b"x" * (1 << 20)
    with socket.create_connection((host, int(port)), timeout=30) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        sent = 0
        try:
            while sent < total:
                payload = (b"%x\r\n" % len(block)) + block + b"\r\n" if chunked else block
                sock.sendall(payload)
                sent += len(block)
            if chunked:
                sock.sendall(b"0\r\n\r\n")
        except OSError:
            pass  # the server answered and closed without reading the rest: the point
        sock.settimeout(10)
        answer = b""
        try:
            while b"\r\n" not in answer:
                chunk = sock.recv(4096)
                if not chunk:
                    break
                answer += chunk
        except OSError:
            pass
    return int(answer.split(b" ", 2)[1]) if answer.startswith(b"HTTP/") else 0


def _flat_jpeg(side: int) -> bytes:
    image = np.full((side, side, 3), 128, np.uint8)
    return bytes(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 50])[1].tobytes())


def _concurrent_decodes(url: str, pid: int, *, key: str, data: bytes, count: int) -> dict[str, Any]:
    before = _status_mb(pid, "VmHWM")
    statuses: list[int] = []
    lock = threading.Lock()

    def one() -> None:
        response = httpx.post(
            f"{url}/v1/recognize",
            files={"image": ("big.jpg", data, "image/jpeg")},
            headers={"X-API-Key": key},
            timeout=120,
        )
        with lock:
            statuses.append(response.status_code)

    threads = [threading.Thread(target=one) for _ in range(count)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return {
        "peak_growth_mb": round(_status_mb(pid, "VmHWM") - before, 1),
        "seconds": round(time.perf_counter() - start, 2),
        "statuses": sorted(statuses),
    }


# --- issue 20's probes ----------------------------------------------------------------------------------


class _Probes:
    """Sends probes, records each (what, expected, got, ok) and every status seen."""

    def __init__(self, url: str, key: str) -> None:
        self.url = url
        self.key = key
        self.rows: list[dict[str, Any]] = []
        self.statuses: list[int] = []
        self.http = httpx.Client(base_url=url, timeout=60)

    def auth(self, role: str) -> dict[str, str]:
        return {"X-API-Key": _role_key(self.key, role)}

    def send(self, method: str, path: str, *, role: str | None = None, **kwargs: Any) -> httpx.Response:
        headers = {**(self.auth(role) if role else {}), **kwargs.pop("headers", {})}
        response = self.http.request(method, path, headers=headers, **kwargs)
        self.statuses.append(response.status_code)
        return response

    def check(self, what: str, expected: str, got: Any, ok: bool) -> None:
        self.rows.append({"probe": what, "expected": expected, "got": got, "ok": bool(ok)})

    def series(self) -> tuple[int, int]:
        """(series in /metrics, how many of the request counters have a 5xx status)."""
        text = self.send("GET", "/metrics", role="admin").text
        lines = [line for line in text.splitlines() if line and not line.startswith("#")]
        errors = [
            line
            for line in lines
            if line.startswith("activeface_http_requests_total{") and 'status="5' in line
        ]
        return len(lines), len(errors)


def _frame(name: str) -> dict[str, tuple[str, bytes, str]]:
    path = next(FIXTURES.glob(f"*/{name}"))
    return {"image": (name, path.read_bytes(), "image/jpeg")}


def _hang_up(url: str, path: str, key: str) -> None:
    """Content-Length 100000, 20 bytes of a JSON body, close: a client gone mid-body."""
    host, port = url.removeprefix("http://").split(":")
    head = (
        f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
        f"Content-Length: 100000\r\nX-API-Key: {key}\r\n\r\n"
    )
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(head.encode() + b'{"image_base64": "AA')


def _live_probes(probes: _Probes) -> None:
    def made_up(i: int) -> None:
        probes.send(f"FOOBAR{i}" + "X" * (i % 64), "/healthz")
        probes.send(f"M{i}", f"/v1/persons/{i}/faces/{i}")

    for i in range(3):  # the series these routes and statuses have, once
        made_up(i)
    probes.series()  # the scrape's own series exist from the second scrape on
    before, _ = probes.series()
    for i in range(3, 1003):
        made_up(i)
    after, _ = probes.series()
    probes.check(
        "1,000 keyless made-up methods and paths", "series +0", f"series {after - before:+d}", after == before
    )

    for path in ("/v1/recognize", "/v1/verify", "/v1/next-move", "/v1/synthesize"):
        _hang_up(probes.url, path, _role_key(probes.key, "robot"))
    time.sleep(1.0)
    metrics = probes.send("GET", "/metrics", role="admin").text
    closed = sum(
        float(line.rsplit(" ", 1)[1])
        for line in metrics.splitlines()
        if line.startswith("activeface_http_requests_total{") and 'status="499"' in line
    )
    probes.check(
        "4 clients gone mid-body (JSON frame routes)", "4 × 499, no 5xx", f"{closed:.0f} × 499", closed == 4
    )

    person = probes.send("POST", "/v1/persons", role="operator", json={"name": "person01"}).json()["id"]
    probes.send("POST", f"/v1/persons/{person}/faces", role="operator", files=_frame("person01146+0+0.jpg"))
    started = probes.send(
        "POST", "/v1/next-move", role="robot", files=_frame("person02143+0-45.jpg"), data={"stop": "paper"}
    ).json()
    sid = started["session_id"]
    watched = probes.send("GET", f"/v1/sessions/{sid}", role="operator").status_code
    driven = probes.send(
        "POST",
        "/v1/next-move",
        role="operator",
        files=_frame("person02144+0-30.jpg"),
        data={"session_id": sid},
    ).status_code
    probes.check(
        "operator reads / drives a robot's session",
        "200 / 404",
        f"{watched} / {driven}",
        (watched, driven) == (200, 404),
    )
    first = probes.send(
        "POST",
        "/v1/next-move",
        role="robot",
        files=_frame("person02143+0-45.jpg"),
        data={"moved_deg": "90", "moved_pitch_deg": "-90"},
    ).status_code
    answer = probes.send(
        "POST",
        "/v1/next-move",
        role="robot",
        files=_frame("person02144+0-30.jpg"),
        data={"session_id": sid, "moved_pitch_deg": "30"},
    )
    # A yaw-only session never asks a pitch move, so a reported one is ignored (documented): it must not
    # reach the session's totals, as it used to.
    pitch_total = answer.json().get("total_pitch_change_deg") if answer.status_code == 200 else None
    probes.check(
        "moves on a first frame / pitch on a yaw-only session",
        "422 / 200, pitch total 0",
        f"{first} / {answer.status_code}, pitch total {pitch_total}",
        (first, answer.status_code, pitch_total) == (422, 200, 0.0),
    )
    long_id = probes.send("GET", "/v1/persons/" + "x" * 5000, role="operator")
    probes.check(
        "a 5,000-character id",
        "404, < 1,200 bytes",
        f"{long_id.status_code}, {len(long_id.content)} bytes",
        long_id.status_code == 404 and len(long_id.content) < 1200,
    )
    accept = probes.send(
        "POST",
        "/v1/synthesize",
        role="robot",
        files=_frame("person01146+0+0.jpg"),
        data={"yaw_deltas": "15"},
        headers={"Accept": "image/png;q=0, application/json"},
    )
    kind = accept.headers.get("content-type", "").split(";")[0]
    probes.check(
        "Accept: image/png;q=0, application/json", "application/json", kind, kind == "application/json"
    )
    names = [
        probes.send("POST", "/v1/persons", role="operator", json={"name": n}).status_code
        for n in ("\u200b", "a\u202eb")
    ]
    probes.check("names U+200B / with U+202E", "422 / 422", " / ".join(map(str, names)), names == [422, 422])
    headers = probes.send("GET", "/healthz").headers
    sniff = (
        headers.get("x-content-type-options") == "nosniff" and headers.get("referrer-policy") == "no-referrer"
    )
    probes.check("nosniff and Referrer-Policy", "on every answer", "yes" if sniff else "no", sniff)


def _swap_persons(snap: Path) -> None:
    persons = np.load(snap / "persons.npy")
    np.save(snap / "persons.npy", persons[::-1].copy())


_SNAPSHOT_DAMAGES: dict[str, Any] = {
    "meta.json []": lambda snap: (snap / "meta.json").write_text("[]"),
    "meta.json null": lambda snap: (snap / "meta.json").write_text("null"),
    'meta.json "x"': lambda snap: (snap / "meta.json").write_text('"x"'),
    "synthetic.npy [0.5]": lambda snap: np.save(snap / "synthetic.npy", np.array([0.5])),
    "index of another dimension": lambda snap: faiss.write_index(
        faiss.IndexIDMap2(faiss.IndexFlatL2(64)), str(snap / "index.faiss")
    ),
    "person ids swapped": _swap_persons,
}


def _restart_probes(key: str, rows: list[dict[str, Any]], statuses: list[int]) -> None:
    with tempfile.TemporaryDirectory(prefix="activeface-snapshot-") as folder:
        data = Path(folder)
        with server(key=key, env={}, data_dir=data) as (url, _):
            probes = _Probes(url, key)
            ids = {}
            for name in ("person01", "person02"):
                ids[name] = probes.send("POST", "/v1/persons", role="operator", json={"name": name}).json()[
                    "id"
                ]
                probes.send(
                    "POST",
                    f"/v1/persons/{ids[name]}/faces",
                    role="operator",
                    files=_frame(f"{name}146+0+0.jpg"),
                )
            statuses += probes.statuses
        (snap,) = (data / "index").glob("gallery-*")
        pristine = data.with_name(data.name + "-pristine")
        shutil.copytree(snap, pristine)
        try:
            for what, damage in _SNAPSHOT_DAMAGES.items():
                shutil.rmtree(snap)
                shutil.copytree(pristine, snap)
                damage(snap)
                with server(key=key, env={}, data_dir=data) as (url, _):
                    probes = _Probes(url, key)
                    ready = probes.send("GET", "/readyz").json()["checks"]["index"]
                    answer = probes.send(
                        "POST", "/v1/recognize", role="robot", files=_frame("person01147+0+15.jpg")
                    )
                    identity = (
                        (answer.json()["faces"] or [{}])[0].get("identity")
                        if answer.status_code == 200
                        else None
                    )
                    named = next((n for n, i in ids.items() if identity and identity["person_id"] == i), None)
                    rows.append(
                        {
                            "probe": f"restart over a snapshot with {what}",
                            "expected": "ok (2 faces), person01",
                            "got": f"{ready}, {answer.status_code} {named}",
                            "ok": ready == "ok (2 faces)" and named == "person01",
                        }
                    )
                    statuses += probes.statuses
        finally:
            shutil.rmtree(pristine, ignore_errors=True)


def _refused_start(key: str, env: dict[str, str]) -> tuple[int, str]:
    """Exit code and stderr of a ``python -m service`` that is expected to refuse to start."""
    with tempfile.TemporaryDirectory(prefix="activeface-refused-") as data:
        process = subprocess.run(
            [sys.executable, "-m", "service", "--host", HOST, "--port", str(_free_port())],
            cwd=REPO,
            env=_environment(key=key, data=data, env=env),
            capture_output=True,
            text=True,
            timeout=180,
        )
    return process.returncode, process.stderr


def _start_probes(key: str, rows: list[dict[str, Any]]) -> None:
    from service.calibration import load_model

    with tempfile.TemporaryDirectory(prefix="activeface-model-") as folder:
        model = load_model().to_dict()
        model["weights"][0] = float("nan")  # format 3: one weight per feature, then the bias
        path = Path(folder) / "nan-model.json"
        path.write_text(json.dumps(model))
        code, err = _refused_start(key, {"ACTIVEFACE_CONFIDENCE_MODEL_PATH": str(path)})
        rows.append(
            {
                "probe": "start with a NaN confidence model",
                "expected": "refused, naming the file",
                "got": f"rc {code}, file named: {str(path) in err}",
                "ok": code != 0 and str(path) in err,
            }
        )
    code, err = _refused_start(key, {"ACTIVEFACE_TARGET_FAR": "nan", "ACTIVEFACE_THETA_DEG": "-3"})
    named = "ACTIVEFACE_TARGET_FAR" in err and "ACTIVEFACE_THETA_DEG" in err
    rows.append(
        {
            "probe": "ACTIVEFACE_TARGET_FAR=nan ACTIVEFACE_THETA_DEG=-3",
            "expected": "rc 2, both named",
            "got": f"rc {code}, both named: {named}",
            "ok": code == 2 and named,
        }
    )


def round3(key: str) -> dict[str, Any]:
    """Issue 20's probes; returns their rows, the count of 5xx answers and of 5xx series in /metrics."""
    with server(key=key, env={}) as (url, _):
        probes = _Probes(url, key)
        _live_probes(probes)
        _, error_series = probes.series()
        rows, statuses = probes.rows, probes.statuses
    _restart_probes(key, rows, statuses)
    _start_probes(key, rows)
    return {
        "rows": rows,
        "answers": len(statuses),
        "answers_5xx": sum(1 for s in statuses if s >= 500),
        "metrics_5xx_series": error_series,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--body-mb", type=int, default=1024)
    parser.add_argument("--decodes", type=int, default=8)
    parser.add_argument("--side", type=int, default=6000)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--sections", default="bodies,decodes,round3", help="comma-separated subset to run")
    args = parser.parse_args(argv)
    sections = set(args.sections.split(","))
    key = generate_key()
    probes = round3(key) if "round3" in sections else None
    if probes is not None and not args.json:
        print("| probe | expected | got | ok |")
        print("| :--- | :--- | :--- | :---: |")
        for row in probes["rows"]:
            print(
                f"| {row['probe']} | {row['expected']} | {row['got']} | {'yes' if row['ok'] else '**no**'} |"
            )
        print()
        print(
            f"{probes['answers']} answers, {probes['answers_5xx']} of them 5xx; "
            f"5xx series in /metrics: {probes['metrics_5xx_series']}"
        )
        print()
    if not sections & {"bodies", "decodes"}:
        if args.json:
            print(json.dumps({"round3": probes}, indent=2))
        return 0
    rows: list[dict[str, Any]] = []
    with server(key=key, env={}) as (url, pid):
        for chunked in (False, True):
            for path in ROUTES:
                before = _status_mb(pid, "VmHWM")
                status = _stream(url, path, megabytes=args.body_mb, chunked=chunked, headers={})
                rows.append(
                    {
                        "attack": f"keyless {args.body_mb} MB {'chunked' if chunked else 'declared'}",
                        "route": path,
                        "status": status,
                        "peak_rss_growth_mb": round(_status_mb(pid, "VmHWM") - before, 1),
                    }
                )
        before = _status_mb(pid, "VmHWM")
        status = _stream(url, "/v1/persons", megabytes=args.body_mb, chunked=True, headers={"X-API-Key": key})
        rows.append(
            {
                "attack": f"keyed {args.body_mb} MB chunked",
                "route": "/v1/persons",
                "status": status,
                "peak_rss_growth_mb": round(_status_mb(pid, "VmHWM") - before, 1),
            }
        )
        data = _flat_jpeg(args.side)
        budgeted = _concurrent_decodes(url, pid, key=key, data=data, count=args.decodes)
    with server(key=key, env={"ACTIVEFACE_DECODE_MEMORY_BUDGET_MB": str(1 << 20)}) as (url, pid):
        unbounded = _concurrent_decodes(url, pid, key=key, data=data, count=args.decodes)
    decodes = [
        {"budget": "512 MB (default)", **budgeted},
        {"budget": "off (1 TB)", **unbounded},
    ]
    if args.json:
        print(
            json.dumps(
                {"bodies": rows, "decodes": decodes, "jpeg_bytes": len(data), "round3": probes}, indent=2
            )
        )
        return 0
    print("| attack | route | status | peak RSS growth MB |")
    print("| :--- | :--- | ---: | ---: |")
    for row in rows:
        print(f"| {row['attack']} | `{row['route']}` | {row['status']} | {row['peak_rss_growth_mb']} |")
    print()
    side = args.side
    print(f"{args.decodes} concurrent /v1/recognize of a {side}×{side} flat JPEG ({len(data) // 1024} KB):")
    print()
    print("| decode budget | peak RSS growth MB | seconds | statuses |")
    print("| :--- | ---: | ---: | :--- |")
    for row in decodes:
        print(f"| {row['budget']} | {row['peak_growth_mb']} | {row['seconds']} | {row['statuses']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
