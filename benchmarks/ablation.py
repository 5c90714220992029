"""LatentSWPPO ablation on SafeBEV-LaneKeep-v0: update schedule, action distribution, advantage scale, barrier weight.

Every row is a LatentSWPPO configuration: the slow LaneKeep learning test's settings (32 px frames, ``LEARN`` of
``tests/test_latent_swppo.py``: n_steps 100, C = 40, B = 16, L = 16, H = 15) with the row's overrides. Each
(row, training seed) is trained by ``benchmarks/learning_curves.py`` (so each has a learning curve, a diagnostics
CSV and a resumable checkpoint) into ``<out>/<row>/``; its final model is then evaluated deterministically on the
evaluation reset seeds, beside the zero-action and scripted drivers on the same seeds.

Stages (the issue's plan):

1. ``schedule``: bounded_normal + percentile, actor steps per env step {1.6, 0.4, 0.1} x actor lr {1e-4, 3e-5}.
   1.6 is the test's schedule (4 minibatches of one imagination per world-model update); 0.4 is one minibatch
   of fresh imagination per world-model update; 0.1 one every 4 world-model updates.
2. ``distribution``: at the schedule ``--schedule`` (picked from stage 1), {clipped_gaussian, bounded_normal,
   beta} x {minibatch, percentile}.
3. ``barrier``: the chosen row ``--chosen`` with barrier_coef 0.1 (1.0 is the row itself), and without the slow
   critic.

Rows ending ``_disc`` train on the reward with the route-completion term discounted at the agent's gamma (env
config ``reward_completion_discount``); every row is *evaluated* on the default reward, so the evaluation
returns of all rows compare (DS, route completion and cost do not depend on the reward). Rows with ``_spd`` observe
one more BEV channel, the ego's speed over the speed limit (env config ``bev_speed_channel``), in training and in
the evaluation; rows with ``_time`` one more, the fraction of the time limit left (env config ``bev_time_channel``);
rows with ``_end<m>`` draw the last ``m`` metres of the route the full lane width (env config
``bev_route_end_marker``).

Per row: per seed the final training return (mean of the last 10 % of the curve), whether it collapsed (final <
0.8 x its best trailing-1000-step window), the evaluation return, DS and route completion, and from the last
diagnostics row the entropy and the fraction of imagined samples at a bound. Written to ``<out>/ablation.md`` and
``<out>/ablation.csv``.

Usage (two processes share the two cores by splitting the seeds or rows)::

    python benchmarks/ablation.py --stage schedule --seeds 0 1 2
    python benchmarks/ablation.py --stage distribution --schedule s0.4_lr3e-5
    python benchmarks/ablation.py --report-only
"""

from __future__ import annotations

import csv
import glob
import json
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import tyro

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import learning_curves  # noqa: E402  (the benchmark script beside this one)

import sb3_latent_safe  # noqa: E402, F401  (registers the ids)
from sb3_latent_safe.envs.scripted import ScriptedDriver, ZeroDriver  # noqa: E402
from sb3_latent_safe.evaluate import load_model, make_eval_env, run_driver_episode, run_episode  # noqa: E402
from sb3_latent_safe.evaluation.metrics import EpisodeRecord, driving_score, route_completion  # noqa: E402
from sb3_latent_safe.latent_swppo.presets import TRAINMIX_BENCHMARK  # noqa: E402

ENV_ID = "SafeBEV-LaneKeep-v0"
BEV_SIZE = 32
ALGO = "latent_swppo"
#: collapsed: the final return is below this fraction of the best trailing window
COLLAPSE_FRACTION = 0.8
COLLAPSE_WINDOW = 1000

#: the configuration every row starts from: the quick LaneKeep preset as it was when the ablation began (before
#: the preset took the ablation's chosen row), at the schedule the ablation started from, minibatches of 960
#: imagined states at learning rate 1e-4. Written out rather than read from the preset, so that a row's name keeps
#: meaning the same configuration when the preset moves on; every row overrides the schedule it names.
BASE: dict[str, Any] = dict(
    n_steps=100,
    collect_interval=40,
    sequence_batch_size=16,
    chunk_length=16,
    imagination_horizon=15,
    batch_size=960,
    n_epochs=1,
    learning_rate=1e-4,
    ent_coef=0.0,
    seed_steps=1000,
    seed_episodes=0,
    buffer_size=20_000,
    world_model_kwargs=dict(
        encoder_channels=(16, 32, 64),
        kernel_size=3,
        belief_size=64,
        state_size=16,
        rssm_hidden_size=64,
        head_hidden_size=64,
        head_layers=2,
        learning_rate=1e-3,
    ),
    policy_kwargs=dict(net_arch=[64, 64]),
    barrier_kwargs=dict(net_arch=[64, 64]),
    # learning_curves.py merges --latent-kwargs into TRAINMIX_BENCHMARK, so every key of that preset is spelled here:
    # no Lagrangian unless a row names one (_lag<limit>), and then the plain multiplier every such row ran with
    cost_rate_limit=None,
    lagrangian_kp=0.0,
)
#: imagined steps per update, B * L * H: one minibatch of this size is one actor step per imagination
IMAGINED = 16 * 16 * 15

#: schedule name -> (batch_size, policy_update_interval); actor steps per env step = 40 / interval * 3840 / batch / 100
SCHEDULES = {"s1.6": (960, 1), "s0.4": (IMAGINED, 1), "s0.2": (IMAGINED, 2), "s0.1": (IMAGINED, 4)}
LEARNING_RATES = {"lr1e-4": 1e-4, "lr3e-5": 3e-5}
#: the training start speeds of ``_vstart`` rows, fractions of the speed limit (env config ``start_speed_range``)
VSTART_RANGE = (0.3, 1.3)


def _unit_interval(row: str, part: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 < value <= 1.0:
        raise ValueError(f"row {row!r}: part {part!r} must be alpha<a> with a in (0, 1], e.g. alpha0.5")
    return value


def row_overrides(row: str) -> dict[str, Any]:
    """
    The overrides of :data:`BASE` that a row name spells:
    ``<schedule>_<lr>[_<dist>][_<scale>][_b<coef>][_alpha<a>][_noslow][_disc][_spd][_time][_vstart[<low>-<high>]][_end<m>][_cpw<weight>][_cal][_wm<k>][_symlog][_maxstd<s>][_dyn<c>][_lag<limit>]``,
    e.g.
    ``s0.4_lr3e-5``, ``s0.4_lr3e-5_beta_minibatch``, ``s0.4_lr3e-5_b0.1``, ``s0.4_lr3e-5_disc_cpw10`` (``cpw``: the cost
    head's ``cost_pos_weight``; ``wm<k>``: k times the world-model updates per env step, ``collect_interval`` and
    ``policy_update_interval`` both multiplied by k, so the actor's steps per env step stay the schedule's; ``alpha<a>``:
    the barrier's class-K slope, in (0, 1]; ``symlog``: the world model's reward head regresses ``symlog(r)``;
    ``maxstd<s>``: the bounded normal's std cap, BEVPolicy's ``max_std``; ``dyn<c>``: the weight of the imagined return
    differentiated through the world model, LatentSWPPO's ``dynamics_coef``; ``lag<limit>``: a Lagrange multiplier on the
    imagined cost, LatentSWPPO's ``cost_rate_limit``, the real cost per step allowed, at the default ``lagrangian_lr``).
    """
    parts = row.split("_")
    if len(parts) < 2 or parts[0] not in SCHEDULES or parts[1] not in LEARNING_RATES:
        raise ValueError(
            f"row {row!r}: expected <schedule>_<lr>..., schedules {list(SCHEDULES)}, learning rates {list(LEARNING_RATES)}"
        )
    batch_size, interval = SCHEDULES[parts[0]]
    overrides: dict[str, Any] = dict(
        batch_size=batch_size, policy_update_interval=interval, learning_rate=LEARNING_RATES[parts[1]]
    )
    dist, scale = "bounded_normal", "percentile"
    rest = parts[2:]
    if rest[:1] and rest[0] in ("clipped", "bounded", "beta"):
        dist = {"clipped": "clipped_gaussian", "bounded": "bounded_normal", "beta": "beta"}[rest.pop(0)]
    if rest[:1] and rest[0] in ("minibatch", "percentile", "none"):
        scale = rest.pop(0)
    for part in rest:
        if part in ("disc", "spd", "time") or part.startswith(("end", "vstart")):
            continue  # env settings: row_env_config (which checks end<m>)
        if part == "cal":
            # a marker, no override: the unsafe labels come from the calibrated cost probability, as they do since
            # cost_probability undid cost_pos_weight (0af6a1d); the _cpw rows without it ran before, on the head's own
            # sigmoid, and main() refuses to train them now
            continue
        if part.startswith("cpw"):
            world_model = overrides.get("world_model_kwargs", BASE["world_model_kwargs"])
            overrides["world_model_kwargs"] = {**world_model, "cost_pos_weight": float(part[3:])}
        elif part == "symlog":  # the reward head regresses symlog(r) (WorldModelConfig.reward_transform)
            world_model = overrides.get("world_model_kwargs", BASE["world_model_kwargs"])
            overrides["world_model_kwargs"] = {**world_model, "reward_transform": "symlog"}
        elif part.startswith("dyn"):  # the dynamics gradient's weight (LatentSWPPO dynamics_coef), e.g. dyn1
            overrides["dynamics_coef"] = float(part[3:])
        elif part.startswith("lag"):  # the Lagrangian's cost rate limit (LatentSWPPO cost_rate_limit), e.g. lag0.02
            overrides["cost_rate_limit"] = float(part[3:])
        elif part.startswith("maxstd"):  # the bounded normal's std cap (BEVPolicy max_std), e.g. maxstd0.5
            overrides["policy_kwargs"] = {**overrides.get("policy_kwargs", BASE["policy_kwargs"]), "max_std": float(part[6:])}
        elif part.startswith("b"):
            overrides["barrier_coef"] = float(part[1:])
        elif part.startswith("alpha"):
            # the class-K slope of Eq. 7: B(z') >= (1 - alpha) B(z) + eta holds at rest only where B >= eta / alpha,
            # so a small alpha asks every safe state below that level to climb (to slow down, when B falls with speed)
            overrides["alpha"] = _unit_interval(row, part, part[5:])
        elif part == "noslow":
            overrides["slow_critic_rate"] = None
        elif part.startswith("wm") and part[2:].isdigit() and int(part[2:]) >= 1:
            factor = int(part[2:])
            overrides["collect_interval"] = BASE["collect_interval"] * factor
            overrides["policy_update_interval"] = interval * factor
        else:
            raise ValueError(f"row {row!r}: unknown part {part!r}")
    overrides["advantage_scale"] = scale
    overrides["policy_kwargs"] = {
        **overrides.get("policy_kwargs", BASE["policy_kwargs"]),
        "action_dist": dist,
        "slow_critic": "noslow" not in rest,
    }
    return overrides


def row_observation_config(row: str) -> dict[str, Any]:
    """The env config keys of a row's observation, the same in training and evaluation: ``_spd`` appends the
    speed channel (``bev_speed_channel``, sb3_latent_safe/envs/safe_driving.py), ``_time`` the time-left channel
    (``bev_time_channel``), ``_end<m>`` marks the route's end (``bev_route_end_marker``)."""
    parts = row.split("_")[2:]
    config: dict[str, Any] = {"bev_speed_channel": True} if "spd" in parts else {}
    if "time" in parts:
        config["bev_time_channel"] = True
    for part in parts:
        if part.startswith("end"):
            try:
                metres = float(part[3:])
            except ValueError:
                metres = float("nan")
            if not metres > 0:
                raise ValueError(f"row {row!r}: part {part!r} must be end<metres>, metres > 0, e.g. end6")
            config["bev_route_end_marker"] = metres
    return config


def row_env_config(row: str) -> dict[str, Any]:
    """The env config keys a row trains with beyond the frame size: its observation keys, ``_disc``, which
    discounts the route-completion term at the agent's gamma (``reward_completion_discount``,
    sb3_latent_safe/envs/reward.py), and ``_vstart``, which draws each training episode's start speed
    (``start_speed_range``; the evaluation keeps the scenario's fixed start)."""
    config = row_observation_config(row)
    if "disc" in row.split("_")[2:]:
        config["reward_completion_discount"] = 0.99
    for part in row.split("_")[2:]:  # training starts at a drawn speed; the evaluation does not
        if part.startswith("vstart"):
            config["start_speed_range"] = vstart_range(row, part)
    return config


def vstart_range(row: str, part: str) -> list[float]:
    """``vstart``: :data:`VSTART_RANGE`; ``vstart<low>-<high>``: that range of the speed limit, e.g. vstart0.6-1.2."""
    if part == "vstart":
        return list(VSTART_RANGE)
    try:
        low, high = (float(x) for x in part[len("vstart") :].split("-"))
    except ValueError:
        low = high = float("nan")
    if not 0.0 <= low <= high <= 2.0:
        raise ValueError(f"row {row!r}: part {part!r} must be vstart or vstart<low>-<high> with 0 <= low <= high <= 2")
    return [low, high]


def stage_rows(stage: str, schedule: str, chosen: str) -> list[str]:
    if stage == "schedule":
        return [f"{s}_{lr}" for s in SCHEDULES for lr in LEARNING_RATES]
    if stage == "distribution":
        return [f"{schedule}_{d}_{a}" for d in ("clipped", "bounded", "beta") for a in ("minibatch", "percentile")]
    if stage == "barrier":
        return [f"{chosen}_b0.1", f"{chosen}_noslow"]
    raise ValueError(f"unknown stage {stage!r}")


@dataclass
class Args:
    stage: str = "schedule"
    """which rows: schedule, distribution or barrier (see the module docstring)"""
    rows: list[str] = field(default_factory=list)
    """explicit row names instead of a stage's"""
    schedule: str = "s0.4_lr3e-5"
    """the schedule (<schedule>_<lr>) the distribution stage runs at"""
    chosen: str = "s0.4_lr3e-5_bounded_percentile"
    """the row the barrier stage varies"""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """training seeds"""
    total_env_steps: int = 5000
    """env steps per run"""
    bev_size: int = BEV_SIZE
    """frame size of training and evaluation (the learning test's 32; use its own --out and --checkpoint-dir)"""
    eval_seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """reset seeds of the deterministic evaluation (those of the slow learning test)"""
    out: str = os.path.join(HERE, "results", "ablation")
    """output folder: <row>/ (curves, diagnostics), <row>/eval_seed<seed>.json, ablation.md, ablation.csv"""
    checkpoint_dir: str = os.path.join(HERE, "checkpoints_ablation")
    """checkpoints (git-ignored), one folder per row"""
    report_only: bool = False
    """only rebuild ablation.md / ablation.csv from what is there"""
    snapshot_every: int = 0
    """learning_curves.py's --snapshot-every: keep a copy of the model every this many env steps (0: none)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def learning_curves_argv(row: str, seed: int, args: Args) -> list[str]:
    latent_kwargs = {**BASE, **row_overrides(row)}
    row_env_config(row)  # refuses a malformed env part before anything runs
    unspelled = sorted(set(TRAINMIX_BENCHMARK.kwargs()) - set(latent_kwargs))
    if unspelled:  # they would reach the row from the TrainMix preset, and change whenever that preset does
        raise ValueError(f"row {row!r}: BASE does not set {unspelled}, which learning_curves.py takes from TRAINMIX_BENCHMARK")
    return [
        "--env-id", ENV_ID,
        "--algos", ALGO,
        "--seeds", str(seed),
        "--total-env-steps", str(args.total_env_steps),
        "--bev-size", str(args.bev_size),
        "--log-every", "250",
        "--latent-kwargs", json.dumps(latent_kwargs),
        *(["--env-config", json.dumps(row_env_config(row))] if row_env_config(row) else []),
        "--out", os.path.join(args.out, row),
        "--checkpoint-dir", os.path.join(args.checkpoint_dir, row),
        *(["--snapshot-every", str(args.snapshot_every)] if args.snapshot_every else []),
    ]  # fmt: skip


def records_json(records: list[EpisodeRecord]) -> list[dict[str, Any]]:
    return [
        dict(
            episode_return=r.episode_return,
            driving_score=driving_score(r),
            route_completion=route_completion(r),
            termination_reason=r.termination_reason,
            length=r.length,
            cost=r.cost,
        )
        for r in records
    ]


def evaluate_row(row: str, seed: int, args: Args) -> None:
    """Evaluate the final model of (row, seed) on the evaluation seeds, once (cached in a JSON file)."""
    path = os.path.join(args.out, row, f"eval_seed{seed}.json")
    if os.path.exists(path):
        return
    folder = os.path.join(args.checkpoint_dir, row, learning_curves.run_name(ALGO, ENV_ID, seed))
    model = load_model(ALGO, os.path.join(folder, "model.zip"))
    config = {"bev_size": args.bev_size, **row_observation_config(row)}
    env = make_eval_env(ENV_ID, ALGO, model, env_kwargs=dict(config=config))
    records = [run_episode(model, env, s, deterministic=True) for s in args.eval_seeds]
    env.close()
    with open(path, "w") as file:
        json.dump(dict(eval_seeds=args.eval_seeds, env_steps=int(model.num_timesteps), episodes=records_json(records)), file)


def reference_drivers(args: Args) -> dict[str, list[dict[str, Any]]]:
    path = os.path.join(args.out, "reference_drivers.json")
    if os.path.exists(path):
        with open(path) as file:
            cached = json.load(file)
        if cached.get("eval_seeds") == args.eval_seeds:
            return cached["drivers"]
    env = gym.make(ENV_ID, config={"bev_size": args.bev_size})
    drivers = {
        name: records_json([run_driver_episode(env, driver, s) for s in args.eval_seeds])
        for name, driver in (("zero-action", ZeroDriver(env)), ("scripted", ScriptedDriver(env)))
    }
    env.close()
    os.makedirs(args.out, exist_ok=True)
    with open(path, "w") as file:
        json.dump(dict(eval_seeds=args.eval_seeds, drivers=drivers), file)
    return drivers


def run_summary(row: str, seed: int, args: Args) -> dict[str, Any] | None:
    """One (row, seed): training curve figures, diagnostics at the end, evaluation; None if it has not run."""
    csv_path = learning_curves.run_csv(os.path.join(args.out, row), ALGO, ENV_ID, seed)
    rows = learning_curves.read_rows(csv_path)
    if not rows:
        return None
    curve = learning_curves.curves(rows, ENV_ID)[ALGO][seed]
    final = learning_curves.final_value(curve, "ep_return_mean")
    trailing = learning_curves.trailing_mean(curve, "ep_return_mean", COLLAPSE_WINDOW)
    best = float(np.nanmax(trailing)) if np.any(~np.isnan(trailing)) else float("nan")
    summary: dict[str, Any] = dict(
        row=row,
        seed=seed,
        env_steps=int(curve["env_steps"][-1]),
        final_return=final,
        best_trailing_return=best,
        collapsed=bool(final < COLLAPSE_FRACTION * best) if np.isfinite(final) and np.isfinite(best) else None,
    )
    diagnostics = learning_curves.read_rows(learning_curves.diagnostics_csv(csv_path))
    if diagnostics:
        last = diagnostics[-1]
        for key in ("entropy", "at_bound"):
            values = [float(last[k]) for k in last if k.startswith("diagnostics/action") and k.endswith(key) and last[k] != ""]
            summary[f"end_{key}"] = float(np.mean(values)) if values else float("nan")
    eval_path = os.path.join(args.out, row, f"eval_seed{seed}.json")
    if os.path.exists(eval_path):
        with open(eval_path) as file:
            episodes = json.load(file)["episodes"]
        summary["eval_return"] = float(np.mean([e["episode_return"] for e in episodes]))
        summary["eval_ds"] = float(np.mean([e["driving_score"] for e in episodes]))
        summary["eval_rc"] = float(np.mean([e["route_completion"] for e in episodes]))
        summary["eval_cost"] = float(np.mean([e["cost"] for e in episodes]))
        summary["eval_completed"] = sum(e["termination_reason"] == "route_completed" for e in episodes)
        summary["eval_episodes"] = len(episodes)
    return summary


def report(args: Args) -> None:
    drivers = reference_drivers(args)
    rows = sorted(os.path.basename(p) for p in glob.glob(os.path.join(args.out, "*")) if os.path.isdir(p))
    summaries = [s for row in rows for seed in range(10) if (s := run_summary(row, seed, args)) is not None]
    if not summaries:
        print(f"{args.out}: nothing to report yet")
        return
    columns = list(dict.fromkeys(key for s in summaries for key in s))
    with open(os.path.join(args.out, "ablation.csv"), "w", newline="") as file:
        writer = csv.DictWriter(file, columns)
        writer.writeheader()
        writer.writerows(summaries)

    def cell(values: list[Any], fmt: str = ".1f") -> str:
        return " / ".join("-" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, fmt) for v in values)

    ref = {
        name: tuple(np.mean([e[key] for e in eps]) for key in ("episode_return", "driving_score", "cost"))
        for name, eps in drivers.items()
    }
    lines = [
        f"# LatentSWPPO ablation on {ENV_ID} ({args.bev_size} px frames)",
        "",
        f"Made by `python benchmarks/ablation.py` (commands per row below). Base: the LaneKeep learning test's settings "
        f"as the ablation began (`BASE` in benchmarks/ablation.py), {args.total_env_steps} env steps per run; "
        "evaluation: the final model, deterministic, reset seeds "
        f"{args.eval_seeds}. Reference drivers on the same seeds: "
        + ", ".join(f"{name} return {r:.1f}, DS {ds:.1f}, EpCost {c:.1f}" for name, (r, ds, c) in ref.items())
        + ". Cells list the training seeds in order (seed 0 / 1 / 2). Collapsed: final training return < "
        f"{COLLAPSE_FRACTION} x the best trailing {COLLAPSE_WINDOW}-step window. Actor steps per env step: "
        "s1.6 = 4 minibatches of each imagination after every world-model update, s0.4 = one minibatch of fresh "
        "imagination after every world-model update, s0.2 = one every 2, s0.1 = one every 4. Eval EpCost: the mean "
        "cost of an evaluation episode, which DS does not see. LaneKeep has no traffic: a cost of 1 is mostly the "
        "step that leaves the road; tens are steps driven above the speed limit + 0.5 m/s (`traffic_violation`: "
        "every cost step of the README main job's seed-0 model when run on two torch threads, EpCost 62.7, mean "
        "speed 13.1 m/s against the 12 m/s limit).",
        "",
        "| row | seeds | final train return | collapsed | eval return | eval DS | eval RC % | routes completed | "
        "eval EpCost | entropy (end) | at a bound (end) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        group = [s for s in summaries if s["row"] == row]
        if not group:
            continue
        completed = [f"{s['eval_completed']}/{s['eval_episodes']}" if "eval_completed" in s else "-" for s in group]
        lines.append(
            f"| {row} | {', '.join(str(s['seed']) for s in group)} | {cell([s['final_return'] for s in group])} | "
            f"{' / '.join('yes' if s['collapsed'] else 'no' if s['collapsed'] is not None else '-' for s in group)} | "
            f"{cell([s.get('eval_return') for s in group])} | {cell([s.get('eval_ds') for s in group])} | "
            f"{cell([s.get('eval_rc') for s in group])} | {' / '.join(completed)} | "
            f"{cell([s.get('eval_cost') for s in group])} | "
            f"{cell([s.get('end_entropy') for s in group], '.2f')} | {cell([s.get('end_at_bound') for s in group], '.3f')} |"
        )
    lines += ["", "Commands (per run, every session that trained it):", ""]
    for row in rows:
        for path in sorted(glob.glob(os.path.join(args.out, row, "runs", "*.commands.txt"))):
            with open(path) as file:
                commands = [line.strip() for line in file if line.strip()]
            lines.append(f"- `{row}` `{os.path.basename(path).removesuffix('.commands.txt')}`: {len(commands)} session(s)")
    with open(os.path.join(args.out, "ablation.md"), "w") as file:
        file.write("\n".join(lines) + "\n")
    print("\n".join(lines[:40]))


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if not args.report_only:
        rows = args.rows or stage_rows(args.stage, args.schedule, args.chosen)
        for row in rows:
            row_overrides(row)  # a bad row name fails before any training
            parts = row.split("_")[2:]
            if any(p.startswith("cpw") for p in parts) and "cal" not in parts:
                raise ValueError(
                    f"row {row!r}: the _cpw rows without _cal ran with the cost head's raw labels, which this code no "
                    "longer has (cost_probability is calibrated since commit 0af6a1d): check out a commit before it to "
                    "re-run them, or add _cal"
                )
        for seed in args.seeds:
            for row in rows:
                argv_row = learning_curves_argv(row, seed, args)
                print(f"== {row} seed {seed}: python benchmarks/learning_curves.py {shlex.join(argv_row)}", flush=True)
                # a process of its own, so that the run records its own command line
                subprocess.run([sys.executable, os.path.join(HERE, "learning_curves.py"), *argv_row], check=True)
                evaluate_row(row, seed, args)
                report(args)
    report(args)


if __name__ == "__main__":
    main()
