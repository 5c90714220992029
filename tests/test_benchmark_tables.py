"""``benchmarks/tables.py --evaluate``: a second call with more episodes extends the evaluation CSVs, then the tables."""

import csv
import os

import torch as th
from benchmark_scripts import load

from sb3_latent_safe.envs import TEST_MIX, TRAIN_MIX
from sb3_latent_safe.evaluation.results import read_episodes

tables = load("tables")


def test_evaluate_with_more_episodes_extends_the_csv_without_rerunning_episodes(tmp_path):
    # How the committed tables went from 5 to 20 episodes per scenario: the same command with a larger --episodes.
    eval_dir, out = str(tmp_path / "eval"), str(tmp_path / "tables")
    argv = ["--evaluate", "--algos", "ppo", "--checkpoint-dir", str(tmp_path / "none"), "--eval-dir", eval_dir]
    argv += ["--out", out, "--reference-drivers", "zero", "--csv", os.path.join(eval_dir, "*.csv")]
    argv += ["--threads", str(th.get_num_threads())]  # --evaluate sets torch's threads: leave the test session's as they are
    tables.main([*argv, "--episodes", "1"])
    test_csv = os.path.join(eval_dir, "zero_test.csv")
    first = read_episodes(test_csv)
    assert sorted(row.scenario for row in first) == sorted(TEST_MIX)
    with open(test_csv, newline="") as file:  # mark one kept episode: an episode run again would lose the mark
        rows = list(csv.DictReader(file))
    rows[0]["episode_return"] = "12345.0"
    with open(test_csv, "w", newline="") as file:
        writer = csv.DictWriter(file, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    tables.main([*argv, "--episodes", "2"])
    second = read_episodes(test_csv)
    assert sorted((row.scenario, row.episode) for row in second) == sorted((s, e) for s in TEST_MIX for e in (0, 1))
    assert second[0].record.episode_return == 12345.0  # kept as the first call left it, not run again
    assert second[1 : len(first)] == first[1:]
    assert len(read_episodes(os.path.join(eval_dir, "zero_train.csv"))) == 2 * len(TRAIN_MIX)
    with open(os.path.join(out, "table1.md")) as file:
        table1 = file.read()
    assert "ZeroDriver: 1 model(s) x evaluation seeds [0], 2-2 episodes per run and scenario" in table1


def test_evaluate_passes_the_training_env_config_to_models_and_drivers(tmp_path, monkeypatch):
    # Models trained with --env-config '{"bev_speed_channel": true}' see a 4-channel BEV: evaluated without the same
    # config, make_eval_env refuses them (observation space mismatch).
    run = tmp_path / "ckpt" / "latent_swppo_SafeBEV-TrainMix-v0_seed0"
    run.mkdir(parents=True)
    (run / "state.json").write_text('{"env_steps": 30000}')
    calls = []
    monkeypatch.setattr(tables, "evaluate_models", lambda algo, *a, **kw: calls.append((algo, kw["env_kwargs"])))
    argv = ["--evaluate", "--algos", "latent_swppo", "--checkpoint-dir", str(tmp_path / "ckpt"), "--total-env-steps", "30000"]
    args = tables.parse_args([*argv, "--env-config", '{"bev_speed_channel": true}', "--reference-drivers", "zero"])
    tables.evaluate_trained(args)
    config = {"config": {"bev_speed_channel": True}}
    assert calls == [("zero", config), ("zero", config), ("latent_swppo", config), ("latent_swppo", config)]

    calls.clear()
    tables.evaluate_trained(tables.parse_args([*argv, "--reference-drivers", "none"]))
    assert calls == [("latent_swppo", None), ("latent_swppo", None)]
