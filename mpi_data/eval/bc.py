"""Behaviour cloning on frozen features: the policy head of the paper's downstream protocol (R3M's).

`BCPolicy` = BatchNorm over the input features -> `layers` x (Linear `hidden` + ReLU) -> Linear to the action,
trained with MSE on (observation, action) pairs of the demonstrations by Adam at a fixed learning rate on
mini-batches drawn with replacement. The encoder is not part of it: features are computed once, frozen.
"""

from __future__ import annotations

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn


class BCConfig(BaseModel):
    """How the policy head is built and trained."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    hidden: int = Field(256, ge=1, le=65536, description="width of each hidden layer (R3M: 256)")
    layers: int = Field(2, ge=1, le=16, description="hidden layers (R3M: 2)")
    steps: int = Field(2000, ge=1, le=10_000_000, description="Adam steps (R3M: 20000, scored at its best "
                       "evaluation; here the last policy is scored)")
    batch_size: int = Field(32, ge=1, le=1 << 20, description="samples per step (R3M: 32)")
    lr: float = Field(1e-3, gt=0, le=1.0, description="Adam learning rate (R3M: 1e-3)")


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
