"""Paired comparison of two encoders' Meta-World success, and how many directions their features vary in.

Every encoder is scored on the same tasks, start positions and BC seeds, so two rows can be compared episode by
episode: `paired_difference(a, b)` takes each encoder's outcomes ({task: [[success per position] per seed]}) and
gives

- `diff`: the mean over tasks of each task's mean success difference a - b (each task weighs the same, as in the
  table's mean when every task has the same number of episodes);
- `ci_low`, `ci_high`: a percentile bootstrap interval of `diff` that resamples, within each task, whole seeds and
  whole positions (a two-way bootstrap: a BC seed's policy is shared by all its episodes, and a start position is
  shared by all seeds, so neither is resampled as if its episodes were independent). The tasks are kept: the
  question is about these tasks;
- `p_mcnemar`: the exact McNemar test over all episode pairs (discordant pairs only), a check that needs no
  resampling.

`effective_rank(features)` (Roy & Vetterli, 2007) is exp of the entropy of the normalised squared singular values
of the features, each dimension centred and scaled to unit variance as the policy's BatchNorm does: about k when
the frames vary along k equal directions, 1 when along one. A pre-training that collapses the representation
shows as a lower rank than its random init's on the same frames.

Hand-written: scipy has no paired two-way bootstrap of a difference in proportions; the exact binomial test is
scipy's.
"""

from __future__ import annotations

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 10_000


def paired_difference(a: dict[str, list[list[bool]]], b: dict[str, list[list[bool]]],
                      confidence: float = CONFIDENCE, resamples: int = RESAMPLES, seed: int = 0) -> dict:
    """The paired difference a - b of mean success over tasks, its bootstrap interval and McNemar's p-value."""
    from scipy.stats import binomtest

    tasks = sorted(set(a) & set(b))
    if not tasks:
        raise ValueError("no task scored for both encoders")
    rng = np.random.default_rng(seed)
    point, boot = 0.0, np.zeros(resamples)
    n10 = n01 = 0
    for task in tasks:
        x, y = np.asarray(a[task], dtype=np.float64), np.asarray(b[task], dtype=np.float64)
        if x.shape != y.shape:
            raise ValueError(f"{task}: outcomes of shape {x.shape} and {y.shape} are not paired")
        d = x - y  # [seeds, positions]
        point += d.mean()
        seeds = rng.integers(0, d.shape[0], size=(resamples, d.shape[0]))
        positions = rng.integers(0, d.shape[1], size=(resamples, d.shape[1]))
        boot += d[seeds[:, :, None], positions[:, None, :]].mean(axis=(1, 2))
        n10 += int(((x == 1) & (y == 0)).sum())
        n01 += int(((x == 0) & (y == 1)).sum())
    point, boot = point / len(tasks), boot / len(tasks)
    low, high = np.quantile(boot, [(1 - confidence) / 2, (1 + confidence) / 2])
    p = binomtest(min(n10, n01), n10 + n01, 0.5).pvalue if n10 + n01 else 1.0
    return {"diff": float(point), "ci_low": float(low), "ci_high": float(high), "confidence": confidence,
            "p_mcnemar": float(p), "a_only": n10, "b_only": n01, "tasks": tasks}


def effective_rank(features: np.ndarray) -> float:
    """The effective rank of features [N, D] standardised per dimension (see the module docstring); constant
    dimensions are left out, and features that never vary have rank 0."""
    x = np.asarray(features, dtype=np.float64)
    std = x.std(axis=0)
    x = (x[:, std > 0] - x[:, std > 0].mean(axis=0)) / std[std > 0]
    if x.size == 0:
        return 0.0
    energy = np.linalg.svd(x, compute_uv=False) ** 2
    p = energy[energy > 0] / energy.sum()
    return float(np.exp(-(p * np.log(p)).sum()))
