"""mpi-data: Ego4D hand-object-interaction keyframe triplets for MPI pre-training."""

__version__ = "0.1.0"


def __getattr__(name: str):
    # `mpi_data.load_encoder(checkpoint)`, `mpi_data.load_mpi(folder, device)` (the official code's loader) without
    # importing torch when the package is imported
    if name in ("load_encoder", "load_mpi"):
        import mpi_data.model

        return getattr(mpi_data.model, name)
    raise AttributeError(f"module 'mpi_data' has no attribute {name!r}")
