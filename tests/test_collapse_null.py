"""``benchmarks/collapse_null.py``: the collapse check's false-alarm rate from a run's own episodes."""

import dataclasses
import os

import numpy as np
import pytest
from benchmark_scripts import load

null = load("collapse_null")
lc = load("learning_curves")


def test_a_row_holds_the_episodes_that_ended_in_its_interval():
    rng = np.random.default_rng(0)
    rows = null.row_grid(0, 2000, 500)
    assert rows.tolist() == [500, 1000, 1500, 2000]
    # one 700-step episode after another: they end at 700 and 1400 (2100 is past the last row)
    curve = null.stationary_curve(np.array([3.0]), np.array([700]), rows, 500, rng)
    assert np.isnan(curve["ep_return_mean"]).tolist() == [True, False, False, True]
    # an episode ending exactly on a row's step belongs to that row, as in CurveLogger: 500, 1000, 1500, 2000
    curve = null.stationary_curve(np.array([3.0]), np.array([500]), rows, 500, rng)
    assert curve["ep_return_mean"].tolist() == [3.0, 3.0, 3.0, 3.0]
    # two 250-step episodes of 4 and 8 per row: a row's mean is 4, 6 or 8, and over many rows each of them occurs
    long_rows = null.row_grid(0, 100_000, 500)
    means = null.stationary_curve(np.array([4.0, 8.0]), np.array([250, 250]), long_rows, 500, rng)["ep_return_mean"]
    assert set(means.tolist()) == {4.0, 6.0, 8.0}


def test_the_rows_sit_on_the_learning_curves_grid_and_an_empty_span_is_refused():
    assert null.row_grid(10_250, 11_500, 500).tolist() == [10_500, 11_000, 11_500]
    with pytest.raises(SystemExit, match="no learning-curve row between --start 10100 and --end 10400"):
        null.row_grid(10_100, 10_400, 500)


def test_a_warm_up_opens_the_first_row_in_mid_episode():
    rows = null.row_grid(10_000, 12_000, 500)
    # with no warm-up the first 400-step episode always ends at 10400, inside the first row; with one it need not
    cold = null.stationary_curve(np.array([1.0]), np.array([400]), rows, 500, np.random.default_rng(1))
    assert cold["ep_return_mean"][0] == 1.0
    firsts = [
        null.stationary_curve(np.array([1.0, 2.0]), np.array([400, 600]), rows, 500, np.random.default_rng(k), 3000)[
            "ep_return_mean"
        ][0]
        for k in range(50)
    ]
    assert any(np.isnan(firsts)) and not all(np.isnan(firsts))


def test_identical_episodes_are_never_called_collapsed_and_varied_ones_sometimes_are():
    args = null.Args(draws=200, start=10_000, end=30_000, windows=(1500,))
    ratios, collapsed = null.null_scores(np.full(5, 100.0), np.full(5, 150), args, 200, np.random.default_rng(0))[1500]
    assert np.allclose(ratios, 1.0) and not collapsed.any()
    # a mix of scenarios: returns ten times apart, as on TrainMix
    pool = np.array([20.0, 50.0, 200.0, 300.0]), np.array([60, 100, 180, 200])
    ratios, collapsed = null.null_scores(*pool, args, 200, np.random.default_rng(0))[1500]
    assert 0.0 < collapsed.mean() < 1.0
    assert np.median(ratios) < 1.0  # the best of many windows sits above the final one


def test_the_verdict_is_the_rules_own_also_for_negative_returns():
    steps = np.arange(500, 30_001, 500, dtype=float)
    drop = {"env_steps": steps, "ep_return_mean": np.where(steps <= 15_000, 100.0, 50.0)}
    assert null.score(drop, 1500) == (pytest.approx(0.5), True)
    # best -10, final -20: worse, so collapsed, though final / best = 2
    negative = {"env_steps": steps, "ep_return_mean": np.where(steps <= 15_000, -10.0, -20.0)}
    assert null.score(negative, 1500) == (pytest.approx(2.0), True)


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
    return runs / f"{run}.episodes.csv"


LATE = [
    dict(env_steps=20_100 + 100 * i, scenario="SafeBEV-LaneKeep-v0", **{"return": 10.0 + i % 3}, cost=0.0, length=100,
         ended_by="route_completed", route_progress=1.0)
    for i in range(50)
]  # fmt: skip


def test_the_report_lists_every_run_and_skips_one_short_of_the_pool(tmp_path):
    _write_run(tmp_path, "latent_swppo", 0, LATE)
    _write_run(tmp_path, "latent_ppo", 1, [dict(LATE[0], env_steps=300)])
    out = tmp_path / "null.md"
    args = null.Args(folder=str(tmp_path), draws=20, windows=(1500,), pool_resamples=3, draws_per_resample=5, out=str(out))
    text = null.main(args)
    assert out.read_text() == text
    row = next(line for line in text.splitlines() if line.startswith("| latent_swppo_SafeBEV-TrainMix-v0_seed0 |"))
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[1:3] == ["50", "1500"]
    assert cells[-2:] == ["1.00", "no"]  # the real curve is flat: ratio 1, not collapsed
    assert "latent_ppo_SafeBEV-TrainMix-v0_seed1 | 0 (no episode after 20000 env steps yet)" in text
    assert "- latent_swppo, window 1500:" in text and "- latent_ppo," not in text
    # the printed command reproduces the report
    command = text.split("```\n")[1].split("\n")[0]
    parsed = null.parse_args(command.split()[2:])
    assert dataclasses.replace(parsed, folder=os.path.abspath(parsed.folder), out=os.path.abspath(parsed.out)) == args


def test_bad_input_is_refused_with_what_to_do(tmp_path):
    with pytest.raises(SystemExit, match="no runs/\\*.episodes.csv"):
        null.main(null.Args(folder=str(tmp_path)))
    with pytest.raises(SystemExit, match="need --start < --end"):
        null.main(null.Args(folder=str(tmp_path), start=5000, end=5000))
    with pytest.raises(SystemExit, match="need --draws >= 1"):
        null.main(null.Args(folder=str(tmp_path), draws=0))
    path = _write_run(tmp_path, "latent_swppo", 0, LATE)
    path.write_text(path.read_text().replace(",100,route_completed", ",x,route_completed", 1))
    with pytest.raises(SystemExit, match="episodes.csv: not an episodes file .* the file is damaged"):
        null.main(null.Args(folder=str(tmp_path), draws=2, pool_resamples=0))
    assert null.algo_of("latent_swppo_SafeBEV-TrainMix-v0_seed2") == "latent_swppo"
