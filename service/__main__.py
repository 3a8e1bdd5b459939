"""``python -m service --host 127.0.0.1 --port 8080``: serve the API with uvicorn."""

from __future__ import annotations

import argparse
import ctypes
import os
import sys

import uvicorn

from service.app import create_app
from service.config import SettingsError, get_settings
from service.observability import configure_logging

_M_ARENA_MAX = -8  # glibc's mallopt parameter number


def limit_malloc_arenas(arenas: int) -> bool:
    """Cap glibc's malloc arenas (like MALLOC_ARENA_MAX) before the server starts its threads.

    glibc gives each thread that contends for the heap its own arena (up to 8 per core), and the
    request threadpool's arenas fragment: under a 16-robot soak RSS rose 7 % in steps and stayed there,
    against +0.5 % (and 55 MB less) with 2 arenas, at no measurable cost in latency. Returns False
    where there is no glibc (musl, macOS) or ``arenas`` is 0 (keep the default).
    """
    if arenas <= 0 or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_ARENA_MAX, arenas))
    except (OSError, AttributeError):
        return False


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m service", description="Serve the ActiveFace API.")
    parser.add_argument("--host", default=None, help="bind address (default from ACTIVEFACE_HOST, 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="port (default from ACTIVEFACE_PORT, 8080)")
    parser.add_argument(
        "--data-dir", default=None, help="gallery and model cache directory (ACTIVEFACE_DATA_DIR)"
    )
    parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes")
    args = parser.parse_args(argv)
    overrides = {
        k: v for k, v in {"host": args.host, "port": args.port, "data_dir": args.data_dir}.items() if v
    }
    try:
        settings = get_settings(**overrides)
    except SettingsError as exc:
        # Configuration mistakes (e.g. a public bind without API keys) end the process with the reason.
        print(f"activeface: invalid settings: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    configure_logging(level=settings.log_level, json_lines=settings.log_json)
    limit_malloc_arenas(settings.malloc_arenas)
    if settings.malloc_arenas:
        # Worker processes (--workers) start fresh; glibc reads the variable when they do.
        os.environ.setdefault("MALLOC_ARENA_MAX", str(settings.malloc_arenas))
    if args.workers > 1:
        # Worker processes build their own app from the environment, so pass the overrides that way.
        os.environ.update({f"ACTIVEFACE_{k.upper()}": str(v) for k, v in overrides.items()})
        target: object = "service.app:create_app"
    else:
        target = create_app(settings)
    uvicorn.run(
        target,  # type: ignore[arg-type]
        factory=args.workers > 1,
        workers=args.workers if args.workers > 1 else None,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level.lower(),
        access_log=False,  # the app logs one JSON line per request itself (with request id and key id)
        log_config=None,  # keep configure_logging's JSON handler; uvicorn's would print plain text
    )


if __name__ == "__main__":
    main()
