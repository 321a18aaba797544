"""Parameter counts at MPI-Small size, against the paper (components built alone: no forward at full size)."""

import torch

from mpi_data.model import mpi_base, mpi_small
from mpi_data.model.aggregator import TokenAggregator
from mpi_data.model.causality import DeformableFusion
from mpi_data.model.decoders import PredictionTransformer
from mpi_data.model.encoder import VisionTransformer
from mpi_data.model.layers import count_parameters


def test_mpi_small_component_sizes():
    cfg = mpi_small()
    with torch.device("meta"):                    # shapes only: no memory, no init cost
        vit = count_parameters(VisionTransformer(cfg))
        aggregator = count_parameters(TokenAggregator(cfg))
        fusion = count_parameters(DeformableFusion(cfg))
        decoder = count_parameters(PredictionTransformer(cfg))
    assert 21.0e6 < vit < 22.5e6                  # ViT-S/16 (timm: 22.05 M with its classifier head)
    assert 0.4e6 < aggregator < 0.6e6             # paper: ~0.5 M
    assert 0.25e6 < fusion < 0.35e6               # paper: ~0.3 M
    assert 2e6 < decoder < 8e6


def test_mpi_base_encoder_size():
    with torch.device("meta"):
        assert 85e6 < count_parameters(VisionTransformer(mpi_base())) < 87e6   # ViT-B/16: ~86 M
