"""Box colours, BT.601 colour conversion and colour-box lookup in decoded images."""

from __future__ import annotations

import math

import cv2
import numpy as np

# Base colours, pairwise at least 85 apart in some channel (L-infinity), every one far from grey.
BASE_PALETTE: tuple[tuple[int, int, int], ...] = (
    (225, 30, 30),
    (30, 190, 30),
    (30, 60, 225),
    (225, 210, 30),
    (210, 30, 210),
    (30, 200, 215),
    (225, 120, 30),
    (120, 30, 200),
)
OFFSET_RANGE = 15
OFFSET_STEPS = 2 * OFFSET_RANGE + 1
NUM_OFFSETS = OFFSET_STEPS**3
_OFFSET_MULT = 7919  # coprime with NUM_OFFSETS (31**3): (a * mult + shift) % NUM_OFFSETS is a bijection
DEFAULT_TOL = 40


def action_offset(action_index: int, seed: int) -> tuple[int, int, int]:
    """Per-action colour shift; distinct for distinct action indices below NUM_OFFSETS."""
    if not 0 <= action_index < NUM_OFFSETS:
        raise ValueError(f"action index {action_index} outside 0..{NUM_OFFSETS - 1}")
    code = (action_index * _OFFSET_MULT + seed * 104729) % NUM_OFFSETS
    r, rest = divmod(code, OFFSET_STEPS * OFFSET_STEPS)
    g, b = divmod(rest, OFFSET_STEPS)
    return r - OFFSET_RANGE, g - OFFSET_RANGE, b - OFFSET_RANGE


def action_color(action_index: int, slot: int, seed: int) -> tuple[int, int, int]:
    """Colour of box slot ``slot`` (index into BASE_PALETTE) of the action with this index."""
    off = action_offset(action_index, seed)
    base = BASE_PALETTE[slot]
    return tuple(int(c + o) for c, o in zip(base, off, strict=True))  # type: ignore[return-value]


def rgb_to_yuv601(rgb: tuple[int, int, int] | np.ndarray) -> tuple[float, float, float]:
    """BT.601 limited-range Y, Cb, Cr (floats) of an RGB colour."""
    r, g, b = (float(c) for c in rgb)
    y = 16.0 + (65.481 * r + 128.553 * g + 24.966 * b) / 255.0
    cb = 128.0 + (-37.797 * r - 74.203 * g + 112.0 * b) / 255.0
    cr = 128.0 + (112.0 * r - 93.786 * g - 18.214 * b) / 255.0
    return y, cb, cr


def grey_to_luma(g):  # type: ignore[no-untyped-def]
    """Limited-range luma of a grey level 0..255 (float or array)."""
    return 16.0 + 219.0 * g / 255.0


def pixel_span(start: float, length: float, limit: int) -> tuple[int, int]:
    """Integer pixels p with start <= p < start + length, clamped to [0, limit)."""
    p0 = max(0, min(limit, math.ceil(start)))
    p1 = max(0, min(limit, math.ceil(start + length)))
    return p0, max(p0, p1)


def find_box(
    img: np.ndarray, color: tuple[int, int, int] | list[int], tol: int = DEFAULT_TOL
) -> tuple[int, int, int, int] | None:
    """Bounding box (x0, y0, x1, y1, x1/y1 exclusive) of the largest blob of pixels within ``tol`` of ``color``.

    ``img`` is RGB uint8 (H x W x 3). A pixel matches when every channel differs from ``color`` by at most ``tol``.
    Returns None when no pixel matches.
    """
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] < 3:
        raise ValueError(f"expected an H x W x 3 image, got shape {a.shape}")
    a = np.ascontiguousarray(a[..., :3], dtype=np.uint8)
    c = np.asarray(color, dtype=np.int64).reshape(3)
    lo = np.clip(c - tol, 0, 255).astype(np.uint8)
    hi = np.clip(c + tol, 0, 255).astype(np.uint8)
    mask = cv2.inRange(a, lo, hi)
    if not cv2.countNonZero(mask):
        return None
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h = (int(v) for v in stats[best, :4])
    return x, y, x + w, y + h
