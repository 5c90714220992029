"""Where and how fast the ego starts: a seeded spread around the scenario's own start.

highway-env places the ego at the same spot and speed on most layouts whatever the seed, so a learner sees one
start per scenario. A scenario names a ``StartSpread``; at every reset the ego is moved along its start lane (and
onto another lane of the same road, where the scenario allows it) and given a speed, all drawn from the env's
seeded RNG. A draw that puts the ego too close to another road user is drawn again; after ``MAX_DRAWS`` the ego
keeps highway-env's start.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

MAX_DRAWS = 20


@dataclass(frozen=True)
class StartSpread:
    """Ranges of the ego's start around the scenario's own.

    :param shift: metres (low, high) added to the ego's position along its start lane
    :param speed_fraction: (low, high) of the start lane's speed limit
    :param any_lane: draw the lane among all lanes of the start road (same origin and destination node)
    :param clearance: [m] the smallest distance allowed from the ego's centre to another vehicle's
    :param end_margin: [m] the ego stays this far from either end of its start lane
    """

    shift: tuple[float, float] = (0.0, 0.0)
    speed_fraction: tuple[float, float] = (0.5, 0.8)
    any_lane: bool = False
    clearance: float = 15.0
    end_margin: float = 5.0

    def __post_init__(self) -> None:
        for name in ("shift", "speed_fraction"):
            low, high = getattr(self, name)
            if not (np.isfinite(low) and np.isfinite(high) and low <= high):
                raise ValueError(f"StartSpread.{name} must be a finite (low, high) with low <= high, got {(low, high)}")
        if self.speed_fraction[0] < 0:
            raise ValueError(f"StartSpread.speed_fraction must be non-negative, got {self.speed_fraction}")

    def apply(self, road: Any, ego: Any, rng: np.random.Generator) -> bool:
        """Move ``ego`` to a start drawn from ``rng``; True if it moved, False if it kept its start.

        The speed is drawn once whatever happens to the position, so every reset draws the same number of values
        for the speed and a varying number for the position.
        """
        network = road.network
        origin, destination, lane_id = ego.lane_index
        lane = network.get_lane(ego.lane_index)
        s0, _ = lane.local_coordinates(ego.position)
        limit = lane.speed_limit if lane.speed_limit is not None else 20.0
        ego.speed = float(limit * rng.uniform(*self.speed_fraction))
        n_lanes = len(network.graph[origin][destination])
        others = [np.asarray(v.position, dtype=float) for v in road.vehicles if v is not ego]
        for _ in range(MAX_DRAWS):
            candidate_id = int(rng.integers(n_lanes)) if self.any_lane else lane_id
            candidate = network.get_lane((origin, destination, candidate_id))
            low = self.end_margin
            high = max(low, candidate.length - self.end_margin)
            s = float(np.clip(s0 + rng.uniform(*self.shift), low, high))
            position = np.asarray(candidate.position(s, 0.0), dtype=float)
            if all(np.linalg.norm(position - other) >= self.clearance for other in others):
                ego.position = position
                ego.heading = float(candidate.heading_at(s))
                ego.lane_index = (origin, destination, candidate_id)
                ego.lane = candidate
                return True
        return False
