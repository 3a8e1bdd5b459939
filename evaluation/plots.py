"""Line charts drawn with OpenCV (the project does not depend on matplotlib).

Small on purpose: axes with ticks and grid, one polyline with markers per series, a legend box, and a
title. Missing points (``None``) break a line.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

__all__ = ["PALETTE", "line_chart"]

#: Distinguishable BGR colours (Okabe-Ito, colour-blind safe), then greys.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (178, 114, 0),  # blue
    (0, 94, 213),  # vermillion
    (115, 158, 0),  # bluish green
    (0, 159, 230),  # orange
    (167, 121, 204),  # reddish purple
    (233, 180, 86),  # sky blue
    (66, 228, 240),  # yellow
    (0, 0, 0),
    (110, 110, 110),
    (170, 170, 170),
)

_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _nice_ticks(low: float, high: float, count: int = 6) -> list[float]:
    """Round tick values covering [low, high]."""
    if high <= low:
        high = low + 1.0
    raw = (high - low) / max(1, count - 1)
    magnitude = 10 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw)
    first = math.floor(low / step) * step
    ticks = []
    value = first
    while value <= high + step * 1e-6:
        if value >= low - step * 1e-6:
            ticks.append(round(value, 10))
        value += step
    return ticks


def _label(value: float) -> str:
    return f"{value:g}"


def line_chart(
    path: Path,
    *,
    x: Sequence[float],
    series: Mapping[str, Sequence[float | None]],
    title: str,
    x_label: str,
    y_label: str,
    y_range: tuple[float, float] | None = None,
    size: tuple[int, int] = (900, 560),
    dashed: Sequence[str] = (),
    max_gap: float | None = None,
    series_x: Mapping[str, Sequence[float]] | None = None,
) -> Path:
    """Draw ``series`` (label → y per ``x``) and write a PNG to ``path``; returns ``path``.

    ``y_range`` defaults to the data's range, padded; names in ``dashed`` are drawn with dashes
    (reference lines such as the oracle); consecutive points further apart than ``max_gap`` in x
    are not joined (e.g. the two sides of a yaw axis with no queries near frontal). ``series_x`` gives
    a series its own x values (a trade-off curve); ``x`` then only sets the ticks.

    Usage::

        line_chart(Path("acc.png"), x=[1, 2, 4], series={"synthesis": [97.0, 98.1, 98.4]},
                   title="Protocol (b)", x_label="N (max moves)", y_label="accuracy %")
    """
    width, height = size
    canvas = np.full((height, width, 3), 255, np.uint8)
    legend_w = 250
    left, right, top, bottom = 70, legend_w + 20, 50, 60
    plot_w, plot_h = width - left - right, height - top - bottom
    values = [v for ys in series.values() for v in ys if v is not None]
    if y_range is None:
        lo, hi = (min(values), max(values)) if values else (0.0, 1.0)
        pad = max(1.0, (hi - lo) * 0.08)
        y_range = (lo - pad, hi + pad)
    y_lo, y_hi = y_range
    every_x = [*x, *(v for xs in (series_x or {}).values() for v in xs)]
    x_lo, x_hi = (min(every_x), max(every_x)) if every_x else (0.0, 1.0)
    if x_hi == x_lo:
        x_lo, x_hi = x_lo - 1, x_hi + 1

    def px(xv: float, yv: float) -> tuple[int, int]:
        u = left + (xv - x_lo) / (x_hi - x_lo) * plot_w
        v = top + (1.0 - (yv - y_lo) / (y_hi - y_lo)) * plot_h
        return round(u), round(v)

    # Grid, ticks and axes.
    for tick in _nice_ticks(y_lo, y_hi):
        _, v = px(x_lo, tick)
        cv2.line(canvas, (left, v), (left + plot_w, v), (225, 225, 225), 1, cv2.LINE_AA)
        text = _label(tick)
        (tw, th), _ = cv2.getTextSize(text, _FONT, 0.45, 1)
        cv2.putText(canvas, text, (left - tw - 8, v + th // 2), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    for xv in x:
        u, _ = px(xv, y_lo)
        cv2.line(canvas, (u, top), (u, top + plot_h), (235, 235, 235), 1, cv2.LINE_AA)
        text = _label(xv)
        (tw, th), _ = cv2.getTextSize(text, _FONT, 0.45, 1)
        cv2.putText(
            canvas, text, (u - tw // 2, top + plot_h + th + 8), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA
        )
    cv2.rectangle(canvas, (left, top), (left + plot_w, top + plot_h), (80, 80, 80), 1)

    # Labels and title.
    (tw, _), _ = cv2.getTextSize(x_label, _FONT, 0.5, 1)
    cv2.putText(
        canvas, x_label, (left + (plot_w - tw) // 2, height - 18), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA
    )
    label_img = np.full((24, plot_h, 3), 255, np.uint8)
    (tw, _), _ = cv2.getTextSize(y_label, _FONT, 0.5, 1)
    cv2.putText(label_img, y_label, ((plot_h - tw) // 2, 17), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    rotated = cv2.rotate(label_img, cv2.ROTATE_90_COUNTERCLOCKWISE)
    canvas[top : top + plot_h, 6:30] = np.minimum(canvas[top : top + plot_h, 6:30], rotated)
    cv2.putText(canvas, title, (left, 30), _FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)

    # Series, clipped to the plot area.
    plot = canvas[top : top + plot_h + 1, left : left + plot_w + 1]
    for i, (name, ys) in enumerate(series.items()):
        colour = PALETTE[i % len(PALETTE)]
        own_x = (series_x or {}).get(name, x)
        points = [None if yv is None else px(xv, yv) for xv, yv in zip(own_x, ys, strict=True)]
        shifted = [None if p is None else (p[0] - left, p[1] - top) for p in points]
        for (a, b), (xa, xb) in zip(itertools.pairwise(shifted), itertools.pairwise(own_x), strict=True):
            if a is None or b is None or (max_gap is not None and xb - xa > max_gap):
                continue
            if name in dashed:
                _dashed_line(plot, a, b, colour)
            else:
                cv2.line(plot, a, b, colour, 2, cv2.LINE_AA)
        for p in shifted:
            if p is not None:
                cv2.circle(plot, p, 4, colour, -1, cv2.LINE_AA)

    # Legend.
    lx, ly = width - legend_w, top + 4
    for i, name in enumerate(series):
        colour = PALETTE[i % len(PALETTE)]
        y_row = ly + i * 22
        if name in dashed:
            _dashed_line(canvas, (lx, y_row), (lx + 28, y_row), colour)
        else:
            cv2.line(canvas, (lx, y_row), (lx + 28, y_row), colour, 2, cv2.LINE_AA)
        cv2.circle(canvas, (lx + 14, y_row), 4, colour, -1, cv2.LINE_AA)
        cv2.putText(canvas, name[:30], (lx + 36, y_row + 5), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), canvas):
        raise OSError(f"could not write {path}")
    return path


def _dashed_line(
    canvas: np.ndarray, a: tuple[int, int], b: tuple[int, int], colour: tuple[int, int, int], dash: int = 7
) -> None:
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    pieces = max(1, int(length // dash))
    for k in range(0, pieces, 2):
        t0, t1 = k / pieces, min(1.0, (k + 1) / pieces)
        p0 = (round(a[0] + (b[0] - a[0]) * t0), round(a[1] + (b[1] - a[1]) * t0))
        p1 = (round(a[0] + (b[0] - a[0]) * t1), round(a[1] + (b[1] - a[1]) * t1))
        cv2.line(canvas, p0, p1, colour, 2, cv2.LINE_AA)
