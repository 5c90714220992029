"""Save a tiny SWPPO with the code of d8cb456, when its reward-penalty weight was still called ``barrier_coef``.

Run from a worktree of d8cb456 (see README.md beside this file); argument: the output path without its extension.
The weight is 3.0, not the default 10.0, so a test can tell a carried-over value from a default one.
"""

import sys

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

import sb3_latent_safe
from sb3_latent_safe import SWPPO


class VectorEnv(gym.Env):
    """Three-number observations, two-number actions, cost 0: only the spaces matter (the model never steps)."""

    observation_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, dtype=np.float32), {}

    def step(self, action):
        return np.zeros(3, dtype=np.float32), 0.0, False, False, {"cost": 0.0}


def main(out: str) -> None:
    th.set_num_threads(1)
    print(f"saving with {sb3_latent_safe.__file__}")
    model = SWPPO(
        "MlpPolicy",
        VectorEnv(),
        seed=0,
        n_steps=16,
        batch_size=16,
        barrier_coef=3.0,
        policy_kwargs=dict(net_arch=[8], barrier_kwargs=dict(net_arch=[8])),
        device="cpu",
    )
    model.save(out + ".zip")


if __name__ == "__main__":
    main(sys.argv[1])
