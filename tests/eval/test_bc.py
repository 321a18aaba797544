"""Behaviour cloning: the head fits a known observation -> action map, and the seed decides the policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpi_data.eval.bc import BCConfig, BCPolicy, train_bc


def _pairs(n: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 6)).astype(np.float32) * [1, 10, 0.1, 1, 1, 100]  # unscaled: BatchNorm's job
    y = np.tanh(x[:, :4] / [1, 10, 0.1, 1]).astype(np.float32)
    return x, y


def test_the_head_learns_the_demonstrated_actions():
    x, y = _pairs()
    policy = train_bc(x, y, BCConfig(steps=600, hidden=64), seed=0)
    test_x, test_y = _pairs(64, seed=1)
    actions = policy.act(test_x)
    error = np.mean((actions - test_y) ** 2)
    assert error < 0.1 * test_y.var()
    assert not policy.training
    # an observation's action does not depend on the batch it comes in (the rollouts batch whatever still runs)
    np.testing.assert_allclose(policy.act(test_x[5:6])[0], actions[5], rtol=1e-5, atol=1e-6)


def test_same_seed_same_policy_other_seed_other_policy():
    x, y = _pairs(64)
    cfg = BCConfig(steps=20, hidden=16)
    a, b, c = (train_bc(x, y, cfg, seed=s) for s in (0, 0, 1))
    assert all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))
    assert not torch.equal(a.net[-1].weight, c.net[-1].weight)


def test_the_architecture_follows_the_config():
    policy = BCPolicy(10, 4, BCConfig(hidden=32, layers=3))
    linears = [m for m in policy.net if isinstance(m, torch.nn.Linear)]
    assert isinstance(policy.net[0], torch.nn.BatchNorm1d)
    assert [(m.in_features, m.out_features) for m in linears] == [(10, 32), (32, 32), (32, 32), (32, 4)]


def test_too_few_pairs_are_refused():
    with pytest.raises(ValueError, match="at least 2"):
        train_bc(np.zeros((1, 3), np.float32), np.zeros((1, 4), np.float32), BCConfig(), seed=0)
