"""How often issue 18's collapse check calls a run "collapsed" when nothing changed: the check's false-alarm rate.

The check (``learning_curves.stability``) calls a run collapsed when its final return (the mean of the rows in the
last ``FINAL_FRACTION`` of its env steps) is below ``COLLAPSE_FRACTION`` x its best trailing-``COLLAPSE_WINDOW``
return. On a mix of scenarios whose returns differ by a factor of ten, a 500-step row holds a handful of episodes,
so the row means are noisy and the best of many windows sits well above the mean even for an agent that does not
change. This script measures that noise floor from a run's own episodes:

- the *pool* is the run's training episodes that ended after ``--pool-from`` env steps (``runs/<run>.episodes.csv``),
  taken as the behaviour of a policy that no longer changes;
- each simulated curve is a stationary agent from ``--start`` to ``--end`` env steps: episodes drawn i.i.d. from the
  pool, laid end to end (one env), a row every ``log_every`` steps holding the mean return of the episodes that
  ended in it, exactly the learning-curve schema;
- each curve is scored with ``learning_curves.stability`` itself, for every ``--windows`` width.

Reported per run and window: the median and 5-95 % range of final / best over ``--draws`` curves, the probability
that a stationary agent is called collapsed, and the run's real ratio beside it (from its learning-curve CSV). The
probability that all of several stationary runs pass is the product of their pass probabilities.

    python benchmarks/collapse_null.py --folder benchmarks/results/learning_curves_30k_lag \
        --out benchmarks/results/collapse_null/learning_curves_30k_lag.md
"""

from __future__ import annotations

import dataclasses
import glob
import os
import re
import sys

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import learning_curves as lc  # noqa: E402
from _probe import write_result  # noqa: E402


@dataclasses.dataclass
class Args:
    folder: str = os.path.join(lc.RESULTS, "learning_curves_30k_lag")
    """a learning_curves.py output folder; every run with a ``runs/<run>.episodes.csv`` is measured"""
    pool_from: int = 20_000
    """episodes that ended after this many env steps make the pool (the run's late, nearly fixed behaviour)"""
    start: int = 10_000
    """the simulated curves' first env step (the point from which the stationary agent is taken to hold)"""
    end: int = 30_000
    """the simulated curves' last env step (the runs' length)"""
    log_every: int = 500
    """env steps per row, as in the learning curves"""
    windows: tuple[int, ...] = (lc.COLLAPSE_WINDOW, 3000, 5000)
    """trailing-window widths to score; the first is the issue's"""
    draws: int = 2000
    """simulated curves per run"""
    seed: int = 0
    """seed of the resampling"""
    out: str = ""
    """Markdown file to write ('' : print only)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def read_pool(path: str, pool_from: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Returns and lengths of the episodes in ``path`` that ended after ``pool_from`` env steps; None if none did
    (a run still short of it)."""
    rows = [r for r in lc.read_rows(path) if int(r["env_steps"]) > pool_from]
    if not rows:
        return None
    returns = np.array([float(r["return"]) for r in rows])
    lengths = np.array([int(r["length"]) for r in rows])
    if np.any(lengths <= 0):
        raise SystemExit(f"{path}: an episode has length <= 0; the file is damaged")
    return returns, lengths


def stationary_curve(
    returns: np.ndarray, lengths: np.ndarray, start: int, end: int, log_every: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """One learning curve (``env_steps``, ``ep_return_mean``) of an agent whose episodes are i.i.d. draws from the
    pool, from ``start`` to ``end`` env steps; a row with no episode ending in it is nan, as in the real CSVs."""
    rows = np.arange(start + log_every, end + 1, log_every)
    sums, counts = np.zeros(len(rows)), np.zeros(len(rows))
    step = start
    while True:
        i = int(rng.integers(len(returns)))
        step += int(lengths[i])
        if step > rows[-1]:
            break
        row = int(np.searchsorted(rows, step))  # the first row at or after the episode's last step
        sums[row] += returns[i]
        counts[row] += 1
    with np.errstate(invalid="ignore"):
        means = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return {"env_steps": rows.astype(float), "ep_return_mean": means}


def ratio(curve: dict[str, np.ndarray], window: int) -> float:
    """final / best trailing-``window`` return by the issue's check; nan if the curve has no whole window."""
    s = lc.stability(curve, window_steps=window)
    return s["final"] / s["best"] if s["best"] and not np.isnan(s["best"]) else float("nan")


def null_ratios(returns: np.ndarray, lengths: np.ndarray, args: Args, window: int) -> np.ndarray:
    rng = np.random.default_rng(args.seed)
    curves = (stationary_curve(returns, lengths, args.start, args.end, args.log_every, rng) for _ in range(args.draws))
    return np.array([ratio(curve, window) for curve in curves])


def real_ratio(folder: str, run: str, window: int) -> float:
    """The run's own final / best from its learning-curve CSV (nan if the CSV is missing)."""
    path = os.path.join(folder, "runs", f"{run}.csv")
    if not os.path.exists(path):
        return float("nan")
    rows = lc.read_rows(path)
    by_algo = lc.curves(rows, rows[0]["env"]) if rows else {}
    curve = next(iter(next(iter(by_algo.values())).values())) if by_algo else None
    return ratio(curve, window) if curve is not None else float("nan")


def algo_of(run: str) -> str:
    """The algorithm of a run name ``<algo>_<env id>_seed<k>`` (env ids have no underscore)."""
    match = re.fullmatch(r"(.+)_[^_]+_seed\d+", run)
    return match.group(1) if match else run


def main(args: Args) -> str:
    if args.draws < 1 or args.log_every < 1 or args.start >= args.end or not args.windows:
        raise SystemExit("need --draws >= 1, --log-every >= 1, --start < --end and at least one window")
    paths = sorted(glob.glob(os.path.join(args.folder, "runs", "*.episodes.csv")))
    if not paths:
        raise SystemExit(f"{args.folder}: no runs/*.episodes.csv; point --folder at a learning_curves.py output folder")
    lines = [
        f"# The collapse check's false-alarm rate on {os.path.basename(os.path.normpath(args.folder))}",
        "",
        "```",
        "python benchmarks/collapse_null.py --folder "
        f"{os.path.relpath(args.folder)} --pool-from {args.pool_from} --start {args.start} --end {args.end} "
        f"--draws {args.draws} --seed {args.seed}" + (f" --out {os.path.relpath(args.out)}" if args.out else ""),
        "```",
        "",
        f"A stationary agent from {args.start} to {args.end} env steps, its episodes drawn i.i.d. from the run's own "
        f"episodes that ended after {args.pool_from} env steps, {args.draws} curves per run, a row every "
        f"{args.log_every} steps, each scored by `learning_curves.stability` (final = rows in the last "
        f"{lc.FINAL_FRACTION:.0%} of the steps; collapsed = final < {lc.COLLAPSE_FRACTION} x best trailing window). "
        "Ratio = final / best.",
        "",
        "| run | pool episodes | window | null ratio median | null 5-95 % | P(stationary agent called collapsed) | "
        "real ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    passes: dict[tuple[str, int], list[float]] = {}
    for path in paths:
        run = os.path.basename(path).removesuffix(".episodes.csv")
        pool = read_pool(path, args.pool_from)
        if pool is None:
            lines.append(f"| {run} | 0 (no episode after {args.pool_from} env steps yet) | - | - | - | - | - |")
            continue
        returns, lengths = pool
        for window in args.windows:
            null = null_ratios(returns, lengths, args, window)
            null = null[~np.isnan(null)]
            p_collapse = float(np.mean(null < lc.COLLAPSE_FRACTION))
            passes.setdefault((algo_of(run), window), []).append(1.0 - p_collapse)
            q5, q50, q95 = np.percentile(null, [5, 50, 95])
            lines.append(
                f"| {run} | {len(returns)} | {window} | {q50:.2f} | {q5:.2f}-{q95:.2f} | {p_collapse:.2f} | "
                f"{real_ratio(args.folder, run, window):.2f} |"
            )
    lines += [
        "",
        "Per algorithm, if each of its runs above were stationary: P(all of them pass), the product of their pass "
        "probabilities, and P(3 such seeds all pass) from their mean pass probability:",
        "",
    ]
    lines += [
        f"- {algo}, window {w}: {np.prod(p):.3f} over {len(p)} run(s); 3 seeds: {np.mean(p) ** 3:.3f}"
        for (algo, w), p in sorted(passes.items())
    ]
    return write_result(lines, args.out)


if __name__ == "__main__":
    main(parse_args())
