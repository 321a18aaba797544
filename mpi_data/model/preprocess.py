"""Images and text into model inputs, one way for training, the feature API and either architecture.

`preprocess` is the training path (uint8 or [0, 1] floats of the model's size -> ImageNet-normalised float32).
`prepare_images` takes images in any form the feature API accepts (one image, a batch, pairs, a list of any sizes;
numpy or torch; HWC or CHW) and, unless `prepared`, applies the official evaluation preprocessing first
(`eval_resize_crop`: shorter side to S * 256 / 224 with PIL's antialiased bilinear resize, centre crop S x S).
`text_inputs` turns narrations or ready token tensors into (input_ids, attention_mask).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .text import tokenize

TextInput = Sequence[str] | str | tuple[Tensor, Tensor] | None

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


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


def as_frames(images: Any) -> Tensor:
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


def resize_crop(image: np.ndarray, size: int) -> np.ndarray:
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


def evalresize_crop(frames: Tensor, size: int) -> Tensor:
    """[..., 3, H, W] uint8 or float frames -> [..., 3, size, size] by `resize_crop`, frame by frame (on the CPU)."""
    flat = frames.detach().cpu().reshape(-1, *frames.shape[-3:]).movedim(1, -1).numpy()
    out = np.stack([resize_crop(image, size) for image in flat])
    return torch.from_numpy(out).movedim(-1, 1).reshape(*frames.shape[:-2], size, size).to(frames.device)


def prepare_images(images: Any, image_size: int, prepared: bool = False) -> Tensor:
    """Images in any accepted form (module docstring) -> normalised float32 frame pairs [B, 2, 3, S, S]."""
    if isinstance(images, (list, tuple)):
        if not images:
            raise ValueError("no images given: pass at least one image.")
        return torch.cat([prepare_images(image, image_size, prepared) for image in images])
    frames = as_frames(images)
    if frames.dtype != torch.uint8 and not frames.is_floating_point():
        raise ValueError(f"images of dtype {frames.dtype} are neither uint8 nor float.")
    if not prepared:
        if frames.is_floating_point() and frames.numel() and (frames.min() < 0 or frames.max() > 1):
            raise ValueError("float images must be in [0, 1]; pass uint8 or unnormalised floats, the model "
                             "applies the ImageNet normalisation itself.")
        frames = evalresize_crop(frames, image_size)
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
