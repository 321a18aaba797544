"""The loss-curve picture of a run, drawn with OpenCV (no plotting library needed).

`draw_loss_curve(records, path)` plots every loss term of the metrics records against the step on a log-scaled
y axis, one colour per term with a legend, and writes the PNG atomically.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mpi_data.io import write_bytes_atomic

TERMS = ("loss", "loss_pred", "loss_det", "loss_con")
COLOURS = {"loss": (30, 30, 30), "loss_pred": (200, 90, 20), "loss_det": (40, 150, 40), "loss_con": (40, 40, 210)}
WIDTH, HEIGHT = 900, 540
LEFT, RIGHT, TOP, BOTTOM = 80, 170, 40, 60
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    """About `n` round values spanning [lo, hi]."""
    if hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    return [first + i * step for i in range(int((hi - first) / step) + 1)]


def _log_ticks(lmin: float, lmax: float) -> list[float]:
    """Round values (1-2-5 or 1..9 times a power of ten) between 10**lmin and 10**lmax, as log10 values."""
    for mantissas in ((1,), (1, 2, 5), tuple(range(1, 10))):
        values = [m * 10.0**e for e in range(math.floor(lmin), math.ceil(lmax) + 1) for m in mantissas]
        ticks = [math.log10(v) for v in values if lmin <= math.log10(v) <= lmax]
        if len(ticks) >= 3:
            return ticks
    return [math.log10(v) for v in _ticks(10**lmin, 10**lmax, 4) if v > 0]


def _label(value: float) -> str:
    return f"{value:.3g}"


def draw_loss_curve(records: Sequence[dict], path: Path, title: str = "training loss") -> Path:
    """Plot the loss terms of `records` (dicts with `step` and some of `TERMS`) to the PNG `path`."""
    img = np.full((HEIGHT, WIDTH, 3), 255, np.uint8)
    x0, x1, y0, y1 = LEFT, WIDTH - RIGHT, TOP, HEIGHT - BOTTOM
    series = {t: [(r["step"], r[t]) for r in records if t in r and r[t] is not None and r[t] > 0] for t in TERMS}
    series = {t: s for t, s in series.items() if s}
    cv2.putText(img, title, (x0, 25), FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    if series:
        steps = [s for pts in series.values() for s, _ in pts]
        values = [v for pts in series.values() for _, v in pts]
        smin, smax = min(steps), max(steps)
        if smax == smin:
            smin, smax = smin - 1, smax + 1
        lmin, lmax = math.log10(min(values)), math.log10(max(values))
        if lmax - lmin < 1e-6:
            lmin, lmax = lmin - 0.5, lmax + 0.5
        pad = 0.05 * (lmax - lmin)
        lmin, lmax = lmin - pad, lmax + pad

        def px(step: float, value: float) -> tuple[int, int]:
            u = (step - smin) / (smax - smin)
            v = (math.log10(value) - lmin) / (lmax - lmin)
            return int(round(x0 + u * (x1 - x0))), int(round(y1 - v * (y1 - y0)))

        for tick in _ticks(smin, smax):
            x = px(tick, 10 ** lmin)[0]
            cv2.line(img, (x, y0), (x, y1), (230, 230, 230), 1)
            cv2.putText(img, _label(tick), (x - 12, y1 + 20), FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
        for tick in _log_ticks(lmin, lmax):
            y = px(smin, 10 ** tick)[1]
            cv2.line(img, (x0, y), (x1, y), (230, 230, 230), 1)
            cv2.putText(img, _label(10 ** tick), (8, y + 5), FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
        for i, (term, pts) in enumerate(series.items()):
            colour = COLOURS[term]
            poly = np.array([px(s, v) for s, v in pts], np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [poly], False, colour, 2 if term == "loss" else 1, cv2.LINE_AA)
            ly = y0 + 20 + 24 * i
            cv2.line(img, (x1 + 15, ly - 5), (x1 + 45, ly - 5), colour, 2, cv2.LINE_AA)
            cv2.putText(img, term, (x1 + 52, ly), FONT, 0.5, colour, 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    cv2.putText(img, "step", ((x0 + x1) // 2 - 15, HEIGHT - 15), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "log scale", (8, y0 - 10), FONT, 0.4, (90, 90, 90), 1, cv2.LINE_AA)
    ok, data = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding of the loss curve failed")
    path = Path(path)
    write_bytes_atomic(path, data.tobytes())
    return path
