"""The arch "paper" network, as the paper's text describes it: `Encoder` and `PaperMPI`, wired from one `ModelConfig`.

`Encoder` = ViT + causality module + token aggregator (+ the frozen text encoder when language is used), the
representation half that downstream tasks keep; it is the `encoder` sub-module of `PaperMPI`, so its weights are the
`encoder.*` entries of a training checkpoint. `PaperMPI` adds the decoders, heads and losses.

`api.build_model(cfg)` returns `PaperMPI` or, for arch "official", `official.OfficialMPI`. Both take the batch below
and return the same entries, so the trainer handles either.

Batch contract (what the loader yields, all tensors on the model's device):

    inputs          uint8 [B, 2, 3, H, W]   slot 0 = F_init, slot 1 = the seen frame (F_trans or F_final)
    seen_slot       long  [B]               1 (trans) or 2 (final): the slot of inputs[:, 1]
    target          uint8 [B, 3, H, W]      the unseen frame, to predict
    target_slot     long  [B]               its slot (the other of 1 and 2)
    box             float [B, 4]            normalised (cx, cy, w, h) of the interaction object (the loader picks
                                            the target or, for the ablation, the seen frame)
    input_ids       long  [B, L]            narration tokens (L = text_max_len), see `text.tokenize`
    attention_mask  long  [B, L]            1 = token, 0 = padding

Float images in [0, 1] are accepted in place of uint8. Entries an ablation does not use may be absent (`box`
without detection; `input_ids`, `attention_mask` without language; `target` for decoder='detection').

`forward(batch)` returns `loss` = L_pred + L_det + L_con over the active terms (weights 1, 1, 1), each term
(`loss_pred`, `loss_det`, `loss_con`) and the predictions (`pred_patches` [B, N, p*p*3] in normalised-patch
space, `boxes` [1 + decoder_depth, B, 4] from ṽ then from every decoder layer, `box` = the last of them,
`vision_embedding` ṽ, `language_embedding` l̃).
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from torch import Tensor, nn

from .aggregator import TokenAggregator
from .causality import build_fusion
from .config import FROZEN_TEXT_PREFIX, ModelConfig
from .decoders import BoxHead, MLPDecoder, PixelHead, PredictionTransformer
from .encoder import VisionTransformer
from .layers import init_weights_mae
from .losses import detection_loss, full_precision, info_nce, patch_mse, patchify, unpatchify
from .optim import adamw
from .preprocess import TextInput, prepare_images, preprocess, text_inputs
from .text import TextEncoder

logger = logging.getLogger(__name__)


class Encoder(nn.Module):
    """ViT -> causality fusion -> MAP aggregate, plus the text branch; see the module docstring.

    `with_text=False` skips loading the text model (downstream use); the language latent of the aggregator and
    the text projection weights then stay unused.
    """

    def __init__(self, cfg: ModelConfig, with_text: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        self.vit = VisionTransformer(cfg)
        self.fusion = build_fusion(cfg)
        self.aggregator = TokenAggregator(cfg, ("vision", "language") if cfg.language else ("vision",))
        self.text = TextEncoder(cfg.text_encoder, cfg.encoder_width) if cfg.language and with_text else None

    def encode_frames(self, frames: Tensor, slots: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised frames [B, 2, 3, H, W] with slots [B, 2] -> (fused tokens v [B, M, d], aggregate ṽ [B, d])."""
        tokens = self.vit(frames, slots)
        fused = self.fusion(tokens[:, 0], tokens[:, 1])
        return fused, self.aggregator(fused, "vision")

    def encode_text(self, input_ids: Tensor, attention_mask: Tensor) -> tuple[Tensor, Tensor]:
        """Token ids [B, L] -> (projected language tokens [B, L, d], aggregate l̃ [B, d])."""
        if self.text is None:
            raise ValueError("this encoder has no text branch: build it from a config with language=True and "
                             "load it with load_encoder(..., with_text=True).")
        lang = self.text(input_ids, attention_mask)
        return lang, self.aggregator(lang, "language", attention_mask)

    def forward(self, images: Any, text: TextInput = None, slots: Tensor | None = None, prepared: bool = False
                ) -> tuple[Tensor, Tensor]:
        """`encode` with gradients (differentiable in the weights; the eval resize runs on the CPU)."""
        x = prepare_images(images, self.cfg.image_size, prepared).to(self._device())
        if slots is None:
            slots = torch.zeros(x.shape[0], 2, dtype=torch.long, device=x.device)
        tokens, aggregate = self.encode_frames(x, slots)
        if text is None:
            return aggregate, tokens
        input_ids, mask = text_inputs(text, x.shape[0], self.cfg.text_max_len, self.cfg.text_encoder)
        lang, lang_aggregate = self.encode_text(input_ids.to(x.device), mask.to(x.device))
        return torch.cat([aggregate, lang_aggregate], dim=-1), torch.cat([tokens, lang], dim=1)

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    @torch.no_grad()
    def encode(self, images: Any, text: TextInput = None, slots: Tensor | None = None, prepared: bool = False
               ) -> tuple[Tensor, Tensor]:
        """Frozen features: (ṽ [B, d], fused tokens [B, M, d]); images as in the module docstring.

        With `text` (narrations, or (input_ids, attention_mask)) the language side is appended:
        ([ṽ, l̃] [B, 2d], [v, l] [B, M + L, d]), as the reference's multimodal representation.
        `slots` [B, 2] overrides the frame slots (default: both 0).
        """
        return self(images, text, slots, prepared)


class PaperMPI(nn.Module):
    """Learning Manipulation by Predicting Interaction (Zeng et al., RSS 2024); see the module docstring.

    Departures from the reference code: boxes are predicted by a 2-layer MLP (the paper) instead of a linear
    layer; the decoder is pre-norm and cross-attends the visual tokens with plain attention; the text encoder is
    configurable and defaults to the bundled all-MiniLM-L6-v2 (DistilBERT in the paper).
    """

    frozen_text_prefix = FROZEN_TEXT_PREFIX

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.arch != "paper":
            raise ValueError(f"PaperMPI is the arch='paper' network, got arch={cfg.arch!r}; build either arch with "
                             "mpi_data.model.build_model")
        self.cfg = cfg
        d, dd = cfg.encoder_width, cfg.decoder_width
        self.encoder = Encoder(cfg)
        self.decoder = MLPDecoder(cfg) if cfg.decoder == "none" else PredictionTransformer(cfg)
        self.pixel_head = PixelHead(dd, cfg.patch_size) if cfg.decoder in ("prediction", "both") else nn.Identity()
        self.box_head_aggregate = BoxHead(d) if cfg.has_detection else None
        self.box_head_decoder = BoxHead(dd) if cfg.has_detection else None
        if cfg.language:
            self.vision_proj = nn.Linear(d, cfg.proj_dim)
            self.language_proj = nn.Linear(d, cfg.proj_dim)
            self.logit_scale = nn.Parameter(torch.tensor(cfg.log_temperature_init))
            for linear in (self.vision_proj, self.language_proj, self.encoder.text.proj):
                init_weights_mae(linear)
        logger.info("PaperMPI: %.2f M trainable parameters", self.num_parameters() / 1e6)

    def preprocess(self, images: Tensor) -> Tensor:
        """uint8 (or float in [0, 1]) RGB images [..., 3, H, W] -> ImageNet-normalised float, as in training."""
        return preprocess(images, self.cfg.image_size)

    def num_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def forward_encoder(self, batch: dict[str, Tensor]) -> dict[str, Tensor | None]:
        frames = self.preprocess(batch["inputs"])
        seen = batch["seen_slot"].long()
        slots = torch.stack([torch.zeros_like(seen), seen], dim=1)
        tokens, aggregate = self.encoder.encode_frames(frames, slots)
        lang = lang_aggregate = mask = None
        if self.cfg.language:
            mask = batch["attention_mask"].long()
            lang, lang_aggregate = self.encoder.encode_text(batch["input_ids"].long(), mask)
        target_slot = self.encoder.vit.slot_embed[batch["target_slot"].long()]
        return dict(tokens=tokens, aggregate=aggregate, lang=lang, lang_aggregate=lang_aggregate, lang_mask=mask,
                    target_slot=target_slot)

    def forward_decoder(self, enc: dict[str, Tensor | None]) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        if self.cfg.decoder == "none":
            out["pred_patches"] = self.decoder(enc["tokens"], enc["target_slot"])
            return out
        queries, dets = self.decoder(enc["tokens"], enc["target_slot"], enc["aggregate"], enc["lang"],
                                     enc["lang_mask"])
        if self.cfg.has_prediction:
            out["pred_patches"] = self.pixel_head(queries)
        if self.cfg.has_detection:
            boxes = [self.box_head_aggregate(enc["aggregate"])] + [self.box_head_decoder(det) for det in dets]
            out["boxes"] = torch.stack(boxes)
            out["box"] = out["boxes"][-1]
        return out

    def compute_losses(self, batch: dict[str, Tensor], enc: dict[str, Tensor | None], out: dict[str, Tensor]
                       ) -> dict[str, Tensor]:
        losses = {}
        with full_precision(enc["aggregate"]):
            if "pred_patches" in out:
                target = patchify(self.preprocess(batch["target"]), self.cfg.patch_size)
                losses["loss_pred"] = patch_mse(out["pred_patches"].float(), target)
            if "boxes" in out:
                losses["loss_det"] = detection_loss(out["boxes"].float(), batch["box"])
            if self.cfg.language:
                losses["loss_con"] = info_nce(self.vision_proj(enc["aggregate"].float()),
                                              self.language_proj(enc["lang_aggregate"].float()), self.logit_scale)
            losses["loss"] = sum(losses.values())
        return losses

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        enc = self.forward_encoder(batch)
        out = self.forward_decoder(enc)
        out["vision_embedding"] = enc["aggregate"]
        if enc["lang_aggregate"] is not None:
            out["language_embedding"] = enc["lang_aggregate"]
        return {**self.compute_losses(batch, enc, out), **out}

    def unpatchify(self, patches: Tensor) -> Tensor:
        """[B, N, p*p*3] -> [B, 3, H, W], e.g. to look at `pred_patches` (still in normalised-patch space)."""
        return unpatchify(patches, self.cfg.patch_size)

    def configure_optimizer(self, lr: float, weight_decay: float = 0.05, betas: tuple[float, float] = (0.9, 0.95)
                            ) -> torch.optim.AdamW:
        return adamw(self, lr, weight_decay, betas)
