"""``SafeDrivingMixin``: gives a highway-env environment our observation, action, reward, costs and info.

It is a mixin placed before a highway-env env class in the MRO (``class X(SafeDrivingMixin, HighwayEnv)``),
not a ``gym.Wrapper``: several stock envs compute their discrete-action reward inside their own constructor
and crash with continuous actions, so reward, info and termination are replaced before the first reset.

Action: ``Box([-1, -1], [1, 1])`` in highway-env's ``ContinuousAction`` order: index 0 is acceleration/brake
(mapped to ``acceleration_range`` m/s^2), index 1 is steering (mapped to +-``steering_range`` rad). The
default steering range is narrower than highway-env's +-pi/4 so that a random driver stays on the road for a
while; scenarios with tight curves raise it.

Observation: the BEV of :mod:`sb3_latent_safe.envs.bev`, uint8 (H, W, 3) or (H, W, 9) in ``semantic`` mode.

Every step's ``info`` follows the contract of docs/design.md section 3: ``cost``, ``cost_components``, ``infractions``,
``distance``, ``off_road_distance``, ``route_progress``, ``termination_reason``, ``must_stop``, ``scenario``,
plus ``reward_terms`` and ``speed``.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import fields
from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.action import ContinuousAction
from highway_env.envs.common.observation import ObservationType
from highway_env.road.lane import AbstractLane, LineType
from highway_env.vehicle.objects import Landmark, Obstacle

from sb3_latent_safe.envs.bev import ACTOR_OBSTACLE, ACTOR_PEDESTRIAN, ACTOR_VEHICLE, BEVConfig, BEVRasteriser, lanes_of
from sb3_latent_safe.envs.costs import CostConfig, CostTracker, StepEvents
from sb3_latent_safe.envs.reward import RewardConfig, completion_reward, desired_speed, driving_reward
from sb3_latent_safe.envs.route import Route, RouteState, plan_route
from sb3_latent_safe.envs.start import StartSpread
from sb3_latent_safe.envs.traffic_control import LIGHT_RED, Crosswalk, SignalController, TrafficLight, pruned_road_class

SOLID_LINES = (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE)
# Vectorised prefilters: below this many road users a plain loop is as cheap; a user is ruled out only when it is
# beyond a test's bound by _SLACK metres, so rounding differences of the vectorised arithmetic cannot change a result.
_PREFILTER_MIN_USERS = 6
_SLACK = 1e-6
#: Value of the ``bev_speed_channel`` plane when the ego drives exactly at the speed limit (255 at 1.5 x the limit).
SPEED_LEVEL_AT_LIMIT = 170

# Our configuration keys and defaults. Every key is documented here; reward and cost keys are the fields of
# RewardConfig / CostConfig with a "reward_" / "cost_" prefix.
SAFE_DRIVING_DEFAULTS: dict[str, Any] = {
    "bev_size": 64,  # BEV height = width [px]
    "bev_metres_per_pixel": 0.8,
    "bev_ego_row_fraction": 0.75,  # ego at 3/4 of the height: it sees mostly ahead
    "bev_mode": "rgb",  # "rgb" (H, W, 3) or "semantic" (one channel per layer)
    # Append one uniform channel holding the ego's speed along its lane over the lane's speed limit (SPEED_LEVEL_AT_LIMIT
    # at the limit, 255 from 1.5x): a measurement the BEV cannot show at 1.6 m/px, where 12 and 13 m/s differ by 0.1 px
    # per step. Off by default: it changes the observation space.
    "bev_speed_channel": False,
    # Append one uniform channel holding the fraction of the time limit left (255 at reset, 0 on the last step): the
    # route-completion term and the truncation depend on the time left, so without it the value of a state is an
    # average over the times it is reached at, which pays speeding (fast drivers reach a place early, with a large
    # completion term ahead). Pardo et al., "Time Limits in Reinforcement Learning" (ICML 2018). After the speed
    # channel when both are on. Off by default: it changes the observation space.
    "bev_time_channel": False,
    # Draw the last this many metres of the route the full lane width (0: none), so the picture shows where the route,
    # and the route-completion term, ends. Off by default: it changes the observation.
    "bev_route_end_marker": 0.0,
    "steering_range": 0.15,  # [rad], action[1] = +-1 maps to +-steering_range
    "acceleration_range": (-4.0, 4.0),  # [m/s^2], action[0] = -1 / +1; symmetric so that action 0 coasts
    "policy_frequency": 5,  # [Hz]
    "simulation_frequency": 10,  # [Hz], 2 substeps per action: highway-env's IDM/MOBIL traffic dominates step time
    "duration": 60.0,  # [s] time limit (truncation)
    "route_length": 400.0,  # [m]
    "initial_speed_ratio": 0.8,  # the ego starts at most at this fraction of its lane's speed limit
    "start_spread": True,  # draw the ego's start (lane, position, speed) from the seed, by the scenario's StartSpread
    # (low, high): draw the ego's start speed uniformly from this range of its lane's speed limit, after the start
    # spread and on every scenario, LaneKeep included (None: the scenario's start speed). A training-side option
    # ("exploring starts"): an agent that always starts at one speed sees little of the others.
    "start_speed_range": None,
    "stall_time": 8.0,  # [s] stationary without a reason this long ends the episode (agent blocked)
    "other_vehicles_type": "sb3_latent_safe.envs.traffic_control.TrafficVehicle",  # IDM/MOBIL that never reverses
    **{f"reward_{f.name}": f.default for f in fields(RewardConfig)},
    **{f"cost_{f.name}": f.default for f in fields(CostConfig)},
}
# highway-env keys that this mixin owns through the keys above; setting them is an error, not a silent no-op.
_OWNED_KEYS = {"observation": "bev_*", "action": "steering_range / acceleration_range"}


class BEVObservation(ObservationType):
    """highway-env observation type that renders our BEV for the ego."""

    def __init__(self, env: SafeDrivingMixin) -> None:
        super().__init__(env)
        self.rasteriser = BEVRasteriser(env.bev_config())

    def space(self) -> spaces.Box:
        height, width, channels = self.rasteriser.observation_shape
        channels += int(bool(self.env.config["bev_speed_channel"])) + int(bool(self.env.config["bev_time_channel"]))
        return spaces.Box(0, 255, shape=(height, width, channels), dtype=np.uint8)

    def observe(self) -> np.ndarray:
        return self.env._render_bev(self.rasteriser)


class SafeDrivingMixin:
    """Route-following safe driving: BEV observation, continuous action, paper reward, costs, info contract."""

    scenario_id: str = "custom"
    # Set by the scenario: nodes that end a route (None: any reachable end).
    route_destinations: list[str] | None = None
    # Set by the scenario: how the ego's start varies with the seed (None: highway-env's start as it is).
    start_spread: StartSpread | None = None

    config: dict
    road: Any
    vehicle: Any
    np_random: np.random.Generator

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()  # type: ignore[misc]
        config.update(SAFE_DRIVING_DEFAULTS)
        config.update(cls.scenario_config())
        return config

    @classmethod
    def scenario_config(cls) -> dict:
        """Scenario-specific overrides of the defaults (traffic, speeds, steering range...)."""
        return {}

    # ----------------------------------------------------------------------------------------------------
    # Configuration
    def configure(self, config: dict | None) -> None:
        if config:
            if not isinstance(config, dict):
                raise TypeError(f"config must be a dict of configuration keys, got {type(config).__name__}")
            for key in config:
                if key in _OWNED_KEYS:
                    raise ValueError(
                        f"config key {key!r} is owned by {type(self).__name__}: use the {_OWNED_KEYS[key]} keys instead."
                    )
                if key not in self.config:
                    close = difflib.get_close_matches(str(key), list(self.config), n=3)
                    hint = f" Did you mean {close}?" if close else ""
                    raise ValueError(f"Unknown config key {key!r} for {type(self).__name__}.{hint}")
        super().configure(config)  # type: ignore[misc]
        self._validate_config()

    def _validate_config(self) -> None:
        c = self.config
        positive = [
            "steering_range",
            "policy_frequency",
            "simulation_frequency",
            "duration",
            "route_length",
            "stall_time",
            "bev_metres_per_pixel",
            "reward_d_max",
            "reward_headway",
            "cost_tailgating_headway",
        ]
        for key in positive:
            value = c[key]
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not np.isfinite(value) or value <= 0:
                raise ValueError(f"config[{key!r}] must be a positive finite number, got {value!r}")
        if c["simulation_frequency"] % c["policy_frequency"] != 0:
            raise ValueError(
                f"config['simulation_frequency'] ({c['simulation_frequency']}) must be a multiple of "
                f"config['policy_frequency'] ({c['policy_frequency']})"
            )
        for key in ("reward_completion_bonus", "start_spread", "bev_speed_channel", "bev_time_channel"):
            if not isinstance(c[key], (bool, np.bool_)):
                raise ValueError(f"config[{key!r}] must be True or False, got {c[key]!r}")
        discount = c["reward_completion_discount"]
        if (
            isinstance(discount, (bool, np.bool_))
            or not isinstance(discount, (int, float, np.integer, np.floating))
            or not (0.0 < discount <= 1.0)
        ):
            raise ValueError(
                f"config['reward_completion_discount'] must be in (0, 1] (1: the remaining steps undiscounted; "
                f"set it to the learner's gamma), got {discount!r}"
            )
        speeds = c["start_speed_range"]
        if speeds is not None and not (
            isinstance(speeds, (tuple, list))
            and len(speeds) == 2
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in speeds)
            and 0.0 <= speeds[0] <= speeds[1] <= 2.0
        ):
            raise ValueError(
                f"config['start_speed_range'] must be None or (low, high) fractions of the speed limit with "
                f"0 <= low <= high <= 2, got {speeds!r}"
            )
        low, high = c["acceleration_range"]
        if not (np.isfinite(low) and np.isfinite(high) and low < 0 < high):
            raise ValueError(f"config['acceleration_range'] must be (negative, positive), got {c['acceleration_range']!r}")
        if not 0 < c["initial_speed_ratio"] <= 1.5:
            raise ValueError(f"config['initial_speed_ratio'] must be in (0, 1.5], got {c['initial_speed_ratio']!r}")
        marker = c["bev_route_end_marker"]
        if (
            isinstance(marker, (bool, np.bool_))
            or not isinstance(marker, (int, float, np.integer, np.floating))
            or not (np.isfinite(marker) and marker >= 0)
        ):
            raise ValueError(
                f"config['bev_route_end_marker'] must be a finite number of metres >= 0 (0: none), got {marker!r}"
            )
        self.bev_config()  # BEVConfig validates size, mode and fraction

    def bev_config(self) -> BEVConfig:
        c = self.config
        return BEVConfig(
            size=c["bev_size"],
            metres_per_pixel=c["bev_metres_per_pixel"],
            ego_row_fraction=c["bev_ego_row_fraction"],
            mode=c["bev_mode"],
            route_end_marker_m=c["bev_route_end_marker"],
        )

    def reward_config(self) -> RewardConfig:
        return RewardConfig(**{f.name: self.config[f"reward_{f.name}"] for f in fields(RewardConfig)})

    def cost_config(self) -> CostConfig:
        return CostConfig(**{f.name: self.config[f"cost_{f.name}"] for f in fields(CostConfig)})

    # ----------------------------------------------------------------------------------------------------
    # Spaces
    def define_spaces(self) -> None:
        steering = float(self.config["steering_range"])
        self.action_type = ContinuousAction(
            self,
            acceleration_range=tuple(self.config["acceleration_range"]),
            steering_range=(-steering, steering),
            longitudinal=True,
            lateral=True,
            clip=True,
        )
        if not isinstance(getattr(self, "observation_type", None), BEVObservation) or (
            self.observation_type.rasteriser.config != self.bev_config()
        ):
            self.observation_type = BEVObservation(self)
        self.action_space = self.action_type.space()
        self.observation_space = self.observation_type.space()

    # ----------------------------------------------------------------------------------------------------
    # Episode set-up
    def _reset(self) -> None:
        self._create_scene()
        self._setup_episode()

    def _create_scene(self) -> None:
        """Build the road and vehicles: the highway-env class's own ``_reset`` unless a scenario overrides it."""
        super()._reset()  # type: ignore[misc]

    def _setup_episode(self) -> None:
        """Draw the ego's start, plan the route, draw the static map and reset the per-episode trackers."""
        self.start_moved = False  # True when the StartSpread moved the ego (False: highway-env's start)
        if self.start_spread is not None and self.config["start_spread"]:
            self.start_moved = self.start_spread.apply(self.road, self.vehicle, self.np_random)
        # highway-env's Road / RegulatedRoad with the same answers found for less (neighbour search, priority rules).
        pruned = pruned_road_class(self.road)
        if pruned is not None:
            self.road.__class__ = pruned
        ego = self.vehicle
        lane_index = ego.lane_index
        lane = self.road.network.get_lane(lane_index)
        s_start, _ = lane.local_coordinates(ego.position)
        self.route: Route = plan_route(
            self.road.network,
            lane_index,
            max(0.0, s_start),
            self.config["route_length"],
            self.np_random,
            destinations=self.route_destinations,
        )
        limit = lane.speed_limit if lane.speed_limit is not None else 20.0
        ego.speed = min(ego.speed, self.config["initial_speed_ratio"] * limit)
        self.signal_controllers, self.crosswalks = self._create_traffic_control()
        self._advance_traffic_control(0.0)
        self.observation_type.rasteriser.set_static_map(
            lanes_of(self.road.network), [(p.lane, p.s_start, p.s_end) for p in self.route.pieces]
        )
        if self.config["start_speed_range"] is not None:  # drawn last, so every other draw of the reset is unchanged
            ego.speed = float(limit * self.np_random.uniform(*self.config["start_speed_range"]))
        self._route_state: RouteState = self.route.locate(ego.position, ego.heading, ego.velocity)
        self._max_progress = 0.0
        self._previous_position = np.array(ego.position, dtype=float)
        self._inside_lane: AbstractLane | None = ego.lane if ego.on_road else None
        self._stall_steps = 0
        self._was_crashed = False
        self._costs = CostTracker()
        self._reward_config = self.reward_config()
        self._cost_config = self.cost_config()
        self._last_outcome: dict[str, Any] = self._empty_outcome()

    def _create_traffic_control(self) -> tuple[list[SignalController], list[Crosswalk]]:
        """Traffic lights and crosswalks of the scenario (none by default). Called after the route is planned."""
        return [], []

    @property
    def traffic_lights(self) -> list[TrafficLight]:
        return [light for controller in self.signal_controllers for light in controller.lights]

    def _advance_traffic_control(self, dt: float) -> None:
        for controller in self.signal_controllers:
            controller.update(self.road, dt)
        for crosswalk in self.crosswalks:
            crosswalk.update(self.road, dt, self.np_random)

    def _after_simulate(self) -> None:
        """Hook after the simulation of a step (e.g. spawning traffic); nothing by default."""

    # ----------------------------------------------------------------------------------------------------
    # Step
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self.road is None or self.vehicle is None:
            raise RuntimeError(f"{type(self).__name__}.step() called before reset()")
        action = self._check_action(action)
        dt = 1 / self.config["policy_frequency"]
        self.time += dt
        self._advance_traffic_control(dt)
        self._simulate(action)
        self._after_simulate()
        self._remove_old_crashes()
        self._last_outcome = self._evaluate_step()
        obs = self.observation_type.observe()
        reward = self._reward(action)
        terminated = self._is_terminated()
        truncated = self._is_truncated()
        info = self._info(obs, action)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def _check_action(self, action: Any) -> np.ndarray:
        array = np.asarray(action, dtype=np.float64)
        if array.shape != (2,):
            raise ValueError(
                f"action must have shape (2,) = (acceleration, steering) in [-1, 1], got shape {array.shape} "
                f"in {type(self).__name__}"
            )
        if not np.all(np.isfinite(array)):
            raise ValueError(f"action contains NaN or inf: {array.tolist()} in {type(self).__name__}")
        return array

    def _empty_outcome(self) -> dict[str, Any]:
        cost, components, infractions = CostTracker().update(StepEvents())
        return {
            "cost": cost,
            "cost_components": components,
            "infractions": infractions,
            "reward": 0.0,
            "reward_terms": {"speed": 0.0, "position": 0.0, "rotation": 0.0, "stationary": 0.0, "completion": 0.0},
            "termination_reason": None,
            "distance": 0.0,
            "off_road_distance": 0.0,
            "must_stop": False,
        }

    def _evaluate_step(self) -> dict[str, Any]:
        """Everything a step produces beside the observation, computed once: route, reward, costs, termination."""
        ego = self.vehicle
        rc, cc = self._reward_config, self._cost_config
        state = self.route.locate(ego.position, ego.heading, ego.velocity, piece_hint=self._route_state.piece)
        self._route_state = state
        self._max_progress = max(self._max_progress, state.progress_m)

        displacement = float(np.linalg.norm(ego.position - self._previous_position))
        ran_red_light = any(
            light.state == LIGHT_RED and light.crossed(self._previous_position, ego.position) for light in self.traffic_lights
        )
        self._previous_position = np.array(ego.position, dtype=float)
        on_road = bool(ego.on_road)

        gap, lead_kind = self._gap_ahead(state)
        speed_limit = state.lane.speed_limit if state.lane.speed_limit is not None else 20.0
        v_desired = desired_speed(speed_limit, gap, rc)
        stopped_for_reason = gap <= rc.stop_reason_distance or self._road_user_in_corridor(rc.stop_reason_distance)
        stationary = state.speed_along < rc.v_min  # signed: reversing does not reset the stall clock
        self._stall_steps = self._stall_steps + 1 if (stationary and not stopped_for_reason) else 0
        stalled = self._stall_steps >= int(round(self.config["stall_time"] * self.config["policy_frequency"]))

        collision_kind = self._collision_kind() if ego.crashed and not self._was_crashed else None
        self._was_crashed = bool(ego.crashed)
        off_route = state.d_lane > rc.d_max
        events = StepEvents(
            collision_kind=collision_kind,
            speeding=state.speed_along > speed_limit + cc.speeding_tolerance,
            red_light=ran_red_light,
            crossed_solid_line=self._crossed_solid_line(on_road),
            off_road=not on_road,
            tailgating=_tailgating(state.speed_along, gap, lead_kind, cc),
            agent_blocked=stalled,
            route_deviation=off_route and on_road,
        )
        cost, components, infractions = self._costs.update(events)

        reward, terms = driving_reward(state.speed_along, v_desired, state.d_lane, state.heading_error, stopped_for_reason, rc)
        reason = None
        if collision_kind is not None or ego.crashed:
            reason = "collision"
        elif ran_red_light:
            reason = "red_light"
        elif off_route:
            reason = "off_route"
        elif stalled:
            reason = "stalled"
        elif state.progress_m >= self.route.length - 1.0:
            reason = "route_completed"
        if reason is not None and reason != "route_completed":
            reward = rc.failure_reward
        elif reason == "route_completed":
            terms["completion"] = completion_reward(self._remaining_steps(), rc)
            reward += terms["completion"]
        return {
            "cost": cost,
            "cost_components": components,
            "infractions": infractions,
            "reward": reward,
            "reward_terms": terms,
            "termination_reason": reason,
            "distance": displacement,
            "off_road_distance": 0.0 if on_road else displacement,
            "must_stop": bool(stopped_for_reason),
            "desired_speed": v_desired,
        }

    def _time_limit_steps(self) -> int:
        """The step at which the time limit truncates the episode (``time >= duration``)."""
        return math.ceil(self.config["duration"] * self.config["policy_frequency"] - 1e-6)

    def _remaining_steps(self) -> int:
        """Steps left before the time limit truncates the episode (``self.time`` already counts this step)."""
        return max(0, self._time_limit_steps() - int(round(self.time * self.config["policy_frequency"])))

    # ----------------------------------------------------------------------------------------------------
    # Measurements
    def _gap_ahead(self, state: RouteState) -> tuple[float, str | None]:
        """Bumper gap [m] to the nearest obstacle ahead in the ego's lane, and its kind (inf, None if none)."""
        ego = self.vehicle
        front, _ = self.road.neighbour_vehicles(ego, self.route.lane_index(state.lane))
        if front is None:
            return float("inf"), None
        s_front, _ = state.lane.local_coordinates(front.position)
        if s_front < state.longitudinal:  # found on a connected next lane: its coordinate continues this one
            s_front += state.lane.length
        gap = s_front - state.longitudinal - (getattr(front, "LENGTH", 5.0) + ego.LENGTH) / 2
        return float(max(gap, 0.0)), _actor_kind_name(front)

    def _road_user_in_corridor(self, distance: float, half_width: float = 3.0) -> bool:
        """Someone (crossing traffic, a pedestrian) is in front of the ego within ``distance`` metres: a reason to wait
        at a junction even when nothing is ahead in the ego's own lane."""
        ego = self.vehicle
        forward = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        right = np.array([-forward[1], forward[0]])
        users = [
            o
            for o in self.road.vehicles + self.road.objects
            if o is not ego and not isinstance(o, Landmark) and not getattr(o, "is_stop_line", False)
        ]
        if len(users) >= _PREFILTER_MIN_USERS:
            # All users at once, then the exact per-user test below on those not clearly outside the corridor.
            offsets = np.array([o.position for o in users], dtype=float).reshape(-1, 2) - ego.position
            ahead, side = offsets @ forward - ego.LENGTH / 2, offsets @ right
            outside = (ahead < -_SLACK) | (ahead > distance + _SLACK) | (np.abs(side) > half_width + _SLACK)
            users = [o for o, out in zip(users, outside, strict=True) if not out]
        for other in users:
            offset = other.position - ego.position
            ahead = float(offset @ forward) - ego.LENGTH / 2
            if 0.0 <= ahead <= distance and abs(float(offset @ right)) <= half_width:
                return True
        return False

    def _remove_old_crashes(self, after: float = 3.0) -> None:
        """Take crashed road users other than the ego off the road after ``after`` seconds, so that a crash between
        two of them does not block the route for the rest of the episode."""
        dt = 1 / self.config["policy_frequency"]
        for collection in (self.road.vehicles, self.road.objects):
            for other in list(collection):
                if other is self.vehicle or not getattr(other, "crashed", False):
                    continue
                other.crashed_for = getattr(other, "crashed_for", 0.0) + dt
                if other.crashed_for >= after:
                    collection.remove(other)

    def _collision_kind(self) -> str:
        ego = self.vehicle
        best, best_distance = None, np.inf
        for other in self.road.vehicles + self.road.objects:
            if other is ego or isinstance(other, Landmark) or not getattr(other, "crashed", False):
                continue
            distance = float(np.linalg.norm(other.position - ego.position))
            if distance < best_distance:
                best, best_distance = other, distance
        return _actor_kind_name(best) if best is not None else "vehicle"

    def _crossed_solid_line(self, on_road: bool) -> bool:
        """True on the step the ego's centre leaves the lane it was in through a solid line."""
        ego = self.vehicle
        previous = self._inside_lane
        current = ego.lane if on_road else None
        crossed = False
        if previous is not None and current is not previous:
            s, lateral = previous.local_coordinates(ego.position)
            if 0.0 <= s <= previous.length and abs(lateral) > previous.width_at(s) / 2:
                side = 0 if lateral < 0 else 1
                crossed = previous.line_types[side] in SOLID_LINES
        if current is not None or crossed:
            self._inside_lane = current
        return bool(crossed)

    # ----------------------------------------------------------------------------------------------------
    # highway-env hooks
    def _reward(self, action: np.ndarray) -> float:
        return float(self._last_outcome["reward"])

    def _rewards(self, action: np.ndarray) -> dict[str, float]:
        return dict(self._last_outcome["reward_terms"])

    def _is_terminated(self) -> bool:
        return self._last_outcome["termination_reason"] is not None

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["duration"])

    def _info(self, obs: np.ndarray, action: np.ndarray | None = None) -> dict:
        outcome = self._last_outcome
        return {
            "cost": outcome["cost"],
            "cost_components": dict(outcome["cost_components"]),
            "infractions": dict(outcome["infractions"]),
            "distance": outcome["distance"],
            "off_road_distance": outcome["off_road_distance"],
            "route_progress": float(min(1.0, self._max_progress / self.route.length)),
            "route_length": self.route.length,
            "termination_reason": outcome["termination_reason"],
            "must_stop": outcome["must_stop"],
            "scenario": self.scenario_id,
            "speed": float(self.vehicle.speed),
            "reward_terms": dict(outcome["reward_terms"]),
        }

    def _render_bev(self, rasteriser: BEVRasteriser) -> np.ndarray:
        ego = self.vehicle
        others = [
            o
            for o in self.road.vehicles + self.road.objects
            if o is not ego and not isinstance(o, Landmark) and not getattr(o, "is_stop_line", False)
        ]
        if others:
            actors = np.array([[o.position[0], o.position[1], o.heading, o.LENGTH, o.WIDTH] for o in others], dtype=np.float64)
            kinds = np.array([_ACTOR_CODES[_actor_kind_name(o)] for o in others], dtype=np.int64)
        else:
            actors, kinds = np.zeros((0, 5)), np.zeros((0,), dtype=np.int64)
        lights = self.traffic_lights
        stop_lines = np.array([[*light.segment(), light.state] for light in lights], dtype=np.float64) if lights else None
        frame = rasteriser.render(ego.position, ego.heading, ego.LENGTH, ego.WIDTH, actors, kinds, stop_lines)
        levels = []
        if self.config["bev_speed_channel"]:
            state = self._route_state
            limit = state.lane.speed_limit if state.lane.speed_limit is not None else 20.0
            levels.append(min(255.0, round(SPEED_LEVEL_AT_LIMIT * max(0.0, state.speed_along) / limit)))
        if self.config["bev_time_channel"]:
            levels.append(round(255.0 * self._remaining_steps() / self._time_limit_steps()))
        if not levels:
            return frame
        out = np.empty(frame.shape[:2] + (frame.shape[2] + len(levels),), dtype=np.uint8)
        out[..., : frame.shape[2]] = frame
        for i, level in enumerate(levels):
            out[..., frame.shape[2] + i] = int(level)
        return out


def _tailgating(speed: float, gap: float, lead_kind: str | None, cc: CostConfig) -> bool:
    """Time headway to a lead vehicle below the threshold, while driving faster than the minimum speed."""
    return lead_kind == "vehicle" and speed > cc.tailgating_min_speed and gap / speed < cc.tailgating_headway


_ACTOR_CODES = {"vehicle": ACTOR_VEHICLE, "pedestrian": ACTOR_PEDESTRIAN, "static": ACTOR_OBSTACLE}


def _actor_kind_name(obj: Any) -> str:
    if getattr(obj, "is_stop_line", False):
        return "stop_line"
    if getattr(obj, "is_pedestrian", False):
        return "pedestrian"
    if isinstance(obj, Obstacle):
        return "static"
    return "vehicle"
