"""Encoding RGB images to JPEG / PNG bytes and back (OpenCV underneath; it works in BGR, this module in RGB)."""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

__all__ = ["ImageFormat", "decode_image", "encode_image"]

ImageFormat = Literal["jpeg", "png"]


def _check_rgb(rgb: np.ndarray) -> None:
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 uint8 RGB image, got {rgb.dtype} {rgb.shape}")


def encode_image(rgb: np.ndarray, fmt: ImageFormat = "jpeg", quality: int = 95) -> bytes:
    """Encode an H x W x 3 uint8 RGB image.

    ``jpeg``: baseline JPEG at ``quality`` (1-100), 4:2:0 chroma. ``png``: lossless, ``quality`` ignored.
    """
    _check_rgb(rgb)
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    if fmt == "jpeg":
        if not 1 <= quality <= 100:
            raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise ValueError(f"unknown image format {fmt!r}")
    if not ok:
        raise ValueError(f"{fmt} encoding failed")
    return buf.tobytes()


def decode_image(data: bytes) -> np.ndarray:
    """Decode JPEG / PNG bytes to an H x W x 3 uint8 RGB array (grey images get three equal channels)."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("not a decodable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
