"""Every bench script's ``--help`` runs as the README and docs write it, from a fresh checkout.

Both forms: ``python bench/X.py`` for every script, and ``python -m bench.X`` for those documented that
way. Each runs in its own interpreter from the checkout root, so nothing the test process imported
(or an earlier script) can make a missing import pass.
"""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from tests.conftest import REPO

SCRIPTS = sorted(p.name for p in (REPO / "bench").glob("*.py") if not p.name.startswith("_"))
_DOCS = "\n".join(
    p.read_text(encoding="utf-8") for p in [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
)
MODULES = sorted(set(re.findall(r"python -m bench\.([a-z_0-9]+)", _DOCS)))


def _help(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, *args, "--help"], cwd=REPO, capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_help_runs(script: str) -> None:
    done = _help([f"bench/{script}"])
    assert done.returncode == 0, done.stderr[-2000:]
    assert "usage:" in done.stdout


@pytest.mark.parametrize("module", MODULES)
def test_documented_module_help_runs(module: str) -> None:
    assert (REPO / "bench" / f"{module}.py").is_file(), f"docs name python -m bench.{module}: no such script"
    done = _help(["-m", f"bench.{module}"])
    assert done.returncode == 0, done.stderr[-2000:]
    assert "usage:" in done.stdout


def test_the_documented_modules_include_throughput() -> None:
    # The issue's own command; keeps the module list from silently going empty if the docs change.
    assert "throughput" in MODULES
