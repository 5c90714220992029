"""Does a latent run's Lagrange multiplier say how far it falls from its best? The level of the multiplier against
issue 18's collapse ratio, over finished TrainMix runs.

For every finished run of ``--algos`` in each ``--folders`` (a ``learning_curves.py`` output folder whose runs have
a ``runs/<run>.diagnostics.csv`` with ``safety/lagrange_multiplier``, i.e. ran with ``cost_rate_limit``):

- ``final / best``: the collapse ratio of ``learning_curves.stability`` (final return over the best trailing
  ``COLLAPSE_WINDOW`` window), and its verdict;
- the multiplier ``lambda`` at the run's last update, its mean over the updates after ``--from-steps`` env steps, and
  the mean price of the imagined cost there (``safety/cost_price`` where the run logged it, i.e. ``lagrangian_kp``
  > 0; ``lambda`` otherwise);
- the mean real cost rate of the newest rollouts there (``safety/rollout_cost_rate``, what the multiplier follows).

Then Spearman's rank correlation of the ratio with each of these columns, over LatentSWPPO's runs and over all
runs. A correlation, not a cause: the multiplier integrates the real cost rate, so a policy that drives worse (more
cost) raises it as well as the other way round. Runs short of ``--min-steps`` are listed as unfinished and left out.

    python benchmarks/multiplier_collapse.py --out benchmarks/results/multiplier_collapse.md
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

MULTIPLIER = "safety/lagrange_multiplier"
PRICE = "safety/cost_price"
ROLLOUT_RATE = "safety/rollout_cost_rate"
#: the columns whose rank correlation with the collapse ratio is reported
COLUMNS = ("lambda_end", "lambda_late", "price_late", "rate_late")


@dataclasses.dataclass
class Args:
    folders: tuple[str, ...] = (
        os.path.join(lc.RESULTS, "learning_curves_30k_lag"),
        os.path.join(lc.RESULTS, "learning_curves_30k_kp"),
    )
    """learning_curves.py output folders"""
    algos: tuple[str, ...] = ("latent_swppo", "latent_ppo")
    """algorithms whose runs are read (those with a Lagrangian)"""
    env_id: str = "SafeBEV-TrainMix-v0"
    """the env of the runs"""
    min_steps: int = 30_000
    """a run counts once its curve has reached this many env steps"""
    from_steps: int = 15_000
    """the late means average the updates after this many env steps"""
    out: str = ""
    """Markdown file to write ('' : print only)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def ranks(values: np.ndarray) -> np.ndarray:
    """Ranks from 1, ties given their mean rank (as Spearman's rho needs)."""
    order = np.argsort(values, kind="stable")
    result = np.empty(len(values))
    result[order] = np.arange(1, len(values) + 1)
    for value in np.unique(values):
        tied = values == value
        result[tied] = result[tied].mean()
    return result


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson's of the ranks); nan with fewer than 3 pairs or a constant column."""
    if len(x) < 3:
        return float("nan")
    rx, ry = ranks(np.asarray(x, float)), ranks(np.asarray(y, float))
    if rx.std() == 0.0 or ry.std() == 0.0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def run_row(folder: str, algo: str, env_id: str, seed: int, from_steps: int, min_steps: int) -> dict | None:
    """One run's figures (see the module docstring); only ``steps`` for a run short of ``min_steps``; None when it
    has no multiplier logged."""
    curve_path = lc.run_csv(folder, algo, env_id, seed)
    curve = lc.curves(lc.read_rows(curve_path), env_id)[algo][seed]
    steps = int(curve["env_steps"][-1])
    diagnostics_path = curve_path.replace(".csv", ".diagnostics.csv")
    diagnostics = lc.read_rows(diagnostics_path)
    if not diagnostics or MULTIPLIER not in diagnostics[0]:
        return None
    if steps < min_steps:
        return dict(steps=steps)

    def column(rows: list[dict[str, str]], key: str) -> np.ndarray:
        return np.array([float(r[key]) for r in rows if r.get(key, "") != ""])

    late = [r for r in diagnostics if int(r["env_steps"]) > from_steps]
    if not late:
        raise SystemExit(f"{diagnostics_path}: no update after --from-steps {from_steps}; lower it")
    price_key = PRICE if PRICE in diagnostics[0] and len(column(late, PRICE)) else MULTIPLIER
    check = lc.stability(curve)
    return dict(
        folder=os.path.basename(os.path.normpath(folder)),
        algo=algo,
        seed=seed,
        steps=steps,
        final=check["final"],
        best=check["best"],
        ratio=check["final"] / check["best"],
        collapsed=check["collapsed"],
        lambda_end=float(column(diagnostics, MULTIPLIER)[-1]),
        lambda_late=float(column(late, MULTIPLIER).mean()),
        price_late=float(column(late, price_key).mean()),
        rate_late=float(column(late, ROLLOUT_RATE).mean()),
    )


def collect(args: Args) -> tuple[list[dict], list[str]]:
    """Finished runs' rows and the names of the unfinished ones."""
    rows, unfinished = [], []
    for folder in args.folders:
        if not os.path.isdir(os.path.join(folder, "runs")):
            raise SystemExit(f"{folder}: no runs/ folder; pass a learning_curves.py output folder in --folders")
        for algo in args.algos:
            pattern = os.path.join(folder, "runs", f"{lc.run_name(algo, args.env_id, 0)[:-1]}*.csv")
            for path in sorted(glob.glob(pattern)):
                match = re.fullmatch(r".*_seed(\d+)\.csv", path)
                if match is None:  # .diagnostics.csv, .episodes.csv, .eval.csv
                    continue
                seed = int(match.group(1))
                row = run_row(folder, algo, args.env_id, seed, args.from_steps, args.min_steps)
                if row is None:
                    continue
                if row["steps"] < args.min_steps:
                    name = os.path.basename(os.path.normpath(folder))
                    unfinished.append(f"{name}/{algo} seed {seed} ({row['steps']} env steps)")
                else:
                    rows.append(row)
    return rows, unfinished


def report(rows: list[dict], unfinished: list[str], args: Args) -> list[str]:
    lines = [
        f"# The Lagrange multiplier's level against the collapse ratio ({args.env_id}, runs of {args.min_steps}+ env steps)",
        "",
        "Command: `python benchmarks/multiplier_collapse.py"
        + (f" --out {args.out}`" if args.out else "`")
        + f"; folders: {', '.join(f'`{os.path.relpath(f, os.path.dirname(lc.HERE))}`' for f in args.folders)}.",
        "",
        f"final / best: `learning_curves.stability` (collapsed: below {lc.COLLAPSE_FRACTION}). lambda end: the "
        f"multiplier at the last update; late: means over the updates after {args.from_steps} env steps; price: "
        "`safety/cost_price` where logged (lagrangian_kp > 0), lambda otherwise; rollout cost rate: what the "
        "multiplier follows.",
        "",
        "| folder | algo | seed | final | best | final / best | collapsed | lambda end | lambda late | price late | "
        "rollout cost rate late |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: r["lambda_end"]):
        lines.append(
            f"| {r['folder']} | {r['algo']} | {r['seed']} | {r['final']:.1f} | {r['best']:.1f} | {r['ratio']:.2f} | "
            f"{'yes' if r['collapsed'] else 'no'} | {r['lambda_end']:.2f} | {r['lambda_late']:.2f} | "
            f"{r['price_late']:.2f} | {r['rate_late']:.3f} |"
        )
    lines += ["", "Spearman's rank correlation of final / best with:", ""]
    lines += ["| runs | n | " + " | ".join(COLUMNS) + " |", "|---|---|" + "---|" * len(COLUMNS)]
    groups = {"latent_swppo": [r for r in rows if r["algo"] == "latent_swppo"], "all": rows}
    for name, group in groups.items():
        ratio = np.array([r["ratio"] for r in group])
        cells = [f"{spearman(ratio, np.array([r[c] for r in group])):+.2f}" for c in COLUMNS]
        lines.append(f"| {name} | {len(group)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "A correlation over few runs, not a cause: the multiplier integrates the real cost rate, so a policy that "
        "drives worse raises it as much as a high price may push a policy off its best.",
    ]
    if unfinished:
        lines += ["", "Left out, unfinished: " + "; ".join(unfinished) + "."]
    return lines


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    rows, unfinished = collect(args)
    if not rows:
        raise SystemExit(f"no finished run with a Lagrange multiplier in {', '.join(args.folders)}")
    write_result(report(rows, unfinished, args), args.out)


if __name__ == "__main__":
    main()
