"""cProfile of ``env.step`` per scenario, with the zero-action and the scripted driver: where a step's time goes.

Usage::

    python benchmarks/env_step_profile.py --steps 300 --top 12
"""

from __future__ import annotations

import cProfile
import io
import pstats
import time
from dataclasses import dataclass

import gymnasium as gym
import tyro

import sb3_latent_safe  # noqa: F401
from sb3_latent_safe.envs import SCENARIOS
from sb3_latent_safe.envs.scripted import ScriptedDriver, ZeroDriver

DRIVERS = {"zero": ZeroDriver, "scripted": ScriptedDriver}


@dataclass
class Args:
    steps: int = 300
    """env steps profiled per scenario and driver"""
    seed: int = 0
    """reset seed (episode k: seed + 1000 k)"""
    top: int = 12
    """functions listed per profile"""
    scenarios: str = ",".join(sorted(SCENARIOS))
    """comma-separated scenario ids"""
    drivers: str = "zero,scripted"
    """comma-separated drivers (zero, scripted)"""
    sort: str = "tottime"
    """pstats sort key"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def profile(env_id: str, driver: str, steps: int, seed: int) -> tuple[float, pstats.Stats]:
    env = gym.make(env_id)
    drive = DRIVERS[driver](env)
    obs, _ = env.reset(seed=seed)
    profiler = cProfile.Profile()
    episode, elapsed = 0, 0.0
    for _ in range(steps):
        action = drive(obs)
        start = time.perf_counter()
        profiler.enable()
        obs, _, terminated, truncated, _ = env.step(action)
        profiler.disable()
        elapsed += time.perf_counter() - start
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + 1000 * episode)
    env.close()
    return elapsed, pstats.Stats(profiler)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    for env_id in args.scenarios.split(","):
        for driver in args.drivers.split(","):
            elapsed, stats = profile(env_id, driver, args.steps, args.seed)
            out = io.StringIO()
            stats.stream = out
            stats.sort_stats(args.sort).print_stats(args.top)
            body = out.getvalue()
            body = body[body.find("   ncalls") :]
            head = f"### {env_id}, {driver} driver: {1e3 * elapsed / args.steps:.2f} ms/step under cProfile"
            print(f"{head}\n{body}", flush=True)


if __name__ == "__main__":
    main()
