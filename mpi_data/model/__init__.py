"""MPI model ("Learning Manipulation by Predicting Interaction", RSS 2024), one module per component.

config      ModelConfig and the mpi_tiny / mpi_small / mpi_base presets
encoder     ViT over the two input frames (sin-cos positions + slot embeddings)
text        frozen transformers text encoder + projection; `tokenize`
causality   deformable-attention fusion v = Norm(v0 + DeformAttn(v0, v1)), or dual-frame
aggregator  MAP token aggregator (shared weights, one latent per modality)
decoders    prediction/detection transformer, pixel and box heads, MLP decoder ablation
losses      patch-normalised MSE, L1 + GIoU, InfoNCE
build       MPI: forward(batch) -> losses and predictions; configure_optimizer
features    Encoder for downstream use, load_encoder, checkpoint helpers
"""

from .build import MPI
from .config import ModelConfig, mpi_base, mpi_small, mpi_tiny
from .features import Encoder, load_encoder, save_checkpoint

__all__ = ["MPI", "Encoder", "ModelConfig", "load_encoder", "mpi_base", "mpi_small", "mpi_tiny", "save_checkpoint"]
