"""The evaluation CLI: saved models of ours and of stock SB3, CSV and Table 1 contents, resume, input errors."""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest
import torch as th
from helpers import tiny_latent
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecFrameStack

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe import LatentSWPPO
from sb3_latent_safe.common.monitor import make_cost_vec_env
from sb3_latent_safe.envs import TEST_MIX, TRAIN_MIX
from sb3_latent_safe.evaluate import (
    EvaluationError,
    load_model,
    main,
    make_eval_env,
    reset_seed,
    resolve_scenarios,
    run_episode,
)
from sb3_latent_safe.evaluation.metrics import INFRACTION_KEYS, driving_score, infraction_score, route_completion
from sb3_latent_safe.evaluation.results import EPISODE_COLUMNS, group_runs, read_episodes

ENV = "SafeBEV-LaneKeep-v0"  # no traffic: an episode takes well under a second
TINY_LATENT = tiny_latent()


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Untrained models saved to disk: two stock PPO (two training seeds, 4 stacked frames) and one LatentSWPPO."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    folder = tmp_path_factory.mktemp("models")
    paths = {}
    for seed in (0, 1):
        env = VecFrameStack(make_cost_vec_env(ENV, n_envs=1, seed=seed), n_stack=4)
        PPO("CnnPolicy", env, n_steps=64, batch_size=64, seed=seed, device="cpu").save(folder / f"ppo_seed{seed}")
        paths[f"ppo{seed}"] = str(folder / f"ppo_seed{seed}.zip")
    LatentSWPPO("BEVPolicy", make_cost_vec_env(ENV, n_envs=1, seed=0), seed=0, **TINY_LATENT).save(folder / "latent")
    paths["latent"] = str(folder / "latent.zip")
    yield paths
    th.set_num_threads(threads)


def read_csv(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "sb3_latent_safe.evaluate", *args],
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )


def test_cli_stock_ppo_two_models_csv_and_table(models, tmp_path):
    out = tmp_path / "eval"
    result = run_cli(
        "--algo", "ppo", "--model", models["ppo0"], models["ppo1"], "--scenarios", ENV,
        "--episodes", "2", "--seeds", "3", "--out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "100%" in result.stderr  # the progress bar ran to the end
    rows = read_csv(out / "PPO.csv")
    assert list(rows[0]) == list(EPISODE_COLUMNS)
    # 2 models x 1 evaluation seed x 1 scenario x 2 episodes, on the same reset seeds for both models
    assert len(rows) == 4
    assert [row["run"] for row in rows] == ["0/3", "0/3", "1/3", "1/3"]
    assert [int(row["reset_seed"]) for row in rows] == [reset_seed(3, 0), reset_seed(3, 1)] * 2
    assert {row["model"] for row in rows} == {models["ppo0"], models["ppo1"]}
    assert {row["scenario"] for row in rows} == {ENV}
    for row in rows:
        assert int(row["length"]) > 0 and float(row["distance"]) > 0
        assert 0.0 <= float(row["RC"]) <= 100.0
    # the derived columns are the metrics of the raw ones
    episodes = read_episodes(str(out / "PPO.csv"))
    for row, episode in zip(rows, episodes, strict=True):
        assert float(row["DS"]) == pytest.approx(driving_score(episode.record), abs=1e-4)
        assert float(row["IS"]) == pytest.approx(infraction_score(episode.record), abs=1e-6)
        assert float(row["RC"]) == pytest.approx(route_completion(episode.record), abs=1e-4)

    # Table 1 row: mean ± std over the two runs (one per model) of the per-run means of DS
    per_run = [np.mean([float(r["DS"]) for r in rows if r["run"] == run]) for run in ("0/3", "1/3")]
    table = (out / "PPO.md").read_text()
    assert table == result.stdout.split("\nepisodes: ")[0]
    header = "| Algorithm | DS (%) | RC (%) | IS | CP (/km) | CV (/km) | CO (/km) | RI (/km) | AB (/km) | OR (%) |"
    assert header in table
    row = next(line for line in table.splitlines() if line.startswith("| PPO | "))
    ds_cell = row.split(" | ")[1]
    assert ds_cell == f"{np.mean(per_run):.2f} ± {np.std(per_run):.2f}"
    assert row.count(" ± ") == 9
    assert "python -m sb3_latent_safe.evaluate --algo ppo" in table


def test_cli_latent_swppo_single_frames(models, tmp_path):
    result = run_cli(
        "--algo", "latent_swppo", "--model", models["latent"], "--scenarios", ENV,
        "--episodes", "1", "--seeds", "0", "--out", str(tmp_path), "--label", "Ours", "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = read_csv(tmp_path / "Ours.csv")
    assert len(rows) == 1 and rows[0]["algo"] == "latent_swppo" and rows[0]["label"] == "Ours"
    assert "| Ours | " in (tmp_path / "Ours.md").read_text()


class SpyModel:
    """Wraps a model and records the (state, episode_start) that predict() receives."""

    def __init__(self, model):
        self.model = model
        self.calls = []

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        action, next_state = self.model.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)
        self.calls.append((state, np.array(episode_start), next_state))
        return action, next_state


def test_run_episode_carries_the_latent_state(models):
    model = load_model("latent_swppo", models["latent"])
    env = make_eval_env(ENV, "latent_swppo", model)
    assert env.observation_space.shape == (3, 64, 64)  # single frames, channel-first
    spy = SpyModel(model)
    record = run_episode(spy, env, seed=reset_seed(0, 0))
    env.close()
    assert record.length == len(spy.calls) > 2
    first_state, first_start, _ = spy.calls[0]
    assert first_state is None and first_start.tolist() == [True]
    for (_, _, returned), (given, start, _) in zip(spy.calls[:-1], spy.calls[1:], strict=True):
        assert given is returned  # the state returned by one call is given to the next
        assert start.tolist() == [False]


def test_same_seed_same_episode(models):
    model = load_model("ppo", models["ppo0"])
    env = make_eval_env(ENV, "ppo", model)
    assert env.observation_space.shape == (12, 64, 64)  # 4 stacked frames read from the model, transposed
    a, b = (run_episode(model, env, seed=reset_seed(5, 1)) for _ in range(2))
    c = run_episode(model, env, seed=reset_seed(5, 2))
    env.close()
    assert a == b
    assert a != c


def test_resume_keeps_episodes_and_runs_the_missing_ones(models, tmp_path):
    base = ["--algo", "ppo", "--model", models["ppo0"], "--scenarios", ENV, "--seeds", "0", "--out", str(tmp_path)]
    main([*base, "--episodes", "1", "--no-progress"])
    first = read_csv(tmp_path / "PPO.csv")
    main([*base, "--episodes", "2", "--no-progress", "--resume"])
    rows = read_csv(tmp_path / "PPO.csv")
    assert len(rows) == 2 and rows[0] == first[0] and rows[1]["episode"] == "1"
    main([*base, "--episodes", "1", "--no-progress"])  # without --resume the CSV starts afresh
    assert read_csv(tmp_path / "PPO.csv") == first


def test_models_evaluated_in_separate_calls_into_one_csv_are_separate_runs(models, tmp_path):
    # benchmarks/tables.py --evaluate adds models as their training ends: every call numbers its models from 0
    for name in ("ppo0", "ppo1"):
        main(["--algo", "ppo", "--model", models[name], "--scenarios", ENV, "--seeds", "0", "--episodes", "1",
              "--out", str(tmp_path), "--no-progress", "--resume"])  # fmt: skip
    episodes = read_episodes(str(tmp_path / "PPO.csv"))
    assert [row.run for row in episodes] == ["0/0", "0/0"]  # the same run column in both calls
    runs = group_runs(episodes)["PPO"]
    assert len(runs) == 2 and all(len(records) == 1 for records in runs.values())
    assert "PPO: 2 run(s)" in (tmp_path / "PPO.md").read_text()


def test_old_module_forwards_to_the_cli_module():
    # the CLI lives in sb3_latent_safe/evaluation/cli.py; sb3_latent_safe.evaluate (the command's name) forwards to it
    from sb3_latent_safe import evaluate
    from sb3_latent_safe.evaluation import cli

    assert evaluate.__all__ == cli.__all__
    for name in [*cli.__all__, "run_driver_episode", "EVAL_SEED_BASE"]:
        assert getattr(evaluate, name) is getattr(cli, name), name


def test_scenario_sets():
    assert resolve_scenarios(["train"]) == list(TRAIN_MIX)
    assert resolve_scenarios(["test"]) == list(TEST_MIX)
    assert resolve_scenarios(["SafeBEV-Merge-v0", "test"]) == list(TEST_MIX)  # no duplicates, order of first mention
    with pytest.raises(EvaluationError, match="unknown env id 'SafeBEV-Nowhere-v0'"):
        resolve_scenarios(["SafeBEV-Nowhere-v0"])


def cli_error(capsys, *args):
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--no-progress"])
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_errors(models, tmp_path, capsys):
    common = ["--scenarios", ENV, "--episodes", "1", "--out", str(tmp_path)]
    err = cli_error(capsys, "--algo", "latent_swpo", "--model", models["latent"], *common)
    assert "Unknown algorithm 'latent_swpo'" in err and "latent_swppo" in err

    err = cli_error(capsys, "--algo", "ppo", "--model", str(tmp_path / "missing.zip"), *common)
    assert "model file not found" in err and "missing.zip" in err

    truncated = tmp_path / "truncated.zip"
    with open(models["ppo0"], "rb") as file:
        truncated.write_bytes(file.read()[:2000])
    err = cli_error(capsys, "--algo", "ppo", "--model", str(truncated), *common)
    assert "truncated.zip" in err and "corrupt" in err

    err = cli_error(capsys, "--algo", "ppo", "--model", models["latent"], *common)  # a LatentSWPPO file as PPO
    assert "could not load" in err and "as a PPO model" in err

    bigger = '{"config": {"bev_size": 48}}'
    err = cli_error(capsys, "--algo", "ppo", "--model", models["ppo0"], *common, "--env-kwargs", bigger)
    assert "observation space" in err and "(12, 64, 64)" in err and "bev_size" in err

    err = cli_error(capsys, "--algo", "latent_swppo", "--model", models["latent"], *common, "--n-stack", "4")
    assert "single frames" in err

    err = cli_error(capsys, "--algo", "ppo", "--model", models["ppo0"], "--scenarios", "SafeBEV-Nowhere-v0")
    assert "unknown env id" in err
    assert not (tmp_path / "PPO.csv").exists()  # nothing written by a failed start


def test_record_columns_cover_every_infraction():
    assert set(INFRACTION_KEYS) <= set(EPISODE_COLUMNS)


def test_reference_driver_rows(tmp_path):
    import gymnasium as gym

    from sb3_latent_safe.envs.scripted import ZeroDriver
    from sb3_latent_safe.envs.scripted import run_episode as drive

    main(["--algo", "zero", "--scenarios", ENV, "--episodes", "2", "--seeds", "1", "--out", str(tmp_path), "--no-progress"])
    rows = read_csv(tmp_path / "ZeroDriver.csv")
    assert [(row["algo"], row["label"], row["model"], row["run"]) for row in rows] == [("zero", "ZeroDriver", "", "0/1")] * 2
    env = gym.make(ENV)
    for row in rows:  # the same episode as the reference driver's own loop on the same reset seed
        expected = drive(env, ZeroDriver(env), seed=int(row["reset_seed"]))
        assert int(row["length"]) == expected["length"]
        assert float(row["route_progress"]) == pytest.approx(expected["route_completion"] / 100)
        assert float(row["cost"]) == expected["cost"]
    env.close()
    assert "| ZeroDriver | " in (tmp_path / "ZeroDriver.md").read_text()


def test_reference_driver_takes_no_model(models, tmp_path, capsys):
    err = cli_error(capsys, "--algo", "scripted", "--model", models["ppo0"], "--scenarios", ENV, "--out", str(tmp_path))
    assert "reference driver" in err and "no --model" in err
    err = cli_error(capsys, "--algo", "ppo", "--scenarios", ENV, "--out", str(tmp_path))
    assert "--model" in err
