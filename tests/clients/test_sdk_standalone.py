"""The SDK stands alone: its models match the server's OpenAPI, and importing it loads none of the server."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.clients.sdk_codegen import openapi_document, render

REPO = Path(__file__).resolve().parents[2]


def test_sdk_models_are_generated_from_the_current_openapi() -> None:
    committed = (REPO / "clients" / "sdk" / "_schemas.py").read_text()
    assert render(openapi_document()) == committed, (
        "clients/sdk/_schemas.py is stale: run "
        "`.venv/bin/python -m tests.clients.sdk_codegen > clients/sdk/_schemas.py`"
    )


def test_importing_the_sdk_loads_no_server_code_or_model_runtime() -> None:
    probe = (
        "import sys, clients.sdk\n"
        "heavy = sorted(m for m in ('service', 'gallery', 'onnxruntime', 'faiss', 'cv2', 'fastapi') "
        "if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_loading_settings_loads_no_model_runtime() -> None:
    probe = (
        "import sys, service.config\n"
        "print(','.join(m for m in ('onnxruntime', 'cv2', 'faiss') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_gallery_imports_nothing_from_service() -> None:
    offenders = [
        f"{path.relative_to(REPO)}:{number}"
        for path in sorted((REPO / "gallery").rglob("*.py"))
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if line.lstrip().startswith(("from service", "import service"))
    ]
    assert offenders == []
