"""``benchmarks/learning_curves.py``: the summary (final value, steps to a target return, best evaluation), and on tiny
runs the evaluations with best-model keeping and the per-update diagnostics CSV."""

import csv
import dataclasses
import glob
import json
import os
import pathlib
import random
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch as th
from benchmark_scripts import load
from helpers import tiny_cnn, tiny_latent
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_latent_safe.latent_swppo import LatentSWPPO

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


def test_summary_gives_the_steps_to_ppos_final_over_the_final_and_the_trailing_1500_windows(tmp_path):
    steps = range(500, 30_500, 500)
    returns = {"ppo": [100.0] * len(steps), "latent_swppo": [step / 100 for step in steps]}  # 100 at 10k, rising
    for algo, values in returns.items():
        path = learning_curves.run_csv(str(tmp_path), algo, ENV, 0)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(learning_curves.COLUMNS)
            writer.writerows([algo, ENV, 0, step, step / 10, value, 0.0, 0.0] for step, value in zip(steps, values))
    lines = learning_curves.summary(str(tmp_path), ENV).splitlines()
    (row,) = [line for line in lines if line.startswith("| latent_swppo | ") and line.count("|") == 5]
    # final window 3000 steps: rows 8500..11500 first average 100; trailing 1500: rows 9500..11000
    assert [c.strip() for c in row.split("|")[1:-1]] == ["latent_swppo", "11500", f"{500 / 11500:.2f}", "11000"]


def test_stability_flags_a_final_below_the_fraction_of_the_best_trailing_window():
    steps = list(range(500, 30500, 500))  # 60 rows to 30k
    rising_then_falling = [10.0] * 20 + [100.0] * 30 + [50.0] * 10  # final (last 3000 steps: 6 rows) = 50
    s = learning_curves.stability(_curve(steps, rising_then_falling), window_steps=1500, at_steps=10_000)
    assert s["final"] == pytest.approx(50.0) and s["best"] == pytest.approx(100.0) and s["collapsed"] is True
    # a window of 1500 steps holds the rows at >= step - 1500 (4 rows here): first wholly at 100 at 10.5k-12k
    assert s["best_at"] == 12_000
    assert s["early"] == pytest.approx(10.0)  # rows 8.5k-10k
    held = [10.0] * 20 + [100.0] * 30 + [85.0] * 10
    assert learning_curves.stability(_curve(steps, held), window_steps=1500)["collapsed"] is False
    short = learning_curves.stability(_curve(steps[:10], [1.0] * 10), window_steps=1500, at_steps=10_000)
    assert np.isnan(short["early"])  # the run has not reached 10k yet
    empty = learning_curves.stability(_curve(steps[:3], [np.nan] * 3))
    assert empty["collapsed"] is None
    # a high first row alone is no best window: the first whole window ends at the first row + 1500 steps (2000)
    early_spike = learning_curves.stability(_curve(steps, [500.0] + [100.0] * 59), window_steps=1500)
    assert early_spike["best"] == pytest.approx((500.0 + 3 * 100.0) / 4) and early_spike["best_at"] == 2000


def test_scenario_bins_average_each_scenario_per_bin_of_env_steps():
    episodes = [
        {"env_steps": "500", "scenario": "A", "return": "10"},
        {"env_steps": "5000", "scenario": "A", "return": "20"},  # the bin's last step belongs to it
        {"env_steps": "5001", "scenario": "A", "return": "40"},
        {"env_steps": "4000", "scenario": "B", "return": "7"},
    ]
    assert learning_curves.scenario_bins(episodes, 5000) == {"A": {5000: 15.0, 10000: 40.0}, "B": {5000: 7.0}}


def test_scenario_progress_separates_a_fall_within_a_scenario_from_a_change_of_mix(tmp_path):
    """Two runs whose mixed curves fall alike: in one the mix moves to the low-return scenario, in the other the
    high-return scenario's return falls. Only the second shows a last / best below 1 in its scenario's row."""
    folder = str(tmp_path)
    os.makedirs(os.path.join(folder, "runs"))
    bins = {  # per run, per 5k bin: (scenario, return) of its episodes
        0: [[("high", 100.0), ("high", 100.0), ("low", 10.0)], [("high", 100.0), ("low", 10.0), ("low", 10.0)]],
        1: [[("high", 100.0), ("high", 100.0), ("low", 10.0)], [("high", 40.0), ("high", 40.0), ("low", 10.0)]],
    }
    for seed, per_bin in bins.items():
        rows, episodes = [], []
        for b, bin_episodes in enumerate(per_bin):
            end = 5000 * (b + 1)
            episodes += [{"env_steps": end, "scenario": sc, "return": r} for sc, r in bin_episodes]
            ret = np.mean([r for _, r in bin_episodes])
            rows.append(
                dict(
                    algo="a",
                    env=ENV,
                    seed=seed,
                    env_steps=end,
                    wall_time_s=1.0,
                    ep_return_mean=ret,
                    ep_cost_mean=0.0,
                    cost_rate=0.0,
                )
            )
        path = learning_curves.run_csv(folder, "a", ENV, seed)
        learning_curves.append_rows(path, learning_curves.COLUMNS, rows)
        columns = ("env_steps", "scenario", "return")
        learning_curves.append_rows(learning_curves.episodes_csv(path), columns, episodes)
    data = learning_curves.curves(learning_curves.all_rows(folder), ENV)
    assert data["a"][0]["ep_return_mean"][-1] == pytest.approx(40.0)  # both mixed curves fall from 70 to 40
    assert data["a"][1]["ep_return_mean"][-1] == pytest.approx(30.0)
    lines = learning_curves.scenario_progress_lines(folder, ENV, data)
    rows = {line.split("|")[2].strip(): [c.strip() for c in line.split("|")[3:-1]] for line in lines[4:]}
    assert rows == {"high": ["100.0", "70.0", "0.70"], "low": ["10.0", "10.0", "1.00"]}
    # one seed alone: the seed count is shown where fewer seeds than the algorithm's have episodes in a bin
    one = {"a": {0: data["a"][0], 1: data["a"][1]}}
    os.remove(learning_curves.episodes_csv(learning_curves.run_csv(folder, "a", ENV, 1)))
    lines = learning_curves.scenario_progress_lines(folder, ENV, one)
    assert "| a | high | 100.0 (1) | 100.0 (1) | 1.00 |" in lines


# ----- evaluation (best model) and per-update diagnostics, on tiny runs ------------------------------------------

TINY_LATENT = tiny_latent()
del TINY_LATENT["device"]  # run() places the models
TINY_CNN = tiny_cnn()
ENV = "SafeBEV-LaneKeep-v0"


# run() sets torch's threads: one_thread gives the test session's back after each test; tiny networks gain nothing
# from more
pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_args(tmp_path, algo: str, total: int = 256, eval_every: int = 64, **kwargs) -> "learning_curves.Args":
    return learning_curves.Args(
        env_id=ENV,
        algos=[algo],
        seeds=[0],
        total_env_steps=total,
        log_every=64,
        checkpoint_every=128,
        bev_size=32,
        eval_every=eval_every,
        eval_episodes=2,
        latent_kwargs=TINY_LATENT,
        on_policy_kwargs=dict(n_steps=64, batch_size=32, n_epochs=1, policy_kwargs=TINY_CNN),
        out=str(tmp_path / "out"),
        checkpoint_dir=str(tmp_path / "checkpoints"),
        **kwargs,
    )


def run_files(args, algo: str) -> tuple[str, str]:
    """The run's learning-curve CSV and checkpoint folder."""
    name = learning_curves.run_name(algo, ENV, 0)
    return learning_curves.run_csv(args.out, algo, ENV, 0), os.path.join(args.checkpoint_dir, name)


def read_csv(path: str) -> list[dict[str, str]]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def read_state(folder: str) -> dict:
    with open(os.path.join(folder, "state.json")) as file:
        return json.load(file)


@pytest.fixture
def slow_evaluation_drawing_random_numbers(monkeypatch):
    """Every evaluation takes 1000 s more on the script's clock and draws from the global RNGs (which a stochastic
    policy or env would): neither may reach the training CSV."""
    offset = [0.0]
    clock = SimpleNamespace(time=lambda: time.time() + offset[0], strftime=time.strftime)
    monkeypatch.setattr(learning_curves, "time", clock)
    evaluate = EvalCallback._on_step

    def slow(self):
        offset[0] += 1000.0
        random.random(), np.random.rand(3), th.rand(3)
        return evaluate(self)

    monkeypatch.setattr(EvalCallback, "_on_step", slow)


@pytest.mark.parametrize("algo", ["ppo", "latent_swppo"])
def test_training_rows_are_the_same_with_evaluation_on_or_off(tmp_path, algo, slow_evaluation_drawing_random_numbers):
    on, off = tiny_args(tmp_path / "on", algo), tiny_args(tmp_path / "off", algo, eval_every=0)
    learning_curves.run(on)
    learning_curves.run(off)
    (path_on, folder_on), (path_off, folder_off) = run_files(on, algo), run_files(off, algo)
    rows_on, rows_off = read_csv(path_on), read_csv(path_off)
    assert [r["env_steps"] for r in rows_on] == ["64", "128", "192", "256"]
    drop_wall = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows_on]
    assert drop_wall == [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows_off]
    assert all(float(r["wall_time_s"]) < 1000.0 for r in rows_on)  # four evaluations of 1000 s each left out
    assert read_state(folder_on)["wall_time_s"] < 1000.0
    # the diagnostics of the updates do not move either (absent for PPO, which has no train_diagnostics)
    diagnostics_on, diagnostics_off = learning_curves.diagnostics_csv(path_on), learning_curves.diagnostics_csv(path_off)
    assert os.path.exists(diagnostics_on) == os.path.exists(diagnostics_off)
    if os.path.exists(diagnostics_on):
        assert read_csv(diagnostics_on) == read_csv(diagnostics_off)

    evaluations = read_csv(learning_curves.eval_csv(path_on))
    assert list(evaluations[0]) == list(learning_curves.EVAL_COLUMNS)
    assert [r["env_steps"] for r in evaluations] == ["64", "128", "192", "256"]
    assert all(float(r["eval_time_s"]) >= 1000.0 for r in evaluations)
    assert all(float(r["ep_cost_mean"]) >= 0.0 and 0.0 <= float(r["route_progress_mean"]) <= 1.0 for r in evaluations)
    best = -np.inf
    for row in evaluations:  # new_best marks a strict improvement on every earlier evaluation
        assert row["new_best"] == str(int(float(row["ep_return_mean"]) > best + 1e-4))
        best = max(best, float(row["ep_return_mean"]))
    marked = [r for r in evaluations if r["new_best"] == "1"][-1]
    state = read_state(folder_on)
    assert state["best_eval_return"] == pytest.approx(float(marked["ep_return_mean"]), abs=1e-4)
    assert state["best_eval_step"] == int(marked["env_steps"])
    assert os.path.exists(os.path.join(folder_on, "best_model.zip"))
    assert not os.path.exists(learning_curves.eval_csv(path_off)) and not os.path.exists(
        os.path.join(folder_off, "best_model.zip")
    )
    # the saved best model is the one that scored the best return: evaluated again on the same episodes
    best_model = learning_curves.ALGORITHMS[algo].load(os.path.join(folder_on, "best_model.zip"), device="cpu")
    assert best_model.num_timesteps == state["best_eval_step"]
    env = best_model._wrap_env(learning_curves.make_eval_env(algo, on))
    returns, _ = evaluate_policy(best_model, env, n_eval_episodes=2, deterministic=True, return_episode_rewards=True)
    assert np.mean(returns) == pytest.approx(state["best_eval_return"], abs=1e-3)

    summary = learning_curves.summary(on.out, ENV)
    header, _, row = summary.splitlines()[2:5]
    assert header.split("|")[4].strip() == "final return"  # still the headline column
    cells = dict(zip([c.strip() for c in header.split("|")], [c.strip() for c in row.split("|")], strict=True))
    assert cells["best eval return"] == f"{state['best_eval_return']:.2f} ± 0.00"
    assert cells["best at (env steps, per seed)"] == str(state["best_eval_step"])
    assert cells["last eval return"] == f"{float(evaluations[-1]['ep_return_mean']):.2f} ± 0.00"
    # the extra CSVs beside the run's CSV are no learning-curve rows
    assert len(learning_curves.all_rows(on.out)) == 4


def test_snapshots_keep_the_model_at_their_steps_and_change_no_training_row(tmp_path, capsys):
    with_snapshots = tiny_args(tmp_path / "on", "latent_swppo", eval_every=0, snapshot_every=100)
    without = tiny_args(tmp_path / "off", "latent_swppo", eval_every=0)
    learning_curves.run(with_snapshots)
    learning_curves.run(without)
    (path_on, folder_on), (path_off, _) = run_files(with_snapshots, "latent_swppo"), run_files(without, "latent_swppo")
    drop_wall = lambda rows: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]  # noqa: E731
    assert drop_wall(read_csv(path_on)) == drop_wall(read_csv(path_off))
    assert read_csv(learning_curves.diagnostics_csv(path_on)) == read_csv(learning_curves.diagnostics_csv(path_off))
    # 100 rounds up to the rows' 64: snapshots at 128 and 256, each the model as it was there
    snapshots = sorted(os.listdir(os.path.join(folder_on, "snapshots")))
    assert snapshots == ["model_128.zip", "model_256.zip"]
    early, late = (LatentSWPPO.load(os.path.join(folder_on, "snapshots", name), device="cpu") for name in snapshots)
    assert (early.num_timesteps, late.num_timesteps) == (128, 256)
    # copies, not the same file twice: the world model trained between the two
    pairs = zip(early.policy.world_model.state_dict().values(), late.policy.world_model.state_dict().values(), strict=True)
    assert not all(th.equal(a, b) for a, b in pairs)
    with pytest.raises(SystemExit):
        learning_curves.parse_args(["--snapshot-every", "-1"])
    assert "--snapshot-every must be >= 0" in capsys.readouterr().err


def test_every_evaluation_drives_the_same_held_out_episodes(tmp_path):
    args = tiny_args(tmp_path, "ppo", eval_seed=12_345)

    def episodes(env, action: float) -> tuple[list[np.ndarray], list[float]]:
        """First frames and returns of three episodes from a restart, driving one constant action."""
        env.env_method("restart")
        frames, returns, obs = [env.reset().copy()], [], None
        while len(returns) < 3:
            obs, _, done, infos = env.step(np.array([[action, 0.0]], dtype=np.float32))
            if done[0]:
                frames.append(obs.copy())
                returns.append(infos[0]["episode"]["r"])
        return frames[:3], returns

    env = learning_curves.make_eval_env("ppo", args)
    assert env.observation_space.shape == (32, 32, 3 * args.n_stack)  # stacked as the training env
    (frames, returns), (steered_frames, _) = episodes(env, 0.0), episodes(env, 0.5)  # other actions, other lengths
    again_frames, again_returns = episodes(env, 0.0)
    assert all(np.array_equal(a, b) for a, b in zip(frames, steered_frames, strict=True))  # same starts
    assert all(np.array_equal(a, b) for a, b in zip(frames, again_frames, strict=True)) and again_returns == returns
    assert len(set(returns)) == 3  # each episode its own seed
    assert learning_curves.make_eval_env("latent_swppo", args).observation_space.shape == (32, 32, 3)  # single frames


def test_parse_args_evaluates_by_default_on_seeds_no_training_reset_uses():
    args = learning_curves.parse_args([])
    assert args.eval_every > 0 and args.eval_episodes > 0
    assert args.eval_seed > max(args.seeds) + args.total_env_steps + args.n_envs
    assert learning_curves.parse_args(["--eval-every", "0"]).eval_every == 0
    with pytest.raises(SystemExit):  # episode k's seed 1000 + k would be a resumed session's training reset seed
        learning_curves.parse_args(["--eval-seed", "1000", "--seeds", "0", "--total-env-steps", "5000"])


def test_best_evaluation_and_its_model_survive_resume(tmp_path):
    args = tiny_args(tmp_path, "ppo", total=128)
    learning_curves.run(args)
    path, folder = run_files(args, "ppo")
    state = read_state(folder)
    # a best no later evaluation can beat, as if an earlier session had found it
    state.update(best_eval_return=1e6, best_eval_step=64)
    with open(os.path.join(folder, "state.json"), "w") as file:
        json.dump(state, file)
    with open(os.path.join(folder, "best_model.zip"), "rb") as file:
        best_model = file.read()
    with open(learning_curves.eval_csv(path), "a", newline="") as file:  # an evaluation of a lost session, past the checkpoint
        csv.writer(file).writerow([192, 999.0, 0.0, 0.0, 0.5, 1, 1.0])

    learning_curves.run(tiny_args(tmp_path, "ppo", total=256))
    evaluations = read_csv(learning_curves.eval_csv(path))
    assert [r["env_steps"] for r in evaluations] == ["64", "128", "192", "256"]
    assert all(r["new_best"] == "0" for r in evaluations[2:]) and "999.0" not in {r["ep_return_mean"] for r in evaluations}
    state = read_state(folder)
    assert (state["env_steps"], state["best_eval_return"], state["best_eval_step"]) == (256, 1e6, 64)
    with open(os.path.join(folder, "best_model.zip"), "rb") as file:
        assert file.read() == best_model


def test_a_restart_without_checkpoint_keeps_a_copy_of_the_rows_it_drops(tmp_path, capsys):
    args = tiny_args(tmp_path, "ppo", total=128)
    learning_curves.run(args)
    path, folder = run_files(args, "ppo")
    files = (path, learning_curves.eval_csv(path), learning_curves.episodes_csv(path))
    before = {os.path.basename(f): pathlib.Path(f).read_text() for f in files}
    assert all(len(read_csv(f)) >= 2 for f in files)
    # as on a new machine: the rows came with the repository, the git-ignored checkpoints did not
    lost_checkpoints = dataclasses.replace(
        args, total_env_steps=192, eval_every=0, checkpoint_dir=str(tmp_path / "fresh_checkpoints")
    )  # a longer budget: a finished run is skipped, checkpoint or not
    capsys.readouterr()

    learning_curves.run(lost_checkpoints)
    printed = capsys.readouterr().out
    assert "no checkpoint" in printed and "rows_without_checkpoint" in printed
    (copy,) = glob.glob(os.path.join(lost_checkpoints.checkpoint_dir, "*", "rows_without_checkpoint", "*"))
    assert {p.name: p.read_text() for p in pathlib.Path(copy).iterdir()} == before
    assert not os.path.exists(learning_curves.eval_csv(path))  # the restart evaluates nothing: its rows are gone
    assert [r["env_steps"] for r in read_csv(path)] == ["64", "128", "192"]  # the new run's rows only


def test_a_run_from_scratch_without_rows_copies_nothing(tmp_path, capsys):
    args = tiny_args(tmp_path, "ppo", total=64, eval_every=0)
    learning_curves.run(args)
    assert "no checkpoint" not in capsys.readouterr().out
    assert not glob.glob(os.path.join(args.checkpoint_dir, "*", "rows_without_checkpoint"))


def test_episode_rows_are_the_episodes_behind_each_curve_row(tmp_path):
    args = tiny_args(tmp_path, "ppo", total=256, eval_every=0)
    learning_curves.run(args)
    path, _ = run_files(args, "ppo")
    episodes = read_csv(learning_curves.episodes_csv(path))
    assert len(episodes) >= 3 and {e["scenario"] for e in episodes} == {ENV}
    assert all(e["ended_by"] for e in episodes)  # every LaneKeep episode ends for a reason or at the time limit
    previous = 0
    for row in read_csv(path):
        mine = [e for e in episodes if previous < int(e["env_steps"]) <= int(row["env_steps"])]
        if row["ep_return_mean"]:
            assert np.mean([float(e["return"]) for e in mine]) == pytest.approx(float(row["ep_return_mean"]), abs=1e-3)
            assert np.mean([float(e["cost"]) for e in mine]) == pytest.approx(float(row["ep_cost_mean"]), abs=1e-3)
        else:
            assert not mine
        previous = int(row["env_steps"])
    assert sum(int(e["length"]) for e in episodes) <= 256

    lines = learning_curves.summary(args.out, ENV).splitlines()
    final = [e for e in episodes if int(e["env_steps"]) > 256 * (1 - learning_curves.FINAL_FRACTION)]
    (line,) = [x for x in lines if x.startswith(f"| ppo | {ENV} |")]
    assert line.split("|")[3:5] == [" 1 ", f" {len(final)} "]
    assert f"{np.mean([float(e['return']) for e in final]):.1f} ± 0.0" in line


def test_resume_drops_the_episode_rows_past_the_checkpoint(tmp_path):
    learning_curves.run(tiny_args(tmp_path, "ppo", total=128, eval_every=0))
    path, _ = run_files(tiny_args(tmp_path, "ppo"), "ppo")
    first = read_csv(learning_curves.episodes_csv(path))
    with open(learning_curves.episodes_csv(path), "a", newline="") as file:  # an episode of a lost session
        csv.writer(file).writerow([150, ENV, 999.0, 0.0, 10, "time_limit", 0.5])

    learning_curves.run(tiny_args(tmp_path, "ppo", total=256, eval_every=0))
    episodes = read_csv(learning_curves.episodes_csv(path))
    assert episodes[: len(first)] == first and "999.0" not in {e["return"] for e in episodes}
    steps = [int(e["env_steps"]) for e in episodes]
    assert steps == sorted(steps) and steps[-1] > 128


class LateKeyLatentSWPPO(LatentSWPPO):
    """LatentSWPPO whose diagnostics gain a key from the third update on (replacing the real ones, if any)."""

    def train(self) -> None:
        updates = self._n_updates
        super().train()
        if self._n_updates > updates:
            self.train_diagnostics = {"fake/n": float(self._n_updates), "fake/steps": float(self.num_timesteps)}
            if self._n_updates >= 6:
                self.train_diagnostics["fake/late"] = 1.0


def test_diagnostics_csv_has_one_row_per_update_new_keys_and_resume(tmp_path, monkeypatch):
    monkeypatch.setitem(learning_curves.ALGORITHMS, "latent_swppo", LateKeyLatentSWPPO)
    args = tiny_args(tmp_path, "latent_swppo", total=128, eval_every=0)
    learning_curves.run(args)
    path = learning_curves.diagnostics_csv(run_files(args, "latent_swppo")[0])
    rows = read_csv(path)
    assert list(rows[0]) == ["env_steps", "n_updates", "fake/n", "fake/steps"]
    # seed phase of 64 steps, then a train() of collect_interval = 2 updates after every rollout of 64 steps
    assert [(r["env_steps"], r["n_updates"], r["fake/n"]) for r in rows] == [("64", "2", "2.0"), ("128", "4", "4.0")]
    with open(path, "a", newline="") as file:  # a row of a lost session, past the checkpoint
        csv.writer(file).writerow([192, 6, -1.0, 192.0])

    learning_curves.run(tiny_args(tmp_path, "latent_swppo", total=256, eval_every=0))
    rows = read_csv(path)
    assert list(rows[0]) == ["env_steps", "n_updates", "fake/late", "fake/n", "fake/steps"]  # the union, sorted
    assert [(r["env_steps"], r["n_updates"], r["fake/n"]) for r in rows] == [
        ("64", "2", "2.0"),
        ("128", "4", "4.0"),
        ("192", "6", "6.0"),
        ("256", "8", "8.0"),  # the last train(), at the end of training
    ]
    assert [r["fake/late"] for r in rows] == ["", "", "1.0", "1.0"]
    assert all(float(r["fake/steps"]) == float(r["env_steps"]) for r in rows)


def test_diagnostics_of_the_real_latent_swppo(tmp_path):
    args = tiny_args(tmp_path, "latent_swppo", total=128, eval_every=0)
    assert isinstance(learning_curves.make_model("latent_swppo", args, 0).train_diagnostics, dict)
    learning_curves.run(args)
    rows = read_csv(learning_curves.diagnostics_csv(run_files(args, "latent_swppo")[0]))
    assert [(r["env_steps"], r["n_updates"]) for r in rows] == [("64", "2"), ("128", "4")]
    assert {"train/approx_kl", "train/value_loss"} <= set(rows[0]) and any(k.startswith("world_model/") for k in rows[0])
    assert all(np.isfinite(float(rows[-1][k])) for k in ("train/approx_kl", "train/value_loss"))


def test_diagnostics_resume_drops_updates_the_checkpoint_does_not_hold(tmp_path):
    # a checkpoint at the last step of a rollout is saved before that rollout's train(): its row has the checkpoint's
    # env steps but updates the resumed model never made
    path = str(tmp_path / "run.diagnostics.csv")
    with open(path, "w", newline="") as file:
        csv.writer(file).writerows([["env_steps", "n_updates", "a"], [64, 2, 0.5], [128, 4, 0.25], [192, 6, 0.125]])
    logger = learning_curves.DiagnosticsLogger(path, keep_up_to=128, keep_updates_up_to=2)
    assert read_csv(path) == [{"env_steps": "64", "n_updates": "2", "a": "0.5"}]
    logger.model = SimpleNamespace(_n_updates=2, num_timesteps=128, train_diagnostics={"a": 1.0})
    logger._on_training_start()
    logger.model._n_updates, logger.model.num_timesteps = 4, 192
    logger._on_rollout_start()
    assert [r["n_updates"] for r in read_csv(path)] == ["2", "4"]


def test_no_diagnostics_file_without_train_diagnostics(tmp_path):
    logger = learning_curves.DiagnosticsLogger(str(tmp_path / "run.diagnostics.csv"))
    logger.model = SimpleNamespace(_n_updates=0, num_timesteps=0)
    logger._on_training_start()
    logger.model._n_updates, logger.model.num_timesteps = 4, 64
    logger._on_rollout_start()
    logger._on_training_end()
    assert not os.path.exists(tmp_path / "run.diagnostics.csv")


def test_summary_reports_the_last_evaluation_marked_best(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    for seed, best_step in ((0, 200), (1, 100)):
        name = learning_curves.run_name("ppo", ENV, seed)
        learning_curves.write_rows(
            str(runs / f"{name}.csv"),
            [
                dict(
                    algo="ppo",
                    env=ENV,
                    seed=seed,
                    env_steps=s,
                    wall_time_s=s,
                    ep_return_mean=1.0,
                    ep_cost_mean=0.0,
                    cost_rate=0.0,
                )
                for s in (100, 200, 300)
            ],
        )
        with open(runs / f"{name}.eval.csv", "w", newline="") as file:
            writer = csv.DictWriter(file, learning_curves.EVAL_COLUMNS)
            writer.writeheader()
            for step in (100, 200, 300):
                score = 10.0 + seed if step == best_step else float(step == 100)
                writer.writerow(
                    dict(
                        env_steps=step,
                        ep_return_mean=score,
                        ep_return_std=0,
                        ep_cost_mean=0,
                        route_progress_mean=0.5,
                        new_best=int(step <= best_step),
                        eval_time_s=1,
                    )
                )
    row = learning_curves.summary(str(tmp_path), ENV).splitlines()[4]
    cells = [c.strip() for c in row.split("|")]
    assert cells[-4:-1] == ["10.50 ± 0.50", "200, 100", "0.00 ± 0.00"]
    assert cells[4] == "1.00 ± 0.00"  # the final training return


@pytest.mark.parametrize("algo", ["ppo", "latent_swppo"])
def test_env_config_reaches_the_training_and_evaluation_envs(tmp_path, algo):
    args = tiny_args(tmp_path, algo, env_config={"reward_completion_discount": 0.99})
    for env in (learning_curves.make_env(algo, args, 0), learning_curves.make_eval_env(algo, args)):
        (config,) = env.env_method("reward_config")
        assert config.completion_discount == 0.99
        assert env.observation_space.shape[-2:] == (32, 32) or env.observation_space.shape[:2] == (32, 32)
        env.close()
    default = learning_curves.make_env(algo, tiny_args(tmp_path, algo), 0)
    assert default.env_method("reward_config")[0].completion_discount == 1.0
    default.close()


@pytest.mark.parametrize("algo", ["ppo", "latent_swppo"])
def test_train_env_config_reaches_the_training_envs_only(tmp_path, algo):
    args = tiny_args(
        tmp_path, algo, env_config={"bev_speed_channel": True}, train_env_config={"reward_completion_discount": 0.99}
    )
    train, evaluation = learning_curves.make_env(algo, args, 0), learning_curves.make_eval_env(algo, args)
    assert train.env_method("reward_config")[0].completion_discount == 0.99
    assert evaluation.env_method("reward_config")[0].completion_discount == 1.0  # the scenario's own reward
    assert train.observation_space == evaluation.observation_space  # --env-config reaches both (the speed channel)
    assert train.env_method("get_wrapper_attr", "config")[0]["bev_speed_channel"] is True
    train.close()
    evaluation.close()


def test_curve_rows_land_in_the_file_at_the_path_even_after_it_was_replaced(tmp_path):
    # A git checkout or stash replaces a tracked CSV under a running benchmark; rows written to an open handle then
    # go to the unlinked file and are lost. Every row must reach whatever file is at the path now.
    path = str(tmp_path / "run.csv")
    logger = learning_curves.CurveLogger(path, "ppo", "SafeBEV-LaneKeep-v0", 0, log_every=100)
    logger.num_timesteps = 100
    logger.write()
    with open(path + ".new", "w") as file, open(path) as old:
        file.write(old.read())
    os.replace(path + ".new", path)  # what git does to a checked-out file
    logger.num_timesteps = 200
    logger.write()
    rows = learning_curves.read_rows(path)
    assert [int(r["env_steps"]) for r in rows] == [100, 200]
    assert tuple(rows[0]) == tuple(learning_curves.COLUMNS)
