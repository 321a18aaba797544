"""Token aggregator: multi-head attention pooling (MAP, Set Transformer's PMA) with a learned latent query.

    ṽ = Norm(ṽ + Attn(ṽ, v))
    ṽ = Norm(ṽ + MLP(ṽ))

One aggregator is shared by vision and language, as in the paper and the reference code: the attention, MLP and
norm weights are common, and each modality has its own learned latent query (`latents["vision"]`,
`latents["language"]`). Language tokens are pooled with their padding masked out.

The latent is itself a free parameter, so a query projection would be redundant (W_q ṽ0 is just another learned
vector) and is left out; with only keys, values and output projected and a narrow MLP
(`aggregator_mlp_ratio=0.25`) the module has ~0.52 M parameters at ViT-S width, the paper's ~0.5 M.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig
from .layers import Mlp, init_weights_mae


class LatentAttention(nn.Module):
    """Multi-head attention from a learned latent [d] to tokens [B, N, d] (no query projection)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, latent: Tensor, x: Tensor, mask: Tensor | None = None) -> Tensor:
        B, N, C = x.shape
        q = latent.view(1, self.num_heads, 1, self.head_dim).expand(B, -1, -1, -1)
        k, v = self.kv(x).view(B, N, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        attend = None if mask is None else mask.bool()[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attend)   # [B, H, 1, Dh]
        return self.proj(out.transpose(1, 2).reshape(B, C))


class TokenAggregator(nn.Module):
    """MAP pooling, weights shared across modalities, one latent per modality. tokens [B, N, d] -> [B, d]."""

    def __init__(self, cfg: ModelConfig, modalities: tuple[str, ...] = ("vision", "language")) -> None:
        super().__init__()
        dim = cfg.encoder_width
        self.latents = nn.ParameterDict({name: nn.Parameter(torch.zeros(dim)) for name in modalities})
        self.attn = LatentAttention(dim, cfg.encoder_heads)
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, max(1, int(dim * cfg.aggregator_mlp_ratio)))
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.apply(init_weights_mae)
        for latent in self.latents.values():
            nn.init.normal_(latent, std=0.02)

    def forward(self, tokens: Tensor, modality: str, mask: Tensor | None = None) -> Tensor:
        latent = self.latents[modality]
        pooled = self.norm1(latent + self.attn(latent, tokens, mask))   # ṽ = Norm(ṽ + Attn(ṽ, v))
        return self.norm2(pooled + self.mlp(pooled))                    # ṽ = Norm(ṽ + MLP(ṽ))
