"""Transformer building blocks shared by the encoder, the aggregator and the decoders.

`Attention` covers self- and cross-attention (`context=None` means self-attention). It runs PyTorch's fused
`scaled_dot_product_attention` and keeps the explicit softmax(q k^T / sqrt(d)) v path next to it, as timm does,
so tests can check one against the other. Masks follow the Hugging Face convention: 1 = attend, 0 = padding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Attention(nn.Module):
    """Multi-head attention from `x` (queries) to `context` (keys and values, `x` itself when None)."""

    fused_attn: bool = True

    def __init__(self, dim: int, num_heads: int, context_dim: int | None = None) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim={dim} is not divisible by num_heads={num_heads}; pick a head count dividing it.")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim or dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None, mask: Tensor | None = None) -> Tensor:
        context = x if context is None else context
        B, N, C = x.shape
        q = self.q(x).view(B, N, self.num_heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(context).view(B, -1, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        attend = None if mask is None else mask.bool()[:, None, None, :]
        if self.fused_attn:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=attend)
        else:
            scores = (q * self.scale) @ k.transpose(-2, -1)
            if attend is not None:
                scores = scores.masked_fill(~attend, float("-inf"))
            out = scores.softmax(dim=-1) @ v
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Mlp(nn.Module):
    """Linear -> GELU -> Linear."""

    def __init__(self, dim: int, hidden_dim: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, out_dim or dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block: x = x + Attn(LN(x)); x = x + MLP(LN(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        x = x + self.mlp(self.norm2(x))
        return x


def sincos_2d_position_embedding(dim: int, grid_size: int, temperature: float = 10000.0) -> Tensor:
    """Fixed 2D sin-cos position embedding [grid_size**2, dim], rows in raster (row-major) patch order.

    Half of the channels encode the row, half the column, each as [sin | cos] of geometric frequencies, as in
    MAE's `get_2d_sincos_pos_embed` (first half from the column index, second from the row index).
    """
    if dim % 4:
        raise ValueError(f"dim={dim} must be a multiple of 4 for a 2D sin-cos embedding.")
    omega = 1.0 / temperature ** (torch.arange(dim // 4, dtype=torch.float64) / (dim / 4))
    rows, cols = torch.meshgrid(torch.arange(grid_size, dtype=torch.float64),
                                torch.arange(grid_size, dtype=torch.float64), indexing="ij")

    def encode(pos: Tensor) -> Tensor:
        angles = pos.reshape(-1, 1) * omega[None]
        return torch.cat([angles.sin(), angles.cos()], dim=1)

    return torch.cat([encode(cols), encode(rows)], dim=1).float()


def init_weights_mae(module: nn.Module) -> None:
    """MAE / JAX-ViT init: xavier-uniform Linear weights, zero biases, unit LayerNorm (He et al., MAE, 2022)."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)



class Skip(nn.Module):
    """Stands in for an optional residual sub-layer: returns its first argument unchanged (extra arguments are
    ignored, which `nn.Identity` does not allow)."""

    def forward(self, x: Tensor, *args, **kwargs) -> Tensor:
        return x
