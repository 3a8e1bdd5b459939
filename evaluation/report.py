"""Write an evaluation as JSON (every number), a markdown report (tables) and PNG plots.

Usage::

    evaluation = Evaluation(dataset="pointing04", config=config, results=results, seconds=312.0)
    paths = write_outputs(evaluation, Path("out/eval"))   # report.json, report.md, *.png
    print(to_markdown(evaluation))
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evaluation.metrics import best_by
from evaluation.plots import line_chart
from evaluation.runner import PolicyRow, ProtocolResult
from evaluation.specs import EvalConfig

__all__ = ["Evaluation", "best_variant", "to_json", "to_markdown", "write_outputs"]

DEFINITIONS = """\
**Definitions.** *Accuracy*: share of queries whose final decision names the query's identity within
the recognition threshold (distance < threshold; an "unknown" answer or no face counts wrong) — what
the service tells a robot. *Closed-set*: the nearest enrolled identity, threshold ignored. *Oracle at
N*: correct if ANY real view reachable with ≤ N moves of θ in one direction (start, or 1..N moves of
+θ, or 1..N moves of −θ, along the same identity/series/tilt row, cut at the row's end) is recognized
correctly; N = 0 is static. *Gap closure*: (active − static) / (oracle − static) at the same N ("—"
when the oracle does not beat static). *Towards / away*: share of all moves made after which the
labelled |yaw| decreased / increased. † = never moves, so independent of N."""


@dataclass(frozen=True, slots=True)
class Evaluation:
    """One evaluation run: the dataset, the shared configuration and one result per protocol."""

    dataset: str
    config: EvalConfig
    results: tuple[ProtocolResult, ...]
    seconds: float
    timings: Mapping[str, float] = field(default_factory=dict)
    mode: str = "in-process"
    #: degradation name → one result per protocol, with the query frames degraded (gallery clean).
    robustness: Mapping[str, tuple[ProtocolResult, ...]] = field(default_factory=dict)


def _f(value: float | None, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    return f"{value:.{digits}f}"


def best_variant(result: ProtocolResult) -> PolicyRow | None:
    """The synthesis variant with the best mean accuracy over N (ties: fewer moves at the middle N).

    Chosen on the evaluated data itself, so it is a hint to confirm on a held-out dataset, not a tuned
    result.
    """
    rows = result.variant_rows
    if not rows:
        return None
    middle = result.config.by_yaw_steps
    scores: dict[str, list[float]] = {}
    moves: dict[str, float] = {}
    for r in rows:
        scores.setdefault(r.spec.label, []).append(r.accuracy)
        if r.steps in (middle, None) or r.spec.label not in moves:
            moves[r.spec.label] = r.moves.mean
    label = best_by(scores, moves)
    return next((r for r in rows if r.spec.label == label and r.steps in (middle, None)), None) or next(
        r for r in rows if r.spec.label == label
    )


def to_json(evaluation: Evaluation) -> dict[str, Any]:
    """Every number of the run, JSON-safe."""
    cfg = evaluation.config
    out: dict[str, Any] = {
        "dataset": evaluation.dataset,
        "mode": evaluation.mode,
        "config": {
            "theta_deg": cfg.theta,
            "recognition_threshold": cfg.threshold,
            "steps": list(cfg.steps),
            "target_far": cfg.service_settings.target_far,
            "fusion": cfg.service_settings.fusion,
            "stop": cfg.service_settings.stop,
            "unknown_below": cfg.service_settings.unknown_below,
            "threads": cfg.threads,
            "synth_views": cfg.synth_views,
            "policies": [
                {"label": s.label, "policy": s.name, "options": s.option_dict()} for s in cfg.policies
            ],
            "variants": [
                {"label": s.label, "policy": s.name, "options": s.option_dict()} for s in cfg.variants
            ],
        },
        "seconds": evaluation.seconds,
        "timings_s": dict(evaluation.timings),
        "protocols": {},
    }
    for result in evaluation.results:
        data = result.to_dict()
        best = best_variant(result)
        data["best_synthesis_variant"] = None if best is None else best.spec.label
        out["protocols"][result.split.protocol.key] = data
    out["robustness"] = {
        name: {r.split.protocol.key: r.to_dict() for r in results}
        for name, results in evaluation.robustness.items()
    }
    return out


def robustness_rows(evaluation: Evaluation) -> list[tuple[str, ProtocolResult, PolicyRow, PolicyRow]]:
    """(degradation, result, static row, moving row at the largest N) for every moving policy, clean
    first: the robustness suite's table."""
    out = []
    runs = [("clean", evaluation.results), *evaluation.robustness.items()]
    top = max(evaluation.config.steps)
    for name, results in runs:
        for res in results:
            static = res.row("static", None)
            if static is None:
                continue
            for row in res.rows:
                if row.steps == top:
                    out.append((name, res, static, row))
    return out


def _robustness_table(evaluation: Evaluation) -> list[str]:
    body = []
    for name, res, static, row in robustness_rows(evaluation):
        ok = row.open_set.strangers_named <= static.open_set.strangers_named + 1e-9
        body.append(
            [
                name,
                f"({res.split.protocol.key})",
                row.spec.label,
                _f(static.open_set.enrolled_named_right),
                _f(static.open_set.strangers_named),
                _f(row.open_set.enrolled_named_right),
                _f(row.open_set.strangers_named),
                _f(row.moves.mean, 2),
                "yes" if ok else "**NO**",
            ]
        )
    header = [
        "frames",
        "protocol",
        f"policy (N={max(evaluation.config.steps)})",
        "static: enrolled named right",
        "static: strangers named",
        "active: enrolled named right",
        "active: strangers named",
        "mean moves",
        "active ≤ static strangers",
    ]
    return _table(header, body)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], align: str = "") -> list[str]:
    aligns = align or "l" + "r" * (len(header) - 1)
    rule = ["---:" if a == "r" else ":---" for a in aligns]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(rule) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _labels(rows: Sequence[PolicyRow]) -> list[str]:
    return list(dict.fromkeys(r.spec.label for r in rows))


def _at(rows: Sequence[PolicyRow], label: str, steps: int) -> PolicyRow | None:
    return next((r for r in rows if r.spec.label == label and r.steps in (steps, None)), None)


def _accuracy_table(result: ProtocolResult, rows: Sequence[PolicyRow], *, closed: bool = False) -> list[str]:
    steps = result.config.steps
    body = []
    for label in _labels(rows):
        independent = all(r.steps is None for r in rows if r.spec.label == label)
        cells = []
        for n in steps:
            r = _at(rows, label, n)
            cells.append(_f(None if r is None else (r.closed_set_accuracy if closed else r.accuracy)))
        body.append([label + (" †" if independent else ""), *cells])
    oracle = result.oracle_closed_set if closed else result.oracle
    body.append(["*oracle*", *(_f(oracle[n]) for n in steps)])
    return _table(["policy", *(f"N={n}" for n in steps)], body)


def _gap_table(result: ProtocolResult, rows: Sequence[PolicyRow]) -> list[str]:
    steps = result.config.steps
    body = []
    for label in _labels(rows):
        cells = []
        for n in steps:
            r = _at(rows, label, n)
            cells.append(_f(None if r is None else r.gap_closure.get(n), 2))
        body.append([label, *cells])
    return _table(["policy", *(f"N={n}" for n in steps)], body)


def _moves_table(result: ProtocolResult, rows: Sequence[PolicyRow]) -> list[str]:
    top = result.config.max_steps
    body = []
    for r in rows:
        if r.steps is None:
            continue
        hist = [str(r.moves.histogram.get(m, 0)) for m in range(top + 1)]
        body.append(
            [
                r.spec.label,
                str(r.steps),
                _f(r.moves.mean, 2),
                _f(r.moves.mean_yaw, 2),
                _f(r.moves.mean_pitch, 2),
                *hist,
                _f(r.moves.towards_pct),
                _f(r.moves.away_pct),
            ]
        )
    header = [
        "policy",
        "N",
        "mean moves",
        "yaw",
        "pitch",
        *(f"{m} mv" for m in range(top + 1)),
        "towards %",
        "away %",
    ]
    return _table(header, body)


def _variant_table(result: ProtocolResult) -> list[str]:
    rows = result.variant_rows
    steps = result.config.steps
    middle = result.config.by_yaw_steps
    best = best_variant(result)
    body = []
    for label in _labels(rows):
        accs = [_at(rows, label, n) for n in steps]
        values = [r.accuracy for r in accs if r is not None]
        mid = _at(rows, label, middle)
        name = f"**{label}**" if best is not None and best.spec.label == label else label
        body.append(
            [
                name,
                *(_f(None if r is None else r.accuracy) for r in accs),
                _f(sum(values) / len(values) if values else None),
                _f(None if mid is None else mid.moves.mean, 2),
                _f(None if mid is None else mid.moves.towards_pct),
            ]
        )
    header = [
        "synthesis variant",
        *(f"N={n}" for n in steps),
        "mean",
        f"moves @N={middle}",
        f"towards % @N={middle}",
    ]
    return _table(header, body)


def _mean_accuracy(rows: Sequence[PolicyRow], label: str) -> float | None:
    values = [r.accuracy for r in rows if r.spec.label == label]
    return sum(values) / len(values) if values else None


def _best_line(result: ProtocolResult, best: PolicyRow) -> str:
    """Name the best variant and how much it gains over the paper's defaults, so a tie is visible."""
    rows = result.variant_rows
    default = next((r.spec.label for r in rows if not r.spec.options), None)
    if default is None or default == best.spec.label:
        return f"Best: **{best.spec.label}** — no option beats the paper's defaults here."
    gain = (_mean_accuracy(rows, best.spec.label) or 0.0) - (_mean_accuracy(rows, default) or 0.0)
    mid = result.config.by_yaw_steps
    base = _at(rows, default, mid)
    moves = "" if base is None else f", {best.moves.mean:.2f} vs {base.moves.mean:.2f} mean moves at N={mid}"
    queries = len(result.split.queries)
    return (
        f"Best: **{best.spec.label}**: {gain:+.2f} accuracy points over the paper's defaults "
        f"(one query = {100 / queries:.2f} points{moves})."
    )


def _yaw_table(result: ProtocolResult) -> list[str]:
    steps = result.config.steps
    body = [
        [
            f"{y.yaw:+g}",
            str(y.queries),
            _f(y.detected_pct),
            _f(y.accuracy),
            _f(y.closed_set_accuracy),
            *(_f(y.oracle.get(n)) for n in steps),
        ]
        for y in result.per_yaw
    ]
    header = [
        "yaw",
        "n",
        "detected %",
        "static acc %",
        "static closed-set %",
        *(f"oracle N={n} %" for n in steps),
    ]
    return _table(header, body)


def _synth_table(result: ProtocolResult) -> list[str]:
    theta = result.config.theta
    body = [
        [
            f"{r.yaw:+g}",
            str(r.queries),
            _f(r.refused_pct),
            _f(r.real_frc, 3),
            _f(r.towards_frc, 3),
            _f(r.away_frc, 3),
            _f(r.towards_wins_pct),
            _f(r.beats_real_pct),
            _f(r.cos_real, 3),
        ]
        for r in result.synth_views
    ]
    header = [
        "yaw",
        "n",
        "refused %",
        "FRC real",
        f"FRC towards (∓{theta:g}°)",
        "FRC away",
        "towards > away %",
        "a view > real %",
        "cos(real, view)",
    ]
    return _table(header, body)


def _summary_table(evaluation: Evaluation) -> list[str]:
    steps = evaluation.config.steps
    body = []
    for res in evaluation.results:
        cells = [f"({res.split.protocol.key})", str(len(res.split.queries)), _f(res.static_accuracy)]
        cells += [_f(None if (r := res.row("synthesis", n)) is None else r.accuracy) for n in steps]
        cells += [_f(res.oracle[n]) for n in steps]
        cells += [
            _f(None if (r := res.row("synthesis", n)) is None else r.gap_closure.get(n), 2) for n in steps
        ]
        body.append(cells)
    header = [
        "protocol",
        "queries",
        "static",
        *(f"synthesis N={n}" for n in steps),
        *(f"oracle N={n}" for n in steps),
        *(f"gap closed N={n}" for n in steps),
    ]
    return _table(header, body)


def _open_set_table(rows: Sequence[PolicyRow]) -> list[str]:
    body = [
        [
            r.spec.label + ("" if r.steps is not None else " †"),
            "—" if r.steps is None else str(r.steps),
            _f(r.open_set.enrolled_named_right),
            _f(r.open_set.strangers_named),
            _f(r.open_set.enrolled_named_wrong),
            _f(r.open_set.enrolled_closed_set),
            _f(r.moves.mean, 2),
            _f(r.moves.mean_yaw, 2),
            _f(r.moves.mean_pitch, 2),
            _f(r.moves.towards_pct),
        ]
        for r in rows
    ]
    header = [
        "policy",
        "N",
        "enrolled named right",
        "strangers named",
        "enrolled named wrong",
        "enrolled nearest right (closed set)",
        "mean moves",
        "yaw",
        "pitch",
        "more frontal %",
    ]
    return _table(header, body)


def _run_line(evaluation: Evaluation) -> str:
    cfg = evaluation.config
    steps = ", ".join(map(str, cfg.steps))
    timings = ", ".join(f"{k} {v:.0f} s" for k, v in evaluation.timings.items())
    return (
        f"θ = {cfg.theta:g}°, recognition threshold {cfg.threshold:g} (L2 distance), N ∈ {{{steps}}}, "
        f"target FAR {cfg.service_settings.target_far:g}, fusion {cfg.service_settings.fusion}, "
        f"stop {cfg.service_settings.stop} (unknown below {cfg.service_settings.unknown_below:g}), "
        f"{evaluation.mode}; "
        f"run time {evaluation.seconds:.0f} s" + (f" ({timings})" if timings else "") + "."
    )


def to_markdown(evaluation: Evaluation) -> str:
    """The report: a summary, then per protocol the accuracy, gap-closure, moves, variant and yaw tables."""
    lines = [
        f"# ActiveFace evaluation — {evaluation.dataset}",
        "",
        _run_line(evaluation),
        "",
        DEFINITIONS,
        "",
        "## Summary (accuracy %)",
        "",
        *_summary_table(evaluation),
        "",
    ]
    if evaluation.robustness:
        lines += [
            "## Robustness: open-set rates per degradation of the query frames (gallery clean)",
            "",
            *_robustness_table(evaluation),
            "",
        ]
    for res in evaluation.results:
        p = res.split.protocol
        lines += [
            f"## Protocol ({p.key}): {p.title}",
            "",
            f"{p.describe()}.",
            "",
            f"{len(res.split.queries)} queries ({_f(res.detected_pct)} % with a face detected); gallery "
            f"{res.gallery_persons} persons, {res.gallery_faces} faces from {len(res.split.gallery)} images"
            + (f" ({res.gallery_without_face} without a face)" if res.gallery_without_face else "")
            + ".",
        ]
        lines += [f"*Note:* {note}." for note in res.notes]
        if any(r.open_set.strangers for r in res.rows):
            lines += ["", "Open set (enrolled named right %, strangers named %, mean moves):", ""]
            lines += [*_open_set_table(res.rows), ""]
        lines += ["", "Accuracy %:", "", *_accuracy_table(res, res.rows), ""]
        lines += [
            "Closed-set accuracy % (nearest identity):",
            "",
            *_accuracy_table(res, res.rows, closed=True),
            "",
        ]
        moving = [r for r in res.rows if r.spec.name != "static"]
        lines += ["Gap closure:", "", *_gap_table(res, moving), ""]
        lines += ["Moves (episodes per number of moves):", "", *_moves_table(res, res.rows), ""]
        if res.variant_rows:
            best = best_variant(res)
            lines += [
                "Synthesis options, accuracy % (best mean in bold; chosen on this very data, so confirm it "
                "on held-out data):",
                "",
                *_variant_table(res),
                "",
            ]
            if best is not None:
                lines += [_best_line(res, best), ""]
        if res.tradeoff_rows:
            lines += [
                "Stop rule trade-off (`unknown_below` = u):",
                "",
                *_open_set_table(res.tradeoff_rows),
                "",
            ]
        lines += ["Static policy per labelled yaw:", "", *_yaw_table(res), ""]
        if res.synth_views:
            lines += [
                "Views synthesized at ±θ from the query frames (what `synthesis` decides on; refused "
                "views count FRC 0):",
                "",
                *_synth_table(res),
                "",
            ]
    return "\n".join(lines).rstrip() + "\n"


def _plots(evaluation: Evaluation, out: Path) -> list[Path]:
    paths = []
    steps = list(evaluation.config.steps)
    for res in evaluation.results:
        key = res.split.protocol.key
        series: dict[str, list[float | None]] = {}
        for label in _labels(res.rows):
            series[label] = [None if (r := _at(res.rows, label, n)) is None else r.accuracy for n in steps]
        series["oracle"] = [res.oracle[n] for n in steps]
        paths.append(
            line_chart(
                out / f"accuracy_vs_n_{key}.png",
                x=[float(n) for n in steps],
                series=series,
                title=f"Protocol ({key}): accuracy vs N (max moves), theta {evaluation.config.theta:g} deg",
                x_label="N (max moves)",
                y_label="accuracy %",
                dashed=("oracle",),
            )
        )
        n = evaluation.config.by_yaw_steps if evaluation.config.by_yaw_steps in steps else steps[0]
        yaws = [y.yaw for y in res.per_yaw]
        by_yaw: dict[str, list[float | None]] = {}
        for label in _labels(res.rows):
            r = _at(res.rows, label, n)
            by_yaw[label] = [None if r is None else r.by_start_yaw.get(y) for y in yaws]
        by_yaw["oracle"] = [y.oracle.get(n) for y in res.per_yaw]
        paths.append(
            line_chart(
                out / f"accuracy_by_yaw_{key}.png",
                x=yaws,
                series=by_yaw,
                title=f"Protocol ({key}): accuracy by start yaw, N = {n}",
                x_label="labelled start yaw (deg, > 0: nose to image right)",
                y_label="accuracy %",
                dashed=("oracle",),
                max_gap=1.5 * min((b - a for a, b in itertools.pairwise(yaws)), default=1.0),
            )
        )
    return paths


def tradeoff_curves(res: ProtocolResult) -> dict[str, list[tuple[float, float]]]:
    """Per moving policy at each N: (mean moves, open-set accuracy %) over the stop rule's knob, fewest
    moves first; ``static`` as one point."""
    curves: dict[str, list[tuple[float, float]]] = {}
    static = res.row("static", None)
    if static is not None:
        curves["static"] = [(0.0, static.open_set.accuracy)]
    for row in res.tradeoff_rows:
        base = row.spec.label.rsplit(" u=", 1)[0]
        curves.setdefault(f"{base} N={row.steps}", []).append((row.moves.mean, row.open_set.accuracy))
    return {k: sorted(v) for k, v in curves.items()}


def _tradeoff_plot(evaluation: Evaluation, res: ProtocolResult, out: Path) -> Path | None:
    curves = tradeoff_curves(res)
    if len(curves) <= 1:
        return None
    top = max(evaluation.config.steps)
    chosen = {k: v for k, v in curves.items() if k == "static" or k.endswith(f"N={top}")}
    key = res.split.protocol.key
    return line_chart(
        out / f"accuracy_vs_moves_{key}.png",
        x=[i * 0.5 for i in range(2 * top + 1)],
        series={k: [a for _, a in v] for k, v in chosen.items()},
        series_x={k: [m for m, _ in v] for k, v in chosen.items()},
        title=f"Protocol ({key}): open-set accuracy vs mean moves (unknown_below swept), N = {top}",
        x_label="mean moves",
        y_label="answered right % (named right or unknown)",
    )


def write_outputs(evaluation: Evaluation, out: Path) -> list[Path]:
    """Write ``report.json``, ``report.md`` and the plots into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "report.json"
    json_path.write_text(json.dumps(to_json(evaluation), indent=2) + "\n", encoding="utf-8")
    md_path = out / "report.md"
    md_path.write_text(to_markdown(evaluation), encoding="utf-8")
    tradeoffs = [_tradeoff_plot(evaluation, res, out) for res in evaluation.results]
    return [json_path, md_path, *_plots(evaluation, out), *(p for p in tradeoffs if p is not None)]
