"""MPI model ("Learning Manipulation by Predicting Interaction", RSS 2024), one module per component.

Leaves (import only each other's leaves, never anything above):
config      ModelConfig (arch "paper" or "official"), the mpi_tiny / mpi_small / mpi_base presets, frozen-text prefixes
preprocess  images and text into model inputs (the training path and the official evaluation resize and crop)
checkpoint  one reader for every checkpoint (ours, released official folders, --init-from), and our writer
optim       AdamW with the decay groups both architectures use
encoder     ViT over the two input frames (sin-cos positions + slot embeddings)
text        frozen transformers text encoder + projection; `tokenize`
causality   deformable-attention fusion v = Norm(v0 + DeformAttn(v0, v1)), or dual-frame
aggregator  MAP token aggregator (shared weights, one latent per modality)
decoders    prediction/detection transformer, pixel and box heads, MLP decoder ablation
losses      patch-normalised MSE, L1 + GIoU, InfoNCE

The two architectures, on the leaves:
paper       arch "paper", the paper's text: Encoder (what downstream keeps) and PaperMPI
official    arch "official", the official code's network (the released weights' state_dict keys): OfficialMPI

On top:
api         build_model (either arch), load_model, load_encoder (the frozen encoder of any checkpoint), load_mpi
            (the official code's loader and get_representations, for code written for it)
"""

from .api import build_model, load_encoder, load_model, load_mpi
from .checkpoint import save_checkpoint
from .config import ModelConfig, mpi_base, mpi_small, mpi_tiny
from .official import OfficialMPI
from .paper import Encoder, PaperMPI

__all__ = ["Encoder", "ModelConfig", "OfficialMPI", "PaperMPI", "build_model", "load_encoder", "load_model",
           "load_mpi", "mpi_base", "mpi_small", "mpi_tiny", "save_checkpoint"]
