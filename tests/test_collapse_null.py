"""``benchmarks/collapse_null.py``: the collapse check's false-alarm rate from a run's own episodes."""

import numpy as np
import pytest
from benchmark_scripts import load

null = load("collapse_null")
lc = load("learning_curves")


def test_a_stationary_curve_is_the_learning_curve_of_its_episodes():
    rng = np.random.default_rng(0)
    curve = null.stationary_curve(np.array([4.0, 8.0]), np.array([250, 250]), 1000, 3000, 500, rng)
    assert curve["env_steps"].tolist() == [1500, 2000, 2500, 3000]
    # two 250-step episodes end in every row: each row's mean is one of 4, 6, 8
    assert set(curve["ep_return_mean"].tolist()) <= {4.0, 6.0, 8.0}
    # a row no episode ends in is nan, as in the real CSVs
    sparse = null.stationary_curve(np.array([1.0]), np.array([700]), 0, 2000, 500, rng)
    assert np.isnan(sparse["ep_return_mean"]).tolist() == [True, False, False, True]  # ends at 700, 1400


def test_identical_episodes_are_never_called_collapsed_and_varied_ones_sometimes_are():
    args = null.Args(draws=200, start=10_000, end=30_000)
    same = null.null_ratios(np.full(5, 100.0), np.full(5, 150), args, 1500)
    assert np.allclose(same, 1.0)
    # a mix of scenarios: returns ten times apart, as on TrainMix
    mixed = null.null_ratios(np.array([20.0, 50.0, 200.0, 300.0]), np.array([60, 100, 180, 200]), args, 1500)
    assert 0.0 < np.mean(mixed < lc.COLLAPSE_FRACTION) < 1.0
    assert np.median(mixed) < 1.0  # the best of many windows sits above the final one


def test_a_real_drop_is_scored_like_the_summary(tmp_path):
    steps = np.arange(500, 30_001, 500, dtype=float)
    returns = np.where(steps <= 15_000, 100.0, 50.0)
    assert null.ratio({"env_steps": steps, "ep_return_mean": returns}, 1500) == pytest.approx(0.5)


def _write_run(folder, algo, seed, episodes):
    runs = folder / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    run = f"{algo}_SafeBEV-TrainMix-v0_seed{seed}"
    lc.append_rows(str(runs / f"{run}.episodes.csv"), lc.EPISODE_COLUMNS, episodes)
    rows = [
        dict(algo=algo, env="SafeBEV-TrainMix-v0", seed=seed, env_steps=s, wall_time_s=s / 10, ep_return_mean=100.0,
             ep_cost_mean=0.0, cost_rate=0.0)
        for s in range(500, 30_001, 500)
    ]  # fmt: skip
    lc.append_rows(str(runs / f"{run}.csv"), lc.COLUMNS, rows)


def test_the_report_lists_every_run_and_skips_one_short_of_the_pool(tmp_path):
    late = [
        dict(env_steps=20_100 + 100 * i, scenario="SafeBEV-LaneKeep-v0", **{"return": 10.0 + i % 3}, cost=0.0,
             length=100, ended_by="route_completed", route_progress=1.0)
        for i in range(50)
    ]  # fmt: skip
    _write_run(tmp_path, "latent_swppo", 0, late)
    _write_run(tmp_path, "latent_ppo", 1, [dict(late[0], env_steps=300)])
    out = tmp_path / "null.md"
    text = null.main(null.Args(folder=str(tmp_path), draws=20, windows=(1500,), out=str(out)))
    assert out.read_text() == text
    assert "| latent_swppo_SafeBEV-TrainMix-v0_seed0 | 50 | 1500 |" in text
    assert "| 1.00 |" in text  # the real curve is flat: its ratio is 1
    assert "latent_ppo_SafeBEV-TrainMix-v0_seed1 | 0 (no episode after 20000 env steps yet)" in text
    assert "- latent_swppo, window 1500:" in text and "- latent_ppo," not in text


def test_a_folder_without_episodes_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="no runs/\\*.episodes.csv"):
        null.main(null.Args(folder=str(tmp_path)))
    assert null.algo_of("latent_swppo_SafeBEV-TrainMix-v0_seed2") == "latent_swppo"
