"""The MPI pre-training model: encoder, decoders, heads and losses wired from one `ModelConfig`.

`MPI` is the arch "paper" network; `build_model(cfg)` returns it or, for arch "official", `official.OfficialMPI`.
Both take the batch below and return the same entries, so the trainer handles either.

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

import inspect
import logging
from pathlib import Path

import torch
from torch import Tensor, nn

from .config import ModelConfig
from .decoders import BoxHead, MLPDecoder, PixelHead, PredictionTransformer
from .features import FROZEN_TEXT_PREFIX, Encoder, load_into, preprocess, read_checkpoint
from .layers import init_weights_mae
from .losses import detection_loss, info_nce, patch_mse, patchify, unpatchify

logger = logging.getLogger(__name__)


class MPI(nn.Module):
    """Learning Manipulation by Predicting Interaction (Zeng et al., RSS 2024); see the module docstring.

    Departures from the reference code: boxes are predicted by a 2-layer MLP (the paper) instead of a linear
    layer; the decoder is pre-norm and cross-attends the visual tokens with plain attention; the text encoder is
    configurable and defaults to the bundled all-MiniLM-L6-v2 (DistilBERT in the paper).
    """

    frozen_text_prefix = FROZEN_TEXT_PREFIX

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.arch != "paper":
            raise ValueError(f"MPI is the arch='paper' network, got arch={cfg.arch!r}; build it with build_model.")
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
        logger.info("MPI: %.2f M trainable parameters", self.num_parameters() / 1e6)

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> MPI:
        """Rebuild the model from a checkpoint's `model_config` and load its weights (frozen text may be absent)."""
        cfg, state, _ = read_checkpoint(path)
        model = cls(cfg)
        load_into(model, state, FROZEN_TEXT_PREFIX)
        return model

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
        if "pred_patches" in out:
            target = patchify(self.preprocess(batch["target"]), self.cfg.patch_size)
            losses["loss_pred"] = patch_mse(out["pred_patches"], target)
        if "boxes" in out:
            losses["loss_det"] = detection_loss(out["boxes"], batch["box"])
        if self.cfg.language:
            losses["loss_con"] = info_nce(self.vision_proj(enc["aggregate"]),
                                          self.language_proj(enc["lang_aggregate"]), self.logit_scale)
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


def adamw(model: nn.Module, lr: float, weight_decay: float = 0.05, betas: tuple[float, float] = (0.9, 0.95)
          ) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices only: biases, norms, latents and the logit scale (all < 2-D) are not
    decayed (nanoGPT's `configure_optimizers`, the official code's groups); frozen parameters are left out."""
    params = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    decay = [p for n, p in params if p.ndim >= 2 and not n.endswith(".bias")]
    no_decay = [p for n, p in params if p.ndim < 2 or n.endswith(".bias")]
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    fused = ("fused" in inspect.signature(torch.optim.AdamW).parameters
             and bool(params) and all(p.is_cuda for _, p in params))
    logger.info("optimizer: %d decayed tensors (%d values), %d not decayed (%d values), fused=%s",
                len(decay), sum(p.numel() for p in decay), len(no_decay), sum(p.numel() for p in no_decay), fused)
    return torch.optim.AdamW(groups, lr=lr, betas=betas, **({"fused": True} if fused else {}))


def build_model(cfg: ModelConfig, text_weights: bool = True) -> nn.Module:
    """The pre-training model of `cfg.arch`: `MPI` ("paper") or `official.OfficialMPI` ("official")."""
    if cfg.arch == "official":
        from .official import OfficialMPI

        return OfficialMPI(cfg, text_weights=text_weights)
    return MPI(cfg)
