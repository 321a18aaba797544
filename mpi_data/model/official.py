"""The MPI architecture of the official code (github.com/OpenDriveLab/MPI), module for module: `arch = "official"`.

This is the network that produced the paper's numbers and the released MPI-Small / MPI-Base weights. Its
`state_dict` keys are the official ones (`patch2embed.proj.weight`, `encoder_blocks.3.attn.qkv.weight`,
`MotionFormer.0.attn_cross.sampling_offsets.bias`, `lm.transformer.layer.0...`), so a released state_dict loads
with `strict=True` after its `module.` prefix is stripped (see `checkpoint`).

Where it differs from the paper's text (`arch = "paper"`, `build.MPI`):

- ViT blocks are pre-norm with RMSNorm, a SwishGLU MLP and LayerScale (0.1); the two frames' tokens are
  interleaved (token 2i + f is patch i of frame f) and share one fixed sin-cos position embedding, frames are told
  apart by `ctx_enc_pe[slot]` and every patch gets `img_token`.
- Deformable fusion: Deformable-DETR attention with 4-d reference boxes whose centres are
  `linspace(p/2 - 1, S - p/2 - 1, S/p) / S` (half a pixel off the patch centres) and whose size is one patch;
  v = LayerNorm(v0 + DeformAttn(v0, v1)).
- Token aggregator: a linear input projection, MAP attention with 2 x heads, q and kv projections without bias
  (k first, then v), post-norm RMSNorm, SwishGLU MLP of ratio 4; shared by both modalities, one latent each.
  Language tokens are pooled *with* their padding (the official call passes no mask).
- Language: a frozen DistilBERT (`lm`), last hidden state, `lang2encoder` Linear(dim -> D) plus `lang_token`.
  The language tokens do not go through the ViT.
- Decoder ("MotionFormer"): post-norm layers of self-attention (queries + the fixed sin-cos `decoder_pe`), text
  cross-attention (padding masked), deformable cross-attention on the projected fused tokens, a bidirectional
  attention block with the detection query (pre-LN, layer-scale 1e-4, softmax shifted by the max over the whole
  batch, attention dropout 0.1 in training) and one GELU FFN shared by the queries and the detection query.
- Heads: linear box heads with a sigmoid (one on ṽ, one shared by every decoder layer), a linear pixel head,
  128-d contrastive projections, `logit_scale` a float64 parameter that is not clamped.
- Losses: per-patch normalised MSE (unbiased variance); GIoU (float32) + L1 over the box of ṽ and of every
  decoder layer; symmetric InfoNCE. Box targets follow the official dataset's convention `[1 - cx, cy, w, h]`
  (the x-centre mirrored although the image is not); `forward(batch)` converts the loader's boxes into it and its
  predicted `boxes` back.

The deformable sampling runs transformers' `MultiScaleDeformableAttention` (the Deformable-DETR kernel module).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import FROZEN_LM_PREFIX, ModelConfig
from .layers import init_weights_mae, sincos_2d_position_embedding
from .losses import box_cxcywh_to_xyxy, full_precision, patchify
from .optim import adamw
from .preprocess import prepare_images, preprocess, text_inputs

AGGREGATOR_MLP_RATIO = 4.0
BIDIRECTIONAL_DROPOUT = 0.1
BIDIRECTIONAL_LAYER_SCALE = 1e-4
LAYER_SCALE = 0.1


# ---- building blocks ------------------------------------------------------------------------------------------------

class RMSNorm(nn.Module):
    """x / max(‖x‖ / sqrt(D), eps) * g."""

    def __init__(self, dim: int, eps: float = 1e-8) -> None:
        super().__init__()
        self.scale, self.eps = dim**-0.5, eps
        self.g = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True) * self.scale
        return x / norm.clamp(min=self.eps) * self.g


class SwishGLU(nn.Module):
    """First half of `project(x)` gated by SiLU of the second half."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.project = nn.Linear(in_dim, 2 * out_dim)

    def forward(self, x: Tensor) -> Tensor:
        value, gate = self.project(x).tensor_split(2, dim=-1)
        return value * F.silu(gate)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_value: float = LAYER_SCALE) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_value))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class SelfAttention(nn.Module):
    """Multi-head self-attention with a fused qkv projection (keys `qkv`, `proj`)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.scale = num_heads, (dim // num_heads) ** -0.5
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        attn = (q @ (k.transpose(-2, -1) * self.scale)).softmax(dim=-1)
        return self.proj((attn @ v).transpose(1, 2).reshape(B, N, C))


class Block(nn.Module):
    """Pre-norm ViT block: x += γ1 Attn(RMSNorm(x)); x += γ2 SwishGLU-MLP(RMSNorm(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        hidden = int(mlp_ratio * dim)
        self.pre_norm_attn = RMSNorm(dim)
        self.attn = SelfAttention(dim, num_heads)
        self.layer_scale_attn = LayerScale(dim)
        self.pre_norm_mlp = RMSNorm(dim)
        self.mlp = nn.Sequential(SwishGLU(dim, hidden), nn.Identity(), nn.Linear(hidden, dim))  # keys mlp.0, mlp.2
        self.layer_scale_mlp = LayerScale(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.layer_scale_attn(self.attn(self.pre_norm_attn(x)))
        return x + self.layer_scale_mlp(self.mlp(self.pre_norm_mlp(x)))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: Tensor) -> Tensor:
        return self.proj(images).flatten(2).transpose(1, 2)   # [B, N, D], patches in raster order


class MAPAttention(nn.Module):
    """Attention from latent queries to tokens; q and kv without bias, kv split as (k, v)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.scale = num_heads, (dim // num_heads) ** -0.5
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, seed: Tensor, x: Tensor, mask: Tensor | None = None) -> Tensor:
        (B, K, C), N = seed.shape, x.shape[1]
        q = self.q(seed).reshape(B, K, self.num_heads, C // self.num_heads).permute(0, 2, 1, 3)
        k, v = self.kv(x).reshape(B, N, 2, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        scores = q @ (k.transpose(-2, -1) * self.scale)
        if mask is not None:
            scores = scores.masked_fill(mask[:, None, None, :] == 0, float("-inf"))
        return self.proj((scores.softmax(dim=-1) @ v).transpose(1, 2).reshape(B, K, C))


class TokenAggregation(nn.Module):
    """Post-norm MAP pooling: l = RMSNorm(l + Attn(l, W x)); l = RMSNorm(l + MLP(l)). tokens [B, N, D] -> [B, D]."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        hidden = int(AGGREGATOR_MLP_RATIO * dim)
        self.projection = nn.Linear(dim, dim)
        self.attn_norm = RMSNorm(dim)
        self.attn = MAPAttention(dim, 2 * num_heads)
        self.mlp_norm = RMSNorm(dim)
        self.mlp = nn.Sequential(SwishGLU(dim, hidden), nn.Linear(hidden, dim))

    def forward(self, x: Tensor, latents: Tensor, mask: Tensor | None = None) -> Tensor:
        """`latents` [K, D], the same for every sample, or [B, K, D] (the evaluation's proprio-conditioned query)."""
        if latents.ndim == 2:
            latents = latents.unsqueeze(0).expand(x.shape[0], -1, -1)
        latents = self.attn_norm(latents + self.attn(latents, self.projection(x), mask))
        return self.mlp_norm(latents + self.mlp(latents)).squeeze(1)


def reference_boxes(image_size: int, patch_size: int) -> Tensor:
    """[1, g, g, 4] (cx, cy, w, h) / image_size of every patch: the official deformable reference boxes."""
    g = image_size // patch_size
    centres = torch.linspace(patch_size // 2 - 1, image_size - patch_size // 2 - 1, g, device="cpu")
    grid_x, grid_y = torch.meshgrid(centres, centres, indexing="xy")
    grid = torch.stack((grid_x, grid_y), dim=-1)
    size = torch.full((g, g, 2), float(patch_size), device="cpu")
    return torch.cat((grid, size), dim=-1).unsqueeze(0) / image_size   # a constant, made on the CPU


class DeformableAttention(nn.Module):
    """Single-level Deformable-DETR attention with 4-d reference boxes; the key is unused, no padding mask.

    loc = ref_xy + offset / n_points * ref_wh / 2; softmax over the points of each head; bilinear sampling with
    zero padding (transformers' `MultiScaleDeformableAttention`).
    """

    def __init__(self, dim: int, num_heads: int, num_points: int) -> None:
        super().__init__()
        from transformers.models.deformable_detr.modeling_deformable_detr import MultiScaleDeformableAttention

        self.num_heads, self.num_points = num_heads, num_points
        self.sampling_offsets = nn.Linear(dim, num_heads * num_points * 2)
        self.attention_weights = nn.Linear(dim, num_heads * num_points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)
        self.kernel = MultiScaleDeformableAttention()   # stateless: no state_dict entries

    def forward(self, query: Tensor, value: Tensor, boxes: Tensor) -> Tensor:
        """query [B, Q, D], value [B, h*w, D] on the grid of `boxes` [1, h, w, 4] -> [B, Q, D]."""
        B, Q, D = query.shape
        H, P = self.num_heads, self.num_points
        h, w = boxes.shape[1:3]
        value = self.value_proj(value).view(B, h * w, H, D // H)
        offsets = self.sampling_offsets(query).view(B, Q, H, 1, P, 2)
        weights = self.attention_weights(query).view(B, Q, H, P).softmax(-1).view(B, Q, H, 1, P)
        ref = boxes.flatten(1, 2)[:, :, None, None, None, :]              # [1, Q, 1, 1, 1, 4]
        locations = ref[..., :2] + offsets / P * ref[..., 2:] * 0.5
        shapes = torch.tensor([[h, w]], device=query.device)
        out = self.kernel(value, shapes, [(h, w)], torch.zeros(1, dtype=torch.long, device=query.device),
                          locations, weights, im2col_step=64)
        return self.output_proj(out)


class BiMultiHeadAttention(nn.Module):
    """Two-way attention between the visual queries `v` and the detection query `l` (GLIP style).

    As in the official code, the scores are shifted by their maximum over the whole batch before the ±50000 clamp
    (so one sample can affect another only through that clamp), and attention dropout is 0.1 in training.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.scale = self.head_dim**-0.5
        self.v_proj, self.l_proj = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.values_v_proj, self.values_l_proj = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.out_v_proj, self.out_l_proj = nn.Linear(dim, dim), nn.Linear(dim, dim)

    def _heads(self, x: Tensor) -> Tensor:
        B, N, _ = x.shape
        return x.view(B, N, self.num_heads, self.head_dim).transpose(1, 2).reshape(B * self.num_heads, N, -1)

    def _merge(self, x: Tensor, batch: int) -> Tensor:
        N = x.shape[1]
        return x.view(batch, self.num_heads, N, self.head_dim).transpose(1, 2).reshape(batch, N, -1)

    def forward(self, v: Tensor, l: Tensor) -> tuple[Tensor, Tensor]:
        B = v.shape[0]
        q, k = self._heads(self.v_proj(v) * self.scale), self._heads(self.l_proj(l))
        values_v, values_l = self._heads(self.values_v_proj(v)), self._heads(self.values_l_proj(l))
        scores = torch.bmm(q, k.transpose(1, 2))                                       # [B*H, Nv, Nl]
        scores = (scores - scores.max()).clamp(min=-50000, max=50000)
        scores_l = scores.transpose(1, 2)
        scores_l = (scores_l - scores_l.max(dim=-1, keepdim=True).values).clamp(min=-50000, max=50000)
        probs_v = F.dropout(scores.softmax(dim=-1), p=BIDIRECTIONAL_DROPOUT, training=self.training)
        probs_l = F.dropout(scores_l.softmax(dim=-1), p=BIDIRECTIONAL_DROPOUT, training=self.training)
        out_v = self.out_v_proj(self._merge(torch.bmm(probs_v, values_l), B))
        out_l = self.out_l_proj(self._merge(torch.bmm(probs_l, values_v), B))
        return out_v, out_l


class BiAttentionBlock(nn.Module):
    """v, l = LN(v), LN(l); v += γv Δv; l += γl Δl (γ initialised to 1e-4)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.layer_norm_v, self.layer_norm_l = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = BiMultiHeadAttention(dim, num_heads)
        self.gamma_v = nn.Parameter(torch.full((dim,), BIDIRECTIONAL_LAYER_SCALE))
        self.gamma_l = nn.Parameter(torch.full((dim,), BIDIRECTIONAL_LAYER_SCALE))

    def forward(self, v: Tensor, l: Tensor) -> tuple[Tensor, Tensor]:
        v, l = self.layer_norm_v(v), self.layer_norm_l(l)
        delta_v, delta_l = self.attn(v, l)
        return v + self.gamma_v * delta_v, l + self.gamma_l * delta_l


class MotionFormerDecoderLayer(nn.Module):
    """Post-norm decoder layer: self-attn, text cross-attn, deformable visual cross-attn, bidirectional attention
    with the detection query, one FFN over [queries, det query]."""

    def __init__(self, dim: int, ffn_dim: int, num_heads: int, num_points: int) -> None:
        super().__init__()
        self.attn_inter = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm_inter = nn.LayerNorm(dim)
        self.ca_text = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.catext_norm = nn.LayerNorm(dim)
        self.attn_cross = DeformableAttention(dim, num_heads, num_points)
        self.norm_cross = nn.LayerNorm(dim)
        self.cross_attn_det_motion = BiAttentionBlock(dim, num_heads)
        self.linear1, self.linear2 = nn.Linear(dim, ffn_dim), nn.Linear(ffn_dim, dim)
        self.norm3 = nn.LayerNorm(dim)

    def forward(self, query: Tensor, pos: Tensor, src: Tensor, boxes: Tensor, lang: Tensor, lang_padding: Tensor,
                det_query: Tensor) -> tuple[Tensor, Tensor]:
        q = query + pos
        query = self.norm_inter(query + self.attn_inter(q, q, query, need_weights=False)[0])
        text = self.ca_text(query + pos, lang, lang, key_padding_mask=lang_padding, need_weights=False)[0]
        query = self.catext_norm(query + text)
        query = self.norm_cross(query + self.attn_cross(query, src, boxes))
        query, det_query = self.cross_attn_det_motion(query, det_query)
        both = torch.cat((query, det_query), dim=1)
        both = self.norm3(both + self.linear2(F.gelu(self.linear1(both))))
        return both[:, :-1], both[:, -1:]


# ---- the model ------------------------------------------------------------------------------------------------------

class OfficialMPI(nn.Module):
    """The official MPI network; see the module docstring. Same interface as `build.MPI` for the trainer.

    `with_text=False` leaves the language model out (features of images only); `text_weights=False` builds the
    DistilBERT from its config without reading weights, for a checkpoint that carries `lm.*` itself (the released
    state_dicts do).
    """

    frozen_text_prefix = FROZEN_LM_PREFIX

    def __init__(self, cfg: ModelConfig, with_text: bool = True, text_weights: bool = True) -> None:
        super().__init__()
        if cfg.arch != "official":
            raise ValueError(f"OfficialMPI needs arch='official', got arch={cfg.arch!r}; build it with build_model.")
        self.cfg = cfg
        D, d, g = cfg.encoder_width, cfg.decoder_width, cfg.grid_size
        self.register_buffer("reference_boxes", reference_boxes(cfg.image_size, cfg.patch_size), persistent=False)
        self.img_token = nn.Parameter(torch.zeros(1, 1, D))
        self.lang_token = nn.Parameter(torch.zeros(1, 1, D))
        self.patch2embed = PatchEmbed(cfg.patch_size, D)
        self.encoder_pe = nn.Parameter(sincos_2d_position_embedding(D, g)[None], requires_grad=False)
        self.encoder_blocks = nn.ModuleList(Block(D, cfg.encoder_heads, cfg.mlp_ratio)
                                            for _ in range(cfg.encoder_depth))
        self.encoder_norm = RMSNorm(D)
        self.temporal_attn = DeformableAttention(D, cfg.encoder_heads, cfg.deform_points)
        self.temporal_attn_norm = nn.LayerNorm(D)
        self.token_aggregate = TokenAggregation(D, cfg.encoder_heads)
        self.lang_latents = nn.Parameter(torch.zeros(1, D))
        self.vis_latents = nn.Parameter(torch.zeros(1, D))
        self.encoder2decoder_vis = nn.Linear(D, d)
        self.encoder2decoder_lang = nn.Linear(D, d)
        self.encoder2decoder_ctx = nn.Linear(D, d)
        self.encoder2decoder_det_query = nn.Linear(D, d)
        self.reconstruction_embedding = nn.Embedding(g * g, d)
        self.decoder_pe = nn.Parameter(sincos_2d_position_embedding(d, g)[None], requires_grad=False)
        self.MotionFormer = nn.ModuleList(
            MotionFormerDecoderLayer(d, int(d * cfg.mlp_ratio), cfg.decoder_heads, cfg.deform_points)
            for _ in range(cfg.decoder_depth))
        self.decoder_norm = nn.LayerNorm(d)
        self.reconstruction_prediction = nn.Linear(d, cfg.patch_size**2 * 3)
        self.bbox_regression = nn.Linear(D, 4)
        self.bbox_regression_decoder = nn.Linear(d, 4)
        self.image_projection = nn.Linear(D, cfg.proj_dim)
        self.lang_projection = nn.Linear(D, cfg.proj_dim)
        self.logit_scale = nn.Parameter(torch.tensor([cfg.log_temperature_init], dtype=torch.float64))
        self.ctx_enc_pe = nn.Parameter(torch.randn(1, 3, 1, D))
        self._init_weights()
        self.lm = None
        if with_text:
            from .text import load_text_model

            self.lm = load_text_model(cfg.text_encoder, weights=text_weights)
            self.lm.requires_grad_(False)
            self.lm.eval()
            self.lang2encoder = nn.Linear(int(self.lm.config.hidden_size), D)
        else:
            self.lang2encoder = None

    def _init_weights(self) -> None:
        """The official initialisation: xavier patch embedding, N(0, 0.02) tokens and latents, then xavier-uniform
        weights and zero biases for every Linear (the deformable ones included) and unit LayerNorms."""
        nn.init.xavier_uniform_(self.patch2embed.proj.weight.data.view(self.patch2embed.proj.weight.shape[0], -1))
        for p in (self.img_token, self.lang_token, self.vis_latents, self.lang_latents):
            nn.init.normal_(p, std=0.02)
        self.apply(init_weights_mae)

    def train(self, mode: bool = True) -> OfficialMPI:
        super().train(mode)
        if self.lm is not None:
            self.lm.eval()
        return self

    def num_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    # -- encoder --

    def encode_language(self, input_ids: Tensor, attention_mask: Tensor) -> Tensor:
        """Token ids [B, L] -> language tokens lang2encoder(DistilBERT last hidden state) + lang_token [B, L, D]."""
        if self.lm is None:
            raise ValueError("this model was loaded without its language model; load it with with_text=True.")
        with torch.no_grad():
            hidden = self.lm(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state
        return self.lang2encoder(hidden) + self.lang_token

    def encode_frames(self, frames: Tensor, slots: Tensor) -> Tensor:
        """Normalised frames [B, 2, 3, S, S] with context slots [B, 2] -> fused tokens v [B, N, D]."""
        B = frames.shape[0]
        patches = self.patch2embed(frames.flatten(0, 1)) + self.encoder_pe                # [B*2, N, D]
        patches = patches.view(B, 2, *patches.shape[1:]) + self.ctx_enc_pe[0][slots]    # [B, 2, N, D]
        x = patches.transpose(1, 2).flatten(1, 2) + self.img_token                      # interleaved [B, 2N, D]
        for block in self.encoder_blocks:
            x = block(x)
        x = self.encoder_norm(x).view(B, -1, 2, x.shape[-1])
        v0, v1 = x[:, :, 0], x[:, :, 1]
        return self.temporal_attn_norm(v0 + self.temporal_attn(v0, v1, self.reference_boxes))

    def aggregate(self, tokens: Tensor, modality: str) -> Tensor:
        latents = self.vis_latents if modality == "vision" else self.lang_latents
        return self.token_aggregate(tokens, latents)

    def features(self, frames: Tensor, input_ids: Tensor | None = None, attention_mask: Tensor | None = None
                 ) -> dict[str, Tensor]:
        """The official `get_representations` on normalised frames [B, 2, 3, S, S] (both frames in slot 0).

        Returns `tokens` (fused patch tokens [B, N, D]), `aggregate` (ṽ [B, D]) and, with token ids,
        `lang_tokens` [B, L, D] and `lang_aggregate` (l̃ [B, D]).
        """
        slots = torch.zeros(frames.shape[0], 2, dtype=torch.long, device=frames.device)
        tokens = self.encode_frames(frames, slots)
        out = {"tokens": tokens, "aggregate": self.aggregate(tokens, "vision")}
        if input_ids is not None:
            lang = self.encode_language(input_ids, attention_mask)
            out.update(lang_tokens=lang, lang_aggregate=self.aggregate(lang, "language"))
        return out

    def get_representations(self, imgs: Tensor, language: list[str] | tuple[str, ...] | None = None,
                            with_lang_tokens: bool = True) -> Tensor:
        """The official `MPI.get_representations` (mpi_model.py), same arguments, layout and values.

        `imgs`: normalised frame pairs [B, 2, 3, S, S] (the official evaluation transform, frame duplicated for a
        single observation); `language`: a list or tuple of B captions, or of one caption for every sample, or
        None. Returns [B, N + 1, D] = [fused patch tokens | ṽ], or with language and `with_lang_tokens`
        [B, N + 1 + L + 1, D] = [fused patch tokens | ṽ | language tokens | l̃] (N = 196, L = 20 for the released
        models). As in the official code, `language=None` gives the visual layout whatever `with_lang_tokens` says,
        and gradients flow unless the model is frozen (`load_mpi(..., freeze=True)`).
        """
        S = self.cfg.image_size
        if not isinstance(imgs, Tensor) or imgs.ndim != 5 or tuple(imgs.shape[1:]) != (2, 3, S, S):
            shape = tuple(imgs.shape) if isinstance(imgs, Tensor) else type(imgs).__name__
            raise ValueError(f"get_representations: imgs must be a tensor [B, 2, 3, {S}, {S}] of frame pairs, got "
                             f"{shape}")
        if not imgs.is_floating_point():
            raise ValueError(f"get_representations: imgs are {imgs.dtype}; pass them normalised as the official code "
                             "takes them (ToTensor + ImageNet Normalize), or raw images to load_encoder(...).encode")
        if language is not None and (not isinstance(language, (list, tuple))
                                     or not all(isinstance(t, str) for t in language)):
            raise ValueError(f"get_representations: language must be a list or tuple of strings or None, got "
                             f"{type(language).__name__}")
        weight = self.patch2embed.proj.weight
        frames = imgs.to(device=weight.device, dtype=weight.dtype)
        if language is None or not with_lang_tokens:
            out = self.features(frames)
            return torch.cat([out["tokens"], out["aggregate"][:, None]], dim=1)
        ids, mask = text_inputs(list(language), frames.shape[0], self.cfg.text_max_len, self.cfg.text_encoder)
        out = self.features(frames, ids.to(frames.device), mask.to(frames.device))
        parts = (out["tokens"], out["aggregate"][:, None], out["lang_tokens"], out["lang_aggregate"][:, None])
        return torch.cat(parts, dim=1)

    @torch.no_grad()
    def encode(self, images: Any, text: Any = None, prepared: bool = False) -> tuple[Tensor, Tensor]:
        """Frozen features, as `paper.Encoder.encode` (images in any form its docstring lists; the official
        evaluation preprocessing unless `prepared`): (ṽ [B, D], patch tokens [B, N, D]); with `text`
        ([ṽ, l̃] [B, 2D], [v, l] [B, N + L, D])."""
        device = self.reference_boxes.device
        frames = prepare_images(images, self.cfg.image_size, prepared).to(device)
        if text is None:
            out = self.features(frames)
            return out["aggregate"], out["tokens"]
        ids, mask = text_inputs(text, frames.shape[0], self.cfg.text_max_len, self.cfg.text_encoder)
        out = self.features(frames, ids.to(device), mask.to(device))
        return (torch.cat([out["aggregate"], out["lang_aggregate"]], dim=-1),
                torch.cat([out["tokens"], out["lang_tokens"]], dim=1))

    # -- pre-training --

    def forward_encoder(self, frames: Tensor, input_ids: Tensor, attention_mask: Tensor, task_flag: Tensor
                        ) -> dict[str, Tensor]:
        """The official `forward_encoder`: frames [B, 2, 3, S, S] normalised; task_flag [B] True when the seen
        frame is the transition frame (slot 1) and the target the final one (slot 2)."""
        flag = task_flag.bool().to(frames.device)
        seen = torch.where(flag, 1, 2)
        slots = torch.stack([torch.zeros_like(seen), seen], dim=1)
        tokens = self.encode_frames(frames, slots)
        lang = self.encode_language(input_ids, attention_mask)
        aggregate, lang_aggregate = self.aggregate(tokens, "vision"), self.aggregate(lang, "language")
        src = self.encoder2decoder_vis(tokens)
        lang_dec = self.encoder2decoder_lang(lang)
        target_slot = torch.where(flag, 2, 1)
        ctx = self.encoder2decoder_ctx(self.ctx_enc_pe[0, target_slot, 0])[:, None]           # [B, 1, d]
        queries = self.reconstruction_embedding.weight[None] + ctx
        det = self.encoder2decoder_det_query(aggregate).unsqueeze(1)
        padding = attention_mask == 0
        dets = []
        for layer in self.MotionFormer:
            queries, det = layer(queries, self.decoder_pe, src, self.reference_boxes, lang_dec, padding, det)
            dets.append(det)
        return {"queries": self.decoder_norm(queries), "aggregate": aggregate, "lang_aggregate": lang_aggregate,
                "det_queries": dets}

    def forward_decoder(self, enc: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(reconstructions [B, N, p*p*3] in (row, column, channel) pixel order, boxes [1 + depth, B, 4] sigmoid
        (cx, cy, w, h) in the official mirrored-x convention)."""
        boxes = [self.bbox_regression(enc["aggregate"])]
        boxes += [self.bbox_regression_decoder(det[:, 0]) for det in enc["det_queries"]]
        return self.reconstruction_prediction(enc["queries"]), torch.sigmoid(torch.stack(boxes))

    def contrastive(self, aggregate: Tensor, lang_aggregate: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(image embeddings, text embeddings, logits[i, j] = exp(logit_scale) text_i · image_j)."""
        image = self.image_projection(aggregate)
        text = self.lang_projection(lang_aggregate)
        image = image / image.norm(dim=1, keepdim=True)
        text = text / text.norm(dim=1, keepdim=True)
        return image, text, self.logit_scale.exp().to(torch.float32) * text @ image.T

    def losses(self, enc: dict[str, Tensor], reconstructions: Tensor, boxes: Tensor, target: Tensor,
               box_target: Tensor) -> dict[str, Tensor]:
        """The official losses: target normalised [B, 3, S, S]; box_target [B, 4] in the official convention."""
        with full_precision(boxes):
            reconstructions, boxes = reconstructions.float(), boxes.float()
            targets = patchify(target, self.cfg.patch_size)
            mu, var = targets.mean(dim=-1, keepdim=True), targets.var(dim=-1, unbiased=True, keepdim=True)
            rec = ((reconstructions - (targets - mu) / (var + 1e-6) ** 0.5) ** 2).mean()
            box_target = box_target.to(boxes.device).unsqueeze(0).expand_as(boxes)
            giou = giou_loss(box_cxcywh_to_xyxy(boxes).float(), box_cxcywh_to_xyxy(box_target).float()).mean()
            l1 = F.l1_loss(boxes, box_target)
            _, _, logits = self.contrastive(enc["aggregate"].float(), enc["lang_aggregate"].float())
            labels = torch.arange(logits.shape[0], device=logits.device)
            con = (F.cross_entropy(logits, labels, reduction="none")
                   + F.cross_entropy(logits.T, labels, reduction="none")).div(2).mean()
            det = giou + l1
        return {"loss": rec + det + con, "loss_pred": rec, "loss_det": det, "loss_con": con,
                "loss_det_giou": giou, "loss_det_l1": l1}

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """One pre-training step on a loader batch (`build` module docstring): losses and predictions."""
        frames = preprocess(batch["inputs"], self.cfg.image_size)
        target = preprocess(batch["target"], self.cfg.image_size)
        flag = batch["seen_slot"].to(frames.device) == 1
        enc = self.forward_encoder(frames, batch["input_ids"].long(), batch["attention_mask"].long(), flag)
        pred, boxes = self.forward_decoder(enc)
        box = batch["box"].to(boxes.device)
        losses = self.losses(enc, pred, boxes, target, mirror_x(box))
        boxes = mirror_x(boxes)
        return {**losses, "pred_patches": pred, "boxes": boxes, "box": boxes[-1],
                "vision_embedding": enc["aggregate"], "language_embedding": enc["lang_aggregate"]}

    def configure_optimizer(self, lr: float, weight_decay: float = 0.05, betas: tuple[float, float] = (0.9, 0.95)
                            ) -> torch.optim.AdamW:
        return adamw(self, lr, weight_decay, betas)


def mirror_x(boxes: Tensor) -> Tensor:
    """(cx, cy, w, h) -> (1 - cx, cy, w, h): between image boxes and the official box-target convention."""
    return torch.cat([1 - boxes[..., :1], boxes[..., 1:]], dim=-1)


def giou_loss(a: Tensor, b: Tensor, eps: float = 1e-7) -> Tensor:
    """1 - GIoU of paired xyxy boxes [..., 4], with the eps placement of torchvision's
    `generalized_box_iou_loss` (the official loss): IoU = I / (U + eps), GIoU = IoU - (C - U) / (C + eps)."""
    x1, y1, x2, y2 = a.unbind(-1)
    x1g, y1g, x2g, y2g = b.unbind(-1)
    iw = (torch.minimum(x2, x2g) - torch.maximum(x1, x1g))
    ih = (torch.minimum(y2, y2g) - torch.maximum(y1, y1g))
    inter = torch.where((iw > 0) & (ih > 0), iw * ih, torch.zeros_like(iw))
    union = (x2 - x1) * (y2 - y1) + (x2g - x1g) * (y2g - y1g) - inter
    hull = (torch.maximum(x2, x2g) - torch.minimum(x1, x1g)) * (torch.maximum(y2, y2g) - torch.minimum(y1, y1g))
    return 1 - (inter / (union + eps) - (hull - union) / (hull + eps))

