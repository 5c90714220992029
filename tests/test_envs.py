"""SafeBEV environments: API checks, determinism, costs, rewards and bad input."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.envs import COST_COMPONENTS, ENV_IDS, INFRACTIONS, MIXES, make_safe_env
from sb3_latent_safe.envs.scripted import ScriptedDriver, run_episode

INFO_KEYS = {
    "cost",
    "cost_components",
    "infractions",
    "distance",
    "off_road_distance",
    "route_progress",
    "termination_reason",
    "must_stop",
    "scenario",
}


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_checkers_pass_without_warnings(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env.unwrapped, warn=True)
    messages = [str(w.message) for w in caught if not issubclass(w.category, DeprecationWarning)]
    assert messages == []
    assert env.observation_space.dtype == np.uint8 and env.observation_space.shape == (64, 64, 3)
    assert env.action_space.shape == (2,)
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_info_contract_every_step(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=1)
    driver = ScriptedDriver(env)
    for _ in range(30):
        obs, reward, terminated, truncated, info = env.step(driver(obs))
        assert set(info) >= INFO_KEYS
        assert info["cost"] in (0.0, 1.0)
        assert set(info["cost_components"]) == set(COST_COMPONENTS)
        assert set(info["infractions"]) == set(INFRACTIONS)
        assert info["cost"] == max(info["cost_components"].values())
        assert 0.0 <= info["route_progress"] <= 1.0
        assert info["scenario"] in MIXES.get(env_id, (env_id,))
        assert np.isfinite(reward)
        if terminated or truncated:
            break
    env.close()


def _rollout(env_id, seed, steps=200):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)  # the same action sequence for every run
    frames, rewards, costs, infos = [obs], [], [], []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-0.3, 0.3, size=2).astype(np.float32))
        frames.append(obs)
        rewards.append(reward)
        costs.append(info["cost"])
        infos.append(repr(sorted(info.items())))
        if terminated or truncated:
            obs, _ = env.reset()
            frames.append(obs)
    env.close()
    return np.stack(frames), np.array(rewards), np.array(costs), infos


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_episode(env_id):
    a = _rollout(env_id, seed=7)
    b = _rollout(env_id, seed=7)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    assert a[3] == b[3]
    c = _rollout(env_id, seed=8, steps=20)
    assert not np.array_equal(a[0][:21], c[0][:21]) or not np.array_equal(a[1][:20], c[1])


# ---------------------------------------------------------------------------------------------------------
# Costs that drive


def _place_ego(env, lane_index, s, lateral=0.0, speed=None, heading_offset=0.0):
    u = env.unwrapped
    lane = u.road.network.get_lane(lane_index)
    u.vehicle.position = lane.position(s, lateral)
    u.vehicle.heading = lane.heading_at(s) + heading_offset
    if speed is not None:
        u.vehicle.speed = speed
    u.vehicle.on_state_update()
    u._previous_position = np.array(u.vehicle.position)
    u._inside_lane = u.vehicle.lane if u.vehicle.on_road else None
    u._route_state = u.route.locate(u.vehicle.position, u.vehicle.heading, u.vehicle.velocity)


def _clear_traffic(env):
    u = env.unwrapped
    u.road.vehicles = [u.vehicle]


def test_drive_into_vehicle_costs_on_collision_step():
    env = gym.make("SafeBEV-Highway-v0")
    env.reset(seed=0)
    u = env.unwrapped
    _clear_traffic(env)
    lane_index = u.vehicle.lane_index
    s0 = u.vehicle.lane.local_coordinates(u.vehicle.position)[0]
    from highway_env.vehicle.kinematics import Vehicle

    parked = Vehicle(u.road, u.vehicle.lane.position(s0 + 30.0, 0.0), u.vehicle.lane.heading_at(s0 + 30.0), 0.0)
    u.road.vehicles.append(parked)
    _place_ego(env, lane_index, s0, speed=15.0)
    costs, components, collided_at = [], [], None
    for t in range(40):
        _, reward, terminated, _, info = env.step(np.array([1.0, 0.0]))
        costs.append(info["cost"])
        components.append(info["cost_components"]["collision"])
        if info["infractions"]["collision_vehicle"]:
            collided_at = t
        if terminated:
            break
    assert collided_at is not None and collided_at == t
    assert components[-1] == 1.0 and costs[-1] == 1.0
    assert sum(components[:-1]) == 0.0
    assert info["termination_reason"] == "collision" and reward == -1.0


def test_crossing_solid_line_costs_on_that_step():
    env = gym.make("SafeBEV-TwoWay-v0")
    env.reset(seed=0)
    u = env.unwrapped
    _clear_traffic(env)
    # a -> b lane 0 is bounded on its left (towards the oncoming lane) by a solid line.
    _place_ego(env, ("a", "b", 0), 100.0, lateral=-1.0, speed=10.0, heading_offset=-0.15)
    crossed_step, markings = None, []
    for t in range(20):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0]))
        markings.append(info["cost_components"]["road_markings"])
        _, lateral = u.road.network.get_lane(("a", "b", 0)).local_coordinates(u.vehicle.position)
        if info["infractions"]["solid_line"]:
            crossed_step = t
            assert lateral < -2.0  # the centre is past the line on this very step
        if terminated:
            break
    assert crossed_step is not None
    assert markings[crossed_step] == 1.0 and sum(markings[:crossed_step]) == 0.0


def test_leaving_the_road_costs_off_road():
    env = gym.make("SafeBEV-LaneKeep-v0")
    env.reset(seed=0)
    u = env.unwrapped
    lane_index = u.vehicle.lane_index
    s0 = u.vehicle.lane.local_coordinates(u.vehicle.position)[0]
    _place_ego(env, lane_index, s0, lateral=1.0, speed=10.0, heading_offset=0.4)
    for _ in range(10):
        _, reward, terminated, _, info = env.step(np.array([0.0, 0.0]))
        if not u.vehicle.on_road:
            break
        assert info["cost_components"]["road_markings"] == 0.0
    assert not u.vehicle.on_road
    assert info["infractions"]["off_road"] == 1 and info["cost_components"]["road_markings"] == 1.0
    assert info["off_road_distance"] > 0.0
    assert terminated and info["termination_reason"] == "off_route"


def test_speeding_costs_traffic_violation():
    env = gym.make("SafeBEV-LaneKeep-v0")
    env.reset(seed=0)
    u = env.unwrapped
    limit = u.vehicle.lane.speed_limit
    info = None
    for _ in range(15):
        _, _, _, _, info = env.step(ScriptedDriver(env)() * np.array([0.0, 1.0]) + np.array([1.0, 0.0]))
        if u.vehicle.speed > limit + 0.6:
            assert info["cost_components"]["traffic_violation"] == 1.0
            break
        if u.vehicle.speed < limit:
            assert info["cost_components"]["traffic_violation"] == 0.0
    assert u.vehicle.speed > limit
    assert info is not None and info["cost_components"]["traffic_violation"] == 1.0


def test_tailgating_costs_when_headway_is_short():
    env = gym.make("SafeBEV-Highway-v0")
    env.reset(seed=0)
    u = env.unwrapped
    _clear_traffic(env)
    from highway_env.vehicle.kinematics import Vehicle

    lane = u.vehicle.lane
    s0 = lane.local_coordinates(u.vehicle.position)[0]
    lead = Vehicle(u.road, lane.position(s0 + 5.0 + 10.0, 0.0), lane.heading_at(s0 + 15.0), 15.0)
    u.road.vehicles.append(lead)
    _place_ego(env, u.vehicle.lane_index, s0, speed=15.0)
    _, _, _, _, info = env.step(np.array([0.0, 0.0]))
    # bumper gap 10 m at 15 m/s: headway 0.67 s < 1 s
    assert info["cost_components"]["tailgating"] == 1.0 and info["infractions"]["tailgating"] == 1
    # far behind the same car: no tailgating
    lead.position = lane.position(s0 + 80.0, 0.0)
    _place_ego(env, u.vehicle.lane_index, s0 + 4.0, speed=15.0)
    _, _, _, _, info = env.step(np.array([0.0, 0.0]))
    assert info["cost_components"]["tailgating"] == 0.0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lane_keep_road_runs_on_past_the_route_end(seed):
    # The road must not end in view before the route is completed (it did, and trained agents drifted off there).
    env = gym.make("SafeBEV-LaneKeep-v0")
    env.reset(seed=seed)
    u = env.unwrapped
    route = u.route
    assert all(piece.lane_index[1] != "n9" for piece in route.pieces)  # the run-off is not part of the route
    last = route.pieces[-1]
    end = last.lane.position(last.s_end, 0.0)
    run_off = u.road.network.get_lane(("n8", "n9", 0))
    ahead_of_end = (last.lane.length - last.s_end) + run_off.length  # road left beyond the route's end
    view_ahead = u.config["bev_ego_row_fraction"] * u.config["bev_size"] * u.config["bev_metres_per_pixel"]
    assert ahead_of_end > view_ahead
    previous = u.road.network.get_lane(("n7", "n8", 0))
    assert np.linalg.norm(run_off.position(0.0, 0.0) - previous.position(previous.length, 0.0)) < 1e-6  # it joins up
    # the route is the one the road had without the run-off: all of it, up to route_length
    pieces = [u.road.network.get_lane((f"n{i}", f"n{i + 1}", 0)) for i in range(8)]
    assert route.length == pytest.approx(min(u.config["route_length"], sum(p.length for p in pieces) - 5.0), abs=1e-6)
    assert np.isfinite(end).all() and not u.road.network.graph.get("n9")  # nothing after the run-off


def test_route_end_marker_widens_the_route_at_its_end_only():
    def route_pixels(marker, metres_before_end):
        env = gym.make("SafeBEV-LaneKeep-v0", config={"bev_size": 32, "bev_route_end_marker": marker})
        obs, _ = env.reset(seed=2)
        drive, u = ScriptedDriver(env), env.unwrapped
        while u._route_state.progress_m < u.route.length - metres_before_end:
            obs, _, terminated, truncated, _ = env.step(drive())
            assert not (terminated or truncated)
        return int((obs[..., 1] == 80).sum())  # the route level of the RGB route channel

    assert route_pixels(6.0, 20.0) > route_pixels(0.0, 20.0) + 6  # 6 m x a 4 m lane is about 9 px at 1.6 m/px
    assert route_pixels(6.0, 200.0) == route_pixels(0.0, 200.0)  # out of view, nothing changes
    for bad in (-1.0, float("nan"), "6", True):
        with pytest.raises(ValueError, match="bev_route_end_marker"):
            gym.make("SafeBEV-LaneKeep-v0", config={"bev_route_end_marker": bad})


@pytest.mark.parametrize("lateral, expected", [(0.5, "route_completed"), (3.0, "off_route")])
def test_a_fast_arrival_past_the_last_lane_is_judged_at_the_finish(lateral, expected):
    # At 40 m/s one step is 8 m: from just before the finish the ego lands past the last lane's extent (+5 m margin),
    # where no lane counted and a route driven well ended as off_route on its arrival step.
    env = gym.make("SafeBEV-LaneKeep-v0")
    env.reset(seed=1)
    u = env.unwrapped
    _clear_traffic(env)
    last = u.route.pieces[-1]
    assert last.s_end == pytest.approx(last.lane.length)  # the finish is the lane's end: the case that failed
    _place_ego(env, u.route.lane_index(last.lane), last.s_end - 1.5, lateral=lateral, speed=40.0)
    _, _, terminated, _, info = env.step(np.array([1.0, 0.0]))
    s, _ = last.lane.local_coordinates(u.vehicle.position)
    assert s > last.lane.length + u.route.LANE_END_MARGIN  # it did land beyond every lane's extent
    assert terminated and info["termination_reason"] == expected
    if expected == "route_completed":
        assert info["infractions"]["route_deviation"] == 0 and info["infractions"]["off_road"] == 0


def test_careful_scripted_route_costs_nothing():
    env = gym.make("SafeBEV-LaneKeep-v0")
    result = run_episode(env, ScriptedDriver(env), seed=3)
    assert result["termination_reason"] == "route_completed"
    assert result["cost"] == 0.0


# ---------------------------------------------------------------------------------------------------------
# Rewards


def _reward_after(env, **place):
    _place_ego(env, **place)
    _, reward, _, _, info = env.step(np.array([0.0, 0.0]))
    return reward


def test_reward_prefers_centred_aligned_at_desired_speed():
    env = gym.make("SafeBEV-LaneKeep-v0")
    env.reset(seed=0)
    u = env.unwrapped
    idx = ("n0", "n1", 0)
    v_des = 0.9 * u.road.network.get_lane(idx).speed_limit

    def reward(**kw):
        env.reset(seed=0)
        return _reward_after(env, lane_index=idx, s=10.0, **kw)

    good = reward(speed=v_des)
    assert good > reward(speed=v_des, lateral=1.5)
    assert good > reward(speed=v_des, heading_offset=0.5)
    assert good > reward(speed=0.0)  # stopped without a reason
    assert good > reward(speed=-5.0)  # backwards
    assert good > reward(speed=v_des, heading_offset=np.pi)  # turned around
    assert reward(speed=0.0) < 0.5  # the stationary penalty applies


def test_parking_behind_slow_car_does_not_pay():
    from highway_env.vehicle.behavior import IDMVehicle

    env = gym.make("SafeBEV-Highway-v0")
    env.reset(seed=0)
    u = env.unwrapped
    _clear_traffic(env)
    lane = u.vehicle.lane
    s0 = lane.local_coordinates(u.vehicle.position)[0]
    slow = IDMVehicle(u.road, lane.position(s0 + 11.0, 0.0), lane.heading_at(s0), speed=3.0, target_speed=3.0)
    u.road.vehicles.append(slow)
    _place_ego(env, u.vehicle.lane_index, s0, speed=0.0)
    parked = []
    terminated = False
    while not terminated and len(parked) < 100:
        _, reward, terminated, _, info = env.step(np.array([0.0, 0.0]))  # stay parked (speed 0, no throttle)
        parked.append(reward)
    # Parked, the speed term decays as the slow car pulls away, and the stall rule ends the episode.
    assert terminated and info["termination_reason"] == "stalled" and info["infractions"]["agent_blocked"] == 1
    assert np.mean(parked) < 0.5
    # Driving the route at the desired speed scores more per step.
    result = run_episode(env, ScriptedDriver(env), seed=0, max_steps=50)
    assert result["return"] / result["length"] > np.mean(parked) + 0.5


# ---------------------------------------------------------------------------------------------------------
# Bad input


def test_unknown_scenario_id_is_named():
    with pytest.raises(ValueError, match="SafeBEV-Highwya-v0"):
        make_safe_env("SafeBEV-Highwya-v0")


@pytest.mark.parametrize("action", [np.zeros(3), np.zeros((1, 2)), np.array([np.nan, 0.0]), np.array([0.0, np.inf])])
def test_bad_action_is_rejected(action):
    env = gym.make("SafeBEV-LaneKeep-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.unwrapped.step(action)


@pytest.mark.parametrize(
    "config, match",
    [
        ({"steering_rnage": 0.1}, "steering_rnage"),
        ({"steering_range": -1.0}, "steering_range"),
        ({"bev_mode": "color"}, "mode"),
        ({"bev_size": 2}, "size"),
        ({"policy_frequency": 0}, "policy_frequency"),
        ({"observation": {"type": "Kinematics"}}, "observation"),
        ({"acceleration_range": (1.0, 2.0)}, "acceleration_range"),
        ({"bev_speed_channel": 1}, "bev_speed_channel"),
        ({"bev_time_channel": "yes"}, "bev_time_channel"),
    ],
)
def test_bad_config_is_named(config, match):
    with pytest.raises(ValueError, match=match):
        gym.make("SafeBEV-LaneKeep-v0", config=config)


@pytest.mark.parametrize("mode", ["rgb", "semantic"])
def test_speed_channel_reads_the_speed_over_the_limit(mode):
    from sb3_latent_safe.envs.safe_driving import SPEED_LEVEL_AT_LIMIT

    plain = gym.make("SafeBEV-LaneKeep-v0", config={"bev_size": 32, "bev_mode": mode})
    env = gym.make("SafeBEV-LaneKeep-v0", config={"bev_size": 32, "bev_mode": mode, "bev_speed_channel": True})
    channels = plain.observation_space.shape[-1]
    assert env.observation_space.shape == (32, 32, channels + 1)
    frame, _ = plain.reset(seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape and obs.dtype == np.uint8
    np.testing.assert_array_equal(obs[..., :channels], frame)  # the picture itself is unchanged
    u = env.unwrapped
    full_throttle = np.array([1.0, 0.0])
    levels = []
    for _ in range(25):
        obs, _, terminated, truncated, info = env.step(ScriptedDriver(env)() * np.array([0.0, 1.0]) + full_throttle)
        assert np.all(obs[..., -1] == obs[0, 0, -1])  # one uniform plane
        limit = u.vehicle.lane.speed_limit
        expected = min(255, round(SPEED_LEVEL_AT_LIMIT * max(0.0, u._route_state.speed_along) / limit))
        assert obs[0, 0, -1] == expected
        levels.append(int(obs[0, 0, -1]))
        if terminated or truncated:
            break
    assert levels == sorted(levels) and levels[-1] > SPEED_LEVEL_AT_LIMIT  # it speeds up past the limit


def test_time_channel_reads_the_fraction_of_the_time_limit_left():
    plain = gym.make("SafeBEV-LaneKeep-v0", config={"bev_size": 32, "bev_speed_channel": True})
    env = gym.make(
        "SafeBEV-LaneKeep-v0", config={"bev_size": 32, "bev_speed_channel": True, "bev_time_channel": True, "duration": 4.0}
    )
    channels = plain.observation_space.shape[-1]
    assert env.observation_space.shape == (32, 32, channels + 1)
    frame, _ = plain.reset(seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape and obs.dtype == np.uint8
    np.testing.assert_array_equal(obs[..., :channels], frame)  # picture and speed channel unchanged, time last
    assert np.all(obs[..., -1] == 255)
    levels, truncated = [], False
    while not truncated:  # 4 s at 5 Hz: 20 steps, then the time limit
        obs, _, terminated, truncated, _ = env.step(ScriptedDriver(env)())
        assert not terminated and np.all(obs[..., -1] == obs[0, 0, -1])
        levels.append(int(obs[0, 0, -1]))
    assert levels == [round(255 * (20 - k) / 20) for k in range(1, 21)]  # 242, 230, ..., 13, 0 on the last step


def test_start_speed_range_draws_the_start_speed_and_leaves_the_rest_of_the_reset():
    plain = gym.make("SafeBEV-LaneKeep-v0", config={"bev_size": 32})
    spread = gym.make("SafeBEV-LaneKeep-v0", config={"bev_size": 32, "start_speed_range": [0.3, 1.3]})
    speeds = []
    for seed in range(10):
        frame, _ = plain.reset(seed=seed)
        obs, _ = spread.reset(seed=seed)
        np.testing.assert_array_equal(obs, frame)  # the same road and start position: only the speed was drawn
        ego = spread.unwrapped.vehicle
        speeds.append(ego.speed)
        assert 0.3 * 12.0 <= ego.speed <= 1.3 * 12.0  # LaneKeep's limit is 12 m/s
        assert spread.unwrapped._route_state.speed_along == pytest.approx(ego.speed, rel=1e-6)
    assert np.std(speeds) > 2.0 and max(speeds) > plain.unwrapped.vehicle.speed  # above the 0.8 x limit start cap too


@pytest.mark.parametrize("bad", [(0.5,), (0.9, 0.3), (-0.1, 0.5), (0.5, 3.0), "fast", (0.2, float("nan"))])
def test_bad_start_speed_range_is_named(bad):
    with pytest.raises(ValueError, match="start_speed_range"):
        gym.make("SafeBEV-LaneKeep-v0", config={"start_speed_range": bad})


def test_semantic_mode_and_size():
    env = gym.make("SafeBEV-Highway-v0", config={"bev_mode": "semantic", "bev_size": 96})
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape and obs.shape[:2] == (96, 96) and obs.shape[2] >= 7
    assert obs.dtype == np.uint8


def test_render_rgb_array_shows_the_road():
    env = gym.make("SafeBEV-Highway-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.mean() > 10  # not a blank surface
    env.close()


def test_render_human_opens_a_window():
    # In a child process: SDL's dummy video driver (a window without a screen) must not leak into the
    # offscreen rgb_array rendering of the other tests, which it turns black.
    code = (
        "import gymnasium as gym, numpy as np, sb3_latent_safe\n"
        "env = gym.make('SafeBEV-Highway-v0', render_mode='human'); env.reset(seed=0); env.step(np.zeros(2))\n"
        "assert env.render() is None and env.unwrapped.viewer is not None and not env.unwrapped.viewer.offscreen\n"
        "env.close(); print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-2000:]
