"""The representation half of MPI (what downstream tasks keep) and its checkpoint I/O.

`Encoder` = ViT + causality module + token aggregator (+ the frozen text encoder when language is used). It is
the `encoder` sub-module of `MPI`, so its weights are the `encoder.*` entries of a training checkpoint.

Downstream use (frozen encoder, no text needed):

    enc = load_encoder("ckpt.pt")                   # eval mode, text model not loaded
    agg, tokens = enc.encode(images)                # uint8 [B,3,H,W] / [B,H,W,3] or float in [0, 1]
    # agg: ṽ [B, d] (384 for ViT-S); tokens: fused tokens [B, 196, d] (392 with causality='dual-frame')

`encode` applies exactly the training preprocessing (`preprocess`: uint8 -> /255 -> ImageNet mean/std, RGB
channel order expected); it does not crop or resize, the images must already be image_size x image_size as the
loader makes them. A single image per sample is duplicated into both frames (both in slot 0, init, as the
reference's `get_representations`), because the causality module needs two frames.

A checkpoint is `{"model": MPI.state_dict(), "model_config": ModelConfig.model_dump(mode="json"), ...}`, read
with `torch.load(weights_only=True)`; `checkpoint_dict`/`save_checkpoint` write it (the trainer writes the same
dict plus its own entries). The frozen text model may be left out of "model": it is reloaded from
`model_config["text_encoder"]`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .aggregator import TokenAggregator
from .causality import build_fusion
from .config import ModelConfig
from .encoder import VisionTransformer
from .text import TextEncoder, tokenize

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FROZEN_TEXT_PREFIX = "encoder.text.model."
_WRAPPER_PREFIXES = ("module.", "_orig_mod.")   # DistributedDataParallel and torch.compile


def preprocess(images: Tensor, image_size: int | None = None) -> Tensor:
    """RGB images -> normalised float32 [..., 3, H, W], exactly as in training.

    Accepts uint8 in [0, 255] or float in [0, 1], channels first ([..., 3, H, W]) or last ([..., H, W, 3]).
    """
    if images.ndim < 3:
        raise ValueError(f"images of shape {tuple(images.shape)} are not [..., 3, H, W] or [..., H, W, 3].")
    if images.shape[-3] != 3 and images.shape[-1] == 3:
        images = images.movedim(-1, -3)
    if images.shape[-3] != 3:
        raise ValueError(f"images of shape {tuple(images.shape)} have no RGB axis; convert grey/BGRA images to "
                         "3-channel RGB first.")
    if images.dtype == torch.uint8:
        x = images.float() / 255.0
    elif images.is_floating_point():
        x = images.float()
        if x.numel() and (x.min() < 0 or x.max() > 1):
            raise ValueError("float images must be in [0, 1]; pass uint8 or unnormalised floats, the model "
                             "applies the ImageNet normalisation itself.")
    else:
        raise ValueError(f"images of dtype {images.dtype} are neither uint8 nor float.")
    if image_size is not None and tuple(x.shape[-2:]) != (image_size, image_size):
        raise ValueError(f"images are {tuple(x.shape[-2:])} but the model takes {image_size}x{image_size}; crop "
                         "the longer side to the shorter and resize, as the loader does.")
    mean = x.new_tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = x.new_tensor(IMAGENET_STD).view(3, 1, 1)
    return (x - mean) / std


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

    def forward(self, images: Tensor, text: Sequence[str] | tuple[Tensor, Tensor] | None = None,
                slots: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Differentiable `encode`: images [B, 3, H, W] / [B, H, W, 3] (one frame, duplicated) or [B, 2, ...]."""
        x = preprocess(images, self.cfg.image_size)
        if x.ndim == 4:
            x = torch.stack([x, x], dim=1)
        if x.ndim != 5 or x.shape[1] != 2:
            raise ValueError(f"images of shape {tuple(images.shape)}: pass one frame per sample [B, 3, H, W] or "
                             "a pair [B, 2, 3, H, W].")
        if slots is None:
            slots = torch.zeros(x.shape[0], 2, dtype=torch.long, device=x.device)
        tokens, aggregate = self.encode_frames(x, slots)
        if text is None:
            return aggregate, tokens
        if isinstance(text, tuple) and len(text) == 2 and isinstance(text[0], Tensor):
            input_ids, mask = text
        else:
            input_ids, mask = tokenize(list(text), self.cfg.text_max_len, self.cfg.text_encoder)
        lang, lang_aggregate = self.encode_text(input_ids.to(x.device), mask.to(x.device))
        return torch.cat([aggregate, lang_aggregate], dim=-1), torch.cat([tokens, lang], dim=1)

    @torch.no_grad()
    def encode(self, images: Tensor, text: Sequence[str] | tuple[Tensor, Tensor] | None = None,
               slots: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Frozen features: (ṽ [B, d], fused tokens [B, M, d]).

        With `text` (narrations, or (input_ids, attention_mask)) the language side is appended:
        ([ṽ, l̃] [B, 2d], [v, l] [B, M + L, d]), as the reference's multimodal representation.
        `slots` [B, 2] overrides the frame slots (default: both 0).
        """
        return self(images, text, slots)


def _strip_wrappers(state: dict[str, Tensor]) -> dict[str, Tensor]:
    out = {}
    for key, value in state.items():
        for prefix in _WRAPPER_PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix):]
        out[key] = value
    return out


def checkpoint_dict(model: nn.Module, include_frozen_text: bool = False, **extra: Any) -> dict[str, Any]:
    """`{"model": state_dict, "model_config": cfg.model_dump(mode="json"), **extra}` for an `MPI` model.

    The frozen text model is left out unless `include_frozen_text` (it is reloaded from the config).
    """
    state = _strip_wrappers(model.state_dict())
    if not include_frozen_text:
        state = {k: v for k, v in state.items() if not k.startswith(FROZEN_TEXT_PREFIX)}
    cfg = getattr(model, "cfg", None) or getattr(getattr(model, "module", None), "cfg", None)
    if not isinstance(cfg, ModelConfig):
        raise ValueError("checkpoint_dict needs an MPI model (with a `cfg: ModelConfig`), or its DDP wrapper.")
    return {"model": state, "model_config": cfg.model_dump(mode="json"), **extra}


def save_checkpoint(path: str | Path, model: nn.Module, include_frozen_text: bool = False, **extra: Any) -> Path:
    """Write `checkpoint_dict(model, ...)` to `path` atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(checkpoint_dict(model, include_frozen_text, **extra), tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path: str | Path) -> tuple[ModelConfig, dict[str, Tensor], dict[str, Any]]:
    """(config, model state dict without DDP/compile prefixes, whole checkpoint), loaded with weights_only=True."""
    from mpi_data.train.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    if "model" not in ckpt or "model_config" not in ckpt:
        raise ValueError(f"{path} is not an MPI checkpoint: expected a dict with 'model' and 'model_config'.")
    return ModelConfig.model_validate(ckpt["model_config"]), _strip_wrappers(ckpt["model"]), ckpt


def load_into(module: nn.Module, state: dict[str, Tensor], frozen_prefix: str) -> None:
    """Load `state` strictly, except that entries under `frozen_prefix` (the frozen text model) may be absent."""
    missing, unexpected = module.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith(frozen_prefix)]
    if missing or unexpected:
        raise ValueError(f"checkpoint does not match the model built from its config: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}; was it written by another version of mpi_data.model?")


def load_encoder(checkpoint_path: str | Path, with_text: bool = False, device: str | torch.device = "cpu"
                 ) -> Encoder:
    """The frozen encoder of a training checkpoint, in eval mode with gradients off; see the module docstring."""
    cfg, state, _ = read_checkpoint(checkpoint_path)
    encoder = Encoder(cfg, with_text=with_text)
    prefix = "encoder."
    state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if not with_text:
        state = {k: v for k, v in state.items() if not k.startswith("text.")}
    load_into(encoder, state, FROZEN_TEXT_PREFIX[len(prefix):])
    encoder.requires_grad_(False)
    return encoder.to(device).eval()
