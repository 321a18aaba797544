"""The optimizer both architectures train with."""

from __future__ import annotations

import inspect
import logging

import torch
from torch import nn

logger = logging.getLogger(__name__)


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
