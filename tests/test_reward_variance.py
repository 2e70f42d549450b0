"""The nested variance decomposition behind experiments.reward_variance."""

import numpy as np
import pytest

from experiments.reward_variance import variance_shares


def test_shares_add_up_and_find_the_source_of_variation():
    rng = np.random.default_rng(0)
    s, a, k = 6, 10, 4
    by_state = np.repeat(np.repeat(rng.normal(0, 1, (s, 1, 1)), a, 1), k, 2)
    by_action = np.repeat(rng.normal(0, 1, (s, a, 1)), k, 2)
    noise = rng.normal(0, 1, (s, a, k))
    for values, main in ((by_state, "state"), (by_action, "action_given_state"), (noise, "key")):
        shares = variance_shares(values)
        assert sum(shares.values()) == pytest.approx(1.0)
        assert shares[main] > 0.6
    assert variance_shares(by_state)["state"] == pytest.approx(1.0)
    assert variance_shares(by_action)["key"] == pytest.approx(0.0, abs=1e-12)
    mixed = variance_shares(by_action + 0.1 * noise)
    assert mixed["action_given_state"] > 0.6 and 0.0 < mixed["key"] < 0.05


def test_hand_values():
    # Two states, two actions, two keys: state means 0 and 2, action effect +-1 in state 0 only.
    v = np.array([[[-1.0, -1.0], [1.0, 1.0]], [[2.0, 2.0], [2.0, 2.0]]])
    shares = variance_shares(v)
    # Around the grand mean 1: SS_total = (4 + 4 + 0 + 0) + 4 * 1 = 12, SS_state = 4 * 1 + 4 * 1 = 8,
    # SS_action|state = 2 * (1 + 1) = 4 (state 0's cells -1 and 1 around its mean 0), no key spread.
    assert shares == pytest.approx({"state": 8 / 12, "action_given_state": 4 / 12, "key": 0.0})
    with pytest.raises(ValueError, match="states, actions, keys"):
        variance_shares(np.zeros((2, 3)))
