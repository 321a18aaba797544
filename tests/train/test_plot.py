"""loss.png: the running mean a long run's noisy losses are drawn with, and the picture of short and long runs."""

from __future__ import annotations

import cv2
import pytest

from mpi_data.train.plot import SMOOTH_FROM, _running_mean, draw_loss_curve


def test_running_mean_averages_the_last_window():
    assert _running_mean([1.0, 2.0, 3.0, 4.0, 5.0], 2) == [1.0, 1.5, 2.5, 3.5, 4.5]
    assert _running_mean([4.0, 2.0], 5) == [4.0, 3.0]


@pytest.mark.parametrize("steps", [10, 4 * SMOOTH_FROM])
def test_short_and_long_runs_draw_a_picture(tmp_path, steps):
    records = [{"step": s, "lr": 1e-3 * (1 - s / (steps + 1)), "loss": 3.0 / s ** 0.2 + (1e-3 if s % 7 else -2.9),
                "loss_pred": 1.0, "loss_det": 1.0, "loss_con": 1.0 / s ** 0.3} for s in range(1, steps + 1)]
    for r in records[4::5]:
        r.update(val_loss=2.0, val_loss_pred=0.9, val_loss_det=1.1, val_loss_con=0.5)
    image = cv2.imread(str(draw_loss_curve(records, tmp_path / "loss.png", title="runs/x")))
    assert image.shape == (540, 900, 3)
    assert (image < 128).any(axis=2).mean() > 0.02  # curves, axes and text, not an empty canvas
