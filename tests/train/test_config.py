"""TrainConfig: recipes, presets, cross-field checks, and what each ablation flag changes."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from mpi_data.train.ablate import load_grid
from mpi_data.train.config import ABLATIONS, TrainConfig, apply_ablation, load_train_config

PIPELINES = Path(__file__).resolve().parents[2] / "pipelines"


def test_reference_recipes_hold_the_paper_hyper_parameters():
    small = load_train_config(PIPELINES / "mpi-small.toml")
    base = load_train_config(PIPELINES / "mpi-base.toml")
    for cfg in (small, base):
        assert (cfg.base_lr, cfg.min_lr, cfg.betas, cfg.weight_decay) == (1.5e-4, 1.5e-6, (0.9, 0.95), 0.05)
        assert (cfg.warmup_epochs, cfg.effective_batch, cfg.loader.batch_size, cfg.seed) == (10, 1024, 64, 21)
        assert cfg.peak_lr == pytest.approx(6e-4)
        assert cfg.model.num_patches == 196 and cfg.loader.image_size == 224 and cfg.max_steps is None
        assert cfg.accumulation_steps(8) == 2 and cfg.accumulation_steps(16) == 1
    assert (small.model.encoder_width, small.model.encoder_depth, small.model.encoder_heads) == (384, 12, 6)
    assert (small.model.decoder_width, small.model.decoder_depth, small.model.decoder_heads) == (192, 6, 6)
    assert (base.model.encoder_width, base.model.decoder_width, base.model.decoder_depth) == (768, 512, 8)
    assert (small.epochs, base.epochs) == (200, 400)


def test_tiny_recipe_is_a_short_cpu_run():
    cfg = load_train_config(PIPELINES / "mpi-tiny.toml")
    assert cfg.preset == "tiny" and cfg.device == "cpu" and cfg.max_steps <= 60
    assert cfg.model.encoder_width == 64 and cfg.loader.image_size == cfg.model.image_size == 64


def test_ablation_grid_applies_to_its_base():
    grid = load_grid(PIPELINES / "ablations.toml")
    base = load_train_config(PIPELINES / grid.base, grid.overrides)
    names = [r.name for r in grid.runs]
    assert len(names) == len(set(names)) >= 10
    for run in grid.runs:
        apply_ablation(base, **run.flags)
    flags = {k for r in grid.runs for k in r.flags}
    assert flags == set(ABLATIONS)


def test_defaults_follow_the_model_and_the_seed():
    cfg = TrainConfig(preset="tiny", seed=5, model={"image_size": 64, "patch_size": 8, "text_max_len": 12})
    assert cfg.model.encoder_width == 64  # the preset's
    assert (cfg.loader.image_size, cfg.loader.text_max_len, cfg.loader.seed, cfg.loader.drop_last) == (64, 12, 5, True)
    assert TrainConfig.model_validate(cfg.model_dump(mode="json")) == cfg
    with pytest.raises(ValidationError):
        cfg.epochs = 3


def test_every_field_is_described_and_bounded_where_numeric():
    for name, info in TrainConfig.model_fields.items():
        assert info.description, name
    numeric = [n for n, f in TrainConfig.model_fields.items() if f.annotation in (int, float, int | None, float | None)]
    for name in numeric:
        meta = TrainConfig.model_fields[name].metadata
        assert any(hasattr(m, "ge") or hasattr(m, "gt") for m in meta), name


@pytest.mark.parametrize("fields, message", [
    ({"preset": "huge"}, "not a model preset"),
    ({"model": {"image_size": 64}, "loader": {"image_size": 32}}, "loader.image_size"),
    ({"effective_batch": 100, "loader": {"batch_size": 64}}, "not a multiple of loader.batch_size"),
    ({"min_lr": 1e-2}, "above the peak lr"),
    ({"betas": (0.9, 1.0)}, "betas"),
    ({"epochs": 0}, "greater than or equal to 1"),
])
def test_invalid_configs_name_the_field(fields, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**fields)


def test_accumulation_needs_divisibility_by_world_size():
    cfg = TrainConfig(preset="tiny", effective_batch=64, loader={"batch_size": 16})
    assert cfg.accumulation_steps(2) == 2
    with pytest.raises(ValueError, match=r"not divisible by batch_size x world size = 16 x 3"):
        cfg.accumulation_steps(3)


@pytest.mark.parametrize("flag, value, path, expected", [
    ("p", 0.25, "loader.p", 0.25),
    ("p", 1.0, "loader.p", 1.0),
    ("frames", "sequential", "frames", "sequential"),
    ("decoder", "none", "model.decoder", "none"),
    ("decoder", "prediction", "model.decoder", "prediction"),
    ("decoder", "detection", "model.decoder", "detection"),
    ("causality", "dual-frame", "model.causality", "dual-frame"),
    ("language", "off", "model.language", False),
    ("language", False, "model.language", False),
    ("det_target", "seen", "loader.det_target", "seen"),
    ("data_fraction", 0.25, "loader.data_fraction", 0.25),
    ("caption_source", "auto", "loader.caption_source", "auto"),
])
def test_each_ablation_flag_changes_its_field_and_nothing_else(flag, value, path, expected):
    base = TrainConfig(preset="tiny", loader={"p": 0.0} if flag == "frames" else {})  # sequential needs p = 0
    cfg = apply_ablation(base, **{flag: value})
    get = lambda c: getattr(getattr(c, path.split(".")[0]), path.split(".")[1]) if "." in path else getattr(c, path)
    assert get(cfg) == expected != get(base)
    changed = {k for k, v in cfg.model_dump().items() if v != base.model_dump()[k]}
    assert changed == {path.split(".")[0]}
    section = path.split(".")[0]
    if section in ("model", "loader"):
        inner = {k for k, v in getattr(cfg, section).model_dump().items()
                 if v != getattr(base, section).model_dump()[k]}
        assert inner == {path.split(".")[1]}


def test_ablation_flags_reject_unknown_names_and_values():
    cfg = TrainConfig(preset="tiny")
    with pytest.raises(ValueError, match="unknown ablation flag"):
        apply_ablation(cfg, masking=0.75)
    with pytest.raises(ValueError, match="language"):
        apply_ablation(cfg, language="maybe")
    with pytest.raises(ValueError):
        apply_ablation(cfg, p=1.5)
    with pytest.raises(ValueError):
        apply_ablation(cfg, decoder="mlp")
    assert apply_ablation(cfg, p=None, decoder=None) == cfg


def test_load_train_config_overrides(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text('preset = "tiny"\nmax_steps = 7\n[model]\nimage_size = 64\npatch_size = 8\n'
                      '[loader]\nbatch_size = 8\n')
    cfg = load_train_config(recipe, {"max_steps": None, "loader.batch_size": 4, "effective_batch": 8,
                                     "p": 1.0, "language": "off", "model": {"decoder_depth": 2, "causality": None}})
    assert (cfg.max_steps, cfg.loader.batch_size, cfg.loader.p, cfg.model.language) == (7, 4, 1.0, False)
    assert cfg.model.decoder_depth == 2 and cfg.model.causality == "deformable" and cfg.model.image_size == 64
    recipe.write_text('preset = "tiny"\nlearning_rate = 1\n')
    with pytest.raises(ValueError, match=r"(?s)r\.toml.*learning_rate"):
        load_train_config(recipe)


def test_sequential_frames_need_p_0():
    with pytest.raises(ValueError, match="set p = 0"):
        apply_ablation(TrainConfig(preset="tiny"), frames="sequential")
