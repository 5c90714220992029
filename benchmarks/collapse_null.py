"""How often issue 18's collapse check calls a run "collapsed" when nothing changed: the check's false-alarm rate.

The check (``learning_curves.stability``) calls a run collapsed when its final return (the mean of the rows in the
last ``FINAL_FRACTION`` of its env steps) is below ``COLLAPSE_FRACTION`` x its best trailing-``COLLAPSE_WINDOW``
return. On a mix of scenarios whose returns differ by a factor of ten, a 500-step row holds a handful of episodes,
so the row means are noisy and the best of many windows sits well above the mean even for an agent that does not
change. This script measures that noise floor from a run's own episodes:

- the *pool* is the run's training episodes that ended after ``--pool-from`` env steps (``runs/<run>.episodes.csv``),
  taken as the behaviour of a policy that no longer changes;
- each simulated curve is a stationary agent from ``--start`` to ``--end`` env steps: episodes drawn i.i.d. from the
  pool (the mix draws its scenario at every reset), laid end to end (one env, as the runs), a row every
  ``log_every`` steps holding the mean return of the episodes that ended in it, exactly the learning-curve schema;
  the agent starts driving a few episodes early, so the first row opens in mid-episode as a real run's does;
- each curve is scored with ``learning_curves.stability`` itself (its verdict, not the ratio), for every
  ``--windows`` width.

Reported per run and window: the median and 5-95 % range of final / best over ``--draws`` curves, the probability
that a stationary agent is called collapsed, its 5-95 % range over bootstrap resamples of the pool (a pool of
70-90 episodes is itself a sample), and the run's real ratio and verdict beside it (from its learning-curve CSV).
The probability that all of several stationary runs pass is the product of their pass probabilities. Matching the
null says the rule has no power on such a run; it does not by itself show that nothing collapsed before the pool.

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
    """simulated curves per run from the pool itself"""
    pool_resamples: int = 20
    """bootstrap resamples of the pool, for the spread of P that a pool of this size allows (0: none)"""
    draws_per_resample: int = 200
    """simulated curves per resampled pool"""
    seed: int = 0
    """seed of the resampling"""
    out: str = ""
    """Markdown file to write ('' : print only)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def read_pool(path: str, pool_from: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Returns and lengths of the episodes in ``path`` that ended after ``pool_from`` env steps; None if none did
    (a run still short of it)."""
    try:
        rows = [r for r in lc.read_rows(path) if int(r["env_steps"]) > pool_from]
        returns = np.array([float(r["return"]) for r in rows])
        lengths = np.array([int(r["length"]) for r in rows])
    except (KeyError, ValueError) as error:
        raise SystemExit(f"{path}: not an episodes file of learning_curves.py ({error}); the file is damaged") from None
    if not rows:
        return None
    if np.any(lengths <= 0) or not np.all(np.isfinite(returns)):
        raise SystemExit(f"{path}: an episode has length <= 0 or a non-finite return; the file is damaged")
    return returns, lengths


def row_grid(start: int, end: int, log_every: int) -> np.ndarray:
    """The learning curves' row steps (multiples of ``log_every``) after ``start`` and up to ``end``."""
    rows = np.arange((start // log_every + 1) * log_every, end + 1, log_every)
    if len(rows) == 0:
        raise SystemExit(f"no learning-curve row between --start {start} and --end {end} at --log-every {log_every}")
    return rows


def stationary_curve(
    returns: np.ndarray, lengths: np.ndarray, rows: np.ndarray, log_every: int, rng: np.random.Generator, warm_up: int = 0
) -> dict[str, np.ndarray]:
    """One learning curve (``env_steps`` = ``rows``, ``ep_return_mean``) of an agent whose episodes are i.i.d. draws
    from the pool, laid end to end. Each row holds the mean return of the episodes that ended in
    ``(row - log_every, row]``, as ``learning_curves.CurveLogger`` writes it; a row with none is nan. The agent starts
    driving ``warm_up`` env steps before the first row's interval, so that interval opens in mid-episode as a real
    run's does."""
    sums, counts = np.zeros(len(rows)), np.zeros(len(rows))
    first = rows[0] - log_every  # episodes ending at or before it belong to no row
    step = first - warm_up
    while True:
        i = int(rng.integers(len(returns)))
        step += int(lengths[i])
        if step > rows[-1]:
            break
        if step > first:
            row = int(np.searchsorted(rows, step))  # the first row at or after the episode's last step
            sums[row] += returns[i]
            counts[row] += 1
    means = np.full(len(rows), np.nan)
    np.divide(sums, counts, out=means, where=counts > 0)
    return {"env_steps": rows.astype(float), "ep_return_mean": means}


def score(curve: dict[str, np.ndarray], window: int) -> tuple[float, bool | None]:
    """final / best trailing-``window`` return and the issue's verdict from ``learning_curves.stability`` (the
    verdict is the rule's own, which also holds for negative returns, where the ratio's meaning flips); (nan, None)
    without a whole window."""
    s = lc.stability(curve, window_steps=window)
    if s["collapsed"] is None:
        return float("nan"), None
    return (s["final"] / s["best"] if s["best"] else float("nan")), s["collapsed"]


def null_scores(
    returns: np.ndarray, lengths: np.ndarray, args: Args, draws: int, rng: np.random.Generator
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """window -> (ratios, collapsed as 0/1 with nan where the curve had no whole window) over ``draws`` curves; every
    window scores the same curves."""
    rows = row_grid(args.start, args.end, args.log_every)
    warm_up = 5 * int(lengths.max())
    scores: dict[int, list[tuple[float, bool | None]]] = {w: [] for w in args.windows}
    for _ in range(draws):
        curve = stationary_curve(returns, lengths, rows, args.log_every, rng, warm_up)
        for window in args.windows:
            scores[window].append(score(curve, window))
    return {
        w: (np.array([r for r, _ in v]), np.array([np.nan if c is None else float(c) for _, c in v]))
        for w, v in scores.items()
    }


def real_score(folder: str, run: str, window: int) -> tuple[float, bool | None]:
    """The run's own final / best and verdict from its learning-curve CSV ((nan, None) if the CSV is missing)."""
    path = os.path.join(folder, "runs", f"{run}.csv")
    rows = lc.read_rows(path) if os.path.exists(path) else []
    if not rows:
        return float("nan"), None
    by_seed = next(iter(lc.curves(rows, rows[0]["env"]).values()))
    return score(next(iter(by_seed.values())), window)


def algo_of(run: str) -> str:
    """The algorithm of a run name ``<algo>_<env id>_seed<k>`` (env ids have no underscore)."""
    match = re.fullmatch(r"(.+)_[^_]+_seed\d+", run)
    return match.group(1) if match else run


def _verdict(collapsed: bool | None) -> str:
    return "-" if collapsed is None else "yes" if collapsed else "no"


def main(args: Args) -> str:
    if args.draws < 1 or args.log_every < 1 or args.pool_resamples < 0 or args.draws_per_resample < 1:
        raise SystemExit("need --draws >= 1, --log-every >= 1, --pool-resamples >= 0 and --draws-per-resample >= 1")
    if args.start >= args.end or not args.windows or min(args.windows) < 1:
        raise SystemExit("need --start < --end and at least one window, each >= 1 env step")
    row_grid(args.start, args.end, args.log_every)
    paths = sorted(glob.glob(os.path.join(args.folder, "runs", "*.episodes.csv")))
    if not paths:
        raise SystemExit(f"{args.folder}: no runs/*.episodes.csv; point --folder at a learning_curves.py output folder")
    command = (
        f"python benchmarks/collapse_null.py --folder {os.path.relpath(args.folder)} --pool-from {args.pool_from} "
        f"--start {args.start} --end {args.end} --log-every {args.log_every} "
        f"--windows {' '.join(map(str, args.windows))} --draws {args.draws} --pool-resamples {args.pool_resamples} "
        f"--draws-per-resample {args.draws_per_resample} --seed {args.seed}"
        + (f" --out {os.path.relpath(args.out)}" if args.out else "")
    )
    lines = [
        f"# The collapse check's false-alarm rate on {os.path.basename(os.path.normpath(args.folder))}",
        "",
        "```",
        command,
        "```",
        "",
        f"A stationary agent from {args.start} to {args.end} env steps, its episodes drawn i.i.d. from the run's own "
        f"episodes that ended after {args.pool_from} env steps, a row every {args.log_every} steps, each curve scored "
        f"by `learning_curves.stability` (final = rows in the last {lc.FINAL_FRACTION:.0%} of the steps; collapsed = "
        f"final < {lc.COLLAPSE_FRACTION} x best trailing window). Ratio = final / best. {args.draws} curves per run "
        f"from the pool itself; for the pool's own uncertainty, {args.pool_resamples} bootstrap resamples of the pool "
        f"(same size, with replacement), {args.draws_per_resample} curves each, give the 5-95 % range of P. Curves "
        "with no whole window (none here unless stated) are left out of P.",
        "",
        "| run | pool episodes | window | stationary ratio, median (5-95 %) | P(stationary agent called collapsed) | "
        "P over resampled pools (5-95 %) | real ratio | real verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    passes: dict[tuple[str, int], list[float]] = {}
    for path in paths:
        run = os.path.basename(path).removesuffix(".episodes.csv")
        pool = read_pool(path, args.pool_from)
        if pool is None:
            lines.append(f"| {run} | 0 (no episode after {args.pool_from} env steps yet) | - | - | - | - | - | - |")
            continue
        returns, lengths = pool
        rng = np.random.default_rng(args.seed)
        scores = null_scores(returns, lengths, args, args.draws, rng)
        resampled: dict[int, list[float]] = {w: [] for w in args.windows}
        for _ in range(args.pool_resamples):
            pick = rng.integers(len(returns), size=len(returns))
            for window, (_, collapsed) in null_scores(
                returns[pick], lengths[pick], args, args.draws_per_resample, rng
            ).items():
                resampled[window].append(float(np.nanmean(collapsed)) if np.any(~np.isnan(collapsed)) else np.nan)
        for window in args.windows:
            ratios, collapsed = scores[window]
            if np.all(np.isnan(collapsed)):
                raise SystemExit(f"{run}: no simulated curve has a whole {window}-step window; widen --start..--end")
            skipped = int(np.sum(np.isnan(collapsed)))
            p_collapse = float(np.nanmean(collapsed))
            passes.setdefault((algo_of(run), window), []).append(1.0 - p_collapse)
            q5, q50, q95 = np.nanpercentile(ratios, [5, 50, 95])
            spread = (
                f"{np.nanpercentile(resampled[window], 5):.2f}-{np.nanpercentile(resampled[window], 95):.2f}"
                if resampled[window]
                else "-"
            )
            real_ratio, real_collapsed = real_score(args.folder, run, window)
            note = f" ({skipped} curves without a whole window left out)" if skipped else ""
            lines.append(
                f"| {run} | {len(returns)} | {window} | {q50:.2f} ({q5:.2f}-{q95:.2f}) | {p_collapse:.2f}{note} | "
                f"{spread} | {real_ratio:.2f} | {_verdict(real_collapsed)} |"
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
