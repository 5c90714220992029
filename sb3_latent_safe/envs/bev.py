"""Vectorised bird's-eye-view (BEV) rasteriser for highway-env scenes (paper §4.1).

No pygame and no highway-env rendering is involved. The work is split in two:

* **Static map, once per episode** (:meth:`BEVRasteriser.set_static_map`): lane surfaces, lane
  markings and the planned route become polygons in a world-frame raster of
  ``metres_per_pixel / static_oversample`` metres per pixel, filled with ``PIL.ImageDraw``. Each
  raster pixel holds a bit code (bit 0 drivable, bit 1 dashed marking, bit 2 solid marking, bit 3
  route). The raster is split into square tiles that are filled the first time the view reaches
  them and then kept for the episode, so a 10 km highway (even a diagonal one) costs only the
  tiles the ego actually sees (a new tile costs well under a millisecond, once). Polygons are filled with
  their outline, so adjacent lanes leave no seams; area edges are accurate to about one static pixel.
* **Every frame** (:meth:`BEVRasteriser.render`): the output pixel centres, precomputed once as
  (forward, right) offsets from the ego, are rotated by the ego heading and looked up
  (nearest neighbour) in a dense window of tiles around the ego, which is reassembled only when the
  ego has moved tens of metres; off the map is 0. A 16-entry lookup table turns bit codes into
  channel values. Dynamic boxes (other actors, stop lines, ego) are drawn directly in the ego frame
  by a vectorised point-in-rotated-box test on the output pixel centres of a small window around
  each box, after culling boxes outside the view. Boxes are dilated by ``box_dilation_px`` (half a
  pixel by default) on every side, so a 5 m x 2 m car covers at least 3 x 2 pixels at 0.8 m/px at
  any rotation, and a stop line (a zero-width box) is about one pixel thick without gaps.

Geometry (highway-env world frame, as its screen shows it): heading ``h`` is the angle of the
forward direction ``(cos h, sin h)``; the right side is ``(-sin h, cos h)``. The image is heading-up:
row ``r``, column ``c`` (pixel centres) is at forward distance ``f = (ego_row - r) * mpp`` and
rightward distance ``q = (c - centre_col) * mpp`` from the ego, i.e. at world position
``ego + f * (cos h, sin h) + q * (-sin h, cos h)``, with ``ego_row = ego_row_fraction * size - 0.5``
and ``centre_col = (size - 1) / 2`` (see :attr:`BEVRasteriser.ego_pixel`). Things ahead of the ego
appear above it, things on its right appear to its right.

Markings: ``lane.line_types[0]`` is the boundary at lateral ``-width/2``, ``line_types[1]`` the one
at ``+width/2``. ``LineType.STRIPED`` is a dashed marking (highway-env's convention: a 3 m stripe
starting every 4.33 m of the lane's longitudinal coordinate), ``LineType.CONTINUOUS`` and
``LineType.CONTINUOUS_LINE`` are solid markings, ``LineType.NONE`` draws nothing. Markings are one
output pixel plus one static pixel wide, so the rotated crop never loses them.

RGB composition (``mode="rgb"``, ``(size, size, 3)`` uint8). Within a channel, later entries
overwrite earlier ones; the brightness levels keep the layers of one channel distinguishable:

=========  ==================================================================================
channel 0  map: drivable 80, dashed marking 160, solid marking 255
channel 1  route 80; stop lines by light state: green 120, yellow 180, red 230; ego 255
channel 2  actors: vehicles 255, pedestrians 200, obstacles 150
=========  ==================================================================================

Semantic mode (``mode="semantic"``, ``(size, size, len(LAYERS))`` uint8): one channel per
:data:`LAYERS` entry, 255 where the layer is present and 0 elsewhere, except ``traffic_lights``,
which carries the state brightness of the RGB mode (green 120 < yellow 180 < red 230; red wins
where stop lines overlap).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from highway_env.road.lane import AbstractLane, LineType, StraightLane
from PIL import Image, ImageDraw

__all__ = [
    "ACTOR_OBSTACLE",
    "ACTOR_PEDESTRIAN",
    "ACTOR_VEHICLE",
    "LAYERS",
    "LIGHT_GREEN",
    "LIGHT_RED",
    "LIGHT_YELLOW",
    "BEVConfig",
    "BEVRasteriser",
    "lanes_of",
]

LAYERS: tuple[str, ...] = (
    "drivable",
    "dashed_marking",
    "solid_marking",
    "route",
    "vehicles",
    "pedestrians",
    "obstacles",
    "traffic_lights",
    "ego",
)
ACTOR_VEHICLE, ACTOR_PEDESTRIAN, ACTOR_OBSTACLE = 0, 1, 2
LIGHT_GREEN, LIGHT_YELLOW, LIGHT_RED = 0, 1, 2

MODES = ("rgb", "semantic")

#: highway-env's stripe convention (``road/graphics.py``): a stripe of this length [m] ...
DASH_LENGTH_M = 3.0
#: ... starts every this many metres of the lane's longitudinal coordinate.
DASH_PERIOD_M = 4.33

# Brightness levels (see the module docstring).
MAP_LEVELS = {"drivable": 80, "dashed_marking": 160, "solid_marking": 255}
ROUTE_LEVEL = 80
EGO_LEVEL = 255
LIGHT_LEVELS = {LIGHT_GREEN: 120, LIGHT_YELLOW: 180, LIGHT_RED: 230}
ACTOR_LEVELS = {ACTOR_VEHICLE: 255, ACTOR_PEDESTRIAN: 200, ACTOR_OBSTACLE: 150}

# Bits of the static raster.
_BIT_DRIVABLE, _BIT_DASHED, _BIT_SOLID, _BIT_ROUTE = 0, 1, 2, 3
_STATIC_BITS = {"drivable": _BIT_DRIVABLE, "dashed_marking": _BIT_DASHED, "solid_marking": _BIT_SOLID, "route": _BIT_ROUTE}
_N_CODES = 16

# Static tiles are _TILE x _TILE static pixels.
_TILE = 128

# Dynamic boxes are drawn in rank order, so a later rank overwrites an earlier one in the same channel:
# vehicles, pedestrians, obstacles (channel 2 in RGB), then stop lines green, yellow, red (channel 1).
_RANK_OF_KIND = np.array([0, 1, 2])  # ACTOR_* -> rank
_RANK_OF_LIGHT = np.array([3, 4, 5])  # LIGHT_* -> rank
_N_RANKS = 6


@dataclass
class BEVConfig:
    """Configuration of :class:`BEVRasteriser`.

    :param size: the output image is ``size x size`` pixels (an integer >= 8).
    :param metres_per_pixel: output resolution [m/px], > 0.
    :param ego_row_fraction: the ego centre sits at this fraction of the image height from the top,
        in (0, 1]; 0.75 lets it see mostly ahead.
    :param mode: ``"rgb"`` gives ``(size, size, 3)``; ``"semantic"`` gives ``(size, size, len(LAYERS))``.
    :param route_width_m: width of the route line [m], > 0.
    :param static_oversample: the static map raster has ``metres_per_pixel / static_oversample`` m/px
        (an integer >= 1).
    :param box_dilation_px: every dynamic box (actors, ego, stop lines) grows by this many output
        pixels on each side, so small or rotated boxes never thin out to one pixel (>= 0).
    :param route_end_marker_m: the last this many metres of the route are drawn the full lane width in the route
        layer, a destination the picture shows (the route line alone is about one pixel wide at 32 px); 0 draws
        none (>= 0).
    """

    size: int = 64
    metres_per_pixel: float = 0.8
    ego_row_fraction: float = 0.75
    mode: str = "rgb"
    route_width_m: float = 1.6
    static_oversample: int = 2
    box_dilation_px: float = 0.5
    route_end_marker_m: float = 0.0

    def __post_init__(self) -> None:
        if not _is_int(self.size) or self.size < 8:
            raise ValueError(f"BEVConfig.size must be an integer >= 8, got {self.size!r}")
        if not _is_real(self.metres_per_pixel) or not self.metres_per_pixel > 0:
            raise ValueError(f"BEVConfig.metres_per_pixel must be a finite number > 0, got {self.metres_per_pixel!r}")
        if not _is_real(self.ego_row_fraction) or not 0 < self.ego_row_fraction <= 1:
            raise ValueError(f"BEVConfig.ego_row_fraction must be a number in (0, 1], got {self.ego_row_fraction!r}")
        if self.mode not in MODES:
            raise ValueError(f"BEVConfig.mode must be one of {MODES}, got {self.mode!r}")
        if not _is_real(self.route_width_m) or not self.route_width_m > 0:
            raise ValueError(f"BEVConfig.route_width_m must be a finite number > 0, got {self.route_width_m!r}")
        if not _is_int(self.static_oversample) or self.static_oversample < 1:
            raise ValueError(f"BEVConfig.static_oversample must be an integer >= 1, got {self.static_oversample!r}")
        if not _is_real(self.box_dilation_px) or not self.box_dilation_px >= 0:
            raise ValueError(f"BEVConfig.box_dilation_px must be a finite number >= 0, got {self.box_dilation_px!r}")
        if not _is_real(self.route_end_marker_m) or not self.route_end_marker_m >= 0:
            raise ValueError(f"BEVConfig.route_end_marker_m must be a finite number >= 0 [m], got {self.route_end_marker_m!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and math.isfinite(value)


def lanes_of(road_network: Any) -> list[AbstractLane]:
    """All lanes of a highway-env ``RoadNetwork``, in graph order.

    :param road_network: a ``highway_env.road.road.RoadNetwork``.
    :return: every lane of every ``road_network.graph[_from][_to]`` list.
    """
    graph = road_network.graph
    return [lane for _from in graph for _to in graph[_from] for lane in graph[_from][_to]]


def _positions(lane: AbstractLane, s: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """World points ``lane.position(s[i], lat[i])``: (n,), (n,) -> (n, 2)."""
    if type(lane) is StraightLane:
        # Exactly affine in (s, lat): three calls instead of n (highway-env's highway is 10 km long).
        origin = np.asarray(lane.position(0.0, 0.0), dtype=np.float64)
        along = np.asarray(lane.position(1.0, 0.0), dtype=np.float64) - origin
        across = np.asarray(lane.position(0.0, 1.0), dtype=np.float64) - origin
        return origin + s[:, None] * along + lat[:, None] * across
    points = [lane.position(si, li) for si, li in zip(s.tolist(), lat.tolist())]
    return np.asarray(points, dtype=np.float64).reshape(-1, 2)


def _half_widths(lane: AbstractLane, s: np.ndarray) -> np.ndarray:
    """Half lane width at each longitudinal sample: any shape -> same shape."""
    if type(lane) is StraightLane:
        return np.full(s.shape, 0.5 * float(lane.width_at(0.0)))
    return 0.5 * np.array([lane.width_at(si) for si in s.ravel().tolist()], dtype=np.float64).reshape(s.shape)


class BEVRasteriser:
    """Ego-centred, heading-up BEV of a highway-env scene (see the module docstring for the layout).

    Call :meth:`set_static_map` once per episode (road network and route), then :meth:`render` every
    frame with the ego pose and the dynamic boxes.

    :param config: rasteriser configuration; ``BEVConfig()`` when ``None``.
    """

    def __init__(self, config: BEVConfig | None = None) -> None:
        if config is None:
            config = BEVConfig()
        if not isinstance(config, BEVConfig):
            raise ValueError(f"config must be a BEVConfig or None, got {type(config).__name__}")
        self.config = config
        size = int(config.size)
        self._size = size
        self._mpp = float(config.metres_per_pixel)
        self._ego_row = float(config.ego_row_fraction) * size - 0.5
        self._centre_col = (size - 1) / 2.0
        self._ego_pixel_array = np.array([self._ego_row, self._centre_col])
        self._semantic = config.mode == "semantic"
        self._n_channels = len(LAYERS) if self._semantic else 3
        self._res = self._mpp / int(config.static_oversample)
        self._dilation_px = float(config.box_dilation_px)

        # Output pixel centres as (forward, right, 1), forward/right in static pixels, row-major: (size*size, 3).
        # float32 is exact enough (the window is at most a few thousand pixels) and converts to int fastest.
        rows, cols = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64), indexing="ij")
        scale = self._mpp / self._res
        forward = ((self._ego_row - rows) * scale).ravel()
        right = ((cols - self._centre_col) * scale).ravel()
        self._offsets = np.stack([forward, right, np.ones_like(forward)], axis=1).astype(np.float32)
        # Radius of the view in static pixels (+2 for rounding); the dense window must contain it.
        self._view_radius = float(np.sqrt(forward**2 + right**2).max()) + 2.0
        self._window_tiles = math.ceil((2.0 * self._view_radius + _TILE) / _TILE) + 1

        self._static_lut = self._build_static_lut()
        self._rank_channel, self._rank_value = self._build_rank_tables()
        self._ego_channel = LAYERS.index("ego") if self._semantic else 1
        self._ego_cache: dict[tuple[float, float], np.ndarray] = {}

        self._has_map = False
        self._origin = np.zeros(2)
        self._n_tiles = (0, 0)  # (x, y)
        self._groups: list[tuple[int, np.ndarray]] = []
        self._bbox = np.zeros((0, 4), dtype=np.int64)
        self._poly_group = np.zeros(0, dtype=np.int64)
        self._poly_index = np.zeros(0, dtype=np.int64)
        self._tiles: dict[tuple[int, int], np.ndarray | None] = {}
        self._window = np.zeros(0, dtype=np.uint8)
        self._window_lo = np.zeros(2)
        self._window_valid = False

    # ------------------------------------------------------------------------------------------------
    # Properties
    @property
    def observation_shape(self) -> tuple[int, int, int]:
        """Shape of :meth:`render`'s output: ``(size, size, 3)`` (rgb) or ``(size, size, len(LAYERS))`` (semantic)."""
        return (self._size, self._size, self._n_channels)

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """(row, column) of the ego centre in image coordinates, where pixel centres are integers."""
        return (self._ego_row, self._centre_col)

    # ------------------------------------------------------------------------------------------------
    # Lookup tables
    def _build_static_lut(self) -> np.ndarray:
        """Bit code of the static raster -> output pixel bytes, as a (16,) array of C-byte records."""
        lut = np.zeros((_N_CODES, self._n_channels), dtype=np.uint8)
        for code in range(_N_CODES):
            present = {name: bool(code >> bit & 1) for name, bit in _STATIC_BITS.items()}
            if self._semantic:
                for name in _STATIC_BITS:
                    lut[code, LAYERS.index(name)] = 255 if present[name] else 0
            else:
                for name in ("drivable", "dashed_marking", "solid_marking"):  # later overwrites earlier
                    if present[name]:
                        lut[code, 0] = MAP_LEVELS[name]
                lut[code, 1] = ROUTE_LEVEL if present["route"] else 0
        # One C-byte record per code: a single 1-D take then gives the whole (P, C) image.
        return np.ascontiguousarray(lut).view(np.dtype((np.void, self._n_channels))).ravel()

    def _build_rank_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """Rank of a dynamic box -> (output channel, value)."""
        if self._semantic:
            lights = LAYERS.index("traffic_lights")
            channel = [
                LAYERS.index("vehicles"),
                LAYERS.index("pedestrians"),
                LAYERS.index("obstacles"),
                lights,
                lights,
                lights,
            ]
            value = [255, 255, 255]
        else:
            channel = [2, 2, 2, 1, 1, 1]
            value = [ACTOR_LEVELS[ACTOR_VEHICLE], ACTOR_LEVELS[ACTOR_PEDESTRIAN], ACTOR_LEVELS[ACTOR_OBSTACLE]]
        value += [LIGHT_LEVELS[LIGHT_GREEN], LIGHT_LEVELS[LIGHT_YELLOW], LIGHT_LEVELS[LIGHT_RED]]
        return np.array(channel, dtype=np.int64), np.array(value, dtype=np.uint8)

    # ------------------------------------------------------------------------------------------------
    # Static map
    def set_static_map(self, lanes: Sequence[AbstractLane], route: Sequence[tuple[AbstractLane, float, float]]) -> None:
        """Set the static map of an episode: drivable area, markings and route.

        The geometry is turned into polygons here; the raster tiles are filled the first time the view
        reaches them, and kept until the next call.

        :param lanes: every lane of the road network (e.g. :func:`lanes_of`), any highway-env
            ``AbstractLane`` (straight, sine, circular, poly...). The drivable area is the union of
            the lane surfaces, sampled at most half an output pixel apart along curved lanes.
        :param route: the planned route as ``(lane, s_start, s_end)`` pieces; their centre line is
            drawn ``route_width_m`` wide in the route layer.
        """
        groups: list[tuple[int, np.ndarray]] = []  # (bit, world polygons (n, k, 2))
        marking_half = 0.5 * (self._mpp + self._res)
        for i, lane in enumerate(lanes):
            if not isinstance(lane, AbstractLane):
                raise ValueError(f"lanes[{i}] must be a highway_env AbstractLane, got {type(lane).__name__}")
            length = float(lane.length)
            if not math.isfinite(length) or length <= 0:
                continue
            s = self._chunk_samples(lane, 0.0, length)
            groups.append((_BIT_DRIVABLE, self._band(lane, s, (-1.0, 0.0), (1.0, 0.0))))
            line_types = list(lane.line_types) if lane.line_types is not None else []
            for side, sign in ((0, -1.0), (1, 1.0)):
                line_type = line_types[side] if side < len(line_types) else LineType.NONE
                if line_type == LineType.STRIPED:
                    dashes = self._dash_samples(lane, length)
                    groups.append((_BIT_DASHED, self._band(lane, dashes, (sign, -marking_half), (sign, marking_half))))
                elif line_type in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                    groups.append((_BIT_SOLID, self._band(lane, s, (sign, -marking_half), (sign, marking_half))))
        route_half = 0.5 * float(self.config.route_width_m)
        for i, piece in enumerate(route):
            if len(piece) != 3 or not isinstance(piece[0], AbstractLane):
                raise ValueError(f"route[{i}] must be a (lane: AbstractLane, s_start, s_end) tuple, got {piece!r}")
            lane, s_a, s_b = piece[0], float(piece[1]), float(piece[2])
            if not (math.isfinite(s_a) and math.isfinite(s_b)):
                raise ValueError(f"route[{i}] must have finite s_start and s_end, got ({s_a}, {s_b})")
            if s_a == s_b:
                continue
            s = self._chunk_samples(lane, min(s_a, s_b), max(s_a, s_b))
            groups.append((_BIT_ROUTE, self._band(lane, s, (0.0, -route_half), (0.0, route_half))))
        marker = float(self.config.route_end_marker_m)
        if marker > 0 and route:
            # on the last piece only: a marker longer than that piece is cut at its start
            lane, s_a, s_b = route[-1][0], float(route[-1][1]), float(route[-1][2])
            lo, hi = (max(s_a, s_b - marker), s_b) if s_b >= s_a else (s_b, min(s_a, s_b + marker))
            if hi > lo:
                groups.append((_BIT_ROUTE, self._band(lane, self._chunk_samples(lane, lo, hi), (-1.0, 0.0), (1.0, 0.0))))
        self._index_polygons(groups)
        self._has_map = True

    def _chunk_samples(self, lane: AbstractLane, s_start: float, s_end: float) -> np.ndarray:
        """Samples of [s_start, s_end] cut into chunks of about half a tile: (chunks, m), consecutive chunks share an end.

        Curved lanes are sampled at most half an output pixel apart; a straight lane is exact with its chunk ends.
        """
        chunk_len = 0.5 * _TILE * self._res
        n_chunks = max(1, math.ceil((s_end - s_start) / chunk_len))
        m = 2 if type(lane) is StraightLane else math.ceil(chunk_len / (0.5 * self._mpp)) + 1
        s = np.linspace(s_start, s_end, n_chunks * (m - 1) + 1)
        return s[np.arange(n_chunks)[:, None] * (m - 1) + np.arange(m)]

    def _dash_samples(self, lane: AbstractLane, length: float) -> np.ndarray:
        """Samples of each dash (a DASH_LENGTH_M stripe every DASH_PERIOD_M, cut at the lane end): (dashes, m)."""
        starts = np.arange(0.0, length, DASH_PERIOD_M)
        ends = np.minimum(starts + DASH_LENGTH_M, length)
        m = 2 if type(lane) is StraightLane else math.ceil(DASH_LENGTH_M / (0.5 * self._mpp)) + 1
        return starts[:, None] + (ends - starts)[:, None] * np.linspace(0.0, 1.0, m)

    @staticmethod
    def _band(lane: AbstractLane, s: np.ndarray, lo: tuple[float, float], hi: tuple[float, float]) -> np.ndarray:
        """Polygons of the band between two lateral offsets, one per row of s: (n, m) -> (n, 2m, 2).

        Each offset is ``(a, b)``, meaning ``lateral = a * width_at(s) / 2 + b``.
        """
        n, m = s.shape
        half = _half_widths(lane, s) if lo[0] or hi[0] else np.zeros(s.shape)
        flat = s.ravel()
        lo_pts = _positions(lane, flat, (lo[0] * half + lo[1]).ravel()).reshape(n, m, 2)
        hi_pts = _positions(lane, flat, (hi[0] * half + hi[1]).ravel()).reshape(n, m, 2)
        if not (np.all(np.isfinite(lo_pts)) and np.all(np.isfinite(hi_pts))):
            raise ValueError(f"lane {lane!r} gave non-finite positions; check its geometry")
        return np.concatenate([lo_pts, hi_pts[:, ::-1]], axis=1)

    def _index_polygons(self, groups: list[tuple[int, np.ndarray]]) -> None:
        """Convert polygons to static-raster pixels and index their bounding boxes; forget drawn tiles."""
        groups = [(bit, polys) for bit, polys in groups if len(polys)]
        if groups:
            lo = np.min([polys.min(axis=(0, 1)) for _, polys in groups], axis=0)
            hi = np.max([polys.max(axis=(0, 1)) for _, polys in groups], axis=0)
            self._origin = lo - 2.0 * self._res
            extent = (hi + 2.0 * self._res - self._origin) / self._res
            n_tiles = np.ceil(extent / _TILE)
            self._n_tiles = (int(n_tiles[0]), int(n_tiles[1]))
        else:
            self._origin = np.zeros(2)
            self._n_tiles = (0, 0)
        self._groups, boxes, group_of, index_in = [], [], [], []
        for g, (bit, polys) in enumerate(groups):
            # Raster coordinates (column, row) with integer values at pixel centres, as PIL draws them.
            px = (polys - self._origin) / self._res - 0.5
            self._groups.append((bit, px))
            # Bounding boxes, one pixel wider for the outline: (n, 4) = c0, r0, c1, r1.
            boxes.append(np.concatenate([np.floor(px.min(axis=1)) - 1, np.ceil(px.max(axis=1)) + 1], axis=1))
            group_of.append(np.full(len(px), g))
            index_in.append(np.arange(len(px)))
        self._bbox = np.concatenate(boxes).astype(np.int64) if boxes else np.zeros((0, 4), dtype=np.int64)
        self._poly_group = np.concatenate(group_of) if group_of else np.zeros(0, dtype=np.int64)
        self._poly_index = np.concatenate(index_in) if index_in else np.zeros(0, dtype=np.int64)
        self._tiles = {}
        self._window_valid = False

    def _tile(self, tx: int, ty: int) -> np.ndarray | None:
        """Bit codes of static tile (tx, ty), (T, T) uint8, drawn on first use; None where it is empty."""
        key = (tx, ty)
        if key in self._tiles:
            return self._tiles[key]
        tile = None
        if 0 <= tx < self._n_tiles[0] and 0 <= ty < self._n_tiles[1]:
            c0, r0 = tx * _TILE, ty * _TILE
            b = self._bbox
            hits = np.flatnonzero((b[:, 0] < c0 + _TILE) & (b[:, 2] >= c0) & (b[:, 1] < r0 + _TILE) & (b[:, 3] >= r0))
            if len(hits):
                canvases: dict[int, tuple[Image.Image, ImageDraw.ImageDraw]] = {}
                shift = np.array([c0, r0], dtype=np.float64)
                for k in hits.tolist():
                    bit, px = self._groups[self._poly_group[k]]
                    if bit not in canvases:
                        image = Image.new("L", (_TILE, _TILE), 0)
                        canvases[bit] = (image, ImageDraw.Draw(image))
                    # The outline closes seams between adjacent lane polygons and keeps thin bands solid.
                    canvases[bit][1].polygon((px[self._poly_index[k]] - shift).ravel().tolist(), fill=1, outline=1)
                tile = np.zeros((_TILE, _TILE), dtype=np.uint8)
                for bit, (image, _) in canvases.items():
                    tile |= np.asarray(image, dtype=np.uint8) << bit
        self._tiles[key] = tile
        return tile

    def _update_window(self, ego_px: np.ndarray) -> None:
        """Make the dense window of tiles contain the view around ego_px (static pixels, (x, y))."""
        r = self._view_radius
        if self._window_valid:
            lo = self._window_lo
            hi = lo + self._window_tiles * _TILE
            if lo[0] <= ego_px[0] - r and lo[1] <= ego_px[1] - r and ego_px[0] + r < hi[0] and ego_px[1] + r < hi[1]:
                return
        n = self._window_tiles
        # Centre the window on the ego (to within half a tile), so the ego can move far before the next rebuild.
        start = np.round(ego_px / _TILE - 0.5 * n).astype(np.int64)
        window = np.zeros((n * _TILE, n * _TILE), dtype=np.uint8)
        for j in range(n):
            for i in range(n):
                tile = self._tile(int(start[0]) + i, int(start[1]) + j)
                if tile is not None:
                    window[j * _TILE : (j + 1) * _TILE, i * _TILE : (i + 1) * _TILE] = tile
        self._window = window.ravel()
        self._window_lo = start.astype(np.float64) * _TILE
        self._window_valid = True

    # ------------------------------------------------------------------------------------------------
    # Per frame
    def render(
        self,
        ego_position: np.ndarray,
        ego_heading: float,
        ego_length: float,
        ego_width: float,
        actors: np.ndarray | None = None,
        actor_kinds: np.ndarray | None = None,
        stop_lines: np.ndarray | None = None,
    ) -> np.ndarray:
        """Render one frame around the ego.

        :param ego_position: world (x, y) of the ego centre, shape (2,).
        :param ego_heading: ego heading [rad] (forward direction ``(cos h, sin h)``).
        :param ego_length: ego box length [m], >= 0.
        :param ego_width: ego box width [m], >= 0.
        :param actors: other road users, shape (N, 5): x, y, heading, length, width.
        :param actor_kinds: shape (N,), integers in {ACTOR_VEHICLE, ACTOR_PEDESTRIAN, ACTOR_OBSTACLE};
            all vehicles when ``None``.
        :param stop_lines: shape (M, 5): x0, y0, x1, y1, light state in {LIGHT_GREEN, LIGHT_YELLOW, LIGHT_RED};
            each segment is drawn about one pixel thick.
        :return: a new uint8 array of shape :attr:`observation_shape`.
        """
        if not self._has_map:
            raise RuntimeError("BEVRasteriser.render called before any static map: call set_static_map first")
        ego = np.asarray(ego_position, dtype=np.float64)
        if ego.shape != (2,) or not np.isfinite(ego).all():
            raise ValueError(f"ego_position must be a finite array of shape (2,), got {np.asarray(ego_position)!r}")
        if not _is_real(ego_heading):
            raise ValueError(f"ego_heading must be a finite number [rad], got {ego_heading!r}")
        for name, value in (("ego_length", ego_length), ("ego_width", ego_width)):
            if not _is_real(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0 [m], got {value!r}")
        boxes, ranks = self._dynamic_boxes(actors, actor_kinds, stop_lines)

        heading = float(ego_heading)
        cos_h, sin_h = math.cos(heading), math.sin(heading)
        out = self._sample_static(ego, cos_h, sin_h)  # (size, size, C), a fresh array
        flat = out.reshape(-1)
        n_ch = self._n_channels

        if len(boxes):
            inv = 1.0 / self._mpp
            # (row, col) of the box centres: row = ego_row - forward / mpp, col = centre_col + right / mpp.
            to_image = np.array([[-cos_h * inv, -sin_h * inv], [-sin_h * inv, cos_h * inv]])
            centre = ((boxes[:, 0:2] - ego) @ to_image + self._ego_pixel_array).T  # (N, 2) @ (2, 2) -> (2, N)
            rel = boxes[:, 2] - heading
            half = (boxes[:, 3:5] * (0.5 * inv) + self._dilation_px).T  # (2, N): half length, half width [px]
            pix, owner = self._box_pixels(centre, np.stack([np.cos(rel), np.sin(rel)]), half)
            if len(pix):
                # Boxes come sorted by rank and np.nonzero keeps box order, so each rank is one slice of pix;
                # assigning rank by rank (never one fancy assignment with repeated indices, whose order numpy
                # does not promise) makes later layers overwrite earlier ones.
                pix *= n_ch
                bounds = np.searchsorted(ranks[owner], np.arange(_N_RANKS + 1)).tolist()
                for rank in range(_N_RANKS):
                    if bounds[rank + 1] > bounds[rank]:
                        pix_rank = pix[bounds[rank] : bounds[rank + 1]]
                        pix_rank += self._rank_channel[rank]
                        flat[pix_rank] = self._rank_value[rank]
        flat[self._ego_pixels(float(ego_length), float(ego_width)) * n_ch + self._ego_channel] = EGO_LEVEL
        return out

    def _dynamic_boxes(
        self, actors: np.ndarray | None, actor_kinds: np.ndarray | None, stop_lines: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Validate actors and stop lines; return world boxes (K, 5) (x, y, heading, length, width) and ranks (K,).

        The boxes come sorted by rank (stable), the order in which they must be drawn.
        """
        parts, ranks = [], []
        if actors is None:
            if actor_kinds is not None and np.asarray(actor_kinds).size:
                raise ValueError("actor_kinds was given without actors: pass actors of shape (N, 5) as well")
        else:
            arr = np.asarray(actors, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] != 5:
                raise ValueError(f"actors must have shape (N, 5) (x, y, heading, length, width), got shape {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError("actors must be finite (no NaN or inf), shape (N, 5) (x, y, heading, length, width)")
            if (arr[:, 3:5] < 0).any():
                raise ValueError("actors length and width (columns 3 and 4) must be >= 0")
            if actor_kinds is None:
                kinds = np.zeros(len(arr), dtype=np.int64)
            else:
                raw = np.asarray(actor_kinds)
                if raw.shape != (len(arr),) or (raw.size and not np.issubdtype(raw.dtype, np.integer)):
                    raise ValueError(
                        f"actor_kinds must be an integer array of shape ({len(arr)},), got {raw.dtype} {raw.shape}"
                    )
                kinds = raw.astype(np.int64, copy=False)
                if raw.size and (kinds.min() < ACTOR_VEHICLE or kinds.max() > ACTOR_OBSTACLE):
                    raise ValueError(
                        f"actor_kinds must be in {{ACTOR_VEHICLE={ACTOR_VEHICLE}, ACTOR_PEDESTRIAN={ACTOR_PEDESTRIAN}, "
                        f"ACTOR_OBSTACLE={ACTOR_OBSTACLE}}}, got {np.unique(kinds).tolist()}"
                    )
            parts.append(arr)
            ranks.append(_RANK_OF_KIND[kinds])
        if stop_lines is not None:
            arr = np.asarray(stop_lines, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] != 5:
                raise ValueError(f"stop_lines must have shape (M, 5) (x0, y0, x1, y1, light_state), got shape {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError("stop_lines must be finite (no NaN or inf), shape (M, 5) (x0, y0, x1, y1, light_state)")
            state = arr[:, 4]
            if not ((state == LIGHT_GREEN) | (state == LIGHT_YELLOW) | (state == LIGHT_RED)).all():
                raise ValueError(
                    f"stop_lines light_state (column 4) must be in {{LIGHT_GREEN={LIGHT_GREEN}, LIGHT_YELLOW={LIGHT_YELLOW}, "
                    f"LIGHT_RED={LIGHT_RED}}}, got {np.unique(state).tolist()}"
                )
            # A segment is a zero-width box: centre, direction, length.
            delta = arr[:, 2:4] - arr[:, 0:2]
            seg = np.empty_like(arr)
            seg[:, 0:2] = 0.5 * (arr[:, 0:2] + arr[:, 2:4])
            seg[:, 2] = np.arctan2(delta[:, 1], delta[:, 0])
            seg[:, 3] = np.hypot(delta[:, 0], delta[:, 1])
            seg[:, 4] = 0.0
            parts.append(seg)
            ranks.append(_RANK_OF_LIGHT[state.astype(np.int64)])
        if not parts:
            return np.zeros((0, 5)), np.zeros(0, dtype=np.int64)
        boxes, rank = (parts[0], ranks[0]) if len(parts) == 1 else (np.concatenate(parts), np.concatenate(ranks))
        if len(rank) > 1 and (rank[1:] < rank[:-1]).any():
            order = np.argsort(rank, kind="stable")
            boxes, rank = boxes[order], rank[order]
        return boxes, rank

    def _sample_static(self, ego: np.ndarray, cos_h: float, sin_h: float) -> np.ndarray:
        """Rotate the precomputed pixel offsets by the ego heading and look them up in the static window."""
        ego_px = (ego - self._origin) / self._res
        self._update_window(ego_px)
        local = ego_px - self._window_lo
        # world = ego + f * (cos h, sin h) + q * (-sin h, cos h); rows of offsets are (f, q, 1): (P, 3) @ (3, 2) -> (P, 2)
        transform = np.array([[cos_h, sin_h], [-sin_h, cos_h], [local[0], local[1]]], dtype=np.float32)
        # Inside the window all coordinates are >= 0, so truncation is the floor.
        g = (self._offsets @ transform).astype(np.int32)
        flat = g[:, 1] * (self._window_tiles * _TILE)
        flat += g[:, 0]
        codes = self._window.take(flat)  # (P,)
        return self._static_lut.take(codes).view(np.uint8).reshape(self._size, self._size, self._n_channels)

    def _box_pixels(self, centre: np.ndarray, cos_sin: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Output pixels covered by rotated boxes, everything in output pixels.

        Box ``i`` is centred at ``centre[:, i]`` = (row, col), with half length ``half[0, i]`` along its axis
        and half width ``half[1, i]`` across it; its axis is at angle ``rel`` from the ego's forward direction
        (up in the image), ``cos_sin[:, i] = (cos rel, sin rel)``. Boxes outside the view are culled; each
        remaining box is then tested on the pixel centres of its own window, all windows of one common
        size so the test stays one vectorised expression. Rows and columns are stacked as (2, N) arrays
        to halve the number of numpy calls, which dominate at a few dozen boxes.

        :return: flat pixel indices ``row * size + col`` (K,) and the index of the box covering each (K,).
        """
        size = self._size
        last = size - 1
        abs_cs = np.abs(cos_sin)
        ext = abs_cs * half[0] + abs_cs[::-1] * half[1]  # (2, N): half extent along image rows, columns
        mid = 0.5 * last
        keep = (np.abs(centre - mid) <= ext + (mid + 1.0)).all(axis=0)
        idx = None
        if not keep.all():
            idx = np.flatnonzero(keep)
            if not len(idx):
                return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
            centre, cos_sin, half, ext = centre[:, idx], cos_sin[:, idx], half[:, idx], ext[:, idx]
        # np.maximum/np.minimum: np.clip's Python wrapper costs more than the arithmetic on these few boxes.
        lo = np.maximum(np.ceil(centre - ext), 0.0)
        hi = np.minimum(np.floor(centre + ext), last)
        n_rows, n_cols = (int(v) + 1 for v in (hi - lo).max(axis=1))
        if n_rows <= 0 or n_cols <= 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        # Slide windows that would cross the last row/column back inside: they still contain [lo, hi].
        lo = np.minimum(lo, np.array([[size - n_rows], [size - n_cols]], dtype=np.float64))
        start = lo - centre  # (2, N): offset of each window's first row/column from its box centre
        dr = (start[0][:, None] + np.arange(n_rows))[:, :, None]  # (N, R, 1)
        dc = (start[1][:, None] + np.arange(n_cols))[:, None, :]  # (N, 1, Cw)
        c, s = cos_sin[0][:, None, None], cos_sin[1][:, None, None]
        # The box axis points up (-row) when rel = 0 and right (+col) when rel = pi/2.
        u = dc * s - dr * c  # (N, R, Cw): along the box axis
        v = dc * c + dr * s  # (N, R, Cw): across it
        inside = (np.abs(u) <= half[0][:, None, None]) & (np.abs(v) <= half[1][:, None, None])
        n, a, b = np.nonzero(inside)
        first = lo.astype(np.int64)
        pix = (first[0][n] + a) * size + first[1][n] + b
        return pix, (n if idx is None else idx[n])

    def _ego_pixels(self, length: float, width: float) -> np.ndarray:
        """Flat pixel indices of the ego box (fixed in the image, so cached by size)."""
        key = (length, width)
        pix = self._ego_cache.get(key)
        if pix is None:
            half_px = 0.5 / self._mpp
            pix, _ = self._box_pixels(
                self._ego_pixel_array[:, None],
                np.array([[1.0], [0.0]]),
                np.array([[length * half_px + self._dilation_px], [width * half_px + self._dilation_px]]),
            )
            if len(self._ego_cache) > 16:
                self._ego_cache.clear()
            self._ego_cache[key] = pix
        return pix
