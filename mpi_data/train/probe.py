"""The where-to-interact probe: how well a frozen encoder's features locate the object about to be manipulated.

For every sample the frozen encoder (`load_encoder(checkpoint)`) embeds the init frame alone (the single image is
duplicated into both frame slots, as the feature API does) into ṽ. A linear head, fitted in closed form by ridge
regression on the train split, maps ṽ to the trans frame's object_of_change box (normalised cx, cy, w, h, in the
same crop the loader makes). It is scored on the val split:

- mean IoU between predicted and true boxes;
- AP@0.5: with exactly one true box and one prediction per image, every prediction is either a true or a false
  positive and there is nothing to rank, so AP@0.5 is the share of predictions with IoU >= 0.5.

A build without a val split (a small demo build can have none: splits are by video) is scored on a held-out share
of the train split instead (`val_split="auto"`, chosen by a hash of sample_id): those images were seen in
pre-training, so that score flatters the encoder, and `ProbeResult.val_source` says which was used.

Next to it stands the mean-box baseline (every val image gets the train split's mean box): a probe that does not
beat it has learnt nothing about where the interaction happens. Everything here is deterministic: fixed sample
order, fixed crops, a closed-form fit, and the ridge strength chosen by k-fold cross-validation on train only.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from mpi_data.loader.config import LoaderConfig
from mpi_data.loader.dataset import TripletLoader, TripletStream
from mpi_data.model import Encoder, load_encoder
from mpi_data.model.losses import box_cxcywh_to_xyxy
from mpi_data.shards.index import read_index
from mpi_data.train.config import TrainError

logger = logging.getLogger(__name__)

RIDGE_GRID = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
HOLDOUT = 0.25
"""Share of the train split scored on when the build has no val split."""


class ProbeConfig(BaseModel):
    """How the probe reads data and fits its head."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    train_split: str = Field("train", min_length=1, max_length=200, description="split the linear head is fitted on")
    val_split: str = Field("auto", min_length=1, max_length=200, description="split the probe is scored on; 'holdout': a fixed "
                           "quarter of the train split (fitted on the rest); 'auto': val when the build has one, "
                           "else holdout")
    batch_size: int = Field(64, ge=1, le=4096, description="images per encoder forward pass")
    ridge: float | None = Field(None, gt=0, le=1e6, description="ridge strength on standardised features; "
                                "none: pick it from RIDGE_GRID by cross-validated mean IoU on the train split")
    folds: int = Field(5, ge=2, le=50, description="cross-validation folds for choosing the ridge strength")
    format: Literal["auto", "parquet", "wds"] = Field("auto", description="shard format to read")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="auto: cuda when available, else cpu")


@dataclass(frozen=True)
class ProbeResult:
    """Val-split scores of the linear probe and of the mean-box baseline."""

    mean_iou: float
    ap50: float
    baseline_mean_iou: float
    baseline_ap50: float
    n_train: int
    n_val: int
    ridge: float
    feature_dim: int
    val_source: str = "val"

    def to_json(self) -> dict:
        return asdict(self)

    def reading(self) -> str:
        """One line that says what the scores mean: does the frozen feature know where the interaction happens?"""
        gain = self.mean_iou - self.baseline_mean_iou
        ratio = self.mean_iou / self.baseline_mean_iou if self.baseline_mean_iou > 0 else float("inf")
        if gain >= 0.10 and ratio >= 2.0:
            verdict = "the frozen feature locates the object about to be manipulated"
        elif gain > 0.02:
            verdict = "a weak signal: the feature knows a little about where the interaction happens"
        else:
            verdict = "no better than the mean box: the feature holds nothing about where the interaction happens"
        return (f"reading: mean IoU {gain:+.3f} over the mean box ({ratio:.1f}x); {verdict} "
                "(the mean box is what a probe scores that learnt nothing)")


def box_iou(a: Tensor, b: Tensor) -> Tensor:
    """Element-wise IoU of paired (cx, cy, w, h) boxes [..., 4] -> [...]."""
    a, b = box_cxcywh_to_xyxy(a.double()), box_cxcywh_to_xyxy(b.double())
    wh = (torch.minimum(a[..., 2:], b[..., 2:]) - torch.maximum(a[..., :2], b[..., :2])).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    area_a = (a[..., 2] - a[..., 0]).clamp(min=0) * (a[..., 3] - a[..., 1]).clamp(min=0)
    area_b = (b[..., 2] - b[..., 0]).clamp(min=0) * (b[..., 3] - b[..., 1]).clamp(min=0)
    return inter / (area_a + area_b - inter).clamp(min=1e-12)


def scores(pred: Tensor, true: Tensor) -> tuple[float, float]:
    """(mean IoU, AP@0.5 = share of IoU >= 0.5) of one predicted box per image against its one true box."""
    iou = box_iou(pred, true)
    return float(iou.mean()), float((iou >= 0.5).double().mean())


def split_features(encoder: Encoder, shards: Path, split: str, cfg: ProbeConfig, device: torch.device
                   ) -> tuple[Tensor, Tensor, list[str]]:
    """(ṽ of each sample's init frame [N, d], the trans frame's object_of_change box [N, 4], sample ids), in a
    fixed order.

    The loader with p = 0 makes trans the seen frame, and det_target='seen' makes the box the trans frame's.
    """
    loader_cfg = LoaderConfig(batch_size=cfg.batch_size, p=0.0, det_target="seen", shuffle_buffer=1,
                              image_size=encoder.cfg.image_size, text_max_len=encoder.cfg.text_max_len, seed=0,
                              format=cfg.format, drop_last=False)
    feats, boxes, ids = [], [], []
    for batch in TripletLoader(TripletStream(shards, split, loader_cfg), num_workers=0):
        aggregate, _ = encoder.encode(batch["inputs"][:, 0].to(device), prepared=True)   # loader frames
        feats.append(aggregate.double().cpu())
        boxes.append(batch["box"].double())
        ids += batch["sample_id"]
    return torch.cat(feats), torch.cat(boxes), ids


def fit_ridge(x: Tensor, y: Tensor, ridge: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Closed-form ridge regression on standardised features: (weights, bias, feature mean, feature std).

    With fewer samples than features (a token sequence's thousands of numbers) the same weights come from the n x n
    system, (Z'Z/n + r I)^-1 Z' = Z' (ZZ'/n + r I)^-1: O(n^3) instead of O(d^3)."""
    mean, std = x.mean(0), x.std(0, unbiased=False).clamp(min=1e-8)
    z = (x - mean) / std
    y_mean = y.mean(0)
    n, d = z.shape
    if n < d:
        kernel = z @ z.T / n + ridge * torch.eye(n, dtype=z.dtype)
        weights = z.T @ torch.linalg.solve(kernel, (y - y_mean) / n)
    else:
        gram = z.T @ z / n + ridge * torch.eye(d, dtype=z.dtype)
        weights = torch.linalg.solve(gram, z.T @ (y - y_mean) / n)
    return weights, y_mean, mean, std


def predict(x: Tensor, head: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
    """Boxes from features with a fitted head, clamped to valid normalised boxes."""
    weights, bias, mean, std = head
    out = ((x - mean) / std) @ weights + bias
    return torch.cat([out[:, :2].clamp(0, 1), out[:, 2:].clamp(1e-3, 1)], dim=1)


def choose_ridge(x: Tensor, y: Tensor, folds: int) -> float:
    """The RIDGE_GRID value with the best k-fold mean IoU on (x, y); folds by sample index, ties to the larger."""
    folds = min(folds, len(x))
    fold = torch.arange(len(x)) % folds
    best, best_iou = RIDGE_GRID[-1], -1.0
    for ridge in reversed(RIDGE_GRID):
        ious = []
        for k in range(folds):
            fit, held = fold != k, fold == k
            head = fit_ridge(x[fit], y[fit], ridge)
            ious.append(box_iou(predict(x[held], head), y[held]))
        iou = float(torch.cat(ious).mean())
        if iou > best_iou + 1e-12:
            best, best_iou = ridge, iou
    return best


def build_splits(shards: Path) -> set[str]:
    """The splits that have shards in a build."""
    return {s.split for s in read_index(shards).shards if s.samples}


def in_holdout(sample_id: str, share: float = HOLDOUT) -> bool:
    digest = hashlib.sha256(f"probe-holdout:{sample_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < share


def probe(checkpoint: Path, shards: Path, cfg: ProbeConfig | None = None) -> ProbeResult:
    """Fit the where-to-interact probe on the frozen encoder of `checkpoint` and score it; see the module docstring."""
    cfg = cfg or ProbeConfig()
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise TrainError("device='cuda' but no CUDA device is visible; use device='cpu' or 'auto'")
    device = torch.device("cuda" if cfg.device != "cpu" and torch.cuda.is_available() else "cpu")
    splits = build_splits(shards)
    val_split = cfg.val_split
    if val_split == "auto":
        val_split = "val" if "val" in splits else "holdout"
    for split in dict.fromkeys((cfg.train_split, val_split)):
        if split != "holdout" and split not in splits:
            shown = ", ".join(repr(s[:40]) for s in sorted(splits)[:10]) or "none"
            raise TrainError(f"{shards} has no {split!r} split to probe on (its splits: {shown}); pass another "
                             "split, or build with one")
    encoder = load_encoder(checkpoint, device=device)
    x_train, y_train, ids = split_features(encoder, shards, cfg.train_split, cfg, device)
    if val_split == "holdout":
        held = torch.tensor([in_holdout(i) for i in ids])
        x_val, y_val = x_train[held], y_train[held]
        x_train, y_train = x_train[~held], y_train[~held]
        val_source = f"{HOLDOUT:.0%} of {cfg.train_split} held out (seen in pre-training)"
        if len(x_val) == 0:
            raise TrainError(f"the held-out share of {cfg.train_split} is empty; the build needs more samples")
    else:
        x_val, y_val, _ = split_features(encoder, shards, val_split, cfg, device)
        val_source = val_split
    if len(x_train) < 2:
        raise TrainError(f"the {cfg.train_split} split has {len(x_train)} sample(s); the probe needs at least 2")
    ridge = cfg.ridge if cfg.ridge is not None else choose_ridge(x_train, y_train, cfg.folds)
    head = fit_ridge(x_train, y_train, ridge)
    mean_iou, ap50 = scores(predict(x_val, head), y_val)
    baseline = y_train.mean(0, keepdim=True).expand_as(y_val)
    base_iou, base_ap50 = scores(baseline, y_val)
    result = ProbeResult(mean_iou, ap50, base_iou, base_ap50, len(x_train), len(x_val), ridge, x_train.shape[1],
                         val_source)
    logger.info("probe %s: mean IoU %.3f, AP@0.5 %.3f (mean box: %.3f, %.3f), ridge %g, %d train / %d scored on %s",
                checkpoint, mean_iou, ap50, base_iou, base_ap50, ridge, len(x_train), len(x_val), val_source)
    return result
