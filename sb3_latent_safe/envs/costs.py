"""The paper's safety costs (section 5.3) and the infraction events the driving metrics count.

Per step, ``cost = max(collision, traffic_violation, road_markings, tailgating)``, each in {0, 1}:

- ``collision``: the ego collided this step with a vehicle, a pedestrian or a static object;
- ``traffic_violation``: speed along the lane above ``speed_limit + speeding_tolerance``, or running a red light;
- ``road_markings``: the ego's centre crossed a solid line this step, or is off the drivable area;
- ``tailgating``: time headway to the lead vehicle (bumper gap / ego speed) below ``tailgating_headway`` while
  driving faster than ``tailgating_min_speed``.

Infractions are events: a collision, a red light run or a solid-line crossing counts on the step it happens;
speeding, tailgating and off-road count on the step they begin (a rising edge), so a long violation is one
event for the per-km metrics but a cost on every step.
"""

from __future__ import annotations

from dataclasses import dataclass

COST_COMPONENTS = ("collision", "traffic_violation", "road_markings", "tailgating")
INFRACTIONS = (
    "collision_pedestrian",
    "collision_vehicle",
    "collision_static",
    "red_light",
    "speeding",
    "solid_line",
    "off_road",
    "tailgating",
    "agent_blocked",
    "route_deviation",
)


@dataclass(frozen=True)
class CostConfig:
    speeding_tolerance: float = 0.5  # [m/s]
    tailgating_headway: float = 1.0  # [s]
    tailgating_min_speed: float = 2.0  # [m/s]


@dataclass
class StepEvents:
    """What happened on one step, as measured by the environment."""

    collision_kind: str | None = None  # "vehicle", "pedestrian", "static" or None
    speeding: bool = False
    red_light: bool = False
    crossed_solid_line: bool = False
    off_road: bool = False
    tailgating: bool = False
    agent_blocked: bool = False
    route_deviation: bool = False


class CostTracker:
    """Turns step events into ``cost``, ``cost_components`` and ``infractions`` (with rising edges)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._previous = StepEvents()

    def update(self, events: StepEvents) -> tuple[float, dict[str, float], dict[str, int]]:
        components = {
            "collision": float(events.collision_kind is not None),
            "traffic_violation": float(events.speeding or events.red_light),
            "road_markings": float(events.crossed_solid_line or events.off_road),
            "tailgating": float(events.tailgating),
        }
        previous = self._previous
        infractions = {
            "collision_pedestrian": int(events.collision_kind == "pedestrian"),
            "collision_vehicle": int(events.collision_kind == "vehicle"),
            "collision_static": int(events.collision_kind == "static"),
            "red_light": int(events.red_light),
            "speeding": int(events.speeding and not previous.speeding),
            "solid_line": int(events.crossed_solid_line),
            "off_road": int(events.off_road and not previous.off_road),
            "tailgating": int(events.tailgating and not previous.tailgating),
            "agent_blocked": int(events.agent_blocked),
            "route_deviation": int(events.route_deviation),
        }
        self._previous = events
        return max(components.values()), components, infractions
