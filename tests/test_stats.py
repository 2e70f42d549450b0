"""Paired bootstrap intervals and claims on synthetic paired seeds."""

import numpy as np
import pytest

from mcia.evaluation import stats


def test_bootstrap_interval_covers_the_true_difference_at_the_stated_rate():
    # 200 synthetic experiments of 32 paired seeds: a shared per-seed effect (cancels in the
    # pair) plus independent noise; the true mean difference is 0.3.
    rng = np.random.default_rng(1)
    covered = 0
    reps = 200
    for r in range(reps):
        shared = rng.normal(size=32) * 2.0
        a = shared + 0.3 + rng.normal(size=32)
        b = shared + rng.normal(size=32)
        _, lo, hi = stats.paired_bootstrap(a, b, resamples=2000, seed=r)
        covered += lo <= 0.3 <= hi
    # 95 % nominal (the percentile bootstrap of 32 samples runs slightly under); binomial sd 1.5 %.
    assert 0.90 <= covered / reps <= 0.99, covered / reps


def test_pairing_removes_the_shared_seed_effect():
    rng = np.random.default_rng(0)
    shared = rng.normal(size=32) * 5.0  # seed-to-seed spread far above the effect
    a, b = shared + 0.1 + 0.01 * rng.normal(size=32), shared + 0.01 * rng.normal(size=32)
    diff, lo, hi = stats.paired_bootstrap(a, b)
    assert abs(diff - 0.1) < 0.01 and 0.05 < lo < hi < 0.15


def test_claim_holds_only_when_the_interval_excludes_zero_on_the_claimed_side():
    rng = np.random.default_rng(2)
    b = rng.normal(size=16)
    lower = stats.claim("TS(Ours) < TS(InterGen†)", 4, b - 1.0 + 0.1 * rng.normal(size=16), b, "less")
    assert lower["holds"] and lower["ci95"][1] < 0 and lower["seeds"] == 16 and lower["characters"] == 4
    assert set(lower) == {"claim", "characters", "difference", "ci95", "holds", "seeds"}
    assert not stats.claim("x > y", 4, b - 1.0, b, "greater")["holds"]  # wrong direction
    noise = stats.claim("x < y", 4, b + rng.normal(size=16), b, "less")  # no effect: straddles 0
    assert noise["ci95"][0] < 0 < noise["ci95"][1] and not noise["holds"] and stats.verdict(noise) == "not shown"
    again = stats.claim("x < y", 4, b + rng.normal(size=16) * 0 + noise["difference"], b, "less")
    assert again == stats.claim("x < y", 4, b + noise["difference"], b, "less")  # seeded: same numbers, same interval


def test_a_pooled_statistic_claim_equals_the_paired_mean_claim_for_the_mean():
    rng = np.random.default_rng(3)
    shared = rng.normal(size=24)
    a, b = shared - 0.5 + 0.2 * rng.normal(size=24), shared + 0.2 * rng.normal(size=24)
    pooled = stats.statistic_claim("a < b", 4, np.mean, a, b, "less", resamples=4000)
    direct = stats.claim("a < b", 4, a, b, "less")
    assert pooled["holds"] and abs(pooled["difference"] - direct["difference"]) < 1e-12
    np.testing.assert_allclose(pooled["ci95"], direct["ci95"], atol=0.03)
    # A ratio of pooled sums (like a mean seam curve's value): paired seeds, the same draw for both.
    num_a, num_b, count = a + 3.0, b + 3.0, np.full(24, 2.0)
    ratio = lambda num, cnt: num.sum() / cnt.sum()  # noqa: E731
    entry = stats.statistic_claim("ratio", 4, ratio, (num_a, count), (num_b, count), "less")
    assert entry["holds"] and abs(entry["difference"] - (a - b).sum() / 48) < 1e-9


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="paired per-seed vectors"):
        stats.paired_bootstrap(np.zeros(4), np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        stats.paired_bootstrap(np.array([0.0, np.nan]), np.zeros(2))
    with pytest.raises(ValueError, match="direction"):
        stats.claim("x", 4, np.zeros(3), np.zeros(3), "smaller")
