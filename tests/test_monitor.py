import math
import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.monitor import Monitor, load_results
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_latent_safe.common.callbacks import EpisodeCostCallback
from sb3_latent_safe.common.monitor import CostMonitor, make_cost_vec_env

EPISODE_LENGTH = 8
COST_STEPS = (2, 5)  # 1-based step numbers within an episode with cost 1.0
EPISODE_COST = float(len(COST_STEPS))
COST_FRACTION = EPISODE_COST / EPISODE_LENGTH


class TinyEnv(gym.Env):
    """Fixed-length episodes; cost 1.0 on the steps in COST_STEPS; reward 0.5 per step."""

    def __init__(self, nan_at: int | None = None, with_cost: bool = True):
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.nan_at = nan_at
        self.with_cost = with_cost
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        info = {}
        if self.with_cost:
            info["cost"] = 1.0 if self.t in COST_STEPS else 0.0
            if self.t == self.nan_at:
                info["cost"] = float("nan")
        obs = np.full(2, self.t / EPISODE_LENGTH, dtype=np.float32)
        return obs, 0.5, self.t >= EPISODE_LENGTH, False, info


def run_episodes(env: gym.Env, n_episodes: int) -> list[dict]:
    episodes = []
    for _ in range(n_episodes):
        env.reset()
        done = False
        while not done:
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            done = terminated or truncated
        episodes.append(info["episode"])
    return episodes


def test_episode_cost_in_info_and_totals():
    env = CostMonitor(TinyEnv())
    episodes = run_episodes(env, 3)
    for ep in episodes:
        assert ep["c"] == EPISODE_COST
        assert ep["l"] == EPISODE_LENGTH
        assert ep["r"] == pytest.approx(0.5 * EPISODE_LENGTH)
        assert set(ep) >= {"r", "l", "t", "c"}
    assert env.get_episode_costs() == [EPISODE_COST] * 3
    assert env.total_steps == 3 * EPISODE_LENGTH
    assert env.get_total_cost() == 3 * EPISODE_COST
    # An episode cut short by an early reset counts in the totals but not in the episode list.
    env.reset()
    for _ in range(3):
        env.step(env.action_space.sample())
    env.reset()
    assert env.total_steps == 3 * EPISODE_LENGTH + 3
    assert env.total_cost == 3 * EPISODE_COST + 1.0
    assert env.episode_cost == 0.0
    assert len(env.get_episode_costs()) == 3


def test_csv_has_cost_column_and_load_results_reads_it(tmp_path):
    env = CostMonitor(TinyEnv(), filename=str(tmp_path / "run"), info_keywords=("cost",))
    run_episodes(env, 2)
    env.close()
    path = tmp_path / "run.monitor.csv"
    lines = path.read_text().splitlines()
    assert lines[0].startswith("#")
    assert lines[1] == "r,l,t,c,cost"
    frame = load_results(str(tmp_path))
    assert list(frame["c"]) == [EPISODE_COST, EPISODE_COST]
    assert list(frame["l"]) == [EPISODE_LENGTH, EPISODE_LENGTH]
    assert list(frame["r"]) == pytest.approx([4.0, 4.0])
    # info_keywords still work: the last step's cost (step 8 has none)
    assert list(frame["cost"]) == [0.0, 0.0]


def test_missing_cost_raises_naming_env_and_contract():
    env = CostMonitor(TinyEnv(with_cost=False))
    env.reset()
    with pytest.raises(KeyError, match="TinyEnv.*info contract"):
        env.step(env.action_space.sample())


def test_missing_cost_zero_mode():
    env = CostMonitor(TinyEnv(with_cost=False), missing_cost="zero")
    episodes = run_episodes(env, 1)
    assert episodes[0]["c"] == 0.0
    assert env.total_cost == 0.0
    with pytest.raises(ValueError, match="missing_cost"):
        CostMonitor(TinyEnv(), missing_cost="ignore")


def test_nan_cost_raises_naming_step():
    env = CostMonitor(TinyEnv(nan_at=4))
    env.reset()
    for _ in range(3):
        env.step(env.action_space.sample())
    # step number 4 of the episode is step index 3
    with pytest.raises(ValueError, match=r"step 3 of the episode.*nan"):
        env.step(env.action_space.sample())


def test_cost_monitor_outside_stock_monitor_via_make_vec_env():
    # make_vec_env always puts a stock Monitor inside: CostMonitor's episode dict must win.
    vec_env = make_vec_env(TinyEnv, n_envs=2, wrapper_class=CostMonitor)
    vec_env.reset()
    for _ in range(EPISODE_LENGTH):
        _, _, dones, infos = vec_env.step(np.zeros((2, 1), dtype=np.float32))
    assert dones.all()
    assert [info["episode"]["c"] for info in infos] == [EPISODE_COST, EPISODE_COST]


def test_make_cost_vec_env_writes_one_csv_per_rank(tmp_path):
    vec_env = make_cost_vec_env(TinyEnv, n_envs=2, seed=0, monitor_dir=str(tmp_path))
    vec_env.reset()
    for _ in range(2 * EPISODE_LENGTH):
        vec_env.step(np.zeros((2, 1), dtype=np.float32))
    vec_env.close()
    assert sorted(os.listdir(tmp_path)) == ["0.monitor.csv", "1.monitor.csv"]
    frame = load_results(str(tmp_path))
    assert list(frame["c"]) == [EPISODE_COST] * 4
    assert isinstance(vec_env.envs[0], CostMonitor)


class CaptureWriter(KVWriter):
    """Keeps a copy of every logger dump."""

    def __init__(self):
        self.dumps: list[dict] = []

    def write(self, key_values, key_excluded, step=0):
        self.dumps.append(dict(key_values))


def _check_dumps(dumps: list[dict]) -> None:
    rew_dumps = [d for d in dumps if "rollout/ep_rew_mean" in d]
    assert len(rew_dumps) >= 2
    for dump in rew_dumps:
        assert dump["rollout/ep_cost_mean"] == pytest.approx(EPISODE_COST)
        steps = dump["time/total_timesteps"]
        # the cost seen in `steps` steps of back-to-back episodes
        full, rest = divmod(steps, EPISODE_LENGTH)
        expected_cost = full * EPISODE_COST + sum(1 for s in COST_STEPS if s <= rest)
        assert dump["rollout/cost_rate"] == pytest.approx(expected_cost / steps)


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_callback_logs_cost_with_stock_algorithms(algo):
    env = DummyVecEnv([lambda: CostMonitor(TinyEnv())])
    kwargs = dict(policy_kwargs=dict(net_arch=[16]), seed=0)
    if algo == "ppo":
        model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, **kwargs)
        learn_kwargs = {}
    else:
        model = SAC("MlpPolicy", env, learning_starts=10, buffer_size=1000, batch_size=32, **kwargs)
        learn_kwargs = {"log_interval": 1}
    writer = CaptureWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    callback = EpisodeCostCallback()
    model.learn(192, callback=callback, **learn_kwargs)
    _check_dumps(writer.dumps)
    # 192 steps = 24 whole episodes
    assert callback.total_steps == 192
    assert callback.total_cost == 24 * EPISODE_COST
    assert writer.dumps[-1]["rollout/cost_rate"] == pytest.approx(COST_FRACTION)
    if algo == "sac":
        # off-policy dumps at every episode end: 24 dumps, the first after 8 steps
        assert len(writer.dumps) == 24


class VaryingCostEnv(TinyEnv):
    """Reward equals cost, and episode k costs k % 4: ep_rew_mean and ep_cost_mean must match if windows match."""

    def __init__(self):
        super().__init__()
        self.episode = -1

    def reset(self, *, seed=None, options=None):
        self.episode += 1
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, _, terminated, truncated, info = super().step(action)
        info["cost"] = 1.0 if self.t <= self.episode % 4 else 0.0
        return obs, info["cost"], terminated, truncated, info


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_ep_cost_mean_uses_the_ep_rew_mean_window(algo):
    env = DummyVecEnv([lambda: CostMonitor(VaryingCostEnv())])
    kwargs = dict(policy_kwargs=dict(net_arch=[8]), seed=0, stats_window_size=3)
    if algo == "ppo":
        # 20-step rollouts end mid-episode, so dumps see windows at different phases
        model = PPO("MlpPolicy", env, n_steps=20, batch_size=20, n_epochs=1, **kwargs)
        learn_kwargs = {}
    else:
        model = SAC("MlpPolicy", env, learning_starts=10, buffer_size=200, batch_size=16, train_freq=4, **kwargs)
        learn_kwargs = {"log_interval": 1}
    writer = CaptureWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    model.learn(100, callback=EpisodeCostCallback(), **learn_kwargs)
    rew_dumps = [d for d in writer.dumps if "rollout/ep_rew_mean" in d]
    assert len(rew_dumps) >= 4
    means = [d["rollout/ep_cost_mean"] for d in rew_dumps]
    assert means == pytest.approx([d["rollout/ep_rew_mean"] for d in rew_dumps])
    assert len(set(means)) > 1  # the window moves


def test_callback_cost_rate_without_cost_monitor():
    # Stock Monitor: no "c" in the episode dicts, so only cost_rate is logged.
    env = DummyVecEnv([lambda: Monitor(TinyEnv())])
    model = PPO("MlpPolicy", env, n_steps=20, batch_size=20, n_epochs=1, policy_kwargs=dict(net_arch=[8]), seed=0)
    writer = CaptureWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    model.learn(40, callback=EpisodeCostCallback())
    assert len(writer.dumps) == 2
    for dump in writer.dumps:
        assert "rollout/ep_cost_mean" not in dump
    # 40 steps = 5 episodes, 2 cost steps each
    assert writer.dumps[-1]["rollout/cost_rate"] == pytest.approx(10 / 40)
    assert not math.isnan(writer.dumps[0]["rollout/cost_rate"])


def test_callback_missing_cost_raises():
    env = DummyVecEnv([lambda: Monitor(TinyEnv(with_cost=False))])
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=16, n_epochs=1, policy_kwargs=dict(net_arch=[8]))
    with pytest.raises(KeyError, match="info contract"):
        model.learn(16, callback=EpisodeCostCallback())
