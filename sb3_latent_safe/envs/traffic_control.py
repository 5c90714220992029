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

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import RoadObject

from sb3_latent_safe.envs.bev import LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW


class TrafficVehicle(IDMVehicle):
    """highway-env's IDM/MOBIL vehicle that never reverses: plain IDM backs up at several m/s when an obstacle
    appears closer than its jam distance (a light turning red just ahead), and drives into the car behind."""

    MIN_SPEED = 0.0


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
                        road, light.lane.position(light.s_stop + StopLineMarker.LENGTH / 2, 0.0),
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
