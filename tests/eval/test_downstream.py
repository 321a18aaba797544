"""`benchmarks/downstream.py` at smoke scale (CI): the whole chain runs, synth-robot -> ingest -> validate ->
pre-training -> probe -> eval metaworld, and prints every row, the paired differences and the target verdict.

Two robot-world tasks of 10 episodes (16 train samples: the recipe's two micro-batches of 8), 4 pre-training
steps, one evaluation task with 3 demonstrations and 3 episodes x 2 BC seeds of at most 30 steps: about two
minutes. What the chain measures at full scale is the benchmark's to say, not this test's.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mpi_data.shards.validate import validate

ROOT = Path(__file__).resolve().parents[2]
TASK = "button-press-topdown-v3"
ROWS = ("state", "pixels", "conv", "random-init", "robot-pretrained-seed21")


@pytest.mark.long
@pytest.mark.timeout(1200)  # the table, then the data-scale curve from the same demonstrations
def test_the_whole_chain_runs_and_prints_the_table_with_paired_differences(metaworld, tmp_path):
    work = tmp_path / "work"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "downstream.py"), "--world-tasks", "button-press-v3,push-v3",
           "--world-episodes", "10", "--steps", "4", "--pretrain-seeds", "21", "--tasks", TASK, "--demos", "3",
           "--episodes", "3", "--bc-seeds", "2", "--horizon", "30", "--bc-steps", "50", "--workers", "2",
           "--work", str(work)]
    # the gate first (MT1 seed 1, no rollouts), then the table, from the same world and pre-training runs
    gate = subprocess.run([*cmd, "--gate"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert gate.returncode == 0, gate.stdout + gate.stderr
    assert "gate on MT1 seed 1 in " in gate.stdout and "robot-pretrained-seed21 (pcmap)" in gate.stdout, gate.stdout
    assert "random-init (aggregate)" in gate.stdout and "pixels (aggregate)" in gate.stdout, gate.stdout
    assert "paired difference" not in gate.stdout  # it stops before the table
    gate_rows = json.loads((work / "gate" / "gate.json").read_text())["rows"]
    assert len(gate_rows) == 5 and {r["features"] for r in gate_rows.values()} == {"aggregate", "pcmap"}
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert run.returncode in (0, 1), run.stdout + run.stderr  # 1: the target is missed, as at this scale
    out = run.stdout
    assert "pre-train run-robot" not in out  # the runs of the gate's invocation, read back

    assert "ingest: 20 samples ({'train': 16, 'val': 4})" in gate.stdout, gate.stdout
    assert validate(work / "robot-10-2tasks-build").ok
    assert "probe run-robot-10-2tasks-4-seed21 (val, 4 samples): mean IoU" in out, out  # scored again
    assert "run-robot-10-2tasks-4-seed21 held-out losses (val, 4 samples): L_pred " in out, out
    assert "best trivial predictor" in out and "best constant box" in out, out
    lines = out.splitlines()
    for row in ROWS:
        assert any(line.startswith(f"{row} ") for line in lines), (row, out)
    for base in ("random-init", "pixels", "conv"):
        assert any(line.startswith(f"robot-pretrained-seed21 - {base} ") for line in lines), (base, out)
    verdict = [line for line in lines if line.startswith("target (")]
    assert len(verdict) == 1 and verdict[0].endswith("met" if run.returncode == 0 else "MISSED"), out

    saved = json.loads((work / "downstream.json").read_text())
    assert list(saved["rows"]) == list(ROWS)
    encoders = saved["result"]["encoders"]
    assert list(encoders) == list(saved["rows"].values())
    for spec, row in encoders.items():
        task = row["tasks"][TASK]
        assert task["trials"] == 6 and [len(won) for won in task["outcomes"]] == [3, 3], spec
        assert task["positions"] == [47, 48, 49] and row["wall_s"] > 0, spec
    pairs = {(p["a"], p["b"]) for p in saved["result"]["paired"]}
    assert len(pairs) == len(ROWS) * (len(ROWS) - 1) // 2

    # the data-scale curve: worlds of 10 and 20 episodes per task (rendered at their keyframes), each pre-trained for
    # --steps and for --steps scaled by size / --world-episodes (20: the same run), scored by the gate and shifted
    # success beside random init
    curve = subprocess.run([*cmd, "--scale", "10,20", "--world-episodes", "20", "--bc-seeds", "1"], capture_output=True,
                           text=True, timeout=600, cwd=tmp_path)
    assert curve.returncode == 0, curve.stdout + curve.stderr
    out = curve.stdout
    assert "pre-train run-robot-10-2tasks-keyframes-4-seed21" in out and "run-robot-10-2tasks-keyframes-2-seed21" in out
    assert out.count("pre-train run-robot-20-2tasks-keyframes-4-seed21") == 1, out
    assert (work / "robot-20-2tasks-keyframes" / "README.md").is_file() and validate(
        work / "robot-20-2tasks-keyframes-build").ok
    saved = json.loads((work / "data-scale.json").read_text())
    assert [(p["episodes"], p["regime"], p["steps"]) for p in saved["points"]] == [
        (10, "equal", 4), (10, "scaled", 2), (20, "equal", 4), (20, "scaled", 4)]
    assert saved["config"]["shift"] == "appearance" and saved["config"]["features"] == "pcmap"
    for point in saved["points"]:
        assert point["success"]["trials"] == 3 and 0 <= point["success"]["rate"] <= 1, point
        assert {"action_error", "object_r2", "feature_rank"} <= set(point["gate"]), point
        assert any(line.startswith(f"{point['episodes']}, {point['regime']} steps ({point['steps']})")
                   for line in out.splitlines()), out
    assert saved["random_init"]["success"]["trials"] == 3
    assert (work / "data-scale.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
