"""Behaviour cloning on frozen features: the two policy heads of the paper's downstream protocol.

`BCPolicy` (R3M's, the paper's "Original" aggregation): BatchNorm over the input features -> `layers` x (Linear
`hidden` + ReLU) -> Linear to the action, trained with MSE by Adam.

`PCMapPolicy` (the official MPI evaluation's `PCAdaPolicy`, the paper's adaptation for ViTs): the encoder's whole
token sequence is pooled by one MAP block (`official.TokenAggregation`: a linear map of the tokens, cross-attention
from one latent query with 2 x the encoder's heads, post-norm RMSNorm, SwishGLU MLP) whose query is a learned
latent (N(0, 0.02)) plus the proprioception through a 2-layer MLP (Linear, ReLU, Linear); the pooled vector alone
goes through BatchNorm -> Linear, and the output is de-standardised by the demonstrations' action mean and std
(`out * std + mean`, the official `out_scale` / `out_shift`). Trained with MSE on the raw actions by AdamW.

Both train on mini-batches drawn with replacement at a fixed learning rate (BCConfig). The encoder is not part of
them: features are computed once, frozen. A policy takes one flat feature row per observation; for `PCMapPolicy`
the row is the token sequence [T, width] flattened, then the proprioception (`observations.PROPRIO` numbers).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from mpi_data.eval.config import BCConfig
from mpi_data.model.official import TokenAggregation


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


class PCMapPolicy(nn.Module):
    """Token sequences with proprioception, flat [B, T * width + proprio] -> actions [B, A]; see the module
    docstring. `heads` are the encoder's: the MAP block attends with twice as many, as the official one does.

    Module names follow the official `PCAdaPolicy` parts: `latents` and `map` (its MAPBlock), `proprio` (its
    `proprio_projector`), `head` (its FCNetwork: BatchNorm, Linear) and the buffers `action_mean` / `action_std`
    (its `out_shift` / `out_scale`)."""

    def __init__(self, width: int, heads: int, proprio: int, out_dim: int, action_mean: np.ndarray,
                 action_std: np.ndarray) -> None:
        super().__init__()
        self.width, self.proprio_dim = width, proprio
        self.map = TokenAggregation(width, heads)
        self.latents = nn.Parameter(torch.zeros(1, width))
        nn.init.normal_(self.latents, std=0.02)
        self.proprio = nn.Sequential(nn.Linear(proprio, width), nn.ReLU(), nn.Linear(width, width))
        self.head = nn.Sequential(nn.BatchNorm1d(width), nn.Linear(width, out_dim))
        self.register_buffer("action_mean", torch.as_tensor(action_mean, dtype=torch.float32).reshape(out_dim))
        self.register_buffer("action_std", torch.as_tensor(action_std, dtype=torch.float32).reshape(out_dim))

    def forward(self, x: Tensor) -> Tensor:
        tokens = x[:, :x.shape[1] - self.proprio_dim].reshape(len(x), -1, self.width)
        query = self.latents[None] + self.proprio(x[:, x.shape[1] - self.proprio_dim:])[:, None]   # [B, 1, width]
        return self.head(self.map(tokens, query)) * self.action_std + self.action_mean

    @torch.no_grad()
    def act(self, features: np.ndarray) -> np.ndarray:
        """As `BCPolicy.act`."""
        return self(torch.from_numpy(features).float()).numpy()


def train_bc(features: np.ndarray, actions: np.ndarray, cfg: BCConfig, seed: int,
             pcmap: tuple[int, int, int] | None = None) -> BCPolicy | PCMapPolicy:
    """Fit a policy to (features [N, D], actions [N, A]); returned in eval mode. Same seed, same policy.

    `pcmap` (width, encoder heads, proprioception size): a `PCMapPolicy` on rows of token sequences, trained by
    AdamW (the official MPI evaluation); None: a `BCPolicy` trained by Adam (R3M's)."""
    if len(features) != len(actions) or len(features) < 2:
        raise ValueError(f"behaviour cloning needs at least 2 (observation, action) pairs, got "
                         f"{len(features)} observations and {len(actions)} actions")
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        if pcmap is None:
            policy = BCPolicy(features.shape[1], actions.shape[1], cfg)
        else:
            width, heads, proprio = pcmap
            if (features.shape[1] - proprio) % width or features.shape[1] <= proprio:
                raise ValueError(f"features of {features.shape[1]} numbers are not token sequences of width "
                                 f"{width} followed by {proprio} proprioception numbers")
            policy = PCMapPolicy(width, heads, proprio, actions.shape[1], actions.mean(axis=0), actions.std(axis=0))
    x, y = torch.from_numpy(features).float(), torch.from_numpy(actions).float()
    optimiser = (torch.optim.Adam if pcmap is None else torch.optim.AdamW)(policy.parameters(), lr=cfg.lr)
    policy.train()
    batch = max(2, min(cfg.batch_size, len(x)))  # BatchNorm needs two samples per batch
    for _ in range(cfg.steps):
        idx = torch.randint(len(x), (batch,), generator=gen)
        loss = nn.functional.mse_loss(policy(x[idx]), y[idx])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    return policy.eval()
