"""
Evaluation trace of one baseline on LaneKeep during training, the scratch measurement quoted in docs/roach_ppo.md.

Trains with the LaneKeep learning-test settings of tests/test_baselines.py (4 envs seeded 0, 4 stacked 32 px frames)
and, every 2,500 steps, evaluates the deterministic policy for 3 episodes on an env seeded 100::

    python docs/scripts/lanekeep_trace.py roach 10000 seed=1
    python docs/scripts/lanekeep_trace.py roach 10000 seed=1 exploration_window=10
    python docs/scripts/lanekeep_trace.py roach 10000 seed=1 exploration_coef=0.0
    python docs/scripts/lanekeep_trace.py lag 30000 cost_limit=20.0

(arguments after the step count: constructor keywords, ``name=value`` with a Python literal value).

Prints: steps, wall time, evaluation return (mean +- std), mean training-episode return and cost over SB3's window,
and the Lagrange multiplier for PPOLagrangian.
"""

import ast
import sys
import time

import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecFrameStack

from sb3_latent_safe import SWPPO, PPOLagrangian, RoachPPO
from sb3_latent_safe.common.monitor import make_cost_vec_env
from sb3_latent_safe.common.torch_layers import BEVCNN


def lanekeep(n_envs: int, seed: int):
    env = make_cost_vec_env("SafeBEV-LaneKeep-v0", n_envs=n_envs, seed=seed, env_kwargs=dict(config={"bev_size": 32}))
    return VecFrameStack(env, 4)


def main() -> None:
    th.set_num_threads(1)
    algo = {"lag": PPOLagrangian, "roach": RoachPPO, "sw": SWPPO}[sys.argv[1]]
    steps = int(sys.argv[2])
    extra = {name: ast.literal_eval(value) for name, value in (arg.split("=", 1) for arg in sys.argv[3:])}
    kwargs = dict(
        n_steps=128,
        batch_size=128,
        n_epochs=4,
        learning_rate=3e-4,
        ent_coef=0.0,
        policy_kwargs=dict(
            net_arch=[64],
            features_extractor_class=BEVCNN,
            features_extractor_kwargs=dict(features_dim=128, channels=(16, 32, 32)),
        ),
        device="cpu",
        seed=0,
    )
    kwargs.update(extra)
    th.manual_seed(0)
    model = algo("CnnPolicy", lanekeep(4, 0), **kwargs)
    start, done = time.time(), 0
    while done < steps:
        model.learn(2500, reset_num_timesteps=False)
        done += 2500
        mean, std = evaluate_policy(model, lanekeep(1, 100), n_eval_episodes=3, deterministic=True)
        returns = np.mean([ep["r"] for ep in model.ep_info_buffer])
        costs = np.mean([ep["c"] for ep in model.ep_info_buffer])
        print(
            f"{done} steps {time.time() - start:.0f}s eval {mean:.1f}+-{std:.1f} ep_rew {returns:.1f} cost {costs:.1f}",
            getattr(model, "lagrangian", ""),
            flush=True,
        )


if __name__ == "__main__":
    main()
