"""Reading a checkpoint file without trusting it: one function every reader (probe, resume, load_encoder) calls.

`load_checkpoint(path)` loads with `torch.load(weights_only=True)` (no code runs from the file) and returns the dict;
a file that is missing, a folder, not a torch file, damaged, or not a dict of our entries is a `CheckpointError` with
one line naming the file and the reason, never a traceback from deep inside the unpickler. Which entries a caller
needs (a training checkpoint's optimizer and loader state, a model's weights) it checks itself.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any


class CheckpointError(ValueError):
    """A file that is not a checkpoint this project can read."""


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint at `path` as a dict, loaded onto the CPU with weights_only=True; `CheckpointError` otherwise."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: {'is a folder' if path.is_dir() else 'not found'}; pass a checkpoint file "
                              "(RUN/last.pt)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # torch's message is a page about weights_only; what it means for this file:
        raise CheckpointError(
            f"{path} is not a checkpoint torch can load safely (not a torch file of tensors and plain containers)"
        ) from None
    except Exception as e:  # noqa: BLE001 - whatever torch says, the file is not a checkpoint we can read
        first = (str(e).strip().splitlines() or [""])[0][:160]
        raise CheckpointError(f"{path} is not a checkpoint torch can load safely ({type(e).__name__}: {first})"
                              ) from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path} holds a {type(ckpt).__name__}, not a checkpoint dict")
    return ckpt
