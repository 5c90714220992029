"""
Reliability figures of every algorithm in ``ALGORITHMS`` (issue 9), measured on ``tests/reliability_envs.TickEnv``.

Prints one table and writes it to ``--output``:

- bad inputs to ``predict``: tried, rejected (a ``TypeError``/``ValueError`` naming the field), accepted silently,
  and failed with an error that names no field;
- bad inputs to ``learn`` (bad env observations, NaN/inf rewards and costs), through ``CostMonitor``;
- exact resume: ``max |delta|`` over every parameter and optimizer state between 2N steps in one go and N steps,
  save, load, N more; and the smallest ``max |delta|`` when one piece (optimizer, replay buffer, torch / numpy / env
  RNG) is dropped (above 0: the check would see it);
- determinism: the action, reward and cost sums of two seeded runs, with DummyVecEnv and SubprocVecEnv, all equal;
- RSS drift: once the replay buffer is full (``--memory-steps`` more steps), and over 10 create-learn-close cycles.

The tests in ``tests/test_reliability.py`` assert the same figures.

    python benchmarks/reliability.py                               # about 2-4 minutes on a 2-core CPU
    python benchmarks/reliability.py --algorithms latent_swppo ppo --output /tmp/reliability.md
"""

import gc
import os
import shlex
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch as th
import tyro

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from reliability_envs import (  # noqa: E402
    ALGO_NAMES,
    RESUME_PIECES,
    count_rejected,
    has_replay_buffer,
    learn_bad_inputs,
    make_model,
    make_tick_vec_env,
    predict_bad_inputs,
    resume_delta,
    rss_bytes,
    tick_env_fn,
)
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv  # noqa: E402


@dataclass
class Args:
    algorithms: tuple[str, ...] = tuple(ALGO_NAMES)
    """names in sb3_latent_safe.algorithms.ALGORITHMS"""
    memory_steps: int = 1536
    """steps measured after the replay buffer is full (RSS drift)"""
    cycles: int = 10
    """create-learn-close cycles (RSS drift)"""
    output: str = "benchmarks/results/reliability.md"
    """markdown file written with the table and the command"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])


class _Sums(BaseCallback):
    def __init__(self):
        super().__init__()
        self.sums = np.zeros(3)

    def _on_step(self) -> bool:
        actions = self.locals.get("clipped_actions", self.locals.get("actions"))
        costs = [float(info["cost"]) for info in self.locals["infos"]]
        self.sums += [
            np.sum(actions, dtype=np.float64),
            np.sum(np.asarray(self.locals["rewards"], dtype=np.float32), dtype=np.float64),
            sum(costs),
        ]
        return True


def deterministic(name: str) -> bool:
    sums = []
    for vec_env_cls in (DummyVecEnv, SubprocVecEnv, DummyVecEnv, SubprocVecEnv):
        kwargs = dict(start_method="fork") if vec_env_cls is SubprocVecEnv else {}
        env = vec_env_cls([tick_env_fn(rank) for rank in range(2)], **kwargs)
        callback = _Sums()
        make_model(name, env, seed=3).learn(64, callback=callback)
        env.close()
        sums.append(tuple(callback.sums))
    return len(set(sums)) == 1


def learn_rejections(name: str) -> tuple[int, int]:
    cases = learn_bad_inputs()
    rejected = 0
    for env_kwargs in cases.values():
        model = make_model(name, make_tick_vec_env(**env_kwargs))
        try:
            model.learn(32)
        except (TypeError, ValueError) as error:
            rejected += ("TickEnv" in str(error)) and ("step 4" in str(error))
    return len(cases), rejected


def replay_full_drift(name: str, steps: int) -> float:
    model = make_model(name, make_tick_vec_env(), buffer_size=256)
    model.learn(512 + 256)  # buffer full, then a warm-up
    gc.collect()
    start = rss_bytes()
    model.learn(steps, reset_num_timesteps=False)
    gc.collect()
    return rss_bytes() / start - 1.0


def cycles_drift(cycles: int) -> float:
    def cycle():
        for name in ("latent_swppo", "ppo"):
            env = make_tick_vec_env()
            make_model(name, env).learn(32)
            env.close()

    for _ in range(2):
        cycle()
    gc.collect()
    start = rss_bytes()
    for _ in range(cycles):
        cycle()
    gc.collect()
    return rss_bytes() / start - 1.0


def main() -> None:
    args = parse_args()
    th.set_num_threads(1)
    warnings.simplefilter("ignore")
    started = time.perf_counter()
    header = (
        "| algorithm | predict: tried | rejected | accepted | unclear error | learn: tried | rejected | "
        "resume max abs delta | smallest delta, one piece dropped | deterministic (Dummy = Subproc) | "
        "RSS drift, buffer full |"
    )
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    print(lines[0], flush=True)
    totals = np.zeros(4, dtype=int)
    for name in args.algorithms:
        model = make_model(name, make_tick_vec_env())
        rejected, accepted, unclear = count_rejected(predict_bad_inputs(model))
        tried = len(rejected) + len(accepted) + len(unclear)
        learn_tried, learn_rejected = learn_rejections(name)
        totals += [tried, len(rejected), learn_tried, learn_rejected]
        with tempfile.TemporaryDirectory() as tmp:
            delta = resume_delta(name, tmp)
            drops = [resume_delta(name, tmp, drop=piece) for piece in RESUME_PIECES]
        drops = [d for d in drops if not np.isnan(d)]
        drift = f"{100 * replay_full_drift(name, args.memory_steps):+.2f}%" if has_replay_buffer(model) else "n/a"
        line = (
            f"| {name} | {tried} | {len(rejected)} | {', '.join(accepted) or '-'} | {', '.join(unclear) or '-'} | "
            f"{learn_tried} | {learn_rejected} | {delta:.3g} | {min(drops):.3g} | {'yes' if deterministic(name) else 'NO'} | "
            f"{drift} |"
        )
        lines.append(line)
        print(line, flush=True)
    drift = cycles_drift(args.cycles)
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    summary = [
        "",
        f"bad inputs: predict {totals[1]}/{totals[0]} rejected, learn {totals[3]}/{totals[2]} rejected",
        f"RSS drift over {args.cycles} create-learn-close cycles (LatentSWPPO + PPO): {100 * drift:+.2f}%",
        f"({time.perf_counter() - started:.0f} s, torch {th.__version__}, 1 thread)",
        "",
        f"Command: `{command}`",
    ]
    for line in summary:
        print(line, flush=True)
    if args.output:
        os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
        with open(args.output, "w") as file:
            file.write("# Reliability figures\n\n" + "\n".join(lines + summary) + "\n")


if __name__ == "__main__":
    main()
