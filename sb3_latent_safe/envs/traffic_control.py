"""Traffic lights and pedestrians, which highway-env does not have.

Traffic lights
    A :class:`SignalController` cycles groups of approaches through green, yellow and red (one group green at a
    time, with an all-red clearance), starting at a phase offset drawn from the seed. Each approach is a
    :class:`TrafficLight`: a stop line across one lane at a longitudinal coordinate. While a light is yellow or
    red, a :class:`StopLineMarker` stands on the stop line: highway-env's IDM/MOBIL traffic sees it as a stopped
    vehicle ahead and queues behind it, but it is neither solid nor collidable, so the ego can drive through it
    (and is then charged with running the light).

Pedestrians
    A :class:`Crosswalk` is a segment across the road. Pedestrians (:class:`Pedestrian`, solid and collidable:
    hitting one is a pedestrian collision) walk along it at a speed drawn from the seed, starting at seeded
    times; at a signalised crosswalk they only start while the cars' light is red. Traffic brakes for them
    because a pedestrian on a lane is an obstacle ahead for IDM, like any road object.

Both are advanced once per policy step (0.2 s at 5 Hz), which is fine for 20 s light cycles and 1.5 m/s walkers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.objects import Landmark, RoadObject

from sb3_latent_safe.envs.bev import LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW


class TrafficVehicle(IDMVehicle):
    """highway-env's IDM/MOBIL vehicle that never reverses: plain IDM backs up at several m/s when an obstacle
    appears closer than its jam distance (a light turning red just ahead), and drives into the car behind.

    Its lane after every simulation step is found by :func:`closest_lane_index` (the lane highway-env's full scan
    of the network would give, found from the lanes around the current one)."""

    MIN_SPEED = 0.0

    def on_state_update(self) -> None:
        if self.road:
            self.lane_index = closest_lane_index(self.road.network, self.position, self.heading, self.lane_index)
            self.lane = self.road.network.get_lane(self.lane_index)
            if self.road.record_history:
                self.history.appendleft(self.create_from(self))


# ----------------------------------------------------------------------------------------------------------------
# Lane lookup
#
# highway-env's RoadNetwork.get_closest_lane_index evaluates ``lane.distance_with_heading`` on every lane of the
# network and takes the first minimum. That distance is ``|lateral| + overshoot past the lane's ends + heading
# term``; for straight and circular lanes its position part is the length of a path from the point to the lane's
# centre line (along the lane's normal, then along the centre line), so it is at least the Euclidean distance from
# the point to the centre line, and the heading term is non-negative. closest_lane_index evaluates the exact
# distance on the lanes around the vehicle's current lane (its road, the roads out of its end node and into its
# start node), then on every other lane whose Euclidean lower bound (computed for all lanes at once) does not
# clear the best distance found by a margin; lanes of other classes (sine, polyline) are always evaluated. The
# lanes skipped are strictly farther than the answer, so the first minimum over the evaluated lanes, in the
# network's order, is highway-env's answer; anything unusual (no current lane, a NaN, a network changed since the
# table was built) falls back to highway-env's full scan.

_BOUND_MARGIN = 1e-6  # [m] a lane is skipped only if its lower bound exceeds the best distance by this much
_MIN_LANES = 20  # below this many lanes the full scan is cheaper than the bounds (measured: Racetrack, 18 lanes, slower)


class _LaneTable:
    """Every lane of a network in its iteration order, with the arrays of the Euclidean lower bounds."""

    def __init__(self, network) -> None:
        self.indexes: list[tuple] = []
        self.lanes: list[AbstractLane] = []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.indexes.append((_from, _to, _id))
                    self.lanes.append(lane)
        self.n = len(self.lanes)
        self.graph_size = _graph_size(network)
        self.position_of = {index: k for k, index in enumerate(self.indexes)}
        straight = [k for k, lane in enumerate(self.lanes) if type(lane) is StraightLane]
        circular = [k for k, lane in enumerate(self.lanes) if type(lane) is CircularLane]
        self.straight = np.array(straight, dtype=np.int64)
        self.circular = np.array(circular, dtype=np.int64)
        self.seg_start = np.array([self.lanes[k].start for k in straight], dtype=float).reshape(-1, 2)
        seg = np.array([self.lanes[k].end for k in straight], dtype=float).reshape(-1, 2) - self.seg_start
        self.seg_length = np.linalg.norm(seg, axis=1)
        self.seg_dir = np.divide(seg, self.seg_length[:, None], out=np.zeros_like(seg), where=self.seg_length[:, None] > 0)
        self.arc_centre = np.array([self.lanes[k].center for k in circular], dtype=float).reshape(-1, 2)
        self.arc_radius = np.array([self.lanes[k].radius for k in circular], dtype=float)
        # A ball around each arc: centred on its middle point, through its farther end (valid for arcs <= 2 pi).
        middles, reach = [], []
        for k in circular:
            lane = self.lanes[k]
            middle = lane.position(lane.length / 2, 0.0)
            ends = max(np.linalg.norm(lane.position(s, 0.0) - middle) for s in (0.0, lane.length))
            swept = abs(lane.end_phase - lane.start_phase)
            middles.append(middle)
            reach.append(ends if swept <= 2 * np.pi else np.inf)
        self.arc_middle = np.array(middles, dtype=float).reshape(-1, 2)
        self.arc_reach = np.array(reach, dtype=float)
        self._local: dict[tuple, list[int]] = {}

    def lower_bounds(self, position: np.ndarray) -> np.ndarray:
        """A lower bound of every lane's position distance; -inf for the lanes without one."""
        bounds = np.full(self.n, -np.inf)
        point = np.asarray(position, dtype=float)
        if len(self.straight):
            delta = point - self.seg_start
            along = np.clip(np.einsum("ij,ij->i", delta, self.seg_dir), 0.0, self.seg_length)
            bounds[self.straight] = np.linalg.norm(delta - along[:, None] * self.seg_dir, axis=1)
        if len(self.circular):
            ring = np.abs(np.linalg.norm(point - self.arc_centre, axis=1) - self.arc_radius)
            ball = np.linalg.norm(point - self.arc_middle, axis=1) - self.arc_reach
            bounds[self.circular] = np.maximum(ring, ball)
        return bounds

    def local(self, lane_index: tuple, network) -> list[int]:
        """Positions of the lanes around a lane: its road, the roads out of its end and into its start node."""
        cached = self._local.get(lane_index)
        if cached is None:
            _from, _to, _ = lane_index
            roads = {(_from, _to)}
            roads.update((_to, nxt) for nxt in network.graph.get(_to, {}))
            roads.update((prev, _from) for prev, to_dict in network.graph.items() if _from in to_dict)
            cached = sorted(k for k, index in enumerate(self.indexes) if index[:2] in roads)
            self._local[lane_index] = cached
        return cached


def pruned_road_class(road: Any) -> type | None:
    """The pruned class for a road of highway-env's exact ``Road`` or ``RegulatedRoad`` class, else None."""
    return {Road: PrunedRoad, RegulatedRoad: PrunedRegulatedRoad}.get(type(road))


def _graph_size(network) -> int:
    return sum(len(lanes) for to_dict in network.graph.values() for lanes in to_dict.values())


def _lane_table(network) -> _LaneTable:
    table = getattr(network, "_sb3_lane_table", None)
    if table is None or table.graph_size != _graph_size(network):
        table = _LaneTable(network)
        network._sb3_lane_table = table
    return table


def closest_lane_index(network, position: np.ndarray, heading: float | None, hint: tuple | None = None) -> tuple:
    """``network.get_closest_lane_index(position, heading)``, found from the lanes around lane ``hint``."""
    table = _lane_table(network)
    start = table.position_of.get(hint) if isinstance(hint, tuple) else None
    if table.n < _MIN_LANES or start is None or table.lanes[start] is not network.get_lane(hint):
        return network.get_closest_lane_index(position, heading)
    distances: dict[int, float] = {}
    for k in table.local(hint, network):
        distances[k] = table.lanes[k].distance_with_heading(position, heading)
    best = min(distances.values())
    if not np.isfinite(best):
        return network.get_closest_lane_index(position, heading)
    bounds = table.lower_bounds(position)
    threshold = best + _BOUND_MARGIN * (1.0 + abs(best))
    for k in np.flatnonzero(~(bounds > threshold)):  # not clear of the best: evaluate (NaN bounds included)
        k = int(k)
        if k not in distances:
            distances[k] = table.lanes[k].distance_with_heading(position, heading)
    order = sorted(distances)
    values = [distances[k] for k in order]
    if not all(np.isfinite(values)):
        return network.get_closest_lane_index(position, heading)
    return table.indexes[order[int(np.argmin(values))]]


class IntersectionTrafficVehicle(TrafficVehicle):
    """:class:`TrafficVehicle` for intersections. highway-env's ``IntersectionEnv`` writes its IDM parameters
    (``DISTANCE_WANTED``, ``COMFORT_ACC_MAX``, ``COMFORT_ACC_MIN``) onto the class of its traffic at every reset: a
    class of its own keeps them out of every other scenario's traffic, which otherwise drove differently once an
    intersection had been built in the same process (a ScenarioMix, a test suite, an evaluation of several scenarios)."""


class StopLineMarker(RoadObject):
    """An invisible, non-solid stopped 'vehicle' on a stop line that IDM traffic queues behind."""

    LENGTH = 1.0
    WIDTH = 2.0
    is_stop_line = True

    def __init__(self, road, position, heading: float = 0.0) -> None:
        super().__init__(road, position, heading, speed=0.0)
        self.solid = False
        self.collidable = False
        self.check_collisions = False


class Pedestrian(RoadObject):
    """A person crossing the road: a 0.8 m box that moves along its crosswalk."""

    LENGTH = 0.8
    WIDTH = 0.8
    is_pedestrian = True

    def __init__(self, road, crosswalk: Crosswalk, speed: float, reverse: bool) -> None:
        self.crosswalk = crosswalk
        self.walk_speed = speed
        self.reverse = reverse
        self.walked = 0.0
        super().__init__(road, self._point(), crosswalk.heading + (np.pi if reverse else 0.0), speed=speed)
        self.solid = True
        self.collidable = True
        self.check_collisions = True

    def _point(self) -> np.ndarray:
        fraction = self.walked / self.crosswalk.length
        start, end = (self.crosswalk.end, self.crosswalk.start) if self.reverse else (self.crosswalk.start, self.crosswalk.end)
        return start + fraction * (end - start)

    def walk(self, dt: float) -> None:
        if self.crashed:
            self.speed = 0.0
            return
        self.walked = min(self.crosswalk.length, self.walked + self.walk_speed * dt)
        self.position = self._point()

    @property
    def arrived(self) -> bool:
        return self.walked >= self.crosswalk.length


@dataclass
class TrafficLight:
    """A stop line across ``lane`` at ``s_stop``; its state is set by its controller."""

    lane: AbstractLane
    lane_index: tuple
    s_stop: float
    state: int = LIGHT_GREEN
    marker: StopLineMarker | None = None

    def segment(self) -> np.ndarray:
        """``(x0, y0, x1, y1)`` of the stop line."""
        half = self.lane.width_at(self.s_stop) / 2
        return np.concatenate([self.lane.position(self.s_stop, -half), self.lane.position(self.s_stop, half)])

    def crossed(self, previous: np.ndarray, current: np.ndarray) -> bool:
        """True if a point moved across the stop line, on this lane, between two positions."""
        s0, _ = self.lane.local_coordinates(previous)
        s1, lateral = self.lane.local_coordinates(current)
        return s0 < self.s_stop <= s1 and abs(lateral) <= self.lane.width_at(self.s_stop) / 2 + 0.5


@dataclass
class SignalController:
    """Cycles ``groups`` of lights: each group green, then yellow, then all red, in turn.

    :param groups: lists of lights that share a phase (e.g. north-south and east-west approaches)
    :param green: green time [s]; ``yellow`` and ``all_red`` likewise
    :param offset: where in the cycle the controller starts [s] (drawn from the seed by the scenario)
    """

    groups: list[list[TrafficLight]]
    green: float = 8.0
    yellow: float = 2.0
    all_red: float = 1.0
    offset: float = 0.0
    time: float = field(default=0.0, init=False)

    @property
    def cycle(self) -> float:
        return len(self.groups) * (self.green + self.yellow + self.all_red)

    @property
    def lights(self) -> list[TrafficLight]:
        return [light for group in self.groups for light in group]

    def states_at(self, t: float) -> list[int]:
        """State of each group at time ``t`` (from the controller's start)."""
        phase = (t + self.offset) % self.cycle
        slot = self.green + self.yellow + self.all_red
        active, within = int(phase // slot), phase % slot
        states = []
        for g in range(len(self.groups)):
            if g != active or within >= self.green + self.yellow:
                states.append(LIGHT_RED)
            elif within < self.green:
                states.append(LIGHT_GREEN)
            else:
                states.append(LIGHT_YELLOW)
        return states

    def update(self, road, dt: float) -> None:
        """Advance the clock by ``dt`` and put stop-line markers on the road for every yellow or red light."""
        self.time += dt
        for group, state in zip(self.groups, self.states_at(self.time), strict=True):
            for light in group:
                light.state = state
                # A car too close to stop when the light changes goes through: the marker waits until it passed.
                stop = state != LIGHT_GREEN and (light.marker is not None or not _committed_vehicle(road, light))
                if stop and light.marker is None:
                    light.marker = StopLineMarker(
                        road,
                        light.lane.position(light.s_stop + StopLineMarker.LENGTH / 2, 0.0),
                        light.lane.heading_at(light.s_stop),
                    )
                    road.objects.append(light.marker)
                elif not stop and light.marker is not None:
                    road.objects.remove(light.marker)
                    light.marker = None


def _committed_vehicle(road, light: TrafficLight, deceleration: float = 3.0, margin: float = 2.0) -> bool:
    """A vehicle on the light's lane is within its comfortable stopping distance of the stop line."""
    for vehicle in road.vehicles:
        s, lateral = light.lane.local_coordinates(vehicle.position)
        if abs(lateral) > light.lane.width_at(light.s_stop) / 2:
            continue
        stopping = max(vehicle.speed, 0.0) ** 2 / (2 * deceleration) + margin + vehicle.LENGTH / 2
        if light.s_stop - stopping < s <= light.s_stop + vehicle.LENGTH / 2:
            return True
    return False


@dataclass
class Crosswalk:
    """A crossing from ``start`` to ``end``; ``light`` (if any) is the cars' light that lets people walk on red.

    :param mean_interval: mean time between two pedestrians starting [s] (exponential, from the seed)
    """

    start: np.ndarray
    end: np.ndarray
    light: TrafficLight | None = None
    mean_interval: float = 6.0
    speed_range: tuple[float, float] = (1.0, 1.6)
    red_delay: float = 1.5  # [s] people start this long after the cars' light turned red (cars have stopped)
    next_start: float = field(default=0.0, init=False)
    time: float = field(default=0.0, init=False)
    red_for: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        self.start, self.end = np.asarray(self.start, dtype=float), np.asarray(self.end, dtype=float)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    @property
    def heading(self) -> float:
        delta = self.end - self.start
        return float(np.arctan2(delta[1], delta[0]))

    def update(self, road, dt: float, rng: np.random.Generator) -> None:
        """Walk the pedestrians on this crosswalk, remove those who arrived, start new ones when allowed."""
        self.time += dt
        for ped in [o for o in road.objects if isinstance(o, Pedestrian) and o.crosswalk is self]:
            ped.walk(dt)
            if ped.arrived:
                road.objects.remove(ped)
        red = self.light is not None and self.light.state == LIGHT_RED
        self.red_for = self.red_for + dt if red else 0.0
        may_walk = self.light is None or self.red_for >= self.red_delay
        if may_walk and self.time >= self.next_start:
            speed = float(rng.uniform(*self.speed_range))
            road.objects.append(Pedestrian(road, self, speed, reverse=bool(rng.random() < 0.5)))
            self.next_start = self.time + float(rng.exponential(self.mean_interval))
        elif not may_walk:
            self.next_start = max(self.next_start, self.time)


# ----------------------------------------------------------------------------------------------------------------
# Priority rules


_NEIGHBOUR_MIN_USERS = 12  # below this many road users the plain loops are cheaper than the prefilters (measured)
_COORDINATE_SLACK = 1e-6  # metres: far above the last-bit difference of a vectorised lane coordinate


class _PrunedRoadMixin(Road):
    """highway-env's ``Road`` with prefilters that leave every answer the same.

    - ``neighbour_vehicles``: for straight search lanes, every road user's lane coordinates are computed at once (once
      per lane while the road acts, when nobody moves) and the users clearly off the lane (beyond ``on_lane``'s bounds
      by a margin) are skipped; the others go through highway-env's own test, in the same order. Where every searched
      lane is straight, only the users whose coordinates put them at (or near) the nearest ``s`` ahead and behind go
      through that test (``_nearest_on_straight_lanes``).
    - ``step``: the collision loop skips the pairs whose distance, computed for all pairs at once, clearly exceeds
      ``_is_colliding``'s spherical pre-check (which would return "no collision" for them, and ``handle_collisions``
      then does nothing); the other pairs are handled by highway-env, in the same order.
    """

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        vehicles, objects = self.vehicles, self.objects
        users = vehicles + objects
        if len(users) < _NEIGHBOUR_MIN_USERS:
            near = None
        else:
            positions = _positions(users)
            diagonals = np.array([user.diagonal for user in users], dtype=float)
            speeds = np.array([vehicle.speed for vehicle in vehicles], dtype=float)
            gaps = np.linalg.norm(positions[: len(vehicles), None, :] - positions[None, :, :], axis=2)
            reach = (diagonals[: len(vehicles), None] + diagonals[None, :]) / 2 + speeds[:, None] * dt
            near = ~(gaps > reach + 1e-6 * (1.0 + np.abs(reach)))  # NaN stays in
        for i, vehicle in enumerate(vehicles):
            if near is None:
                others = vehicles[i + 1 :] + objects
            else:
                others = [users[j] for j in np.flatnonzero(near[i]).tolist() if j > i]
            for other in others:
                vehicle.handle_collisions(other, dt)

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        searched: list[tuple[AbstractLane, float]] = [(lane, 0)]
        if self.neighbour_vehicles_connected_lanes:  # the next and previous roads, in highway-env's order
            _from, _to, _id = lane_index
            for next_lanes in self.network.graph.get(_to, {}).values():
                if next_lanes:
                    searched.append((next_lanes[_id] if _id < len(next_lanes) else next_lanes[0], lane.length))
            for to_dict in self.network.graph.values():
                previous = to_dict.get(_from) if _from in to_dict else None
                if previous:
                    previous_lane = previous[_id] if _id < len(previous) else previous[0]
                    searched.append((previous_lane, -previous_lane.length))
        users = self._act_users if self._act_users is not None else self.vehicles + self.objects
        keep = self._nearest_on_straight_lanes(vehicle, users, searched, s)
        if keep is not None:
            candidates = [(u, users[u]) for u in keep]
            maybe = None
        else:
            maybe = self._maybe_on_lanes(users, [search_lane for search_lane, _ in searched])
            if maybe is not None:
                candidates = [(u, users[u]) for u in np.flatnonzero(maybe.any(axis=0)).tolist()]
            else:
                candidates = list(enumerate(users))
        s_front = s_rear = None
        v_front = v_rear = None
        landmarks = self._act_landmarks  # while the road acts; else the isinstance test, only on the candidates
        for u, user in candidates:
            if user is vehicle or (landmarks[u] if landmarks is not None else isinstance(user, Landmark)):
                continue
            for k, (search_lane, offset) in enumerate(searched):
                if maybe is not None and not maybe[k, u]:
                    continue
                s_v, lat_v = search_lane.local_coordinates(user.position)
                if not search_lane.on_lane(user.position, s_v, lat_v, margin=1):
                    continue
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front, v_front = s_v, user
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear, v_rear = s_v, user
                break
        return v_front, v_rear

    # While the road acts, no road user moves: the users' positions, their masks and coordinates per lane are computed
    # once.
    _act_users: list | None = None
    _act_positions: np.ndarray | None = None
    _act_masks: dict | None = None
    _act_coordinates: dict | None = None
    _act_landmarks: list[bool] | None = None

    def act(self) -> None:
        self._act_users = self.vehicles + self.objects
        self._act_positions = _positions(self._act_users)
        self._act_masks, self._act_coordinates = {}, {}
        self._act_landmarks = [isinstance(user, Landmark) for user in self._act_users]
        try:
            super().act()  # type: ignore[misc]
        finally:
            self._act_users = self._act_positions = self._act_masks = self._act_coordinates = None
            self._act_landmarks = None

    def _landmarks(self, users: list) -> list[bool]:
        # isinstance against highway-env's abstract RoadObject classes costs about a microsecond a call
        if self._act_landmarks is not None:
            return self._act_landmarks
        return [isinstance(user, Landmark) for user in users]

    def _maybe_on_lanes(self, users: list, lanes: list[AbstractLane]) -> np.ndarray | None:
        """(lanes, users): False where a user is certainly not ``on_lane(margin=1)`` of a straight lane; None: no
        prefilter (few users)."""
        if len(users) < _NEIGHBOUR_MIN_USERS:
            return None
        acting = self._act_masks is not None
        positions = self._act_positions if acting else _positions(users)
        maybe = np.ones((len(lanes), len(users)), dtype=bool)
        for k, lane in enumerate(lanes):
            if type(lane) is not StraightLane:
                continue
            cached = self._act_masks.get(id(lane)) if acting else None
            if cached is None:
                cached = (lane, _maybe_on_lane(positions, lane))
                if acting:
                    self._act_masks[id(lane)] = cached
            maybe[k] = cached[1]
        return maybe

    def _nearest_on_straight_lanes(self, vehicle, users: list, searched: list, s: float) -> list[int] | None:
        """The users (indices, in order) that can be ``neighbour_vehicles``' answer, when every searched lane is straight.

        Every user's lane coordinates are computed at once (``delta @ direction``, which may differ from highway-env's
        ``np.dot`` in the last bit, hence the slack). A user belongs to the first searched lane whose ``on_lane(margin=1)``
        bounds it is not certainly outside; if it is not certainly inside them either, the exact test decides. The front
        neighbour is the last user in order at the smallest ``s_v >= s``, the rear one the first at the largest
        ``s_v < s``, so only the users within twice the slack of those extremes can be either: the exact loop runs on
        them and on the uncertain ones, in the same order, and finds what it would find on every user.
        None: too few users or a curved lane (the caller's other paths)."""
        if len(users) < _NEIGHBOUR_MIN_USERS or any(type(lane) is not StraightLane for lane, _ in searched):
            return None
        lanes = [(self._lane_coordinates(users, lane), offset) for lane, offset in searched]
        slack = _COORDINATE_SLACK
        uncertain: list[int] = []
        assigned: list[tuple[int, float]] = []
        landmarks = self._landmarks(users)
        for u, user in enumerate(users):
            if user is vehicle or landmarks[u]:
                continue
            for (longitudinal, off, on), offset in lanes:
                if off[u]:
                    continue
                if on[u]:
                    assigned.append((u, longitudinal[u] + offset))
                else:
                    uncertain.append(u)
                break
        nearest_ahead = min((s_v for _, s_v in assigned if s_v >= s + slack), default=np.inf)
        nearest_behind = max((s_v for _, s_v in assigned if s_v < s - slack), default=-np.inf)
        keep = set(uncertain)
        for u, s_v in assigned:
            if s - slack <= s_v <= nearest_ahead + 2 * slack or nearest_behind - 2 * slack <= s_v < s + slack:
                keep.add(u)
        return sorted(keep)

    def _lane_coordinates(self, users: list, lane: StraightLane) -> tuple[list, list, list]:
        """Every user's longitudinal coordinate on a straight lane, and whether it is certainly outside / inside the
        bounds of ``on_lane(margin=1)`` (by ``_COORDINATE_SLACK``), as lists; cached while the road acts."""
        acting = self._act_coordinates is not None
        cached = self._act_coordinates.get(id(lane)) if acting else None
        if cached is not None:
            return cached[1]
        positions = self._act_positions if acting else _positions(users)
        delta = positions - lane.start
        longitudinal, lateral = delta @ lane.direction, np.abs(delta @ lane.direction_lateral)
        slack, half_width = _COORDINATE_SLACK, lane.width / 2 + 1.0
        low, high = -lane.VEHICLE_LENGTH, lane.length + lane.VEHICLE_LENGTH
        off = (lateral > half_width + slack) | (longitudinal < low - slack) | (longitudinal > high + slack)
        on = (lateral < half_width - slack) & (longitudinal > low + slack) & (longitudinal < high - slack)
        result = (longitudinal.tolist(), off.tolist(), on.tolist())
        if acting:
            self._act_coordinates[id(lane)] = (lane, result)  # the lane is held so that its id is not reused
        return result


def _positions(users: list) -> np.ndarray:
    return np.array([user.position for user in users], dtype=float).reshape(-1, 2)


def _maybe_on_lane(positions: np.ndarray, lane: StraightLane, margin: float = 1.0, slack: float = 1e-6) -> np.ndarray:
    """False where a position is beyond ``lane.on_lane(margin=margin)``'s bounds by more than ``slack`` metres."""
    delta = positions - lane.start
    longitudinal = delta @ lane.direction
    lateral = delta @ lane.direction_lateral
    off = (np.abs(lateral) > lane.width / 2 + margin + slack) | (longitudinal < -lane.VEHICLE_LENGTH - slack)
    off |= longitudinal > lane.length + lane.VEHICLE_LENGTH + slack
    return ~off


class PrunedRoad(_PrunedRoadMixin):
    """highway-env's ``Road`` with the prefiltered neighbour search and collision loop (same answers)."""


class PrunedRegulatedRoad(RegulatedRoad, _PrunedRoadMixin):
    """highway-env's ``RegulatedRoad`` (its ``step`` runs first, then ours) with the prefiltered neighbour search and
    collision loop, and the same conflicts found for less:
    each vehicle's constant-speed trajectory is predicted once per rule enforcement instead of once per pair (the
    prediction of the ego, a plain
    kinematic vehicle, deep-copies the road), and a pair's time steps are pruned by their distance, computed for all
    steps at once, before highway-env's own per-step test runs on the steps left. Predictions have no side effect and
    read only the vehicle's own state, which the enforcement does not change (it sets target speeds and colours), so
    the yielding decisions are the same; a step is pruned only if its distance exceeds the spherical pre-check's
    threshold by a margin, so the per-step test would have skipped it too."""

    def enforce_road_rules(self) -> None:
        for v in self.vehicles:  # release the vehicles that yielded long enough (as RegulatedRoad does)
            if getattr(v, "is_yielding", False):
                if v.yield_timer >= self.YIELD_DURATION * self.REGULATION_FREQUENCY:
                    v.target_speed = v.lane.speed_limit
                    delattr(v, "color")
                    v.is_yielding = False
                else:
                    v.yield_timer += 1
        times = np.arange(0.25, 3, 0.25)  # RegulatedRoad.is_conflict_possible's default horizon and step
        predictions: dict[int, tuple[np.ndarray, list, list]] = {}

        def predicted(vehicle) -> tuple[np.ndarray, list, list]:
            cached = predictions.get(id(vehicle))
            if cached is None:
                positions, headings = vehicle.predict_trajectory_constant_speed(times)
                cached = (np.array(positions, dtype=float).reshape(-1, 2), list(positions), list(headings))
                predictions[id(vehicle)] = cached
            return cached

        vehicles = list(self.vehicles)
        for i in range(len(vehicles) - 1):
            for j in range(i + 1, len(vehicles)):
                if self._conflict(vehicles[i], vehicles[j], predicted(vehicles[i]), predicted(vehicles[j])):
                    yielding = self.respect_priorities(vehicles[i], vehicles[j])
                    controlled = isinstance(yielding, ControlledVehicle) and not isinstance(yielding, MDPVehicle)
                    if yielding is not None and controlled:
                        yielding.color = self.YIELDING_COLOR
                        yielding.target_speed = 0
                        yielding.is_yielding = True
                        yielding.yield_timer = 0

    @staticmethod
    def _conflict(v1, v2, first: tuple, second: tuple) -> bool:
        """``RegulatedRoad.is_conflict_possible(v1, v2)`` on the predicted trajectories."""
        array_1, positions_1, headings_1 = first
        array_2, positions_2, headings_2 = second
        n = min(len(positions_1), len(positions_2))
        if n == 0:
            return False
        gaps = np.linalg.norm(array_2[:n] - array_1[:n], axis=1)
        near = np.flatnonzero(~(gaps > v1.LENGTH * (1 + 1e-9) + 1e-6))  # NaN stays in
        for t in near:
            position_1, heading_1, position_2, heading_2 = positions_1[t], headings_1[t], positions_2[t], headings_2[t]
            if np.linalg.norm(position_2 - position_1) > v1.LENGTH:
                continue
            if utils.rotated_rectangles_intersect(
                (position_1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, heading_1),
                (position_2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, heading_2),
            ):
                return True
        return False
