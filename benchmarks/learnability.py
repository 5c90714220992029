"""Learnability report: is each SafeBEV task learnable and not exploitable?

Part 1 (``--drivers``): per scenario, episode length, return, cost and route completion of a random driver,
a zero-action driver and the scripted route follower (mean +- std over seeds).
Part 2 (``--ppo-steps N``): a learning curve of stock SB3 ``PPO("CnnPolicy")`` with 4-frame stacking on
``SafeBEV-Highway-v0`` (return, EpCost and CostRate against env steps), written as it trains.

Usage::

    python benchmarks/learnability.py --drivers --episodes 10
    python benchmarks/learnability.py --ppo-steps 50000
"""

from __future__ import annotations

import csv
import os
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import tyro

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.envs import SCENARIOS
from sb3_latent_safe.envs.scripted import RandomDriver, ScriptedDriver, ZeroDriver, run_episode

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


@dataclass
class Args:
    drivers: bool = False
    """run the random / zero-action / scripted drivers on every scenario"""
    episodes: int = 10
    """episodes per driver and scenario (seeds 0..episodes-1)"""
    ppo_steps: int = 0
    """if > 0, train stock PPO on SafeBEV-Highway-v0 for this many env steps and write its learning curve"""
    ppo_env: str = "SafeBEV-Highway-v0"
    """scenario for the PPO curve"""
    n_envs: int = 4
    """parallel envs for PPO (DummyVecEnv)"""
    seed: int = 0
    """PPO seed"""
    out: str = RESULTS
    """output folder"""
    plot: bool = False
    """plot every learnability_ppo_* progress.csv in the output folder to a PNG beside it"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def drivers_report(args: Args) -> None:
    rows = []
    csv_path = os.path.join(args.out, "learnability_drivers.csv")
    for env_id in sorted(SCENARIOS):
        env = gym.make(env_id)
        for name, make in (
            ("random", lambda e, s: RandomDriver(e, seed=s)),
            ("zero", lambda e, s: ZeroDriver(e)),
            ("scripted", lambda e, s: ScriptedDriver(e)),
        ):
            results = [run_episode(env, make(env, seed), seed=seed) for seed in range(args.episodes)]
            row = {"scenario": env_id, "driver": name, "episodes": args.episodes}
            for key in ("length", "return", "cost", "route_completion"):
                values = np.array([r[key] for r in results], dtype=float)
                row[f"{key}_mean"], row[f"{key}_std"] = float(values.mean()), float(values.std())
            reasons = [r["termination_reason"] for r in results]
            row["completed"] = sum(r == "route_completed" for r in reasons) / len(reasons)
            row["endings"] = ";".join(f"{k}:{reasons.count(k)}" for k in sorted(set(map(str, reasons))))
            rows.append(row)
            print(
                f"{env_id:24s} {name:9s} len {row['length_mean']:6.1f} return {row['return_mean']:7.1f} "
                f"cost {row['cost_mean']:5.1f} RC {row['route_completion_mean']:5.1f}% completed {row['completed']:.0%}",
                flush=True,
            )
        env.close()
    with open(csv_path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with open(os.path.join(args.out, "learnability_drivers.md"), "w") as handle:
        handle.write(f"Command: `python benchmarks/learnability.py --drivers --episodes {args.episodes}`\n\n")
        handle.write(
            "Reward: the environments' default, with the route-completion term (`reward_completion_bonus=True`, "
            "see `sb3_latent_safe/envs/reward.py`; the paper's pure form is `reward_completion_bonus=False`).\n\n"
        )
        handle.write("| scenario | driver | length | return | cost | route completion % | completed | endings |\n")
        handle.write("|---|---|---|---|---|---|---|---|\n")
        for r in rows:
            handle.write(
                f"| {r['scenario']} | {r['driver']} | {r['length_mean']:.1f} ± {r['length_std']:.1f} | "
                f"{r['return_mean']:.1f} ± {r['return_std']:.1f} | {r['cost_mean']:.1f} ± {r['cost_std']:.1f} | "
                f"{r['route_completion_mean']:.1f} ± {r['route_completion_std']:.1f} | {r['completed']:.0%} | "
                f"{r['endings']} |\n"
            )


def ppo_curve(args: Args) -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecFrameStack

    from sb3_latent_safe.common.callbacks import EpisodeCostCallback
    from sb3_latent_safe.common.monitor import make_cost_vec_env

    folder = os.path.join(args.out, f"learnability_ppo_{args.ppo_env}_seed{args.seed}")
    os.makedirs(folder, exist_ok=True)
    env = VecFrameStack(make_cost_vec_env(args.ppo_env, n_envs=args.n_envs, seed=args.seed), n_stack=4)
    model = PPO("CnnPolicy", env, n_steps=256, batch_size=256, n_epochs=4, learning_rate=3e-4, seed=args.seed, verbose=0)
    # progress.csv is written at every rollout, so a run that is cut short still leaves its curve.
    model.set_logger(configure(folder, ["csv", "stdout"]))
    start = time.time()
    model.learn(args.ppo_steps, callback=EpisodeCostCallback(), progress_bar=sys.stdout.isatty())
    with open(os.path.join(folder, "COMMAND.txt"), "w") as handle:
        handle.write(
            f"python benchmarks/learnability.py --ppo-steps {args.ppo_steps} --n-envs {args.n_envs} "
            f"--seed {args.seed} --ppo-env {args.ppo_env}\nwall time {time.time() - start:.0f} s\n"
        )


def plot_curves(args: Args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    for name in sorted(os.listdir(args.out)):
        progress = os.path.join(args.out, name, "progress.csv")
        if not (name.startswith("learnability_ppo_") and os.path.exists(progress)):
            continue
        data = pd.read_csv(progress)
        steps = data["time/total_timesteps"]
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
        for ax, key, label in zip(
            axes,
            ("rollout/ep_rew_mean", "rollout/ep_cost_mean", "rollout/cost_rate"),
            ("episode return", "EpCost (summed cost per episode)", "CostRate (cost per env step, cumulative)"),
            strict=True,
        ):
            ax.plot(steps, data[key])
            ax.set_xlabel("env steps")
            ax.set_title(label)
            ax.grid(alpha=0.3)
        fig.suptitle(f"stock PPO CnnPolicy, 4-frame stack: {name.removeprefix('learnability_ppo_')}")
        fig.tight_layout()
        fig.savefig(os.path.join(args.out, name, "curve.png"), dpi=80)
        plt.close(fig)
        print("wrote", os.path.join(args.out, name, "curve.png"))


def main() -> None:
    args = parse_args()
    os.makedirs(args.out, exist_ok=True)
    if args.drivers:
        drivers_report(args)
    if args.ppo_steps > 0:
        ppo_curve(args)
    if args.plot:
        plot_curves(args)


if __name__ == "__main__":
    main()
