"""The ego's start (lane, position, speed) varies with the reset seed on every scenario but LaneKeep."""

from __future__ import annotations

import benchmark_scripts
import gymnasium as gym
import numpy as np
import pytest

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.envs import SCENARIOS
from sb3_latent_safe.envs.start import StartSpread

SEEDS = range(10)
VARIED = sorted(set(SCENARIOS) - {"SafeBEV-LaneKeep-v0"})


start_spread = benchmark_scripts.load("start_spread")  # the measurement of benchmarks/start_spread.py


def _starts(env_id: str, **config) -> tuple[np.ndarray, np.ndarray, list]:
    return start_spread.starts(env_id, len(SEEDS), **config)


_position_std = start_spread.position_spread


@pytest.mark.parametrize("env_id", VARIED)
def test_seeds_vary_the_start(env_id):
    positions, speeds, _ = _starts(env_id)
    assert _position_std(positions) >= 5.0 or speeds.std() >= 1.0, (_position_std(positions), speeds.std())


@pytest.mark.parametrize("env_id", VARIED)
def test_the_start_is_a_function_of_the_seed_and_clear_of_traffic(env_id):
    env = gym.make(env_id, config={"bev_size": 32})
    spread = SCENARIOS[env_id].start_spread
    moved = 0
    try:
        for seed in (3, 7):
            env.reset(seed=seed)
            ego = env.unwrapped.vehicle
            first = (np.array(ego.position), ego.speed, ego.heading)
            nearest = min(
                (np.linalg.norm(np.asarray(v.position) - ego.position) for v in env.unwrapped.road.vehicles if v is not ego),
                default=np.inf,
            )
            env.reset(seed=seed)
            ego = env.unwrapped.vehicle
            assert np.array_equal(first[0], ego.position) and first[1:] == (ego.speed, ego.heading)
            # A start drawn too close to a vehicle is drawn again; only highway-env's own start (kept after
            # StartSpread.MAX_DRAWS failed draws) may be closer.
            if env.unwrapped.start_moved:
                moved += 1
                assert nearest >= spread.clearance
            lane = env.unwrapped.road.network.get_lane(ego.lane_index)
            assert lane.on_lane(ego.position), "the ego starts on its lane"
    finally:
        env.close()
    assert moved >= 1


def test_lane_keep_keeps_one_start():
    positions, speeds, lanes = _starts("SafeBEV-LaneKeep-v0")
    assert len({tuple(p) for p in positions}) == 1 and len(set(speeds)) == 1 and len(set(lanes)) == 1


def test_the_spread_can_be_switched_off():
    """``start_spread=False`` gives highway-env's start: one spot for the roundabout whatever the seed."""
    positions, speeds, _ = _starts("SafeBEV-Roundabout-v0", start_spread=False)
    assert len({tuple(p) for p in positions}) == 1 and len(set(speeds)) == 1
    positions, speeds, _ = _starts("SafeBEV-Roundabout-v0")
    assert _position_std(positions) >= 5.0


def test_spread_draws_lanes_of_the_start_road():
    _, _, lanes = _starts("SafeBEV-Highway-v0")
    assert {lane[:2] for lane in lanes} == {("0", "1")} and len({lane[2] for lane in lanes}) >= 2


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(shift=(10.0, -10.0)), "shift"),
        (dict(speed_fraction=(-0.1, 0.5)), "non-negative"),
        (dict(speed_fraction=(0.5, float("nan"))), "speed_fraction"),
    ],
)
def test_bad_spreads_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        StartSpread(**kwargs)


def test_bad_config_value_is_refused():
    with pytest.raises(ValueError, match="start_spread"):
        gym.make("SafeBEV-Highway-v0", config={"start_spread": "yes"})
