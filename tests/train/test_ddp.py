"""DDP on CPU: two gloo processes train together without hanging and end identical on disjoint data."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mpi_data.train.loop import read_metrics
from tests.train.helpers import make_build

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.long
def test_two_gloo_ranks_train_in_step_on_disjoint_samples(tiny_train, tmp_path):
    # 41 samples: the ranks get 20 and 21, i.e. 5 and 6 batches of 4, so their loaders differ by one batch
    shards = make_build(tmp_path / "b", n_train=41, n_val=4, size=32)
    cfg = tiny_train(max_steps=None, epochs=2, effective_batch=16, model={"language": False},
                     loader={"drop_last": False, "shuffle_buffer": 8})
    config = tmp_path / "cfg.json"
    config.write_text(cfg.model_dump_json())
    env = {**os.environ, "WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()),
           "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    procs = []
    for rank in range(2):
        args = [sys.executable, "-m", "tests.train.ddp_worker", str(config), str(shards), str(tmp_path / "run"),
                str(tmp_path / f"rank{rank}.json")]
        procs.append(subprocess.Popen(args, cwd=ROOT, env={**env, "RANK": str(rank), "LOCAL_RANK": str(rank)},
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    try:
        logs = [p.communicate(timeout=240)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert all(p.returncode == 0 for p in procs), "\n".join(logs)[-4000:]
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2))

    assert r0["accumulation"] == r1["accumulation"] == 2  # 16 = 4 x 2 ranks x 2 micro-steps
    assert r0["steps_per_epoch"] == r1["steps_per_epoch"] == 2  # from the smaller rank: 5 // 2
    assert r0["step"] == r1["step"] == r0["total"] == 4
    assert r0["params"] == r1["params"]  # gradients were averaged across ranks
    per_epoch = 2 * 2
    assert len(r0["batches"]) == len(r1["batches"]) == 2 * per_epoch
    for epoch in range(2):
        a = {s for b in r0["batches"][epoch * per_epoch:(epoch + 1) * per_epoch] for s in b}
        b = {s for b in r1["batches"][epoch * per_epoch:(epoch + 1) * per_epoch] for s in b}
        assert len(a) == len(b) == 16 and not a & b

    assert r0["checkpoint"] and r1["checkpoint"] is None  # only rank 0 writes
    run = tmp_path / "run"
    assert [r["step"] for r in read_metrics(run / "metrics.jsonl")] == [1, 2, 3, 4]
    ckpt = torch.load(run / "last.pt", weights_only=True)
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]) == 2 and ckpt["step"] == 4
