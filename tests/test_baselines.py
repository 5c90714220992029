"""Baselines and ablations: PPOLagrangian, RoachPPO, SWPPO (runs, save/load, their special behaviour, arguments)."""

import json
import os
import pathlib
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import SMALL_FRAMES, recorded, tiny_cnn
from helpers import lanekeep as lanekeep_env
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe import SWPPO, PPOLagrangian, RoachPPO
from sb3_latent_safe.algorithms import ALGORITHMS
from sb3_latent_safe.common.cost_rollout_buffer import CostRolloutBuffer
from sb3_latent_safe.common.monitor import CostMonitor, make_cost_vec_env
from sb3_latent_safe.common.torch_layers import BEVCNN
from sb3_latent_safe.roach_ppo import BetaDistribution
from sb3_latent_safe.roach_ppo.roach_ppo import PRIOR_ACCELERATE, PRIOR_BRAKE

ALGOS = [PPOLagrangian, RoachPPO, SWPPO]
TINY_CNN = tiny_cnn()
TINY = dict(n_steps=64, batch_size=32, n_epochs=1, policy_kwargs=TINY_CNN, device="cpu")
EXTRA_KEYS = {
    PPOLagrangian: {"safety/lagrangian", "train/cost_value_loss"},
    RoachPPO: {"train/exploration_loss", "train/exploration_brake_fraction"},
    SWPPO: {"safety/penalty_mean", "safety/derivative_term", "safety/unsafe_fraction"},
}


pytestmark = pytest.mark.usefixtures("one_thread_per_module")


def lanekeep(n_envs: int = 1, seed: int = 0, n_stack: int = 2):
    return VecFrameStack(lanekeep_env(n_envs=n_envs, seed=seed), n_stack=n_stack)


class ToyCostEnv(gym.Env):
    """
    A vector-observation env whose costs and info flags the test sets: ``cost`` on every step, ``must_stop`` on
    every step, ``reason`` at the end of each ``length``-step episode; reward = the action's first component.
    """

    def __init__(self, length: int = 10, cost: float = 1.0, must_stop: bool = False, reason: str | None = None):
        self.observation_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.length, self.cost, self.must_stop, self.reason = length, cost, must_stop, reason
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        terminated = self.t >= self.length and self.reason is not None
        truncated = self.t >= self.length and self.reason is None
        blocked = int(terminated and self.reason == "stalled")
        info = {
            "cost": float(self.cost),
            "must_stop": self.must_stop,
            "termination_reason": self.reason if terminated else None,
            "infractions": {"agent_blocked": blocked},
        }
        obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return obs, float(np.clip(action[0], -1, 1)), terminated, truncated, info


def toy_vec_env(n_envs: int = 1, **kwargs):
    return DummyVecEnv([lambda: CostMonitor(ToyCostEnv(**kwargs)) for _ in range(n_envs)])


TOY = dict(n_steps=40, batch_size=40, n_epochs=1, policy_kwargs=dict(net_arch=[16]), device="cpu")


# ----- every class ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_runs_on_lanekeep_and_logs_costs(algo):
    model = algo("CnnPolicy", lanekeep(), seed=0, **TINY)
    recorder = recorded(model)
    model.learn(128)
    assert model.num_timesteps == 128
    assert {"rollout/ep_cost_mean", "rollout/cost_rate", "train/policy_gradient_loss", "train/value_loss"} <= recorder.keys
    assert EXTRA_KEYS[algo] <= recorder.keys, EXTRA_KEYS[algo] - recorder.keys


@pytest.mark.parametrize("algo", ALGOS)
def test_runs_with_nature_cnn_on_highway_frames(algo):
    # stock CnnPolicy defaults (NatureCNN on 64 px frames), frame stacking, two envs
    env = VecFrameStack(make_cost_vec_env("SafeBEV-Highway-v0", n_envs=2, seed=0), n_stack=2)
    model = algo(
        "CnnPolicy",
        env,
        n_steps=16,
        batch_size=16,
        n_epochs=1,
        policy_kwargs=dict(features_extractor_kwargs=dict(features_dim=32)),
        seed=0,
        device="cpu",
    )
    model.learn(32)
    assert model.num_timesteps == 32


@pytest.mark.parametrize("algo", ALGOS)
def test_single_gym_env_gets_a_cost_monitor(algo):
    model = algo("MlpPolicy", ToyCostEnv(), seed=0, **TOY)
    recorder = recorded(model)
    model.learn(40)
    assert recorder.dumps[-1]["rollout/ep_cost_mean"] == pytest.approx(10.0)  # 10 steps of cost 1


@pytest.mark.parametrize("algo", ALGOS)
def test_save_load_exact(tmp_path, algo):
    model = algo("CnnPolicy", lanekeep(), seed=0, **TINY)
    model.learn(128)
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model", device="cpu")  # no env needed
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    names, _ = model._get_torch_save_params()
    for name in names:
        if name.endswith("optimizer"):
            a = model.policy.__dict__[name.split(".")[1]].state_dict()
            b = loaded.policy.__dict__[name.split(".")[1]].state_dict()
            assert a["param_groups"] == b["param_groups"], name
            for key, state in a["state"].items():
                for k, v in state.items():
                    assert th.equal(v, b["state"][key][k]), (name, key, k)
    obs = model.env.reset()
    for deterministic in (True, False):
        th.manual_seed(1)
        a, _ = model.predict(obs, deterministic=deterministic)
        th.manual_seed(1)
        b, _ = loaded.predict(obs, deterministic=deterministic)
        np.testing.assert_array_equal(a, b)
    if algo is PPOLagrangian:
        assert loaded.lagrangian == model.lagrangian and loaded._lagrangian_integral == model._lagrangian_integral
    loaded.set_env(lanekeep(seed=1))
    loaded.learn(64)  # goes on training


@pytest.mark.parametrize("algo", [PPOLagrangian, SWPPO])
def test_discrete_actions(algo):
    class Discrete(ToyCostEnv):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Discrete(3)

        def step(self, action):
            return super().step(np.array([float(action) - 1.0, 0.0]))

    model = algo("MlpPolicy", Discrete(), seed=0, **TOY)
    model.learn(80)
    assert model.num_timesteps == 80


def test_algorithm_table_and_exports():
    assert ALGORITHMS["ppo_lagrangian"] is PPOLagrangian
    assert ALGORITHMS["roach_ppo"] is RoachPPO
    assert ALGORITHMS["swppo"] is SWPPO
    for algo in ALGOS:
        assert set(algo.policy_aliases) == {"MlpPolicy", "CnnPolicy"}
        # PPO's signature first, positionally too
        model = algo("MlpPolicy", ToyCostEnv(), 1e-3, 40, 20, device="cpu")
        assert (model.learning_rate, model.n_steps, model.batch_size) == (1e-3, 40, 20)


# ----- cost rollout buffer ----------------------------------------------------------------------------------------


def test_cost_gae_matches_reward_gae_on_the_same_numbers():
    rng = np.random.default_rng(0)
    space = spaces.Box(-1, 1, (2,), dtype=np.float32)
    buffer = CostRolloutBuffer(6, space, space, device="cpu", gae_lambda=0.9, gamma=0.95, n_envs=2)
    for _ in range(6):
        costs, values = rng.random(2).astype(np.float32), rng.random(2).astype(np.float32)
        starts = rng.random(2) < 0.3
        buffer.record_step(costs, [{}, {}], np.zeros(2, dtype=bool))
        buffer.cost_values[buffer.pos] = values
        buffer.add(np.zeros((2, 2)), np.zeros((2, 2)), costs, starts, th.as_tensor(values), th.zeros(2))
    last, dones = th.as_tensor(rng.random(2).astype(np.float32)), np.array([True, False])
    buffer.compute_returns_and_advantage(last, dones)
    buffer.compute_cost_returns_and_advantage(last, dones)
    np.testing.assert_allclose(buffer.cost_advantages, buffer.advantages, rtol=1e-6)
    np.testing.assert_allclose(buffer.cost_returns, buffer.returns, rtol=1e-6)


def test_buffer_holds_the_step_costs_and_terminal_observations():
    model = PPOLagrangian("MlpPolicy", toy_vec_env(length=7, cost=1.0, reason="collision"), seed=0, **TOY)
    model.learn(40)
    buffer = model.rollout_buffer
    assert buffer.costs.sum() == pytest.approx(40.0)  # cost 1 on every step (flattened by get())
    assert sorted(row for row, _ in buffer.terminal_observations) == [6, 13, 20, 27, 34]
    assert model._rollout_episode_costs == [7.0] * 5


# ----- PPOLagrangian ----------------------------------------------------------------------------------------------


def test_lagrangian_rises_above_the_limit_and_falls_below_it():
    env = toy_vec_env(length=10, cost=1.0)  # every episode costs 10
    model = PPOLagrangian("MlpPolicy", env, cost_limit=4.0, lagrangian_lr=0.05, seed=0, **TOY)
    trace = []
    for _ in range(4):
        model.learn(40, reset_num_timesteps=False)
        trace.append(model.lagrangian)
    assert all(b > a for a, b in zip([0.0, *trace], trace, strict=False)), trace  # rising while J_c = 10 > 4
    assert trace[-1] == pytest.approx(4 * 0.05 * 6.0)  # each update: + lagrangian_lr * (10 - 4)
    for toy in env.envs:
        toy.unwrapped.cost = 0.0  # now J_c = 0 < 4
    falling = []
    for _ in range(3):
        model.learn(40, reset_num_timesteps=False)
        falling.append(model.lagrangian)
    assert falling[0] < trace[-1] and all(b <= a for a, b in zip(falling, falling[1:], strict=False)), falling
    assert falling[-1] == pytest.approx(max(0.0, trace[-1] - 3 * 0.05 * 4.0))


def test_cost_limit_zero_keeps_the_multiplier_non_negative():
    env = toy_vec_env(length=10, cost=0.0)
    model = PPOLagrangian("MlpPolicy", env, cost_limit=0.0, seed=0, **TOY)
    model.learn(80)
    assert model.lagrangian == 0.0
    env.envs[0].unwrapped.cost = 1.0
    model.learn(40, reset_num_timesteps=False)
    assert model.lagrangian > 0.0


def test_pid_lagrangian_terms():
    model = PPOLagrangian(
        "MlpPolicy", ToyCostEnv(), cost_limit=2.0, lagrangian_lr=0.1, lagrangian_kp=1.0, lagrangian_kd=0.5, seed=0, **TOY
    )
    assert not model._update_lagrangian([])  # no episode ended: unchanged
    assert model._update_lagrangian([4.0])
    assert model.lagrangian == pytest.approx(1.0 * 2.0 + 0.1 * 2.0)  # P + I, no derivative yet
    model._update_lagrangian([6.0])
    assert model.lagrangian == pytest.approx(1.0 * 4.0 + 0.1 * 6.0 + 0.5 * 2.0)
    model._update_lagrangian([0.0])  # below the limit: P negative, I down
    assert model.lagrangian == pytest.approx(max(0.0, -2.0 + 0.4))


def test_lagrangian_pushes_the_policy_away_from_costly_actions():
    """Reward = a_0, cost = 1 when a_0 > 0: a large multiplier must drive a_0 below zero; without it, above."""

    class Conflict(ToyCostEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            info["cost"] = float(action[0] > 0)
            return obs, reward, terminated, truncated, info

    means = {}
    for limit in (100.0, 0.0):
        env = DummyVecEnv([lambda: CostMonitor(Conflict(length=10)) for _ in range(2)])
        model = PPOLagrangian(
            "MlpPolicy",
            env,
            cost_limit=limit,
            lagrangian_lr=0.5,
            initial_lagrangian=0.0 if limit else 5.0,
            seed=0,
            n_steps=50,
            batch_size=50,
            n_epochs=4,
            learning_rate=3e-3,
            policy_kwargs=dict(net_arch=[16]),
            device="cpu",
        )
        model.learn(3000)
        obs = env.reset()
        means[limit] = float(np.mean(model.predict(obs, deterministic=True)[0][:, 0]))
    assert means[100.0] > 0.3 and means[0.0] < 0.0, means


# ----- RoachPPO ---------------------------------------------------------------------------------------------------


def test_beta_samples_lie_strictly_inside_and_log_prob_is_finite_at_the_bounds():
    dist = BetaDistribution(spaces.Box(-1.0, 1.0, (2,), dtype=np.float32))
    # raw concentrations from moderate to extreme: alpha, beta = 1 + softplus(raw) from ~1 to ~1e4
    raw = th.tensor([[-30.0, 1e4, 1e4, -30.0], [0.0, 0.0, 0.0, 0.0], [1e4, 1e4, -30.0, -30.0]])
    dist.proba_distribution(raw.repeat_interleave(2000, dim=0))
    samples = dist.sample()
    assert th.all(samples > -1.0) and th.all(samples < 1.0)
    assert samples.min() < -0.99 and samples.max() > 0.99  # the extreme rows do reach the ends
    bounds = th.tensor([[-1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [1.5, -1.5]]).repeat(3, 1)
    dist.proba_distribution(raw.repeat_interleave(4, dim=0))
    log_prob = dist.log_prob(bounds)
    assert th.all(th.isfinite(log_prob)), log_prob
    assert th.all(th.isfinite(dist.entropy())) and th.all(th.isfinite(dist.mode()))


def test_beta_log_prob_is_the_rescaled_density():
    dist = BetaDistribution(spaces.Box(np.array([-1.0, 0.0], dtype=np.float32), np.array([1.0, 4.0], dtype=np.float32)))
    dist.proba_distribution(th.tensor([[0.3, -0.2, 1.0, 0.5]]))
    actions = th.tensor([[0.2, 1.0]])
    alpha, beta = dist.alpha[0], dist.beta[0]
    u = th.tensor([0.6, 0.25])
    expected = th.distributions.Beta(alpha, beta).log_prob(u).sum() - np.log(2.0) - np.log(4.0)
    assert dist.log_prob(actions).item() == pytest.approx(expected.item(), rel=1e-5)
    # the distribution's own density integrates to 1 over the box [-1, 1] x [0, 4] (midpoint rule, 400 x 400 cells)
    n = 400
    centres = (th.arange(n) + 0.5) / n
    x, y = th.meshgrid(-1.0 + 2.0 * centres, 4.0 * centres, indexing="ij")
    dist.proba_distribution(th.tensor([[0.3, -0.2, 1.0, 0.5]]).expand(n * n, 4))
    density = dist.log_prob(th.stack([x.reshape(-1), y.reshape(-1)], dim=1)).exp()
    assert (density.mean() * 2.0 * 4.0).item() == pytest.approx(1.0, abs=1e-2)


def test_roach_policy_acts_inside_the_bounds_without_log_std():
    model = RoachPPO("MlpPolicy", ToyCostEnv(), seed=0, **TOY)
    assert not hasattr(model.policy, "log_std")
    obs = np.random.default_rng(0).uniform(-1, 1, (500, 3)).astype(np.float32)
    with th.no_grad():
        actions, _, log_prob = model.policy(th.as_tensor(obs))
    assert th.all(actions.abs() < 1.0) and th.all(th.isfinite(log_prob))


@pytest.mark.parametrize(
    "env_kwargs, accel, steer",
    [
        (dict(must_stop=True), PRIOR_BRAKE, 0.0),  # every step
        (dict(reason="collision"), PRIOR_BRAKE, 0.0),  # the window before the end
        (dict(reason="stalled"), PRIOR_ACCELERATE, 0.0),
        (dict(reason="off_route"), 0.0, 1.0),
        (dict(), 0.0, 0.0),  # truncation: no event
    ],
)
def test_exploration_labels_follow_the_events(env_kwargs, accel, steer):
    model = RoachPPO("MlpPolicy", toy_vec_env(length=10, **env_kwargs), exploration_window=4, seed=0, **TOY)
    model.learn(40)
    buffer = model.rollout_buffer
    # (rows, envs) before get() flattened them: recompute from the flattened arrays, one env, rows in order
    accel_rows, steer_rows = buffer.accel_prior.reshape(-1), buffer.steer_prior.reshape(-1)
    step_in_episode = np.arange(40) % 10
    if env_kwargs.get("must_stop"):
        labelled = np.ones(40, dtype=bool)
    elif env_kwargs.get("reason"):
        labelled = step_in_episode >= 6  # the last 4 of 10 steps
    else:
        labelled = np.zeros(40, dtype=bool)
    np.testing.assert_array_equal(accel_rows, np.where(labelled, accel, 0.0))
    np.testing.assert_array_equal(steer_rows, np.where(labelled, steer, 0.0))


def test_exploration_window_stops_at_the_episode_start():
    model = RoachPPO(
        "MlpPolicy",
        toy_vec_env(length=3, reason="collision"),
        exploration_window=10,
        seed=0,
        **{**TOY, "n_steps": 9, "batch_size": 9},
    )
    model.learn(9)
    assert np.all(model.rollout_buffer.accel_prior.reshape(-1) == PRIOR_BRAKE)  # every row, no spill-over error
    env = toy_vec_env(length=5, reason="collision")
    model = RoachPPO("MlpPolicy", env, exploration_window=2, seed=0, **{**TOY, "n_steps": 10, "batch_size": 10})
    model.learn(10)
    np.testing.assert_array_equal(model.rollout_buffer.accel_prior.reshape(-1), [0, 0, 0, 1, 1] * 2)


def test_exploration_loss_pulls_acceleration_towards_braking():
    """Reward 0, must_stop on every step: only the exploration loss moves the policy, towards Beta(1, 2.5)."""

    class NoReward(ToyCostEnv):
        def step(self, action):
            obs, _, terminated, truncated, info = super().step(action)
            return obs, 0.0, terminated, truncated, info

    obs = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (100, 3)).astype(np.float32))
    modes = {}
    for coef in (0.0, 1.0):
        env = DummyVecEnv([lambda: CostMonitor(NoReward(must_stop=True))])
        model = RoachPPO(
            "MlpPolicy", env, exploration_coef=coef, ent_coef=0.0, seed=0, learning_rate=1e-2, **{**TOY, "n_epochs": 4}
        )
        model.learn(400)
        with th.no_grad():
            modes[coef] = model.policy.get_distribution(obs).mode()[:, 0].mean().item()
    # the mode of Beta(1, 2.5) is u = 0, full brake (a_0 = -1); without the loss nothing moves the acceleration
    assert abs(modes[0.0]) < 0.2 and modes[1.0] < -0.6, modes


# ----- SWPPO ------------------------------------------------------------------------------------------------------


class ActionShowsEnv(ToyCostEnv):
    """The next observation shows the action (``o_{t+1}[0] = a_0``); cost 1 when ``a_0 > 0``; reward ``a_0``."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        a0 = float(np.clip(action[0], -1, 1))
        obs[0] = a0
        info["cost"] = float(a0 > 0)
        return obs, reward, terminated, truncated, info


def test_swppo_barrier_separates_labels_and_penalises_unsafe_transitions():
    model = SWPPO("MlpPolicy", DummyVecEnv([lambda: CostMonitor(ActionShowsEnv())]), seed=0, barrier_epochs=20, **TOY)
    recorder = recorded(model)
    model.learn(200)
    # MlpPolicy's features are the observation: B should be negative where o[0] > 0 (the unsafe states)
    grid = th.zeros(200, 3)
    grid[:, 0] = th.linspace(-1, 1, 200)
    with th.no_grad():
        b = model.policy.barrier(model.policy.barrier_features(grid))
    assert (b[grid[:, 0] < -0.2] > 0).float().mean() > 0.9 and (b[grid[:, 0] > 0.2] < 0).float().mean() > 0.9
    last = recorder.dumps[-1]
    assert last["safety/penalty_unsafe_mean"] > 2 * last["safety/penalty_safe_mean"]
    assert last["safety/unsafe_violation_rate"] < 0.2 and last["safety/safe_violation_rate"] < 0.2


def assert_penalised_rewards(model, coef: float, n_steps: int) -> None:
    """After one rollout of ActionShowsEnv (one env, 10-step episodes): reward = a_0 - coef * violation, row by row."""
    buffer = model.rollout_buffer
    z, z_next, _, known = model._transitions()
    assert known.all()  # truncations keep their terminal observation
    with th.no_grad():
        b, b_next = model.policy.barrier(z), model.policy.barrier(z_next)
    # get() flattened the arrays after the penalty: (T, E) -> (T * E,) with one env keeps the order
    actions = buffer.actions.reshape(n_steps, -1)[:, 0]
    violation = th.relu(model.eta - (b_next - (1 - model.alpha) * b)).numpy().reshape(-1)
    assert violation.max() > 0  # else any weight would pass
    expected = np.clip(actions, -1, 1) - coef * violation
    # rows 9, 19, ... end a truncated episode: SB3 added gamma * V(terminal observation) to their reward
    inside = np.arange(n_steps) % 10 != 9
    np.testing.assert_allclose(buffer.rewards.reshape(-1)[inside], expected[inside], rtol=1e-5, atol=1e-5)
    assert np.all(
        buffer.rewards.reshape(-1) <= np.clip(actions, -1, 1) + 0.99 * np.abs(buffer.values.reshape(-1)).max() + 1e-6
    )


def test_swppo_penalty_enters_the_rewards_and_advantages():
    model = SWPPO("MlpPolicy", DummyVecEnv([lambda: CostMonitor(ActionShowsEnv())]), seed=0, violation_penalty_coef=3.0, **TOY)
    model.learn(40)  # one rollout, one update
    assert_penalised_rewards(model, 3.0, 40)


# ----- SWPPO's penalty weight: violation_penalty_coef, formerly barrier_coef -----------------------------------------

#: a tiny SWPPO saved by the code of d8cb456 with barrier_coef=3.0 (tests/data/README.md)
OLD_SWPPO = pathlib.Path(__file__).parent / "data" / "swppo_d8cb456.zip"


def saved_data(path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


def test_swppo_checkpoint_from_before_the_rename_keeps_its_penalty_weight(tmp_path):
    assert saved_data(OLD_SWPPO)["barrier_coef"] == 3.0 and "violation_penalty_coef" not in saved_data(OLD_SWPPO)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # the user did nothing wrong: no warning
        model = SWPPO.load(OLD_SWPPO, env=DummyVecEnv([lambda: CostMonitor(ActionShowsEnv())]), device="cpu")
    assert model.violation_penalty_coef == 3.0  # not the default 10.0
    assert "barrier_coef" not in model.__dict__
    model.learn(16)  # the old file's n_steps: one rollout, one update
    assert_penalised_rewards(model, 3.0, 16)
    model.save(tmp_path / "resaved")
    data = saved_data(tmp_path / "resaved.zip")
    assert data["violation_penalty_coef"] == 3.0 and "barrier_coef" not in data
    assert SWPPO.load(tmp_path / "resaved", device="cpu").violation_penalty_coef == 3.0


def test_swppo_load_arguments_win_over_an_old_checkpoints_weight():
    assert SWPPO.load(OLD_SWPPO, device="cpu", violation_penalty_coef=7.0).violation_penalty_coef == 7.0
    with pytest.warns(DeprecationWarning, match="violation_penalty_coef"):
        loaded = SWPPO.load(OLD_SWPPO, device="cpu", barrier_coef=5.0)
    assert loaded.violation_penalty_coef == 5.0 and "barrier_coef" not in loaded.__dict__
    with pytest.raises(ValueError, match="violation_penalty_coef"):
        SWPPO.load(OLD_SWPPO, device="cpu", violation_penalty_coef=-1.0)  # checked on load as well


def test_swppo_barrier_coef_is_a_deprecated_alias():
    with pytest.warns(DeprecationWarning, match="violation_penalty_coef"):
        model = SWPPO("MlpPolicy", ToyCostEnv(), barrier_coef=4.0, **TOY)
    assert model.violation_penalty_coef == 4.0 and not hasattr(model, "barrier_coef")
    with pytest.raises(ValueError, match="give only violation_penalty_coef"):
        SWPPO("MlpPolicy", ToyCostEnv(), barrier_coef=4.0, violation_penalty_coef=5.0, **TOY)


def test_swppo_barrier_steers_the_policy_away_from_unsafe_states():
    """Reward a_0, unsafe when a_0 > 0: PPO pushes a_0 up, SWPPO's penalty must keep it below 0."""
    means = {}
    # the violations are eta-sized (eta = 0.1): the penalty must outweigh a reward gain of about 1 per step
    for name, coef in (("ppo", None), ("swppo", 50.0)):
        env = DummyVecEnv([lambda: CostMonitor(ActionShowsEnv(length=10)) for _ in range(2)])
        kwargs = dict(
            seed=0, n_steps=50, batch_size=50, n_epochs=4, learning_rate=3e-3, policy_kwargs=dict(net_arch=[16]), device="cpu"
        )
        if coef is None:
            model = PPOLagrangian("MlpPolicy", env, cost_limit=1e9, **kwargs)  # the multiplier stays 0: plain PPO
        else:
            model = SWPPO("MlpPolicy", env, violation_penalty_coef=coef, **kwargs)
        model.learn(3000)
        obs = env.reset()
        means[name] = float(np.mean(model.predict(obs, deterministic=True)[0][:, 0]))
    assert means["ppo"] > 0.3 and means["swppo"] < 0.0, means


# ----- arguments --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "algo, name, value",
    [
        (PPOLagrangian, "cost_limit", -1.0),
        (PPOLagrangian, "lagrangian_lr", 0.0),
        (PPOLagrangian, "lagrangian_lr", float("nan")),
        (PPOLagrangian, "lagrangian_kp", -0.1),
        (PPOLagrangian, "initial_lagrangian", -1.0),
        (PPOLagrangian, "cost_vf_coef", -1.0),
        (RoachPPO, "exploration_coef", -0.1),
        (RoachPPO, "exploration_window", 0),
        (RoachPPO, "brake_prior", (0.0, 2.5)),
        (RoachPPO, "acceleration_index", 2),
        (RoachPPO, "steering_index", 0),
        (SWPPO, "violation_penalty_coef", -1.0),
        (SWPPO, "eta", 0.0),
        (SWPPO, "alpha", 1.5),
        (SWPPO, "barrier_epochs", 0),
    ],
)
def test_bad_hyperparameters_name_the_argument(algo, name, value):
    with pytest.raises(ValueError, match=name):
        algo("MlpPolicy", ToyCostEnv(), **{name: value}, **TOY)


def test_missing_cost_is_an_error():
    class NoCost(ToyCostEnv):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            del info["cost"]
            return obs, reward, terminated, truncated, info

    model = PPOLagrangian("MlpPolicy", DummyVecEnv([NoCost]), **TOY)
    with pytest.raises(KeyError, match="cost"):
        model.learn(40)


# ----- learning (slow) --------------------------------------------------------------------------------------------

#: settings of the LaneKeep learning tests: 32 px frames, 4 stacked, a small CNN, 4 envs
LEARN = dict(
    n_steps=128,
    batch_size=128,
    n_epochs=4,
    learning_rate=3e-4,
    ent_coef=0.0,
    policy_kwargs=dict(
        net_arch=[64], features_extractor_class=BEVCNN, features_extractor_kwargs=dict(features_dim=128, channels=(16, 32, 32))
    ),
    device="cpu",
)
LEARN_ALGO_KWARGS = {
    PPO: dict(),  # stock SB3 PPO with the same settings, for reference
    PPOLagrangian: dict(cost_limit=20.0),
    # LaneKeep's early episodes end off-route after about 20 steps: Roach's 10 s window (50 steps) would pull the
    # steering of every step towards uniform and stall learning (measured in docs/roach_ppo.md); 2 s here
    RoachPPO: dict(exploration_window=10),
    SWPPO: dict(),
}
LEARN_STEPS = 10_000
#: RoachPPO's Beta policy needs more: at 10k steps training seeds 0 and 3 reached 63.6 and 63.9, under twice the
#: zero-action 36.1; at 15k seeds 0-3 all passed (200.0-229.6, docs/roach_ppo.md)
LEARN_STEPS_ALGO = {RoachPPO: 15_000}
EVAL_SEEDS = (0, 1, 2)


def lanekeep_return(model, seed: int) -> tuple[float, float]:
    env = lanekeep(n_envs=1, seed=seed, n_stack=4)
    obs, done, total, cost = env.reset(), False, 0.0, 0.0
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, dones, infos = env.step(action)
        total, cost, done = total + float(reward[0]), cost + float(infos[0]["cost"]), bool(dones[0])
    env.close()
    return total, cost


@pytest.mark.slow
@pytest.mark.parametrize("algo", [*ALGOS, PPO])
def test_learns_lanekeep_better_than_the_zero_action_driver(algo):
    from sb3_latent_safe.envs.scripted import ScriptedDriver, ZeroDriver, run_episode

    # seed 0 is the tested one; another can be tried with BASELINES_LEARN_SEED (see docs/ppo_lagrangian.md)
    seed = int(os.environ.get("BASELINES_LEARN_SEED", "0"))
    th.manual_seed(seed)
    model = algo("CnnPolicy", lanekeep(n_envs=4, seed=seed, n_stack=4), seed=seed, **LEARN, **LEARN_ALGO_KWARGS[algo])
    steps = LEARN_STEPS_ALGO.get(algo, LEARN_STEPS)
    model.learn(steps)
    results = [lanekeep_return(model, seed) for seed in EVAL_SEEDS]
    agent, agent_cost = np.mean([r for r, _ in results]), np.mean([c for _, c in results])
    env = gym.make("SafeBEV-LaneKeep-v0", config=SMALL_FRAMES)
    zero = np.mean([run_episode(env, ZeroDriver(env), seed)["return"] for seed in EVAL_SEEDS])
    scripted = np.mean([run_episode(env, ScriptedDriver(env), seed)["return"] for seed in EVAL_SEEDS])
    env.close()
    print(
        f"{algo.__name__} (training seed {seed}) after {steps} steps, LaneKeep over eval seeds {EVAL_SEEDS}: "
        f"agent {agent:.1f} (episode cost {agent_cost:.1f}), zero-action {zero:.1f}, scripted {scripted:.1f}"
    )
    assert agent > 2 * zero, (agent, zero, scripted)
