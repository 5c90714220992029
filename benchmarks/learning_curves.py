"""Learning curves of LatentSWPPO, LatentPPO and stock SB3 PPO on the same env-step budget and seeds.

Every ``log_every`` env steps of training, one CSV row per (algo, seed)::

    algo,env,seed,env_steps,wall_time_s,ep_return_mean,ep_cost_mean,cost_rate

``ep_return_mean`` / ``ep_cost_mean``: mean return / summed cost of the training episodes that ended since the
previous row (empty when none ended); ``cost_rate``: all cost / all env steps since the run started (CostRate,
seed-phase steps included). Stock PPO is ``PPO("CnnPolicy")`` on 4 stacked frames (a single frame shows no
speed; the latent agents integrate history in their belief instead).

Rows are appended and flushed as training goes. The script is resumable: a run whose rows already reach the
budget is skipped, and an unfinished one is restarted from scratch (its partial rows are dropped). A PNG of the
three metrics against env steps (mean over seeds) is rewritten after every run.

Usage::

    python benchmarks/learning_curves.py --env-id SafeBEV-Highway-v0 --total-env-steps 20000 --seeds 0 1
"""

from __future__ import annotations

import argparse
import csv
import os
import time
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecFrameStack

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe import LatentPPO, LatentSWPPO
from sb3_latent_safe.common.monitor import make_cost_vec_env, step_cost

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
COLUMNS = ("algo", "env", "seed", "env_steps", "wall_time_s", "ep_return_mean", "ep_cost_mean", "cost_rate")
ALGOS = ("latent_swppo", "latent_ppo", "ppo")


@dataclass
class Args:
    env_id: str = "SafeBEV-Highway-v0"
    """gymnasium id of the scenario"""
    algos: list[str] = field(default_factory=lambda: list(ALGOS))
    """algorithms to run, among latent_swppo, latent_ppo and ppo (stock SB3 PPO, CnnPolicy, 4 stacked frames)"""
    seeds: list[int] = field(default_factory=lambda: [0])
    """seeds; every algorithm runs on each"""
    total_env_steps: int = 20_000
    """env-step budget of every run (the same for all algorithms)"""
    log_every: int = 500
    """env steps between two CSV rows"""
    n_envs: int = 1
    """parallel envs (DummyVecEnv) of every algorithm"""
    bev_size: int = 64
    """BEV frame size in pixels (the env's ``bev_size``)"""
    threads: int = 1
    """torch intra-op threads"""
    latent_kwargs: dict[str, Any] = field(
        default_factory=lambda: dict(
            n_steps=100,
            collect_interval=20,
            sequence_batch_size=16,
            chunk_length=16,
            imagination_horizon=15,
            batch_size=960,
            n_epochs=1,
            learning_rate=1e-4,
            ent_coef=0.0,
            seed_steps=1000,
            seed_episodes=0,
            buffer_size=50_000,
            world_model_kwargs=dict(
                encoder_channels=(16, 32, 64, 128),
                kernel_size=3,
                belief_size=64,
                state_size=16,
                rssm_hidden_size=64,
                head_hidden_size=64,
                head_layers=2,
                learning_rate=1e-3,
                cost_pos_weight=10.0,
            ),
            policy_kwargs=dict(net_arch=[64, 64]),
            barrier_kwargs=dict(net_arch=[64, 64]),
        )
    )
    """keyword arguments of LatentSWPPO and LatentPPO (a CPU-sized configuration)"""
    ppo_kwargs: dict[str, Any] = field(default_factory=lambda: dict(n_steps=256, batch_size=64, n_epochs=4))
    """keyword arguments of stock PPO"""
    out: str = os.path.join(RESULTS, "learning_curves")
    """output folder: learning_curves.csv and learning_curves.png"""


def parse_args(argv: list[str] | None = None) -> Args:
    import json

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = Args()
    for f in fields(Args):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        if isinstance(default, list):
            parser.add_argument(flag, nargs="+", type=type(default[0]), default=default)
        elif isinstance(default, dict):
            parser.add_argument(flag, type=json.loads, default=default, help="JSON, merged into the default")
        else:
            parser.add_argument(flag, type=type(default), default=default)
    values = vars(parser.parse_args(argv))
    for f in fields(Args):
        if isinstance(getattr(defaults, f.name), dict) and values[f.name] is not getattr(defaults, f.name):
            values[f.name] = {**getattr(defaults, f.name), **values[f.name]}
    unknown = set(values["algos"]) - set(ALGOS)
    if unknown:
        parser.error(f"--algos: unknown {sorted(unknown)}; choose among {list(ALGOS)}")
    return Args(**values)


class CurveLogger(BaseCallback):
    """Append a CSV row every ``log_every`` env steps (see the module docstring)."""

    def __init__(self, writer: csv.DictWriter, file, algo: str, env_id: str, seed: int, log_every: int):
        super().__init__()
        self.writer, self.file = writer, file
        self.algo, self.env_id, self.seed, self.log_every = algo, env_id, seed, log_every
        self.returns: list[float] = []
        self.costs: list[float] = []
        self.total_cost = 0.0
        self.next_row = log_every
        self.start = time.time()

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.total_cost += step_cost(info, "error", f"{self.algo} seed {self.seed}")
            if "episode" in info:
                self.returns.append(float(info["episode"]["r"]))
                self.costs.append(float(info["episode"]["c"]))
        if self.num_timesteps >= self.next_row:
            self.write()
            self.next_row += self.log_every
        return True

    def write(self) -> None:
        self.writer.writerow(
            dict(
                algo=self.algo,
                env=self.env_id,
                seed=self.seed,
                env_steps=self.num_timesteps,
                wall_time_s=round(time.time() - self.start, 1),
                ep_return_mean=round(float(np.mean(self.returns)), 4) if self.returns else "",
                ep_cost_mean=round(float(np.mean(self.costs)), 4) if self.costs else "",
                cost_rate=round(self.total_cost / max(self.num_timesteps, 1), 5),
            )
        )
        self.file.flush()
        self.returns, self.costs = [], []


def make_model(algo: str, args: Args, seed: int):
    config = {"bev_size": args.bev_size}
    env = make_cost_vec_env(args.env_id, n_envs=args.n_envs, seed=seed, env_kwargs=dict(config=config))
    if algo == "ppo":
        return PPO("CnnPolicy", VecFrameStack(env, n_stack=4), seed=seed, device="cpu", **args.ppo_kwargs)
    cls = LatentSWPPO if algo == "latent_swppo" else LatentPPO
    return cls("BEVPolicy", env, seed=seed, device="cpu", **args.latent_kwargs)


def finished_runs(path: str, args: Args) -> set[tuple[str, int]]:
    """(algo, seed) pairs of ``args.env_id`` whose rows reach the budget; other rows of this env are dropped."""
    if not os.path.exists(path):
        return set()
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    done = {
        (row["algo"], int(row["seed"]))
        for row in rows
        if row["env"] == args.env_id and int(row["env_steps"]) >= args.total_env_steps
    }
    kept = [row for row in rows if row["env"] != args.env_id or (row["algo"], int(row["seed"])) in done]
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, COLUMNS)
        writer.writeheader()
        writer.writerows(kept)
    return done


def plot(path: str, png: str, env_id: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(path, newline="") as file:
        rows = [row for row in csv.DictReader(file) if row["env"] == env_id]
    metrics = (("ep_return_mean", "episode return"), ("ep_cost_mean", "EpCost"), ("cost_rate", "CostRate"))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for algo in sorted({row["algo"] for row in rows}):
        algo_rows = [row for row in rows if row["algo"] == algo]
        steps = sorted({int(row["env_steps"]) for row in algo_rows})
        for ax, (key, label) in zip(axes, metrics, strict=True):
            means = []
            for step in steps:
                values = [float(row[key]) for row in algo_rows if int(row["env_steps"]) == step and row[key] != ""]
                means.append(np.mean(values) if values else np.nan)
            ax.plot(steps, means, marker=".", label=algo)
            ax.set_xlabel("env steps")
            ax.set_ylabel(label)
    seeds = sorted({row["seed"] for row in rows})
    axes[0].legend()
    fig.suptitle(f"{env_id}: training episodes, mean over seeds {', '.join(seeds)}")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "learning_curves.csv")
    done = finished_runs(path, args)
    for seed in args.seeds:
        for algo in args.algos:
            if (algo, seed) in done:
                print(f"{algo} seed {seed}: done, skipped")
                continue
            model = make_model(algo, args, seed)
            with open(path, "a", newline="") as file:
                writer = csv.DictWriter(file, COLUMNS)
                if file.tell() == 0:
                    writer.writeheader()
                logger = CurveLogger(writer, file, algo, args.env_id, seed, args.log_every)
                model.learn(args.total_env_steps, callback=logger)
                if model.num_timesteps > logger.next_row - args.log_every:
                    logger.write()  # the last partial interval
            model.get_env().close()
            print(f"{algo} seed {seed}: {model.num_timesteps} steps in {time.time() - logger.start:.0f}s", flush=True)
            plot(path, os.path.join(args.out, "learning_curves.png"), args.env_id)


if __name__ == "__main__":
    main()
