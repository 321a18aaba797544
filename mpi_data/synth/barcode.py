"""Frame-index barcode: drawn into every synthetic frame, read back from decoded, cropped or resized images.

Layout (all positions relative to the central ``h x h`` square of an ``h``-tall image, so the reader needs no
side information): a band from ``BAND_TOP * h`` to ``BAND_BOTTOM * h`` holds ``NUM_CELLS`` cells of equal width
spanning the square. White is 1, black is 0. Cells, left to right:

- 2 start guards ``1 0``,
- ``DATA_BITS`` data bits, most significant first (the frame index),
- ``CHECK_BITS`` check bits (XOR of the data nibbles, XOR ``CHECK_SALT``),
- 2 end guards ``0 1``.
"""

from __future__ import annotations

import numpy as np

DATA_BITS = 16
CHECK_BITS = 4
NUM_CELLS = 2 + DATA_BITS + CHECK_BITS + 2
MAX_VALUE = (1 << DATA_BITS) - 1
BAND_TOP = 0.025
BAND_BOTTOM = 0.105
CHECK_SALT = 0b0101
MIN_CONTRAST = 64.0


def _check(value: int) -> int:
    c = CHECK_SALT
    for shift in range(0, DATA_BITS, 4):
        c ^= (value >> shift) & 0xF
    return c


def encode_bits(value: int) -> list[int]:
    """The cell values (1 white, 0 black) that encode ``value``."""
    if not 0 <= value <= MAX_VALUE:
        raise ValueError(f"barcode value {value} outside 0..{MAX_VALUE}")
    data = [(value >> (DATA_BITS - 1 - i)) & 1 for i in range(DATA_BITS)]
    chk = _check(value)
    check = [(chk >> (CHECK_BITS - 1 - i)) & 1 for i in range(CHECK_BITS)]
    return [1, 0, *data, *check, 0, 1]


def band_rows(height: int) -> tuple[int, int]:
    """Rows [y0, y1) of the barcode band in an image of this height."""
    return int(round(BAND_TOP * height)), int(round(BAND_BOTTOM * height))


def cell_columns(width: int, height: int) -> np.ndarray:
    """Column edges (NUM_CELLS + 1 integers) of the cells in an image of this size, for drawing."""
    x0 = (width - height) // 2
    return np.array([x0 + (k * height) // NUM_CELLS for k in range(NUM_CELLS + 1)], dtype=np.int64)


def draw_barcode_luma(y_plane: np.ndarray, value: int, white: int = 235, black: int = 16) -> None:
    """Draw the barcode of ``value`` into a luma plane (H x W, uint8) in place."""
    h, w = y_plane.shape
    r0, r1 = band_rows(h)
    edges = cell_columns(w, h)
    for k, bit in enumerate(encode_bits(value)):
        y_plane[r0:r1, edges[k] : edges[k + 1]] = white if bit else black


def draw_barcode_rgb(img: np.ndarray, value: int) -> None:
    """Draw the barcode of ``value`` into an RGB image (H x W x 3, uint8) in place."""
    h, w = img.shape[:2]
    r0, r1 = band_rows(h)
    edges = cell_columns(w, h)
    for k, bit in enumerate(encode_bits(value)):
        img[r0:r1, edges[k] : edges[k + 1]] = 255 if bit else 0


def read_barcode(img: np.ndarray) -> int:
    """Read the frame index from an RGB (or grey) uint8 image that shows a synthetic frame.

    Works on the full frame, on its central square (cropped and resized, JPEG round-tripped) and on a frame resized
    on its short side: the barcode is looked for in the central ``img.shape[0]``-wide square. Raises ValueError when
    the image carries no valid barcode (guards missing, too little contrast, an ambiguous cell or a failed check).
    """
    a = np.asarray(img)
    if a.ndim not in (2, 3):
        raise ValueError(f"expected an H x W x 3 or H x W image, got shape {a.shape}")
    h, w = a.shape[:2]
    if h < 24 or w < h:
        raise ValueError(f"image {w}x{h} too small or narrower than tall: no barcode square")
    x0 = (w - h) / 2.0
    cell = h / NUM_CELLS
    yc = (BAND_TOP + BAND_BOTTOM) / 2.0 * h
    hy = max(0.5, 0.2 * (BAND_BOTTOM - BAND_TOP) * h)
    hx = max(0.5, 0.2 * cell)
    r0 = int(np.floor(yc - hy))
    r1 = int(np.ceil(yc + hy))
    band = a[r0:r1].astype(np.float32)
    if band.ndim == 3:
        band = band[..., :3].mean(axis=2)
    values = np.empty(NUM_CELLS, dtype=np.float64)
    for k in range(NUM_CELLS):
        xc = x0 + (k + 0.5) * cell
        c0 = int(np.floor(xc - hx))
        c1 = int(np.ceil(xc + hx))
        values[k] = float(band[:, c0:c1].mean())
    white = (values[0] + values[-1]) / 2.0
    black = (values[1] + values[-2]) / 2.0
    contrast = white - black
    if contrast < MIN_CONTRAST:
        raise ValueError(f"no barcode: guard contrast {contrast:.1f} below {MIN_CONTRAST}")
    threshold = (white + black) / 2.0
    if np.any(np.abs(values - threshold) < 0.2 * contrast):
        raise ValueError("no barcode: ambiguous cells")
    bits = [int(v > threshold) for v in values]
    if bits[:2] != [1, 0] or bits[-2:] != [0, 1]:
        raise ValueError("no barcode: guard cells do not match")
    value = 0
    for b in bits[2 : 2 + DATA_BITS]:
        value = (value << 1) | b
    chk = 0
    for b in bits[2 + DATA_BITS : 2 + DATA_BITS + CHECK_BITS]:
        chk = (chk << 1) | b
    if chk != _check(value):
        raise ValueError("no barcode: check bits do not match")
    return value
