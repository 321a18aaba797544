"""The representation half of MPI (what downstream tasks keep), the feature API and checkpoint I/O.

`Encoder` = ViT + causality module + token aggregator (+ the frozen text encoder when language is used). It is
the `encoder` sub-module of `MPI` (arch "paper"), so its weights are the `encoder.*` entries of a training
checkpoint. For arch "official" the whole `official.OfficialMPI` is the encoder (its keys are the official ones).

Downstream use (frozen encoder, no text needed):

    enc = load_encoder("ckpt.pt")                   # ours, or a released official folder "checkpoints/mpi-small"
    agg, tokens = enc.encode(images)                # numpy or torch, uint8 or float in [0, 1], any size
    # agg: ṽ [B, d] (384 for ViT-S); tokens: fused tokens [B, 196, d] (392 with causality='dual-frame')

`encode` takes one image ([H, W, 3] or [3, H, W]), a batch ([B, H, W, 3] / [B, 3, H, W], one frame per sample,
duplicated into both frames as the official evaluation does), pairs ([B, 2, ...]), or a list of samples of any
sizes; RGB channel order. It applies the official evaluation preprocessing (`eval_resize_crop`: shorter side to
S * 256 / 224 with PIL's antialiased bilinear resize, centre crop S x S; then /255 and the ImageNet mean/std).
`prepared=True` says the images are already S x S, as the loader makes them: only /255 and the ImageNet
normalisation are applied (`preprocess`, exactly the training path).

A checkpoint of ours is `{"model": state_dict, "model_config": ModelConfig.model_dump(mode="json"), ...}`, read
with `torch.load(weights_only=True)`; `checkpoint_dict`/`save_checkpoint` write it (the trainer writes the same
dict plus its own entries). The frozen text model may be left out of "model": it is reloaded from
`model_config["text_encoder"]`. Released official checkpoints are read by `official_ckpt`; `load_encoder` tells
the two apart by their contents.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .aggregator import TokenAggregator
from .causality import build_fusion
from .config import ModelConfig
from .encoder import VisionTransformer
from .text import TextEncoder, tokenize

TextInput = Sequence[str] | str | tuple[Tensor, Tensor] | None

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


def _as_frames(images: Any) -> Tensor:
    """numpy or torch images -> [B, F, 3, H, W] (F = 1 for single frames, 2 for pairs), dtype unchanged."""
    if isinstance(images, np.ndarray):   # a copy when read-only (e.g. np.asarray of a PIL image)
        images = np.ascontiguousarray(images) if images.flags.writeable else np.array(images)
    x = torch.from_numpy(images) if isinstance(images, np.ndarray) else images
    if not isinstance(x, Tensor):
        raise ValueError(f"images of type {type(images).__name__}: pass a numpy array, a torch tensor or a list "
                         "of them.")
    if x.ndim >= 3 and x.shape[-3] != 3 and x.shape[-1] == 3:
        x = x.movedim(-1, -3)
    if x.ndim < 3 or x.shape[-3] != 3:
        raise ValueError(f"images of shape {tuple(images.shape)} have no RGB axis: pass [H, W, 3] or [3, H, W] "
                         "images (convert grey or BGRA images to 3-channel RGB first).")
    if x.ndim == 3:
        return x[None, None]
    if x.ndim == 4:
        return x[:, None]
    if x.ndim == 5 and x.shape[1] in (1, 2):
        return x
    raise ValueError(f"images of shape {tuple(images.shape)}: pass one image, a batch [B, ...] of single "
                     "frames or a batch [B, 2, ...] of frame pairs.")


def _resize_crop(image: np.ndarray, size: int) -> np.ndarray:
    """One HWC image -> size x size: PIL bilinear (antialiased) resize of the shorter side to size * 256 / 224,
    then a centre crop, as torchvision's Resize + CenterCrop on PIL images in the official evaluation."""
    from PIL import Image

    h, w = image.shape[:2]
    short = round(size * 256 / 224)
    new_w, new_h = (short, int(short * h / w)) if w <= h else (int(short * w / h), short)
    if image.dtype == np.uint8:
        out = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.BILINEAR))
    else:   # float in [0, 1]: PIL's 32-bit float mode, one channel at a time
        out = np.stack([np.asarray(Image.fromarray(np.ascontiguousarray(image[..., c], dtype=np.float32))
                                   .resize((new_w, new_h), Image.BILINEAR)) for c in range(3)], axis=-1)
    top, left = int(round((new_h - size) / 2.0)), int(round((new_w - size) / 2.0))
    return out[top:top + size, left:left + size]


def eval_resize_crop(frames: Tensor, size: int) -> Tensor:
    """[..., 3, H, W] uint8 or float frames -> [..., 3, size, size] by `_resize_crop`, frame by frame (on the CPU)."""
    flat = frames.detach().cpu().reshape(-1, *frames.shape[-3:]).movedim(1, -1).numpy()
    out = np.stack([_resize_crop(image, size) for image in flat])
    return torch.from_numpy(out).movedim(-1, 1).reshape(*frames.shape[:-2], size, size).to(frames.device)


def prepare_images(images: Any, image_size: int, prepared: bool = False) -> Tensor:
    """Images in any accepted form (module docstring) -> normalised float32 frame pairs [B, 2, 3, S, S]."""
    if isinstance(images, (list, tuple)):
        if not images:
            raise ValueError("no images given: pass at least one image.")
        return torch.cat([prepare_images(image, image_size, prepared) for image in images])
    frames = _as_frames(images)
    if frames.dtype != torch.uint8 and not frames.is_floating_point():
        raise ValueError(f"images of dtype {frames.dtype} are neither uint8 nor float.")
    if not prepared:
        if frames.is_floating_point() and frames.numel() and (frames.min() < 0 or frames.max() > 1):
            raise ValueError("float images must be in [0, 1]; pass uint8 or unnormalised floats, the model "
                             "applies the ImageNet normalisation itself.")
        frames = eval_resize_crop(frames, image_size)
    elif tuple(frames.shape[-2:]) != (image_size, image_size):
        raise ValueError(f"images are {tuple(frames.shape[-2:])} but prepared=True says they are the model's "
                         f"{image_size}x{image_size} input; leave prepared=False to resize and crop them.")
    x = preprocess(frames, image_size)
    return x.expand(-1, 2, -1, -1, -1) if x.shape[1] == 1 else x


def text_inputs(text: TextInput, batch: int, max_len: int, text_encoder: str) -> tuple[Tensor, Tensor]:
    """Narrations (one for all samples, or one per sample) or (input_ids, attention_mask) -> token tensors."""
    if isinstance(text, tuple) and len(text) == 2 and isinstance(text[0], Tensor):
        return text[0].long(), text[1].long()
    texts = [text] if isinstance(text, str) else list(text)
    if len(texts) == 1 and batch > 1:
        texts = texts * batch
    if len(texts) != batch:
        raise ValueError(f"{len(texts)} narrations for {batch} samples: pass one narration per sample, or one "
                         "for all.")
    return tokenize(texts, max_len, text_encoder)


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


def _strip_wrappers(state: dict[str, Tensor]) -> dict[str, Tensor]:
    out = {}
    for key, value in state.items():
        for prefix in _WRAPPER_PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix):]
        out[key] = value
    return out


def checkpoint_dict(model: nn.Module, include_frozen_text: bool = False, **extra: Any) -> dict[str, Any]:
    """`{"model": state_dict, "model_config": cfg.model_dump(mode="json"), **extra}` for an MPI model of either
    arch (or its DDP wrapper).

    The frozen text model is left out unless `include_frozen_text` (it is reloaded from the config).
    """
    raw = getattr(model, "module", model)
    cfg = getattr(raw, "cfg", None)
    if not isinstance(cfg, ModelConfig):
        raise ValueError("checkpoint_dict needs an MPI model (with a `cfg: ModelConfig`), or its DDP wrapper.")
    state = _strip_wrappers(model.state_dict())
    if not include_frozen_text:
        state = {k: v for k, v in state.items() if not k.startswith(raw.frozen_text_prefix)}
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
    try:
        missing, unexpected = module.load_state_dict(state, strict=False)
    except RuntimeError as err:   # shapes differ: keep one line, "size mismatch for NAME: ..."
        line = str(err).strip().splitlines()[-1].strip()
        raise ValueError(f"checkpoint does not match the model built from its config: {line}") from err
    missing = [k for k in missing if not k.startswith(frozen_prefix)]
    if missing or unexpected:
        raise ValueError(f"checkpoint does not match the model built from its config: missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}; was it written by another version of mpi_data.model?")


def load_encoder(checkpoint_path: str | Path, with_text: bool = False, device: str | torch.device = "cpu",
                 text_encoder: str | None = None) -> nn.Module:
    """The frozen encoder of a checkpoint, in eval mode with gradients off; see the module docstring.

    `checkpoint_path` is one of ours (a training checkpoint: an `Encoder`, or for arch "official" the whole
    `OfficialMPI`) or a released official folder (`official_ckpt`). `text_encoder` overrides the text encoder the
    checkpoint names (e.g. the local DistilBERT folder of a released checkpoint).
    """
    from .official_ckpt import load_official_model, read_any_checkpoint

    cfg, state, _ = read_any_checkpoint(checkpoint_path, text_encoder)
    if cfg.arch == "official":
        encoder = load_official_model(cfg, state, with_text)
    else:
        encoder = Encoder(cfg, with_text=with_text)
        prefix = "encoder."
        state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        if not with_text:
            state = {k: v for k, v in state.items() if not k.startswith("text.")}
        load_into(encoder, state, FROZEN_TEXT_PREFIX[len(prefix):])
    encoder.requires_grad_(False)
    return encoder.to(device).eval()
