"""The evaluation's numbers and outputs: Wilson intervals, settings checks, the table and the chart."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from mpi_data.eval.report import CHART_COLOURS, draw_success_chart, render_table, success_figure
from mpi_data.eval.runner import MetaWorldConfig, _task_score, score, wilson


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


def test_the_chart_has_a_labelled_bar_and_whisker_per_encoder_and_group(tmp_path):
    from matplotlib.colors import to_hex
    from matplotlib.container import BarContainer, ErrorbarContainer

    result = _result()
    fig = success_figure(result)
    ax = fig.axes[0]
    bars = [c.patches[0] for c in ax.containers if isinstance(c, BarContainer)]
    whiskers = [c.lines[2][0].get_segments()[0] for c in ax.containers if isinstance(c, ErrorbarContainer)]
    # state then pixels, each over hammer, drawer-open and the mean (assembly: not evaluated, no bar)
    scores = [s for row in result["encoders"].values() for s in (*row["tasks"].values(), row["mean"])]
    assert [b.get_height() for b in bars] == pytest.approx([s["rate"] for s in scores])
    assert np.asarray(whiskers)[:, :, 1] == pytest.approx(np.array([(s["ci_low"], s["ci_high"]) for s in scores]))
    assert [to_hex(b.get_facecolor()) for b in bars] == [CHART_COLOURS[0]] * 3 + [CHART_COLOURS[1]] * 3
    values = [t for t in ax.texts if t.get_text() != "not evaluated"]
    assert [t.get_text() for t in values] == ["1.00", "0.60", "0.80", "0.00", "0.30", "0.15"]
    for bar, s, text in zip(bars, scores, values, strict=True):   # every bar's value, just above its whisker
        x, y = text.get_position()
        assert x == pytest.approx(bar.get_x() + bar.get_width() / 2) and s["ci_high"] < y < s["ci_high"] + 0.05
    assert len(ax.texts) == len(values) + 1                        # + assembly's "not evaluated"
    # pixels' 0/10 on hammer: a thick line in its colour over the baseline where the bar has no height
    zero = bars[3]
    stubs = [c for c in ax.collections if c.get_linewidth()[0] >= 4]
    assert len(stubs) == 1 and to_hex(stubs[0].get_color()[0]) == CHART_COLOURS[1]
    (x0, y0), (x1, y1) = stubs[0].get_segments()[0]
    assert y0 == y1 == 0 and x0 < zero.get_x() + zero.get_width() / 2 < x1
    assert [t.get_text() for t in ax.get_xticklabels()] == ["hammer", "drawer-open", "assembly", "mean (pooled)"]
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["state", "pixels"]
    assert ax.get_ylabel() == "success rate" and ax.get_xlabel().startswith("Meta-World task")
    assert "95% Wilson" in ax.get_title() and "10 held-out episodes × 1 BC seed per task" in ax.get_title()

    path = draw_success_chart(result, tmp_path / "chart.png")
    with Image.open(path) as png:
        assert png.format == "PNG" and png.width > 800 and png.height > 500
        rgb = np.asarray(png.convert("RGB"))
    state = np.all(rgb == tuple(int(CHART_COLOURS[0][i:i + 2], 16) for i in (1, 3, 5)), axis=2)
    assert state.sum(axis=0).max() > 0.5 * rgb.shape[0]     # state's bar of 1.0 spans most of the height


def test_long_encoder_names_widen_the_chart_instead_of_squeezing_it(tmp_path, recwarn):
    result = _result()
    long = "random:/tmp/pytest-of-someone/pytest-1234/test_a_rather_long_test_name_of_the_suite0/recipes/tiny.toml"
    result["encoders"] = {"state": result["encoders"]["state"], long: result["encoders"]["pixels"]}
    short = success_figure(_result()).get_size_inches()[0]
    fig = success_figure(result)
    assert fig.get_size_inches()[0] > short
    draw_success_chart(result, tmp_path / "chart.png")
    assert not [w for w in recwarn if "constrained_layout" in str(w.message)]
    legend = fig.legends[0].get_window_extent(fig.canvas.get_renderer())
    assert 0 <= legend.x0 and legend.x1 <= fig.bbox.width


def test_a_chart_before_any_score_is_drawn_without_warnings(tmp_path, recwarn):
    result = _result()
    for row in result["encoders"].values():
        row["tasks"], row["mean"] = {}, None
    fig = success_figure(result)
    assert not fig.legends and not fig.axes[0].containers
    assert [t.get_text() for t in fig.axes[0].texts] == ["not evaluated"]    # assembly; the others are pending
    draw_success_chart(result, tmp_path / "chart.png")
    assert not recwarn.list and (tmp_path / "chart.png").stat().st_size > 0


def test_an_encoder_not_scored_on_a_task_is_marked_not_applicable():
    result = _result()
    result["encoders"]["partial"] = {"tasks": {"hammer-v3": score(4, 10)}, "cpu_s": 1.0, "wall_s": 1.0,
                                     "mean": score(4, 10)}
    ax = success_figure(result).axes[0]
    texts = [t.get_text() for t in ax.texts]
    assert texts.count("n/a") == 1 and texts.count("0.40") == 2


def test_a_task_score_lists_its_evaluation_positions_one_by_one():
    cfg = MetaWorldConfig(tasks=("hammer-v3",), demos=5, episodes=3, seeds=2)
    runs = [{"won": won, "steps": [10, 20, 30], "unstable": unstable, "feature_dim": 8, "train_pairs": 100,
             "cpu_s": 1.0, "wall_s": 1.0, "cached": cached}
            for won, unstable, cached in (([True, False, True], [0, 2, 0], True), ([False, False, True], [0, 0, 1],
                                                                                   False))]
    task = _task_score(runs, cfg)
    assert task["positions"] == [47, 48, 49]                       # outcomes[seed][i] is position positions[i]
    assert task["outcomes"] == [[True, False, True], [False, False, True]]
    assert (task["successes"], task["trials"], task["per_seed"]) == (3, 6, [2, 1])
    assert task["cached_seeds"] == 1
    assert (task["unstable_episodes"], task["unstable_steps"]) == (2, 3)  # the episodes keep their outcomes
    result = _result()
    result["encoders"]["state"]["tasks"]["hammer-v3"].update(unstable_episodes=2, unstable_steps=3)
    note = [line for line in render_table(result).splitlines() if line.startswith("Unstable simulations")]
    assert len(note) == 1 and "`state` on hammer-v3: 2 episode(s), 3 step(s)" in note[0]
    assert not any(line.startswith("Unstable") for line in render_table(_result()).splitlines())


def test_unshifted_policies_keep_their_cache_keys_and_shifted_ones_get_their_own(tmp_path):
    """The shift decides a policy's outcome, so it is in the key; without one, the key is what it was before the
    setting existed (the digest of the BC settings, episodes and horizon), so earlier outcomes are read back."""
    import hashlib
    import json

    from mpi_data.eval.runner import _Policy, policy_cache

    cfg = MetaWorldConfig(tasks=("button-press-topdown-v3",))
    job = _Policy("button-press-topdown-v3", "state", 0, str(tmp_path / "state-cpu-pos0.npz"), cfg, str(tmp_path))
    before = json.dumps({"bc": cfg.bc.model_dump(mode="json"), "episodes": cfg.episodes, "horizon": cfg.horizon},
                        sort_keys=True)
    assert policy_cache(job).name == f"state-cpu-pos0-{hashlib.sha256(before.encode()).hexdigest()[:12]}-seed0.json"
    shifted = _Policy(job.task, job.encoder, 0, job.features, cfg.model_copy(update={"shift": "appearance"}),
                      job.work)
    assert policy_cache(shifted) != policy_cache(job)


def test_the_scale_chart_draws_each_regime_against_world_size_beside_random_init():
    from mpi_data.eval.report import scale_figure

    def rate(r, low, high):
        return {"rate": r, "ci_low": low, "ci_high": high, "trials": 50}

    curve = {"config": {"episodes": 10, "seeds": 1}, "random_init": {"success": rate(0.4, 0.3, 0.5)}, "points": [
        {"episodes": 40, "regime": "equal", "success": rate(0.5, 0.4, 0.6)},
        {"episodes": 10, "regime": "equal", "success": rate(0.2, 0.1, 0.3)},
        {"episodes": 10, "regime": "scaled", "success": rate(0.1, 0.05, 0.2)},
        {"episodes": 40, "regime": "scaled", "success": rate(0.5, 0.4, 0.6)}]}
    ax = scale_figure(curve).axes[0]
    regimes = {c.get_label(): c.lines[0] for c in ax.containers}
    assert list(regimes["steps fixed"].get_ydata()) == [0.2, 0.5]
    assert list(regimes["steps scaled with the data"].get_ydata()) == [0.1, 0.5]
    assert [line.get_ydata() for line in ax.get_lines() if line.get_label() == "random init"] == [[0.4, 0.4]]
    assert ax.get_xscale() == "log" and [t.get_text() for t in ax.get_xticklabels()] == ["10", "40"]
