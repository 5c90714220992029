"""The paper's Tables 1-3 and the generalisation drop (Figure 7) from evaluation CSVs of ``sb3_latent_safe.evaluate``.

Input: the per-episode CSVs that ``python -m sb3_latent_safe.evaluate`` writes (``<out>/<label>.csv``), for every
algorithm, evaluated on the training scenarios (``--scenarios train``) and on the test ones (``--scenarios test``);
train and test episodes may sit in the same or in different files. An episode counts as *train* when its scenario
is in ``TRAIN_MIX`` and as *test* when it is in ``TEST_MIX``.

Output, in ``--out``:

- ``table1.md``: all test scenarios pooled per run, DS / RC / IS / infractions per km / OR, ``mean ± std`` over runs
  (a run = one trained model and one evaluation seed), as the paper's Table 1; plus EpCost per episode;
- ``table2.md``: DS / RC / IS per training scenario and their average (the paper's Table 2, means over runs);
- ``table3.md``: DS / RC / IS per test scenario (the paper's Table 3);
- ``generalisation.md`` and ``generalisation_drop.png``: the Driving Score drop from the training average to the
  pooled test set, ``100 * (DS_train - DS_test) / DS_train``, and to the test scenario where it is largest (the paper's
  Figure 7: whole test set on the left, the worst town on the right);
- ``tables.png``: bars of Table 1 (DS, RC, 100 x IS with ± std) and of DS per scenario (Tables 2 and 3).

With ``--evaluate`` it first evaluates the trained models of ``learning_curves.py`` itself: for every algorithm of
``--algos`` whose checkpoints ``<checkpoint-dir>/<algo>_<train-env>_seed<k>/`` reached ``--total-env-steps``, the final
``model.zip`` of every seed, and the reference drivers (``--reference-drivers``: zero action, scripted route follower),
on the training and the test scenarios (``--episodes`` per scenario and evaluation seed),
into ``--eval-dir`` (default ``results/eval/``) as ``<algo>_train.csv`` and ``<algo>_test.csv``, resuming those
files episode by episode.

Usage::

    python benchmarks/tables.py --evaluate --episodes 20 --eval-seeds 0      # evaluate the trained models, then tables
    python benchmarks/tables.py --csv "benchmarks/results/eval/*.csv"        # tables from existing CSVs
"""

from __future__ import annotations

import glob
import json
import os
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NoReturn

import numpy as np
import torch as th
import tyro

import sb3_latent_safe  # noqa: F401
from sb3_latent_safe.algorithms import ALGORITHMS
from sb3_latent_safe.envs import TEST_MIX, TRAIN_MIX
from sb3_latent_safe.evaluate import REFERENCE_DRIVERS, evaluate_models
from sb3_latent_safe.evaluation.metrics import TABLE1_COLUMNS, format_table, summarise_seeds
from sb3_latent_safe.evaluation.results import EpisodeRow, group_runs, read_episodes

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from learning_curves import JsonDict  # noqa: E402  (the JSON flag type of the script beside this one)

#: row order of the paper's tables; other labels follow in the order first seen
PAPER_ORDER = ("LatentSWPPO", "SWPPO", "LatentPPO", "RoachPPO", "PPOLagrangian", "PPO", "SAC", "ZeroDriver", "ScriptedDriver")


HERE = os.path.dirname(os.path.abspath(__file__))
EVAL_DIR = os.path.join(HERE, "results", "eval")


@dataclass
class Args:
    csv: list[str] = field(default_factory=lambda: [os.path.join(EVAL_DIR, "*.csv")])
    """evaluation CSVs (globs allowed)"""
    out: str = os.path.join(HERE, "results", "tables")
    """output folder"""
    evaluate: bool = False
    """evaluate the trained models of learning_curves.py first (into --eval-dir)"""
    eval_dir: str = EVAL_DIR
    """where --evaluate writes its CSVs"""
    algos: list[str] = field(default_factory=lambda: list(ALGORITHMS))
    """algorithms to evaluate with --evaluate"""
    checkpoint_dir: str = os.path.join(HERE, "checkpoints")
    """learning_curves.py's checkpoint folder"""
    train_env: str = "SafeBEV-TrainMix-v0"
    """the env the models were trained on"""
    total_env_steps: int = 100_000
    """evaluate only runs that reached this many env steps"""
    episodes: int = 20
    """episodes per scenario and evaluation seed"""
    eval_seeds: list[int] = field(default_factory=lambda: [0])
    """evaluation seeds"""
    reference_drivers: list[str] = field(default_factory=lambda: ["zero", "scripted"])
    """reference drivers evaluated with --evaluate beside the models (rows ZeroDriver, ScriptedDriver); 'none' for none"""
    env_config: JsonDict = field(default_factory=dict)
    """env config keys for --evaluate, the models and the reference drivers alike: the --env-config the models were
    trained with (JSON, e.g. '{"bev_speed_channel": true}'; the train-only keys of --train-env-config stay out)"""
    threads: int = 1
    """torch CPU threads for --evaluate (1, like the evaluate CLI, so that several evaluations can share the cores)"""


def evaluate_trained(args: Args) -> None:
    """Evaluate the final models of every finished learning-curve run, and the reference drivers, on the train and
    test scenarios."""
    env_kwargs = dict(config=args.env_config) if args.env_config else None
    for driver in [d for d in args.reference_drivers if d != "none"]:
        for split, scenarios in (("train", TRAIN_MIX), ("test", TEST_MIX)):
            csv_path = os.path.join(args.eval_dir, f"{driver}_{split}.csv")
            print(f"reference driver {driver} on the {split} scenarios -> {csv_path}", flush=True)
            evaluate_models(
                driver, [], list(scenarios), args.episodes, args.eval_seeds, csv_path, env_kwargs=env_kwargs, resume=True
            )
    for algo in args.algos:
        folders = sorted(glob.glob(os.path.join(args.checkpoint_dir, f"{algo}_{args.train_env}_seed*")))
        models = []
        for folder in folders:
            state_path = os.path.join(folder, "state.json")
            steps = 0
            if os.path.exists(state_path):
                with open(state_path) as file:
                    steps = json.load(file)["env_steps"]
            if steps >= args.total_env_steps:
                models.append(os.path.join(folder, "model.zip"))
            else:
                print(f"{folder}: {steps} env steps < {args.total_env_steps}, not evaluated")
        if not models:
            continue
        for split, scenarios in (("train", TRAIN_MIX), ("test", TEST_MIX)):
            csv_path = os.path.join(args.eval_dir, f"{algo}_{split}.csv")
            print(f"{algo}: {len(models)} model(s) on the {split} scenarios -> {csv_path}", flush=True)
            evaluate_models(
                algo, models, list(scenarios), args.episodes, args.eval_seeds, csv_path, env_kwargs=env_kwargs, resume=True
            )


def _labels(episodes: Sequence[EpisodeRow]) -> list[str]:
    seen = list(dict.fromkeys(row.label for row in episodes))
    return [label for label in PAPER_ORDER if label in seen] + [label for label in seen if label not in PAPER_ORDER]


def _short(scenario: str) -> str:
    return scenario.removeprefix("SafeBEV-").removesuffix("-v0")


def scenario_means(episodes: Sequence[EpisodeRow], label: str, scenario: str) -> dict[str, float] | None:
    """Mean over runs of DS, RC, IS of one label on one scenario (None when it was not evaluated there)."""
    by_run = group_runs(episodes, scenarios=[scenario]).get(label)
    if not by_run:
        return None
    summary = summarise_seeds(by_run)
    return {key: float(np.mean(summary[key])) for key in ("DS", "RC", "IS")}


def per_scenario_table(episodes: Sequence[EpisodeRow], scenarios: Sequence[str], average: bool) -> tuple[str, dict]:
    """Markdown DS / RC / IS per scenario (and the average over them); also the numbers, label -> scenario -> metrics."""
    labels = _labels(episodes)
    columns = list(scenarios) + (["average"] if average else [])
    numbers: dict[str, dict[str, dict[str, float] | None]] = {}
    lines = [
        "| Algorithm | " + " | ".join(f"{_short(c)} {m}" for c in columns for m in ("DS (%)", "RC (%)", "IS")) + " |",
        "|---" * (3 * len(columns) + 1) + "|",
    ]
    for label in labels:
        numbers[label] = {s: scenario_means(episodes, label, s) for s in scenarios}
        found = [m for m in numbers[label].values() if m is not None]
        if average:
            numbers[label]["average"] = (
                {key: float(np.mean([m[key] for m in found])) for key in ("DS", "RC", "IS")}
                if len(found) == len(scenarios)
                else None  # an average over a subset would not be comparable
            )
        cells = []
        for column in columns:
            metrics = numbers[label][column]
            cells += ["-"] * 3 if metrics is None else [f"{metrics['DS']:.2f}", f"{metrics['RC']:.2f}", f"{metrics['IS']:.2f}"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", numbers


def _runs_note(episodes: Sequence[EpisodeRow]) -> str:
    parts = []
    for label in _labels(episodes):
        rows = [row for row in episodes if row.label == label]
        models = len({row.model for row in rows})
        seeds = sorted({row.eval_seed for row in rows})
        per = {}
        for row in rows:
            per[(row.run_key, row.scenario)] = per.get((row.run_key, row.scenario), 0) + 1
        parts.append(
            f"{label}: {models} model(s) x evaluation seeds {seeds}, {min(per.values())}-{max(per.values())} "
            f"episodes per run and scenario"
        )
    return "; ".join(parts)


def drop(train: float | None, test: float | None) -> float:
    """``100 * (train - test) / train`` (nan when either is missing or train is 0)."""
    if train is None or test is None or train == 0.0:
        return float("nan")
    return 100.0 * (train - test) / train


def usage_error(message: str) -> NoReturn:
    """Stop like a refused command line: the message on stderr, exit status 2."""
    print(f"{os.path.basename(__file__)}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def parse_args(argv: list[str] | None = None) -> Args:
    args = tyro.cli(Args, args=argv, description=__doc__)
    unknown = set(args.algos) - set(ALGORITHMS)
    if unknown:
        usage_error(f"--algos: unknown {sorted(unknown)}; choose among {list(ALGORITHMS)}")
    unknown = set(args.reference_drivers) - {*REFERENCE_DRIVERS, "none"}
    if unknown:
        usage_error(f"--reference-drivers: unknown {sorted(unknown)}; choose among {[*REFERENCE_DRIVERS, 'none']}")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.evaluate:
        th.set_num_threads(args.threads)
        evaluate_trained(args)
    paths = sorted({path for pattern in args.csv for path in glob.glob(pattern)})
    if not paths:
        usage_error(f"--csv: no file matches {args.csv}")
    episodes = read_episodes(paths)
    train_eps = [row for row in episodes if row.scenario in TRAIN_MIX]
    test_eps = [row for row in episodes if row.scenario in TEST_MIX]
    os.makedirs(args.out, exist_ok=True)
    command = "python benchmarks/tables.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    sources = f"Command: `{command.strip()}`. Sources: " + ", ".join(os.path.relpath(p) for p in paths) + "."
    written = []

    test_summary: dict[str, dict[str, list[float]]] = {}
    if test_eps:
        grouped = group_runs(test_eps)
        test_summary = {label: summarise_seeds(grouped[label]) for label in _labels(test_eps)}
        text = (
            f"# Table 1: driving performance and infractions on the test scenarios\n\n"
            f"Test scenarios pooled per run: {', '.join(s for s in TEST_MIX if any(r.scenario == s for r in test_eps))}. "
            f"Cells: mean ± std over runs (one run = one trained model x one evaluation seed). DS, RC in %; CP, CV, CO, "
            f"RI, AB per km; OR = % of the distance driven off the road. {_runs_note(test_eps)}.\n\n"
            + format_table(test_summary, columns=TABLE1_COLUMNS)
            + "\nCost per episode (same runs):\n\n"
            + format_table(test_summary, columns=("EpCost", "EpCostPerStep", "km", "episodes"))
            + f"\n{sources}\n"
        )
        written.append(_write(args.out, "table1.md", text))
        table3, test_numbers = per_scenario_table(
            test_eps, [s for s in TEST_MIX if any(r.scenario == s for r in test_eps)], False
        )
        written.append(
            _write(
                args.out,
                "table3.md",
                "# Table 3: driving performance per test scenario\n\nMeans over runs. "
                f"{_runs_note(test_eps)}.\n\n{table3}\n{sources}\n",
            )
        )
    train_numbers: dict = {}
    if train_eps:
        train_scenarios = [s for s in TRAIN_MIX if any(r.scenario == s for r in train_eps)]
        table2, train_numbers = per_scenario_table(train_eps, train_scenarios, True)
        written.append(
            _write(
                args.out,
                "table2.md",
                "# Table 2: driving performance per training scenario\n\nMeans over runs; the average is the mean "
                f"over the training scenarios. {_runs_note(train_eps)}.\n\n{table2}\n{sources}\n",
            )
        )
    if train_eps and test_eps:
        written += generalisation(args.out, train_numbers, test_numbers, test_summary, sources)
    written.append(plot_tables(args.out, test_summary, train_numbers, test_numbers if test_eps else {}))
    print("wrote " + ", ".join(written))


def _write(folder: str, name: str, text: str) -> str:
    with open(os.path.join(folder, name), "w") as file:
        file.write(text)
    print(text)
    return os.path.join(folder, name)


def generalisation(folder: str, train_numbers: dict, test_numbers: dict, test_summary: dict, sources: str) -> list[str]:
    """The DS drop from the training average to the test set and to the worst test scenario (Figure 7)."""
    labels = [label for label in train_numbers if label in test_summary]
    overall = {
        label: drop((train_numbers[label].get("average") or {}).get("DS"), float(np.mean(test_summary[label]["DS"])))
        for label in labels
    }
    test_scenarios = [s for s in next(iter(test_numbers.values()))] if test_numbers else []
    per_scenario = {
        s: {
            label: drop((train_numbers[label].get("average") or {}).get("DS"), (test_numbers[label].get(s) or {}).get("DS"))
            for label in labels
        }
        for s in test_scenarios
    }
    if not labels or not per_scenario:
        return []
    worst = max(per_scenario, key=lambda s: np.nan_to_num(np.nanmean(list(per_scenario[s].values())), nan=-np.inf))
    lines = [
        "# Generalisation: Driving Score drop from the training scenarios to the test scenarios",
        "",
        "drop = 100 * (DS_train - DS_test) / DS_train, DS_train = mean of DS over the training scenarios (Table 2), "
        "DS_test = Table 1's DS (test scenarios pooled). Positive = worse on the test set.",
        "",
        "| Algorithm | DS train | DS test | drop (%) | " + " | ".join(f"drop {_short(s)} (%)" for s in test_scenarios) + " |",
        "|---" * (4 + len(test_scenarios)) + "|",
    ]
    for label in labels:
        train_ds = (train_numbers[label].get("average") or {}).get("DS")
        lines.append(
            f"| {label} | {'-' if train_ds is None else f'{train_ds:.2f}'} | {np.mean(test_summary[label]['DS']):.2f} | "
            f"{overall[label]:.1f} | " + " | ".join(f"{per_scenario[s][label]:.1f}" for s in test_scenarios) + " |"
        )
    lines += ["", f"Largest mean drop: {worst}.", "", sources]
    md = _write(folder, "generalisation.md", "\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, values, title in (
        (axes[0], overall, "whole test set"),
        (axes[1], per_scenario[worst], f"{_short(worst)} (largest drop)"),
    ):
        ax.bar(range(len(labels)), [values[label] for label in labels], color="tab:red")
        ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right")
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.set_title(f"DS drop, {title}")
    axes[0].set_ylabel("DS drop from training average (%)")
    fig.tight_layout()
    png = os.path.join(folder, "generalisation_drop.png")
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return [md, png]


def plot_tables(folder: str, test_summary: dict, train_numbers: dict, test_numbers: dict) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 4.5))
    labels = list(test_summary)
    width = 0.25
    for k, (key, scale, name) in enumerate((("DS", 1, "DS (%)"), ("RC", 1, "RC (%)"), ("IS", 100, "100 x IS"))):
        means = [scale * np.mean(test_summary[label][key]) for label in labels]
        stds = [scale * np.std(test_summary[label][key]) for label in labels]
        axes[0].bar(np.arange(len(labels)) + (k - 1) * width, means, width, yerr=stds, capsize=3, label=name)
    axes[0].set_xticks(range(len(labels)), labels, rotation=30, ha="right")
    axes[0].set_title("Table 1: test scenarios pooled (± std over runs)")
    axes[0].legend(fontsize=8)
    for ax, numbers, title in (
        (axes[1], train_numbers, "Table 2: DS per training scenario"),
        (axes[2], test_numbers, "Table 3: DS per test scenario"),
    ):
        if not numbers:
            ax.set_visible(False)
            continue
        labels_here = list(numbers)
        columns = [c for c in next(iter(numbers.values())) if c != "average"]
        w = 0.8 / max(len(columns), 1)
        for k, column in enumerate(columns):
            values = [(numbers[label].get(column) or {}).get("DS", np.nan) for label in labels_here]
            ax.bar(np.arange(len(labels_here)) + (k - (len(columns) - 1) / 2) * w, values, w, label=_short(column))
        ax.set_xticks(range(len(labels_here)), labels_here, rotation=30, ha="right")
        ax.set_ylabel("DS (%)")
        ax.set_title(title)
        ax.legend(fontsize=8)
    fig.tight_layout()
    png = os.path.join(folder, "tables.png")
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return png


if __name__ == "__main__":
    main()
