"""Save a tiny LatentSWPPO with the code of d8cb456 (before action_dist) and its deterministic actions on fixed frames.

Run from a worktree of d8cb456 (see README.md beside this file); argument: the output path without its extension.
"""

import sys

import numpy as np
import torch as th

import sb3_latent_safe
from sb3_latent_safe import LatentSWPPO
from sb3_latent_safe.common.monitor import make_cost_vec_env

TINY_WM = dict(
    encoder_channels=(8, 16, 32), kernel_size=3, belief_size=32, state_size=8, rssm_hidden_size=32, head_hidden_size=32
)


def main(out: str) -> None:
    th.set_num_threads(1)
    print(f"saving with {sb3_latent_safe.__file__}")
    env = make_cost_vec_env("SafeBEV-LaneKeep-v0", n_envs=1, seed=0, env_kwargs=dict(config={"bev_size": 32}))
    model = LatentSWPPO(
        "BEVPolicy",
        env,
        seed=0,
        n_steps=64,
        batch_size=64,
        n_epochs=1,
        imagination_horizon=4,
        collect_interval=2,
        sequence_batch_size=4,
        chunk_length=8,
        seed_steps=64,
        seed_episodes=0,
        buffer_size=2000,
        world_model_kwargs={**TINY_WM, "head_layers": 1},
        policy_kwargs=dict(net_arch=[32]),
        barrier_kwargs=dict(net_arch=[32]),
        device="cpu",
    )
    model.learn(192)
    model.save(out + ".zip")
    frames = np.random.default_rng(0).integers(0, 256, size=(5, 3, 32, 32), dtype=np.uint8)
    state, actions = None, []
    for frame in frames:
        action, state = model.predict(frame[None], state=state, deterministic=True)
        actions.append(action[0])
    np.savez(out + "_actions.npz", frames=frames, actions=np.array(actions))


if __name__ == "__main__":
    main(sys.argv[1])
