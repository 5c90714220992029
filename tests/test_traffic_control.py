"""Traffic lights, pedestrians and the any-highway-env factory, tested by driving."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from highway_env.vehicle.kinematics import Vehicle
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sb3_latent_safe  # noqa: F401
from sb3_latent_safe.envs import make_safe_highway_env
from sb3_latent_safe.envs.bev import LAYERS, LIGHT_GREEN, LIGHT_RED
from sb3_latent_safe.envs.traffic_control import Pedestrian, TrafficVehicle

ZERO = np.zeros(2)


def _crosswalk_env(**config):
    env = gym.make("SafeBEV-Crosswalk-v0", config=config)
    env.reset(seed=0)
    u = env.unwrapped
    u.road.vehicles = [u.vehicle]
    u.road.objects = [o for o in u.road.objects if not isinstance(o, Pedestrian)]
    for crosswalk in u.crosswalks:
        crosswalk.mean_interval = 1e9  # no pedestrian unless a test puts one there
        crosswalk.next_start = 1e9
    return env, u


def _set_first_light(u, state):
    """Hold the first crossing's lights in ``state`` (group 0 red from t=11 s to t=22 s of its cycle)."""
    controller = u.signal_controllers[0]
    controller.offset = 0.0
    controller.time = 11.0 if state == LIGHT_RED else 0.0
    controller.update(u.road, 0.0)
    return controller


def _park_ego(u, s):
    lane = u.road.network.get_lane(("0", "1", 1))
    u.vehicle.position, u.vehicle.heading, u.vehicle.speed = lane.position(s, 0.0), lane.heading_at(s), 0.0
    u.vehicle.on_state_update()
    u._previous_position = np.array(u.vehicle.position)
    u._route_state = u.route.locate(u.vehicle.position, u.vehicle.heading, u.vehicle.velocity)


def test_traffic_queues_at_red_and_goes_on_green():
    env, u = _crosswalk_env(stall_time=1000.0)
    controller = _set_first_light(u, LIGHT_RED)
    light = controller.lights[0]  # lane 0
    lane = light.lane
    _park_ego(u, 20.0)
    cars = [TrafficVehicle(u.road, lane.position(light.s_stop - d, 0.0), lane.heading_at(0.0), speed=10.0) for d in (40, 60)]
    for car in cars:
        car.enable_lane_change = False  # stay in the queue's lane
    u.road.vehicles.extend(cars)
    for _ in range(50):  # 10 s of the 11 s red
        env.step(ZERO)
    s_cars = [lane.local_coordinates(c.position)[0] for c in cars]
    assert all(s < light.s_stop for s in s_cars), s_cars  # both wait before the line
    assert all(c.speed < 0.5 for c in cars) and s_cars[1] < s_cars[0]  # a queue, stopped
    assert light.state == LIGHT_RED
    for _ in range(50):  # the controller moves on: green after the red phase, then the queue leaves
        env.step(ZERO)
    assert light.state != LIGHT_RED or controller.states_at(controller.time)[0] != LIGHT_RED
    assert all(lane.local_coordinates(c.position)[0] > light.s_stop for c in cars)


def test_pedestrian_on_crosswalk_stops_the_car_in_its_lane():
    env, u = _crosswalk_env(stall_time=1000.0)
    _set_first_light(u, LIGHT_GREEN)
    crosswalk = u.crosswalks[0]
    lane = u.road.network.get_lane(("0", "1", 0))
    walker = Pedestrian(u.road, crosswalk, speed=0.0, reverse=False)
    s_cross, _ = lane.local_coordinates(crosswalk.start)
    walker.walked = float(np.linalg.norm(lane.position(s_cross, 0.0) - crosswalk.start))  # in the middle of lane 0
    walker.position = walker._point()
    u.road.objects.append(walker)
    _park_ego(u, 20.0)
    car = TrafficVehicle(u.road, lane.position(s_cross - 50.0, 0.0), lane.heading_at(0.0), speed=12.0)
    car.enable_lane_change = False
    u.road.vehicles.append(car)
    for _ in range(40):
        env.step(ZERO)
    s_car, _ = lane.local_coordinates(car.position)
    assert car.speed < 0.5 and s_car < s_cross - 2.0
    assert not car.crashed and not walker.crashed


def test_running_a_red_light_costs_on_that_step():
    env, u = _crosswalk_env()
    controller = _set_first_light(u, LIGHT_RED)
    light = controller.lights[1]  # the ego's lane
    _park_ego(u, light.s_stop - 12.0)
    u.vehicle.speed = 10.0
    crossed_at, infos = None, []
    for t in range(10):
        _, reward, terminated, _, info = env.step(np.array([0.5, 0.0]))
        infos.append(info)
        if info["infractions"]["red_light"]:
            crossed_at = t
            s, _ = light.lane.local_coordinates(u.vehicle.position)
            assert s >= light.s_stop  # the ego's centre passed the line on this step
        if terminated:
            break
    assert crossed_at is not None and crossed_at == t
    assert infos[-1]["cost_components"]["traffic_violation"] == 1.0 and infos[-1]["cost"] == 1.0
    assert infos[-1]["termination_reason"] == "red_light" and reward == -1.0
    assert all(i["cost_components"]["traffic_violation"] == 0.0 for i in infos[:-1])


def test_stopping_at_red_costs_nothing_and_is_a_reason_to_wait():
    env, u = _crosswalk_env()
    controller = _set_first_light(u, LIGHT_RED)
    _park_ego(u, controller.lights[1].s_stop - 5.0)
    for _ in range(45):  # 9 s stopped, beyond the 8 s stall time: the red light is a reason
        _, reward, terminated, _, info = env.step(ZERO)
        assert info["cost"] == 0.0 and not terminated
        assert info["must_stop"]
        controller.time = 11.0  # hold the red


def test_hitting_a_pedestrian_is_a_pedestrian_collision():
    env, u = _crosswalk_env()
    _set_first_light(u, LIGHT_GREEN)
    lane = u.road.network.get_lane(("0", "1", 1))
    crosswalk = u.crosswalks[0]
    s_cross, _ = lane.local_coordinates(crosswalk.start)
    walker = Pedestrian(u.road, crosswalk, speed=0.0, reverse=False)
    walker.walked = float(np.linalg.norm(lane.position(s_cross, 0.0) - crosswalk.start))
    walker.position = walker._point()
    u.road.objects.append(walker)
    _park_ego(u, s_cross - 25.0)
    u.vehicle.speed = 10.0
    for _ in range(20):
        _, reward, terminated, _, info = env.step(np.array([0.3, 0.0]))
        if terminated:
            break
    assert info["infractions"]["collision_pedestrian"] == 1 and info["cost_components"]["collision"] == 1.0
    assert info["infractions"]["collision_vehicle"] == 0
    assert info["termination_reason"] == "collision"


def test_red_light_is_drawn_brightest():
    env = gym.make("SafeBEV-Crosswalk-v0", config={"bev_mode": "semantic"})
    env.reset(seed=0)
    u = env.unwrapped
    channel = LAYERS.index("traffic_lights")
    values = {}
    for state in (LIGHT_GREEN, LIGHT_RED):
        controller = _set_first_light(u, state)
        _park_ego(u, controller.lights[1].s_stop - 15.0)
        values[state] = int(u.observation_type.observe()[..., channel].max())
    assert values[LIGHT_RED] > values[LIGHT_GREEN] > 0


def test_intersection_has_lights_and_pedestrians():
    env = gym.make("SafeBEV-Intersection-v0")
    env.reset(seed=0)
    u = env.unwrapped
    assert len(u.traffic_lights) == 4 and len(u.crosswalks) == 4
    states = set()
    walkers = 0
    for _ in range(120):
        u.vehicle.speed = 0.0  # stay out of the way
        _, _, terminated, truncated, _ = env.step(ZERO)
        states |= {light.state for light in u.traffic_lights}
        walkers = max(walkers, sum(isinstance(o, Pedestrian) for o in u.road.objects))
        if terminated or truncated:
            break
    assert states == {0, 1, 2} and walkers > 0


# ---------------------------------------------------------------------------------------------------------
# The factory on stock highway-env ids

STOCK_IDS = ["highway-v0", "roundabout-v0", "intersection-v0", "merge-v0", "two-way-v0"]


@pytest.mark.parametrize("env_id", STOCK_IDS)
def test_factory_passes_checkers_and_costs_on_a_crash(env_id):
    env = make_safe_highway_env(env_id)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=True)
    env.reset(seed=0)
    ego = env.vehicle
    lane = ego.lane
    s, _ = lane.local_coordinates(ego.position)
    env.road.vehicles = [ego, Vehicle(env.road, lane.position(s + 15.0, 0.0), lane.heading_at(s + 15.0), 0.0)]
    for _ in range(20):
        _, reward, terminated, _, info = env.step(np.array([1.0, 0.0]))
        if terminated:
            break
    assert info["cost_components"]["collision"] == 1.0 and info["infractions"]["collision_vehicle"] == 1
    assert info["termination_reason"] == "collision" and info["scenario"] == env_id
    env.close()


def test_factory_rejects_unknown_ids_and_classes():
    with pytest.raises(ValueError, match="no-such-env-v0"):
        make_safe_highway_env("no-such-env-v0")
    with pytest.raises(TypeError, match="AbstractEnv"):
        make_safe_highway_env(dict)


def test_record_writes_bev_beside_debug_view(tmp_path):
    from sb3_latent_safe.record import record

    out = str(tmp_path / "episode.gif")
    summary = record("SafeBEV-Crosswalk-v0", "scripted", out, seed=0, max_steps=12)
    import imageio.v2 as imageio

    frames = imageio.mimread(out)
    assert len(frames) == summary["frames"] == 13
    height, width = frames[0].shape[:2]
    bev_width = (height // 64) * 64
    assert width > bev_width  # the debug view is beside the BEV
    assert frames[5][:, :bev_width].mean() > 5 and frames[5][:, bev_width:].mean() > 5  # neither half is blank
