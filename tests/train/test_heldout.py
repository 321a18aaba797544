"""L_pred's trivial baselines: every linear predictor's loss from one pass of moments, and the least-squares blend
that no other mix of the two input frames beats on the split it was fitted on."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mpi_data.model import PaperMPI
from mpi_data.train.heldout import TRIVIAL, _blend_loss, pred_baselines


def test_the_moments_give_the_loss_of_any_blend():
    gen = torch.Generator().manual_seed(0)
    i, s, t = (torch.randn(4, 16, 48, generator=gen, dtype=torch.float64) for _ in range(3))
    t = 0.3 * i - 0.6 * s + 0.2 * t
    m = torch.stack([(i * i).sum(), (i * s).sum(), (s * s).sum(), (i * t).sum(), (s * t).sum(), (t * t).sum(),
                     torch.tensor(float(t.numel()), dtype=torch.float64)])
    for a, b in ((0, 0), (1, 0), (0, 1), (0.5, 0.5), (0.3, -0.6), (-1.2, 2.0)):
        assert _blend_loss(m, a, b) == pytest.approx(float(F.mse_loss(a * i + b * s, t)), rel=1e-9)


def test_the_blend_is_the_best_mix_where_it_was_fitted(toy_build, tiny_train):
    cfg = tiny_train()
    model = PaperMPI(cfg.model)
    fitted = pred_baselines(model, toy_build, "train", cfg.loader, fit_split="train")
    assert list(fitted["losses"]) == list(TRIVIAL)
    assert fitted["best"] == "blend"
    assert all(fitted["losses"]["blend"] <= loss + 1e-12 for loss in fitted["losses"].values())
    # normalised patches have (n - 1) / n of unit variance per element (a little less for flat patches, with the
    # normalisation's eps): predicting each patch's mean scores that
    patch = 3 * cfg.model.patch_size ** 2
    assert fitted["losses"]["zero"] == pytest.approx((patch - 1) / patch, rel=1e-3)
    held = pred_baselines(model, toy_build, "val", cfg.loader)  # the same blend, scored on val
    assert held["blend"] == fitted["blend"] and set(held["losses"]) == set(TRIVIAL)


def test_probe_prints_each_loss_beside_its_baseline(toy_build, tiny_train, tmp_path):
    """`mpi-data probe` also scores the checkpoint's pre-training losses on val, with its own loader settings:
    L_pred beside the best trivial predictor (and every one of them), L_det beside the best constant box, L_con
    beside chance."""
    from mpi_data.train.heldout import checkpoint_held_out
    from mpi_data.train.loop import train
    from tests.cli_run import cli_here

    train(tiny_train(max_steps=2, checkpoint_every=2), toy_build, tmp_path / "run")
    held = checkpoint_held_out(tmp_path / "run" / "last.pt", toy_build)
    assert held.split == "val" and held.n == 16 and held.trivial_pred == min(held.pred_baselines["losses"].values())
    result = cli_here(["probe", "--checkpoint", str(tmp_path / "run" / "last.pt"), "--shards", str(toy_build)])
    assert result.returncode == 0, result.stdout + result.stderr
    lines = [x for x in result.stderr.splitlines() if x.startswith("held-out losses (val, 16 samples): ")]
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert f"L_pred {held.loss_pred:.3f}; best trivial predictor {held.trivial_pred_name}" in line
    assert "blend " in line and "L_det " in line and "best constant box" in line and "chance ln 4" in line
