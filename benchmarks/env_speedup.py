"""Before / after figures of ``benchmarks/env_throughput.py``: a reference checkout against the current code, per
scenario, interleaved on one machine.

For every scenario and round, ``env_throughput.py --scenarios <id>`` runs once with the reference code on
``PYTHONPATH`` and once with the current code (the order flips every scenario and round, so that load drifts hit
both alike); the table gives the median of the rounds of simulation-only and full steps/s, the wrapper's share
``full - sim`` in ms, and the new / reference ratios. Both runs execute the same ``env_throughput.py`` (this
checkout's), so only the package differs.

Usage::

    git worktree add /tmp/ref <commit>
    python benchmarks/env_speedup.py --reference /tmp/ref --steps 1000 --rounds 1
"""

from __future__ import annotations

import os
import platform
import re
import subprocess
import sys
from dataclasses import dataclass

import tyro

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
ROW = re.compile(r"^\| (\S+) \| (\d+) \| (\d+) \|")


@dataclass
class Args:
    reference: str
    """root of the reference checkout (its sb3_latent_safe is used)"""
    steps: int = 1000
    """env steps measured per scenario and run"""
    rounds: int = 1
    """interleaved rounds per scenario (the table gives their median)"""
    scenarios: str = ""
    """comma-separated scenario ids ('': all)"""
    out: str = os.path.join(RESULTS, "env_speedup.md")
    """markdown output"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def run(package_root: str, env_id: str, steps: int) -> tuple[float, float]:
    """(sim steps/s, full steps/s) of one env_throughput.py run with ``package_root`` first on the path."""
    env = dict(os.environ, PYTHONPATH=package_root)
    command = [sys.executable, os.path.join(HERE, "env_throughput.py"), "--scenarios", env_id, "--steps", str(steps),
               "--no-grayscale", "--out", ""]
    output = subprocess.run(command, env=env, cwd="/tmp", capture_output=True, text=True, check=True).stdout
    for line in output.splitlines():
        match = ROW.match(line)
        if match and match.group(1) == env_id:
            return float(match.group(2)), float(match.group(3))
    raise RuntimeError(f"no result row for {env_id} in:\n{output}")


def median(values: list[float]) -> float:
    ordered = sorted(values)
    mid = len(ordered) // 2
    return ordered[mid] if len(ordered) % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    sys.path.insert(0, ROOT)
    from sb3_latent_safe.envs import SCENARIOS

    scenarios = args.scenarios.split(",") if args.scenarios else sorted(SCENARIOS)
    commit = subprocess.run(["git", "-C", args.reference, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    load = " / ".join(f"{x:.2f}" for x in os.getloadavg())
    lines = [
        "# Env speed-up: reference against current code, env_throughput.py interleaved",
        "",
        f"Command: `python benchmarks/env_speedup.py --reference <worktree of {commit.stdout.strip()}> "
        f"--steps {args.steps} --rounds {args.rounds}`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {sys.version.split()[0]}; "
        f"load average at the start {load} (read single steps/s as noisy on a shared "
        "machine, the ratios of interleaved runs as the result).",
        "",
        "| scenario | sim steps/s ref | sim steps/s new | sim new/ref | full steps/s ref | full steps/s new | full new/ref "
        "| full - sim ms ref | full - sim ms new |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    position = 0
    for env_id in scenarios:
        results: dict[str, list[tuple[float, float]]] = {"ref": [], "new": []}
        for _ in range(args.rounds):
            order = ("ref", "new") if position % 2 == 0 else ("new", "ref")
            position += 1
            for name in order:
                results[name].append(run(args.reference if name == "ref" else ROOT, env_id, args.steps))
        sim = {name: median([r[0] for r in rows]) for name, rows in results.items()}
        full = {name: median([r[1] for r in rows]) for name, rows in results.items()}
        wrapper = {name: 1e3 / full[name] - 1e3 / sim[name] for name in results}
        line = (
            f"| {env_id} | {sim['ref']:.0f} | {sim['new']:.0f} | {sim['new'] / sim['ref']:.2f} | {full['ref']:.0f} | "
            f"{full['new']:.0f} | {full['new'] / full['ref']:.2f} | {wrapper['ref']:.2f} | {wrapper['new']:.2f} |"
        )
        print(line, flush=True)
        lines.append(line)
    lines += ["", f"Load average at the end: {' / '.join(f'{x:.2f}' for x in os.getloadavg())}."]
    if args.out:
        with open(args.out, "w") as handle:
            handle.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
