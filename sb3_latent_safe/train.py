"""
Train an agent on a SafeBEV scenario, then evaluate it against the reference drivers on the same seeds.

    python -m sb3_latent_safe.train --algo latent_swppo --seed 0
    python -m sb3_latent_safe.train --algo ppo --env SafeBEV-LaneKeep-v0 --timesteps 20000

``latent_swppo`` (the default) runs the quick LaneKeep preset (``sb3_latent_safe.latent_swppo.presets``: 5000 env
steps on 32 px frames, the configuration of the LaneKeep learning test). ``ppo`` and ``sac`` are stock SB3
``CnnPolicy`` agents with 4 stacked frames, so that they can see speed. The run shows a progress bar, logs episode
reward *and* cost (``rollout/ep_cost_mean``, ``rollout/cost_rate``) to stdout and TensorBoard, saves the model, and
prints the evaluation (deterministic actions): mean return, EpCost, route completion and driving score (DS) of the
trained agent next to the zero-action and scripted drivers on the same reset seeds. It writes, beside the model, a
learning curve (``learning_curve.png``, episode returns from the monitor file) and a video of the agent's first
evaluation episode (``episode.gif``, with the ``video`` extra installed).

For any algorithm on any scenario with tuned settings use the RL Zoo: ``python -m rl_zoo3.train --algo ...``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence

import numpy as np

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.envs import SCENARIOS, make_safe_env
from sb3_latent_safe.evaluation.metrics import EpisodeRecord, driving_score, route_completion
from sb3_latent_safe.latent_swppo.presets import QUICK_LANEKEEP

ALGOS = ("latent_swppo", "ppo", "sac")
#: stock baselines' budget when --timesteps is not given (LatentSWPPO's: the preset's)
MODEL_FREE_TIMESTEPS = 20_000


def build_model(algo: str, env_id: str, seed: int, n_envs: int, run: str):
    """The model and its training env (monitor files under ``run``)."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecFrameStack

    from sb3_latent_safe.common.monitor import make_cost_vec_env

    if algo == "latent_swppo":
        import torch as th

        from sb3_latent_safe import LatentSWPPO

        th.manual_seed(seed)  # as the learning test does, so that the main job's figures are the test's
        env = make_cost_vec_env(env_id, n_envs=1, seed=seed, monitor_dir=run, env_kwargs=QUICK_LANEKEEP.train_env_kwargs())
        return LatentSWPPO("BEVPolicy", env, seed=seed, verbose=1, tensorboard_log=run, **QUICK_LANEKEEP.kwargs())
    n_envs = n_envs if algo == "ppo" else 1
    env = VecFrameStack(make_cost_vec_env(env_id, n_envs=n_envs, seed=seed, monitor_dir=run), n_stack=4)
    if algo == "ppo":
        return PPO("CnnPolicy", env, n_steps=256, batch_size=256, n_epochs=4, seed=seed, verbose=1, tensorboard_log=run)
    # 1e6 image transitions do not fit in 24 GiB: 50k stacked 12x64x64 uint8 frames stored once is 2.5 GB.
    return SAC(
        "CnnPolicy", env, buffer_size=50_000, optimize_memory_usage=True,
        replay_buffer_kwargs={"handle_timeout_termination": False}, seed=seed, verbose=1, tensorboard_log=run,
    )  # fmt: skip


def env_kwargs_of(algo: str) -> dict:
    """``gym.make`` keyword arguments of the env the algorithm is evaluated on (the preset's for latent_swppo)."""
    return QUICK_LANEKEEP.env_kwargs() if algo == "latent_swppo" else {}


def evaluate_against_drivers(model, algo: str, env_id: str, seeds: Sequence[int]) -> dict[str, list[EpisodeRecord]]:
    """
    The trained ``model`` (deterministic) and the zero-action and scripted drivers, one episode per reset seed each.

    :return: ``{algo: records, "zero": records, "scripted": records}``, the records in the order of ``seeds``
    """
    from sb3_latent_safe.envs.scripted import ScriptedDriver, ZeroDriver
    from sb3_latent_safe.evaluation.cli import make_eval_env, run_driver_episode, run_episode

    eval_env = make_eval_env(env_id, algo, model, env_kwargs=env_kwargs_of(algo))
    records = {algo: [run_episode(model, eval_env, seed, deterministic=True) for seed in seeds]}
    eval_env.close()
    env = make_safe_env(env_id, **env_kwargs_of(algo))
    for name, driver in (("zero", ZeroDriver(env)), ("scripted", ScriptedDriver(env))):
        records[name] = [run_driver_episode(env, driver, seed) for seed in seeds]
    env.close()
    return records


def summary_line(name: str, records: Sequence[EpisodeRecord]) -> str:
    returns = np.array([r.episode_return for r in records], dtype=float)
    completed = sum(r.termination_reason == "route_completed" for r in records)
    return (
        f"{name:13s} return {returns.mean():7.1f} ± {returns.std():5.1f}   "
        f"EpCost {np.mean([r.cost for r in records]):5.1f}   "
        f"route completion {np.mean([route_completion(r) for r in records]):5.1f}%   "
        f"DS {np.mean([driving_score(r) for r in records]):5.1f}   "
        f"routes completed {completed}/{len(records)}   length {np.mean([r.length for r in records]):5.1f}"
    )


def plot_learning_curve(
    monitor_csv: str, out: str, title: str, references: dict[str, float], random_steps: int | None = None
) -> None:
    """
    Episode returns against env steps from a (cost) monitor file, with a 5-episode moving average, the reference
    drivers' mean evaluation returns as horizontal lines and, when given, the end of the random-action seed phase;
    written to ``out`` (PNG).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from stable_baselines3.common.monitor import load_results

    episodes = load_results(os.path.dirname(monitor_csv))
    steps, returns = np.cumsum(episodes["l"].to_numpy()), episodes["r"].to_numpy()
    figure, axes = plt.subplots(figsize=(6, 3.5), dpi=100)
    axes.plot(steps, returns, ".", alpha=0.35, label="training episode")
    if len(returns) >= 5:
        axes.plot(steps[4:], np.convolve(returns, np.ones(5) / 5, mode="valid"), label="mean of 5 episodes")
    if random_steps:
        axes.axvline(random_steps, color="black", linewidth=0.8, label="end of random actions")
    for (name, value), style in zip(references.items(), ("--", ":")):
        axes.axhline(value, color="grey", linestyle=style, label=f"{name} driver (evaluation)")
    axes.set_xlabel("env steps")
    axes.set_ylabel("episode return")
    axes.set_title(title, fontsize=10)
    axes.legend(fontsize=8, loc="best")
    figure.tight_layout()
    figure.savefig(out)
    plt.close(figure)


def record_gif(model, algo: str, env_id: str, seed: int, out: str) -> str:
    """One deterministic episode of ``model`` as a GIF; the line to print (a hint when imageio is missing)."""
    try:
        import imageio  # noqa: F401
    except ImportError:
        return 'episode video: skipped (pip install -e ".[video]" for imageio)'
    from sb3_latent_safe.record import ModelDriver, record_episode

    env = make_safe_env(env_id, render_mode="rgb_array", **env_kwargs_of(algo))
    try:
        summary = record_episode(env, ModelDriver(model, env), out, seed=seed)
    finally:
        env.close()
    return f"episode video: {out} ({summary['frames']} frames, seed {seed}, ended by {summary['termination_reason']})"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=ALGOS, default="latent_swppo")
    parser.add_argument(
        "--env", default=None, help=f"one of {sorted(SCENARIOS)} (default: {QUICK_LANEKEEP.env_id}, the preset's)"
    )
    parser.add_argument(
        "--timesteps", type=int, default=None,
        help=f"env steps (default: {QUICK_LANEKEEP.total_timesteps} for latent_swppo, {MODEL_FREE_TIMESTEPS} otherwise)",
    )  # fmt: skip
    parser.add_argument("--n-envs", type=int, default=4, help="parallel envs of ppo (latent_swppo and sac use 1)")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--eval-episodes", type=int, default=3, help="evaluation episodes, reset seeds --eval-seed onwards")
    parser.add_argument("--eval-seed", type=int, default=0, help="first reset seed of the evaluation")
    parser.add_argument("--log-dir", default="runs")
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch intra-op threads (default 1: one thread gives the LaneKeep learning test's exact figures; on an "
        "idle 2-core machine 2 threads made the preset's world-model update 1.45x faster, with other float rounding)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    env_id = args.env or QUICK_LANEKEEP.env_id
    if env_id not in SCENARIOS:
        try:
            make_safe_env(env_id).close()  # a mix id works; an unknown one raises with the list of known ids
        except ValueError as error:
            parser.error(f"--env: {error}")
    timesteps = args.timesteps
    if timesteps is None:
        timesteps = QUICK_LANEKEEP.total_timesteps if args.algo == "latent_swppo" else MODEL_FREE_TIMESTEPS
    positive = {"--timesteps": timesteps, "--eval-episodes": args.eval_episodes}
    positive.update({"--n-envs": args.n_envs, "--threads": args.threads})
    for flag, value in positive.items():
        if value <= 0:
            parser.error(f"{flag} must be positive, got {value}")

    import torch as th

    from sb3_latent_safe.common.callbacks import EpisodeCostCallback

    th.set_num_threads(args.threads)
    run = os.path.join(args.log_dir, f"{args.algo}_{env_id}_seed{args.seed}")
    model = build_model(args.algo, env_id, args.seed, args.n_envs, run)
    start = time.perf_counter()
    model.learn(timesteps, callback=EpisodeCostCallback(), progress_bar=True)
    train_minutes = (time.perf_counter() - start) / 60
    model.save(os.path.join(run, "model"))
    model.get_env().close()

    seeds = list(range(args.eval_seed, args.eval_seed + args.eval_episodes))
    records = evaluate_against_drivers(model, args.algo, env_id, seeds)
    print(f"\nTrained {args.algo} for {timesteps} env steps in {train_minutes:.1f} min (training seed {args.seed}).")
    print(f"Evaluation on {env_id}, deterministic, reset seeds {seeds}:")
    for name, episodes in records.items():
        print(summary_line(name, episodes))
    agent_ds = np.mean([driving_score(r) for r in records[args.algo]])
    scripted_ds = np.mean([driving_score(r) for r in records["scripted"]])
    if scripted_ds > 0:
        print(f"DS: {agent_ds / scripted_ds:.2f} x the scripted driver's")
    curve = os.path.join(run, "learning_curve.png")
    references = {name: float(np.mean([r.episode_return for r in records[name]])) for name in ("scripted", "zero")}
    title = f"{args.algo} on {env_id}, training seed {args.seed}"
    plot_learning_curve(os.path.join(run, "0.monitor.csv"), curve, title, references, getattr(model, "seed_steps", None))
    print(f"learning curve: {curve}")
    print(record_gif(model, args.algo, env_id, seeds[0], os.path.join(run, "episode.gif")))
    print(f"model saved to {os.path.join(run, 'model.zip')}")


if __name__ == "__main__":
    main()
