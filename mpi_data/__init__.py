"""mpi-data: Ego4D hand-object-interaction keyframe triplets for MPI pre-training."""

__version__ = "0.1.0"
