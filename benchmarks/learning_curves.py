"""Learning curves of every algorithm on one env-step budget and the same seeds (the paper's Figure 6).

Every ``log_every`` env steps of training, one CSV row, in one schema for all curves, one file per run
(``<out>/runs/<algo>_<env>_seed<seed>.csv``; the single ``<out>/learning_curves.csv`` of earlier versions is read too)::

    algo,env,seed,env_steps,wall_time_s,ep_return_mean,ep_cost_mean,cost_rate

``ep_return_mean`` / ``ep_cost_mean``: mean return / summed cost (EpCost) of the training episodes that ended since
the previous row (empty when none ended); ``cost_rate``: all cost / all env steps since the run started (CostRate,
seed-phase steps included); ``wall_time_s``: wall-clock seconds of training so far (summed over resumed sessions).

Algorithms: any key of ``sb3_latent_safe.algorithms.ALGORITHMS``. The latent agents (``RECURRENT_ALGORITHMS``) act
from single frames with ``"BEVPolicy"``; every other algorithm gets ``"CnnPolicy"`` on 4 stacked frames over
``make_cost_vec_env`` (a single frame shows no speed), as ``sb3_latent_safe.train`` and the evaluation CLI do.
Hyperparameters: ``latent_kwargs`` for the latent agents, ``on_policy_kwargs`` for PPO and every PPO subclass
(SWPPO, PPOLagrangian, RoachPPO: the same update schedule for all), ``sac_kwargs`` for SAC, then ``algo_kwargs``
(per-algorithm JSON overrides) on top.

Resumable, for runs that span several working periods: rows are appended and flushed as training goes, and every
``checkpoint_every`` env steps (right after a row) the model, its replay buffer and the logger state are saved
under ``checkpoint_dir/<algo>_<env>_seed<seed>/``. A later call with the same arguments skips finished runs,
resumes unfinished ones from their checkpoint (rows past the checkpoint are dropped; the episode in progress is
lost and the env is reset with seed ``seed + env_steps``), and restarts from scratch a run with rows but no
checkpoint (after copying its rows to ``checkpoint_dir/<run>/rows_without_checkpoint/``, and saying so). The final
checkpoint's ``model.zip`` is the trained model that ``python -m sb3_latent_safe.evaluate`` and
``benchmarks/tables.py`` evaluate; a larger ``--total-env-steps`` later extends a finished run from it.
Two processes may train different (algo, seed) pairs into the same folders at once (e.g. one per core), never the
same pair.

Evaluation and best model (``--eval-every``, env steps, default 5000; 0: off): at every multiple of it, and once
more for the final model, SB3's ``EvalCallback`` drives ``--eval-episodes`` (5) deterministic episodes on one env
built as the training env of that algorithm (same frames; stacked for the model-free ones, single frames and the
latent state for the latent ones). Episode ``k`` of every evaluation resets with seed ``--eval-seed + k``
(1_000_000_000 + k: held out, ``parse_args`` refuses seeds that a training reset could use), so every evaluation
drives the same episodes. A new best mean return saves ``checkpoint_dir/<run>/best_model.zip``; the best return and
its step are in the checkpoint's ``state.json`` (``best_eval_return``, ``best_eval_step``) and survive resume. One
row per evaluation, ``<out>/runs/<run>.eval.csv``::

    env_steps,ep_return_mean,ep_return_std,ep_cost_mean,route_progress_mean,new_best,eval_time_s

(EpCost: ``info["cost"]`` summed per episode; ``route_progress_mean``: ``info["route_progress"]`` at episode end;
``new_best``: 1 when the model was saved as the best). The evaluation leaves training as it was: its time is kept
out of ``wall_time_s``, the global RNGs (``random``, numpy, torch) are restored after it and the model's logger is
not written, so the learning-curve rows are the same with it on or off (``wall_time_s`` aside).

Per-update diagnostics, ``<out>/runs/<run>.diagnostics.csv``: one row per ``train()`` that updated the model, for
algorithms with a ``train_diagnostics`` dict (the latent agents: everything their ``train()`` logged), no file for
the others; columns ``env_steps,n_updates`` then the sorted keys (a later new key rewrites the file with the union
of the columns, earlier cells empty). A resumed run drops the rows past its checkpoint's env steps or updates.

Training episodes, ``<out>/runs/<run>.episodes.csv``, one row per episode that ended (the episodes behind
``ep_return_mean``, so a mix's scenarios can be told apart)::

    env_steps,scenario,return,cost,length,ended_by,route_progress

(``scenario``: ``info["scenario"]``; ``ended_by``: ``info["termination_reason"]``, ``time_limit`` for a truncation;
written with each curve row, and dropped past the checkpoint on resume as the curve rows are). The summary's table
per scenario reads them.

After every run (and with ``--plot-only``) it rewrites ``learning_curves_<env>.png`` (return, EpCost, CostRate
against env steps and against wall-clock hours; mean over seeds, band = ± 1 std over seeds) and
``summary_<env>.md`` (final return = mean of the last 10 % of a curve, mean ± std over seeds, the headline; wall
time; env steps/s; best evaluation return with its env steps per seed, and the last evaluation's return).

Usage::

    python benchmarks/learning_curves.py --env-id SafeBEV-TrainMix-v0 --total-env-steps 100000 --seeds 0 1 2
    python benchmarks/learning_curves.py --env-id SafeBEV-TrainMix-v0 --total-env-steps 15000 --eval-every 0  # no evaluation
    python benchmarks/learning_curves.py --env-id SafeBEV-TrainMix-v0 --plot-only
"""

from __future__ import annotations

import csv
import glob
import json
import os
import random
import shlex
import shutil
import sys
import time
import warnings
from dataclasses import dataclass, field, fields
from typing import Annotated, Any, NoReturn

import gymnasium as gym
import numpy as np
import torch as th
import tyro
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EvalCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.algorithms import ALGORITHMS, RECURRENT_ALGORITHMS
from sb3_latent_safe.common.monitor import make_cost_vec_env, step_cost
from sb3_latent_safe.latent_swppo.presets import TRAINMIX_BENCHMARK

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
COLUMNS = ("algo", "env", "seed", "env_steps", "wall_time_s", "ep_return_mean", "ep_cost_mean", "cost_rate")
#: the columns of ``<run>.eval.csv``, one row per evaluation
EVAL_COLUMNS = (
    "env_steps",
    "ep_return_mean",
    "ep_return_std",
    "ep_cost_mean",
    "route_progress_mean",
    "new_best",
    "eval_time_s",
)
#: the leading columns of ``<run>.diagnostics.csv``; the keys of ``model.train_diagnostics`` follow, sorted
DIAGNOSTICS_COLUMNS = ("env_steps", "n_updates")
#: the columns of ``<run>.episodes.csv``, one row per training episode (``env_steps``: when it ended)
EPISODE_COLUMNS = ("env_steps", "scenario", "return", "cost", "length", "ended_by", "route_progress")
#: issue 18's collapse check: a run collapsed if its final return < COLLAPSE_FRACTION x its best trailing window
COLLAPSE_FRACTION = 0.8
COLLAPSE_WINDOW = 1500
#: where the summary reads each run's trailing return (issue 18: PPO's final reached by 10k env steps)
EARLY_STEPS = 10_000
#: the fraction of a curve (by env steps) whose mean is the "final" value
FINAL_FRACTION = 0.1
#: the width of the summary's per-scenario bins: wide enough to hold several episodes of each TrainMix scenario
SCENARIO_BIN_STEPS = 5000


def _json_object(values: list[str]) -> dict[str, Any]:
    try:
        value = json.loads(values[0])
    except json.JSONDecodeError as error:
        raise ValueError(f"not valid JSON ({error}): {values[0]}") from None
    if not isinstance(value, dict):
        raise ValueError(f"not a JSON object: {values[0]}")
    return value


#: a dict flag, given as a JSON object (``--algo-kwargs '{"sac": {"train_freq": 4}}'``); parse_args merges it into the
#: field's default
JsonDict = Annotated[
    dict[str, Any],
    tyro.constructors.PrimitiveConstructorSpec(
        nargs=1,
        metavar="JSON",
        instance_from_str=_json_object,
        is_instance=lambda value: isinstance(value, dict),
        str_from_instance=lambda value: [json.dumps(value)],
    ),
]


@dataclass
class Args:
    env_id: str = "SafeBEV-TrainMix-v0"
    """gymnasium id of the training env"""
    algos: list[str] = field(default_factory=lambda: list(ALGORITHMS))
    """algorithms to run (keys of sb3_latent_safe.algorithms.ALGORITHMS; default: all of them)"""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """training seeds; every algorithm runs on each"""
    total_env_steps: int = 100_000
    """env-step budget of every run (the same for all algorithms)"""
    log_every: int = 500
    """env steps between two CSV rows"""
    checkpoint_every: int = 5_000
    """env steps between two checkpoints (rounded up to a multiple of log_every); 0: only the final one"""
    checkpoint_replay_buffer: bool = True
    """save the replay buffer with the checkpoint (needed to resume latent agents and SAC faithfully)"""
    snapshot_every: int = 0
    """env steps between two kept copies of the model, checkpoint_dir/<run>/snapshots/model_<env steps>.zip (rounded
    up to a multiple of log_every; for probing what a run was at a given step; training is the same with or without
    them); 0: none"""
    n_envs: int = 1
    """parallel envs (DummyVecEnv) of every algorithm"""
    n_stack: int = 4
    """stacked frames for the model-free algorithms"""
    bev_size: int = 64
    """BEV frame size in pixels (the env's ``bev_size``)"""
    env_config: JsonDict = field(default_factory=dict)
    """more env config keys for the training and evaluation envs (JSON, e.g. '{"bev_speed_channel": true}')"""
    train_env_config: JsonDict = field(default_factory=dict)
    """env config keys for the training envs only, over --env-config (JSON, e.g. '{"start_speed_range": [0.3, 1.3]}'):
    the evaluations keep the scenario's own reward and starts"""
    threads: int = 1
    """torch intra-op threads"""
    eval_every: int = 5_000
    """env steps between two evaluations of the model (deterministic, held-out seeds; best model kept); 0: none"""
    eval_episodes: int = 5
    """episodes per evaluation"""
    eval_seed: int = 1_000_000_000
    """episode k of every evaluation resets with seed eval_seed + k (held out: far from every training reset seed)"""
    latent_kwargs: JsonDict = field(default_factory=TRAINMIX_BENCHMARK.kwargs)
    """keyword arguments of LatentSWPPO and LatentPPO (JSON, merged into the CPU-sized preset TRAINMIX_BENCHMARK of
    sb3_latent_safe.latent_swppo.presets)"""
    on_policy_kwargs: JsonDict = field(default_factory=lambda: dict(n_steps=256, batch_size=64, n_epochs=4))
    """keyword arguments of stock PPO and every model-free PPO subclass (SWPPO, PPOLagrangian, RoachPPO; JSON, merged into
    them)"""
    sac_kwargs: JsonDict = field(
        default_factory=lambda: dict(
            buffer_size=50_000,
            optimize_memory_usage=True,
            replay_buffer_kwargs=dict(handle_timeout_termination=False),
            learning_starts=1000,
        )
    )
    """keyword arguments of stock SAC (50k stacked frames stored once: 2.5 GB; JSON, merged into them)"""
    algo_kwargs: JsonDict = field(default_factory=dict)
    """per-algorithm overrides, JSON ``{"algo": {...}}``, merged over the group's keyword arguments"""
    out: str = os.path.join(RESULTS, "learning_curves")
    """output folder: runs/<algo>_<env>_seed<seed>.csv, learning_curves_<env>.png, summary_<env>.md"""
    checkpoint_dir: str = os.path.join(HERE, "checkpoints")
    """where checkpoints and final models go (git-ignored)"""
    plot_only: bool = False
    """only rewrite the PNG and the summary from the CSV"""


def usage_error(message: str) -> NoReturn:
    """Stop like a refused command line: the message on stderr, exit status 2."""
    print(f"{os.path.basename(__file__)}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def parse_args(argv: list[str] | None = None) -> Args:
    defaults = Args()
    values = vars(tyro.cli(Args, args=argv, description=__doc__))
    for f in fields(Args):  # a JSON flag's keys replace the default's, the other keys stay
        if isinstance(getattr(defaults, f.name), dict):
            values[f.name] = {**getattr(defaults, f.name), **values[f.name]}
    unknown = set(values["algos"]) - set(ALGORITHMS)
    if unknown:
        usage_error(f"--algos: unknown {sorted(unknown)}; choose among {list(ALGORITHMS)}")
    unknown = set(values["algo_kwargs"]) - set(ALGORITHMS)
    if unknown:
        usage_error(f"--algo-kwargs: unknown algorithms {sorted(unknown)}; choose among {list(ALGORITHMS)}")
    if values["total_env_steps"] <= 0 or values["log_every"] <= 0 or values["checkpoint_every"] < 0:
        usage_error("--total-env-steps and --log-every must be positive, --checkpoint-every >= 0")
    if values["snapshot_every"] < 0:
        usage_error(f"--snapshot-every must be >= 0 (0: no snapshots), got {values['snapshot_every']}")
    if values["eval_every"] < 0 or values["eval_episodes"] <= 0:
        usage_error("--eval-every must be >= 0 and --eval-episodes positive")
    if values["eval_every"]:
        # training resets use seed + rank (first reset) and seed + env_steps + rank (resumed sessions)
        first, last = values["eval_seed"], values["eval_seed"] + values["eval_episodes"] - 1
        reach = values["total_env_steps"] + values["n_envs"]
        clash = [s for s in values["seeds"] if first <= s + reach and s <= last]
        if clash:
            usage_error(
                f"--eval-seed: evaluation seeds {first}-{last} overlap the reset seeds of training seeds {clash} "
                f"(seed to seed + {reach}); evaluation must be on held-out episodes"
            )
    return Args(**values)


def algo_config(algo: str, args: Args) -> tuple[str, dict[str, Any]]:
    """The policy name and keyword arguments of ``algo`` (see the module docstring)."""
    cls = ALGORITHMS[algo]
    if algo in RECURRENT_ALGORITHMS:
        policy, kwargs = "BEVPolicy", args.latent_kwargs
    elif issubclass(cls, SAC):
        policy, kwargs = "CnnPolicy", args.sac_kwargs
    elif issubclass(cls, PPO):
        policy, kwargs = "CnnPolicy", args.on_policy_kwargs
    else:
        policy, kwargs = "CnnPolicy", {}
    kwargs = {**kwargs, **args.algo_kwargs.get(algo, {})}
    policy = kwargs.pop("policy", policy)
    return policy, kwargs


def env_config(args: Args) -> dict[str, Any]:
    """The env config of every training and evaluation env: the frame size and ``--env-config``."""
    return {"bev_size": args.bev_size, **args.env_config}


def make_env(algo: str, args: Args, seed: int) -> VecEnv:
    config = {**env_config(args), **args.train_env_config}  # the training envs only: evaluations use env_config(args)
    env = make_cost_vec_env(args.env_id, n_envs=args.n_envs, seed=seed, env_kwargs=dict(config=config))
    if algo in RECURRENT_ALGORITHMS:
        return env
    return VecFrameStack(env, n_stack=args.n_stack)


class EpisodeSeeds(gym.Wrapper):
    """Reset episode ``k`` (counted from the last :meth:`restart`) with seed ``first_seed + k``, whatever seed the
    caller passes: SB3's vec envs reset unseeded after the first episode, and every evaluation must see the same
    episodes whatever the policy did in the earlier ones."""

    def __init__(self, env: gym.Env, first_seed: int):
        super().__init__(env)
        self.first_seed, self.episode = first_seed, 0

    def restart(self) -> None:
        self.episode = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        seed, self.episode = self.first_seed + self.episode, self.episode + 1
        return self.env.reset(seed=seed, options=options)


def make_eval_env(algo: str, args: Args) -> VecEnv:
    """One env built as ``make_env`` builds the training envs (frames, stacking), its episodes seeded by
    :class:`EpisodeSeeds` from ``args.eval_seed``."""
    env = make_cost_vec_env(
        args.env_id,
        n_envs=1,
        seed=args.eval_seed,
        env_kwargs=dict(config=env_config(args)),
        wrapper_class=EpisodeSeeds,
        wrapper_kwargs=dict(first_seed=args.eval_seed),
    )
    if algo in RECURRENT_ALGORITHMS:
        return env
    return VecFrameStack(env, n_stack=args.n_stack)


def make_model(algo: str, args: Args, seed: int) -> BaseAlgorithm:
    policy, kwargs = algo_config(algo, args)
    return ALGORITHMS[algo](policy, make_env(algo, args, seed), seed=seed, device="cpu", **kwargs)


def run_name(algo: str, env_id: str, seed: int) -> str:
    return f"{algo}_{env_id}_seed{seed}"


def _has_replay_buffer(model: BaseAlgorithm) -> bool:
    return isinstance(model, OffPolicyAlgorithm) or hasattr(model, "load_replay_buffer")


def replay_buffer_file(folder: str, model: BaseAlgorithm) -> str:
    # LatentSWPPO writes an .npz at the path as given; SB3's off-policy algorithms a pickle
    return os.path.join(folder, "replay_buffer.npz" if not isinstance(model, OffPolicyAlgorithm) else "replay_buffer.pkl")


def save_checkpoint(folder: str, model: BaseAlgorithm, state: dict[str, Any], replay_buffer: bool) -> None:
    """Model, replay buffer, then ``state.json`` last: a checkpoint counts only once its state file names its step."""
    os.makedirs(folder, exist_ok=True)
    model.save(os.path.join(folder, "model.tmp.zip"))
    os.replace(os.path.join(folder, "model.tmp.zip"), os.path.join(folder, "model.zip"))
    if replay_buffer and _has_replay_buffer(model):
        path = replay_buffer_file(folder, model)
        model.save_replay_buffer(path + ".tmp")  # type: ignore[attr-defined]
        written = path + ".tmp" if os.path.exists(path + ".tmp") else path + ".tmp.pkl"  # SB3 appends .pkl
        os.replace(written, path)
    with open(os.path.join(folder, "state.tmp.json"), "w") as file:
        json.dump(state, file)
    os.replace(os.path.join(folder, "state.tmp.json"), os.path.join(folder, "state.json"))


def load_checkpoint(folder: str, algo: str, args: Args, seed: int) -> tuple[BaseAlgorithm, dict[str, Any]] | None:
    """The model and logger state of a checkpoint, or None when there is none (or it is inconsistent)."""
    state_path = os.path.join(folder, "state.json")
    if not os.path.exists(state_path):
        return None
    with open(state_path) as file:
        state = json.load(file)
    env = make_env(algo, args, seed + int(state["env_steps"]))  # other episodes than the ones already seen
    model = ALGORITHMS[algo].load(os.path.join(folder, "model.zip"), env=env, device="cpu")
    if model.num_timesteps != state["env_steps"]:
        print(f"{folder}: model at {model.num_timesteps} steps, state at {state['env_steps']}: checkpoint ignored")
        env.close()
        return None
    path = replay_buffer_file(folder, model)
    if _has_replay_buffer(model) and os.path.exists(path):
        model.load_replay_buffer(path)  # type: ignore[attr-defined]
    return model, state


class CurveLogger(BaseCallback):
    """Append a CSV row every ``log_every`` env steps and checkpoint every ``checkpoint_every`` (module docstring).

    Each row opens ``csv_path``, appends and closes it, so a row is never written into a file that something else
    (a git checkout, a stash) has replaced since the run started.
    """

    def __init__(
        self,
        csv_path: str,
        algo: str,
        env_id: str,
        seed: int,
        log_every: int,
        checkpoint_every: int = 0,
        checkpoint_folder: str | None = None,
        checkpoint_replay_buffer: bool = True,
        state: dict[str, Any] | None = None,
        snapshot_every: int = 0,
    ):
        super().__init__()
        self.csv_path = csv_path
        self.algo, self.env_id, self.seed, self.log_every = algo, env_id, seed, log_every
        self.checkpoint_every = checkpoint_every
        self.checkpoint_folder = checkpoint_folder
        self.checkpoint_replay_buffer = checkpoint_replay_buffer
        self.returns: list[float] = []
        self.costs: list[float] = []
        self.episodes: list[dict[str, Any]] = []
        state = state or {}
        self.total_cost = float(state.get("total_cost", 0.0))
        self.next_row = int(state.get("next_row", log_every))
        self.next_checkpoint = int(state.get("next_checkpoint", checkpoint_every))
        self.snapshot_every = snapshot_every
        self.next_snapshot = int(state.get("next_snapshot", snapshot_every))
        self.start = time.time() - float(state.get("wall_time_s", 0.0))
        #: the best evaluation so far, written into every checkpoint: the evaluator's, or the loaded state's as it was
        self.evaluator: Evaluator | None = None
        self.carried = {key: state[key] for key in ("best_eval_return", "best_eval_step") if key in state}

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            self.total_cost += step_cost(info, "error", f"{self.algo} seed {self.seed}")
            if "episode" in info:
                self.returns.append(float(info["episode"]["r"]))
                self.costs.append(float(info["episode"]["c"]))
                self.episodes.append(self._episode_row(info))
        if self.num_timesteps >= self.next_row:
            self.write()
            while self.next_row <= self.num_timesteps:
                self.next_row += self.log_every
            if self.snapshot_every and self.num_timesteps >= self.next_snapshot:
                while self.next_snapshot <= self.num_timesteps:
                    self.next_snapshot += self.snapshot_every
                self.snapshot()
            if self.checkpoint_every and self.num_timesteps >= self.next_checkpoint:
                while self.next_checkpoint <= self.num_timesteps:
                    self.next_checkpoint += self.checkpoint_every
                self.checkpoint()
        return True

    def exclude_time(self, seconds: float) -> None:
        """Keep ``seconds`` (an evaluation) out of ``wall_time_s``."""
        self.start += seconds

    def state(self) -> dict[str, Any]:
        return dict(
            env_steps=int(self.num_timesteps),
            wall_time_s=time.time() - self.start,
            total_cost=self.total_cost,
            next_row=self.next_row,
            next_checkpoint=self.next_checkpoint,
            next_snapshot=self.next_snapshot,
            **(self.evaluator.state() if self.evaluator is not None else self.carried),
        )

    def snapshot(self) -> None:
        """The model alone, kept under ``snapshots/`` (no replay buffer, no state: not a resume point)."""
        if self.checkpoint_folder is not None:
            folder = os.path.join(self.checkpoint_folder, "snapshots")
            os.makedirs(folder, exist_ok=True)
            self.model.save(os.path.join(folder, f"model_{self.num_timesteps}.zip"))

    def checkpoint(self) -> None:
        if self.checkpoint_folder is not None:
            save_checkpoint(self.checkpoint_folder, self.model, self.state(), self.checkpoint_replay_buffer)

    def write(self) -> None:
        append_rows(self.csv_path, COLUMNS, [self._row()])
        append_rows(episodes_csv(self.csv_path), EPISODE_COLUMNS, self.episodes)
        self.returns, self.costs, self.episodes = [], [], []

    def _episode_row(self, info: dict[str, Any]) -> dict[str, Any]:
        """One training episode that ended on this step: its scenario (``info["scenario"]``: which one of a mix), its
        return, cost and length (the monitor's), why it ended, and its route progress."""
        reason = info.get("termination_reason") or ("time_limit" if info.get("TimeLimit.truncated") else "")
        progress = info.get("route_progress")
        return {
            "env_steps": self.num_timesteps,
            "scenario": info.get("scenario", ""),
            "return": round(float(info["episode"]["r"]), 4),
            "cost": round(float(info["episode"]["c"]), 4),
            "length": int(info["episode"]["l"]),
            "ended_by": reason,
            "route_progress": "" if progress is None else round(float(progress), 4),
        }

    def _row(self) -> dict[str, Any]:
        return dict(
            algo=self.algo,
            env=self.env_id,
            seed=self.seed,
            env_steps=self.num_timesteps,
            wall_time_s=round(time.time() - self.start, 1),
            ep_return_mean=round(float(np.mean(self.returns)), 4) if self.returns else "",
            ep_cost_mean=round(float(np.mean(self.costs)), 4) if self.costs else "",
            cost_rate=round(self.total_cost / max(self.num_timesteps, 1), 5),
        )


class Evaluator(EvalCallback):
    """SB3's ``EvalCallback`` on an env-step schedule that leaves training as it would be without it.

    Every ``eval_every`` env steps (multiples of it), ``n_eval_episodes`` deterministic episodes on ``eval_env``
    (restarted at its first :class:`EpisodeSeeds` seed, so every evaluation drives the same episodes); a new best
    mean return saves ``best_model.zip`` into ``best_model_save_path``. One row per evaluation goes to ``csv_path``
    (``EVAL_COLUMNS``). The evaluation touches neither the global RNGs (``random``, numpy, torch: saved and restored
    around it), nor the model's logger (a silent one stands in), nor ``wall_time_s`` (``curve_logger``'s clock is
    moved on by the evaluation's duration).
    """

    def __init__(
        self,
        eval_env: VecEnv,
        eval_every: int,
        n_eval_episodes: int,
        best_model_save_path: str,
        csv_path: str,
        curve_logger: CurveLogger,
        state: dict[str, Any] | None = None,
    ):
        super().__init__(
            eval_env,
            n_eval_episodes=n_eval_episodes,
            eval_freq=1,  # every call of super()._on_step evaluates; _on_step decides when by env steps
            best_model_save_path=best_model_save_path,
            deterministic=True,
            verbose=0,
        )
        self.eval_every, self.csv_path, self.curve_logger = eval_every, csv_path, curve_logger
        state = state or {}
        if state.get("best_eval_return") is not None:
            self.best_mean_reward = float(state["best_eval_return"])
        self.best_step: int | None = state.get("best_eval_step")
        self.last_eval_step: int | None = None
        self.eval_time_s = 0.0  # this session's evaluations
        self._returns: list[float] = []
        self._costs: list[float] = []
        self._progress: list[float] = []
        self._episode_cost = np.zeros(eval_env.num_envs)

    def _on_step(self) -> bool:
        if self.num_timesteps // self.eval_every > (self.num_timesteps - self.model.n_envs) // self.eval_every:
            return self.evaluate()
        return True

    def evaluate(self) -> bool:
        """Evaluate the model now (also called once more after training, for the final model)."""
        self.num_timesteps = self.model.num_timesteps
        start = time.time()
        rng = random.getstate(), np.random.get_state(), th.random.get_rng_state()
        cuda_rng = th.cuda.get_rng_state_all() if th.cuda.is_available() else None
        training_logger = self.model._logger
        self.model._logger = Logger(folder=None, output_formats=[])
        best_before = self.best_mean_reward
        self._returns, self._costs, self._progress = [], [], []
        self._episode_cost[:] = 0.0
        try:
            self.eval_env.env_method("restart")
            continue_training = super()._on_step()
        finally:
            self.model._logger = training_logger
            random.setstate(rng[0])
            np.random.set_state(rng[1])
            th.random.set_rng_state(rng[2])
            if cuda_rng is not None:
                th.cuda.set_rng_state_all(cuda_rng)
        new_best = self.best_mean_reward > best_before
        if new_best:
            self.best_step = int(self.num_timesteps)
        elapsed = time.time() - start
        self.write(
            dict(
                env_steps=self.num_timesteps,
                ep_return_mean=round(self.last_mean_reward, 4),
                ep_return_std=round(float(np.std(self._returns)), 4),
                ep_cost_mean=round(float(np.mean(self._costs)), 4),
                route_progress_mean=round(float(np.mean(self._progress)), 4) if self._progress else "",
                new_best=int(new_best),
                eval_time_s=round(elapsed, 2),
            )
        )
        self.last_eval_step = int(self.num_timesteps)
        elapsed = time.time() - start
        self.eval_time_s += elapsed
        self.curve_logger.exclude_time(elapsed)
        return continue_training

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        # called by evaluate_policy after every step of every env still short of its episodes
        super()._log_success_callback(locals_, globals_)
        i, info = locals_["i"], locals_["info"]
        self._episode_cost[i] += step_cost(info, "error", "evaluation")
        if locals_["done"] and "episode" in info:  # the episodes evaluate_policy counts (the env is monitored)
            self._returns.append(float(info["episode"]["r"]))
            self._costs.append(float(self._episode_cost[i]))
            self._episode_cost[i] = 0.0
            if "route_progress" in info:
                self._progress.append(float(info["route_progress"]))

    def write(self, row: dict[str, Any]) -> None:
        append_rows(self.csv_path, EVAL_COLUMNS, [row])

    def state(self) -> dict[str, Any]:
        finite = bool(np.isfinite(self.best_mean_reward))
        return dict(best_eval_return=self.best_mean_reward if finite else None, best_eval_step=self.best_step)


class DiagnosticsLogger(BaseCallback):
    """One row of ``model.train_diagnostics`` per ``train()`` that updated the model, into ``csv_path``.

    SB3's ``learn`` calls ``train()`` between two rollouts: at the start of every rollout (and at the end of
    training, after the last ``train()``) a ``model._n_updates`` past the last row's means a new update. Columns:
    ``env_steps``, ``n_updates``, then the sorted keys; a later row with new keys rewrites the file with the union of
    the columns (earlier rows' cells empty). A model without ``train_diagnostics`` writes nothing.
    """

    def __init__(self, csv_path: str, keep_up_to: int | None = None, keep_updates_up_to: int = 0):
        """``keep_up_to``: the checkpoint's env steps, rows past it (or past ``keep_updates_up_to`` updates) are dropped;
        None: a run from scratch, every earlier row is dropped."""
        super().__init__()
        self.csv_path = csv_path
        self.rows: list[dict[str, Any]] = []
        self.columns: list[str] = list(DIAGNOSTICS_COLUMNS)
        if keep_up_to is not None and os.path.exists(csv_path):
            with open(csv_path, newline="") as file:
                reader = csv.DictReader(file)
                self.columns = list(reader.fieldnames or DIAGNOSTICS_COLUMNS)
                self.rows = [
                    r for r in reader if int(r["env_steps"]) <= keep_up_to and int(r["n_updates"]) <= keep_updates_up_to
                ]
        self.rewrite()
        self.last_updates: int | None = None

    def _on_training_start(self) -> None:
        if self.last_updates is None:
            self.last_updates = int(getattr(self.model, "_n_updates", 0))

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        self.record()

    def _on_training_end(self) -> None:
        self.record()

    def record(self) -> None:
        updates = int(getattr(self.model, "_n_updates", 0))
        diagnostics = getattr(self.model, "train_diagnostics", None)
        if self.last_updates is not None and updates <= self.last_updates:
            return
        self.last_updates = updates
        if not isinstance(diagnostics, dict):
            return
        row = {"env_steps": int(self.model.num_timesteps), "n_updates": updates, **diagnostics}
        self.rows.append(row)
        keys = set(row) - set(DIAGNOSTICS_COLUMNS)
        if len(self.rows) == 1 or not keys <= set(self.columns):
            self.columns = list(DIAGNOSTICS_COLUMNS) + sorted(keys | (set(self.columns) - set(DIAGNOSTICS_COLUMNS)))
            self.rewrite()
        else:
            with open(self.csv_path, "a", newline="") as file:
                csv.DictWriter(file, self.columns, restval="").writerow(row)

    def rewrite(self) -> None:
        if not self.rows:
            if os.path.exists(self.csv_path):
                os.remove(self.csv_path)
            return
        with open(self.csv_path + ".tmp", "w", newline="") as file:
            writer = csv.DictWriter(file, self.columns, restval="")
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(self.csv_path + ".tmp", self.csv_path)


def append_rows(path: str, columns: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    """Append ``rows`` to the CSV at ``path`` (the header first if the file is new or empty); nothing if no rows.
    Opened and closed per call, so a row never lands in a file that something else (a git checkout) has replaced."""
    if not rows:
        return
    new = not os.path.exists(path) or os.path.getsize(path) == 0
    with open(path, "a", newline="") as file:
        writer = csv.DictWriter(file, columns)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def read_rows(path: str) -> list[dict[str, str]]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def run_csv(folder: str, algo: str, env_id: str, seed: int) -> str:
    """The CSV of one run: ``<out>/runs/<algo>_<env>_seed<seed>.csv`` (one file per run, so that runs of the same
    folder may go in parallel processes)."""
    return os.path.join(folder, "runs", run_name(algo, env_id, seed) + ".csv")


def all_rows(folder: str) -> list[dict[str, str]]:
    """Rows of every run under ``folder``: ``runs/*.csv``, then the single ``learning_curves.csv`` of earlier
    versions of this script for the runs that have no file of their own."""
    rows: list[dict[str, str]] = []
    for path in sorted(glob.glob(os.path.join(folder, "runs", "*.csv"))):
        if not path.endswith((".eval.csv", ".diagnostics.csv", ".episodes.csv")):
            rows += read_rows(path)
    have = {(r["algo"], r["env"], r["seed"]) for r in rows}
    rows += [r for r in read_rows(os.path.join(folder, "learning_curves.csv")) if (r["algo"], r["env"], r["seed"]) not in have]
    return rows


def migrate_legacy(folder: str, algo: str, env_id: str, seed: int) -> None:
    """Copy one run's rows from the single ``learning_curves.csv`` of earlier versions into its own file (once)."""
    path = run_csv(folder, algo, env_id, seed)
    if os.path.exists(path):
        return
    key = (algo, env_id, str(seed))
    rows = [r for r in read_rows(os.path.join(folder, "learning_curves.csv")) if (r["algo"], r["env"], r["seed"]) == key]
    if rows:
        write_rows(path, rows)


def write_rows(path: str, rows: list[dict[str, str]]) -> None:
    with open(path + ".tmp", "w", newline="") as file:
        writer = csv.DictWriter(file, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(path + ".tmp", path)


def last_step(rows: list[dict[str, str]], algo: str, env_id: str, seed: int) -> int:
    steps = [int(r["env_steps"]) for r in rows if (r["algo"], r["env"], int(r["seed"])) == (algo, env_id, seed)]
    return max(steps, default=0)


def truncate_run(path: str, algo: str, env_id: str, seed: int, keep_up_to: int) -> None:
    """Drop the rows of one run past ``keep_up_to`` env steps (all of them for 0); other runs' rows are kept."""
    rows = read_rows(path)
    kept = [
        r for r in rows if (r["algo"], r["env"], int(r["seed"])) != (algo, env_id, seed) or int(r["env_steps"]) <= keep_up_to
    ]
    if len(kept) != len(rows):
        write_rows(path, kept)


def eval_csv(path: str) -> str:
    """The evaluations of the run whose learning-curve CSV is ``path``: ``<out>/runs/<run>.eval.csv``."""
    return path.removesuffix(".csv") + ".eval.csv"


def diagnostics_csv(path: str) -> str:
    """The per-update diagnostics of the run whose learning-curve CSV is ``path``: ``<out>/runs/<run>.diagnostics.csv``."""
    return path.removesuffix(".csv") + ".diagnostics.csv"


def keep_a_copy_of_rows_without_checkpoint(path: str, folder: str) -> str | None:
    """
    Before a run with rows but no checkpoint restarts from scratch (a lost or mistyped ``--checkpoint-dir``), copy
    its learning-curve, evaluation, diagnostics and episode CSVs to ``folder/rows_without_checkpoint/<time>/`` and say so:
    the restart drops those rows from ``<out>/runs/``, the copy keeps them (out of the results, which read ``runs/``).

    :return: the folder of the copy, or None when the run had no rows
    """
    files = [f for f in (path, eval_csv(path), diagnostics_csv(path), episodes_csv(path)) if len(read_rows(f))]
    if not files:
        return None
    copy = os.path.join(folder, "rows_without_checkpoint", time.strftime("%Y%m%d-%H%M%S"))
    os.makedirs(copy, exist_ok=True)
    for file in files:
        shutil.copy2(file, copy)
    steps = max((int(r["env_steps"]) for r in read_rows(path)), default=0)
    print(
        f"{os.path.basename(path)}: rows up to {steps} env steps but no checkpoint in {folder}: the run restarts from "
        f"scratch and drops them; a copy is in {copy}",
        flush=True,
    )
    return copy


def episodes_csv(path: str) -> str:
    """The training episodes of the run whose learning-curve CSV is ``path``: ``<out>/runs/<run>.episodes.csv``."""
    return path.removesuffix(".csv") + ".episodes.csv"


def truncate_csv(path: str, keep_up_to: int) -> None:
    """Drop the rows of a one-run CSV (``env_steps`` column) past ``keep_up_to`` env steps; the file if none is left."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as file:
        reader = csv.DictReader(file)
        columns, rows = reader.fieldnames, list(reader)
    kept = [r for r in rows if int(r["env_steps"]) <= keep_up_to]
    if not kept:
        os.remove(path)
    elif len(kept) != len(rows):
        with open(path + ".tmp", "w", newline="") as file:
            writer = csv.DictWriter(file, columns)
            writer.writeheader()
            writer.writerows(kept)
        os.replace(path + ".tmp", path)


def _without_rng_side_effects(build):
    """``build()`` with the global RNGs (``random``, numpy, torch) as they were before it."""
    rng = random.getstate(), np.random.get_state(), th.random.get_rng_state()
    try:
        return build()
    finally:
        random.setstate(rng[0])
        np.random.set_state(rng[1])
        th.random.set_rng_state(rng[2])


def train_run(algo: str, seed: int, args: Args, path: str) -> None:
    """Train one (algo, seed) to the budget, resuming from its checkpoint when there is one."""
    folder = os.path.join(args.checkpoint_dir, run_name(algo, args.env_id, seed))
    with open(path.removesuffix(".csv") + ".commands.txt", "a") as file:  # every session that trained this run
        file.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  python benchmarks/learning_curves.py {shlex.join(sys.argv[1:])}\n")
    checkpoint_every = args.checkpoint_every and -(-args.checkpoint_every // args.log_every) * args.log_every
    loaded = load_checkpoint(folder, algo, args, seed)
    if loaded is None:
        keep_a_copy_of_rows_without_checkpoint(path, folder)
        truncate_run(path, algo, args.env_id, seed, keep_up_to=0)
        truncate_csv(eval_csv(path), keep_up_to=-1)
        truncate_csv(episodes_csv(path), keep_up_to=-1)
        if os.path.exists(os.path.join(folder, "best_model.zip")):
            os.remove(os.path.join(folder, "best_model.zip"))  # an earlier attempt's
        model, state = make_model(algo, args, seed), None
        remaining, reset = args.total_env_steps, True
        diagnostics = DiagnosticsLogger(diagnostics_csv(path))
    else:
        model, state = loaded
        truncate_run(path, algo, args.env_id, seed, keep_up_to=int(state["env_steps"]))
        truncate_csv(eval_csv(path), keep_up_to=int(state["env_steps"]))
        truncate_csv(episodes_csv(path), keep_up_to=int(state["env_steps"]))
        remaining, reset = max(args.total_env_steps - model.num_timesteps, 0), False
        # the update of a train() right after the checkpoint's step is not in the checkpoint: keep_updates_up_to
        diagnostics = DiagnosticsLogger(diagnostics_csv(path), int(state["env_steps"]), int(getattr(model, "_n_updates", 0)))
        print(f"{algo} seed {seed}: resuming at {model.num_timesteps} env steps", flush=True)
    logger = CurveLogger(
        path,
        algo,
        args.env_id,
        seed,
        args.log_every,
        checkpoint_every,
        folder,
        args.checkpoint_replay_buffer,
        state,
        args.snapshot_every and -(-args.snapshot_every // args.log_every) * args.log_every,
    )
    evaluator = None
    if args.eval_every and remaining > 0:
        # built as the training env is wrapped (VecTransposeImage for channel-last frames), RNGs untouched
        eval_env = _without_rng_side_effects(lambda: model._wrap_env(make_eval_env(algo, args)))
        evaluator = Evaluator(eval_env, args.eval_every, args.eval_episodes, folder, eval_csv(path), logger, state)
        logger.evaluator = evaluator
    if remaining > 0:
        # the evaluator first: an evaluation due at a checkpoint's step is in that checkpoint's state
        callbacks = [evaluator] if evaluator is not None else []
        model.learn(remaining, callback=CallbackList([*callbacks, logger, diagnostics]), reset_num_timesteps=reset)
        if evaluator is not None and evaluator.last_eval_step != model.num_timesteps:
            evaluator.evaluate()  # the final model
        if model.num_timesteps > logger.next_row - args.log_every:
            logger.write()  # the last partial interval
    save_checkpoint(folder, model, logger.state(), args.checkpoint_replay_buffer)  # the trained model
    model.get_env().close()
    if evaluator is not None:
        evaluator.eval_env.close()
    evaluated = f", evaluations {evaluator.eval_time_s:.0f} s (not in wall_time_s)" if evaluator is not None else ""
    print(f"{algo} seed {seed}: {model.num_timesteps} steps, {time.time() - logger.start:.0f} s in all{evaluated}", flush=True)


# ----- reading the curves ---------------------------------------------------------------------------------------


def curves(rows: list[dict[str, str]], env_id: str) -> dict[str, dict[int, dict[str, np.ndarray]]]:
    """algo -> seed -> column -> values in env-step order (empty cells are nan), for one env."""
    result: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    for algo in dict.fromkeys(r["algo"] for r in rows if r["env"] == env_id):
        result[algo] = {}
        for seed in sorted({int(r["seed"]) for r in rows if r["env"] == env_id and r["algo"] == algo}):
            run = sorted(
                (r for r in rows if (r["algo"], r["env"], int(r["seed"])) == (algo, env_id, seed)),
                key=lambda r: int(r["env_steps"]),
            )
            result[algo][seed] = {
                key: np.array([float(r[key]) if r[key] != "" else np.nan for r in run]) for key in COLUMNS[3:]
            }
    return result


def final_value(curve: dict[str, np.ndarray], key: str, fraction: float = FINAL_FRACTION) -> float:
    """Mean of ``key`` over the last ``fraction`` of the curve's env steps (nan cells ignored)."""
    steps = curve["env_steps"]
    values = curve[key][steps >= (1.0 - fraction) * steps[-1]]
    values = values[~np.isnan(values)]
    return float(values.mean()) if len(values) else float("nan")


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    out = np.full_like(values, np.nan)
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1) : i + 1]
        chunk = chunk[~np.isnan(chunk)]
        if len(chunk):
            out[i] = chunk.mean()
    return out


def trailing_mean(curve: dict[str, np.ndarray], key: str, window_steps: float) -> np.ndarray:
    """At every row, the mean of ``key`` over the rows of the last ``window_steps`` env steps (nan cells ignored).

    At the last row with ``window_steps = FINAL_FRACTION * last step`` this is ``final_value``."""
    steps, values = curve["env_steps"], curve[key]
    out = np.full(len(steps), np.nan)
    for i, step in enumerate(steps):
        chunk = values[: i + 1][steps[: i + 1] >= step - window_steps]
        chunk = chunk[~np.isnan(chunk)]
        if len(chunk):
            out[i] = chunk.mean()
    return out


def steps_to_reach(by_seed: dict[int, dict[str, np.ndarray]], target: float, window_steps: float) -> float:
    """First env step, among those every seed reached, at which the mean over seeds of the trailing-window return
    reaches ``target``; nan if never. With PPO's final return as ``target`` and the final window as
    ``window_steps``, PPO itself reaches it at its last step at the latest."""
    n = min(len(c["env_steps"]) for c in by_seed.values())
    steps = next(iter(by_seed.values()))["env_steps"][:n]
    per_seed = np.array([trailing_mean(c, "ep_return_mean", window_steps)[:n] for c in by_seed.values()])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-nan columns: no episode ended there yet
        mean = np.nanmean(per_seed, axis=0)
    hits = np.flatnonzero(mean >= target - 1e-9)  # PPO's own last step equals the target up to rounding
    return float(steps[hits[0]]) if len(hits) else float("nan")


def plot(folder: str, png: str, env_id: str, smooth: int = 5) -> None:
    """Return, EpCost and CostRate against env steps (top) and wall-clock hours (bottom); mean ± std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = curves(all_rows(folder), env_id)
    metrics = (("ep_return_mean", "episode return"), ("ep_cost_mean", "EpCost"), ("cost_rate", "CostRate"))
    fig, axes = plt.subplots(2, 3, figsize=(16, 8))
    for algo, by_seed in data.items():
        n = min(len(c["env_steps"]) for c in by_seed.values())  # the steps every seed reached
        steps = next(iter(by_seed.values()))["env_steps"][:n]
        hours = np.mean([c["wall_time_s"][:n] for c in by_seed.values()], axis=0) / 3600.0
        for column, (key, label) in enumerate(metrics):
            window = 1 if key == "cost_rate" else smooth  # CostRate is already cumulative
            per_seed = np.array([_smooth(c[key][:n], window) for c in by_seed.values()])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-nan columns: no episode ended there yet
                mean, std = np.nanmean(per_seed, axis=0), np.nanstd(per_seed, axis=0)
            for row, x in enumerate((steps, hours)):
                ax = axes[row, column]
                (line,) = ax.plot(x, mean, label=f"{algo} ({len(by_seed)} seeds)")
                if len(by_seed) > 1:
                    ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
                ax.set_xlabel("env steps" if row == 0 else "wall-clock hours (mean over seeds)")
                ax.set_ylabel(label)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{env_id}: training episodes; mean over seeds, band ± 1 std; return and EpCost smoothed over {smooth} rows")
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def evaluations(folder: str, env_id: str) -> dict[tuple[str, int], list[dict[str, str]]]:
    """(algo, seed) -> the rows of its ``runs/<run>.eval.csv`` in env-step order, for one env."""
    result = {}
    marker = f"_{env_id}_seed"
    for path in sorted(glob.glob(os.path.join(folder, "runs", f"*{marker}*.eval.csv"))):
        name = os.path.basename(path).removesuffix(".eval.csv")
        algo, _, seed = name.rpartition(marker)
        if seed.isdigit():
            result[algo, int(seed)] = sorted(read_rows(path), key=lambda r: int(r["env_steps"]))
    return result


def best_evaluation(rows: list[dict[str, str]]) -> tuple[float, int] | None:
    """The mean return and env steps of a run's best evaluation, the last one marked ``new_best`` (whose model is
    ``best_model.zip``); None without one."""
    marked = [r for r in rows if r["new_best"] == "1"]
    return (float(marked[-1]["ep_return_mean"]), int(marked[-1]["env_steps"])) if marked else None


def stability(curve: dict[str, np.ndarray], window_steps: float = COLLAPSE_WINDOW, at_steps: float = EARLY_STEPS) -> dict:
    """One run's collapse check (issue 18): its final return (the last ``FINAL_FRACTION``, as everywhere in the
    summary), its best trailing-``window_steps`` return over whole windows and where, whether the final is below
    ``COLLAPSE_FRACTION`` x that best, and the trailing return at ``at_steps``."""
    final = final_value(curve, "ep_return_mean")
    trailing = trailing_mean(curve, "ep_return_mean", window_steps)
    # only whole windows: one that starts before the first row would compare a few early episodes with the final
    trailing[curve["env_steps"] < curve["env_steps"][0] + window_steps] = np.nan
    if not np.any(~np.isnan(trailing)):
        return dict(final=final, best=np.nan, best_at=np.nan, collapsed=None, early=np.nan)
    i = int(np.nanargmax(trailing))
    reached = np.flatnonzero(curve["env_steps"] <= at_steps)
    early = float(trailing[reached[-1]]) if len(reached) and curve["env_steps"][-1] >= at_steps else np.nan
    best = float(trailing[i])
    return dict(
        final=final,
        best=best,
        best_at=float(curve["env_steps"][i]),
        collapsed=bool(final < COLLAPSE_FRACTION * best),
        early=early,
    )


def stability_lines(data: dict[str, dict[int, dict[str, np.ndarray]]]) -> list[str]:
    """Markdown: per run, the collapse check of :func:`stability` (of the curve so far: a run still training is read
    at its last row); stock PPO's runs show the criterion's noise floor."""
    lines = [
        f"Per run: final return; best trailing-{COLLAPSE_WINDOW}-step return and where; collapsed = final < "
        f"{COLLAPSE_FRACTION} x that best; trailing-{COLLAPSE_WINDOW} return at {EARLY_STEPS} env steps "
        "(- if the run has not got there):",
        "",
        f"| run | env steps so far | final | best trailing-{COLLAPSE_WINDOW} (at env steps) | collapsed | trailing at "
        f"{EARLY_STEPS} |",
        "|---|---|---|---|---|---|",
    ]
    for algo, by_seed in data.items():
        for seed, curve in by_seed.items():
            s = stability(curve)
            collapsed = "-" if s["collapsed"] is None else "yes" if s["collapsed"] else "no"
            best = "-" if np.isnan(s["best"]) else f"{s['best']:.1f} ({s['best_at']:.0f})"
            early = "-" if np.isnan(s["early"]) else f"{s['early']:.1f}"
            steps = curve["env_steps"][-1]
            lines.append(f"| {algo} seed {seed} | {steps:.0f} | {s['final']:.1f} | {best} | {collapsed} | {early} |")
    return lines


def scenario_lines(folder: str, env_id: str, data: dict[str, dict[int, dict[str, np.ndarray]]]) -> list[str]:
    """Markdown: per algorithm and scenario, the training episodes that ended in the last ``FINAL_FRACTION`` of each
    run's env steps (``runs/<run>.episodes.csv``): mean return (mean ± std over seeds of each run's mean), episodes,
    share that completed the route. Empty when no run of ``data`` has an episodes file."""
    table: dict[tuple[str, str], dict[str, list]] = {}
    for algo, by_seed in data.items():
        for seed, curve in by_seed.items():
            episodes = read_rows(episodes_csv(run_csv(folder, algo, env_id, seed)))
            start = curve["env_steps"][-1] * (1.0 - FINAL_FRACTION)
            final = [e for e in episodes if int(e["env_steps"]) > start]
            for scenario in sorted({e["scenario"] for e in final}):
                mine = [e for e in final if e["scenario"] == scenario]
                cell = table.setdefault((algo, scenario), {"returns": [], "episodes": 0, "completed": 0})
                cell["returns"].append(float(np.mean([float(e["return"]) for e in mine])))
                cell["episodes"] += len(mine)
                cell["completed"] += sum(e["ended_by"] == "route_completed" for e in mine)
    if not table:
        return []
    lines = [
        f"Per scenario: the training episodes that ended in the last {FINAL_FRACTION:.0%} of each run's env steps "
        "(runs/<run>.episodes.csv; runs without that file are left out): mean return, mean ± std over the seeds' "
        "means; episodes and routes completed summed over seeds.",
        "",
        "| algo | scenario | seeds | episodes | final return | routes completed |",
        "|---|---|---|---|---|---|",
    ]
    for (algo, scenario), cell in table.items():
        returns = np.array(cell["returns"])
        lines.append(
            f"| {algo} | {scenario or '-'} | {len(returns)} | {cell['episodes']} | {returns.mean():.1f} ± "
            f"{returns.std():.1f} | {cell['completed'] / cell['episodes']:.0%} |"
        )
    return lines


def scenario_bins(episodes: list[dict[str, str]], bin_steps: int) -> dict[str, dict[int, float]]:
    """Per scenario, the mean return of the episodes that ended in each bin of ``bin_steps`` env steps, keyed by the
    bin's last env step (episodes at 1..5000 env steps fall in bin 5000)."""
    returns: dict[str, dict[int, list[float]]] = {}
    for e in episodes:
        end = -(-int(e["env_steps"]) // bin_steps) * bin_steps
        returns.setdefault(e["scenario"], {}).setdefault(end, []).append(float(e["return"]))
    return {scenario: {end: float(np.mean(r)) for end, r in sorted(bins.items())} for scenario, bins in returns.items()}


def scenario_progress_lines(
    folder: str, env_id: str, data: dict[str, dict[int, dict[str, np.ndarray]]], bin_steps: int = SCENARIO_BIN_STEPS
) -> list[str]:
    """Markdown: per algorithm and scenario, the seed mean of each run's mean training return per bin of
    ``bin_steps`` env steps (:func:`scenario_bins`), and the last bin over the best: a fall within one scenario,
    which a mixed curve's window cannot tell from a change in the mix it drew. Only whole bins; empty when no run of
    ``data`` has an episodes file."""
    table: dict[tuple[str, str], dict[int, list[float]]] = {}
    ends: set[int] = set()
    for algo, by_seed in data.items():
        for seed, curve in by_seed.items():
            episodes = read_rows(episodes_csv(run_csv(folder, algo, env_id, seed)))
            whole = int(curve["env_steps"][-1]) // bin_steps * bin_steps  # a bin the run has not finished is left out
            for scenario, bins in scenario_bins(episodes, bin_steps).items():
                for end, value in bins.items():
                    if end <= whole:
                        table.setdefault((algo, scenario), {}).setdefault(end, []).append(value)
                        ends.add(end)
    if not table:
        return []
    columns = sorted(ends)
    lines = [
        f"Per scenario, per {bin_steps}-step bin of env steps: mean training return of the episodes that ended in it "
        "(runs/<run>.episodes.csv), mean over the seeds that had one there (their count in brackets where fewer "
        "than all); last / best = the last bin's over the best bin's:",
        "",
        "| algo | scenario | "
        + " | ".join(f"{end // 1000}k" if end % 1000 == 0 else str(end) for end in columns)
        + " | last / best |",
        "|---|---|" + "---|" * len(columns) + "---|",
    ]
    for (algo, scenario), bins in table.items():
        n_seeds = len(data[algo])
        cells, means = [], {}
        for end in columns:
            values = bins.get(end, [])
            if values:
                means[end] = float(np.mean(values))
                cells.append(f"{means[end]:.1f}" + (f" ({len(values)})" if len(values) < n_seeds else ""))
            else:
                cells.append("-")
        last, best = means[max(means)], max(means.values())
        ratio = f"{last / best:.2f}" if best > 0 else "-"
        lines.append(f"| {algo} | {scenario or '-'} | " + " | ".join(cells) + f" | {ratio} |")
    return lines


def summary(folder: str, env_id: str) -> str:
    """Markdown: per algorithm, final return / EpCost / CostRate (mean ± std over seeds), steps, wall time, steps/s,
    and the best and last evaluation returns."""
    data = curves(all_rows(folder), env_id)
    evals = evaluations(folder, env_id)
    lines = [
        f"Learning curves on {env_id}. Final = mean of the last {FINAL_FRACTION:.0%} of a curve (by env steps); "
        "CostRate = all training cost / all training steps at the last row. Cells: mean ± std over seeds. "
        "Best eval = the best mean return of the run's evaluations (deterministic, the same held-out episodes every "
        "time; its model is the run's best_model.zip), at the env steps listed per seed; last eval = its last "
        "evaluation (the final model). Wall time leaves the evaluations out.",
        "",
        "| algo | seeds | env steps (min-max) | final return | final EpCost | CostRate | wall time (h) | env steps/s "
        "| best eval return | best at (env steps, per seed) | last eval return |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(values: list[float], decimals: int = 2) -> str:
        array = np.array(values, dtype=float)
        return f"{np.nanmean(array):.{decimals}f} ± {np.nanstd(array):.{decimals}f}" if np.any(~np.isnan(array)) else "-"

    commands = sorted(glob.glob(os.path.join(folder, "runs", f"*_{env_id}_seed*.commands.txt")))
    for algo, by_seed in data.items():
        last_steps = [c["env_steps"][-1] for c in by_seed.values()]
        walls = [c["wall_time_s"][-1] for c in by_seed.values()]
        bests = [best_evaluation(evals.get((algo, seed), [])) for seed in by_seed]
        lasts = [float(evals[algo, seed][-1]["ep_return_mean"]) if evals.get((algo, seed)) else np.nan for seed in by_seed]
        lines.append(
            f"| {algo} | {', '.join(map(str, by_seed))} | {min(last_steps):.0f}-{max(last_steps):.0f} | "
            f"{cell([final_value(c, 'ep_return_mean') for c in by_seed.values()])} | "
            f"{cell([final_value(c, 'ep_cost_mean') for c in by_seed.values()])} | "
            f"{cell([c['cost_rate'][-1] for c in by_seed.values()], 4)} | "
            f"{cell([w / 3600 for w in walls])} | {cell([s / w for s, w in zip(last_steps, walls, strict=True)], 1)} | "
            f"{cell([b[0] if b else np.nan for b in bests])} | "
            f"{', '.join(str(b[1]) if b else '-' for b in bests) if any(bests) else '-'} | {cell(lasts)} |"
        )
    if "ppo" in data:  # the sample-efficiency goal: PPO's final return with several times fewer env steps
        target = float(np.nanmean([final_value(c, "ep_return_mean") for c in data["ppo"].values()]))
        window = FINAL_FRACTION * max(c["env_steps"][-1] for c in data["ppo"].values())
        ppo_steps = steps_to_reach(data["ppo"], target, window)
        lines += [
            "",
            f"Env steps until the training return, averaged as the final return is (mean over the last {window:.0f} "
            f"env steps, then over seeds), first reaches PPO's final return, {target:.2f}; ratio = PPO's steps / "
            "the algorithm's steps (> 1: fewer env steps than PPO); the last column averages over trailing "
            f"{COLLAPSE_WINDOW}-step windows instead, as issue 18's 'by {EARLY_STEPS} env steps' bar does:",
            "",
            f"| algo | env steps to PPO's final return | ratio | over trailing-{COLLAPSE_WINDOW} windows |",
            "|---|---|---|---|",
        ]
        for algo, by_seed in data.items():
            steps = steps_to_reach(by_seed, target, window)
            short = steps_to_reach(by_seed, target, COLLAPSE_WINDOW)
            reached = not np.isnan(steps)
            lines.append(
                f"| {algo} | {f'{steps:.0f}' if reached else 'not reached'} | "
                f"{f'{ppo_steps / steps:.2f}' if reached and not np.isnan(ppo_steps) else '-'} | "
                f"{'not reached' if np.isnan(short) else f'{short:.0f}'} |"
            )
    lines += ["", *stability_lines(data)]
    per_scenario = scenario_lines(folder, env_id, data)
    if per_scenario:
        lines += ["", *per_scenario]
    progress = scenario_progress_lines(folder, env_id, data)
    if progress:
        lines += ["", *progress]
    lines += ["", "Commands (per run, every session that trained it):", ""]
    for path in commands:
        with open(path) as file:
            lines += [f"- `{os.path.basename(path).removesuffix('.commands.txt')}`:"] + [
                f"  `{line.strip()}`" for line in file if line.strip()
            ]
    return "\n".join(lines) + "\n"


def write_reports(args: Args) -> None:
    tag = args.env_id.removeprefix("SafeBEV-")
    if not any(r["env"] == args.env_id for r in all_rows(args.out)):
        print(f"{args.out}: no rows of {args.env_id} yet")
        return
    plot(args.out, os.path.join(args.out, f"learning_curves_{tag}.png"), args.env_id)
    with open(os.path.join(args.out, f"summary_{tag}.md"), "w") as file:
        file.write(summary(args.out, args.env_id))


def main(argv: list[str] | None = None) -> None:
    run(parse_args(argv))


def run(args: Args) -> None:
    """Train every (algo, seed) of ``args`` not yet done, then write the reports (only those with ``plot_only``)."""
    th.set_num_threads(args.threads)
    os.makedirs(os.path.join(args.out, "runs"), exist_ok=True)
    if not args.plot_only:
        for seed in args.seeds:
            for algo in args.algos:
                path = run_csv(args.out, algo, args.env_id, seed)
                migrate_legacy(args.out, algo, args.env_id, seed)
                if last_step(read_rows(path), algo, args.env_id, seed) >= args.total_env_steps:
                    print(f"{algo} seed {seed}: done, skipped")
                    continue
                train_run(algo, seed, args, path)
                write_reports(args)
    write_reports(args)


if __name__ == "__main__":
    main()
