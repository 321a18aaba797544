"""Losses of MPI pre-training (weights 1, 1, 1) and the patch / box helpers they need.

- L_pred = `patch_mse`: MSE between predicted patches and target patches, each target patch normalised by its own
  mean and variance (MAE's `norm_pix_loss`).
- L_det = `detection_loss`: L1 + (1 - GIoU) on normalised boxes, averaged over every supervised prediction.
- L_con = `info_nce`: symmetric InfoNCE over cosine similarities with in-batch negatives and a learnable
  temperature stored as a log (CLIP's `logit_scale`).

Boxes are (cx, cy, w, h) in [0, 1] unless `fmt="xyxy"` is given.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

BoxFormat = Literal["cxcywh", "xyxy"]
MAX_LOGIT_SCALE = 100.0


def full_precision(like: Tensor) -> torch.autocast:
    """Autocast switched off on `like`'s device, around the losses: under bf16 training (`precision = "bf16"`)
    the forward's activations are bfloat16, and the losses take them as float32 and compute in float32 (the
    official arch's float64 parts stay float64). Without autocast it changes nothing."""
    return torch.autocast(device_type=like.device.type, enabled=False)


def patchify(images: Tensor, patch_size: int) -> Tensor:
    """[B, C, H, W] -> [B, (H/p)*(W/p), p*p*C], patches in raster order, pixels in (row, column, channel) order."""
    B, C, H, W = images.shape
    p = patch_size
    x = images.reshape(B, C, H // p, p, W // p, p)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(B, (H // p) * (W // p), p * p * C)


def unpatchify(patches: Tensor, patch_size: int, channels: int = 3) -> Tensor:
    """Inverse of `patchify` for square images: [B, N, p*p*C] -> [B, C, H, W]."""
    B, N, _ = patches.shape
    g, p = math.isqrt(N), patch_size
    x = patches.reshape(B, g, g, p, p, channels)
    return x.permute(0, 5, 1, 3, 2, 4).reshape(B, channels, g * p, g * p)


def normalize_patches(patches: Tensor, eps: float = 1e-6) -> Tensor:
    """Per-patch (t - mean) / sqrt(var + eps) over the last axis, unbiased variance as in MAE."""
    mean = patches.mean(dim=-1, keepdim=True)
    var = patches.var(dim=-1, keepdim=True)
    return (patches - mean) / (var + eps) ** 0.5


def patch_mse(pred: Tensor, target_patches: Tensor, eps: float = 1e-6) -> Tensor:
    """MSE between predicted patches and per-patch normalised target patches, both [B, N, P]."""
    return F.mse_loss(pred.float(), normalize_patches(target_patches.float(), eps))


def box_cxcywh_to_xyxy(boxes: Tensor) -> Tensor:
    cx, cy, w, h = boxes.unbind(-1)
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=-1)


def box_xyxy_to_cxcywh(boxes: Tensor) -> Tensor:
    x0, y0, x1, y1 = boxes.unbind(-1)
    return torch.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], dim=-1)


def generalized_box_iou(a: Tensor, b: Tensor, fmt: BoxFormat = "cxcywh", eps: float = 1e-7) -> Tensor:
    """Element-wise GIoU of paired boxes [..., 4] -> [...], in [-1, 1] (Rezatofighi et al., 2019).

    GIoU = IoU - (|C| - |A u B|) / |C| with C the smallest box enclosing A and B.
    """
    if fmt == "cxcywh":
        a, b = box_cxcywh_to_xyxy(a), box_cxcywh_to_xyxy(b)
    elif fmt != "xyxy":
        raise ValueError(f"fmt={fmt!r} is not a box format; use 'cxcywh' or 'xyxy'.")
    area_a = (a[..., 2] - a[..., 0]).clamp(min=0) * (a[..., 3] - a[..., 1]).clamp(min=0)
    area_b = (b[..., 2] - b[..., 0]).clamp(min=0) * (b[..., 3] - b[..., 1]).clamp(min=0)
    inter_wh = (torch.minimum(a[..., 2:], b[..., 2:]) - torch.maximum(a[..., :2], b[..., :2])).clamp(min=0)
    inter = inter_wh[..., 0] * inter_wh[..., 1]
    union = area_a + area_b - inter
    iou = inter / union.clamp(min=eps)
    hull_wh = (torch.maximum(a[..., 2:], b[..., 2:]) - torch.minimum(a[..., :2], b[..., :2])).clamp(min=0)
    hull = hull_wh[..., 0] * hull_wh[..., 1]
    return iou - (hull - union) / hull.clamp(min=eps)


def box_l1(pred: Tensor, target: Tensor) -> Tensor:
    """Mean absolute error over boxes and coordinates."""
    return (pred.float() - target.float()).abs().mean()


def detection_loss(pred: Tensor, target: Tensor, fmt: BoxFormat = "cxcywh") -> Tensor:
    """L1 + (1 - GIoU), averaged over every prediction: pred [K, B, 4] (K supervised outputs) or [B, 4]."""
    target = target.float().expand_as(pred)
    giou = generalized_box_iou(pred.float(), target, fmt)
    return box_l1(pred, target) + (1 - giou).mean()


def info_nce(v: Tensor, l: Tensor, logit_scale: Tensor) -> Tensor:
    """Symmetric InfoNCE between paired embeddings v, l [B, D] with in-batch negatives.

    `logit_scale` is the log of the inverse temperature (CLIP's parameter); the scale exp(logit_scale) is clamped
    to 100. logits_ij = scale * cos(v_i, l_j); loss = (CE(logits, i) + CE(logits^T, i)) / 2.
    """
    v, l = F.normalize(v.float(), dim=-1), F.normalize(l.float(), dim=-1)
    scale = logit_scale.float().clamp(max=math.log(MAX_LOGIT_SCALE)).exp()
    logits = scale * v @ l.t()
    labels = torch.arange(v.shape[0], device=v.device)
    return (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels)) / 2
