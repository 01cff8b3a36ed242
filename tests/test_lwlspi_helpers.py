"""The shared pendulum-like test data (tests/helpers.py) is a consistent set of transitions."""

import numpy as np
from helpers import pendulum_data


def test_pendulum_data_is_consistent_transitions():
    y, u, y_next, j = pendulum_data(np.random.default_rng(0), n_episodes=2, n_steps=20)
    assert y.shape == (40, 2) and u.shape == (40, 1) and j.shape == (40,)
    # episodes are in order: each successor is the next sample's observation
    np.testing.assert_array_equal(y_next[:19], y[1:20])
    assert np.all(np.abs(u) <= 5.0)
