"""`ablate --eval metaworld`: downstream success joins the ablation table; finished runs are scored, not retrained."""

from __future__ import annotations

import json

import pytest

import mpi_data.train.ablate as ablate_module
from mpi_data.train.ablate import ablate
from tests.train.helpers import make_build

TASK = "button-press-topdown-v3"


def _grid(tmp_path, text_encoder, episodes: int):
    base = tmp_path / "base.toml"
    base.write_text(f'preset = "tiny"\nbase_lr = 0.05\nwarmup_epochs = 1\neffective_batch = 8\nmax_steps = 2\n'
                    f'num_workers = 0\ndevice = "cpu"\n[model]\nimage_size = 32\npatch_size = 8\n'
                    f'text_encoder = "{text_encoder}"\n[loader]\nbatch_size = 4\n')
    grid = tmp_path / "grid.toml"
    grid.write_text(f'base = "base.toml"\n[probe]\nridge = 0.1\ndevice = "cpu"\n'
                    f'[metaworld]\ntasks = ["{TASK}"]\ndemos = 3\nepisodes = {episodes}\nseeds = 1\n'
                    f'image_size = 32\nhorizon = 20\nbc = {{steps = 50}}\n[[runs]]\nname = "mpi"\n')
    return grid


@pytest.mark.long
def test_success_is_tabulated_and_finished_runs_are_scored_without_retraining(metaworld, tmp_path,
                                                                           tiny_text_encoder, monkeypatch):
    build = make_build(tmp_path / "build", n_train=16, n_val=8)
    root = tmp_path / "runs"
    table = ablate(build, _grid(tmp_path, tiny_text_encoder, episodes=2), root)
    assert "Meta-World" not in table.read_text()  # without evaluate the table is the probe's alone

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(ablate_module, "train", no_training)
    text = ablate(build, _grid(tmp_path, tiny_text_encoder, episodes=2), root, evaluate="metaworld").read_text()
    head, _, mpi = text.splitlines()[2:5]
    assert head.endswith("| Meta-World success |")
    done = json.loads((root / "mpi" / "done.json").read_text())
    mean = done["metaworld"]["mean"]
    assert mean["trials"] == 2 and mpi.endswith(f"| {mean['rate']:.2f} [{mean['ci_low']:.2f}, "
                                                f"{mean['ci_high']:.2f}] |")
    assert (root / "mpi" / "metaworld" / "metaworld.md").exists()
    assert "held-out episodes" in text

    text = ablate(build, _grid(tmp_path, tiny_text_encoder, episodes=3), root, evaluate="metaworld").read_text()
    assert json.loads((root / "mpi" / "done.json").read_text())["metaworld"]["mean"]["trials"] == 3
    assert list((root / "metaworld-demos").rglob("*.npz")) and "| mpi |" in text
