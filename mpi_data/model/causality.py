"""Causality modelling: fuse the two encoded frames into one token set.

`DeformableFusion` is the paper's module, v = Norm(v0 + DeformAttn(v0, v1)): every frame-0 token is a query with
its reference point at its own patch centre on the 14x14 grid; it samples frame-1 values at `n_points` learned
offsets per head (bilinear, Deformable DETR with one feature level) and mixes them with learned softmax weights.
`DualFrame` is the ablation: no fusion, both frames' tokens side by side (2 x 196 tokens).

The sampling core `deformable_attention` is a single-level pure-PyTorch version of Deformable DETR's
`ms_deform_attn_core_pytorch`; the tests check it, and the whole `DeformableAttention` module, against
transformers' Deformable DETR attention given the same weights.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig


def deformable_attention(value: Tensor, grid_hw: tuple[int, int], locations: Tensor, weights: Tensor) -> Tensor:
    """Single-level deformable attention.

    value [B, S, H, Dh] with S = h*w tokens in raster order; locations [B, Q, H, P, 2] as (x, y) in [0, 1]
    (0 and 1 are the outer edges of the grid, align_corners=False); weights [B, Q, H, P]. Returns [B, Q, H*Dh].
    """
    B, S, H, Dh = value.shape
    h, w = grid_hw
    Q, P = locations.shape[1], locations.shape[3]
    value = value.permute(0, 2, 3, 1).reshape(B * H, Dh, h, w)
    grid = (2 * locations - 1).transpose(1, 2).flatten(0, 1)                      # [B*H, Q, P, 2]
    sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    out = (sampled * weights.transpose(1, 2).reshape(B * H, 1, Q, P)).sum(-1)     # [B*H, Dh, Q]
    return out.view(B, H * Dh, Q).transpose(1, 2)


def patch_centres(grid_size: int) -> Tensor:
    """Reference points [grid_size**2, 2]: (x, y) centres of the patches in raster order, normalised to [0, 1]."""
    centres = (torch.arange(grid_size, dtype=torch.float32) + 0.5) / grid_size
    y, x = torch.meshgrid(centres, centres, indexing="ij")
    return torch.stack([x.flatten(), y.flatten()], dim=-1)


class DeformableAttention(nn.Module):
    """Deformable DETR attention, one level: queries from `query`, values sampled from `source` on the grid."""

    def __init__(self, dim: int, num_heads: int, num_points: int, grid_size: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim={dim} is not divisible by num_heads={num_heads}.")
        self.num_heads, self.num_points, self.grid_size = num_heads, num_points, grid_size
        self.sampling_offsets = nn.Linear(dim, num_heads * num_points * 2)
        self.attention_weights = nn.Linear(dim, num_heads * num_points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)
        self.register_buffer("reference_points", patch_centres(grid_size), persistent=False)
        init_deformable_detr(self)

    def forward(self, query: Tensor, source: Tensor) -> Tensor:
        B, Q, C = query.shape
        H, P = self.num_heads, self.num_points
        value = self.value_proj(source).view(B, source.shape[1], H, C // H)
        offsets = self.sampling_offsets(query).view(B, Q, H, P, 2)
        # each head's points share one softmax (Deformable DETR, levels x points per head; one level here)
        weights = self.attention_weights(query).view(B, Q, H, P).softmax(-1)
        # offsets are in units of patches: divide by the grid's (width, height)
        locations = self.reference_points[None, :, None, None, :] + offsets / self.grid_size
        out = deformable_attention(value, (self.grid_size, self.grid_size), locations, weights)
        return self.output_proj(out)


def init_deformable_detr(attn: DeformableAttention) -> None:
    """Deformable DETR init (Zhu et al., 2021, `MSDeformAttn._reset_parameters`): zero offset weights with biases
    pointing each head in its own direction, k-th point k patches away; uniform attention weights; xavier
    value and output projections."""
    H, P = attn.num_heads, attn.num_points
    thetas = torch.arange(H, dtype=torch.float32) * (2.0 * math.pi / H)
    directions = torch.stack([thetas.cos(), thetas.sin()], -1)
    directions = directions / directions.abs().max(-1, keepdim=True).values
    grid = directions[:, None, :] * torch.arange(1, P + 1, dtype=torch.float32)[None, :, None]   # [H, P, 2]
    with torch.no_grad():
        nn.init.zeros_(attn.sampling_offsets.weight)
        attn.sampling_offsets.bias.copy_(grid.flatten())
        nn.init.zeros_(attn.attention_weights.weight)
        nn.init.zeros_(attn.attention_weights.bias)
        for linear in (attn.value_proj, attn.output_proj):
            nn.init.xavier_uniform_(linear.weight)
            nn.init.zeros_(linear.bias)


class DeformableFusion(nn.Module):
    """v = Norm(v0 + DeformAttn(v0, v1)): frame-0 tokens query frame-1 tokens. [B, N, d] x 2 -> [B, N, d]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.attn = DeformableAttention(cfg.encoder_width, cfg.encoder_heads, cfg.deform_points, cfg.grid_size)
        self.norm = nn.LayerNorm(cfg.encoder_width, eps=1e-6)

    def forward(self, v0: Tensor, v1: Tensor) -> Tensor:
        return self.norm(v0 + self.attn(v0, v1))  # v = Norm(v0 + DeformAttn(v0, v1))


class DualFrame(nn.Module):
    """Ablation 'dual-frame': v = [v0, v1], both frames' tokens side by side. [B, N, d] x 2 -> [B, 2N, d]."""

    def forward(self, v0: Tensor, v1: Tensor) -> Tensor:
        return torch.cat([v0, v1], dim=1)


def build_fusion(cfg: ModelConfig) -> nn.Module:
    return DeformableFusion(cfg) if cfg.causality == "deformable" else DualFrame()


def fused_tokens(cfg: ModelConfig) -> int:
    """Number of visual tokens after fusion: 196 (deformable) or 392 (dual-frame) at 224/16."""
    return cfg.num_patches * (1 if cfg.causality == "deformable" else 2)
