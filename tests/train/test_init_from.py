"""`train(init_from=...)` / `mpi-data train --init-from`: a new run starts from the weights of a released official
folder or of one of our checkpoints, and refuses weights of another architecture."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from mpi_data.train.config import TrainConfig
from mpi_data.train.loop import train
from tests.model.official_data import DATA, FIXTURE, write_released_folder


def official_train_config(**overrides) -> TrainConfig:
    """The fixture's shrunk official model (encoder 2 x 192, decoder 2 x 96) on 224 px frames, one step of 2."""
    fields = dict(preset="small", base_lr=0.01, min_lr=0.0, warmup_epochs=0, effective_batch=2, max_steps=1,
                  num_workers=0, log_every=1, checkpoint_every=100, device="cpu")
    model = dict(arch="official", encoder_width=192, encoder_depth=2, decoder_width=96, decoder_depth=2,
                 text_encoder=str(DATA / "distilbert"))
    return TrainConfig(**{**fields, **overrides, "model": model, "loader": {"batch_size": 2, "shuffle_buffer": 4}})


def test_a_run_starts_from_a_released_folder(toy_build, tmp_path):
    released = load_file(DATA / "model.safetensors")
    folder = write_released_folder(tmp_path, released, FIXTURE["constructor_kwargs"], "ignored: the run names it")
    result = train(official_train_config(), toy_build, tmp_path / "run", init_from=folder)
    assert result.step == 1
    trained = result.model.state_dict()
    moved = [k for k, v in released.items() if not torch.equal(trained[k], v)]
    # one small AdamW step from the released weights: the trainable ones moved a little, the frozen ones not at all
    assert "encoder_blocks.0.attn.qkv.weight" in moved and not any(k.startswith("lm.") for k in moved)
    assert "encoder_pe" not in moved and "decoder_pe" not in moved
    assert max((trained[k] - released[k]).abs().max().item() for k in moved) < 1e-3
    ckpt = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert ckpt["model_config"]["arch"] == "official" and not any(k.startswith("lm.") for k in ckpt["model"])


def test_a_run_starts_from_our_checkpoint(tiny_train, toy_build, tmp_path):
    first = train(tiny_train(max_steps=2), toy_build, tmp_path / "first")
    second = train(tiny_train(max_steps=1, base_lr=1e-9, min_lr=0.0), toy_build, tmp_path / "second",
                   init_from=first.checkpoint)
    assert second.step == 1 and second.resumed_from is None
    before, after = first.model.state_dict(), second.model.state_dict()
    assert all(torch.allclose(after[k], v, atol=1e-6) for k, v in before.items())


def test_init_from_refuses_another_architecture_and_resume(tiny_train, toy_build, tmp_path):
    folder = write_released_folder(tmp_path, load_file(DATA / "model.safetensors"), FIXTURE["constructor_kwargs"],
                                   str(DATA / "distilbert"))
    with pytest.raises(ValueError, match="architecture differs from the run's: arch='official'"):
        train(tiny_train(), toy_build, tmp_path / "run", init_from=folder)
    with pytest.raises(ValueError, match="encoder_depth=2 \\(the run has 3\\)"):
        cfg = official_train_config()
        train(cfg.model_copy(update={"model": cfg.model.model_copy(update={"encoder_depth": 3})}), toy_build,
              tmp_path / "run2", init_from=folder)
    with pytest.raises(ValueError, match="pass only one of them"):
        train(tiny_train(), toy_build, tmp_path / "run3", resume=True, init_from=folder)
