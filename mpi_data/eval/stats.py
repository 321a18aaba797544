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
- `p_value`: the two-sided p-value of "no difference" from a sign-flip permutation test over the clusters that
  outcomes share, (task, BC seed): under the null, the two rows' policies of one seed are exchangeable, so each
  seed's mean difference on a task may flip its sign. Every sign pattern is enumerated up to 2^16 clusters
  (exact), a random `resamples` of them beyond ((count + 1) / (resamples + 1)). Its false-positive rate is the
  nominal one when a seed's policy sets the success of all its episodes; McNemar's test, which counts every episode
  as independent, rejects several times as often there (`tests/eval/test_stats.py`). With few clusters the
  smallest p it can give is 2 / 2^clusters (0.25 for one task and 3 seeds): say so rather than claim more;
- `a_only`, `b_only`: the episodes only a, or only b, won (descriptive counts).

`effective_rank(features)` (Roy & Vetterli, 2007) is exp of the entropy of the normalised squared singular values
of the features, each dimension centred and scaled to unit variance as the policy's BatchNorm does: about k when
the frames vary along k equal directions, 1 when along one. A pre-training that collapses the representation
shows as a lower rank than its random init's on the same frames.

Hand-written: scipy has no paired two-way bootstrap of a difference in proportions.
"""

from __future__ import annotations

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 10_000


def paired_difference(a: dict[str, list[list[bool]]], b: dict[str, list[list[bool]]],
                      confidence: float = CONFIDENCE, resamples: int = RESAMPLES, seed: int = 0) -> dict:
    """The paired difference a - b of mean success over tasks, its bootstrap interval and p-value."""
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
    clusters = np.concatenate([(np.asarray(a[t], np.float64) - np.asarray(b[t], np.float64)).mean(axis=1)
                               / (len(a[t]) * len(tasks)) for t in tasks])  # per (task, seed): its share of diff
    p = sign_flip_p(clusters, resamples, rng)
    return {"diff": float(point), "ci_low": float(low), "ci_high": float(high), "confidence": confidence,
            "p_value": p, "a_only": n10, "b_only": n01, "tasks": tasks}


EXACT_CLUSTERS = 16
"""Up to this many clusters, `sign_flip_p` enumerates every sign pattern."""


def sign_flip_p(clusters: np.ndarray, resamples: int, rng: np.random.Generator) -> float:
    """Two-sided p-value of sum(clusters) = 0 when each cluster's sign may flip under the null (see the module
    docstring); exact up to `EXACT_CLUSTERS`, else from `resamples` random sign patterns."""
    x = np.asarray(clusters, dtype=np.float64)
    observed = abs(x.sum()) - 1e-12 * max(1.0, np.abs(x).sum())  # ties count as extreme
    if len(x) <= EXACT_CLUSTERS:
        signs = 1 - 2 * ((np.arange(2 ** len(x))[:, None] >> np.arange(len(x))) & 1)
        return float(np.mean(np.abs(signs @ x) >= observed))
    signs = rng.choice([-1.0, 1.0], size=(resamples, len(x)))
    return float((np.sum(np.abs(signs @ x) >= observed) + 1) / (resamples + 1))


def effective_rank(features: np.ndarray) -> float:
    """The effective rank of features [N, D] standardised per dimension (see the module docstring); constant
    dimensions are left out, and features that never vary have rank 0."""
    x = np.asarray(features, dtype=np.float64)
    std = x.std(axis=0)
    x = (x[:, std > 0] - x[:, std > 0].mean(axis=0)) / std[std > 0]
    if x.size == 0:
        return 0.0
    # the squared singular values are the eigenvalues of the smaller of the two Gram matrices: 4x faster than an SVD
    # on a task's token sequences (2,200 frames x 4,160), the same to 1e-14 of the largest
    gram = x @ x.T if x.shape[0] <= x.shape[1] else x.T @ x
    energy = np.linalg.eigvalsh(gram)
    energy = energy[energy > energy.max() * 1e-12]  # rounding leaves the null space at about +-1e-16 of the largest
    p = energy / energy.sum()
    return float(np.exp(-(p * np.log(p)).sum()))
