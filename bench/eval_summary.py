"""Summarise ``activeface eval`` report.json files side by side (one row per run, optionally per degradation).

    python bench/eval_summary.py out/choose/off out/choose/chosen_0 ...   [--robustness]

Columns: protocol (b) static accuracy (named right at the operating point) and closed-set accuracy,
pose-steps at the largest N run; protocol (f) (open set, half enrolled) enrolled named right / strangers
named for static and pose-steps, with mean moves. With ``--robustness``, the same per degradation.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def _policy(protocol: dict[str, Any], name: str) -> dict[str, Any] | None:
    rows = [p for p in protocol["policies"] if p["policy"] == name]
    if not rows:
        return None
    return max(rows, key=lambda p: p["steps"] or 0)


def _cells(protocols: dict[str, Any]) -> list[str]:
    cells: list[str] = []
    b, f = protocols.get("b"), protocols.get("f")
    if b is not None:
        static, steps = _policy(b, "static"), _policy(b, "pose-steps")
        cells += [
            f"{static['accuracy']:.1f} / {static['closed_set_accuracy']:.1f}" if static else "–",
            f"{steps['accuracy']:.1f} ({steps['mean_moves']:.2f} mv)" if steps else "–",
        ]
    if f is not None:
        for name in ("static", "pose-steps"):
            row = _policy(f, name)
            if row is None:
                cells.append("–")
                continue
            o = row["open_set"]
            cells.append(
                f"{o['enrolled_named_right']:.1f} / {o['strangers_named']:.1f} ({row['mean_moves']:.2f} mv)"
            )
    return cells


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="eval output folders (holding report.json)")
    parser.add_argument("--robustness", action="store_true", help="one row per degradation too")
    args = parser.parse_args()
    header = ["run", "(b) static acc / closed", "(b) pose-steps", "(f) static ENR / strangers",
              "(f) pose-steps ENR / strangers"]  # fmt: skip
    print("| " + " | ".join(header) + " |")
    print("|---" * len(header) + "|")
    for run in args.runs:
        report = json.loads((run / "report.json").read_text(encoding="utf-8"))
        print("| " + " | ".join([run.name, *_cells(report["protocols"])]) + " |")
        if args.robustness:
            for name, protocols in sorted((report.get("robustness") or {}).items()):
                if isinstance(protocols, dict) and "protocols" in protocols:
                    protocols = protocols["protocols"]
                print("| " + " | ".join([f"{run.name} · {name}", *_cells(protocols)]) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
