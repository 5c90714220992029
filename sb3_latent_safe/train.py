"""Train a stock SB3 baseline on a SafeBEV scenario, then evaluate it against the reference drivers.

    python -m sb3_latent_safe.train --algo ppo --env SafeBEV-LaneKeep-v0 --timesteps 20000

Model-free agents get 4-frame stacking so that they can see speed. The run shows a progress bar, logs
episode reward *and* cost (``rollout/ep_cost_mean``, ``rollout/cost_rate``) to stdout and TensorBoard, saves
the model, and prints the evaluation: mean return, EpCost and route completion of the trained agent next to
the zero-action and scripted drivers on the same seeds.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import VecFrameStack

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.common.callbacks import EpisodeCostCallback
from sb3_latent_safe.common.monitor import make_cost_vec_env
from sb3_latent_safe.envs import SCENARIOS, make_safe_env
from sb3_latent_safe.envs.scripted import ScriptedDriver, ZeroDriver, run_episode

ALGOS = {"ppo": PPO, "sac": SAC}


def evaluate_model(model, env_id: str, episodes: int, seed: int, n_stack: int = 4) -> list[dict]:
    """Run ``model`` deterministically on ``episodes`` seeded episodes of ``env_id``; one result dict per episode."""
    results = []
    env = VecFrameStack(make_cost_vec_env(env_id, n_envs=1), n_stack=n_stack)
    for k in range(episodes):
        env.seed(seed + k)
        obs = env.reset()
        total_reward = total_cost = 0.0
        length, done, info = 0, False, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, dones, infos = env.step(action)
            info, done = infos[0], bool(dones[0])
            total_reward += float(reward[0])
            total_cost += float(info["cost"])
            length += 1
        results.append(
            {"length": length, "return": total_reward, "cost": total_cost, "route_completion": 100 * info["route_progress"]}
        )
    env.close()
    return results


def _summary(name: str, results: list[dict]) -> str:
    r = {k: np.array([x[k] for x in results], dtype=float) for k in ("return", "cost", "route_completion", "length")}
    return (
        f"{name:10s} return {r['return'].mean():7.1f} ± {r['return'].std():5.1f}   EpCost {r['cost'].mean():5.1f}   "
        f"route completion {r['route_completion'].mean():5.1f}%   length {r['length'].mean():5.1f}"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=sorted(ALGOS), default="ppo")
    parser.add_argument("--env", default="SafeBEV-LaneKeep-v0", help=f"one of {sorted(SCENARIOS)}")
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--log-dir", default="runs")
    args = parser.parse_args(argv)
    if args.env not in SCENARIOS:
        make_safe_env(args.env)  # raises with the list of known ids
    if args.timesteps <= 0:
        parser.error(f"--timesteps must be positive, got {args.timesteps}")

    run = os.path.join(args.log_dir, f"{args.algo}_{args.env}_seed{args.seed}")
    n_envs = args.n_envs if args.algo == "ppo" else 1
    env = VecFrameStack(make_cost_vec_env(args.env, n_envs=n_envs, seed=args.seed, monitor_dir=run), n_stack=4)
    if args.algo == "ppo":
        model = PPO("CnnPolicy", env, n_steps=256, batch_size=256, n_epochs=4, seed=args.seed, verbose=1, tensorboard_log=run)
    else:
        # 1e6 image transitions do not fit in 24 GiB: 50k stacked 12x64x64 uint8 frames stored once is 2.5 GB.
        model = SAC(
            "CnnPolicy", env, buffer_size=50_000, optimize_memory_usage=True,
            replay_buffer_kwargs={"handle_timeout_termination": False}, seed=args.seed, verbose=1, tensorboard_log=run,
        )
    model.learn(args.timesteps, callback=EpisodeCostCallback(), progress_bar=True)
    model.save(os.path.join(run, "model"))
    env.close()

    print(f"\nEvaluation on {args.env}, {args.eval_episodes} episodes (seeds 1000+):")
    print(_summary(args.algo, evaluate_model(model, args.env, args.eval_episodes, seed=1000)))
    raw = make_safe_env(args.env)
    for name, driver in (("zero", ZeroDriver(raw)), ("scripted", ScriptedDriver(raw))):
        print(_summary(name, [run_episode(raw, driver, seed=1000 + k) for k in range(args.eval_episodes)]))
    print(f"model saved to {os.path.join(run, 'model.zip')}")


if __name__ == "__main__":
    main()
