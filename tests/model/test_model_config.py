import pydantic
import pytest

from mpi_data.model import ModelConfig, mpi_base, mpi_small, mpi_tiny
from mpi_data.model.config import BUNDLED_TEXT_ENCODER


def test_presets_set_paper_dimensions():
    small, base = mpi_small(), mpi_base()
    assert (small.encoder_depth, small.encoder_width, small.encoder_heads) == (12, 384, 6)
    assert (small.decoder_depth, small.decoder_width, small.decoder_heads) == (6, 192, 6)
    assert (base.encoder_depth, base.encoder_width, base.encoder_heads) == (12, 768, 12)
    assert (base.decoder_depth, base.decoder_width, base.decoder_heads) == (8, 512, 16)
    for cfg in (small, base, mpi_tiny()):
        assert cfg.num_patches == 196 and cfg.patch_size == 16 and cfg.text_max_len == 20
        assert cfg.temperature_init == pytest.approx(1 / 0.07)
    assert small.proj_dim == base.proj_dim == 128
    assert mpi_tiny(image_size=64).num_patches == 16


def test_config_is_frozen_json_round_trips_and_text_default_is_lazy():
    cfg = mpi_small(causality="dual-frame", decoder="prediction", language=False)
    assert ModelConfig.model_validate(cfg.model_dump(mode="json")) == cfg
    assert cfg.text_encoder == BUNDLED_TEXT_ENCODER        # a name, resolved to a folder only when loading
    with pytest.raises(pydantic.ValidationError):
        cfg.encoder_width = 10


@pytest.mark.parametrize("bad, message", [({"image_size": 225}, "multiple of patch_size"),
                                          ({"encoder_heads": 5}, "divisible by encoder_heads"),
                                          ({"decoder_heads": 5}, "divisible by decoder_heads"),
                                          ({"decoder": "mlp"}, "decoder"), ({"causality": "cross"}, "causality"),
                                          ({"encoder_depth": 0}, "encoder_depth"), ({"typo_field": 1}, "typo")])
def test_invalid_configs_are_rejected(bad, message):
    with pytest.raises(pydantic.ValidationError, match=message):
        mpi_small(**bad)


def test_every_field_is_described():
    assert all(field.description for field in ModelConfig.model_fields.values())
