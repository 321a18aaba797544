"""Fixtures for the model tests: a tiny random BERT with the bundled tokenizer, tiny configs, random batches."""

from __future__ import annotations

import pytest
import torch

from mpi_data.model import mpi_tiny
from mpi_data.model.config import ModelConfig
from mpi_data.model.text import tokenize

NARRATIONS = ["opens the drawer", "picks up the knife from the table", "cuts the onion", "closes the lid of the pot"]


@pytest.fixture
def tiny_cfg(tiny_text_encoder):
    """Factory: mpi_tiny at 64x64 (16 patches per frame) with the tiny text model, plus overrides."""

    def make(**overrides) -> ModelConfig:
        return mpi_tiny(**{"image_size": 64, "text_encoder": tiny_text_encoder, **overrides})

    return make


def _make_batch(cfg: ModelConfig, batch_size: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch following the loader contract, with both seen slots present."""
    g = torch.Generator().manual_seed(seed)
    size = cfg.image_size
    seen = torch.tensor([1, 2] * (batch_size // 2) + [1] * (batch_size % 2))
    centre = torch.rand(batch_size, 2, generator=g) * 0.5 + 0.25
    wh = torch.rand(batch_size, 2, generator=g) * 0.3 + 0.1
    ids, mask = tokenize([NARRATIONS[i % len(NARRATIONS)] for i in range(batch_size)], cfg.text_max_len,
                         cfg.text_encoder)
    return {
        "inputs": torch.randint(0, 256, (batch_size, 2, 3, size, size), dtype=torch.uint8, generator=g),
        "seen_slot": seen,
        "target": torch.randint(0, 256, (batch_size, 3, size, size), dtype=torch.uint8, generator=g),
        "target_slot": 3 - seen,
        "box": torch.cat([centre, wh], dim=1),
        "input_ids": ids,
        "attention_mask": mask,
    }


@pytest.fixture
def make_batch():
    """Factory: make_batch(cfg, batch_size=4, seed=0) -> a random batch for `cfg`."""
    return _make_batch
