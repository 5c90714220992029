"""``benchmarks/multiplier_collapse.py``: the multiplier's level against the collapse ratio, from run CSVs."""

import csv
import os

import numpy as np
import pytest
from benchmark_scripts import load

mc = load("multiplier_collapse")
lc = load("learning_curves")
ENV = "SafeBEV-TrainMix-v0"


def _write(path, header, rows):
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(header)
        writer.writerows(rows)


def _run(folder, algo, seed, returns, multiplier, with_price=False):
    """A run whose curve has ``returns`` every 500 steps and whose multiplier is ``multiplier`` on every update."""
    runs = os.path.join(folder, "runs")
    os.makedirs(runs, exist_ok=True)
    name = lc.run_name(algo, ENV, seed)
    steps = 500 * np.arange(1, len(returns) + 1)
    _write(
        os.path.join(runs, name + ".csv"),
        lc.COLUMNS,
        [[algo, ENV, seed, s, float(s), r, 0.0, 0.05] for s, r in zip(steps, returns)],
    )
    header = ["env_steps", "n_updates", mc.MULTIPLIER, mc.ROLLOUT_RATE] + ([mc.PRICE] if with_price else [])
    rows = [[s, i, multiplier, 0.01 * multiplier] + ([multiplier + 0.5] if with_price else []) for i, s in enumerate(steps)]
    _write(os.path.join(runs, name + ".diagnostics.csv"), header, rows)


def test_ranks_and_spearman_on_known_values():
    assert mc.ranks(np.array([3.0, 1.0, 2.0, 2.0])).tolist() == [4.0, 1.0, 2.5, 2.5]
    assert mc.spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 20.0, 30.0])) == pytest.approx(1.0)
    assert mc.spearman(np.array([1.0, 2.0, 3.0]), np.array([3.0, 1.0, 0.0])) == pytest.approx(-1.0)
    assert np.isnan(mc.spearman(np.array([1.0, 2.0]), np.array([1.0, 2.0])))  # too few pairs
    assert np.isnan(mc.spearman(np.array([1.0, 2.0, 3.0]), np.array([5.0, 5.0, 5.0])))  # a constant column


def test_table_reads_the_runs_and_the_correlation_follows_them(tmp_path):
    folder = str(tmp_path / "curves")
    flat, falling = [100.0] * 60, [100.0] * 40 + [40.0] * 20  # 30k steps each
    _run(folder, "latent_swppo", 0, flat, multiplier=0.5)
    _run(folder, "latent_swppo", 1, [100.0] * 45 + [70.0] * 15, multiplier=1.0, with_price=True)
    _run(folder, "latent_swppo", 2, falling, multiplier=3.0)
    _run(folder, "latent_ppo", 0, [100.0] * 20, multiplier=2.0)  # 10k steps: unfinished
    out = str(tmp_path / "table.md")
    mc.main(["--folders", folder, "--out", out])
    with open(out) as file:
        text = file.read()
    rows = {line.split(" | ")[2]: line for line in text.splitlines() if line.startswith("| curves | latent_swppo")}
    assert rows["0"].split(" | ")[5:7] == ["1.00", "no"] and rows["2"].split(" | ")[5:7] == ["0.40", "yes"]
    assert rows["1"].split(" | ")[9] == "1.50"  # the logged price, not the multiplier
    assert "| latent_swppo | 3 | -1.00 | -1.00 | -1.00 | -1.00 |" in text
    assert "Left out, unfinished: curves/latent_ppo seed 0 (10000 env steps)." in text


def test_a_folder_without_runs_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="no runs/ folder"):
        mc.main(["--folders", str(tmp_path)])
