import pytest
import torch

from mpi_data.model.config import BUNDLED_TEXT_ENCODER
from mpi_data.model.text import TextEncoder, resolve_text_encoder, tokenize


def test_tokenize_pads_to_max_len(tiny_text_encoder):
    ids, mask = tokenize(["opens the drawer", "a " * 50], max_len=20, text_encoder=tiny_text_encoder)
    assert ids.shape == mask.shape == (2, 20) and ids.dtype == mask.dtype == torch.long
    assert mask[0].sum() < 20 and mask[0, 0] == 1 and mask[0, -1] == 0
    assert mask[1].sum() == 20                                     # truncated to max_len
    with pytest.raises(ValueError, match="list of strings"):
        tokenize("opens the drawer")


def test_text_encoder_frozen_eval_and_no_grad(tiny_text_encoder):
    text = TextEncoder(tiny_text_encoder, width=24)
    assert not any(p.requires_grad for p in text.model.parameters())
    text.train()
    assert text.training and not text.model.training
    assert not any(m.training for m in text.model.modules())
    ids, mask = tokenize(["cuts the onion", "opens the drawer"], 20, tiny_text_encoder)
    out = text(ids, mask)
    assert out.shape == (2, 20, 24)
    out.sum().backward()
    assert text.proj.weight.grad is not None
    assert all(p.grad is None for p in text.model.parameters())
    # dropout is off: two training-mode calls agree
    torch.testing.assert_close(text(ids, mask), out)


def test_bundled_minilm_loads_offline():
    assert resolve_text_encoder(BUNDLED_TEXT_ENCODER).endswith("model")
    text = TextEncoder(BUNDLED_TEXT_ENCODER, width=16)
    assert text.hidden_size == 384
    ids, mask = tokenize(["picks up the knife"], 20)
    assert text(ids, mask).shape == (1, 20, 16)


def test_missing_text_encoder_names_the_fix(tmp_path):
    with pytest.raises(ValueError, match="local folder"):
        TextEncoder(str(tmp_path / "nowhere"), width=8)


def test_loading_draws_no_progress_bar_and_leaves_the_setting_as_it_was(capfd):
    from transformers.utils import logging as hf_logging

    assert hf_logging.is_progress_bar_enabled()
    TextEncoder(BUNDLED_TEXT_ENCODER, width=16)
    assert "Loading weights" not in capfd.readouterr().err
    assert hf_logging.is_progress_bar_enabled()
