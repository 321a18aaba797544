"""Held-out losses of a trained MPI, each next to the baseline a model that learnt nothing would score.

On a split the model was not trained on (val), with the training loader settings (same p, det_target, caption
source; no shuffle, full batches only) and the model in eval mode:

- L_det against the best constant box: one (cx, cy, w, h) for every sample, fitted by gradient descent to minimise
  L1 + (1 - GIoU) on the split itself. No constant does better, so a model that ignores its inputs cannot either.
- L_con against chance: ln(batch size), the InfoNCE of embeddings that carry nothing about each other.
- L_pred against the seen frame: the normalised patches of the seen input frame offered as the prediction of the
  unseen target frame (what a model that only copies its input would score).

A term the model's ablation switches off is None, with its baseline.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from mpi_data.loader.config import LoaderConfig

from mpi_data.loader.dataset import TripletLoader, TripletStream
from mpi_data.model.losses import detection_loss, normalize_patches, patch_mse, patchify
from mpi_data.train.config import TrainError


@dataclass(frozen=True)
class HeldOut:
    """Mean held-out losses over `n` samples in full batches of `batch_size`, with their baselines."""

    split: str
    n: int
    batch_size: int
    loss_pred: float | None
    seen_frame_pred: float | None
    loss_det: float | None
    constant_box_det: float | None
    loss_con: float | None
    chance_con: float | None

    def to_json(self) -> dict:
        return asdict(self)


def best_constant_box(targets: Tensor, steps: int = 400) -> tuple[Tensor, float]:
    """The single (cx, cy, w, h) minimising the mean L1 + (1 - GIoU) to `targets` [N, 4], and that loss."""
    box = targets.double().mean(0).clone().requires_grad_(True)
    optimizer = torch.optim.Adam([box], lr=0.01)
    with torch.no_grad():
        best = (box.detach().clone(), float(detection_loss(box.expand_as(targets), targets.double())))
    for _ in range(steps):
        optimizer.zero_grad()
        loss = detection_loss(box.expand_as(targets), targets.double())
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            box.clamp_(1e-3, 1.0)
            value = float(detection_loss(box.expand_as(targets), targets.double()))
        if value < best[1]:
            best = (box.detach().clone(), value)
    return best


def seen_frame_loss(model: nn.Module, batch: dict[str, Tensor]) -> Tensor:
    """L_pred of predicting the target frame by the seen input frame (both in the model's normalised-patch space)."""
    p = model.cfg.patch_size
    seen = normalize_patches(patchify(model.preprocess(batch["inputs"][:, 1]), p))
    return patch_mse(seen, patchify(model.preprocess(batch["target"]), p))


def held_out_losses(model: nn.Module, shards: Path, split: str, loader: LoaderConfig, tokenizer: Callable | None = None
                    ) -> HeldOut:
    """Mean losses of `model` on `split` of the build `shards` and their baselines; see the module docstring."""
    cfg = loader.model_copy(update={"shuffle_buffer": 1, "drop_last": True})
    stream = TripletStream(shards, split, cfg, tokenizer if model.cfg.language else None)
    sums: dict[str, float] = {}
    boxes, n = [], 0
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for batch in TripletLoader(stream, num_workers=0):
                out = model(batch)
                b = len(batch["sample_id"])
                n += b
                for key in ("loss_pred", "loss_det", "loss_con"):
                    if key in out:
                        sums[key] = sums.get(key, 0.0) + float(out[key]) * b
                if "loss_pred" in out:
                    sums["seen"] = sums.get("seen", 0.0) + float(seen_frame_loss(model, batch)) * b
                if "loss_det" in out:
                    boxes.append(batch["box"].float())
    finally:
        model.train(was_training)
    if n == 0:
        raise TrainError(f"split {split!r} of {shards} has no full batch of {cfg.batch_size}: nothing to score")

    def mean(key: str) -> float | None:
        return sums[key] / n if key in sums else None

    constant = best_constant_box(torch.cat(boxes))[1] if boxes else None
    return HeldOut(split, n, cfg.batch_size, mean("loss_pred"), mean("seen"), mean("loss_det"), constant,
                   mean("loss_con"), math.log(cfg.batch_size) if "loss_con" in sums else None)
