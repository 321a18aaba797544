from __future__ import annotations

import random

import numpy as np
import pytest

from mpi_data.frames.geometry import crop_resize, output_size, plan_crop, transform_box, transform_record_box
from mpi_data.records import Box

CROP = (80, 0, 560, 480)  # centre crop of 640 x 480
S = 224 / 480


def test_plan_crop():
    assert plan_crop(640, 480, "center") == CROP
    assert plan_crop(480, 640, "center") == (0, 80, 480, 560)
    assert plan_crop(1920, 1080, "center") == (420, 0, 1500, 1080)
    assert plan_crop(641, 480, "center") == (80, 0, 560, 480)
    assert plan_crop(500, 500, "center") == (0, 0, 500, 500)
    assert plan_crop(640, 480, "full") == (0, 0, 640, 480)
    with pytest.raises(ValueError):
        plan_crop(640, 480, "middle")


def test_output_size():
    assert output_size(CROP, 224, "center") == (224, 224)
    assert output_size((0, 0, 640, 480), 224, "full") == (299, 224)  # 298.67 rounds up
    assert output_size((0, 0, 480, 640), 224, "full") == (224, 299)
    assert output_size((0, 0, 1920, 1080), 224, "full") == (398, 224)  # 398.2 rounds down
    assert output_size((0, 0, 300, 300), 224, "full") == (224, 224)


def test_transform_box_hand_computed():
    (box, visible) = transform_box((80, 0, 560, 480), CROP, (224, 224))
    assert box == pytest.approx((0, 0, 224, 224)) and visible == 1.0
    (box, visible) = transform_box((100, 60, 200, 120), CROP, (224, 224))
    assert box == pytest.approx(((100 - 80) * S, 60 * S, (200 - 80) * S, 120 * S))
    assert box == pytest.approx((9.3333, 28.0, 56.0, 56.0), abs=1e-3)
    assert visible == 1.0


def test_transform_box_half_outside():
    (box, visible) = transform_box((40, 100, 120, 200), CROP, (224, 224))  # left half is left of x=80
    assert visible == pytest.approx(0.5)
    assert box == pytest.approx((0.0, 100 * S, 40 * S, 200 * S))
    (box, visible) = transform_box((520, 10, 600, 30), CROP, (224, 224))  # right half is right of x=560
    assert visible == pytest.approx(0.5)
    assert box[2] == pytest.approx(224.0)


def test_transform_box_nothing_visible():
    assert transform_box((0, 0, 80, 100), CROP, (224, 224)) is None  # touches the crop edge only
    assert transform_box((600, 0, 640, 100), CROP, (224, 224)) is None
    assert transform_box((100, 100, 100, 200), CROP, (224, 224)) is None  # no area


def test_transform_box_full_mode():
    (box, visible) = transform_box((320, 240, 640, 480), (0, 0, 640, 480), (299, 224))
    assert box == pytest.approx((320 * 299 / 640, 112.0, 299.0, 224.0)) and visible == 1.0


def test_transform_record_box():
    b = Box(
        object_type="object_of_change", noun="lid_(cap,_cover,_lid)", noun_readable="lid", x0=40, y0=100, x1=120, y1=200
    )
    out = transform_record_box(b, CROP, (224, 224))
    assert out is not None and out is not b
    assert (out.x0, out.y1) == pytest.approx((0.0, 200 * S))
    assert out.visible == pytest.approx(0.5)
    assert (out.object_type, out.noun, out.noun_readable) == (b.object_type, b.noun, b.noun_readable)
    assert (b.x0, b.visible) == (40, 1.0)  # the input is unchanged
    gone = Box(object_type="left_hand", x0=0, y0=0, x1=50, y1=50)
    assert transform_record_box(gone, CROP, (224, 224)) is None


def _pixel_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


@pytest.mark.parametrize("mode", ["center", "full"])
@pytest.mark.parametrize(("width", "height"), [(640, 480), (480, 640), (1920, 1080)])
def test_crop_resize_moves_pixels_where_transform_box_says(mode, width, height):
    rng = random.Random(f"{mode}{width}")
    crop = plan_crop(width, height, mode)
    size = output_size(crop, 224, mode)
    for _ in range(8):
        x0, y0 = rng.randrange(0, width - 60), rng.randrange(0, height - 60)
        x1, y1 = rng.randrange(x0 + 40, min(width, x0 + 400) + 1), rng.randrange(y0 + 40, min(height, y0 + 400) + 1)
        img = np.zeros((height, width, 3), np.uint8)
        img[..., 2] = 90  # blue background: the rectangle is found by its red channel
        img[y0:y1, x0:x1] = (230, 40, 20)
        out = crop_resize(img, crop, size)
        assert out.shape == (size[1], size[0], 3) and out.dtype == np.uint8
        mapped = transform_box((x0, y0, x1, y1), crop, size)
        red = out[..., 0] > 115  # half-covered output pixels count as inside
        if mapped is None:
            assert not red.any()
            continue
        box, visible = mapped
        cx0, cy0, cx1, cy1 = crop
        inside = (min(x1, cx1) - max(x0, cx0)) * (min(y1, cy1) - max(y0, cy0))
        assert visible == pytest.approx(inside / ((x1 - x0) * (y1 - y0)))
        assert np.allclose(_pixel_bbox(red), box, atol=1.0), (_pixel_bbox(red), box)


def test_crop_resize_identity_and_bad_crop():
    img = np.arange(48 * 64 * 3, dtype=np.uint8).reshape(48, 64, 3)
    assert np.array_equal(crop_resize(img, (8, 0, 56, 48), (48, 48)), img[:, 8:56])
    with pytest.raises(ValueError):
        crop_resize(img, (0, 0, 65, 48), (32, 32))


@pytest.mark.parametrize("degrees", [0, 90, 180, -90, 270])
def test_rotate_box_follows_the_pixels_of_rotate_image(degrees):
    from mpi_data.frames.geometry import rotate_box, rotate_image

    w, h = 13, 7
    img = np.zeros((h, w), np.uint8)
    img[2:5, 3:11] = 1  # the box (3, 2, 11, 5)
    turned = rotate_image(img, degrees)
    ys, xs = np.nonzero(turned)
    assert rotate_box((3, 2, 11, 5), w, h, degrees) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)


# ---- totality over every finite float -----------------------------------------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FINITE = st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=True)
SIZES = st.tuples(st.integers(1, 4000), st.integers(1, 4000))


@settings(max_examples=500, deadline=None)
@given(FINITE, FINITE, FINITE, FINITE, SIZES, st.sampled_from(["center", "full"]), st.sampled_from([0, 90, 180, 270]),
       st.integers(16, 512))
def test_box_geometry_is_total_over_finite_floats(a, b, c, d, frame, mode, degrees, image_size):
    """Any finite box, subnormal or huge, maps to a box of positive area inside the output image, or to nothing; it
    never raises (a 1e-10 x 5e-324 box once divided by an area that underflowed to 0)."""
    from mpi_data.frames.geometry import rotate_box

    width, height = frame
    box = (min(a, c), min(b, d), max(a, c), max(b, d))
    turned = rotate_box(box, width, height, degrees)
    w, h = (height, width) if degrees in (90, 270) else (width, height)
    crop = plan_crop(w, h, mode)
    size = output_size(crop, image_size, mode)
    mapped = transform_box(turned, crop, size)
    if mapped is None:
        return
    (x0, y0, x1, y1), visible = mapped
    assert 0.0 <= x0 < x1 <= size[0] and 0.0 <= y0 < y1 <= size[1]
    assert 0.0 <= visible <= 1.0  # 0.0 only where the true share is below the smallest float
    record = transform_record_box(Box(object_type="object_of_change", x0=turned[0], y0=turned[1], x1=turned[2],
                                      y1=turned[3]), crop, size) if turned[2] > turned[0] and turned[3] > turned[1] \
        else None
    assert record is None or 0.0 <= record.visible <= 1.0


def test_a_box_whose_area_underflows_keeps_its_share():
    """The example of the report: 1e-10 x 5e-324 has positive extent on both axes and an area of 0.0."""
    assert 1e-10 * 5e-324 == 0.0
    mapped = transform_box((0.0, 0.0, 1e-10, 5e-324), (0, 0, 100, 100), (50, 50))
    assert mapped is None or mapped[1] == 1.0  # the whole box is inside; its output height underflows to nothing
    (x0, y0, x1, y1), visible = transform_box((-1e-10, 0.0, 1e-10, 5e-324), (0, 0, 100, 200), (100, 200))
    assert visible == 0.5 and x1 > x0 and y1 > y0
