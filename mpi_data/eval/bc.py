"""Behaviour cloning on frozen features: the policy head of the paper's downstream protocol (R3M's).

`BCPolicy` = BatchNorm over the input features -> `layers` x (Linear `hidden` + ReLU) -> Linear to the action,
trained with MSE on (observation, action) pairs of the demonstrations by Adam at a fixed learning rate on
mini-batches drawn with replacement. The encoder is not part of it: features are computed once, frozen.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from mpi_data.eval.config import BCConfig


class BCPolicy(nn.Module):
    """Features [B, D] -> actions [B, A]; see the module docstring."""

    def __init__(self, in_dim: int, out_dim: int, cfg: BCConfig) -> None:
        super().__init__()
        widths = [in_dim] + [cfg.hidden] * cfg.layers
        hidden = [m for a, b in zip(widths, widths[1:]) for m in (nn.Linear(a, b), nn.ReLU())]
        self.net = nn.Sequential(nn.BatchNorm1d(in_dim), *hidden, nn.Linear(widths[-1], out_dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)

    @torch.no_grad()
    def act(self, features: np.ndarray) -> np.ndarray:
        """Observations' features [K, D] -> their actions [K, A] (eval mode: BatchNorm uses its running statistics,
        so each observation's action is its own whatever else is in the batch)."""
        return self(torch.from_numpy(features).float()).numpy()


def train_bc(features: np.ndarray, actions: np.ndarray, cfg: BCConfig, seed: int) -> BCPolicy:
    """Fit a `BCPolicy` to (features [N, D], actions [N, A]); returned in eval mode. Same seed, same policy."""
    if len(features) != len(actions) or len(features) < 2:
        raise ValueError(f"behaviour cloning needs at least 2 (observation, action) pairs, got "
                         f"{len(features)} observations and {len(actions)} actions")
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        policy = BCPolicy(features.shape[1], actions.shape[1], cfg)
    x, y = torch.from_numpy(features).float(), torch.from_numpy(actions).float()
    optimiser = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    policy.train()
    batch = max(2, min(cfg.batch_size, len(x)))  # BatchNorm needs two samples per batch
    for _ in range(cfg.steps):
        idx = torch.randint(len(x), (batch,), generator=gen)
        loss = nn.functional.mse_loss(policy(x[idx]), y[idx])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    return policy.eval()
