"""Routes: a start-to-destination path through a highway-env road network, and progress along it.

A route is a list of pieces ``(lane_index, s_start, s_end)``: the ego drives the lane from longitudinal
coordinate ``s_start`` to ``s_end``, then continues on the next piece. Lane changes are allowed: the
pieces name one lane per road segment (``(from, to)``), and the distance to the route is measured to the
nearest lane of the current segment.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.utils import wrap_to_pi


@dataclass
class RoutePiece:
    lane_index: LaneIndex
    lane: AbstractLane
    s_start: float
    s_end: float

    @property
    def length(self) -> float:
        return self.s_end - self.s_start


@dataclass
class RouteState:
    """Where the ego is relative to the route, computed once per step."""

    piece: int  # index of the current piece
    progress_m: float  # metres along the route from its start
    d_lane: float  # distance to the nearest lane centre of the route's lanes around the ego [m]
    heading_error: float  # ego heading - lane heading [rad], wrapped to [-pi, pi]
    speed_along: float  # ego velocity projected on the lane direction [m/s]
    lane: AbstractLane  # nearest lane of the current segment
    longitudinal: float  # ego's coordinate on that lane [m]


@dataclass
class Route:
    network: RoadNetwork
    pieces: list[RoutePiece]
    _cumulative: np.ndarray = field(init=False, repr=False)
    _nearby_cache: dict = field(init=False, repr=False)
    _index_of: dict = field(init=False, repr=False)
    LANE_END_MARGIN = 5.0  # [m]

    def __post_init__(self) -> None:
        if not self.pieces:
            raise ValueError("A route needs at least one piece (lane_index, s_start, s_end).")
        self._cumulative = np.concatenate([[0.0], np.cumsum([p.length for p in self.pieces])])
        self._nearby_cache: dict[int, list[AbstractLane]] = {}
        self._index_of = {
            id(lane): (_from, _to, i)
            for _from, destinations in self.network.graph.items()
            for _to, lanes in destinations.items()
            for i, lane in enumerate(lanes)
        }

    @property
    def length(self) -> float:
        return float(self._cumulative[-1])

    def segment_lanes(self, piece: int) -> list[AbstractLane]:
        _from, _to, _ = self.pieces[piece].lane_index
        return self.network.graph[_from][_to]

    def locate(self, position: np.ndarray, heading: float, velocity: np.ndarray, piece_hint: int = 0) -> RouteState:
        """Locate the ego on the route, starting the search at ``piece_hint`` (pieces are only advanced)."""
        k = piece_hint
        s, _ = self.pieces[k].lane.local_coordinates(position)
        # Advance while the ego is past the end of the current piece, or has left its segment for the next one
        # (curved lanes' coordinates are unreliable beyond their ends, so "past the end" alone is not enough).
        while k + 1 < len(self.pieces) and (
            s > self.pieces[k].s_end or (not self._on_segment(k, position) and self._on_segment(k + 1, position))
        ):
            k += 1
            s, _ = self.pieces[k].lane.local_coordinates(position)
        piece = self.pieces[k]
        progress = self._cumulative[k] + min(max(s, piece.s_start), piece.s_end) - piece.s_start
        best_lane, best_s, best_lat = piece.lane, s, np.inf
        for lane in self._nearby_lanes(k):
            lane_s, lane_lat = lane.local_coordinates(position)
            # A lane counts only along its own extent: a straight lane's coordinates continue past its end, and
            # would make driving straight on past an exit look like staying on the route.
            if abs(lane_lat) < best_lat and -self.LANE_END_MARGIN <= lane_s <= lane.length + self.LANE_END_MARGIN:
                best_lane, best_s, best_lat = lane, lane_s, abs(lane_lat)
        if not np.isfinite(best_lat) and k == len(self.pieces) - 1 and s >= piece.s_end:
            # Past the route's end: the finish is crossed, and a fast ego (8 m per step at 40 m/s) can land beyond
            # the last lane's extent in that step. Judge it on the last lane itself, whose coordinates run on.
            lane_s, lane_lat = piece.lane.local_coordinates(position)
            best_lane, best_s, best_lat = piece.lane, lane_s, abs(lane_lat)
        lane_heading = best_lane.heading_at(best_s)
        direction = np.array([np.cos(lane_heading), np.sin(lane_heading)])
        return RouteState(
            piece=k,
            progress_m=float(progress),
            d_lane=float(best_lat),
            heading_error=float(wrap_to_pi(heading - lane_heading)),
            speed_along=float(np.dot(velocity, direction)),
            lane=best_lane,
            longitudinal=float(best_s),
        )

    def _nearby_lanes(self, piece: int) -> list[AbstractLane]:
        """Lanes the ego may legitimately be on at piece ``piece``: those of the previous, current and next route
        segments, and any lane flowing into the current segment's start or end node (highway-env's junctions overlap,
        e.g. a roundabout entry ends on the ring segment before the one the route takes)."""
        cached = self._nearby_cache.get(piece)
        if cached is None:
            lanes: list[AbstractLane] = []
            for k in (piece - 1, piece, piece + 1):
                if 0 <= k < len(self.pieces):
                    lanes.extend(self.segment_lanes(k))
            start_node, end_node = self.pieces[piece].lane_index[:2]
            for destinations in self.network.graph.values():
                lanes.extend(destinations.get(start_node, []))
                lanes.extend(destinations.get(end_node, []))
            cached = self._nearby_cache[piece] = list({id(lane): lane for lane in lanes}.values())
        return cached

    def lane_index(self, lane: AbstractLane) -> LaneIndex:
        """The network index ``(from, to, id)`` of a lane of this route's network."""
        return self._index_of[id(lane)]

    def continuation(self, piece: int) -> AbstractLane:
        """The lane of piece ``piece + 1``'s segment that piece ``piece``'s lane runs into (it may not be the route
        lane: then the route asks for a lane change on that segment)."""
        current = self.pieces[piece].lane
        lanes = self.segment_lanes(piece + 1)
        return lanes[_closest_start(lanes, current.position(current.length, 0.0))]

    def _on_segment(self, piece: int, position: np.ndarray) -> bool:
        for lane in self.segment_lanes(piece):
            s, lateral = lane.local_coordinates(position)
            if 0.0 <= s <= lane.length and abs(lateral) <= lane.width_at(s) / 2 + 0.5:
                return True
        return False

    def centre_points(self, step: float = 2.0) -> np.ndarray:
        """Points along the route's centre line, (N, 2)."""
        points = []
        for piece in self.pieces:
            n = max(2, int(np.ceil(piece.length / step)) + 1)
            for s in np.linspace(piece.s_start, piece.s_end, n):
                points.append(piece.lane.position(s, 0.0))
        return np.asarray(points)


def plan_route(
    network: RoadNetwork,
    start: LaneIndex,
    s_start: float,
    length: float,
    rng: np.random.Generator,
    destinations: list[str] | None = None,
) -> Route:
    """Plan a route of about ``length`` metres from ``(start, s_start)``.

    Where the road branches, the next segment is drawn from ``rng`` (so the seed decides the route); nodes are
    not revisited, so a ring (roundabout, racetrack) is left at an exit or the route ends where the ring closes.
    If ``destinations`` is given, only branches from which one of those nodes is reachable are taken, and the
    route ends on reaching one. The lane id is kept across segments where the next segment has that lane.
    """
    _from, _to, lane_id = start
    lane = network.get_lane(start)
    pieces = [RoutePiece(start, lane, s_start, lane.length)]
    remaining = length - (lane.length - s_start)
    visited = {_from, _to}
    while remaining > 0 and not (destinations and _to in destinations):
        options = [nxt for nxt in network.graph.get(_to, {}) if nxt not in visited]
        if destinations:
            options = [nxt for nxt in options if nxt in destinations or _reaches(network, nxt, destinations, visited | {_to})]
        if not options:
            break
        nxt = options[int(rng.integers(len(options)))] if len(options) > 1 else options[0]
        lanes = network.graph[_to][nxt]
        lane_id = _closest_start(lanes, lane.position(lane.length, 0.0))  # the lane this one runs into
        index = (_to, nxt, lane_id)
        lane = lanes[lane_id]
        pieces.append(RoutePiece(index, lane, 0.0, lane.length))
        remaining -= lane.length
        visited.add(nxt)
        _from, _to = _to, nxt
    _connect_lanes(network, pieces)
    if remaining < 0:  # cut the last piece so the route is ``length`` long
        last = pieces[-1]
        last.s_end = max(last.s_start + 1.0, last.s_end + remaining)
    return Route(network, pieces)


def _connect_lanes(network: RoadNetwork, pieces: list[RoutePiece]) -> None:
    """Where piece k's lane does not lead into piece k+1's lane (an exit, a merge), switch piece k to the lane of
    its segment that does, going backwards, so the route's lanes join up and the ego must change lanes in time."""
    for k in range(len(pieces) - 2, -1, -1):
        piece, following = pieces[k], pieces[k + 1]
        target = following.lane.position(following.s_start, 0.0)
        if np.linalg.norm(piece.lane.position(piece.lane.length, 0.0) - target) < 1.0:
            continue
        _from, _to, _ = piece.lane_index
        lanes = network.graph[_from][_to]
        best = int(np.argmin([np.linalg.norm(lane.position(lane.length, 0.0) - target) for lane in lanes]))
        lane = lanes[best]
        s_start = (
            piece.s_start
            if k > 0
            else max(0.0, min(lane.length, lane.local_coordinates(piece.lane.position(piece.s_start, 0.0))[0]))
        )
        pieces[k] = RoutePiece((_from, _to, best), lane, s_start, lane.length)


def _closest_start(lanes: list[AbstractLane], point: np.ndarray) -> int:
    return int(np.argmin([np.linalg.norm(lane.position(0.0, 0.0) - point) for lane in lanes]))


def _reaches(network: RoadNetwork, node: str, goals: list[str], visited: set[str]) -> bool:
    frontier, seen = [node], set(visited) | {node}
    while frontier:
        current = frontier.pop()
        for nxt in network.graph.get(current, {}):
            if nxt in goals:
                return True
            if nxt not in seen:
                seen.add(nxt)
                frontier.append(nxt)
    return False
