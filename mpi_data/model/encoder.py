"""Visual encoder: a ViT that encodes the two input frames jointly.

Each frame is cut into 16x16 patches (196 per 224x224 frame), embedded linearly, and given the fixed 2D sin-cos
position embedding of its patch plus the learned embedding of its slot (0 = init, 1 = trans, 2 = final). The two
frames' tokens are concatenated (2 x 196 = 392) and pass through the same pre-norm blocks, so attention mixes the
frames from the first layer, as in the reference code. No masking.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import ModelConfig
from .layers import Block, init_weights_mae, sincos_2d_position_embedding

NUM_SLOTS = 3
"""Frame slots of an interaction: 0 = init (pre), 1 = trans (pnr), 2 = final (post)."""


class PatchEmbed(nn.Module):
    """Non-overlapping patches -> tokens: [B, 3, H, W] -> [B, (H/p)*(W/p), dim], patches in raster order."""

    def __init__(self, patch_size: int, dim: int, in_channels: int = 3) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class VisionTransformer(nn.Module):
    """ViT over a fixed number of frames per sample, with per-slot embeddings; see the module docstring."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.width, self.num_patches = cfg.encoder_width, cfg.num_patches
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.encoder_width)
        self.register_buffer("pos_embed", sincos_2d_position_embedding(cfg.encoder_width, cfg.grid_size)[None],
                             persistent=False)
        self.slot_embed = nn.Parameter(torch.zeros(NUM_SLOTS, cfg.encoder_width))
        self.blocks = nn.Sequential(*[Block(cfg.encoder_width, cfg.encoder_heads, cfg.mlp_ratio)
                                      for _ in range(cfg.encoder_depth)])
        self.norm = nn.LayerNorm(cfg.encoder_width, eps=1e-6)
        init_vit_mae(self)

    def forward(self, frames: Tensor, slots: Tensor) -> Tensor:
        """frames: normalised float [B, F, 3, H, W]; slots: long [B, F]. Returns tokens [B, F, N, width]."""
        B, F = frames.shape[:2]
        x = self.patch_embed(frames.flatten(0, 1)) + self.pos_embed
        x = x.view(B, F, self.num_patches, self.width) + self.slot_embed[slots][:, :, None]
        x = self.norm(self.blocks(x.flatten(1, 2)))
        return x.view(B, F, self.num_patches, self.width)


def init_vit_mae(vit: VisionTransformer) -> None:
    """MAE initialisation (facebookresearch/mae `initialize_weights`): patch projection initialised like a Linear
    (xavier-uniform on the flattened kernel), transformer Linears xavier-uniform, slot embeddings N(0, 0.02)."""
    vit.apply(init_weights_mae)
    weight = vit.patch_embed.proj.weight
    nn.init.xavier_uniform_(weight.view(weight.shape[0], -1))
    nn.init.zeros_(vit.patch_embed.proj.bias)
    nn.init.normal_(vit.slot_embed, std=0.02)
