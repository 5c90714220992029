"""make_safe_highway_env on every env id the installed highway-env registers: it works or it is refused (issue 16).

Works: the scripted driver, 3 episodes (seeds 0-2) of at most 100 steps, has a median episode length of at least
50 steps and a cost rate (cost per step) below 0.5. Refused: a ``ValueError`` naming the id and the reason; the
refused env, built past the refusal, really fails that bar.
"""

from __future__ import annotations

import statistics

import gymnasium as gym
import highway_env  # noqa: F401  (registers the stock ids)
import pytest
from gymnasium.envs.registration import load_env_creator
from highway_env.envs.parking_env import ParkingEnv

from sb3_latent_safe.envs.factory import make_safe_highway_env, safe_env_class
from sb3_latent_safe.envs.safe_driving import _OWNED_KEYS
from sb3_latent_safe.envs.scripted import ScriptedDriver, run_episode

STOCK_IDS = sorted(
    env_id
    for env_id, spec in gym.registry.items()
    if isinstance(spec.entry_point, str) and spec.entry_point.startswith("highway_env")
)
# 5-11 s each here (dense traffic, long roads): the slow suite drives them; the rest take ~45 s together
SLOW_IDS = {"highway-v0", "exit-v0", "exit-v1"}


def drive(env) -> tuple[list[int], float]:
    """Episode lengths and cost per step of the scripted driver over seeds 0-2, at most 100 steps each."""
    episodes = [run_episode(env, ScriptedDriver(env), seed=seed, max_steps=100) for seed in range(3)]
    lengths = [episode["length"] for episode in episodes]
    return lengths, sum(episode["cost"] for episode in episodes) / sum(lengths)


def works(lengths: list[int], cost_rate: float) -> bool:
    return statistics.median(lengths) >= 50 and cost_rate < 0.5


def test_the_installed_highway_env_registers_stock_ids():
    assert len(STOCK_IDS) >= 10 and "highway-v0" in STOCK_IDS and "parking-v0" in STOCK_IDS


@pytest.mark.parametrize(
    "env_id", [pytest.param(env_id, marks=pytest.mark.slow) if env_id in SLOW_IDS else env_id for env_id in STOCK_IDS]
)
def test_stock_id_works_or_is_refused_with_the_reason(env_id):
    try:
        env = make_safe_highway_env(env_id)
    except gym.error.DependencyNotInstalled as error:  # random-road-v0 without highway-env[random-road]
        pytest.skip(f"{env_id}: {error}")
    except ValueError as error:
        message = str(error)
        assert repr(env_id) in message and "does not support" in message, message
        assert ": " in message.split("does not support", 1)[1], message  # a reason follows
        # the refusal is deserved: built past it (no render_mode: LaneKeepingEnv takes none), the env fails the bar
        spec = gym.spec(env_id)
        config = {k: v for k, v in dict(spec.kwargs.get("config") or {}).items() if k not in _OWNED_KEYS}
        cls = safe_env_class(load_env_creator(spec.entry_point))
        try:
            unchecked = cls(config=config)
        except TypeError:  # parking-ActionRepeat-v0 and parking-parked-v0 take no arguments
            unchecked = cls()
        lengths, cost_rate = drive(unchecked)
        unchecked.close()
        assert not works(lengths, cost_rate), (env_id, lengths, cost_rate)
        return
    lengths, cost_rate = drive(env)
    env.close()
    assert works(lengths, cost_rate), (env_id, lengths, cost_rate)


def test_an_env_class_is_refused_too():
    with pytest.raises(ValueError, match=r"does not support ParkingEnv \(ParkingEnv\): it is a goal-conditioned parking"):
        make_safe_highway_env(ParkingEnv)


def test_tight_roads_get_our_steering_range_and_the_user_config_wins():
    assert make_safe_highway_env("roundabout-v0").config["steering_range"] == 0.35
    assert make_safe_highway_env("u-turn-v0").config["steering_range"] == 0.35
    assert make_safe_highway_env("roundabout-v0", config={"steering_range": 0.2}).config["steering_range"] == 0.2
    assert make_safe_highway_env("highway-fast-v0").config["steering_range"] == 0.15  # the mixin's default
