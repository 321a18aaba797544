"""mpi-data: Ego4D hand-object-interaction keyframe triplets for MPI pre-training."""

__version__ = "0.1.0"


def __getattr__(name: str):
    # `mpi_data.load_encoder(checkpoint)` without importing torch when the package is imported
    if name == "load_encoder":
        from mpi_data.model import load_encoder

        return load_encoder
    raise AttributeError(f"module 'mpi_data' has no attribute {name!r}")
