"""The paired comparison of two encoders: the point difference, its bootstrap interval and its clustered
p-value."""

from __future__ import annotations

import numpy as np
import pytest

from mpi_data.eval.stats import effective_rank, paired_difference


def _outcomes(rng, p: float, seeds: int = 3, positions: int = 25) -> list[list[bool]]:
    return (rng.random((seeds, positions)) < p).tolist()


def test_identical_rows_differ_by_nothing():
    rng = np.random.default_rng(0)
    a = {"t1": _outcomes(rng, 0.5), "t2": _outcomes(rng, 0.7)}
    r = paired_difference(a, a)
    assert r["diff"] == r["ci_low"] == r["ci_high"] == 0.0 and r["p_value"] == 1.0
    assert r["a_only"] == r["b_only"] == 0 and r["tasks"] == ["t1", "t2"]


def test_the_difference_is_the_mean_over_tasks_of_each_tasks_mean():
    a = {"t1": [[True] * 10], "t2": [[True] * 5 + [False] * 5]}
    b = {"t1": [[False] * 10], "t2": [[True] * 10]}
    r = paired_difference(a, b)
    assert r["diff"] == pytest.approx((1.0 + -0.5) / 2)
    assert r["a_only"] == 10 and r["b_only"] == 5
    assert r["ci_low"] <= r["diff"] <= r["ci_high"]
    wins = paired_difference({"t": [[True] * 20]}, {"t": [[False] * 20]})
    assert wins["diff"] == wins["ci_low"] == wins["ci_high"] == 1.0
    # one policy each: one cluster, whose sign may flip, so nothing is shown whatever its 20 episodes say
    assert wins["p_value"] == 1.0
    # 3 tasks x 3 seeds, every episode won by a: the exact test's smallest p, 2 of 2^9 sign patterns
    nine = paired_difference({f"t{k}": [[True] * 5] * 3 for k in range(3)},
                             {f"t{k}": [[False] * 5] * 3 for k in range(3)})
    assert nine["p_value"] == pytest.approx(2 / 2**9)


def test_the_interval_narrows_with_more_episodes_and_holds_its_coverage():
    rng = np.random.default_rng(1)
    few = paired_difference({"t": _outcomes(rng, 0.6, 1, 10)}, {"t": _outcomes(rng, 0.4, 1, 10)})
    many = paired_difference({"t": _outcomes(rng, 0.6, 3, 50)}, {"t": _outcomes(rng, 0.4, 3, 50)})
    assert many["ci_high"] - many["ci_low"] < few["ci_high"] - few["ci_low"]
    # two encoders of the same skill: the interval holds 0 in about 95% of repeats
    hits = 0
    for i in range(100):
        a = {f"t{k}": _outcomes(rng, 0.3 + 0.1 * k, 2, 25) for k in range(3)}
        b = {f"t{k}": _outcomes(rng, 0.3 + 0.1 * k, 2, 25) for k in range(3)}
        r = paired_difference(a, b, resamples=2000, seed=i)
        hits += r["ci_low"] <= 0.0 <= r["ci_high"]
    assert 85 <= hits <= 100


def _clustered(rng, difficulty: np.ndarray, seeds: int = 3) -> list[list[bool]]:
    """A row's outcomes on one task where each BC seed's policy has a skill of its own, shared by all its episodes,
    and each position a difficulty shared by every row."""
    skill = rng.normal(0, 1.5, (seeds, 1))
    return (rng.random((seeds, len(difficulty))) < 1 / (1 + np.exp(difficulty - skill))).tolist()


def test_the_p_value_respects_the_seed_clusters_where_mcnemar_does_not():
    """Two rows of the same skill, 200 times: the clustered p-value is below 0.05 in about 5 % of repeats; McNemar's
    test, counting every episode as independent, in several times as many."""
    from scipy.stats import binomtest

    rng = np.random.default_rng(0)
    ours = mcnemar = 0
    for i in range(200):
        difficulty = {f"t{k}": rng.normal(0, 1, 25) for k in range(3)}
        a = {t: _clustered(rng, d) for t, d in difficulty.items()}
        b = {t: _clustered(rng, d) for t, d in difficulty.items()}
        r = paired_difference(a, b, resamples=500, seed=i)
        ours += r["p_value"] < 0.05
        n = r["a_only"] + r["b_only"]
        mcnemar += n > 0 and binomtest(min(r["a_only"], r["b_only"]), n, 0.5).pvalue < 0.05
    assert ours <= 0.1 * 200 and mcnemar >= 0.25 * 200, (ours, mcnemar)


def test_a_real_difference_is_found_and_many_clusters_are_sampled():
    rng = np.random.default_rng(2)
    difficulty = {f"t{k}": rng.normal(0, 1, 25) for k in range(5)}
    better = {t: _clustered(rng, d - 2.0, seeds=4) for t, d in difficulty.items()}
    worse = {t: _clustered(rng, d, seeds=4) for t, d in difficulty.items()}
    r = paired_difference(better, worse, resamples=4000)  # 20 clusters: 4000 random sign patterns, not 2^20
    assert r["diff"] > 0.2 and r["ci_low"] > 0 and r["p_value"] < 0.01
    assert r["p_value"] >= 1 / 4001


def test_unpaired_outcomes_are_refused():
    with pytest.raises(ValueError, match="not paired"):
        paired_difference({"t": [[True, False]]}, {"t": [[True]]})
    with pytest.raises(ValueError, match="no task"):
        paired_difference({"t": [[True]]}, {"u": [[True]]})


def test_effective_rank_counts_the_directions_features_vary_in():
    rng = np.random.default_rng(0)
    n = 4000
    # three independent directions of equal variance, spread over 40 dimensions at different scales
    three = rng.standard_normal((n, 3)) @ rng.standard_normal((3, 40)) * rng.uniform(0.01, 100, 40)
    assert effective_rank(three) == pytest.approx(3.0, abs=0.3)
    one = np.outer(rng.standard_normal(n), rng.standard_normal(40)) + 5.0  # one direction, an offset
    assert effective_rank(one) == pytest.approx(1.0, abs=1e-6)
    assert effective_rank(np.ones((10, 4))) == 0.0  # nothing varies
    white = rng.standard_normal((n, 20))
    assert 19.0 < effective_rank(white) <= 20.0
    # a constant column changes nothing: it is left out, not divided by zero
    assert effective_rank(np.c_[white, np.full(n, 3.0)]) == pytest.approx(effective_rank(white))


def test_effective_rank_is_that_of_the_singular_values_for_wide_and_tall_features():
    rng = np.random.default_rng(1)
    for shape in ((30, 200), (200, 30)):  # fewer frames than dimensions (token sequences), and more
        x = rng.standard_normal(shape) * rng.uniform(0.1, 10, shape[1])
        z = (x - x.mean(axis=0)) / x.std(axis=0)
        energy = np.linalg.svd(z, compute_uv=False) ** 2
        energy = energy[energy > energy.max() * 1e-12]  # centring leaves one zero singular value when wide
        p = energy / energy.sum()
        assert effective_rank(x) == pytest.approx(float(np.exp(-(p * np.log(p)).sum())), rel=1e-9), shape
