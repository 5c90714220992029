"""The learning-curve summary of ``benchmarks/learning_curves.py``: final value and steps to a target return."""

import numpy as np
import pytest
from benchmark_scripts import load

learning_curves = load("learning_curves")


def _curve(steps, returns):
    return {"env_steps": np.array(steps, dtype=float), "ep_return_mean": np.array(returns, dtype=float)}


def test_final_value_is_the_mean_of_the_last_tenth_ignoring_empty_rows():
    steps = list(range(100, 2100, 100))  # 20 rows: the last 10 % of 2000 steps are the rows at >= 1800
    returns = [0.0] * 17 + [4.0, np.nan, 8.0]
    assert learning_curves.final_value(_curve(steps, returns), "ep_return_mean") == pytest.approx(6.0)


def test_trailing_mean_at_the_last_row_is_the_final_value():
    curve = _curve(range(100, 2100, 100), [float(i % 7) for i in range(20)])
    trailing = learning_curves.trailing_mean(curve, "ep_return_mean", 0.1 * 2000)
    assert trailing[-1] == pytest.approx(learning_curves.final_value(curve, "ep_return_mean"))
    assert trailing[0] == 0.0 and trailing[2] == pytest.approx((0.0 + 1.0 + 2.0) / 3)  # window of 200: rows 100-300


def test_steps_to_reach_uses_the_seed_mean_and_the_steps_every_seed_reached():
    by_seed = {
        0: _curve([500, 1000, 1500, 2000], [0.0, 10.0, 20.0, 30.0]),
        1: _curve([500, 1000, 1500], [0.0, 0.0, 10.0]),  # shorter: only the first three steps count
    }
    # window 0 (each row alone): seed means 0, 5, 15 -> 10 is first reached at 1500; 16 never in the common steps
    assert learning_curves.steps_to_reach(by_seed, 10.0, window_steps=0) == 1500
    assert np.isnan(learning_curves.steps_to_reach(by_seed, 16.0, window_steps=0))
    # window 500 (two rows): seed 0: 0, 5, 15; seed 1: 0, 0, 5 -> means 0, 2.5, 10
    assert learning_curves.steps_to_reach(by_seed, 10.0, window_steps=500) == 1500
    assert np.isnan(learning_curves.steps_to_reach(by_seed, 10.5, window_steps=500))


def test_steps_to_reach_skips_rows_where_no_episode_ended():
    by_seed = {0: _curve([500, 1000, 1500], [np.nan, 12.0, 3.0])}
    assert learning_curves.steps_to_reach(by_seed, 10.0, window_steps=0) == 1000
