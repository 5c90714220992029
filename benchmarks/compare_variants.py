"""Two configurations of one algorithm, seed by seed, at chosen env steps: the learning curves' own figures side by side.

A *variant* folder and a *baseline* folder are ``learning_curves.py`` outputs of the same algorithm and env with one
change between them (e.g. ``lagrangian_kp: 10``). For every seed in both, at every ``--steps`` that the variant has
reached, it prints the trailing-``COLLAPSE_WINDOW`` training return (``learning_curves.trailing_mean``), the
cumulative CostRate of that row and the Lagrange multiplier of the last diagnostics row at or before it; then the
seed means over the seeds that reached the step in both, beside the reference algorithm's mean final return (the
issue's "by 10k" target), and each run's collapse check (``learning_curves.stability``, read at its last row).

    python benchmarks/compare_variants.py --variant benchmarks/results/learning_curves_30k_kp \
        --baseline benchmarks/results/learning_curves_30k_lag \
        --out benchmarks/results/learning_curves_30k_kp/against_plain_multiplier.md
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import learning_curves as lc  # noqa: E402
from _probe import write_result  # noqa: E402

MULTIPLIER = "safety/lagrange_multiplier"


@dataclasses.dataclass
class Args:
    variant: str
    """learning_curves.py output folder of the changed configuration"""
    baseline: str
    """learning_curves.py output folder of the configuration it is compared with"""
    algo: str = "latent_swppo"
    """the algorithm compared"""
    env_id: str = "SafeBEV-TrainMix-v0"
    """the env of both folders' runs"""
    steps: tuple[int, ...] = (5000, 8000, 10_000, 12_000, 15_000, 20_000, 25_000, 30_000)
    """env steps to read the curves at (a row must sit exactly there)"""
    until: int = 0
    """read both folders' runs only up to this many env steps (0: all): finals and collapse checks then compare runs
    of one length when one of them stopped early"""
    reference_algo: str = "ppo"
    """the algorithm whose mean final return is the target (read from the baseline folder)"""
    out: str = ""
    """Markdown file to write ('' : print only)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def seed_curves(folder: str, algo: str, env_id: str) -> dict[int, dict[str, np.ndarray]]:
    """seed -> the learning-curve columns of ``algo`` in ``folder`` (empty if it has no such run)."""
    return lc.curves(lc.all_rows(folder), env_id).get(algo, {})


def truncated(curve: dict[str, np.ndarray], until: int) -> dict[str, np.ndarray]:
    """The rows of ``curve`` up to ``until`` env steps (all of them for 0)."""
    if not until:
        return curve
    keep = curve["env_steps"] <= until
    return {key: values[keep] for key, values in curve.items()}


def multipliers(folder: str, algo: str, env_id: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """env steps and Lagrange multiplier of a run's diagnostics rows (empty arrays without the file or column)."""
    path = lc.diagnostics_csv(lc.run_csv(folder, algo, env_id, seed))
    rows = lc.read_rows(path) if os.path.exists(path) else []
    rows = [r for r in rows if r.get(MULTIPLIER, "") != ""]
    return np.array([int(r["env_steps"]) for r in rows]), np.array([float(r[MULTIPLIER]) for r in rows])


def at_step(curve: dict[str, np.ndarray], trailing: np.ndarray, step: int) -> dict[str, float] | None:
    """Trailing return (``trailing``, the curve's ``trailing_mean``) and CostRate of the row at exactly ``step``; None
    if the run has no such row."""
    rows = np.flatnonzero(curve["env_steps"] == step)
    if not len(rows):
        return None
    i = int(rows[0])
    return dict(ret=float(trailing[i]), cost_rate=float(curve["cost_rate"][i]))


def multiplier_at(steps: np.ndarray, values: np.ndarray, step: int) -> float:
    """The multiplier of the last diagnostics row at or before ``step`` (nan if none)."""
    before = np.flatnonzero(steps <= step)
    return float(values[before[-1]]) if len(before) else float("nan")


def _fmt(value: float, digits: int) -> str:
    return "-" if np.isnan(value) else f"{value:.{digits}f}"


def main(args: Args) -> str:
    variant = {k: truncated(c, args.until) for k, c in seed_curves(args.variant, args.algo, args.env_id).items()}
    baseline = {k: truncated(c, args.until) for k, c in seed_curves(args.baseline, args.algo, args.env_id).items()}
    seeds = sorted(set(variant) & set(baseline))
    if not seeds:
        raise SystemExit(
            f"no seed of {args.algo} on {args.env_id} in both {args.variant} ({sorted(variant)}) and "
            f"{args.baseline} ({sorted(baseline)}); point --variant and --baseline at learning_curves.py output folders"
        )
    reference = seed_curves(args.baseline, args.reference_algo, args.env_id)
    target = float(np.mean([lc.final_value(c, "ep_return_mean") for c in reference.values()])) if reference else np.nan
    command = (
        f"python benchmarks/compare_variants.py --variant {os.path.relpath(args.variant)} --baseline "
        f"{os.path.relpath(args.baseline)} --algo {args.algo} --env-id {args.env_id} "
        f"--steps {' '.join(map(str, args.steps))} --until {args.until} --reference-algo {args.reference_algo}"
        + (f" --out {os.path.relpath(args.out)}" if args.out else "")
    )
    window = lc.COLLAPSE_WINDOW
    lines = [
        f"# {args.algo} on {args.env_id}: {os.path.basename(os.path.normpath(args.variant))} against "
        f"{os.path.basename(os.path.normpath(args.baseline))}",
        "",
        "```",
        command,
        "```",
        "",
        f"Training episodes. Return: trailing-{window}-step mean of the rows' episode return (`trailing_mean`, rows "
        "counted by label); CostRate: the row's cumulative cost per env step; multiplier: the Lagrange multiplier of "
        "the last diagnostics row at or before the step. '-': the run has not reached the step.",
        "",
        "| seed | env steps | return, variant | baseline | CostRate, variant | baseline | multiplier, variant | baseline |",
        "|---|---|---|---|---|---|---|---|",
    ]
    means: dict[int, list[tuple[float, float]]] = {}
    for seed in seeds:
        var_mult = multipliers(args.variant, args.algo, args.env_id, seed)
        base_mult = multipliers(args.baseline, args.algo, args.env_id, seed)
        var_trailing, base_trailing = (lc.trailing_mean(c[seed], "ep_return_mean", window) for c in (variant, baseline))
        for step in args.steps:
            var = at_step(variant[seed], var_trailing, step)
            base = at_step(baseline[seed], base_trailing, step)
            if var is None:
                continue
            base = base or dict(ret=np.nan, cost_rate=np.nan)
            if not np.isnan(base["ret"]):
                means.setdefault(step, []).append((var["ret"], base["ret"]))
            lines.append(
                f"| {seed} | {step} | {_fmt(var['ret'], 1)} | {_fmt(base['ret'], 1)} | {_fmt(var['cost_rate'], 3)} | "
                f"{_fmt(base['cost_rate'], 3)} | {_fmt(multiplier_at(*var_mult, step), 2)} | "
                f"{_fmt(multiplier_at(*base_mult, step), 2)} |"
            )
    lines += [
        "",
        f"Seed means of the trailing-{window} return over the seeds that reached the step in both folders; "
        f"{args.reference_algo}'s mean final return in the baseline folder ({len(reference)} seeds): "
        f"{_fmt(target, 1)}.",
        "",
        "| env steps | seeds | variant | baseline | variant >= target |",
        "|---|---|---|---|---|",
    ]
    for step in args.steps:
        if step in means:
            var_mean, base_mean = np.mean(means[step], axis=0)
            reached = "-" if np.isnan(target) else "yes" if var_mean >= target else "no"
            lines.append(f"| {step} | {len(means[step])} | {var_mean:.1f} | {base_mean:.1f} | {reached} |")
    lines += [
        "",
        f"Collapse check of each run at its last row{f' up to {args.until} env steps' if args.until else ''} (final = "
        f"rows in the last {lc.FINAL_FRACTION:.0%} of its steps; CostRate = its last row's; "
        f"collapsed = final < {lc.COLLAPSE_FRACTION} x best trailing-{window} window):",
        "",
        "| seed | folder | env steps | final | best (at) | final / best | collapsed | CostRate |",
        "|---|---|---|---|---|---|---|---|",
    ]
    finals: dict[str, list[tuple[float, float]]] = {"variant": [], "baseline": []}
    for seed in seeds:
        for name, data in (("variant", variant), ("baseline", baseline)):
            check = lc.stability(data[seed])
            verdict = "-" if check["collapsed"] is None else "yes" if check["collapsed"] else "no"
            cost_rate = float(data[seed]["cost_rate"][-1])
            finals[name].append((check["final"], cost_rate))
            lines.append(
                f"| {seed} | {name} | {int(data[seed]['env_steps'][-1])} | {check['final']:.1f} | "
                f"{_fmt(check['best'], 1)} ({_fmt(check['best_at'], 0)}) | {_fmt(check['final'] / check['best'], 2)} | "
                f"{verdict} | {cost_rate:.3f} |"
            )
    lines.append("")
    for name, values in finals.items():
        final, cost_rate = np.array(values).T
        lines.append(
            f"- {name}: mean final {final.mean():.1f} ± {final.std():.1f}, mean CostRate {cost_rate.mean():.3f} "
            f"(seeds {', '.join(map(str, seeds))}; ± = std over seeds)"
        )
    return write_result(lines, args.out)


if __name__ == "__main__":
    main(parse_args())
