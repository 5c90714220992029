"""The named LatentSWPPO presets: fresh copies per model, and the quick LaneKeep preset is the ablation's chosen row."""

import importlib
import json
import os
import pathlib
import shlex
import sys

import gymnasium as gym
import pytest

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe import LatentSWPPO
from sb3_latent_safe.common.latent.world_model import WorldModelConfig
from sb3_latent_safe.latent_swppo.presets import PRESETS, QUICK_LANEKEEP, TRAINMIX_BENCHMARK

BENCHMARKS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")


def test_every_call_gives_fresh_dicts():
    first = QUICK_LANEKEEP.kwargs()
    first["policy_kwargs"]["action_dist"] = "beta"
    first["world_model_kwargs"]["belief_size"] = 1
    QUICK_LANEKEEP.env_kwargs()["config"]["bev_size"] = 64
    second = QUICK_LANEKEEP.kwargs(learning_rate=1.0)
    assert "action_dist" not in second["policy_kwargs"] and second["world_model_kwargs"]["belief_size"] == 64
    assert second["learning_rate"] == 1.0 and QUICK_LANEKEEP.kwargs()["learning_rate"] == 1e-4
    assert QUICK_LANEKEEP.env_kwargs() == {"config": {"bev_size": 32, "bev_speed_channel": True}}
    assert PRESETS["quick-lanekeep"] is QUICK_LANEKEEP


def test_training_only_keys_reach_the_training_env_and_not_the_evaluation():
    from sb3_latent_safe.latent_swppo.presets import Preset

    preset = Preset("SafeBEV-LaneKeep-v0", {"bev_size": 32}, 10, train_env_config={"start_speed_range": [0.6, 1.2]})
    assert preset.env_kwargs() == {"config": {"bev_size": 32}}
    train = preset.train_env_kwargs()
    assert train == {"config": {"bev_size": 32, "start_speed_range": [0.6, 1.2]}}
    train["config"]["start_speed_range"][0] = 9.0  # a fresh copy every call
    assert preset.train_env_kwargs()["config"]["start_speed_range"] == [0.6, 1.2]
    env = gym.make(preset.env_id, **preset.train_env_kwargs())
    assert tuple(env.unwrapped.config["start_speed_range"]) == (0.6, 1.2)
    env.close()


def test_quick_lanekeep_is_the_ablation_row_it_came_from(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    monkeypatch.setattr(sys, "argv", ["ablation.py"])
    ablation = importlib.import_module("ablation")
    name = "s0.4_lr1e-4_minibatch_disc_spd_wm3_vstart_lag0.02"
    row = {**ablation.BASE, **ablation.row_overrides(name)}
    # the row spells one minibatch of all imagined states as its size, the preset as None (the whole batch)
    assert row.pop("batch_size") == ablation.IMAGINED == 16 * 16 * 15
    # the env: the row's observation keys in training and evaluation, the rest in training only
    observation = ablation.row_observation_config(name)
    assert QUICK_LANEKEEP.env_config == {"bev_size": ablation.BEV_SIZE, **observation}
    training = ablation.row_env_config(name)
    assert QUICK_LANEKEEP.train_env_config == {k: v for k, v in training.items() if k not in observation}
    env = gym.make(QUICK_LANEKEEP.env_id, **QUICK_LANEKEEP.env_kwargs())
    from_row = LatentSWPPO("BEVPolicy", env, device="cpu", **row)
    from_preset = LatentSWPPO("BEVPolicy", env, device="cpu", **QUICK_LANEKEEP.kwargs())
    assert QUICK_LANEKEEP.algo_kwargs["batch_size"] is None
    for name in row:
        assert getattr(from_row, name) == getattr(from_preset, name), name
    assert from_row.policy_kwargs == from_preset.policy_kwargs
    assert from_row.policy.state_dict().keys() == from_preset.policy.state_dict().keys()
    env.close()


def test_disc_rows_change_the_env_and_nothing_else(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    ablation = importlib.import_module("ablation")
    assert ablation.row_env_config("s0.4_lr3e-5") == {}
    assert ablation.row_env_config("s0.4_lr3e-5_disc") == {"reward_completion_discount": 0.99}
    assert ablation.row_overrides("s0.4_lr3e-5_disc") == ablation.row_overrides("s0.4_lr3e-5")
    argv = ablation.learning_curves_argv("s0.4_lr3e-5_disc", 0, ablation.parse_args([]))
    assert argv[argv.index("--env-config") + 1] == '{"reward_completion_discount": 0.99}'
    assert "--env-config" not in ablation.learning_curves_argv("s0.4_lr3e-5", 0, ablation.parse_args([]))


def test_spd_rows_add_the_speed_channel_to_training_and_evaluation(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    ablation = importlib.import_module("ablation")
    assert ablation.row_overrides("s0.4_lr3e-5_disc_spd") == ablation.row_overrides("s0.4_lr3e-5")
    assert ablation.row_env_config("s0.4_lr3e-5_disc_spd") == {"bev_speed_channel": True, "reward_completion_discount": 0.99}
    # the evaluation env gets the observation keys only: it is scored on the default reward
    assert ablation.row_observation_config("s0.4_lr3e-5_disc_spd") == {"bev_speed_channel": True}
    assert ablation.row_observation_config("s0.4_lr3e-5_disc") == {}
    both = {"bev_speed_channel": True, "bev_time_channel": True}
    assert ablation.row_observation_config("s0.4_lr3e-5_disc_spd_time") == both
    assert ablation.row_overrides("s0.4_lr3e-5_minibatch_disc_spd_time_wm3") == ablation.row_overrides(
        "s0.4_lr3e-5_minibatch_disc_spd_wm3"
    )
    assert ablation.row_observation_config("s0.4_lr3e-5_end6") == {"bev_route_end_marker": 6.0}
    assert ablation.row_overrides("s0.4_lr3e-5_end6") == ablation.row_overrides("s0.4_lr3e-5")
    for bad in ("s0.4_lr3e-5_end", "s0.4_lr3e-5_endx", "s0.4_lr3e-5_end0"):
        with pytest.raises(ValueError, match="end<metres>"):
            ablation.learning_curves_argv(bad, 0, ablation.parse_args([]))


def test_wm_rows_multiply_the_world_model_updates_and_keep_the_actor_steps(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    ablation = importlib.import_module("ablation")
    base, wm3 = ablation.row_overrides("s0.4_lr3e-5"), ablation.row_overrides("s0.4_lr3e-5_disc_spd_wm3")
    assert (base.get("collect_interval", ablation.BASE["collect_interval"]), base["policy_update_interval"]) == (40, 1)
    assert (wm3["collect_interval"], wm3["policy_update_interval"]) == (120, 3)
    # actor steps per env step: collect_interval / policy_update_interval, the same
    assert wm3["collect_interval"] / wm3["policy_update_interval"] == 40 / base["policy_update_interval"]
    # s0.2: half the actor steps of s0.4 (one per 2 world-model updates; 6 at wm3)
    assert ablation.row_overrides("s0.2_lr3e-5_minibatch_disc_spd_wm3")["policy_update_interval"] == 6
    schedule = ("collect_interval", "policy_update_interval")
    assert {k: v for k, v in wm3.items() if k not in schedule} == {k: v for k, v in base.items() if k not in schedule}
    for bad in ("s0.4_lr3e-5_wm", "s0.4_lr3e-5_wm0", "s0.4_lr3e-5_wmx"):
        with pytest.raises(ValueError, match="unknown part"):
            ablation.row_overrides(bad)


def test_alpha_rows_set_the_class_k_slope_and_refuse_values_outside_its_range(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    ablation = importlib.import_module("ablation")
    base = ablation.row_overrides("s0.4_lr3e-5_disc_spd_wm3")
    row = ablation.row_overrides("s0.4_lr3e-5_disc_spd_wm3_alpha0.5")
    assert row == {**base, "alpha": 0.5}
    assert ablation.row_overrides("s0.4_lr3e-5_alpha1")["alpha"] == 1.0
    for bad in ("s0.4_lr3e-5_alpha", "s0.4_lr3e-5_alpha0", "s0.4_lr3e-5_alpha1.5", "s0.4_lr3e-5_alphax"):
        with pytest.raises(ValueError, match="alpha<a> with a in"):
            ablation.row_overrides(bad)


def test_symlog_rows_change_the_reward_head_alone_and_combine_with_cpw(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    ablation = importlib.import_module("ablation")
    base = ablation.row_overrides("s0.4_lr3e-5_minibatch_disc_spd_wm3_alpha1")
    row = ablation.row_overrides("s0.4_lr3e-5_minibatch_disc_spd_wm3_alpha1_symlog")
    assert "world_model_kwargs" not in base  # the row runs on BASE's world model
    assert row == {**base, "world_model_kwargs": {**ablation.BASE["world_model_kwargs"], "reward_transform": "symlog"}}
    both = ablation.row_overrides("s0.4_lr3e-5_cpw10_symlog")["world_model_kwargs"]
    assert both["cost_pos_weight"] == 10.0 and both["reward_transform"] == "symlog"
    WorldModelConfig(**both)  # a valid world-model config


def test_vstart_rows_vary_the_training_start_speed_only(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    ablation = importlib.import_module("ablation")
    row = "s0.4_lr3e-5_minibatch_disc_spd_wm3_vstart"
    assert ablation.row_overrides(row) == ablation.row_overrides("s0.4_lr3e-5_minibatch_disc_spd_wm3")
    assert ablation.row_env_config(row) == {
        "bev_speed_channel": True,
        "reward_completion_discount": 0.99,
        "start_speed_range": [0.3, 1.3],
    }
    assert ablation.row_observation_config(row) == {"bev_speed_channel": True}  # evaluated from the fixed start
    centred = ablation.row_env_config("s0.4_lr3e-5_minibatch_disc_spd_wm3_vstart0.6-1.2")
    assert centred["start_speed_range"] == [0.6, 1.2]
    for bad in ("vstart1.2-0.6", "vstartx", "vstart0.5-3"):
        with pytest.raises(ValueError, match="vstart<low>-<high>"):
            ablation.learning_curves_argv(f"s0.4_lr3e-5_{bad}", 0, ablation.parse_args([]))


def test_dyn_rows_set_the_dynamics_gradient_only(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    ablation = importlib.import_module("ablation")
    base = ablation.row_overrides("s0.4_lr3e-5_disc_spd")
    assert ablation.row_overrides("s0.4_lr3e-5_disc_spd_dyn1") == {**base, "dynamics_coef": 1.0}
    assert ablation.row_env_config("s0.4_lr3e-5_disc_spd_dyn1") == ablation.row_env_config("s0.4_lr3e-5_disc_spd")


def test_maxstd_rows_cap_the_actor_std_and_change_nothing_else(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    ablation = importlib.import_module("ablation")
    base = ablation.row_overrides("s0.4_lr3e-5_minibatch_disc_spd_time_wm3")
    row = ablation.row_overrides("s0.4_lr3e-5_minibatch_disc_spd_time_wm3_maxstd0.5")
    assert "max_std" not in base["policy_kwargs"]
    assert row == {**base, "policy_kwargs": {**base["policy_kwargs"], "max_std": 0.5}}
    assert row["policy_kwargs"]["action_dist"] == "bounded_normal"


def test_trainmix_benchmark_preset_builds_the_benchmark_model(monkeypatch):
    monkeypatch.syspath_prepend(BENCHMARKS)
    monkeypatch.setattr(sys, "argv", ["learning_curves.py"])
    learning_curves = importlib.import_module("learning_curves")
    assert learning_curves.parse_args([]).latent_kwargs == TRAINMIX_BENCHMARK.kwargs()
    env = gym.make(TRAINMIX_BENCHMARK.env_id, **TRAINMIX_BENCHMARK.env_kwargs())
    model = LatentSWPPO("BEVPolicy", env, device="cpu", **TRAINMIX_BENCHMARK.kwargs())
    assert env.observation_space.shape == (64, 64, 4)  # RGB and the speed channel
    assert tuple(model.policy.world_model.config.encoder_channels) == (16, 32, 64, 128)
    assert model.policy.world_model.config.cost_pos_weight == 1.0
    assert model.batch_size == 3840 and model.n_epochs == 1 and model.learning_rate == 1e-4
    assert (model.collect_interval, model.policy_update_interval, model.cost_rate_limit) == (60, 3, 0.02)
    env.close()


def test_trainmix_benchmark_preset_is_what_the_committed_trainmix_runs_trained_with(monkeypatch):
    # each run's commands.txt holds the command line of every session that trained it
    monkeypatch.syspath_prepend(BENCHMARKS)
    monkeypatch.setattr(sys, "argv", ["learning_curves.py"])
    learning_curves = importlib.import_module("learning_curves")
    runs = pathlib.Path(BENCHMARKS) / "results" / "learning_curves_30k_kp" / "runs"
    commands = sorted(runs.glob("latent_swppo_*.commands.txt"))
    assert commands
    for path in commands:
        for line in path.read_text().splitlines():
            argv = shlex.split(line.split("python benchmarks/learning_curves.py", 1)[1])
            args = learning_curves.parse_args(argv)
            assert args.latent_kwargs == TRAINMIX_BENCHMARK.kwargs(), path.name
            assert {"bev_size": args.bev_size, **args.env_config} == TRAINMIX_BENCHMARK.env_config
            assert args.train_env_config == TRAINMIX_BENCHMARK.train_env_config


def test_world_model_speed_benchmark_times_the_preset_world_model(monkeypatch):
    # benchmarks/world_model_speed.py keeps a copy (its base worktree may predate the preset): the copy must not drift
    monkeypatch.syspath_prepend(BENCHMARKS)
    monkeypatch.setattr(sys, "argv", ["world_model_speed.py"])
    world_model_speed = importlib.import_module("world_model_speed")
    assert TRAINMIX_BENCHMARK.kwargs()["world_model_kwargs"] == world_model_speed.BENCHMARK_WORLD_MODEL


def test_ablation_rows_take_nothing_from_the_trainmix_preset(monkeypatch):
    # learning_curves.py merges --latent-kwargs into TRAINMIX_BENCHMARK: a key the row leaves out would come from the
    # preset and change with it (lagrangian_kp 10 reached the LaneKeep rows that way when the preset adopted it)
    monkeypatch.syspath_prepend(BENCHMARKS)
    monkeypatch.setattr(sys, "argv", ["ablation.py"])
    ablation = importlib.import_module("ablation")
    learning_curves = importlib.import_module("learning_curves")
    rows = {"s0.4_lr1e-4_minibatch_disc_spd_wm3_vstart": None, "s0.4_lr1e-4_minibatch_disc_spd_wm3_vstart_lag0.02": 0.02}
    for row, limit in rows.items():
        argv = ablation.learning_curves_argv(row, 0, ablation.parse_args([]))
        merged = learning_curves.parse_args(argv).latent_kwargs
        assert merged == json.loads(argv[argv.index("--latent-kwargs") + 1])
        assert merged["cost_rate_limit"] == limit and merged["lagrangian_kp"] == 0.0
    monkeypatch.delitem(ablation.BASE, "lagrangian_kp")
    with pytest.raises(ValueError, match=r"BASE does not set \['lagrangian_kp'\]"):
        ablation.learning_curves_argv("s0.4_lr3e-5", 0, ablation.parse_args([]))
