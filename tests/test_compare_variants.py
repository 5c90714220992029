"""``benchmarks/compare_variants.py``: two configurations of one algorithm read seed by seed at chosen env steps."""

import os

import pytest
from benchmark_scripts import load

compare = load("compare_variants")
lc = load("learning_curves")

ENV = "SafeBEV-TrainMix-v0"


def write_run(folder, algo, seed, returns, multipliers=None, cost_rate=0.1):
    """A run with a row every 500 env steps holding ``returns`` in order, and optionally a diagnostics row with the
    Lagrange multiplier at every 1000 env steps."""
    os.makedirs(os.path.join(folder, "runs"), exist_ok=True)
    path = lc.run_csv(folder, algo, ENV, seed)
    rows = [
        dict(algo=algo, env=ENV, seed=seed, env_steps=500 * (i + 1), wall_time_s=i, ep_return_mean=r, ep_cost_mean=0.0,
             cost_rate=cost_rate)
        for i, r in enumerate(returns)
    ]  # fmt: skip
    lc.append_rows(path, lc.COLUMNS, rows)
    if multipliers is not None:
        columns = ("env_steps", "n_updates", compare.MULTIPLIER)
        diagnostics = [{"env_steps": 1000 * (i + 1), "n_updates": i, compare.MULTIPLIER: m} for i, m in enumerate(multipliers)]
        lc.append_rows(lc.diagnostics_csv(path), columns, diagnostics)


def test_the_rows_at_each_step_come_from_the_learning_curves_own_functions(tmp_path):
    variant, baseline = str(tmp_path / "variant"), str(tmp_path / "baseline")
    write_run(variant, "latent_swppo", 0, [10, 20, 30, 40, 50, 60], multipliers=[1.0, 2.0, 3.0], cost_rate=0.05)
    write_run(baseline, "latent_swppo", 0, [5, 5, 5, 5, 5, 5], multipliers=[4.0, 5.0, 6.0])
    write_run(baseline, "ppo", 0, [30.0] * 10)
    text = compare.main(compare.Args(variant=variant, baseline=baseline, steps=(2000, 2500, 9000)))
    # trailing-1500 window at 2000 holds the rows of 500..2000 (counted by label, as in the summary): mean 25
    assert "| 0 | 2000 | 25.0 | 5.0 | 0.050 | 0.100 | 2.00 | 5.00 |" in text
    # at 2500 the multiplier is the last diagnostics row before it (2000)
    assert "| 0 | 2500 | 35.0 | 5.0 | 0.050 | 0.100 | 2.00 | 5.00 |" in text
    assert "| 0 | 9000 |" not in text  # not reached
    # the target is stock PPO's mean final return, and the seed-mean table says whether the variant is past it
    assert "mean final return in the baseline folder (1 seeds): 30.0" in text
    assert "| 2000 | 1 | 25.0 | 5.0 | no |" in text
    assert "| 2500 | 1 | 35.0 | 5.0 | yes |" in text


def test_each_run_gets_the_collapse_verdict_of_learning_curves_stability(tmp_path):
    variant, baseline = str(tmp_path / "variant"), str(tmp_path / "baseline")
    rising = [float(r) for r in range(10, 210, 10)]  # 20 rows to 10000 env steps, never falling
    write_run(variant, "latent_swppo", 0, rising)
    write_run(baseline, "latent_swppo", 0, rising[:10] + [20.0] * 10)  # rises to 100, then drops to 20
    text = compare.main(compare.Args(variant=variant, baseline=baseline, steps=(5000,)))
    # final = rows at >= 9000 (180, 190, 200); best trailing-1500 = rows 8500-10000 (170-200): 190 / 185
    assert "| 0 | variant | 10000 | 190.0 | 185.0 (10000) | 1.03 | no | 0.100 |" in text
    # best trailing-1500 = rows 3500-5000 (70-100): 85 at 5000; final 20: 0.24, collapsed
    assert "| 0 | baseline | 10000 | 20.0 | 85.0 (5000) | 0.24 | yes | 0.100 |" in text
    check = lc.stability(lc.curves(lc.all_rows(baseline), ENV)["latent_swppo"][0])
    assert check["collapsed"] and check["best"] == 85.0


def test_folders_without_a_common_seed_are_refused_with_what_each_holds(tmp_path):
    variant, baseline = str(tmp_path / "variant"), str(tmp_path / "baseline")
    write_run(variant, "latent_swppo", 1, [1.0, 2.0])
    write_run(baseline, "latent_swppo", 0, [1.0, 2.0])
    with pytest.raises(SystemExit, match=r"no seed of latent_swppo on SafeBEV-TrainMix-v0 in both .*\[1\].*\[0\]"):
        compare.main(compare.Args(variant=variant, baseline=baseline))


def test_until_reads_both_folders_at_one_length(tmp_path):
    variant, baseline = str(tmp_path / "variant"), str(tmp_path / "baseline")
    write_run(variant, "latent_swppo", 0, [float(r) for r in range(10, 110, 10)], cost_rate=0.05)  # to 5000
    write_run(baseline, "latent_swppo", 0, [50.0] * 10 + [500.0] * 10)  # to 10000, far better after 5000
    whole = compare.main(compare.Args(variant=variant, baseline=baseline, steps=(5000,)))
    assert "| 0 | baseline | 10000 | 500.0 |" in whole
    cut = compare.main(compare.Args(variant=variant, baseline=baseline, steps=(5000,), until=5000))
    # final = rows at >= 4500: the variant's 90 and 100, the baseline's 50 and 50
    assert "| 0 | variant | 5000 | 95.0 |" in cut and "| 0 | baseline | 5000 | 50.0 |" in cut
    assert "- variant: mean final 95.0 ± 0.0, mean CostRate 0.050" in cut
    assert "- baseline: mean final 50.0 ± 0.0, mean CostRate 0.100" in cut
    assert "--until 5000" in cut and "up to 5000 env steps" in cut
