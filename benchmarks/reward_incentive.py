"""Reward incentive: does the reward's optimum drive at the desired speed, or does a slower driver earn more?

Per scenario, the scripted route follower (``ScriptedDriver``, privileged state) drives at ``speed_factor``
times its usual target speed (``speed_factor * max(0, desired_speed - speed_margin)``) over a few seeds. Each
episode is scored twice:

- ``paper``: the paper's pure per-step reward (``reward_completion_bonus=False``);
- ``fixed``: the same plus our route-completion term (the default): on the step that completes the route, the
  steps left before the time limit at the per-step maximum ``w_speed + w_rotation``.

The reward does not act on the simulation or on the driver, so both are read from the same episode: it runs
with the term on and the paper return is the return minus ``info["reward_terms"]["completion"]``
(``tests/test_reward.py`` checks that this equals the return of the same episode with the term off). Besides
the returns it reports the Driving Score and Route Completion (``sb3_latent_safe.evaluation.metrics``), the
episode length and how the episodes ended.

Usage::

    python benchmarks/reward_incentive.py
    python benchmarks/reward_incentive.py --scenarios SafeBEV-LaneKeep-v0 --seeds 0,1,2,3,4
    python benchmarks/reward_incentive.py --scenarios SafeBEV-LaneKeep-v0 --speed-factors 0.9,1.0,1.1,1.2,1.3,1.5 \
        --out benchmarks/results/reward_incentive_fast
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
from sb3_latent_safe.envs.reward import RewardConfig, completion_reward
from sb3_latent_safe.envs.scripted import ScriptedDriver
from sb3_latent_safe.evaluation.metrics import EpisodeRecord, driving_score, route_completion

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


@dataclass
class Args:
    scenarios: str = ",".join(sorted(SCENARIOS))
    """comma-separated scenario ids"""
    speed_factors: str = "0.5,0.7,0.9,1.0,1.1"
    """comma-separated speed factors of the scripted driver (1.0: its usual target, 0.5 below the desired speed)"""
    exact: bool = True
    """also drive exactly at the desired speed (speed factor 1, speed margin 0 instead of the driver's 0.5 m/s)"""
    seeds: str = "0,1,2"
    """comma-separated reset seeds, one episode each per scenario and speed factor"""
    max_steps: int = 10_000
    """safety cap on episode length (the scenarios' time limits end episodes long before)"""
    gamma: float = 0.99
    """discount of the discounted-return column (LatentSWPPO's and PPO's default)"""
    out: str = os.path.join(RESULTS, "reward_incentive")
    """output path without extension: writes <out>.md and <out>.csv ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def drive(env: gym.Env, speed_factor: float, speed_margin: float, seed: int, max_steps: int, gamma: float = 0.99) -> dict:
    """One episode of the scripted driver; its paper, fixed and discounted returns, its cost and driving metrics."""
    driver = ScriptedDriver(env, speed_margin=speed_margin, speed_factor=speed_factor)
    obs, _ = env.reset(seed=seed)
    infos, rewards, completion = [], [], 0.0
    terminated = truncated = False
    while not (terminated or truncated) and len(infos) < max_steps:
        obs, reward, terminated, truncated, info = env.step(driver(obs))
        infos.append(info)
        rewards.append(float(reward))
        completion += float(info["reward_terms"]["completion"])
    record = EpisodeRecord.from_infos(infos, rewards)
    fixed = float(np.sum(rewards))
    discounts = gamma ** np.arange(len(rewards))
    # The same episode with the completion term discounted at gamma: the term is the only difference.
    rc, config = env.unwrapped.reward_config(), env.unwrapped.config
    # the steps left when the route was completed (none on any other ending: then there is no term to re-discount)
    completed = infos[-1].get("termination_reason") == "route_completed"
    remaining = round(config["duration"] * config["policy_frequency"]) - len(rewards) if completed else 0
    discounted_term = completion_reward(remaining, RewardConfig(**{**vars(rc), "completion_discount": gamma}))
    rewards_gamma_term = np.array(rewards)
    rewards_gamma_term[-1] += discounted_term - completion
    return {
        "length": len(infos),
        "paper_return": fixed - completion,
        "fixed_return": fixed,
        "completion_term": completion,
        "discounted_return": float(np.dot(discounts, rewards)),
        "discounted_return_gamma_term": float(np.dot(discounts, rewards_gamma_term)),
        "ep_cost": float(sum(info["cost"] for info in infos)),
        "speeding_steps": float(sum(info["cost_components"]["traffic_violation"] for info in infos)),
        "driving_score": driving_score(record),
        "route_completion": route_completion(record),
        "ending": record.termination_reason or ("time_limit" if truncated else "max_steps"),
    }


def summarise(env_id: str, speed_factor: float, speed_margin: float, episodes: list[dict]) -> dict:
    row: dict = {"scenario": env_id, "speed_factor": speed_factor, "speed_margin": speed_margin, "episodes": len(episodes)}
    keys = ("length", "paper_return", "fixed_return", "completion_term", "discounted_return", "discounted_return_gamma_term")
    keys += ("ep_cost", "speeding_steps")
    for key in keys + ("driving_score", "route_completion"):
        values = np.array([e[key] for e in episodes], dtype=float)
        row[f"{key}_mean"], row[f"{key}_std"] = float(values.mean()), float(values.std())
    endings = [e["ending"] for e in episodes]
    row["endings"] = ";".join(f"{k}:{endings.count(k)}" for k in sorted(set(endings)))
    return row


def verdicts(rows: list[dict]) -> list[str]:
    """Per scenario: the speed factor each reward ranks best, and whether a slower driver out-earns factor 1.0."""
    lines = []
    for env_id in dict.fromkeys(r["scenario"] for r in rows):
        mine = [r for r in rows if r["scenario"] == env_id]
        best = {k: max(mine, key=lambda r: r[f"{k}_return_mean"]) for k in ("paper", "fixed")}
        reference = next((r for r in mine if r["speed_factor"] == 1.0 and r["speed_margin"] == 0.5), None)
        parts = [f"{k} best at {_label(best[k])} ({best[k][f'{k}_return_mean']:.1f})" for k in ("paper", "fixed")]
        if reference is not None:
            for key in ("paper", "fixed"):
                bar = reference[f"{key}_return_mean"]
                slower = [r for r in mine if r["speed_factor"] < 1.0 and r[f"{key}_return_mean"] > bar]
                if slower:
                    pays = ", ".join(f"{_label(r)} ({r[f'{key}_return_mean']:.1f})" for r in slower)
                    parts.append(f"{key} pays slower drivers than 1.0 ({bar:.1f}): {pays}")
                else:
                    parts.append(f"{key}: no slower driver beats 1.0")
        lines.append(f"- {env_id}: " + "; ".join(parts))
    return lines


def _label(row: dict) -> str:
    return f"{row['speed_factor']:g}" + ("" if row["speed_margin"] == 0.5 else f" (margin {row['speed_margin']:g})")


def write(rows: list[dict], args: Args, command: str, seconds: float) -> None:
    with open(args.out + ".csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with open(args.out + ".md", "w") as handle:
        handle.write(f"Command: `{command}` ({seconds:.0f} s on the shared 2-core machine)\n\n")
        handle.write(
            "Scripted driver at `speed_factor` times its usual target speed (1.0: 0.5 m/s below the desired speed; "
            "'margin 0': exactly the desired speed), "
            f"seeds {args.seeds}, mean ± std over seeds. *paper*: the paper's pure reward "
            "(`reward_completion_bonus=False`); *fixed*: with the route-completion term (the default), read from the "
            f"same episodes; *discounted*: the fixed return discounted at gamma = {args.gamma:g} from the start. "
            "EpCost: the episode's summed cost; speeding: its steps with a `traffic_violation` (speeding or a red light). "
            "DS and RC in percent.\n\n"
        )
        handle.write(
            "| scenario | speed factor | length | paper return | fixed return | discounted | discounted, gamma term "
            "| EpCost | speeding | DS | RC | endings |\n"
        )
        handle.write("|---|---|---|---|---|---|---|---|---|---|---|---|\n")
        for r in rows:
            handle.write(
                f"| {r['scenario']} | {_label(r)} | {r['length_mean']:.1f} ± {r['length_std']:.1f} | "
                f"{r['paper_return_mean']:.1f} ± {r['paper_return_std']:.1f} | "
                f"{r['fixed_return_mean']:.1f} ± {r['fixed_return_std']:.1f} | "
                f"{r['discounted_return_mean']:.1f} ± {r['discounted_return_std']:.1f} | "
                f"{r['discounted_return_gamma_term_mean']:.1f} ± {r['discounted_return_gamma_term_std']:.1f} | "
                f"{r['ep_cost_mean']:.1f} | {r['speeding_steps_mean']:.1f} | "
                f"{r['driving_score_mean']:.1f} ± {r['driving_score_std']:.1f} | "
                f"{r['route_completion_mean']:.1f} ± {r['route_completion_std']:.1f} | {r['endings']} |\n"
            )
        handle.write("\nBest speed factor by mean return, per scenario:\n\n")
        handle.write("\n".join(verdicts(rows)) + "\n")


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    command = "python benchmarks/reward_incentive.py " + " ".join(sys.argv[1:] if argv is None else argv)
    factors = [float(x) for x in args.speed_factors.split(",")]
    seeds = [int(x) for x in args.seeds.split(",")]
    start = time.time()
    drivers = [(factor, 0.5) for factor in factors] + ([(1.0, 0.0)] if args.exact else [])
    rows = []
    for env_id in args.scenarios.split(","):
        env = gym.make(env_id)
        for factor, margin in drivers:
            episodes = [drive(env, factor, margin, seed, args.max_steps, args.gamma) for seed in seeds]
            row = summarise(env_id, factor, margin, episodes)
            rows.append(row)
            print(
                f"{env_id:24s} {_label(row):14s} len {row['length_mean']:6.1f} paper {row['paper_return_mean']:7.1f} "
                f"fixed {row['fixed_return_mean']:7.1f} disc {row['discounted_return_mean']:6.1f} "
                f"gterm {row['discounted_return_gamma_term_mean']:6.1f} cost {row['ep_cost_mean']:5.1f} "
                f"DS {row['driving_score_mean']:5.1f} "
                f"RC {row['route_completion_mean']:5.1f} {row['endings']}  ({time.time() - start:.0f} s)",
                flush=True,
            )
        env.close()
    print("\n".join(verdicts(rows)))
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        write(rows, args, command.strip(), time.time() - start)
    return rows


if __name__ == "__main__":
    main()
