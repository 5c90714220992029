"""Evaluate saved models on a scenario set and write the paper's Table 1 (DS, RC, IS, infractions per km).

    python -m sb3_latent_safe.evaluate --algo latent_swppo --model runs/seed0/model.zip runs/seed1/model.zip \\
        --scenarios test --episodes 20 --seeds 0 1 2

Any model saved by an algorithm of ``sb3_latent_safe.algorithms.ALGORITHMS`` (ours or stock SB3) is rebuilt with
the observation pipeline it was trained with: the latent agents (``RECURRENT_ALGORITHMS``) get single frames and
carry their latent state through ``predict(obs, state, episode_start)``; the model-free ones get ``VecFrameStack``
over ``make_cost_vec_env`` as in ``sb3_latent_safe.train``, with the number of stacked frames read from the
model's observation space (``--n-stack`` to force it).

``--algo zero`` / ``--algo scripted`` (no ``--model``) evaluate the reference drivers the same way: the zero
action, and the privileged route follower of ``sb3_latent_safe.envs.scripted``, the yardsticks for the tables.

``--scenarios`` is ``train`` (the training scenarios), ``test`` (the held-out ones) or a list of env ids. Every
scenario runs ``--episodes`` episodes per evaluation seed; episode ``k`` under evaluation seed ``s`` resets the env
with seed ``1_000_000 + 10_000 * s + k``, so every model sees the same episodes. A *run* is one (model, evaluation
seed) pair; Table 1 pools a run's episodes over all scenarios and shows ``mean ± std`` over runs. Give one model
per training seed to get the spread over training seeds (times the evaluation seeds).

Outputs, in ``--out``: ``<label>.csv``, one row per episode (schema in ``sb3_latent_safe.evaluation.results``),
written as episodes finish, and ``<label>.md``, Table 1 plus DS / RC / IS per scenario. ``--resume`` keeps the
episodes already in the CSV and runs only the missing ones.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import zipfile
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack, VecTransposeImage
from tqdm.auto import tqdm

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.algorithms import ALGORITHMS, RECURRENT_ALGORITHMS, get_algorithm
from sb3_latent_safe.common.monitor import make_cost_vec_env
from sb3_latent_safe.envs import ENV_IDS, TEST_MIX, TRAIN_MIX
from sb3_latent_safe.envs.scripted import ScriptedDriver, ZeroDriver
from sb3_latent_safe.evaluation.metrics import TABLE1_COLUMNS, EpisodeRecord, format_table, summarise_seeds
from sb3_latent_safe.evaluation.results import episode_row, group_runs, read_episodes, write_episodes

__all__ = [
    "REFERENCE_DRIVERS",
    "SCENARIO_SETS",
    "EvaluationError",
    "evaluate_models",
    "load_model",
    "main",
    "make_eval_env",
    "markdown_report",
    "reset_seed",
    "resolve_scenarios",
    "run_episode",
]

#: ``--scenarios`` shorthands
SCENARIO_SETS = {"train": TRAIN_MIX, "test": TEST_MIX}
#: ``--algo`` names of the reference drivers (no model): ``zero`` keeps speed and wheels straight, ``scripted`` is the
#: privileged route follower of ``sb3_latent_safe.envs.scripted`` (it reads the simulator state)
REFERENCE_DRIVERS = {"zero": (ZeroDriver, "ZeroDriver"), "scripted": (ScriptedDriver, "ScriptedDriver")}
EVAL_SEED_BASE = 1_000_000
EVAL_SEED_STRIDE = 10_000


class EvaluationError(ValueError):
    """A bad input to the evaluation (unknown algorithm or scenario, unreadable model, mismatched spaces)."""


def reset_seed(eval_seed: int, episode: int) -> int:
    """
    The env reset seed of episode ``episode`` under evaluation seed ``eval_seed`` (the same for every scenario
    and model, so that all models are evaluated on the same episodes).

    :param eval_seed: evaluation seed, >= 0
    :param episode: episode index, in ``[0, 10_000)``
    :return: ``1_000_000 + 10_000 * eval_seed + episode``
    """
    if eval_seed < 0:
        raise EvaluationError(f"evaluation seeds must be >= 0, got {eval_seed}")
    if not 0 <= episode < EVAL_SEED_STRIDE:
        raise EvaluationError(f"episode index must be in [0, {EVAL_SEED_STRIDE}), got {episode}")
    return EVAL_SEED_BASE + EVAL_SEED_STRIDE * eval_seed + episode


def resolve_scenarios(spec: Sequence[str]) -> list[str]:
    """
    ``["train"]`` / ``["test"]`` -> the scenario ids of that set; otherwise the ids themselves, checked.

    :param spec: the ``--scenarios`` values
    :return: env ids, in order, without duplicates
    :raises EvaluationError: an id that is neither a set name nor a registered env id
    """
    ids: list[str] = []
    for item in spec:
        for env_id in SCENARIO_SETS.get(item, (item,)):
            if env_id not in gym.registry:
                raise EvaluationError(f"--scenarios: unknown env id {env_id!r}; give 'train', 'test' or ids among {ENV_IDS}")
            if env_id not in ids:
                ids.append(env_id)
    if not ids:
        raise EvaluationError("--scenarios is empty: give 'train', 'test' or env ids")
    return ids


def load_model(algo: str, path: str, device: str = "cpu") -> BaseAlgorithm:
    """
    Load a model saved by ``ALGORITHMS[algo].save``.

    :param algo: key of ``ALGORITHMS``
    :param path: the ``.zip`` file (the suffix may be omitted, as for SB3's ``load``)
    :param device: torch device
    :return: the model
    :raises EvaluationError: unknown algorithm, missing file, or a file this algorithm cannot load
    """
    try:
        cls = get_algorithm(algo)
    except ValueError as error:
        raise EvaluationError(str(error)) from None
    file = path if os.path.isfile(path) else path + ".zip"
    if not os.path.isfile(file):
        raise EvaluationError(f"model file not found: {path!r}")
    if not zipfile.is_zipfile(file):
        raise EvaluationError(f"{file!r} is not a saved SB3 model (not a zip archive): the file is corrupt or of another kind")
    try:
        return cls.load(file, device=device)
    except Exception as error:  # SB3 raises many kinds (KeyError, pickle, RuntimeError on state dicts)
        raise EvaluationError(
            f"could not load {file!r} as a {cls.__name__} model (--algo {algo}): {type(error).__name__}: {error}. "
            "Check that --algo names the algorithm that saved it and that the file is complete."
        ) from error


def _channels(space: spaces.Box, channels_first: bool) -> int:
    return int(space.shape[0] if channels_first else space.shape[-1])


def make_eval_env(
    env_id: str,
    algo: str,
    model: BaseAlgorithm,
    n_stack: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """
    One env of ``env_id`` with the observation pipeline ``model`` was trained with.

    Recurrent (latent) algorithms get single frames; the others ``VecFrameStack`` with ``n_stack`` frames (when
    None: the model's image channels / the env's). The frames are transposed to channel-first when the model's
    space is (SB3 trains image policies through ``VecTransposeImage``).

    :param env_id: gymnasium id
    :param algo: key of ``ALGORITHMS``
    :param model: the loaded model
    :param n_stack: frames to stack for a model-free algorithm (None: from the spaces)
    :param env_kwargs: passed to ``gym.make``
    :return: the vectorised env (1 env)
    :raises EvaluationError: the env's observations, after the pipeline, do not match the model's space
    """
    env: VecEnv = make_cost_vec_env(env_id, n_envs=1, env_kwargs=env_kwargs)
    frame_space = env.observation_space
    model_space = model.observation_space
    if algo in RECURRENT_ALGORITHMS:
        if n_stack not in (None, 1):
            env.close()
            raise EvaluationError(f"--n-stack {n_stack}: {algo} acts from single frames (it keeps a latent state)")
        n_stack = 1
    elif n_stack is None:
        if isinstance(frame_space, spaces.Box) and is_image_space(frame_space) and isinstance(model_space, spaces.Box):
            frame_channels = _channels(frame_space, is_image_space_channels_first(frame_space))
            model_channels = 0
            if len(model_space.shape) == 3:
                model_channels = _channels(model_space, is_image_space_channels_first(model_space))
            n_stack = model_channels // frame_channels if model_channels % frame_channels == 0 else 0
            n_stack = max(n_stack, 1)
        else:
            n_stack = 1
    elif n_stack < 1:
        env.close()
        raise EvaluationError(f"--n-stack must be >= 1, got {n_stack}")
    if n_stack > 1:
        env = VecFrameStack(env, n_stack=n_stack)
    space = env.observation_space
    channel_last = isinstance(space, spaces.Box) and is_image_space(space) and not is_image_space_channels_first(space)
    shape = space.shape or ()
    if space != model_space and channel_last and shape[-1:] + shape[:2] == (model_space.shape or ()):
        env = VecTransposeImage(env)
    if env.observation_space != model_space:
        found = env.observation_space
        env.close()
        raise EvaluationError(
            f"the model's observation space {model_space} does not match {env_id}'s {found} "
            f"(with env_kwargs {env_kwargs or {}}, {n_stack} stacked frame(s)): evaluate on the env configuration "
            "the model was trained with (--env-kwargs, e.g. the same bev_size) and the same frame stacking (--n-stack)"
        )
    if env.action_space != model.action_space:
        found_action = env.action_space
        env.close()
        raise EvaluationError(f"the model's action space {model.action_space} does not match {env_id}'s {found_action}")
    return env


def run_episode(model: BaseAlgorithm, env: VecEnv, seed: int, deterministic: bool = True) -> EpisodeRecord:
    """
    Run one episode of ``env`` (reset with ``seed``) and return its record.

    The latent state of recurrent policies is carried through ``predict(obs, state, episode_start)``; other
    policies ignore both arguments.

    :param model: the agent
    :param env: a 1-env VecEnv from :func:`make_eval_env`
    :param seed: the reset seed
    :param deterministic: act with the mean action
    :return: the episode's record (``episode_return`` included)
    """
    env.seed(seed)
    obs = env.reset()
    state = None
    episode_start = np.ones((1,), dtype=bool)
    infos: list[dict[str, Any]] = []
    rewards: list[float] = []
    while True:
        action, state = model.predict(
            obs, state=state, episode_start=episode_start, deterministic=deterministic  # type: ignore[arg-type]
        )
        obs, reward, dones, step_infos = env.step(action)
        infos.append(step_infos[0])
        rewards.append(float(reward[0]))
        episode_start = dones
        if dones[0]:
            return EpisodeRecord.from_infos(infos, rewards=rewards)


def run_driver_episode(env: gym.Env, driver: Any, seed: int) -> EpisodeRecord:
    """
    One episode of a reference driver on a plain gymnasium env (reset with ``seed``).

    :param env: the env the driver was built on
    :param driver: a callable ``obs -> action``
    :param seed: the reset seed
    :return: the episode's record
    """
    obs, _ = env.reset(seed=seed)
    infos: list[dict[str, Any]] = []
    rewards: list[float] = []
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(driver(obs))
        infos.append(info)
        rewards.append(float(reward))
    return EpisodeRecord.from_infos(infos, rewards=rewards)


def evaluate_models(
    algo: str,
    model_paths: Sequence[str],
    scenarios: Sequence[str],
    episodes: int,
    eval_seeds: Sequence[int],
    csv_path: str,
    label: str | None = None,
    n_stack: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    deterministic: bool = True,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
) -> str:
    """
    Evaluate every model on every scenario and evaluation seed, appending one CSV row per episode as it ends.

    :param algo: key of ``ALGORITHMS``, or of :data:`REFERENCE_DRIVERS` (then ``model_paths`` must be empty)
    :param model_paths: one saved model per training seed
    :param scenarios: env ids
    :param episodes: episodes per (model, evaluation seed, scenario)
    :param eval_seeds: evaluation seeds
    :param csv_path: per-episode CSV
    :param label: the name in tables (default: the algorithm's class name)
    :param n_stack: see :func:`make_eval_env`
    :param env_kwargs: passed to ``gym.make``
    :param deterministic: act with the mean action
    :param device: torch device
    :param resume: keep the episodes already in ``csv_path`` (same label, model, seed, env, episode) and skip them
    :param progress: show a progress bar
    :return: the label
    """
    if episodes < 1:
        raise EvaluationError(f"--episodes must be >= 1, got {episodes}")
    driver_cls = None
    if algo in REFERENCE_DRIVERS:
        if model_paths:
            raise EvaluationError(f"--algo {algo} is a reference driver: it takes no --model")
        driver_cls, default_label = REFERENCE_DRIVERS[algo]
        model_paths = [""]
    elif not model_paths:
        raise EvaluationError("--model: give at least one saved model")
    if not eval_seeds:
        raise EvaluationError("--seeds: give at least one evaluation seed")
    for seed in eval_seeds:
        reset_seed(seed, episodes - 1)  # validates the range
    if driver_cls is None:
        models: list[Any] = [load_model(algo, path, device) for path in model_paths]  # fail early, before any episode
        default_label = type(models[0]).__name__
    else:
        models = [None]
    label = label or default_label

    done: set[tuple[str, str, int, str, int]] = set()
    if resume and os.path.exists(csv_path):
        done = {(r.label, r.model, r.eval_seed, r.env_id, r.episode) for r in read_episodes(csv_path)}
    elif os.path.exists(csv_path):
        os.remove(csv_path)

    total = len(models) * len(eval_seeds) * len(scenarios) * episodes
    bar = tqdm(total=total, desc=label, unit="ep", disable=not progress, file=sys.stderr)
    for index, (path, model) in enumerate(zip(model_paths, models, strict=True)):
        for env_id in scenarios:
            env: VecEnv | gym.Env
            if driver_cls is None:
                env = make_eval_env(env_id, algo, model, n_stack=n_stack, env_kwargs=env_kwargs)
            else:
                env = gym.make(env_id, **(env_kwargs or {}))
                driver = driver_cls(env)
            try:
                for eval_seed in eval_seeds:
                    for episode in range(episodes):
                        if (label, path, eval_seed, env_id, episode) in done:
                            bar.update(1)
                            continue
                        seed = reset_seed(eval_seed, episode)
                        if isinstance(env, VecEnv):
                            record = run_episode(model, env, seed, deterministic=deterministic)
                        else:
                            record = run_driver_episode(env, driver, seed)
                        row = episode_row(
                            record,
                            algo=algo,
                            label=label,
                            model=path,
                            run=f"{index}/{eval_seed}",
                            env_id=env_id,
                            eval_seed=eval_seed,
                            episode=episode,
                            reset_seed=seed,
                        )
                        write_episodes(csv_path, [row], append=True)
                        bar.set_postfix(scenario=record.scenario.removeprefix("SafeBEV-"), DS=f"{row['DS']:.1f}")
                        bar.update(1)
            finally:
                env.close()
    bar.close()
    return label


def markdown_report(csv_paths: str | Sequence[str], title: str | None = None) -> str:
    """
    Table 1 (all scenarios pooled per run, ``mean ± std`` over runs) and DS / RC / IS per scenario, from
    per-episode CSVs.

    :param csv_paths: one or several CSVs of :func:`evaluate_models`
    :param title: a heading line
    :return: markdown
    """
    episodes = read_episodes(csv_paths)
    if not episodes:
        raise EvaluationError(f"{csv_paths}: no episodes")
    grouped = group_runs(episodes)
    scenarios = list(dict.fromkeys(row.scenario for row in episodes))
    lines = [f"## {title}", ""] if title else []
    runs = {label: len(by_run) for label, by_run in grouped.items()}
    per_run_counts = {(row.label, row.run_key) for row in episodes}
    lines += [
        f"Scenarios: {', '.join(scenarios)}. Episodes: {len(episodes)} "
        f"({', '.join(f'{label}: {n} run(s)' for label, n in runs.items())}; a run is one (model, evaluation seed) "
        f"pair, {len(per_run_counts)} in all). Cells: mean ± std over runs (population std). DS, RC in %; "
        "CP, CV, CO, RI, AB, OR per km driven.",
        "",
        format_table({label: summarise_seeds(by_run) for label, by_run in grouped.items()}, columns=TABLE1_COLUMNS),
    ]
    lines += ["Cost and distance (same runs):", ""]
    lines.append(
        format_table(
            {label: summarise_seeds(by_run) for label, by_run in grouped.items()},
            columns=("EpCost", "EpCostPerStep", "km", "episodes"),
        )
    )
    header = "| Algorithm | " + " | ".join(f"{s.removeprefix('SafeBEV-')} {m}" for s in scenarios for m in ("DS", "RC", "IS"))
    lines += ["Per scenario (mean over runs):", "", header + " |", "|---" * (3 * len(scenarios) + 1) + "|"]
    for label in grouped:
        cells = []
        for scenario in scenarios:
            by_run = group_runs(episodes, scenarios=[scenario]).get(label)
            if not by_run:
                cells += ["", "", ""]
                continue
            summary = summarise_seeds(by_run)
            cells += [f"{np.mean(summary[key]):.2f}" for key in ("DS", "RC", "IS")]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _json_dict(text: str) -> dict[str, Any]:
    value = json.loads(text)
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_latent_safe.evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--algo",
        required=True,
        help=f"algorithm that saved the model(s): one of {', '.join(ALGORITHMS)}; or a reference driver, "
        f"{', '.join(REFERENCE_DRIVERS)} (no --model)",
    )
    parser.add_argument("--model", nargs="+", default=None, help="saved model(s), one per training seed")
    parser.add_argument("--scenarios", nargs="+", default=["test"], help="'train', 'test' (default) or env ids")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per scenario and evaluation seed (default 20)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="evaluation seeds (default 0 1 2)")
    parser.add_argument("--label", default=None, help="row name in the tables (default: the algorithm's class name)")
    parser.add_argument("--out", default="eval_results", help="output folder for <label>.csv and <label>.md")
    parser.add_argument(
        "--n-stack", type=int, default=None, help="frames to stack, model-free agents (default: from the model)"
    )
    parser.add_argument(
        "--env-kwargs", type=_json_dict, default=None, help='gym.make kwargs, JSON: \'{"config": {"bev_size": 32}}\''
    )
    parser.add_argument("--stochastic", action="store_true", help="sample actions (default: deterministic)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--resume", action="store_true", help="keep the episodes already in <label>.csv")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    if args.algo in REFERENCE_DRIVERS:
        default_label = REFERENCE_DRIVERS[args.algo][1]
    else:
        try:
            default_label = get_algorithm(args.algo).__name__
        except ValueError as error:
            parser.exit(2, f"{parser.prog}: error: --algo: {error} Reference drivers (no --model): zero, scripted.\n")
    try:
        scenarios = resolve_scenarios(args.scenarios)
        label = args.label or default_label
        csv_path = os.path.join(args.out, f"{label}.csv")
        evaluate_models(
            args.algo,
            args.model or [],
            scenarios,
            args.episodes,
            args.seeds,
            csv_path,
            label=label,
            n_stack=args.n_stack,
            env_kwargs=args.env_kwargs,
            deterministic=not args.stochastic,
            device=args.device,
            resume=args.resume,
            progress=not args.no_progress,
        )
    except EvaluationError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    command = "python -m sb3_latent_safe.evaluate " + shlex.join(sys.argv[1:] if argv is None else argv)
    report = markdown_report(csv_path, title=f"{label} on {', '.join(scenarios)}")
    report += f"\nCommand: `{command}`\n"
    with open(os.path.join(args.out, f"{label}.md"), "w") as file:
        file.write(report)
    print(report)
    print(f"episodes: {csv_path}\ntables: {os.path.join(args.out, label + '.md')}")


if __name__ == "__main__":
    main()
