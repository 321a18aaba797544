"""Behaviour cloning on frozen features: the two policy heads of the paper's downstream protocol.

`BCPolicy` (R3M's, the paper's "Original" aggregation): BatchNorm over the input features -> `layers` x (Linear
`hidden` + ReLU) -> Linear to the action, trained with MSE by Adam.

`PCMapPolicy` (the official MPI evaluation's `PCAdaPolicy`, the paper's adaptation for ViTs): the encoder's whole
token sequence is pooled by one MAP block (`official.TokenAggregation`: a linear map of the tokens, cross-attention
from one latent query with 2 x the encoder's heads, post-norm RMSNorm, SwishGLU MLP) whose query is a learned
latent (N(0, 0.02)) plus the proprioception through a 2-layer MLP (Linear, ReLU, Linear); the pooled vector alone
goes through BatchNorm -> Linear, and the output is de-standardised by the demonstrations' action mean and std
(`out * std + mean`, the official `out_scale` / `out_shift`). Trained with MSE on the raw actions by AdamW.

`ConvPolicy` (the `conv` row): no pre-trained encoder at all, a small ConvNet trained end to end on the frames with
random-shift augmentation, the strong from-scratch baseline of Hansen et al. 2023.

All train on mini-batches drawn with replacement at a fixed learning rate (BCConfig). A frozen encoder is not part
of them: features are computed once. A policy takes one flat feature row per observation, laid out as its `Head`
says: for `PCMapPolicy` the token sequence [T, width] flattened, for `ConvPolicy` the frame [size, size, 3], each
followed by the proprioception (`metaworld.PROPRIO` numbers).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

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


class ConvPolicy(nn.Module):
    """Frames with proprioception, flat [B, size * size * 3 + proprio] (the frame's uint8 values, HWC) -> actions
    [B, A]: the from-scratch baseline of Hansen et al. 2023, a small ConvNet trained end to end by behaviour cloning
    with random-shift augmentation (`shift`, DrQ's: pad 4 by replication, crop back at a random offset).

    Encoder (DrQ-v2's, for `size` 64): 4 convolutions of 32 channels (3 x 3, the first of stride 2) with ReLU, a
    Linear to 50 with LayerNorm and tanh; the proprioception is appended, then the MLP head (`layers` x `hidden`
    with ReLU) to the action."""

    def __init__(self, size: int, proprio: int, out_dim: int, cfg: BCConfig) -> None:
        super().__init__()
        self.size, self.proprio_dim = size, proprio
        convs = [nn.Conv2d(3, 32, 3, stride=2), nn.ReLU()]
        for _ in range(3):
            convs += [nn.Conv2d(32, 32, 3), nn.ReLU()]
        self.conv = nn.Sequential(*convs, nn.Flatten())
        with torch.no_grad():
            flat = self.conv(torch.zeros(1, 3, size, size)).shape[1]
        self.trunk = nn.Sequential(nn.Linear(flat, 50), nn.LayerNorm(50), nn.Tanh())
        widths = [50 + proprio] + [cfg.hidden] * cfg.layers
        hidden = [m for a, b in zip(widths, widths[1:]) for m in (nn.Linear(a, b), nn.ReLU())]
        self.head = nn.Sequential(*hidden, nn.Linear(widths[-1], out_dim))

    def forward(self, x: Tensor) -> Tensor:
        pixels = self.size * self.size * 3
        frames = x[:, :pixels].reshape(len(x), self.size, self.size, 3).permute(0, 3, 1, 2) / 255.0 - 0.5
        return self.head(torch.cat([self.trunk(self.conv(frames)), x[:, pixels:]], dim=1))

    def shift(self, x: Tensor, gen: torch.Generator, pad: int = 4) -> Tensor:
        """Each row's frame shifted by up to `pad` pixels in x and y (edges replicated); proprioception kept."""
        pixels, n = self.size * self.size * 3, len(x)
        frames = x[:, :pixels].reshape(n, self.size, self.size, 3).permute(0, 3, 1, 2)
        padded = nn.functional.pad(frames, (pad,) * 4, mode="replicate")
        dx, dy = (torch.randint(0, 2 * pad + 1, (n,), generator=gen) for _ in range(2))
        shifted = torch.stack([padded[i, :, dy[i]:dy[i] + self.size, dx[i]:dx[i] + self.size] for i in range(n)])
        return torch.cat([shifted.permute(0, 2, 3, 1).reshape(n, pixels), x[:, pixels:]], dim=1)

    @torch.no_grad()
    def act(self, features: np.ndarray) -> np.ndarray:
        """As `BCPolicy.act`."""
        return self(torch.from_numpy(features).float()).numpy()


@dataclass(frozen=True)
class Head:
    """Which policy a row's features train, and how its flat feature rows are laid out."""

    kind: Literal["mlp", "pcmap", "conv"] = "mlp"
    width: int = 0    # pcmap: the token width; conv: the frame's side
    heads: int = 0    # pcmap: the encoder's attention heads
    proprio: int = 0  # proprioception numbers at the end of each row (pcmap, conv)


Policy = BCPolicy | PCMapPolicy | ConvPolicy


def train_bc(features: np.ndarray, actions: np.ndarray, cfg: BCConfig, seed: int, head: Head = Head()) -> Policy:
    """Fit the policy of `head` to (features [N, D], actions [N, A]); returned in eval mode. Same seed, same
    policy: `BCPolicy` trained by Adam (R3M's), `PCMapPolicy` by AdamW (the official MPI evaluation's), `ConvPolicy`
    by Adam on randomly shifted frames."""
    if len(features) != len(actions) or len(features) < 2:
        raise ValueError(f"behaviour cloning needs at least 2 (observation, action) pairs, got "
                         f"{len(features)} observations and {len(actions)} actions")
    _check_layout(features.shape[1], head)
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        if head.kind == "pcmap":
            policy = PCMapPolicy(head.width, head.heads, head.proprio, actions.shape[1], actions.mean(axis=0),
                                 actions.std(axis=0))
        elif head.kind == "conv":
            policy = ConvPolicy(head.width, head.proprio, actions.shape[1], cfg)
        else:
            policy = BCPolicy(features.shape[1], actions.shape[1], cfg)
    x, y = torch.from_numpy(features).float(), torch.from_numpy(actions).float()
    optimiser = (torch.optim.AdamW if head.kind == "pcmap" else torch.optim.Adam)(policy.parameters(), lr=cfg.lr)
    policy.train()
    batch = max(2, min(cfg.batch_size, len(x)))  # BatchNorm needs two samples per batch
    for _ in range(cfg.steps):
        idx = torch.randint(len(x), (batch,), generator=gen)
        seen = policy.shift(x[idx], gen) if head.kind == "conv" else x[idx]
        loss = nn.functional.mse_loss(policy(seen), y[idx])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    return policy.eval()


def _check_layout(numbers: int, head: Head) -> None:
    if head.kind == "pcmap" and (numbers <= head.proprio or (numbers - head.proprio) % head.width):
        raise ValueError(f"features of {numbers} numbers are not token sequences of width {head.width} followed by "
                         f"{head.proprio} proprioception numbers")
    if head.kind == "conv" and numbers != head.width * head.width * 3 + head.proprio:
        raise ValueError(f"features of {numbers} numbers are not a {head.width} x {head.width} RGB frame followed by "
                         f"{head.proprio} proprioception numbers")
