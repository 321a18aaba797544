"""Fixtures for the trainer tests: one thread, a tiny random BERT, toy builds and tiny training configs."""

from __future__ import annotations

import pytest

from mpi_data.train.config import TrainConfig
from tests.train.helpers import make_build


@pytest.fixture(scope="session")
def toy_build(tmp_path_factory):
    """48 train / 16 val toy samples at 32x32 (see tests/train/helpers.py)."""
    return make_build(tmp_path_factory.mktemp("toy") / "out", n_train=48, n_val=16, size=32)


@pytest.fixture
def tiny_train(tiny_text_encoder):
    """Factory: a TrainConfig of the tiny model at 32x32 (16 patches), batch 4, effective 8, CPU, plus overrides.

    Keyword overrides go to the top level; `model=` and `loader=` dicts extend the defaults.
    """

    def make(model: dict | None = None, loader: dict | None = None, **overrides) -> TrainConfig:
        fields = dict(preset="tiny", base_lr=0.05, min_lr=1e-5, warmup_epochs=1, effective_batch=8, max_steps=4,
                      num_workers=0, log_every=1, checkpoint_every=100, device="cpu")
        return TrainConfig(**{**fields, **overrides,
                              "model": {"image_size": 32, "patch_size": 8, "text_encoder": tiny_text_encoder,
                                        **(model or {})},
                              "loader": {"batch_size": 4, "shuffle_buffer": 16, **(loader or {})}})

    return make
