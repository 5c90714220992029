"""Env throughput: what the BEV, reward, costs and infractions add to highway-env's own simulation step.

For each scenario, on the same seeds and the same action sequence, one run measures:

- ``sim``: the simulation alone: highway-env's ``_simulate`` (IDM/MOBIL traffic, kinematics, collisions) plus
  the traffic that moves the scene (lights, pedestrians, spawning), no observation, no reward, no costs;
- ``full``: our whole ``step`` (simulation + route + reward + costs + infractions + BEV);
- ``render``: the BEV render alone (``observation_type.observe()`` after each step);
- ``grayscale``: highway-env's stock 64x64 ``GrayscaleObservation`` (pygame screenshot) of the same scene.

It prints steps/s and the ratios the design sets targets for: render / sim <= 10%, (full - sim) / sim <= 20%.
Two copies of the scenario run in lockstep (same seed, same actions), one full and one simulation-only, and
the variants are timed step by step interleaved, so machine noise hits them alike.

Usage::

    python benchmarks/env_throughput.py --steps 300
"""

from __future__ import annotations

import os
import platform
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import tyro

import sb3_latent_safe  # noqa: F401
from sb3_latent_safe.envs import SCENARIOS

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


@dataclass
class Args:
    steps: int = 300
    """env steps measured per scenario"""
    seed: int = 0
    """reset seed (episodes are re-seeded with seed+k)"""
    scenarios: str = ",".join(sorted(SCENARIOS))
    """comma-separated scenario ids"""
    grayscale: bool = True
    """also time highway-env's stock 64x64 GrayscaleObservation on the same scene"""
    out: str = os.path.join(RESULTS, "env_throughput.md")
    """markdown output ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def measure(env_id: str, args: Args) -> dict[str, float]:
    from highway_env.envs.common.observation import GrayscaleObservation

    # Two copies of the scenario in lockstep on the same seed and actions: one runs only the simulation.
    env, sim_env = gym.make(env_id), gym.make(env_id)
    u, sim = env.unwrapped, sim_env.unwrapped
    env.reset(seed=args.seed)
    sim_env.reset(seed=args.seed)
    grayscale = None
    if args.grayscale:
        grayscale = GrayscaleObservation(
            u, observation_shape=(64, 64), stack_size=1, weights=[0.2989, 0.5870, 0.1140], scaling=1.75
        )
    rng = np.random.default_rng(args.seed)
    t_sim = t_full = t_render = t_gray = 0.0
    episode = 0
    for _ in range(args.steps):
        action = np.clip(rng.normal(0.0, 0.2, size=2), -1, 1)
        start = time.perf_counter()
        sim._advance_traffic_control(1 / sim.config["policy_frequency"])
        sim._simulate(action)
        sim._after_simulate()  # traffic spawning (intersection), part of the simulation
        sim._remove_old_crashes()
        t_sim += time.perf_counter() - start

        start = time.perf_counter()
        _, _, terminated, truncated, _ = u.step(action)
        t_full += time.perf_counter() - start

        start = time.perf_counter()
        u.observation_type.observe()
        t_render += time.perf_counter() - start

        if grayscale is not None:
            start = time.perf_counter()
            grayscale.observe()
            t_gray += time.perf_counter() - start
        if terminated or truncated:
            episode += 1
            env.reset(seed=args.seed + episode)
            sim_env.reset(seed=args.seed + episode)
    env.close()
    sim_env.close()
    n = args.steps
    return {
        "sim_ms": 1e3 * t_sim / n,
        "full_ms": 1e3 * t_full / n,
        "render_ms": 1e3 * t_render / n,
        "gray_ms": 1e3 * t_gray / n if grayscale is not None else float("nan"),
    }


def main() -> None:
    args = parse_args()
    lines = [
        f"Command: `python benchmarks/env_throughput.py --steps {args.steps}`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {sys.version.split()[0]}",
        "",
        "| scenario | sim steps/s | full steps/s | stock grayscale obs ms | BEV render ms | render / sim "
        "| (full - sim) / sim |",
        "|---|---|---|---|---|---|---|",
    ]
    worst_render, worst_full = 0.0, 0.0
    for env_id in args.scenarios.split(","):
        m = measure(env_id, args)
        render_ratio = m["render_ms"] / m["sim_ms"]
        overhead = (m["full_ms"] - m["sim_ms"]) / m["sim_ms"]
        worst_render, worst_full = max(worst_render, render_ratio), max(worst_full, overhead)
        line = (
            f"| {env_id} | {1e3 / m['sim_ms']:.0f} | {1e3 / m['full_ms']:.0f} | {m['gray_ms']:.2f} | {m['render_ms']:.3f} | "
            f"{render_ratio:.1%} | {overhead:.1%} |"
        )
        print(line, flush=True)
        lines.append(line)
    verdict = (
        f"\nWorst render / sim: {worst_render:.1%} (target <= 10%); worst (full - sim) / sim: {worst_full:.1%} "
        f"(target <= 20%). The full step includes one BEV render, so render is counted in both columns."
    )
    print(verdict)
    lines.append(verdict)
    if args.out:
        with open(args.out, "w") as handle:
            handle.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
