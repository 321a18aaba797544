"""Prediction and detection transformer, its heads, and the MLP decoder of the 'no decoder' ablation.

Prediction queries: one learned query per target patch (196) plus the target slot's embedding (the encoder's
slot embedding of trans or final, projected to the decoder width). Detection query: the visual aggregate ṽ,
projected. Each `DecoderLayer` (pre-norm) does, in order:

    q = q + SelfAttn(LN(q))
    q = q + CrossAttn(LN(q), language tokens)          # skipped when language is off
    q = q + CrossAttn(LN(q), fused visual tokens)
    q, det = q + Attn(LN(q), LN(det)), det + Attn(LN(det), LN(q))   # bidirectional; skipped without detection
    [q, det] = [q, det] + FFN(LN([q, det]))             # one FFN shared by both kinds of query

Heads: a linear layer from each final prediction query to its 16x16x3 patch; a 2-layer MLP + sigmoid box
(cx, cy, w, h) on the detection query after every layer (and, in `build.py`, one on ṽ itself).
Without detection the detection query has zero tokens, so the joint FFN reduces to the query FFN.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .causality import fused_tokens
from .config import ModelConfig
from .layers import Attention, Mlp, Skip, init_weights_mae


class ResidualCrossAttention(nn.Module):
    """x = x + CrossAttn(LN(x), context)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)

    def forward(self, x: Tensor, context: Tensor, mask: Tensor | None = None) -> Tensor:
        return x + self.attn(self.norm(x), context, mask)


class BidirectionalAttention(nn.Module):
    """Prediction queries attend to the detection query and the detection query to the prediction queries, both
    from the same pre-update states. Works on the joint sequence [q (num_queries tokens), det (1 token)].

    With a single detection query, a prediction query's attention to it has weight 1 whatever q and k are, so
    that direction is exactly a projection of the detection query added to every prediction query; it is
    written as such (an attention layer there would carry query/key weights that never get a gradient).
    `update_queries=False` (last layer of a detection-only decoder, whose queries feed nothing) keeps only the
    detection direction, so no parameter is left without a gradient.
    """

    def __init__(self, dim: int, num_heads: int, update_queries: bool = True) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim, eps=1e-6)
        self.norm_det = nn.LayerNorm(dim, eps=1e-6)
        self.det_from_q = Attention(dim, num_heads)
        self.q_from_det = nn.Linear(dim, dim) if update_queries else None

    def forward(self, x: Tensor, num_queries: int) -> Tensor:
        q, det = x[:, :num_queries], x[:, num_queries:]
        q_n, det_n = self.norm_q(q), self.norm_det(det)
        det = det + self.det_from_q(det_n, q_n)
        if self.q_from_det is not None:
            q = q + self.q_from_det(det_n)           # = q + Attn(LN(q), LN(det)) for one detection query
        return torch.cat([q, det], dim=1)


class DecoderLayer(nn.Module):
    """One layer of the prediction/detection transformer; see the module docstring."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, language: bool, detection: bool,
                 update_queries: bool = True) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.self_attn = Attention(dim, num_heads)
        self.lang_attn = ResidualCrossAttention(dim, num_heads) if language else Skip()
        self.vis_attn = ResidualCrossAttention(dim, num_heads)
        self.det_attn = BidirectionalAttention(dim, num_heads, update_queries) if detection else Skip()
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, q: Tensor, det: Tensor, vis: Tensor, lang: Tensor | None, lang_mask: Tensor | None
                ) -> tuple[Tensor, Tensor]:
        n = q.shape[1]
        q = q + self.self_attn(self.norm1(q))
        q = self.lang_attn(q, lang, lang_mask)
        q = self.vis_attn(q, vis)
        x = self.det_attn(torch.cat([q, det], dim=1), n)
        x = x + self.mlp(self.norm2(x))
        return x[:, :n], x[:, n:]


class NoDetectionQuery(nn.Module):
    """Stands in for the detection-query projection when detection is off: a query set with zero tokens."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, aggregate: Tensor) -> Tensor:
        return aggregate.new_zeros(aggregate.shape[0], 0, self.dim)


class DetectionQuery(nn.Module):
    """ṽ [B, d] -> one detection query [B, 1, decoder width]."""

    def __init__(self, dim: int, decoder_dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(dim, decoder_dim)

    def forward(self, aggregate: Tensor) -> Tensor:
        return self.proj(aggregate)[:, None]


class PredictionTransformer(nn.Module):
    """Decodes the target frame's patch queries and the detection query from fused visual and language tokens.

    forward(vis [B, M, d], target_slot [B, d], aggregate [B, d], lang [B, L, d] | None, lang_mask [B, L] | None)
    -> (queries [B, N, dd], detection query after every layer: list of [B, dd], empty without detection).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, dd = cfg.encoder_width, cfg.decoder_width
        self.queries = nn.Parameter(torch.zeros(cfg.num_patches, dd))
        self.slot_proj = nn.Linear(d, dd)
        self.vis_proj = nn.Linear(d, dd)
        self.lang_proj = nn.Linear(d, dd) if cfg.language else nn.Identity()
        self.det_query = DetectionQuery(d, dd) if cfg.has_detection else NoDetectionQuery(dd)
        last = cfg.decoder_depth - 1
        self.layers = nn.ModuleList([DecoderLayer(dd, cfg.decoder_heads, cfg.mlp_ratio, cfg.language,
                                                  cfg.has_detection, update_queries=cfg.has_prediction or i < last)
                                     for i in range(cfg.decoder_depth)])
        self.norm = nn.LayerNorm(dd, eps=1e-6) if cfg.has_prediction else nn.Identity()
        self.apply(init_weights_mae)
        nn.init.normal_(self.queries, std=0.02)

    def forward(self, vis: Tensor, target_slot: Tensor, aggregate: Tensor, lang: Tensor | None,
                lang_mask: Tensor | None) -> tuple[Tensor, list[Tensor]]:
        q = self.queries[None] + self.slot_proj(target_slot)[:, None]
        det = self.det_query(aggregate)
        vis, lang = self.vis_proj(vis), self.lang_proj(lang)
        dets = []
        for layer in self.layers:
            q, det = layer(q, det, vis, lang, lang_mask)
            dets.extend(det.unbind(1))
        return self.norm(q), dets


class PixelHead(nn.Module):
    """Decoder query -> its patch's pixels, (p, p, 3) flattened in (row, column, channel) order."""

    def __init__(self, dim: int, patch_size: int) -> None:
        super().__init__()
        self.proj = nn.Linear(dim, patch_size * patch_size * 3)
        init_weights_mae(self.proj)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x)


class BoxHead(nn.Module):
    """2-layer MLP + sigmoid: query [..., dim] -> normalised box (cx, cy, w, h) [..., 4]."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = Mlp(dim, dim, 4)
        self.mlp.apply(init_weights_mae)

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x).sigmoid()


class MLPDecoder(nn.Module):
    """Ablation decoder='none': a 3-layer MLP decodes each target patch from the encoder tokens at that patch.

    The encoder's embedding of the target slot is added to the tokens so the MLP knows which frame to predict;
    with dual-frame tokens the two frames' tokens of a patch are concatenated. [B, M, d] -> [B, N, p*p*3].
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.num_patches = cfg.num_patches
        self.frames = fused_tokens(cfg) // cfg.num_patches
        hidden = cfg.mlp_decoder_hidden
        self.mlp = nn.Sequential(nn.Linear(self.frames * cfg.encoder_width, hidden), nn.GELU(),
                                 nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, cfg.patch_size * cfg.patch_size * 3))
        self.apply(init_weights_mae)

    def forward(self, tokens: Tensor, target_slot: Tensor) -> Tensor:
        B, _, d = tokens.shape
        x = tokens.view(B, self.frames, self.num_patches, d) + target_slot[:, None, None]
        return self.mlp(x.permute(0, 2, 1, 3).reshape(B, self.num_patches, self.frames * d))
