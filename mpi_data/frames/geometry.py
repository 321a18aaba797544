"""Crop planning, crop+resize, and mapping boxes from source pixels to output pixels.

Coordinates are continuous pixel coordinates: a box ``(x0, y0, x1, y1)`` covers ``x0 <= x < x1``, so pixel column
``i`` spans ``[i, i + 1)``. The crop ``(x0, y0, x1, y1)`` is in integer source pixels; the output image of size
``(W, H)`` maps source point ``x`` to ``(x - crop.x0) * W / crop_width`` (likewise for y), which is the mapping
``cv2.resize`` uses for pixel edges.
"""

from __future__ import annotations

import math
from typing import Literal

import cv2
import numpy as np

from mpi_data.records import Box

__all__ = [
    "CropMode",
    "crop_resize",
    "output_size",
    "plan_crop",
    "rotate_box",
    "rotate_image",
    "transform_box",
    "transform_record_box",
]

CropMode = Literal["center", "full"]
Crop = tuple[int, int, int, int]


def plan_crop(width: int, height: int, mode: CropMode) -> Crop:
    """The crop of a ``width`` x ``height`` frame, in source pixels.

    ``center``: the largest centred square (the longer side cut to the shorter; an odd excess leaves the extra pixel
    on the right / bottom). ``full``: the whole frame.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"frame size must be positive, got {width}x{height}")
    if mode == "full":
        return (0, 0, width, height)
    if mode == "center":
        side = min(width, height)
        x0 = (width - side) // 2
        y0 = (height - side) // 2
        return (x0, y0, x0 + side, y0 + side)
    raise ValueError(f"unknown crop mode {mode!r}")


def output_size(crop: Crop, image_size: int, mode: CropMode) -> tuple[int, int]:
    """Output ``(width, height)`` for a crop.

    ``center``: ``(S, S)``. ``full``: the short side becomes ``S`` and the long side keeps the aspect ratio, rounded
    to the nearest pixel with halves up (640x480, S=224 -> 298.67 -> 299x224).
    """
    if image_size <= 0:
        raise ValueError(f"image_size must be positive, got {image_size}")
    if mode == "center":
        return (image_size, image_size)
    if mode != "full":
        raise ValueError(f"unknown crop mode {mode!r}")
    w, h = crop[2] - crop[0], crop[3] - crop[1]
    if w <= 0 or h <= 0:
        raise ValueError(f"crop has no area: {crop}")
    if w >= h:
        return (max(1, math.floor(w * image_size / h + 0.5)), image_size)
    return (image_size, max(1, math.floor(h * image_size / w + 0.5)))


def rotate_image(rgb: np.ndarray, degrees: int) -> np.ndarray:
    """Turn an image counter-clockwise by ``degrees`` (a multiple of 90)."""
    return np.ascontiguousarray(np.rot90(rgb, k=(degrees // 90) % 4)) if degrees % 360 else rgb


def rotate_box(
    box: tuple[float, float, float, float], width: int, height: int, degrees: int
) -> tuple[float, float, float, float]:
    """A box of a ``width`` x ``height`` image, in the image turned counter-clockwise by ``degrees`` (a multiple of
    90): the same pixels as ``rotate_image`` moves them."""
    x0, y0, x1, y1 = box
    k = (degrees // 90) % 4
    if k == 1:  # (x, y) -> (y, width - x)
        return (y0, width - x1, y1, width - x0)
    if k == 2:
        return (width - x1, height - y1, width - x0, height - y0)
    if k == 3:  # (x, y) -> (height - y, x)
        return (height - y1, x0, height - y0, x1)
    return box


def crop_resize(rgb: np.ndarray, crop: Crop, size: tuple[int, int]) -> np.ndarray:
    """Cut ``crop`` out of ``rgb`` (H x W x C) and resize it to ``size`` = ``(width, height)`` with ``INTER_AREA``."""
    x0, y0, x1, y1 = crop
    h, w = rgb.shape[:2]
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise ValueError(f"crop {crop} is not inside a {w}x{h} image")
    part = rgb[y0:y1, x0:x1]
    if (x1 - x0, y1 - y0) == tuple(size):
        return np.ascontiguousarray(part)
    return cv2.resize(part, tuple(size), interpolation=cv2.INTER_AREA)


def transform_box(
    box: tuple[float, float, float, float], crop: Crop, size: tuple[int, int]
) -> tuple[tuple[float, float, float, float], float] | None:
    """Map a box in source pixels into the output image of ``crop`` resized to ``size`` = ``(width, height)``.

    Returns ``((x0, y0, x1, y1), visible)``: the part of the box inside the crop in output pixels (so within
    ``[0, width] x [0, height]``), and ``visible`` = area inside the crop / area of the box. Returns ``None`` when
    no part of the box is inside the crop or the box has no area. The caller clamps the box to the source frame
    first, so ``visible`` is the share of the in-frame box that the crop keeps.
    """
    bx0, by0, bx1, by1 = (float(v) for v in box)
    if not (bx1 > bx0 and by1 > by0):
        return None
    cx0, cy0, cx1, cy1 = crop
    ix0, iy0 = max(bx0, cx0), max(by0, cy0)
    ix1, iy1 = min(bx1, cx1), min(by1, cy1)
    if not (ix1 > ix0 and iy1 > iy0):
        return None
    # the kept share per axis, multiplied: each ratio is in (0, 1] and defined wherever the box has extent, where the
    # area itself may underflow to 0 (a 1e-10 x 5e-324 box) or overflow to inf (a 1e308 x 1e308 one)
    visible = min(1.0, ((ix1 - ix0) / (bx1 - bx0)) * ((iy1 - iy0) / (by1 - by0)))
    out_w, out_h = size
    sx = out_w / (cx1 - cx0)
    sy = out_h / (cy1 - cy0)
    ox0 = min(max((ix0 - cx0) * sx, 0.0), out_w)
    oy0 = min(max((iy0 - cy0) * sy, 0.0), out_h)
    ox1 = min(max((ix1 - cx0) * sx, 0.0), out_w)
    oy1 = min(max((iy1 - cy0) * sy, 0.0), out_h)
    if not (ox1 > ox0 and oy1 > oy0):
        return None
    return (ox0, oy0, ox1, oy1), visible


def transform_record_box(box: Box, crop: Crop, size: tuple[int, int]) -> Box | None:
    """``transform_box`` on a ``records.Box`` in source pixels: a new Box in output pixels with ``visible`` set.

    Every other field is kept. ``None`` when nothing of the box is inside the crop.
    """
    mapped = transform_box((box.x0, box.y0, box.x1, box.y1), crop, size)
    if mapped is None:
        return None
    (x0, y0, x1, y1), visible = mapped
    return Box(**{**box.model_dump(), "x0": x0, "y0": y0, "x1": x1, "y1": y1, "visible": visible})
