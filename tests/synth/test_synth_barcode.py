from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpi_data.synth import find_box, read_barcode
from mpi_data.synth.barcode import MAX_VALUE, NUM_CELLS, draw_barcode_rgb, encode_bits
from tests.synth.imaging import center_224, jpeg_round_trip


def _frame(value: int, w: int = 640, h: int = 480, grey: int = 128) -> np.ndarray:
    img = np.full((h, w, 3), grey, dtype=np.uint8)
    draw_barcode_rgb(img, value)
    return img


def test_layout_has_guards_and_check_bits() -> None:
    bits = encode_bits(0)
    assert len(bits) == NUM_CELLS >= 16 + 4
    assert bits[:2] == [1, 0] and bits[-2:] == [0, 1]
    with pytest.raises(ValueError):
        encode_bits(MAX_VALUE + 1)


@settings(max_examples=40, deadline=None)
@given(
    value=st.integers(0, MAX_VALUE),
    size=st.sampled_from([(640, 480), (1920, 1080), (1440, 1080), (320, 240)]),
    grey=st.integers(40, 215),
)
def test_round_trip_through_crop_resize_jpeg(value: int, size: tuple[int, int], grey: int) -> None:
    img = _frame(value, *size, grey=grey)
    assert read_barcode(img) == value
    assert read_barcode(jpeg_round_trip(center_224(img))) == value
    w, h = size
    short = cv2.resize(img, (int(round(w * 224 / h)), 224), interpolation=cv2.INTER_AREA)
    assert read_barcode(jpeg_round_trip(short)) == value


@pytest.mark.parametrize(
    "img",
    [
        np.zeros((224, 224, 3), np.uint8),
        np.full((224, 224, 3), 255, np.uint8),
        np.full((480, 640, 3), 128, np.uint8),
        np.random.default_rng(0).integers(0, 256, (224, 224, 3)).astype(np.uint8),
        np.random.default_rng(1).integers(0, 256, (480, 640, 3)).astype(np.uint8),
    ],
    ids=["black", "white", "grey", "noise224", "noise640"],
)
def test_raises_without_barcode(img: np.ndarray) -> None:
    with pytest.raises(ValueError):
        read_barcode(img)


def test_raises_on_corrupted_barcode() -> None:
    img = _frame(1234)
    # flip one data cell: the check bits no longer match
    h, w = img.shape[:2]
    x0 = (w - h) // 2
    cell = h // NUM_CELLS
    y = int(0.065 * h)
    current = img[y, x0 + 5 * cell + cell // 2, 0]
    img[int(0.025 * h) : int(0.105 * h), x0 + 5 * cell : x0 + 6 * cell] = 255 - current
    with pytest.raises(ValueError):
        read_barcode(img)
    with pytest.raises(ValueError):
        read_barcode(np.zeros((480, 300, 3), np.uint8))  # narrower than tall


def test_find_box() -> None:
    img = np.full((100, 200, 3), 120, np.uint8)
    img[10:30, 50:90] = (225, 30, 30)
    img[60:70, 5:8] = (225, 30, 30)  # a smaller blob of the same colour: the largest one wins
    img[40:80, 120:180] = (30, 190, 30)
    assert find_box(img, (225, 30, 30)) == (50, 10, 90, 30)
    assert find_box(img, (210, 45, 20)) == (50, 10, 90, 30)  # within tolerance
    assert find_box(img, (30, 190, 30)) == (120, 40, 180, 80)
    assert find_box(img, (30, 60, 225)) is None
