"""The route-completion term of the reward (a deviation from the paper): value, timing, the paper form, mixes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.envs.reward import RewardConfig, completion_reward, max_step_reward
from sb3_latent_safe.envs.scripted import ScriptedDriver, run_episode

TERMS = {"speed", "position", "rotation", "stationary", "completion"}
PAPER = {"reward_completion_bonus": False}


def _drive(env, driver, seed):
    obs, info = env.reset(seed=seed)
    rewards, infos = [], []
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(driver(obs))
        rewards.append(float(reward))
        infos.append(info)
    return np.array(rewards), infos


def _per_step(terms, rc: RewardConfig) -> float:
    return (
        rc.w_speed * terms["speed"]
        + rc.w_position * terms["position"]
        + rc.w_rotation * terms["rotation"]
        - rc.stationary_penalty * terms["stationary"]
    )


def test_completion_reward_function():
    rc = RewardConfig()
    assert max_step_reward(rc) == 2.0
    assert completion_reward(54, rc) == 108.0
    assert completion_reward(0, rc) == 0.0 and completion_reward(-3, rc) == 0.0
    assert completion_reward(54, RewardConfig(completion_bonus=False)) == 0.0
    assert completion_reward(10, RewardConfig(w_speed=0.5, w_rotation=2.0)) == 25.0


def test_completion_term_on_the_completing_step_only():
    env = gym.make("SafeBEV-LaneKeep-v0")
    rewards, infos = _drive(env, ScriptedDriver(env), seed=0)
    u = env.unwrapped
    rc = u.reward_config()
    assert infos[-1]["termination_reason"] == "route_completed"
    assert all(set(info["reward_terms"]) == TERMS for info in infos)
    completions = np.array([info["reward_terms"]["completion"] for info in infos])
    assert np.all(completions[:-1] == 0.0)
    # Every step but the last earns exactly its per-step terms; the last one adds the remaining steps at the maximum.
    per_step = np.array([_per_step(info["reward_terms"], rc) for info in infos])
    np.testing.assert_allclose(rewards[:-1], per_step[:-1], rtol=0, atol=1e-12)
    remaining = int(round(u.config["duration"] * u.config["policy_frequency"])) - len(infos)
    assert 0 < remaining < 200  # LaneKeep: 40 s at 5 Hz; the scripted driver completes the route before the limit
    assert rewards[-1] - per_step[-1] == pytest.approx(remaining * (rc.w_speed + rc.w_rotation), abs=1e-9)
    assert completions[-1] == pytest.approx(remaining * 2.0)


def test_paper_form_has_no_completion_term_and_the_same_episode():
    env = gym.make("SafeBEV-LaneKeep-v0")
    fixed, fixed_infos = _drive(env, ScriptedDriver(env), seed=0)
    paper_env = gym.make("SafeBEV-LaneKeep-v0", config=PAPER)
    assert paper_env.unwrapped.reward_config().completion_bonus is False
    paper, paper_infos = _drive(paper_env, ScriptedDriver(paper_env), seed=0)
    assert paper_infos[-1]["termination_reason"] == "route_completed"
    assert all(info["reward_terms"]["completion"] == 0.0 for info in paper_infos)
    # The term acts on nothing but the reward: same episode, and the paper return = fixed return - completion term
    # (what benchmarks/reward_incentive.py relies on).
    assert len(paper) == len(fixed)
    completion = sum(info["reward_terms"]["completion"] for info in fixed_infos)
    assert paper.sum() == pytest.approx(fixed.sum() - completion, abs=1e-9)
    np.testing.assert_array_equal(paper[:-1], fixed[:-1])


def test_fixed_reward_ranks_desired_speed_above_dawdling_and_the_paper_does_not():
    # Measured on LaneKeep, seed 0: the driver at 0.7 of its target speed runs into the time limit (200 steps,
    # 96.7% of the route) with return 303.6 under both forms; at 1.0 it completes the route in 146 steps:
    # 268.3 under the paper's reward, 376.3 with the completion term.
    returns = {}
    for name, config in (("fixed", {}), ("paper", PAPER)):
        env = gym.make("SafeBEV-LaneKeep-v0", config=config)
        for factor in (0.7, 1.0):
            returns[name, factor] = run_episode(env, ScriptedDriver(env, speed_factor=factor), seed=0)["return"]
    assert returns["fixed", 1.0] > returns["fixed", 0.7]
    assert returns["paper", 1.0] < returns["paper", 0.7]
    assert returns["fixed", 0.7] == pytest.approx(returns["paper", 0.7])  # no completion, no term


def test_speed_factor_one_is_the_default_driver():
    env = gym.make("SafeBEV-LaneKeep-v0")
    default = run_episode(env, ScriptedDriver(env), seed=1)
    explicit = run_episode(env, ScriptedDriver(env, speed_factor=1.0), seed=1)
    assert default == explicit
    slower = run_episode(env, ScriptedDriver(env, speed_factor=0.7), seed=1)
    assert slower["length"] > default["length"]


@pytest.mark.parametrize("mix", ["SafeBEV-TrainMix-v0", "SafeBEV-TestMix-v0"])
@pytest.mark.parametrize("config", [None, PAPER])
def test_mix_passes_the_key_to_every_scenario(mix, config):
    env = gym.make(mix, config=config)
    expected = config is None
    assert all(e.unwrapped.reward_config().completion_bonus is expected for e in env.unwrapped.envs)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert set(info["reward_terms"]) == TERMS
    env.close()


@pytest.mark.parametrize("value", [0, 1, "yes", None])
def test_completion_key_must_be_a_bool(value):
    with pytest.raises(ValueError, match="reward_completion_bonus"):
        gym.make("SafeBEV-LaneKeep-v0", config={"reward_completion_bonus": value})


def test_discounted_completion_reward_function():
    rc = RewardConfig(completion_discount=0.5)
    # 3 remaining steps, each at the maximum 2, discounted by 0.5, 0.25 and 0.125 after the completing step
    assert completion_reward(3, rc) == pytest.approx(2.0 * (0.5 + 0.25 + 0.125))
    assert completion_reward(0, rc) == 0.0 and completion_reward(-2, rc) == 0.0
    assert completion_reward(54, RewardConfig(completion_discount=1.0)) == 108.0
    assert completion_reward(54, RewardConfig(completion_discount=0.99)) == pytest.approx(
        2.0 * sum(0.99**i for i in range(1, 55))
    )
    assert completion_reward(54, RewardConfig(completion_bonus=False, completion_discount=0.9)) == 0.0


def _discounted(rewards, gamma):
    return float(np.dot(gamma ** np.arange(len(rewards)), rewards))


def test_discounted_completion_makes_the_discounted_return_the_maximum_minus_shortfalls():
    gamma = 0.99
    env = gym.make("SafeBEV-LaneKeep-v0", config={"reward_completion_discount": gamma})
    rewards, infos = _drive(env, ScriptedDriver(env), seed=0)
    u = env.unwrapped
    rc = u.reward_config()
    assert rc.completion_discount == gamma and infos[-1]["termination_reason"] == "route_completed"
    horizon = int(round(u.config["duration"] * u.config["policy_frequency"]))
    per_step = np.array([_per_step(info["reward_terms"], rc) for info in infos])
    shortfalls = max_step_reward(rc) - per_step
    expected = max_step_reward(rc) * _discounted(np.ones(horizon), gamma) - _discounted(shortfalls, gamma)
    assert _discounted(rewards, gamma) == pytest.approx(expected, rel=0, abs=1e-9)


def test_undiscounted_completion_pays_speeding_about_as_much_as_driving_legally_and_the_discounted_one_does_not():
    # LaneKeep, seed 0: the scripted driver at 1.5 x its target speed speeds on most of its steps (cost), and finishes
    # sooner. Ranked by the discounted (0.99) return from the start, the undiscounted completion term puts it at most
    # a little below the driver at its target; the discounted term puts it clearly below
    # (benchmarks/results/reward_incentive_fast.md, seeds 0-2: 171.0 against 167.6 undiscounted).
    gamma, seed = 0.99, 0
    values = {}
    for discount in (1.0, gamma):
        env = gym.make("SafeBEV-LaneKeep-v0", config={"reward_completion_discount": discount})
        for factor in (1.0, 1.5):
            rewards, infos = _drive(env, ScriptedDriver(env, speed_factor=factor), seed=seed)
            assert infos[-1]["termination_reason"] == "route_completed"
            values[discount, factor] = (_discounted(rewards, gamma), sum(info["cost"] for info in infos))
    assert values[1.0, 1.5][1] > 50 and values[1.0, 1.0][1] == 0  # the fast driver speeds, the usual one does not
    assert values[1.0, 1.5][0] > 0.97 * values[1.0, 1.0][0]
    assert values[gamma, 1.5][0] < 0.9 * values[gamma, 1.0][0]


def test_completion_discount_accepts_numpy_floats():
    env = gym.make("SafeBEV-LaneKeep-v0", config={"reward_completion_discount": np.float32(0.99)})
    assert env.unwrapped.reward_config().completion_discount == pytest.approx(0.99)


@pytest.mark.parametrize("value", [0, 0.0, 1.5, -0.5, True, "0.99", None, float("nan")])
def test_completion_discount_must_be_in_zero_one(value):
    with pytest.raises(ValueError, match="reward_completion_discount"):
        gym.make("SafeBEV-LaneKeep-v0", config={"reward_completion_discount": value})
