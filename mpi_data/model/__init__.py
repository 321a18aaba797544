"""MPI model ("Learning Manipulation by Predicting Interaction", RSS 2024), one module per component.

config      ModelConfig (arch "paper" or "official") and the mpi_tiny / mpi_small / mpi_base presets

arch "paper", the paper's text:
encoder     ViT over the two input frames (sin-cos positions + slot embeddings)
text        frozen transformers text encoder + projection; `tokenize`
causality   deformable-attention fusion v = Norm(v0 + DeformAttn(v0, v1)), or dual-frame
aggregator  MAP token aggregator (shared weights, one latent per modality)
decoders    prediction/detection transformer, pixel and box heads, MLP decoder ablation
losses      patch-normalised MSE, L1 + GIoU, InfoNCE
build       MPI: forward(batch) -> losses and predictions; configure_optimizer; build_model for either arch

arch "official", the official code's network (the released weights' state_dict keys):
official       OfficialMPI, module for module, with its features, pre-training forward and losses
official_ckpt  released checkpoint folders, told apart from ours by content; --init-from weights

features    the feature API (any image form, official evaluation preprocessing), Encoder, load_encoder, checkpoints
"""

from .build import MPI, build_model
from .config import ModelConfig, mpi_base, mpi_small, mpi_tiny
from .features import Encoder, load_encoder, save_checkpoint

__all__ = ["MPI", "Encoder", "build_model", "ModelConfig", "load_encoder", "mpi_base", "mpi_small", "mpi_tiny", "save_checkpoint"]
