"""The evaluation's numbers and outputs: Wilson intervals, settings checks, the table and the chart."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from mpi_data.eval.report import COLOURS, draw_success_chart, render_table
from mpi_data.eval.runner import MetaWorldConfig, score, wilson


@pytest.mark.parametrize(("k", "n", "low", "high"), [(0, 10, 0.0, 0.2775), (5, 10, 0.2366, 0.7634),
                                                     (10, 10, 0.7225, 1.0), (7, 25, 0.1428, 0.4758)])
def test_wilson_intervals_match_the_textbook_values(k, n, low, high):
    assert wilson(k, n) == pytest.approx((low, high), abs=1e-4)


def test_settings_keep_evaluation_positions_held_out_and_names_unique():
    assert MetaWorldConfig(demos=25, episodes=25).demos == 25
    with pytest.raises(ValidationError, match="must be held out"):
        MetaWorldConfig(demos=30, episodes=25)
    with pytest.raises(ValidationError, match="more than once"):
        MetaWorldConfig(tasks="hammer-v3,hammer-v3")
    assert MetaWorldConfig(tasks="hammer-v3,drawer-open-v3").tasks == ("hammer-v3", "drawer-open-v3")


def _result() -> dict:
    cfg = MetaWorldConfig(tasks=("hammer-v3", "drawer-open-v3"), demos=5, episodes=10, seeds=1)
    rows = {"state": {"hammer-v3": (10, 10), "drawer-open-v3": (6, 10)},
            "pixels": {"hammer-v3": (0, 10), "drawer-open-v3": (3, 10)}}
    encoders = {}
    for name, tasks in rows.items():
        encoders[name] = {"tasks": {t: score(*c) for t, c in tasks.items()}, "cpu_s": 12.3, "wall_s": 20.0,
                          "mean": score(sum(c[0] for c in tasks.values()), 20)}
    demos = {t: {"succeeded": 5, "failed_positions": [], "mean_steps": 80.0} for t in cfg.tasks}
    demos["assembly-v3"] = {"succeeded": 0, "failed_positions": [0, 1, 2, 3, 4], "mean_steps": None}
    return {"config": cfg.model_dump(mode="json"), "metaworld": "3.1.1", "confidence": 0.95, "demos": demos,
            "encoders": encoders}


def test_the_table_has_a_row_per_encoder_with_rates_intervals_and_counts():
    text = render_table(_result())
    rows = [line.split(" | ") for line in text.splitlines() if line.startswith("| `")]
    assert [r[0] for r in rows] == ["| `state`", "| `pixels`"]
    assert rows[0][1] == "1.00 [0.72, 1.00] (10/10)" and rows[1][1] == "0.00 [0.00, 0.28] (0/10)"
    assert rows[0][3] == "–"  # no demonstration of assembly succeeded: not evaluated, and said so
    assert rows[0][4] == "0.80 [0.58, 0.92] (16/20)" and rows[0][5] == "12 |"
    assert "held-out positions 40-49" in text and "Wilson" in text and "assembly-v3 0/5 (not evaluated)" in text


def test_the_chart_draws_each_bar_to_its_rate(tmp_path):
    path = draw_success_chart(_result(), tmp_path / "chart.png")
    img = cv2.imread(str(path))
    assert img is not None and img.shape[1] > 200

    def bar_height(colour) -> int:
        mask = np.all(img == colour, axis=2)
        mask[-60:] = False  # the legend's swatches
        cols = np.nonzero(mask.any(axis=0))[0]
        return int(mask[:, cols].sum(axis=0).max()) if len(cols) else 0

    full, empty = bar_height(COLOURS[0]), bar_height(COLOURS[1])
    assert full > 200 and empty < 0.35 * full  # state's 1.0 bar is full height; pixels' best is 0.3
