"""Throughput: env steps/s, world-model updates/s, imagined steps/s and wall time per algorithm, in one report.

It gathers what the other benchmarks measured, naming the source of every number:

- env steps/s per scenario, simulation only and full step (``results/env_throughput.md``, ``env_throughput.py``);
- world-model updates/s and imagined steps/s of both presets (``results/world_model.txt``, ``world_model.py``);
- per algorithm, from the learning-curve CSV (``learning_curves.py``): env steps reached, wall time, and training
  env steps/s overall and after the first ``warmup`` env steps (the latent agents' seed phase and SAC's
  ``learning_starts`` collect without updates, so the overall rate flatters them);
- with ``--measure``: a fresh timing of every algorithm of ``--algos`` on ``--env-id`` with the learning-curve
  hyperparameters, ``--measure-steps`` env steps after a warm-up of ``--warmup`` steps (a few minutes per
  algorithm on a 2-core CPU: run it when the machine is otherwise idle, the load average is printed beside);
  without it, the "Fresh timing" section of an earlier report at ``--output`` is kept, with the command that made it.

Usage::

    python benchmarks/throughput.py                                   # the report from existing results
    python benchmarks/throughput.py --measure --algos ppo sac --warmup 1000 --measure-steps 256 \\
        --curve-args "--algo-kwargs '{\\"sac\\": {\\"train_freq\\": 4, \\"batch_size\\": 64}}'"
"""

from __future__ import annotations

import os
import platform
import re
import shlex
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch as th
import tyro
from stable_baselines3.common.callbacks import BaseCallback

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
sys.path.insert(0, HERE)

import learning_curves  # noqa: E402  (the same models and hyperparameters as the curves)

from sb3_latent_safe.algorithms import ALGORITHMS  # noqa: E402


@dataclass
class Args:
    curves: str = os.path.join(RESULTS, "learning_curves")
    """learning_curves.py's output folder"""
    env_throughput: str = os.path.join(RESULTS, "env_throughput.md")
    """output of env_throughput.py"""
    world_model: str = os.path.join(RESULTS, "world_model.txt")
    """output of world_model.py"""
    warmup: int = 2000
    """env steps left out of the steady-state rates (seed phase, learning_starts)"""
    measure: bool = False
    """time the algorithms afresh (minutes per algorithm)"""
    algos: list[str] = field(default_factory=lambda: list(ALGORITHMS))
    """algorithms to time with --measure"""
    env_id: str = "SafeBEV-TrainMix-v0"
    """env of --measure"""
    measure_steps: int = 500
    """env steps timed per algorithm after the warm-up"""
    curve_args: str = ""
    """extra learning_curves.py arguments for --measure, e.g. '--algo-kwargs {"sac": {"train_freq": 4}}'"""
    output: str = os.path.join(RESULTS, "throughput.md")
    """the report"""


class Stopwatch(BaseCallback):
    """Wall time at env step ``warmup`` and at the end."""

    def __init__(self, warmup: int):
        super().__init__()
        self.warmup = warmup
        self.t_warm: float | None = None

    def _on_step(self) -> bool:
        if self.t_warm is None and self.num_timesteps >= self.warmup:
            self.t_warm, self.n_warm = time.perf_counter(), self.num_timesteps
        return True


def env_section(path: str) -> list[str]:
    if not os.path.exists(path):
        return [f"(no {os.path.relpath(path)}: run benchmarks/env_throughput.py)"]
    with open(path) as file:
        text = file.read().strip().splitlines()
    return [f"From `{os.path.relpath(path)}`:", "", *text]


def world_model_section(path: str) -> list[str]:
    if not os.path.exists(path):
        return [f"(no {os.path.relpath(path)}: run benchmarks/world_model.py)"]
    with open(path) as file:
        text = file.read()
    command = text.splitlines()[0].lstrip("$ ").strip()
    lines = [
        f"From `{os.path.relpath(path)}` (`{command}`); updates/s = 1 / median wall s per update at B = 16.",
        "",
        "| preset | threads | L | s/update | updates/s | frames/s |",
        "|---|---|---|---|---|---|",
    ]
    imagination = []
    for block in re.split(r"\n(?=(?:default|paper): )", text):
        preset = block.split(":", 1)[0].strip()
        if preset not in ("default", "paper"):
            continue
        for threads, length, seconds, frames in re.findall(
            r"threads (\d+), L=\s*(\d+): ([\d.]+) s/update \[[\d.]+\], CPU [\d.]+ s, ([\d,]+) frames/s", block
        ):
            lines.append(f"| {preset} | {threads} | {length} | {seconds} | {1 / float(seconds):.2f} | {frames} |")
        match = re.search(r"imagination \((\d+) thread\): ([\d,]+) imagined steps/s \(([^)]*)\)", block)
        if match:
            imagination.append(f"- {preset}: {match.group(2)} imagined steps/s ({match.group(1)} thread, {match.group(3)})")
    return lines + ["", "Imagination:", "", *imagination]


def curves_section(path: str, warmup: int) -> list[str]:
    rows = learning_curves.all_rows(path)
    if not rows:
        return [f"(no curves under {os.path.relpath(path)}: run benchmarks/learning_curves.py)"]
    lines = [
        f"From `{os.path.relpath(path)}`: training env steps/s = env steps / wall time of the run, overall and after "
        f"the first {warmup} env steps. Mean ± std over seeds; runs cut short count with the steps they reached.",
        "",
        "| env | algo | seeds | env steps reached | wall time (h) | env steps/s overall | env steps/s after warm-up |",
        "|---|---|---|---|---|---|---|",
    ]
    for env_id in dict.fromkeys(r["env"] for r in rows):
        for algo, by_seed in learning_curves.curves(rows, env_id).items():
            overall, steady, walls, reached = [], [], [], []
            for curve in by_seed.values():
                steps, wall = curve["env_steps"], curve["wall_time_s"]
                reached.append(steps[-1])
                walls.append(wall[-1] / 3600)
                overall.append(steps[-1] / wall[-1])
                after = np.nonzero(steps >= warmup)[0]
                if len(after) > 1 and wall[after[-1]] > wall[after[0]]:
                    steady.append((steps[after[-1]] - steps[after[0]]) / (wall[after[-1]] - wall[after[0]]))

            def cell(values: list[float], decimals: int = 1) -> str:
                return f"{np.mean(values):.{decimals}f} ± {np.std(values):.{decimals}f}" if values else "-"

            lines.append(
                f"| {env_id} | {algo} | {len(by_seed)} | {cell(reached, 0)} | {cell(walls, 2)} | {cell(overall)} | "
                f"{cell(steady)} |"
            )
    return lines


def measure(args: Args) -> list[str]:
    """Time every algorithm afresh with the learning-curve configuration."""
    curve_args = learning_curves.parse_args(["--env-id", args.env_id, *shlex.split(args.curve_args)])
    lines = [
        f"Measured now on {args.env_id}: {args.measure_steps} env steps after {args.warmup} warm-up steps, "
        f"{curve_args.n_envs} env, torch threads {curve_args.threads}, learning-curve hyperparameters"
        + (f" with `{args.curve_args}`" if args.curve_args else "")
        + "; load average (1 min) before each in its column.",
        "",
        "| algo | load avg | env steps/s after warm-up | wall s (warm-up + timed) |",
        "|---|---|---|---|",
    ]
    th.set_num_threads(curve_args.threads)
    for algo in args.algos:
        load = os.getloadavg()[0]
        model = learning_curves.make_model(algo, curve_args, seed=0)
        watch = Stopwatch(args.warmup)
        start = time.perf_counter()
        model.learn(args.warmup + args.measure_steps, callback=watch)
        end = time.perf_counter()
        model.get_env().close()
        rate = (model.num_timesteps - watch.n_warm) / (end - watch.t_warm) if watch.t_warm is not None else float("nan")
        lines.append(f"| {algo} | {load:.2f} | {rate:.2f} | {end - start:.0f} |")
        print(lines[-1], flush=True)
    return lines


def earlier_fresh_timing(path: str) -> list[str]:
    """The "Fresh timing" section of an earlier report at ``path`` (with the command that made it), or []: a report
    rebuilt without ``--measure`` keeps the last measurement instead of dropping it."""
    if not os.path.exists(path):
        return []
    with open(path) as file:
        text = file.read()
    if "\n## Fresh timing\n" not in text:
        return []
    section = text.split("\n## Fresh timing\n", 1)[1].split("\n## ", 1)[0].strip("\n").splitlines()
    if section and section[0].startswith("Kept from"):  # kept already: its note names the measuring command
        return section
    made_by = re.search(r"^Command: `(.*?)`\.", text, re.MULTILINE)
    note = f"Kept from an earlier report, made by `{made_by.group(1) if made_by else 'unknown'}`; `--measure` times afresh."
    return [note, "", *section]


def parse_args(argv: list[str] | None = None) -> Args:
    argv, given = [], list(sys.argv[1:] if argv is None else argv)
    while given:  # "--curve-args '--algo-kwargs ...'": a value that starts like a flag, given as --curve-args=...
        arg = given.pop(0)
        argv.append(f"{arg}={given.pop(0)}" if arg == "--curve-args" and given else arg)
    args = tyro.cli(Args, args=argv, description=__doc__)
    unknown = set(args.algos) - set(ALGORITHMS)
    if unknown:
        print(f"throughput.py: error: --algos: unknown {sorted(unknown)}; choose among {list(ALGORITHMS)}", file=sys.stderr)
        raise SystemExit(2)
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    command = "python benchmarks/throughput.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    lines = [
        "# Throughput",
        "",
        f"Command: `{command.strip()}`. Machine: {platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, torch {th.__version__}. Load average now: {os.getloadavg()[0]:.2f} "
        "(the machine is shared; absolute rates vary with the load, ratios measured in one run are steadier).",
        "",
        "## Env steps/s per scenario",
        "",
        *env_section(args.env_throughput),
        "",
        "## World model",
        "",
        *world_model_section(args.world_model),
        "",
        "## Training env steps/s and wall time per algorithm",
        "",
        *curves_section(args.curves, args.warmup),
    ]
    fresh = measure(args) if args.measure else earlier_fresh_timing(args.output)
    if fresh:
        lines += ["", "## Fresh timing", "", *fresh]
    text = "\n".join(lines) + "\n"
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    with open(args.output, "w") as file:
        file.write(text)
    print(text)


if __name__ == "__main__":
    main()
