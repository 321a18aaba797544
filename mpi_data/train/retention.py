"""Which step checkpoints of a run folder to keep: the last `k`, every `m`-th step, and the best by validation loss.

A run writes `ckpt-{step:07d}.pt` every `checkpoint_every` steps and at the end, and copies the newest to `last.pt`
(what `--resume` and `load_encoder` read). `Retention` says which `ckpt-*.pt` survive; `last.pt` is never touched.
The trainer deletes only after the new checkpoint and its `last.pt` copy are committed (written to a temporary name,
fsynced, renamed), and it plans from the files on disk each time, so a run killed anywhere, even between two
deletions, resumes from a whole `last.pt` and its next save finishes the deletions it left.

The official code's strategy `(k, m, s)` (`mpi/tools/checkpointing.py`, default `(1, 50, 1500)`: the newest epoch
checkpoint, every 50th epoch, and step checkpoints every 1500 steps within the current epoch) is, in steps,
`checkpoint_every = s`, `keep_last = k`, `keep_every = m x steps per epoch`. Unlike it, a kept step is kept whether or
not an epoch ends there, and the newest checkpoint is always one of the `keep_last`.

Hand-written: the rule is a few lines of set arithmetic over step numbers, and keeping it ours lets it plan from the
files on disk, which is what makes retention safe against a kill (HF Trainer's `save_total_limit` and Lightning's
`save_top_k` are tied to their own trainers).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

CHECKPOINT = re.compile(r"ckpt-(\d{7,})\.pt")


def checkpoint_name(step: int) -> str:
    return f"ckpt-{step:07d}.pt"


class Retention(BaseModel):
    """Which `ckpt-*.pt` a run keeps; the defaults keep every one."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    keep_last: int | None = Field(None, ge=1, le=1 << 20, description="keep the newest this many step checkpoints "
                                  "(ckpt-*.pt); none: keep all")
    keep_every: int | None = Field(None, ge=1, le=1 << 31, description="also keep, for good, every checkpoint "
                                   "whose step is a multiple of this")
    keep_best: bool = Field(False, description="also keep the checkpoint with the lowest validation loss, among "
                            "those written at a validation step (every one when val_every divides "
                            "checkpoint_every)")


def saved_steps(run_dir: Path) -> list[int]:
    """Steps of the `ckpt-*.pt` files in `run_dir`, ascending (temporary files and other names are not ours)."""
    return sorted(int(m.group(1)) for p in run_dir.iterdir() if (m := CHECKPOINT.fullmatch(p.name)))


def stale(steps: Iterable[int], newest: int, rule: Retention, best: int | None = None) -> list[int]:
    """The checkpoint steps to delete once the checkpoint of step `newest` is committed; `best` is the step of the
    lowest validation loss so far (kept when `rule.keep_best`).

    Steps past `newest` are left over from a run resumed at an earlier step: that future was discarded, so they go.
    """
    steps = sorted(set(steps))
    past = [s for s in steps if s <= newest]
    keep = {newest}
    keep.update(past if rule.keep_last is None else past[-rule.keep_last:])
    if rule.keep_every is not None:
        keep.update(s for s in past if s % rule.keep_every == 0)
    if rule.keep_best and best is not None:
        keep.add(best)
    return [s for s in steps if s not in keep]
