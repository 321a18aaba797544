"""The gate: no rollouts, the held-out trajectories replayed clean and under shifted looks, three numbers per
encoder and features setting, never on the table's positions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mpi_data.eval.config import MetaWorldConfig
from mpi_data.eval.gate import SCORES, run_gate
from mpi_data.eval.metaworld import EvalError

TASK, OTHER = "button-press-topdown-v3", "drawer-open-v3"


def test_the_gate_scores_each_encoder_on_shifted_replays(metaworld, tmp_path, tiny_text_encoder):
    recipe = tmp_path / "tiny.toml"
    recipe.write_text(f'preset = "tiny"\n[model]\nimage_size = 32\npatch_size = 8\n'
                      f'text_encoder = "{tiny_text_encoder}"\n')
    cfg = MetaWorldConfig(tasks=(TASK, OTHER), demos=4, episodes=2, image_size=64, benchmark_seed=1,
                          bc={"steps": 40})
    # the tasks scored in two worker processes
    result = run_gate(cfg, ["state", f"random:{recipe}"], ["aggregate", "pcmap"], tmp_path / "out",
                      tmp_path / "demos", workers=2)
    # state has its own features: one row, whatever the features settings
    assert list(result["rows"]) == ["state (aggregate)", f"random:{recipe} (aggregate)", f"random:{recipe} (pcmap)"]
    assert result["held_out_positions"] == [48, 49]
    state, visual = result["rows"]["state (aggregate)"], result["rows"][f"random:{recipe} (pcmap)"]
    # the shift is visual only: the state sees the same numbers in both replays; the object is in the state
    assert state["action_error"] == state["action_error_clean"] and state["object_r2"] == state["object_r2_clean"]
    assert state["object_r2"] > 0.99 and 0 < state["action_error"] < 1.5
    assert visual["action_error"] != visual["action_error_clean"] and visual["feature_rank"] > 1
    assert visual["tasks"][TASK]["train_pairs"] > 100 and list(visual["tasks"]) == [TASK, OTHER]
    for key in SCORES:  # a row is the mean over its tasks
        assert visual[key] == pytest.approx(np.mean([visual["tasks"][t][key] for t in (TASK, OTHER)]))
    # one task in this process gives that task's numbers exactly: they do not depend on the workers
    alone = run_gate(cfg.model_copy(update={"tasks": (OTHER,)}), ["state", f"random:{recipe}"], ["aggregate", "pcmap"],
                     tmp_path / "alone", tmp_path / "demos", workers=1)
    for name, row in alone["rows"].items():
        assert row["tasks"][OTHER] == result["rows"][name]["tasks"][OTHER], name
    saved = json.loads((tmp_path / "out" / "gate.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(result["rows"]))
    table = (tmp_path / "out" / "gate.md").read_text()
    assert f"| `random:{recipe} (pcmap)` | " in table and "positions 48-49 replayed under shifted looks" in table
    # the shifted replays are cached apart from the clean ones
    folders = sorted({p.name for p in (tmp_path / "demos").rglob("seed1-*") if p.is_dir()})  # one pair per task
    assert folders == ["seed1-corner-64-fast", "seed1-corner-64-fast-appearance"]


def test_the_gate_never_looks_at_the_table_positions(tmp_path):
    with pytest.raises(EvalError, match="never runs on benchmark seed 0"):
        run_gate(MetaWorldConfig(tasks=(TASK,)), ["state"], ["aggregate"], tmp_path, tmp_path)
