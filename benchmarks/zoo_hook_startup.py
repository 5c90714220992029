"""What the RL Zoo hook (``sb3_latent_safe_zoo.pth``) costs at Python start-up: ``python -c pass`` in a fresh venv
without the package and in one with a regular install, runs interleaved in a shuffled order.

The target is < 2 ms (the hook's one line puts a finder on ``sys.meta_path`` and imports nothing; that it imports
nothing is tested in ``tests/test_zoo_install.py``, whose ``Venv`` and ``copy_source`` this script uses). A loaded
machine can move one series of medians by more than the hook costs, so the script runs several series and reports
each and their median.

    python benchmarks/zoo_hook_startup.py
"""

from __future__ import annotations

import os
import platform
import random
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "tests"))

from test_zoo_install import Venv, copy_source  # noqa: E402  (the test's fresh-venv helpers)

#: the bar of the hook's start-up cost [ms]
LIMIT_MS = 2.0


@dataclass
class Args:
    runs: int = 30
    """``python -c pass`` runs per interpreter and series"""
    series: int = 3
    """series of interleaved runs"""
    out: str = os.path.join(HERE, "results", "zoo_hook_startup.md")
    """Markdown result to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def median_startup_ms(pythons: list[str], runs: int, seed: int) -> list[float]:
    """Median wall time [ms] of ``python -c pass`` for each interpreter; runs interleaved, shuffled per round."""
    times: list[list[float]] = [[] for _ in pythons]
    order = list(range(len(pythons)))
    rng = random.Random(seed)
    for _ in range(runs):
        rng.shuffle(order)
        for i in order:
            start = time.perf_counter()
            subprocess.run([pythons[i], "-c", "pass"], check=True)
            times[i].append(1000 * (time.perf_counter() - start))
    return [statistics.median(t) for t in times]


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        plain, hooked = Venv(root / "plain"), Venv(root / "hooked")
        hooked.install(copy_source(root / "src"), editable=False)
        load = os.getloadavg()
        rows = []
        for series in range(args.series):
            without, with_hook = median_startup_ms([plain.python, hooked.python], args.runs, seed=series)
            rows.append((without, with_hook, with_hook - without))
            print(f"series {series}: median of {args.runs}: {without:.2f} ms without, {with_hook:.2f} ms with the hook")
    cost = statistics.median(row[2] for row in rows)
    verdict = "within" if cost < LIMIT_MS else "over"
    summary = f"hook cost, median over {args.series} series: {cost:.2f} ms ({verdict} the {LIMIT_MS:g} ms target)"
    print(summary)
    if args.out:
        lines = [
            "# Start-up cost of the RL Zoo hook",
            "",
            f"Command: `python benchmarks/zoo_hook_startup.py --runs {args.runs} --series {args.series}`",
            "",
            f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; load average at "
            f"the start {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}.",
            "",
            "| series | without [ms] | with the hook [ms] | difference [ms] |",
            "|---|---|---|---|",
            *[f"| {i} | {a:.2f} | {b:.2f} | {d:+.2f} |" for i, (a, b, d) in enumerate(rows)],
            "",
            summary[0].upper() + summary[1:] + ".",
            "",
        ]
        Path(args.out).write_text("\n".join(lines))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
