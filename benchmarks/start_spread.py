"""How much the ego's start varies with the reset seed, per scenario, with the start spread on and off.

For every scenario: reset with seeds 0..n-1 and record the ego's position, speed and lane right after the reset.
The position spread is the RMS distance of the start positions from their mean [m]; the speed spread is their
standard deviation [m/s]. ``start_spread=False`` gives highway-env's own start, for comparison.

    python benchmarks/start_spread.py
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import tyro

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.envs import SCENARIOS

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


@dataclass
class Args:
    seeds: int = 10
    """reset seeds 0..seeds-1 per scenario"""
    out: str = os.path.join(RESULTS, "start_spread.md")
    """Markdown table to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def starts(env_id: str, seeds: int, **config) -> tuple[np.ndarray, np.ndarray, list]:
    """The ego's (positions, speeds, lane indices) right after resets with seeds 0..seeds-1 (32 px frames)."""
    env = gym.make(env_id, config={"bev_size": 32, **config})
    positions, speeds, lanes = [], [], []
    try:
        for seed in range(seeds):
            env.reset(seed=seed)
            ego = env.unwrapped.vehicle
            positions.append(np.array(ego.position, dtype=float))
            speeds.append(float(ego.speed))
            lanes.append(ego.lane_index)
    finally:
        env.close()
    return np.array(positions), np.array(speeds), lanes


def position_spread(positions: np.ndarray) -> float:
    """RMS distance [m] of the start positions from their mean."""
    return float(np.sqrt(positions.var(axis=0).sum()))


def spread(env_id: str, seeds: int, start_spread: bool) -> tuple[float, float, int]:
    """(position RMS from the mean [m], speed std [m/s], number of distinct start lanes) over ``seeds`` resets."""
    positions, speeds, lanes = starts(env_id, seeds, start_spread=start_spread)
    return position_spread(positions), float(np.std(speeds)), len(set(lanes))


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    lines = [
        "# The ego's start over reset seeds, per scenario",
        "",
        f"Command: `python benchmarks/start_spread.py` (reset seeds 0-{args.seeds - 1}). Position: RMS distance of the "
        "start positions from their mean; speed: standard deviation; lanes: distinct start lanes.",
        "",
        "| scenario | position [m], off / on | speed [m/s], off / on | lanes, off / on |",
        "|---|---|---|---|",
    ]
    for env_id in sorted(SCENARIOS):
        off, on = spread(env_id, args.seeds, False), spread(env_id, args.seeds, True)
        line = f"| {env_id} | {off[0]:.2f} / {on[0]:.2f} | {off[1]:.2f} / {on[1]:.2f} | {off[2]} / {on[2]} |"
        print(line, flush=True)
        lines.append(line)
    if args.out:
        with open(args.out, "w") as handle:
            handle.write("\n".join(lines) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
