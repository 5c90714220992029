"""``sb3_latent_safe.record``: the model driver carries a latent agent's state; a blank debug view is reported."""

import importlib.util
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from helpers import SMALL_FRAMES, tiny_latent

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe import LatentSWPPO
from sb3_latent_safe.record import ModelDriver, record_episode

#: the two GIF tests write videos with imageio; the model-driver test does not need it
needs_imageio = pytest.mark.skipif(
    importlib.util.find_spec("imageio") is None, reason="record writes videos with imageio (pip install -e '.[video]')"
)


class PaintedEnv(gym.Env):
    """Frames of 8 x 8 px; ``render`` gives one colour (``blank``) or a gradient; 5-step episodes."""

    metadata = {"render_modes": ["rgb_array"]}
    observation_space = spaces.Box(0, 255, (8, 8, 3), np.uint8)
    action_space = spaces.Box(-1, 1, (2,), np.float32)

    def __init__(self, blank: bool) -> None:
        self.blank, self.t = blank, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        info = {"cost": 0.0, "termination_reason": "route_completed" if self.t == 5 else None}
        return self.observation_space.sample(), 1.0, self.t == 5, False, info

    def render(self):
        if self.blank:
            return np.zeros((16, 16, 3), np.uint8)
        return np.broadcast_to(np.arange(16, dtype=np.uint8)[:, None, None] * 10, (16, 16, 3)).copy()


def zero_action(obs):
    return np.zeros(2, np.float32)


@needs_imageio
def test_blank_debug_view_warns(tmp_path):
    with pytest.warns(RuntimeWarning, match="debug view .* is blank .*SDL_VIDEODRIVER"):
        summary = record_episode(PaintedEnv(blank=True), zero_action, str(tmp_path / "blank.gif"))
    assert summary["debug_view_blank"] and summary["frames"] == 6


@needs_imageio
def test_drawn_debug_view_does_not_warn(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        summary = record_episode(PaintedEnv(blank=False), zero_action, str(tmp_path / "drawn.gif"))
    assert not summary["debug_view_blank"] and (tmp_path / "drawn.gif").read_bytes()[:3] == b"GIF"


def test_model_driver_carries_the_latent_state():
    env = gym.make("SafeBEV-LaneKeep-v0", config=SMALL_FRAMES)
    model = LatentSWPPO("BEVPolicy", env, seed=0, **tiny_latent())
    driver = ModelDriver(model, env)
    obs, _ = env.reset(seed=0)
    observations = [obs]
    for _ in range(6):
        obs, *_ = env.step(driver(obs))
        observations.append(obs)
    # the same observations through predict with the state carried by hand, and without it
    carried, stateless = [], []
    state, start = None, np.ones((1,), dtype=bool)
    for frame in observations[:6]:
        action, state = model.predict(frame[None], state=state, episode_start=start, deterministic=True)
        start = np.zeros((1,), dtype=bool)
        carried.append(action[0])
        stateless.append(model.predict(frame[None], deterministic=True)[0][0])
    driver.reset()
    replayed = [driver(frame) for frame in observations[:6]]
    np.testing.assert_array_equal(np.array(replayed), np.array(carried))
    assert not np.array_equal(np.array(carried[1:]), np.array(stateless[1:])), "the state changes nothing: weak test"
    env.close()
