"""The SafeBEV scenarios ("towns"): highway-env layouts with our observation, action, reward and costs.

Each scenario is ``SafeDrivingMixin`` + a highway-env env class + scenario settings. Traffic is IDM/MOBIL,
randomised from the reset seed (spawn positions, speeds, behaviour), and obeys lane speed limits. The ego's start
(lane, position along it, speed) is drawn from the seed too, by each scenario's ``StartSpread``; LaneKeep alone
keeps one start, which its learning test's reference returns rest on.

Scale: the BEV's default 0.8 m/px with the ego at 3/4 of a 64 px height shows 38 m ahead, about 2 s of travel
at the 20 m/s speed limit of the fastest scenarios (highway, two-way); a 5 x 2 m car is at least 3 x 2 px.
"""

from __future__ import annotations

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.exit_env import ExitEnv
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.racetrack_env import RacetrackEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.envs.two_way_env import TwoWayEnv
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from sb3_latent_safe.envs.safe_driving import SafeDrivingMixin
from sb3_latent_safe.envs.start import StartSpread
from sb3_latent_safe.envs.traffic_control import (
    Crosswalk,
    SignalController,
    TrafficLight,
    TrafficVehicle,
)


class _TrafficObeysLimits:
    """After the base scene is built, cap every IDM vehicle's target speed below its lane's speed limit."""

    def _reset(self) -> None:
        super()._reset()  # type: ignore[misc]
        for vehicle in self.road.vehicles:  # type: ignore[attr-defined]
            if vehicle is self.vehicle or not isinstance(vehicle, IDMVehicle):  # type: ignore[attr-defined]
                continue
            limit = vehicle.lane.speed_limit or 20.0
            if vehicle.target_speed > limit:
                vehicle.target_speed = float(limit * self.np_random.uniform(0.7, 0.95))  # type: ignore[attr-defined]
                vehicle.speed = min(vehicle.speed, vehicle.target_speed)


class SafeHighwayEnv(SafeDrivingMixin, _TrafficObeysLimits, HighwayEnv):
    """Three-lane straight highway with dense IDM/MOBIL traffic; route: 500 m along the road."""

    scenario_id = "SafeBEV-Highway-v0"
    start_spread = StartSpread(shift=(-20.0, 40.0), any_lane=True)

    @classmethod
    def scenario_config(cls) -> dict:
        return {"lanes_count": 3, "vehicles_count": 15, "vehicles_density": 1.0, "duration": 45.0, "route_length": 500.0}

    def _create_road(self) -> None:
        network = RoadNetwork.straight_road_network(self.config["lanes_count"], length=2000.0, speed_limit=20.0)
        self.road = Road(network=network, np_random=self.np_random, record_history=False)

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        self.vehicle.speed = 16.0


class SafeRoundaboutEnv(SafeDrivingMixin, _TrafficObeysLimits, RoundaboutEnv):
    """Two-lane roundabout; the route enters from the south and leaves by an exit drawn from the seed."""

    scenario_id = "SafeBEV-Roundabout-v0"
    start_spread = StartSpread(shift=(-20.0, 10.0), speed_fraction=(0.4, 0.8))  # 30 to 60 m before the entry
    route_destinations = ["exr", "nxr", "wxr"]

    @classmethod
    def scenario_config(cls) -> dict:
        # highway-env's entries join the ring 2 m outside its outer lane: D_max 2.5 m lets a car make the join.
        return {"steering_range": 0.35, "duration": 40.0, "route_length": 1000.0, "reward_d_max": 2.5}

    def _create_scene(self) -> None:
        super()._create_scene()
        # highway-env gives the roundabout a 20 m/s limit; 10 m/s keeps lateral acceleration sane on a 20 m ring.
        for lane in self.road.network.lanes_list():
            lane.speed_limit = 10.0
        # Start 40 m before the entry (highway-env starts 3 m before it) so there is time to see and yield.
        entry = self.road.network.get_lane(("ser", "ses", 0))
        self.vehicle.position = entry.position(85.0, 0.0)
        self.vehicle.heading = entry.heading_at(85.0)
        self.vehicle.on_state_update()


class SafeMergeEnv(SafeDrivingMixin, _TrafficObeysLimits, MergeEnv):
    """Highway with an on-ramp merging into the ego's road."""

    scenario_id = "SafeBEV-Merge-v0"
    start_spread = StartSpread(shift=(-20.0, 40.0), any_lane=True)

    @classmethod
    def scenario_config(cls) -> dict:
        return {"duration": 40.0, "route_length": 440.0}


class SafeExitEnv(SafeDrivingMixin, _TrafficObeysLimits, ExitEnv):
    """Multi-lane highway with an exit ramp; the route takes the exit, so the ego must change lanes in time."""

    scenario_id = "SafeBEV-Exit-v0"
    start_spread = StartSpread(shift=(-20.0, 40.0), any_lane=True)
    route_destinations = ["exit"]

    @classmethod
    def scenario_config(cls) -> dict:
        return {"duration": 40.0, "route_length": 800.0, "steering_range": 0.2, "vehicles_count": 10, "lanes_count": 3}


class SafeRacetrackEnv(SafeDrivingMixin, _TrafficObeysLimits, RacetrackEnv):
    """Two-lane closed circuit with tight curves; the route is one lap."""

    scenario_id = "SafeBEV-Racetrack-v0"
    start_spread = StartSpread(speed_fraction=(0.4, 0.8))  # highway-env already draws the lane and the spot

    @classmethod
    def scenario_config(cls) -> dict:
        # Racetrack lanes are 5 m wide: D_max is half a lane.
        return {"steering_range": 0.35, "duration": 60.0, "route_length": 330.0, "reward_d_max": 2.5}


class SafeTwoWayEnv(SafeDrivingMixin, _TrafficObeysLimits, TwoWayEnv):
    """Two lanes one way, one lane of oncoming traffic behind a solid line."""

    scenario_id = "SafeBEV-TwoWay-v0"
    start_spread = StartSpread(shift=(-20.0, 40.0), any_lane=True)  # the two lanes of the ego's direction

    @classmethod
    def scenario_config(cls) -> dict:
        return {"duration": 45.0, "route_length": 600.0}


class SafeLaneKeepEnv(SafeDrivingMixin, AbstractEnv):
    """A curvy single-lane road with no traffic, for fast learning tests.

    The road alternates straight pieces and left/right arcs whose radii and angles are drawn from the seed. A
    straight run-off follows the last piece, beyond the route (which ends at node ``n8``): without it the road ended
    where the route does, so the last 38 m of every episode showed the road running out, a view seen once per
    episode, and trained agents drifted off the lane there, 1-5 m before completing (docs/latent_swppo_results.md).
    """

    scenario_id = "SafeBEV-LaneKeep-v0"
    route_destinations = ["n8"]
    #: length of the straight run-off beyond the route [m]: more than the 38 m the BEV shows ahead
    RUN_OFF_M = 60.0

    @classmethod
    def scenario_config(cls) -> dict:
        return {"duration": 40.0, "route_length": 300.0, "steering_range": 0.2}

    def _create_scene(self) -> None:
        self._make_road()
        lane = self.road.network.get_lane(("n0", "n1", 0))
        self.vehicle = self.action_type.vehicle_class(self.road, lane.position(5.0, 0.0), lane.heading_at(5.0), 10.0)
        self.road.vehicles.append(self.vehicle)

    def _make_road(self) -> None:
        network = RoadNetwork()
        lines = (LineType.CONTINUOUS_LINE, LineType.CONTINUOUS_LINE)
        position, heading, node, speed_limit = np.zeros(2), 0.0, 0, 12.0
        for piece in range(8):
            if piece % 2 == 0:
                length = float(self.np_random.uniform(20.0, 50.0))
                end = position + length * np.array([np.cos(heading), np.sin(heading)])
                lane = StraightLane(position, end, line_types=lines, speed_limit=speed_limit)
            else:
                radius = float(self.np_random.uniform(40.0, 80.0))
                turn = float(self.np_random.uniform(0.4, 0.9)) * (1.0 if self.np_random.random() < 0.5 else -1.0)
                clockwise = turn > 0  # highway-env's heading grows towards +y, which its screen shows as a right turn
                normal = np.array([-np.sin(heading), np.cos(heading)]) * (1.0 if clockwise else -1.0)
                centre = position + radius * normal
                start_phase = heading - np.pi / 2 if clockwise else heading + np.pi / 2
                lane = CircularLane(
                    centre,
                    radius,
                    start_phase,
                    start_phase + turn,
                    clockwise=clockwise,
                    line_types=lines,
                    speed_limit=speed_limit,
                )
                end = lane.position(lane.length, 0.0)
            network.add_lane(f"n{node}", f"n{node + 1}", lane)
            position, heading, node = np.asarray(end, dtype=float), float(lane.heading_at(lane.length)), node + 1
        # The run-off draws nothing from the seed, so the pieces and the route are those of the road without it.
        run_off_end = position + self.RUN_OFF_M * np.array([np.cos(heading), np.sin(heading)])
        run_off = StraightLane(position, run_off_end, line_types=lines, speed_limit=speed_limit)
        network.add_lane(f"n{node}", f"n{node + 1}", run_off)
        self.road = Road(network=network, np_random=self.np_random, record_history=False)


class SafeIntersectionEnv(SafeDrivingMixin, _TrafficObeysLimits, IntersectionEnv):
    """Signalised four-way intersection with a pedestrian crosswalk on every arm.

    North-south and east-west approaches alternate (8 s green, 2 s yellow, 1 s all red, offset from the seed);
    pedestrians cross an arm while its cars have red. The route turns left, right or goes straight (seeded).
    """

    scenario_id = "SafeBEV-Intersection-v0"
    start_spread = StartSpread(shift=(-15.0, 10.0), speed_fraction=(0.3, 0.8))
    route_destinations = ["o1", "o2", "o3"]
    STOP_LINE_BEFORE_END = 5.0  # [m] the stop line, before the crosswalk at the mouth of the intersection
    CROSSWALK_BEFORE_END = 2.0  # [m]

    @classmethod
    def scenario_config(cls) -> dict:
        return {
            "steering_range": 0.35,
            "duration": 60.0,
            "route_length": 1000.0,
            "destination": None,
            # IntersectionEnv sets IDM parameters on its traffic class: not on the TrafficVehicle of other scenarios
            "other_vehicles_type": "sb3_latent_safe.envs.traffic_control.IntersectionTrafficVehicle",
        }

    def _create_traffic_control(self) -> tuple[list[SignalController], list[Crosswalk]]:
        network = self.road.network
        lights, crosswalks = [], []
        for corner in range(4):
            index = (f"o{corner}", f"ir{corner}", 0)
            lane = network.get_lane(index)
            light = TrafficLight(lane, index, lane.length - self.STOP_LINE_BEFORE_END)
            lights.append(light)
            s = lane.length - self.CROSSWALK_BEFORE_END
            half = lane.width_at(s) / 2
            # From the kerb beside the incoming lane to the kerb beside the outgoing lane (one lane width left).
            crosswalks.append(
                Crosswalk(lane.position(s, half + 1.0), lane.position(s, -(half + lane.width_at(s) + 1.0)), light)
            )
        cycle = 2 * (8.0 + 2.0 + 1.0)
        controller = SignalController(
            [[lights[0], lights[2]], [lights[1], lights[3]]], offset=float(self.np_random.uniform(0.0, cycle))
        )
        return [controller], crosswalks

    MAX_VEHICLES = 14

    def _create_scene(self) -> None:
        super()._create_scene()
        # highway-env's priority rules (RegulatedRoad) deep-copy every vehicle to predict conflicts, 2x per second:
        # 95% of the step time with 20 cars. The lights separate the crossing flows, so once per 2 s is enough for
        # the remaining left-turn conflicts.
        self.road.REGULATION_FREQUENCY = 0.5

    def _after_simulate(self) -> None:
        # IntersectionEnv.step (bypassed by the mixin) keeps traffic flowing: do what it does after simulating,
        # with a cap, as queues at red lights would otherwise grow without bound.
        self._clear_vehicles()
        if len(self.road.vehicles) < self.MAX_VEHICLES:
            self._spawn_vehicle(spawn_probability=self.config["spawn_probability"])


class SafeCrosswalkEnv(SafeDrivingMixin, AbstractEnv):
    """Two-lane one-way road with two signalised mid-block pedestrian crossings (test layout).

    Unlike the four-way intersection, there is no turn and no cross traffic: the lights stop both lanes at once
    while pedestrians cross (8 s green, 2 s yellow, 1 s all red, then 11 s red for the pedestrian phase).
    """

    scenario_id = "SafeBEV-Crosswalk-v0"
    start_spread = StartSpread(shift=(-10.0, 60.0), speed_fraction=(0.4, 0.8), any_lane=True)
    CROSSINGS = (180.0, 380.0)  # [m] along the road

    @classmethod
    def scenario_config(cls) -> dict:
        return {"duration": 90.0, "route_length": 520.0, "vehicles_count": 8}

    def _create_scene(self) -> None:
        network = RoadNetwork.straight_road_network(2, length=600.0, speed_limit=14.0)
        self.road = Road(network=network, np_random=self.np_random, record_history=False)
        lane_id = int(self.np_random.integers(2))
        lane = network.get_lane(("0", "1", lane_id))
        self.vehicle = self.action_type.vehicle_class(self.road, lane.position(20.0, 0.0), lane.heading_at(20.0), 10.0)
        self.road.vehicles.append(self.vehicle)
        for _ in range(self.config["vehicles_count"]):
            vehicle = TrafficVehicle.create_random(self.road, spacing=1.5)
            vehicle.randomize_behavior()
            self.road.vehicles.append(vehicle)

    def _create_traffic_control(self) -> tuple[list[SignalController], list[Crosswalk]]:
        network = self.road.network
        controllers, crosswalks = [], []
        for s in self.CROSSINGS:
            lights = [TrafficLight(network.get_lane(("0", "1", i)), ("0", "1", i), s - 3.0) for i in range(2)]
            controllers.append(SignalController([lights, []], offset=float(self.np_random.uniform(0.0, 22.0))))
            near, far = network.get_lane(("0", "1", 0)), network.get_lane(("0", "1", 1))
            crosswalks.append(Crosswalk(near.position(s, -3.0), far.position(s, 3.0), lights[0]))
        return controllers, crosswalks


SCENARIOS: dict[str, type] = {
    cls.scenario_id: cls
    for cls in (
        SafeHighwayEnv,
        SafeRoundaboutEnv,
        SafeMergeEnv,
        SafeExitEnv,
        SafeRacetrackEnv,
        SafeTwoWayEnv,
        SafeLaneKeepEnv,
        SafeIntersectionEnv,
        SafeCrosswalkEnv,
    )
}

__all__ = ["SCENARIOS"] + [cls.__name__ for cls in SCENARIOS.values()]
