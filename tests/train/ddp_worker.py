"""One rank of the DDP test: `python -m tests.train.ddp_worker CONFIG_JSON SHARDS RUN_DIR OUT_JSON`.

Trains with the RANK / WORLD_SIZE / MASTER_* environment and writes what the rank saw and ended with to OUT_JSON.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import torch

from mpi_data.train.config import TrainConfig
from mpi_data.train.loop import train


def main(config: str, shards: str, run_dir: str, out: str) -> None:
    torch.set_num_threads(1)
    cfg = TrainConfig.model_validate_json(Path(config).read_text())
    seen: list[list[str]] = []
    result = train(cfg, Path(shards), Path(run_dir), on_batch=lambda b: seen.append(list(b["sample_id"])))
    digest = hashlib.sha256()
    for tensor in result.model.state_dict().values():
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    Path(out).write_text(json.dumps({
        "rank": int(os.environ["RANK"]), "step": result.step, "total": result.total_steps,
        "steps_per_epoch": result.steps_per_epoch, "accumulation": result.accumulation, "batches": seen,
        "params": digest.hexdigest(), "checkpoint": str(result.checkpoint) if result.checkpoint else None,
    }))


if __name__ == "__main__":
    main(*sys.argv[1:5])
