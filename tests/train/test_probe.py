"""The where-to-interact probe: IoU and AP@0.5 by hand, the ridge fit, and an honest learning check."""

from __future__ import annotations

import pytest
import torch

from mpi_data.train.config import TrainError
from mpi_data.train.loop import train
from mpi_data.train.probe import ProbeConfig, ProbeResult, box_iou, choose_ridge, fit_ridge, predict, probe, scores
from tests.train.helpers import make_build


@pytest.mark.parametrize("a, b, expected", [
    ((0.5, 0.5, 0.2, 0.2), (0.5, 0.5, 0.2, 0.2), 1.0),
    ((0.5, 0.5, 0.2, 0.2), (0.6, 0.5, 0.2, 0.2), 0.1 * 0.2 / (0.08 - 0.02)),  # half overlap: 1/3
    ((0.2, 0.2, 0.2, 0.2), (0.8, 0.8, 0.2, 0.2), 0.0),
    ((0.5, 0.5, 0.4, 0.4), (0.5, 0.5, 0.2, 0.2), 0.25),  # nested
])
def test_box_iou_hand_computed(a, b, expected):
    assert float(box_iou(torch.tensor(a), torch.tensor(b))) == pytest.approx(expected)


def test_ap50_is_the_share_of_predictions_with_iou_at_least_half():
    true = torch.tensor([[0.5, 0.5, 0.2, 0.2]] * 4)
    pred = torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.52, 0.5, 0.2, 0.2], [0.6, 0.5, 0.2, 0.2], [0.9, 0.9, 0.1, 0.1]])
    mean_iou, ap50 = scores(pred, true)
    assert ap50 == 0.5  # IoUs 1, 0.82, 0.33, 0
    assert mean_iou == pytest.approx(float(box_iou(pred, true).mean()))


def test_ridge_recovers_a_linear_map_and_the_cv_choice_is_deterministic():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, 8, generator=g, dtype=torch.float64)
    w = torch.randn(8, 4, generator=g, dtype=torch.float64) * 0.02
    y = (x @ w + torch.tensor([0.5, 0.5, 0.3, 0.3], dtype=torch.float64)).clamp(0.01, 1)
    head = fit_ridge(x, y, 1e-6)
    torch.testing.assert_close(predict(x, head), y, atol=1e-4, rtol=0)
    assert choose_ridge(x, y, 5) == choose_ridge(x, y, 5)


def test_ridge_with_fewer_samples_than_features_is_the_same_solution():
    """n < d goes through the n x n system; its weights are those of the d x d normal equations."""
    g = torch.Generator().manual_seed(1)
    x = torch.randn(30, 120, generator=g, dtype=torch.float64) * 3 + 1
    y = torch.randn(30, 3, generator=g, dtype=torch.float64)
    for ridge in (1e-3, 1.0):
        weights, bias, mean, std = fit_ridge(x, y, ridge)
        z = (x - mean) / std
        primal = torch.linalg.solve(z.T @ z / 30 + ridge * torch.eye(120, dtype=z.dtype), z.T @ (y - bias) / 30)
        torch.testing.assert_close(weights, primal, atol=1e-9, rtol=1e-7)


def test_probe_after_training_beats_the_mean_box_baseline(tiny_train, tmp_path):
    shards = make_build(tmp_path / "b", n_train=192, n_val=64, size=32, shard_samples=64, seed=1)
    cfg = tiny_train(max_steps=60, base_lr=0.1, effective_batch=16, log_every=10, weight_decay=0.0,
                     loader={"batch_size": 16, "shuffle_buffer": 64})
    train(cfg, shards, tmp_path / "run")
    result = probe(tmp_path / "run" / "last.pt", shards, ProbeConfig(device="cpu"))
    assert (result.n_train, result.n_val, result.feature_dim, result.val_source) == (192, 64, 64, "val")
    assert result.mean_iou > result.baseline_mean_iou + 0.03, result
    assert result.ap50 >= result.baseline_ap50
    again = probe(tmp_path / "run" / "last.pt", shards, ProbeConfig(device="cpu"))
    assert again == result  # deterministic


def test_without_a_val_split_the_probe_holds_out_part_of_train_and_says_so(tiny_train, tmp_path):
    shards = make_build(tmp_path / "b", n_train=40, n_val=0, size=32)
    train(tiny_train(max_steps=1, model={"language": False}), shards, tmp_path / "run")
    with pytest.raises(TrainError, match="has no 'val' split to probe on"):
        probe(tmp_path / "run" / "last.pt", shards, ProbeConfig(device="cpu", val_split="val"))
    result = probe(tmp_path / "run" / "last.pt", shards, ProbeConfig(device="cpu"))
    assert "held out" in result.val_source and result.n_train + result.n_val == 40 and 0 < result.n_val < 20


def test_reading_says_whether_the_probe_beats_the_mean_box():
    def result(mean_iou, baseline):
        return ProbeResult(mean_iou, 0.0, baseline, 0.0, 10, 5, 0.1, 64)

    assert "locates the object" in result(0.30, 0.05).reading() and "+0.250" in result(0.30, 0.05).reading()
    assert "weak signal" in result(0.10, 0.05).reading()
    assert "no better than the mean box" in result(0.05, 0.05).reading()
    assert "no better than the mean box" in result(0.02, 0.05).reading()
