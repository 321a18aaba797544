from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from mpi_data.frames.encode import decode_image, encode_image


def red(h: int = 32, w: int = 48) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 255
    return img


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_red_stays_red_in_pil(fmt):
    data = encode_image(red(), fmt)
    with Image.open(io.BytesIO(data)) as im:
        assert im.format == {"jpeg": "JPEG", "png": "PNG"}[fmt]
        assert im.size == (48, 32)
        r, g, b = np.asarray(im.convert("RGB")).reshape(-1, 3).mean(axis=0)
    assert r > 240 and g < 15 and b < 15, (r, g, b)


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_round_trip(fmt):
    yy, xx = np.mgrid[0:64, 0:96]
    img = np.stack([xx * 255 // 95, yy * 255 // 63, np.full_like(xx, 60)], axis=-1).astype(np.uint8)
    back = decode_image(encode_image(img, fmt, quality=95))
    assert back.shape == img.shape and back.dtype == np.uint8
    if fmt == "png":
        assert np.array_equal(back, img)
    else:
        assert np.abs(back.astype(int) - img).mean() < 3
    assert decode_image(encode_image(red(), fmt))[..., 0].min() > 240


def test_quality_changes_size():
    img = np.random.default_rng(1).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    assert len(encode_image(img, "jpeg", quality=50)) < len(encode_image(img, "jpeg", quality=95))


def test_bad_input():
    with pytest.raises(ValueError):
        encode_image(np.zeros((8, 8), np.uint8))
    with pytest.raises(ValueError):
        encode_image(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError):
        encode_image(red(), "gif")
    with pytest.raises(ValueError):
        decode_image(b"not an image")
