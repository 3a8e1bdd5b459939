"""Every policy of an ``activeface eval`` report.json, per frames (clean and each degradation) and protocol.

    python bench/policy_table.py out/eval-learned/report.json [--steps 2] [--against pose-steps]

One markdown row per (frames, protocol, policy) at N = ``--steps`` (the N-independent policies once):
answered right % (enrolled named right + strangers answered "unknown", over all queries), enrolled named
right %, strangers named %, closed-set accuracy % and mean moves. Then the verdict the default rule
asks for: rows where ``learned`` has accuracy >= ``--against``'s with no more mean moves and no more
strangers named, the mean differences, whether ``learned`` ever names more strangers than ``static``,
and the rows where it is not as good.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def _rows(protocols: dict[str, Any], steps: int) -> dict[tuple[str, str], dict[str, Any]]:
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for key, protocol in protocols.items():
        for row in protocol["policies"]:
            if row["steps"] in (None, steps):
                out[(key, row["label"])] = row
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("report", type=Path)
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--against", default="pose-steps")
    args = parser.parse_args()
    report = json.loads(args.report.read_text(encoding="utf-8"))
    runs = {"clean": report["protocols"], **report.get("robustness", {})}
    print(
        f"N = {args.steps}. | frames | protocol | policy | answered right % | enrolled named right % "
        "| strangers named % | closed-set % | mean moves |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|")
    wins: list[str] = []
    losses: list[str] = []
    deltas: list[tuple[float, float]] = []
    over_static: list[str] = []
    for frames, protocols in runs.items():
        rows = _rows(protocols, args.steps)
        for (key, label), row in rows.items():
            o = row["open_set"]
            print(
                f"| {frames} | ({key}) | {label} | {o['accuracy']:.1f} | {o['enrolled_named_right']:.1f} "
                f"| {o['strangers_named']:.1f} | {row['closed_set_accuracy']:.1f} | {row['mean_moves']:.2f} |"
            )
        for key in protocols:
            mine, theirs = rows.get((key, "learned")), rows.get((key, args.against))
            if mine is None or theirs is None:
                continue
            a, b = mine["open_set"], theirs["open_set"]
            line = (
                f"{frames} ({key}): {a['accuracy']:.1f} vs {b['accuracy']:.1f} % right, "
                f"{mine['mean_moves']:.2f} vs {theirs['mean_moves']:.2f} moves, "
                f"{a['strangers_named']:.1f} vs {b['strangers_named']:.1f} % strangers named"
            )
            ok = (
                a["accuracy"] >= b["accuracy"]
                and mine["mean_moves"] <= theirs["mean_moves"]
                and a["strangers_named"] <= b["strangers_named"]
            )
            (wins if ok else losses).append(line)
            deltas.append((a["accuracy"] - b["accuracy"], mine["mean_moves"] - theirs["mean_moves"]))
            static = rows.get((key, "static"))
            if static is not None and a["strangers_named"] > static["open_set"]["strangers_named"]:
                over_static.append(f"{frames} ({key})")
    print(
        f"\nlearned vs {args.against}, N = {args.steps}: as good or better on {len(wins)} of "
        f"{len(wins) + len(losses)} (frames, protocol) pairs"
    )
    n = max(1, len(deltas))
    print(
        f"mean difference (learned - {args.against}): {sum(d for d, _ in deltas) / n:+.2f} points answered "
        f"right, {sum(m for _, m in deltas) / n:+.3f} moves; learned names more strangers than static on "
        f"{len(over_static)} pairs{': ' + ', '.join(over_static) if over_static else ''}"
    )
    for line in losses:
        print(f"- not: {line}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
