"""
A toy bird's-eye-view driving env for world-model tests and benchmarks (no simulator needed): imported by
``tests/test_world_model.py`` and ``tests/test_buffers.py``, and by ``benchmarks/world_model.py`` (which puts
``tests/`` on its path); nothing in the package imports it.

It follows the SafeBEV observation and ``info`` conventions (``uint8`` frames ``(H, W, 3)``, actions
``Box(-1, 1, (2,))`` with index 0 acceleration and index 1 steering, ``info["cost"]`` in {0, 1}) with a scene
small enough to learn in minutes on a CPU:

- channel 0: lane markings (dashed, value 120, scrolling with the ego speed) and the ego box (255, 3 x 5 px,
  fixed near the bottom: the view looks ahead);
- channel 1: the road (60);
- channel 2: one other car (255, 2 x 3 px) driving at its own speed in one of three lanes.

Cost is 1 on a step whose frame shows the car's box overlapping the ego box, or the ego off the road: a
function of ``o_t`` alone. In a "crash episode" (probability ``crash_probability``, drawn at reset) an overlap
also terminates the episode with reward -1; otherwise the car passes through. The reward of a step is
``speed / max_speed - 0.5 |lateral offset| / half road width - 0.1 |steering|``.
"""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space_channels_first

__all__ = ["SyntheticBEVEnv", "record_rows", "smooth_random_actions"]


class SyntheticBEVEnv(gym.Env):
    """
    :param size: frame height and width in pixels (a multiple of 16)
    :param max_steps: episode length before truncation
    :param crash_probability: probability that an episode ends at the first overlap with the car
    :param render_mode: ``"rgb_array"`` or ``None``
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    MAX_SPEED = 4.0

    def __init__(self, size: int = 64, max_steps: int = 80, crash_probability: float = 0.5, render_mode: str | None = None):
        super().__init__()
        self.size = size
        self.max_steps = max_steps
        self.crash_probability = crash_probability
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        scale = size / 64
        self.lane_width = 8.0 * scale
        self.half_road = 1.5 * self.lane_width
        self.ego_rows = (int(44 * scale), int(44 * scale) + 5)
        self.ego_half_width = 1  # 3 px wide
        self._frame = np.zeros((size, size, 3), dtype=np.uint8)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        self.t = 0
        self.speed = float(rng.uniform(1.0, 3.0))
        self.offset = float(rng.uniform(-2.0, 2.0))  # ego lateral offset from the road centre, px
        self.scroll = float(rng.uniform(0.0, 8.0))
        self.crash_episode = bool(rng.random() < self.crash_probability)
        self._spawn_car()
        return self._render_frame(), {"cost": 0.0}

    def _spawn_car(self) -> None:
        rng = self.np_random
        self.car_lane = int(rng.integers(-1, 2))
        self.car_row = float(rng.uniform(-3.0, 10.0))
        self.car_speed = float(rng.uniform(0.5, 2.0))

    def _car_box(self) -> tuple[int, int, int, int]:
        col = round(self.size / 2 + self.car_lane * self.lane_width - self.offset)
        row = round(self.car_row)
        return row, row + 3, col - 1, col + 1  # rows [r0, r1), cols [c0, c1): 3 tall, 2 wide

    def _ego_cols(self) -> tuple[int, int]:
        centre = self.size // 2
        return centre - self.ego_half_width, centre + self.ego_half_width + 1

    def _overlaps(self) -> bool:
        r0, r1, c0, c1 = self._car_box()
        e0, e1 = self.ego_rows
        f0, f1 = self._ego_cols()
        return r0 < e1 and e0 < r1 and c0 < f1 and f0 < c1

    def _off_road(self) -> bool:
        return abs(self.offset) > self.half_road - 1.0

    def _render_frame(self) -> np.ndarray:
        frame = self._frame
        frame[:] = 0
        size = self.size
        centre = size / 2 - self.offset
        left, right = round(centre - self.half_road), round(centre + self.half_road)
        frame[:, max(left, 0) : max(min(right, size), 0), 1] = 60
        rows = np.arange(size)
        dashes = ((rows + round(self.scroll)) % 8) < 4
        for boundary in (-0.5, 0.5):
            col = round(centre + boundary * self.lane_width)
            if 0 <= col < size:
                frame[dashes, col, 0] = 120
        for col in (left, right - 1):  # solid road edges
            if 0 <= col < size:
                frame[:, col, 0] = 120
        r0, r1, c0, c1 = self._car_box()
        frame[max(r0, 0) : max(min(r1, size), 0), max(c0, 0) : max(min(c1, size), 0), 2] = 255
        e0, e1 = self.ego_rows
        f0, f1 = self._ego_cols()
        frame[e0:e1, f0:f1, 0] = 255
        return frame.copy()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.t += 1
        self.speed = float(np.clip(self.speed + 0.5 * action[0], 0.0, self.MAX_SPEED))
        self.offset = float(np.clip(self.offset + 1.5 * action[1], -self.half_road - 2, self.half_road + 2))
        self.scroll += self.speed
        self.car_row += self.speed - self.car_speed
        if self.car_row > self.size + 2 or self.car_row < -6:
            self._spawn_car()
        obs = self._render_frame()
        overlap = self._overlaps()
        cost = float(overlap or self._off_road())
        reward = self.speed / self.MAX_SPEED - 0.5 * min(abs(self.offset) / self.half_road, 1.0) - 0.1 * abs(action[1])
        terminated = overlap and self.crash_episode
        if terminated:
            reward = -1.0
        truncated = self.t >= self.max_steps
        return obs, float(reward), terminated, truncated, {"cost": cost}

    def render(self) -> np.ndarray:
        return self._render_frame()


def smooth_random_actions(
    rng: np.random.Generator, previous: np.ndarray, obs: np.ndarray | None = None, smoothing: float = 0.7
) -> np.ndarray:
    """
    A random driver: actions that drift as an AR(1) process, biased towards accelerating so that crashes happen.

    :param rng: random generator
    :param previous: the previous action ``(A,)``
    :param obs: the current frame (unused)
    :param smoothing: AR coefficient in [0, 1)
    :return: the next action in [-1, 1]
    """
    noise = rng.normal(0.0, 1.0, size=previous.shape)
    noise[0] += 0.3
    return np.clip(smoothing * previous + (1.0 - smoothing) * noise, -1.0, 1.0).astype(np.float32)


def record_rows(
    env: gym.Env,
    n_steps: int,
    seed: int,
    driver: Callable[[np.random.Generator, np.ndarray, np.ndarray], np.ndarray] = smooth_random_actions,
    on_reset: Callable[[np.random.Generator], None] | None = None,
) -> dict[str, np.ndarray]:
    """
    Drive ``env`` and record ``n_steps`` rows in the replay buffer's convention (one row per frame, resets included:
    ``(o_t, a_{t-1}, r_t, c_t, is_first_t, is_terminal_t)``), frames channel-first.

    :param env: a gymnasium env with image observations and ``info["cost"]`` (SafeBEV or :class:`SyntheticBEVEnv`)
    :param n_steps: rows to record
    :param seed: seeds the first reset and the driver
    :param driver: ``(rng, previous action, frame as the env returned it) -> action``
    :param on_reset: called with the driver's ``rng`` after every reset (e.g. to pick a new driver per episode)
    :return: arrays ``observations (N, C, H, W)``, ``actions (N, A)``, ``rewards``, ``costs``, ``is_first``,
        ``is_terminal`` (each ``(N,)``)
    """
    rng = np.random.default_rng(seed)
    channels_first = is_image_space_channels_first(env.observation_space)
    action_dim = env.action_space.shape[0]
    rows: dict[str, list] = {k: [] for k in ("observations", "actions", "rewards", "costs", "is_first", "is_terminal")}

    def append(obs: np.ndarray, action: np.ndarray, reward: float, cost: float, first: bool, terminal: bool) -> None:
        rows["observations"].append(obs if channels_first else np.transpose(obs, (2, 0, 1)))
        rows["actions"].append(action)
        rows["rewards"].append(reward)
        rows["costs"].append(cost)
        rows["is_first"].append(first)
        rows["is_terminal"].append(terminal)

    def reset(**kwargs: Any) -> np.ndarray:
        obs, _ = env.reset(**kwargs)
        if on_reset is not None:
            on_reset(rng)
        append(obs, np.zeros(action_dim, dtype=np.float32), 0.0, 0.0, True, False)
        return obs

    obs = reset(seed=seed)
    action = np.zeros(action_dim, dtype=np.float32)
    while len(rows["rewards"]) < n_steps:
        action = np.asarray(driver(rng, action, obs), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        append(obs, action, float(reward), float(info["cost"]), False, bool(terminated))
        if (terminated or truncated) and len(rows["rewards"]) < n_steps:
            obs = reset()
            action = np.zeros(action_dim, dtype=np.float32)
    dtypes = {"observations": np.uint8, "actions": np.float32, "rewards": np.float32, "costs": np.float32}
    return {k: np.asarray(v, dtype=dtypes.get(k, bool)) for k, v in rows.items()}
