"""The env speed-ups change nothing: traces identical to the reference commit's, and each pruned lookup equal to
highway-env's own on the scenarios' roads.

``tests/data/env_traces.json`` holds the reference traces (``tests/env_traces.py``: running SHA-256 digests of every
step's observation bytes, reward, flags and info, every 20 steps), recorded with the code before the speed-ups by
``tests/data/make_env_traces.py``. The default suite checks the first 60 steps of seed 0 on every scenario with both
drivers; the slow test checks every recorded seed and step. Both compute their traces in a subprocess with numpy's
AVX-512 kernels off, as the references were recorded (``env_traces.PORTABLE_NUMPY_ENV``): otherwise the last bits
depend on the CPU.
"""

from __future__ import annotations

import copy
import json
import os

import gymnasium as gym
import numpy as np
import pytest
from env_traces import DRIVERS, first_difference, trace, trace_key, traces_in_subprocess
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road

from sb3_latent_safe.envs import SCENARIOS, traffic_control
from sb3_latent_safe.envs.scripted import ScriptedDriver
from sb3_latent_safe.envs.traffic_control import PrunedRegulatedRoad, PrunedRoad, TrafficVehicle, closest_lane_index

REFERENCE = os.path.join(os.path.dirname(__file__), "data", "env_traces.json")
QUICK_STEPS = 60


@pytest.fixture(scope="module")
def reference() -> dict:
    with open(REFERENCE) as handle:
        return json.load(handle)


@pytest.fixture(scope="module")
def quick_traces(reference) -> dict:
    jobs = [(env_id, driver, reference["seeds"][0]) for env_id in sorted(SCENARIOS) for driver in sorted(DRIVERS)]
    return traces_in_subprocess(jobs, QUICK_STEPS, reference["window"])


@pytest.mark.parametrize("driver", sorted(DRIVERS))
@pytest.mark.parametrize("env_id", sorted(SCENARIOS))
def test_first_steps_match_reference(reference, quick_traces, env_id, driver):
    window = reference["window"]
    current = quick_traces[trace_key(env_id, driver, reference["seeds"][0])]
    expected = reference["traces"][trace_key(env_id, driver, reference["seeds"][0])][: QUICK_STEPS // window]
    assert first_difference(expected, current, window) is None


@pytest.mark.slow
def test_every_recorded_step_matches_reference(reference):
    jobs = [(env_id, driver, seed) for env_id in sorted(SCENARIOS) for driver in DRIVERS for seed in reference["seeds"]]
    current = traces_in_subprocess(jobs, reference["steps"], reference["window"])
    bad = {key: first_difference(reference["traces"][key], value, reference["window"]) for key, value in current.items()}
    assert {key: why for key, why in bad.items() if why is not None} == {}


def test_trace_detects_a_changed_step(monkeypatch):
    """A one-ulp change in one step's reward changes the trace from that step's window on."""
    window = 5
    clean = trace("SafeBEV-LaneKeep-v0", "scripted", 0, 20, window)
    from sb3_latent_safe.envs.safe_driving import SafeDrivingMixin

    original = SafeDrivingMixin._reward
    calls = {"n": 0}

    def nudged(self, action):
        calls["n"] += 1
        value = original(self, action)
        return float(np.nextafter(value, np.inf)) if calls["n"] == 7 else value

    monkeypatch.setattr(SafeDrivingMixin, "_reward", nudged)
    changed = trace("SafeBEV-LaneKeep-v0", "scripted", 0, 20, window)
    assert changed[0] == clean[0] and changed[1] != clean[1]
    assert "steps 6-10" in first_difference(clean, changed, window)


def _scene(env_id: str, seed: int, steps: int):
    """A scenario after ``steps`` scripted steps (traffic spread over the road)."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    driver = ScriptedDriver(env)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(driver())
        if terminated or truncated:
            break
    return env


@pytest.mark.parametrize("env_id", sorted(SCENARIOS))
def test_closest_lane_index_equals_full_scan(env_id, monkeypatch):
    monkeypatch.setattr(traffic_control, "_MIN_LANES", 0)  # the bounds on every network, however small
    env = _scene(env_id, 0, 5)
    network = env.unwrapped.road.network
    indexes = [(a, b, i) for a, tos in network.graph.items() for b, lanes in tos.items() for i in range(len(lanes))]
    rng = np.random.default_rng(0)
    for _ in range(300):
        lane_index = indexes[rng.integers(len(indexes))]
        lane = network.get_lane(lane_index)
        s = rng.uniform(-10.0, lane.length + 10.0)
        position = lane.position(s, rng.normal(0.0, 3.0))
        heading = lane.heading_at(s) + rng.normal(0.0, 0.5)
        hint = indexes[rng.integers(len(indexes))] if rng.random() < 0.3 else lane_index  # a wrong hint too
        assert closest_lane_index(network, position, heading, hint) == network.get_closest_lane_index(position, heading)
    env.close()


@pytest.mark.parametrize("env_id", sorted(SCENARIOS))
def test_pruned_neighbour_search_equals_highway_env(env_id, monkeypatch):
    monkeypatch.setattr(traffic_control, "_NEIGHBOUR_MIN_USERS", 0)  # the prefilter however few the road users
    env = _scene(env_id, 1, 30)
    road = env.unwrapped.road
    assert type(road) in (PrunedRoad, PrunedRegulatedRoad)
    checked = 0
    for vehicle in road.vehicles:
        lanes = [vehicle.lane_index, *road.network.side_lanes(vehicle.lane_index)]
        for lane_index in lanes:
            for connected in (False, True):
                road.neighbour_vehicles_connected_lanes = connected
                assert road.neighbour_vehicles(vehicle, lane_index) == Road.neighbour_vehicles(road, vehicle, lane_index)
                checked += 1
    road.neighbour_vehicles_connected_lanes = False
    assert checked > 0
    env.close()


def test_pruned_neighbour_search_keeps_ties_and_lane_bounds():
    """Road users tied in s, or exactly on a bound of ``on_lane(margin=1)``, where a vectorised coordinate that is
    one bit off would pick another neighbour: the answer stays highway-env's."""
    env = _scene("SafeBEV-Highway-v0", 2, 10)
    road = env.unwrapped.road
    assert len(road.vehicles) + len(road.objects) >= traffic_control._NEIGHBOUR_MIN_USERS  # the pruned path
    ego = road.vehicles[0]
    lane = road.network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    others = [v for v in road.vehicles[1:] if v.lane_index[:2] == ego.lane_index[:2]]
    assert len(others) >= 6
    placements = [
        (s + 12.0, 0.0),  # two users tied ahead: the last in order is the front neighbour
        (s + 12.0, 0.5),
        (s - 9.0, -0.5),  # two tied behind: the first in order is the rear neighbour
        (s - 9.0, 0.0),
        (s + 7.0, lane.width / 2 + 1.0),  # exactly on the lateral bound (inside) and just beyond it
        (s + 5.0, np.nextafter(lane.width / 2 + 1.0, np.inf)),
    ]
    for vehicle, (longitudinal, lateral) in zip(others, placements):
        vehicle.position = lane.position(longitudinal, lateral)
    checked = 0
    for vehicle in road.vehicles:
        for lane_index in [vehicle.lane_index, *road.network.side_lanes(vehicle.lane_index)]:
            for connected in (False, True):
                road.neighbour_vehicles_connected_lanes = connected
                assert road.neighbour_vehicles(vehicle, lane_index) == Road.neighbour_vehicles(road, vehicle, lane_index)
                checked += 1
    front, rear = road.neighbour_vehicles(ego, ego.lane_index)
    assert checked > 0 and front is not None and rear is not None
    env.close()


def test_pruned_priority_rules_equal_highway_env():
    """Same conflicts on every pair of a busy intersection, and the same yielding after enforcing the rules."""
    env = _scene("SafeBEV-Intersection-v0", 3, 40)
    road = env.unwrapped.road
    assert type(road) is PrunedRegulatedRoad and any(isinstance(v, TrafficVehicle) for v in road.vehicles)
    times = np.arange(0.25, 3, 0.25)
    for i, v1 in enumerate(road.vehicles):
        for v2 in road.vehicles[i + 1 :]:
            expected = RegulatedRoad.is_conflict_possible(v1, v2)
            p1, h1 = v1.predict_trajectory_constant_speed(times)
            p2, h2 = v2.predict_trajectory_constant_speed(times)
            first = (np.array(p1).reshape(-1, 2), list(p1), list(h1))
            second = (np.array(p2).reshape(-1, 2), list(p2), list(h2))
            assert PrunedRegulatedRoad._conflict(v1, v2, first, second) == bool(expected)
    env.close()
    # The whole enforcement on two copies of one scene: the same vehicles yield.
    env = _scene("SafeBEV-Intersection-v0", 3, 40)
    pruned = env.unwrapped.road
    plain = copy.deepcopy(pruned)
    plain.__class__ = RegulatedRoad
    pruned.enforce_road_rules()
    plain.enforce_road_rules()

    def state(road):
        return [(getattr(v, "is_yielding", False), getattr(v, "target_speed", None)) for v in road.vehicles]

    assert state(pruned) == state(plain)
    env.close()


@pytest.mark.parametrize("env_id", ["SafeBEV-Highway-v0", "SafeBEV-Intersection-v0", "SafeBEV-Crosswalk-v0"])
def test_pruned_collision_loop_equals_highway_env(env_id, monkeypatch):
    monkeypatch.setattr(traffic_control, "_NEIGHBOUR_MIN_USERS", 0)
    """One simulation step of two copies of a scene with the road users pushed together: the same crashes and impacts."""
    env = _scene(env_id, 2, 10)
    pruned = env.unwrapped.road
    rng = np.random.default_rng(0)
    ego = env.unwrapped.vehicle
    for k, user in enumerate(pruned.vehicles[1::2]):  # every other vehicle next to the ego or another one: some touch
        anchor = ego if k == 0 else pruned.vehicles[int(rng.integers(len(pruned.vehicles)))]
        user.position = anchor.position + rng.normal(0.0, 1.0 if k == 0 else 2.5, size=2)
    plain = copy.deepcopy(pruned)
    plain.__class__ = Road if type(pruned) is PrunedRoad else RegulatedRoad
    pruned.step(0.1)
    plain.step(0.1)

    def state(road):
        return [
            (u.crashed, tuple(np.asarray(u.impact).tolist()) if u.impact is not None else None, u.hit)
            for u in road.vehicles + road.objects
        ]

    assert state(pruned) == state(plain)
    assert any(u.crashed for u in pruned.vehicles) and ego in pruned.vehicles
    env.close()


def test_an_intersection_leaves_other_scenarios_traffic_alone():
    # highway-env's IntersectionEnv writes IDM parameters onto its traffic class at every reset; with a class of its
    # own, a scenario's trace is the same whether or not an intersection was built before it in the process
    fresh = trace("SafeBEV-Crosswalk-v0", "scripted", 0, QUICK_STEPS)
    params = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")
    before = {name: getattr(TrafficVehicle, name) for name in params}
    env = gym.make("SafeBEV-Intersection-v0")
    env.reset(seed=0)
    kinds = {type(v).__name__ for v in env.unwrapped.road.vehicles}
    assert "IntersectionTrafficVehicle" in kinds and "TrafficVehicle" not in kinds, kinds
    env.close()
    assert {name: getattr(TrafficVehicle, name) for name in params} == before
    assert trace("SafeBEV-Crosswalk-v0", "scripted", 0, QUICK_STEPS) == fresh
