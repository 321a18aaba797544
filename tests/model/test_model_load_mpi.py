"""`mpi_data.load_mpi` against the official code's `load_mpi(...).get_representations(...)` on the official-code
fixture (data/official_mpi/README.md): same layout and values for both `with_lang_tokens`, the official freeze
behaviour, our checkpoints, and the example of docs/porting.md run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from mpi_data import load_mpi
from mpi_data.model import build_model, save_checkpoint
from mpi_data.model.checkpoint import CheckpointError
from tests.model.official_data import (
    DATA,
    FIXTURE,
    TOKENS_ATOL,
    feature_inputs,
    official_representations,
    write_released_folder,
)

PORTING = Path(__file__).parents[2] / "docs" / "porting.md"
CAPTIONS = FIXTURE["feature_captions"]     # ["turn on the knob", "open the microwave"]


@pytest.fixture(scope="module")
def released(tmp_path_factory) -> Path:
    return write_released_folder(tmp_path_factory.mktemp("ckpt"), load_file(DATA / "model.safetensors"),
                                 FIXTURE["constructor_kwargs"], str(DATA / "distilbert"))


@pytest.fixture(scope="module")
def model(released):
    return load_mpi(released, "cpu", freeze=True)


@pytest.fixture(scope="module")
def expected() -> torch.Tensor:
    return official_representations(load_file(DATA / "outputs.safetensors"))


def close(ours: torch.Tensor, theirs: torch.Tensor) -> None:
    torch.testing.assert_close(ours.double(), theirs.double(), rtol=0, atol=TOKENS_ATOL)


def test_get_representations_is_the_official_output_in_both_layouts(model, expected):
    imgs = feature_inputs()
    with torch.no_grad():
        rep = model.get_representations(imgs, CAPTIONS, with_lang_tokens=True)
        rep_nl = model.get_representations(imgs, None, with_lang_tokens=False)
    D = model.cfg.encoder_width
    assert rep.shape == (2, 218, D) and rep_nl.shape == (2, 197, D)
    close(rep, expected)
    close(rep_nl, expected[:, :197])
    with torch.no_grad():
        # the official defaults: with_lang_tokens=True, and language=None gives the visual layout whatever it says
        assert torch.equal(model.get_representations(imgs, tuple(CAPTIONS)), rep)
        assert torch.equal(model.get_representations(imgs), rep_nl)
        assert torch.equal(model.get_representations(imgs, CAPTIONS, with_lang_tokens=False), rep_nl)
        # one caption for every sample is tiled, as the official code does: both get caption 1's language tokens
        tiled = model.get_representations(imgs, CAPTIONS[1:], with_lang_tokens=True)
    close(tiled[:, 197:], expected[1:, 197:].expand(2, -1, -1))
    close(tiled[:, :197], expected[:, :197])


def test_freeze_as_the_official_loader(released, model):
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    trainable = load_mpi(released, torch.device("cpu"), freeze=False)
    assert not trainable.training                       # the official loader returns eval mode either way
    grads = {name for name, p in trainable.named_parameters() if p.requires_grad}
    assert "encoder_blocks.0.attn.qkv.weight" in grads and "lang2encoder.weight" in grads
    assert not any(name.startswith("lm.") for name in grads) and "encoder_pe" not in grads
    rep = trainable.get_representations(feature_inputs()[:1], CAPTIONS[:1])
    rep[:, 196].sum().backward()
    assert trainable.encoder_blocks[0].attn.qkv.weight.grad.abs().sum() > 0


def test_our_checkpoints_and_a_local_text_encoder(model, released, tmp_path, tiny_cfg, expected):
    path = save_checkpoint(tmp_path / "last.pt", model, include_frozen_text=True)     # ours, arch "official"
    with torch.no_grad():
        close(load_mpi(path, "cpu").get_representations(feature_inputs(), CAPTIONS), expected)
    # a released folder naming a language model that is not in the local cache: `text_encoder` points at a folder
    hub = write_released_folder(tmp_path, load_file(DATA / "model.safetensors"), FIXTURE["constructor_kwargs"],
                                "no-such-org/distilbert-not-cached", name="hub")
    with pytest.raises(ValueError, match="no-such-org/distilbert-not-cached"):
        load_mpi(hub, "cpu")
    with torch.no_grad():
        rep = load_mpi(hub, "cpu", text_encoder=str(DATA / "distilbert")).get_representations(feature_inputs(),
                                                                                                CAPTIONS)
    close(rep, expected)
    paper = save_checkpoint(tmp_path / "paper.pt", build_model(tiny_cfg()))
    with pytest.raises(CheckpointError, match=r"arch 'paper'.*load_encoder") as err:
        load_mpi(paper, "cpu")
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(("index", "language", "message"), [
    ((slice(None), 0), None, r"\[B, 2, 3, 224, 224\]"),
    ((slice(None), slice(None), slice(None), slice(0, 64)), None, r"\[B, 2, 3, 224, 224\]"),
    ((), "turn on the knob", "list or tuple of strings"),
    ((), ["a", "b", "c"], "3 narrations for 2 samples"),
])
def test_inputs_the_official_code_does_not_take_are_refused_in_one_line(model, index, language, message):
    with pytest.raises(ValueError, match=message) as err:
        model.get_representations(feature_inputs()[index], language)
    assert "\n" not in str(err.value)


def test_unnormalised_images_are_refused_with_the_fix(model):
    with pytest.raises(ValueError, match="normalised.*load_encoder") as err:
        model.get_representations(torch.zeros(1, 2, 3, 224, 224, dtype=torch.uint8))
    assert "\n" not in str(err.value)


def test_the_porting_example_runs_on_the_fixture(released, expected, tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", PORTING.read_text(), flags=re.S)
    example = next(b for b in blocks if "load_mpi(" in b)
    frame = load_file(DATA / "preprocess.safetensors")["franka_asset_rgb_uint8"].numpy()   # behind feat_imgs[0]
    Image.fromarray(frame).save(tmp_path / "frame.png")
    for placeholder in ('"checkpoints/mpi-small"', '"frame.png"'):
        assert placeholder in example, placeholder
    code = example.replace('"checkpoints/mpi-small"', repr(str(released))).replace('"frame.png"',
                                                                                  repr(str(tmp_path / "frame.png")))
    scope: dict = {}
    exec(compile(code, str(PORTING), "exec"), scope)
    # sample 0 of the fixture is this frame twice with the caption "turn on the knob"
    close(scope["rep"], expected[:1])
    close(scope["rep_nl"], expected[:1, :197])
    close(scope["agg"], expected[:1, 196])
