"""Tests of the BEV rasteriser (sb3_latent_safe.envs.bev): layout, geometry, footprints, layers, errors."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from sb3_latent_safe.envs.bev import (
    ACTOR_OBSTACLE,
    ACTOR_PEDESTRIAN,
    ACTOR_VEHICLE,
    LAYERS,
    LIGHT_GREEN,
    LIGHT_RED,
    LIGHT_YELLOW,
    BEVConfig,
    BEVRasteriser,
    lanes_of,
)

LAYER = {name: k for k, name in enumerate(LAYERS)}
LANE_WIDTH = StraightLane.DEFAULT_WIDTH  # 4 m


# ----------------------------------------------------------------------------------------------------
# Helpers
def rotation(theta: float) -> np.ndarray:
    return np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])


def highway(n_lanes: int = 3, length: float = 500.0, theta: float = 0.0) -> list[StraightLane]:
    """Straight highway along local +x rotated by theta; local +y is the lanes' right (highway-env's lateral)."""
    rot = rotation(theta)
    lanes = []
    for i in range(n_lanes):
        line_types = [
            LineType.CONTINUOUS_LINE if i == 0 else LineType.STRIPED,
            LineType.CONTINUOUS_LINE if i == n_lanes - 1 else LineType.NONE,
        ]
        start, end = rot @ np.array([0.0, LANE_WIDTH * i]), rot @ np.array([length, LANE_WIDTH * i])
        lanes.append(StraightLane(start, end, line_types=line_types))
    return lanes


def to_pixel(bev: BEVRasteriser, ego: np.ndarray, heading: float, point: np.ndarray) -> tuple[float, float]:
    """World point -> (row, col) in the image, from the documented convention."""
    d = np.asarray(point, dtype=float) - ego
    forward = d[0] * math.cos(heading) + d[1] * math.sin(heading)
    right = -d[0] * math.sin(heading) + d[1] * math.cos(heading)
    ego_row, centre_col = bev.ego_pixel
    mpp = bev.config.metres_per_pixel
    return ego_row - forward / mpp, centre_col + right / mpp


def components(mask: np.ndarray, eight: bool = False) -> int:
    """Number of connected components of a boolean image."""
    seen = np.zeros_like(mask, dtype=bool)
    steps = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    if eight:
        steps += [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    count = 0
    for r0, c0 in zip(*np.nonzero(mask)):
        if seen[r0, c0]:
            continue
        count += 1
        stack = [(r0, c0)]
        seen[r0, c0] = True
        while stack:
            r, c = stack.pop()
            for dr, dc in steps:
                rr, cc = r + dr, c + dc
                if 0 <= rr < mask.shape[0] and 0 <= cc < mask.shape[1] and mask[rr, cc] and not seen[rr, cc]:
                    seen[rr, cc] = True
                    stack.append((rr, cc))
    return count


def grow(mask: np.ndarray) -> np.ndarray:
    """Dilate a boolean image by one pixel (8-neighbourhood)."""
    padded = np.pad(mask, 1)
    out = np.zeros_like(mask)
    for dr in range(3):
        for dc in range(3):
            out |= padded[dr : dr + mask.shape[0], dc : dc + mask.shape[1]]
    return out


def semantic(**kwargs) -> BEVRasteriser:
    return BEVRasteriser(BEVConfig(mode="semantic", **kwargs))


# ----------------------------------------------------------------------------------------------------
# Shapes
@pytest.mark.parametrize(
    "mode, size, mpp", [("rgb", 64, 0.8), ("semantic", 64, 0.8), ("rgb", 48, 0.5), ("semantic", 100, 1.25), ("rgb", 8, 2.0)]
)
def test_shape_and_dtype(mode, size, mpp):
    bev = BEVRasteriser(BEVConfig(size=size, metres_per_pixel=mpp, mode=mode))
    channels = 3 if mode == "rgb" else len(LAYERS)
    assert bev.observation_shape == (size, size, channels)
    lanes = highway()
    bev.set_static_map(lanes, [(lanes[1], 0.0, 500.0)])
    actors = np.array([[110.0, 4.0, 0.0, 5.0, 2.0]])
    img = bev.render(np.array([100.0, 4.0]), 0.0, 5.0, 2.0, actors, np.array([ACTOR_VEHICLE]))
    assert img.shape == (size, size, channels)
    assert img.dtype == np.uint8
    assert img.flags.c_contiguous
    assert img.any()
    # Each call returns a fresh array.
    assert img is not bev.render(np.array([100.0, 4.0]), 0.0, 5.0, 2.0)


def test_default_config_and_ego_pixel():
    bev = BEVRasteriser()
    assert bev.config == BEVConfig()
    assert bev.observation_shape == (64, 64, 3)
    assert bev.ego_pixel == (0.75 * 64 - 0.5, 31.5)


def test_lanes_of_lists_every_lane():
    net = RoadNetwork.straight_road_network(lanes=3, length=500)
    net.add_lane("1", "2", StraightLane([500.0, 0.0], [600.0, 0.0]))
    lanes = lanes_of(net)
    assert len(lanes) == 4
    assert all(isinstance(lane, StraightLane) for lane in lanes)


# ----------------------------------------------------------------------------------------------------
# Static layers on a straight 3-lane highway
def highway_view(ego_x: float = 100.0, mode: str = "semantic") -> tuple[BEVRasteriser, np.ndarray]:
    net = RoadNetwork.straight_road_network(lanes=3, length=500)
    lanes = lanes_of(net)
    bev = BEVRasteriser(BEVConfig(mode=mode))
    bev.set_static_map(lanes, [(lanes[1], 0.0, 500.0)])
    # Middle lane (centre y = 4); the road spans y in [-2, 10], i.e. columns 31.5 + (y - 4) / 0.8 in [24, 39].
    return bev, bev.render(np.array([ego_x, 4.0]), 0.0, 5.0, 2.0)


def columns_with(layer: np.ndarray) -> set[int]:
    return set(np.nonzero(layer.any(axis=0))[0].tolist())


def test_straight_highway_drivable_area():
    _, img = highway_view()
    drivable = img[:, :, LAYER["drivable"]] > 0
    assert drivable[:, 25:39].all(), "the road surface is drivable"
    assert not drivable[:, :23].any() and not drivable[:, 41:].any(), "nothing is drivable beyond the road edges"
    assert columns_with(drivable) <= set(range(23, 41))
    assert set(np.unique(img[:, :, LAYER["drivable"]]).tolist()) == {0, 255}


def test_straight_highway_ends_where_the_road_ends():
    # Ego 10 m after the road's start: the road starts 12.5 px behind the ego row (47.5), at row 60.
    _, img = highway_view(ego_x=10.0)
    drivable = img[:, :, LAYER["drivable"]] > 0
    assert drivable[:59, 31].all()
    assert not drivable[62:].any()


def test_straight_highway_markings():
    _, img = highway_view()
    solid = img[:, :, LAYER["solid_marking"]] > 0
    dashed = img[:, :, LAYER["dashed_marking"]] > 0
    # Solid lines at the outer edges (columns 24 and 39), on every row.
    assert columns_with(solid) <= {23, 24, 25, 38, 39, 40}
    assert solid[:, 23:26].any(axis=1).all() and solid[:, 38:41].any(axis=1).all()
    # Dashed lines between the lanes (y = 2 and y = 6: columns 29 and 34), with gaps (3 m on every 4.33 m).
    assert columns_with(dashed) <= {28, 29, 30, 33, 34, 35}
    for cols in (slice(28, 31), slice(33, 36)):
        on = dashed[:, cols].any(axis=1).mean()
        assert 0.5 < on < 0.9, on
    assert components(dashed[:, 28:31], eight=True) >= 8  # separate dashes over 51 m


def test_straight_highway_route_in_ego_lane():
    _, img = highway_view()
    route = img[:, :, LAYER["route"]] > 0
    assert columns_with(route) <= {30, 31, 32, 33}
    assert route[:, 31:33].all()  # the bold line (1.6 m = 2 px) covers the ego's lane centre on every row


def test_markings_stay_continuous_in_a_rotated_view():
    theta = 0.37
    lanes = highway(theta=theta)
    bev = semantic()
    bev.set_static_map(lanes, [])
    ego = rotation(theta) @ np.array([200.0, 4.0])
    img = bev.render(ego, theta + 0.25, 5.0, 2.0)  # the road is tilted in the image
    solid = img[:, :, LAYER["solid_marking"]] > 0
    assert components(solid, eight=True) == 2, "each edge line is one unbroken line"
    assert solid.any(axis=1).all()


def test_off_map_is_empty_but_ego_is_drawn():
    bev = semantic()
    bev.set_static_map(highway(), [])
    img = bev.render(np.array([1e5, -3e4]), 0.4, 5.0, 2.0)
    for name in ("drivable", "dashed_marking", "solid_marking", "route"):
        assert not img[:, :, LAYER[name]].any()
    assert img[:, :, LAYER["ego"]].any()


def test_set_static_map_replaces_the_previous_map():
    bev = semantic()
    bev.set_static_map(highway(), [])
    ego = np.array([100.0, 4.0])
    assert bev.render(ego, 0.0, 5.0, 2.0)[:, :, LAYER["drivable"]].any()
    bev.set_static_map([], [])
    assert not bev.render(ego, 0.0, 5.0, 2.0)[:, :, LAYER["drivable"]].any()


def test_moving_ego_matches_a_fresh_rasteriser():
    """The cached window and lazily drawn tiles give the same image as a rasteriser that never moved."""
    lanes = highway(length=2000.0, theta=0.2)
    route = [(lanes[0], 0.0, 2000.0)]
    moving = semantic()
    moving.set_static_map(lanes, route)
    rot = rotation(0.2)
    for x in np.arange(50.0, 1950.0, 37.0):
        ego, heading = rot @ np.array([x, 1.0]), 0.2 + 0.05 * math.sin(x)
        img = moving.render(ego, heading, 5.0, 2.0)
        fresh = semantic()
        fresh.set_static_map(lanes, route)
        np.testing.assert_array_equal(img, fresh.render(ego, heading, 5.0, 2.0))
        assert img[:, :, LAYER["drivable"]].any()


def test_long_diagonal_highway_is_cheap_and_renders_at_its_far_end():
    lanes = highway(n_lanes=4, length=10_000.0, theta=math.pi / 4)
    bev = semantic()
    tracemalloc.start()  # numpy reports its buffers to tracemalloc
    try:
        bev.set_static_map(lanes, [(lanes[1], 0.0, 10_000.0)])
        far = rotation(math.pi / 4) @ np.array([9_500.0, 4.0])
        img = bev.render(far, math.pi / 4, 5.0, 2.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50e6, f"peak {peak / 1e6:.0f} MB"  # a dense 25k x 25k raster of the extent would be about 600 MB
    assert img[:, 25:39, LAYER["drivable"]].all()
    assert img[:, 31:33, LAYER["route"]].all()


# ----------------------------------------------------------------------------------------------------
# Heading-up geometry
@pytest.mark.parametrize("theta", [0.0, math.pi / 2, 1.0, -2.5])
def test_heading_up(theta):
    """Car ahead appears above the ego in its column; car on the right (+lateral) appears to the right."""
    rot = rotation(theta)
    lanes = highway(theta=theta)
    bev = semantic()
    bev.set_static_map(lanes, [(lanes[1], 0.0, 500.0)])
    ego = rot @ np.array([100.0, 4.0])
    ahead = rot @ np.array([110.0, 4.0])
    right = rot @ np.array([100.0, 8.0])
    ego_row, centre_col = bev.ego_pixel
    for point, expected in ((ahead, (ego_row - 12.5, centre_col)), (right, (ego_row, centre_col + 5.0))):
        actors = np.array([[point[0], point[1], theta, 5.0, 2.0]])
        img = bev.render(ego, theta, 5.0, 2.0, actors, np.array([ACTOR_VEHICLE]))
        rows, cols = np.nonzero(img[:, :, LAYER["vehicles"]])
        assert len(rows) > 0
        assert abs(rows.mean() - expected[0]) < 0.75 and abs(cols.mean() - expected[1]) < 0.75
        assert expected == pytest.approx(to_pixel(bev, ego, theta, point))
    # The ego box itself is centred on ego_pixel, whatever the heading.
    ego_rows, ego_cols = np.nonzero(bev.render(ego, theta, 5.0, 2.0)[:, :, LAYER["ego"]])
    assert abs(ego_rows.mean() - ego_row) < 0.01 and abs(ego_cols.mean() - centre_col) < 0.01


@pytest.mark.parametrize("theta", [math.pi / 2, 1.0, -2.5])
def test_static_map_rotates_with_the_scene(theta):
    """The same road seen from the same relative pose gives (nearly) the same image at any world rotation."""
    images = []
    for angle in (0.0, theta):
        lanes = highway(theta=angle)
        bev = semantic()
        bev.set_static_map(lanes, [(lanes[1], 0.0, 500.0)])
        images.append(bev.render(rotation(angle) @ np.array([100.0, 4.0]), angle, 5.0, 2.0))
    for name in ("drivable", "dashed_marking", "solid_marking", "route"):
        a, b = images[0][:, :, LAYER[name]] > 0, images[1][:, :, LAYER[name]] > 0
        assert a.any() and b.any()
        # Resampling a rotated raster may move an edge by one pixel; a dash end (a short stripe whose gap is
        # under two pixels) by two.
        near_a, near_b = (grow(grow(a)), grow(grow(b))) if name == "dashed_marking" else (grow(a), grow(b))
        assert not (a & ~near_b).any() and not (b & ~near_a).any(), name
    drivable = [img[:, :, LAYER["drivable"]] > 0 for img in images]
    assert (drivable[0] & drivable[1]).sum() / (drivable[0] | drivable[1]).sum() >= 0.9


# ----------------------------------------------------------------------------------------------------
# Box footprints
@pytest.mark.parametrize("car_heading", [0.0, 0.3, math.pi / 4, 1.0])
@pytest.mark.parametrize("ego_heading", [0.0, 0.7])
@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.37, 0.21)])
def test_car_footprint_at_least_3x2_pixels(car_heading, ego_heading, offset):
    bev = semantic()
    bev.set_static_map([], [])
    ego = np.array([3.0, -2.0])
    centre = ego + rotation(ego_heading) @ np.array([12.0, 3.0]) + np.array(offset)
    heading = ego_heading + car_heading  # the car's heading relative to the ego is car_heading
    img = bev.render(ego, ego_heading, 5.0, 2.0, np.array([[*centre, heading, 5.0, 2.0]]))
    rows, cols = np.nonzero(img[:, :, LAYER["vehicles"]])
    row_c, col_c = to_pixel(bev, ego, ego_heading, centre)
    dr, dc = rows - row_c, cols - col_c
    along = dc * math.sin(car_heading) - dr * math.cos(car_heading)  # the car's forward axis is up when aligned
    across = dc * math.cos(car_heading) + dr * math.sin(car_heading)
    length_px = along.max() - along.min() + 1.0
    width_px = across.max() - across.min() + 1.0
    assert length_px >= 3.0 and width_px >= 2.0, (length_px, width_px)
    # ... and not bloated: at most the half-pixel dilation on each side plus one pixel of sampling.
    assert length_px <= 5.0 / 0.8 + 2.0 + 1e-9 and width_px <= 2.0 / 0.8 + 2.0 + 1e-9, (length_px, width_px)
    assert abs(along.mean()) < 0.5 and abs(across.mean()) < 0.5  # centred on the car


def test_actor_culling_and_clipping():
    bev = semantic()
    bev.set_static_map([], [])
    ego = np.array([0.0, 0.0])
    far = np.array([[1000.0, 0.0, 0.0, 5.0, 2.0]])
    assert not bev.render(ego, 0.0, 5.0, 2.0, far)[:, :, LAYER["vehicles"]].any()
    # A 200 m long obstacle across the view, 10 m ahead: visible across the whole width, nowhere else.
    wall = np.array([[10.0, 0.0, math.pi / 2, 200.0, 1.0]])
    img = bev.render(ego, 0.0, 5.0, 2.0, wall, np.array([ACTOR_OBSTACLE]))
    rows, cols = np.nonzero(img[:, :, LAYER["obstacles"]])
    assert set(cols.tolist()) == set(range(64))
    assert rows.min() >= 33 and rows.max() <= 37
    # A car straddling the image's left edge is clipped, not wrapped around.
    edge = np.array([[0.0, -26.0, 0.0, 5.0, 2.0]])
    rows, cols = np.nonzero(bev.render(ego, 0.0, 5.0, 2.0, edge)[:, :, LAYER["vehicles"]])
    assert len(cols) and cols.max() <= 1


# ----------------------------------------------------------------------------------------------------
# Curved roads
def ring() -> list[CircularLane]:
    # highway-env's CircularLane (clockwise on screen): +lateral (the right) points towards the centre.
    outer = CircularLane([0.0, 0.0], 44.0, -math.pi, math.pi, line_types=[LineType.CONTINUOUS, LineType.STRIPED])
    inner = CircularLane([0.0, 0.0], 40.0, -math.pi, math.pi, line_types=[LineType.NONE, LineType.CONTINUOUS])
    return [outer, inner]


def wiggle() -> list[SineLane]:
    kw = {"amplitude": 5.0, "pulsation": 2 * math.pi / 60.0, "phase": 0.0}
    return [
        SineLane([0.0, 0.0], [300.0, 0.0], line_types=[LineType.CONTINUOUS_LINE, LineType.STRIPED], **kw),
        SineLane([0.0, 4.0], [300.0, 4.0], line_types=[LineType.NONE, LineType.CONTINUOUS_LINE], **kw),
    ]


@pytest.mark.parametrize("make_lanes", [ring, wiggle])
def test_curved_road_is_continuous(make_lanes):
    lanes = make_lanes()
    bev = semantic()
    bev.set_static_map(lanes, [(lanes[0], 0.0, 200.0)])
    s_ego = 100.0
    ego, heading = lanes[0].position(s_ego, 0.0), lanes[0].heading_at(s_ego)
    img = bev.render(ego, heading, 5.0, 2.0)
    drivable = img[:, :, LAYER["drivable"]] > 0
    assert components(drivable) == 1
    # Every lane-centre point in view is drivable; every route point in view is on the route layer.
    checked = 0
    for lane in lanes:
        for s in np.arange(0.0, lane.length, 1.0):
            row, col = (round(v) for v in to_pixel(bev, ego, heading, lane.position(s, 0.0)))
            if 0 <= row < 64 and 0 <= col < 64:
                checked += 1
                assert drivable[row, col], (s, row, col)
                if lane is lanes[0] and s <= 200.0:
                    assert img[row, col, LAYER["route"]], (s, row, col)
    assert checked > 80
    assert components(img[:, :, LAYER["solid_marking"]] > 0, eight=True) == 2
    assert img[:, :, LAYER["dashed_marking"]].any()


@pytest.mark.parametrize("oversample", [1, 2, 4])
def test_drivable_matches_lane_geometry(oversample):
    """Pixels well inside a lane are drivable, pixels well away from every lane are not, at random poses.

    "Well": the static raster's pixel (0.8 m / oversample) is the accuracy of the edges; allow two of them.
    """
    lanes = highway(theta=0.3) + [CircularLane([40.0, 300.0], 60.0, 0.0, 4.0, line_types=[LineType.STRIPED] * 2)]
    bev = semantic(static_oversample=oversample)
    bev.set_static_map(lanes, [])
    rng = np.random.default_rng(0)
    margin = 2 * 0.8 / oversample
    ego_row, centre_col = bev.ego_pixel
    rows, cols = np.meshgrid(np.arange(64.0), np.arange(64.0), indexing="ij")
    forward, right = (ego_row - rows.ravel()) * 0.8, (cols.ravel() - centre_col) * 0.8
    for _ in range(6):
        lane = lanes[rng.integers(len(lanes))]
        ego = lane.position(rng.uniform(0.0, lane.length), rng.uniform(-3.0, 3.0))
        heading = rng.uniform(-math.pi, math.pi)
        drivable = bev.render(ego, heading, 5.0, 2.0)[:, :, LAYER["drivable"]].ravel() > 0
        points = (
            ego
            + forward[:, None] * [math.cos(heading), math.sin(heading)]
            + right[:, None] * [-math.sin(heading), math.cos(heading)]
        )
        inside = np.zeros(len(points), dtype=bool)
        near = np.zeros(len(points), dtype=bool)
        for lane in lanes:
            s, lat = np.array([lane.local_coordinates(p) for p in points]).T
            half = 0.5 * lane.width_at(0.0)
            inside |= (np.abs(lat) < half - margin) & (s > margin) & (s < lane.length - margin)
            near |= (np.abs(lat) < half + margin) & (s > -margin) & (s < lane.length + margin)
        assert inside.any()
        assert drivable[inside].all()
        assert not drivable[~near].any()


# ----------------------------------------------------------------------------------------------------
# Layers and brightness
def test_stop_line_brightness_by_state():
    lanes = highway()
    ego = np.array([100.0, 4.0])
    # Across the road at 10, 15 and 20 m ahead: rows 35, 28.75 and 22.5.
    stops = np.array(
        [
            [110.0, -2.0, 110.0, 10.0, LIGHT_GREEN],
            [115.0, -2.0, 115.0, 10.0, LIGHT_YELLOW],
            [120.0, -2.0, 120.0, 10.0, LIGHT_RED],
        ]
    )
    levels = {}
    for mode in ("semantic", "rgb"):
        bev = BEVRasteriser(BEVConfig(mode=mode))
        bev.set_static_map(lanes, [(lanes[1], 0.0, 500.0)])
        img = bev.render(ego, 0.0, 5.0, 2.0, stop_lines=stops)
        layer = img[:, :, LAYER["traffic_lights"] if mode == "semantic" else 1]
        for x0, *_, state in stops:
            row, _ = to_pixel(bev, ego, 0.0, (x0, 4.0))
            band = layer[math.floor(row) - 1 : math.ceil(row) + 2, 25:39]
            values = set(np.unique(band).tolist()) - {0, 80}  # 80: the route in RGB channel 1
            assert len(values) == 1, (mode, state, values)
            levels[(mode, int(state))] = values.pop()
            # About one pixel thick: at most two rows per column.
            assert ((band > 80).sum(axis=0) <= 2).all()
    for mode in ("semantic", "rgb"):
        assert levels[(mode, LIGHT_RED)] > levels[(mode, LIGHT_YELLOW)] > levels[(mode, LIGHT_GREEN)] > 80
    assert levels[("semantic", LIGHT_RED)] == levels[("rgb", LIGHT_RED)]


def test_stop_line_is_unbroken_at_any_angle_and_red_wins():
    bev = semantic()
    bev.set_static_map([], [])
    ego = np.array([0.0, 0.0])
    for angle in (0.3, math.pi / 4, 1.2):
        d = 8.0 * np.array([math.cos(angle), math.sin(angle)])
        img = bev.render(ego, 0.0, 5.0, 2.0, stop_lines=np.array([[10.0 - d[0], -d[1], 10.0 + d[0], d[1], LIGHT_RED]]))
        assert components(img[:, :, LAYER["traffic_lights"]] > 0, eight=True) == 1, angle
    both = np.array([[10.0, -5.0, 10.0, 5.0, LIGHT_RED], [10.0, -5.0, 10.0, 5.0, LIGHT_GREEN]])
    values = np.unique(bev.render(ego, 0.0, 5.0, 2.0, stop_lines=both)[:, :, LAYER["traffic_lights"]])
    assert values.tolist() == [0, 230]


def test_rgb_composition_matches_semantic_layers():
    lanes = highway()
    route = [(lanes[1], 0.0, 500.0)]
    ego = np.array([100.0, 4.0])
    actors = np.array(
        [
            [112.0, 4.0, 0.0, 5.0, 2.0],  # vehicle
            [108.0, 0.0, 0.5, 0.8, 0.8],  # pedestrian
            [120.0, 8.0, 0.0, 2.0, 2.0],  # obstacle
            [120.0, 8.0, 0.2, 4.0, 2.0],  # vehicle under the obstacle: the obstacle is drawn over it
        ]
    )
    kinds = np.array([ACTOR_VEHICLE, ACTOR_PEDESTRIAN, ACTOR_OBSTACLE, ACTOR_VEHICLE])
    stops = np.array([[104.0, -2.0, 104.0, 10.0, LIGHT_YELLOW], [100.0, -2.0, 100.0, 10.0, LIGHT_RED]])
    images = {}
    for mode in ("rgb", "semantic"):
        bev = BEVRasteriser(BEVConfig(mode=mode))
        bev.set_static_map(lanes, route)
        images[mode] = bev.render(ego, 0.0, 5.0, 2.0, actors, kinds, stops)
    rgb, sem = images["rgb"], images["semantic"].astype(bool)
    on = {name: sem[:, :, k] for name, k in LAYER.items()}
    lights = images["semantic"][:, :, LAYER["traffic_lights"]]
    expected = np.zeros_like(rgb)
    expected[on["drivable"], 0] = 80
    expected[on["dashed_marking"], 0] = 160
    expected[on["solid_marking"], 0] = 255
    expected[on["route"], 1] = 80
    expected[lights > 0, 1] = lights[lights > 0]
    expected[on["ego"], 1] = 255
    expected[on["vehicles"], 2] = 255
    expected[on["pedestrians"], 2] = 200
    expected[on["obstacles"], 2] = 150
    np.testing.assert_array_equal(rgb, expected)
    # Every level shows up, and nothing else.
    assert set(np.unique(rgb[:, :, 0]).tolist()) == {0, 80, 160, 255}
    assert set(np.unique(rgb[:, :, 1]).tolist()) == {0, 80, 180, 230, 255}
    assert set(np.unique(rgb[:, :, 2]).tolist()) == {0, 150, 200, 255}
    # The obstacle wins over the vehicle under it, the ego over the red stop line through it.
    row, col = (round(v) for v in to_pixel(bev, ego, 0.0, (120.0, 8.0)))
    assert rgb[row, col, 2] == 150
    assert rgb[round(bev.ego_pixel[0]), 31, 1] == 255


def test_actor_kinds_default_to_vehicles():
    bev = semantic()
    bev.set_static_map([], [])
    img = bev.render(np.zeros(2), 0.0, 5.0, 2.0, np.array([[10.0, 0.0, 0.0, 5.0, 2.0]]))
    assert img[:, :, LAYER["vehicles"]].any()
    assert not img[:, :, LAYER["pedestrians"]].any() and not img[:, :, LAYER["obstacles"]].any()
    empty = bev.render(np.zeros(2), 0.0, 5.0, 2.0, np.zeros((0, 5)), np.zeros(0, dtype=np.int64), np.zeros((0, 5)))
    assert not empty[:, :, LAYER["vehicles"]].any()


# ----------------------------------------------------------------------------------------------------
# Errors
@pytest.mark.parametrize(
    "field, value",
    [
        ("size", 4),
        ("size", 64.0),
        ("metres_per_pixel", 0.0),
        ("metres_per_pixel", -1.0),
        ("metres_per_pixel", float("nan")),
        ("ego_row_fraction", 0.0),
        ("ego_row_fraction", 1.5),
        ("mode", "grey"),
        ("route_width_m", 0.0),
        ("static_oversample", 0),
        ("box_dilation_px", -0.5),
    ],
)
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=field):
        BEVConfig(**{field: value})


def test_render_before_static_map_raises():
    with pytest.raises(RuntimeError, match="set_static_map"):
        BEVRasteriser().render(np.zeros(2), 0.0, 5.0, 2.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"ego_position": np.array([np.nan, 0.0])}, r"ego_position.*\(2,\)"),
        ({"ego_position": np.zeros(3)}, r"ego_position.*\(2,\)"),
        ({"ego_heading": float("nan")}, "ego_heading"),
        ({"ego_length": -1.0}, "ego_length"),
        ({"ego_width": float("inf")}, "ego_width"),
        ({"actors": np.zeros((3, 4))}, r"actors.*\(N, 5\)"),
        ({"actors": np.zeros(5)}, r"actors.*\(N, 5\)"),
        ({"actors": np.array([[1.0, np.nan, 0.0, 5.0, 2.0]])}, "actors"),
        ({"actors": np.array([[1.0, 0.0, 0.0, -5.0, 2.0]])}, "actors"),
        ({"actors": np.zeros((2, 5)), "actor_kinds": np.zeros(3, dtype=int)}, r"actor_kinds.*\(2,\)"),
        ({"actors": np.zeros((1, 5)), "actor_kinds": np.array([7])}, "actor_kinds"),
        ({"actors": np.zeros((1, 5)), "actor_kinds": np.array([0.5])}, "actor_kinds"),
        ({"actor_kinds": np.array([0])}, "actor_kinds"),
        ({"stop_lines": np.zeros((2, 4))}, r"stop_lines.*\(M, 5\)"),
        ({"stop_lines": np.array([[0.0, 0.0, 1.0, 0.0, 3.0]])}, "stop_lines"),
        ({"stop_lines": np.array([[0.0, np.inf, 1.0, 0.0, 1.0]])}, "stop_lines"),
    ],
)
def test_bad_render_inputs_raise(kwargs, match):
    bev = BEVRasteriser()
    bev.set_static_map(highway(), [])
    args = {"ego_position": np.array([100.0, 4.0]), "ego_heading": 0.0, "ego_length": 5.0, "ego_width": 2.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        bev.render(**args)


def test_bad_static_map_inputs_raise():
    bev = BEVRasteriser()
    lanes = highway()
    with pytest.raises(ValueError, match=r"lanes\[1\]"):
        bev.set_static_map([lanes[0], "lane"], [])
    with pytest.raises(ValueError, match=r"route\[0\]"):
        bev.set_static_map(lanes, [(lanes[0], 0.0)])
    with pytest.raises(ValueError, match=r"route\[0\]"):
        bev.set_static_map(lanes, [(lanes[0], 0.0, float("nan"))])
    with pytest.raises(ValueError, match="config"):
        BEVRasteriser({"size": 64})
