"""Where one LatentSWPPO training iteration spends its time, by part, on the TrainMix benchmark configuration.

One process builds two identical models (``latent_kwargs`` of ``benchmarks/learning_curves.py``, the same seed,
``SafeBEV-TrainMix-v0``, 64 px frames, one torch thread): model A with ``time.perf_counter`` timers wrapped around
the methods below (monkeypatched on the instances from here: ``latent_swppo.py`` is not edited), model B without.
Both run the seed phase, then ``--iterations`` SB3 iterations (``n_steps`` env steps, then ``collect_interval``
world-model updates with imagination and PPO steps), one ``learn()`` call per iteration, A and B alternating (the
order flips every iteration) so that machine load hits both alike. Each model keeps its own global RNG state
(``random``, numpy, torch) and swaps it in around its calls, so A and B compute exactly the same thing (checked:
their parameters are compared at the end); the wrappers only read the clock.

Parts (each a timer, or an outer timer minus the timers inside it):

- ``env steps``: the VecEnv's ``step`` (highway-env, our wrapper, Monitor, DummyVecEnv);
- ``filtering``: ``policy.observe`` (encoder + RSSM posterior of the new frame);
- ``replay add``: ``replay_buffer.add_vec_step``;
- ``acting, callbacks, checks``: the rest of ``collect_rollouts``;
- ``on-policy model error``: ``_on_policy_model_error`` (diagnostic, once per ``train()``);
- ``replay sampling``: ``replay_buffer.sample``;
- ``world model forward``: ``world_model.compute_loss``; ``world model optimizer step``: Adam's ``step``;
  ``world model backward + clip``: the rest of ``world_model.update``;
- ``imagination rollout``: ``imagine`` inside ``_imagine``; ``imagination store, GAE, stats``: the rest of it;
- ``barrier extra img_step``: ``rssm.img_step`` inside ``_barrier_loss``; ``barrier loss (rest)``: the rest of it;
- ``PPO steps (loss, backward, Adam)``: ``_policy_step`` minus ``_barrier_loss``;
- ``train bookkeeping``: the rest of ``train()`` (minibatch generator, explained variance, diagnostics, logger.record);
- ``logging (dump_logs)``; ``learn() setup``: the rest of the ``learn()`` call.

Then ``torch.profiler`` over ``--profiler-updates`` world-model updates (the top ops by self CPU time) and the
FLOPs of one update (``torch.utils.flop_counter``), on model A after the timed iterations.

Usage::

    python benchmarks/latent_profile.py --iterations 10
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import platform
import random
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
import tyro

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
_LEARNING_CURVES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "learning_curves.py")


@dataclass
class Args:
    iterations: int = 10
    """timed SB3 iterations after the seed phase"""
    seed: int = 0
    """seed of both models and of their envs"""
    seed_steps: int | None = None
    """override latent_kwargs' seed_steps (smoke tests)"""
    profiler_updates: int = 5
    """world-model updates under torch.profiler"""
    out: str = os.path.join(RESULTS, "latent_profile.md")
    """markdown output ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def load_learning_curves():
    spec = importlib.util.spec_from_file_location("learning_curves", _LEARNING_CURVES)
    module = importlib.util.module_from_spec(spec)
    sys.modules["learning_curves"] = module
    spec.loader.exec_module(module)
    return module


class RNGState:
    """The global RNG state of one model (``random``, numpy, torch), swapped in around that model's calls."""

    def __init__(self) -> None:
        self.state = (random.getstate(), np.random.get_state(), th.random.get_rng_state())

    @contextlib.contextmanager
    def active(self):
        outer = (random.getstate(), np.random.get_state(), th.random.get_rng_state())
        random.setstate(self.state[0])
        np.random.set_state(self.state[1])
        th.random.set_rng_state(self.state[2])
        try:
            yield
        finally:
            self.state = (random.getstate(), np.random.get_state(), th.random.get_rng_state())
            random.setstate(outer[0])
            np.random.set_state(outer[1])
            th.random.set_rng_state(outer[2])


class Timers:
    """Cumulative ``perf_counter`` seconds per name; ``wrap`` replaces a bound method by a timed one."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.flags: dict[str, bool] = defaultdict(bool)

    def timed(self, name: str, fn: Callable, flag: str | None = None, only_in: str | None = None) -> Callable:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if only_in is not None and not self.flags[only_in]:
                return fn(*args, **kwargs)
            if flag is not None:
                self.flags[flag] = True
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start
                self.calls[name] += 1
                if flag is not None:
                    self.flags[flag] = False

        return wrapper

    def wrap(self, obj: Any, attr: str, name: str, flag: str | None = None, only_in: str | None = None) -> None:
        setattr(obj, attr, self.timed(name, getattr(obj, attr), flag, only_in))

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()


def instrument(model: Any, timers: Timers) -> None:
    """Wrap the parts' methods on this model's instances (and ``imagine`` in the algorithm's module)."""
    import sb3_latent_safe.latent_swppo.latent_swppo as algorithm_module

    policy, world_model = model.policy, model.policy.world_model
    timers.wrap(model, "learn", "learn")
    timers.wrap(model, "collect_rollouts", "collect_rollouts")
    timers.wrap(model, "train", "train")
    timers.wrap(model, "dump_logs", "dump_logs")
    timers.wrap(model.env, "step", "env steps")
    timers.wrap(policy, "observe", "filtering")
    timers.wrap(model.replay_buffer, "add_vec_step", "replay add")
    timers.wrap(model.replay_buffer, "sample", "replay sampling")
    timers.wrap(model, "_on_policy_model_error", "on-policy model error")
    timers.wrap(world_model, "update", "world_model.update")
    timers.wrap(world_model, "compute_loss", "world model forward")
    timers.wrap(policy.world_model_optimizer, "step", "world model optimizer step")
    timers.wrap(model, "_imagine", "_imagine", flag="in_imagine")
    algorithm_module.imagine = timers.timed("imagination rollout", algorithm_module.imagine, only_in="in_imagine")
    timers.wrap(model, "_policy_step", "_policy_step")
    timers.wrap(model, "_barrier_loss", "_barrier_loss", flag="in_barrier")
    timers.wrap(world_model.rssm, "img_step", "barrier extra img_step", only_in="in_barrier")


def parts(seconds: dict[str, float]) -> dict[str, float]:
    """The exclusive parts from the raw (nested) timers."""
    s = defaultdict(float, seconds)
    return {
        "env steps": s["env steps"],
        "filtering (observe)": s["filtering"],
        "replay add": s["replay add"],
        "acting, callbacks, checks": s["collect_rollouts"] - s["env steps"] - s["filtering"] - s["replay add"],
        "on-policy model error (diagnostic)": s["on-policy model error"],
        "replay sampling": s["replay sampling"],
        "world model forward": s["world model forward"],
        "world model backward + clip": s["world_model.update"] - s["world model forward"] - s["world model optimizer step"],
        "world model optimizer step": s["world model optimizer step"],
        "imagination rollout": s["imagination rollout"],
        "imagination store, GAE, stats": s["_imagine"] - s["imagination rollout"],
        "PPO steps (loss, backward, Adam)": s["_policy_step"] - s["_barrier_loss"],
        "barrier loss (rest)": s["_barrier_loss"] - s["barrier extra img_step"],
        "barrier extra img_step": s["barrier extra img_step"],
        "train bookkeeping, logger.record": s["train"]
        - s["on-policy model error"]
        - s["replay sampling"]
        - s["world_model.update"]
        - s["_imagine"]
        - s["_policy_step"],
        "logging (dump_logs)": s["dump_logs"],
        "learn() setup": s["learn"] - s["collect_rollouts"] - s["train"] - s["dump_logs"],
    }


def profile_world_model(model: Any, updates: int, rng: RNGState) -> tuple[str, float, float]:
    """torch.profiler table of ``updates`` world-model updates, their mean wall time, and one update's FLOPs."""
    from torch.profiler import ProfilerActivity, profile
    from torch.utils.flop_counter import FlopCounterMode

    world_model, optimizer = model.policy.world_model, model.policy.world_model_optimizer
    with rng.active():
        batches = [model.replay_buffer.sample(model.sequence_batch_size, model.chunk_length) for _ in range(updates + 1)]
    world_model.update(batches[0], optimizer)  # warm-up
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for batch in batches[1:]:
            world_model.update(batch, optimizer)
    wall = (time.perf_counter() - start) / updates
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20)
    counter = FlopCounterMode(display=False)
    with counter:
        loss = world_model.compute_loss(batches[1])
        loss.total.backward()
    optimizer.zero_grad(set_to_none=True)
    return table, wall, float(counter.get_total_flops())


def load_average() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(1)
    lc = load_learning_curves()
    overrides = {} if args.seed_steps is None else {"latent_swppo": {"seed_steps": args.seed_steps}}
    lc_args = lc.Args(algos=["latent_swppo"], seeds=[args.seed], algo_kwargs=overrides)
    load_before = load_average()

    models, rngs = {}, {}
    for name in ("A", "B"):
        random.seed(args.seed)
        np.random.seed(args.seed)
        th.manual_seed(args.seed)
        models[name] = lc.make_model("latent_swppo", lc_args, args.seed)
        rngs[name] = RNGState()
    timers = Timers()
    instrument(models["A"], timers)
    seed_steps = models["A"].seed_steps
    n_steps = models["A"].n_steps
    seed_wall = {}
    for name in ("A", "B"):
        with rngs[name].active():
            start = time.perf_counter()
            models[name].learn(seed_steps, reset_num_timesteps=False)
            seed_wall[name] = time.perf_counter() - start
        print(f"seed phase {name}: {seed_steps} steps in {seed_wall[name]:.1f} s", flush=True)
    assert not models["A"]._in_seed_phase(), "the seed phase must be over before the timed iterations"
    timers.reset()

    wall: dict[str, list[float]] = {"A": [], "B": []}
    per_iteration: list[dict[str, float]] = []
    for i in range(args.iterations):
        order = ("A", "B") if i % 2 == 0 else ("B", "A")
        for name in order:
            before = dict(timers.seconds)
            with rngs[name].active():
                start = time.perf_counter()
                models[name].learn(n_steps, reset_num_timesteps=False)
                wall[name].append(time.perf_counter() - start)
            if name == "A":
                per_iteration.append({k: v - before.get(k, 0.0) for k, v in timers.seconds.items()})
        print(f"iteration {i + 1}: profiled {wall['A'][-1]:.2f} s, unprofiled {wall['B'][-1]:.2f} s", flush=True)

    same = all(
        th.equal(p, q) for p, q in zip(models["A"].policy.parameters(), models["B"].policy.parameters(), strict=True)
    )
    calls = dict(timers.calls)
    n = args.iterations
    mean_parts = {k: v / n for k, v in parts(timers.seconds).items()}
    total_parts = sum(mean_parts.values())
    mean_a, mean_b = float(np.mean(wall["A"])), float(np.mean(wall["B"]))
    table, wm_wall, wm_flops = profile_world_model(models["A"], args.profiler_updates, rngs["A"])
    load_after = load_average()

    steps = n * n_steps
    lines = [
        "# One LatentSWPPO training iteration, by part",
        "",
        f"Command: `python benchmarks/latent_profile.py --iterations {n} --seed {args.seed} "
        f"--profiler-updates {args.profiler_updates}`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {sys.version.split()[0]}, "
        f"torch {th.__version__}, one torch thread; load average (1/5/15 min) {load_before} at the start, "
        f"{load_after} at the end (other processes were running: read seconds as noisy, shares as the result).",
        "",
        f"Configuration: `latent_kwargs` of benchmarks/learning_curves.py, {lc_args.env_id}, {lc_args.bev_size} px, "
        f"seed {args.seed}. Per iteration: {n_steps} env steps, {models['A'].collect_interval} world-model updates "
        f"(batch {models['A'].sequence_batch_size} x {models['A'].chunk_length}), as many imaginations "
        f"(horizon {models['A'].imagination_horizon}), "
        f"{calls.get('_policy_step', 0) // n} PPO minibatch steps (each with one barrier img_step). "
        f"{n} iterations = {steps} env steps after the {seed_steps}-step seed phase.",
        "",
        f"Profiled and unprofiled models computed the same thing: parameters identical at the end: {same}.",
        "",
        "| part | s / iteration | share | calls / iteration |",
        "|---|---|---|---|",
    ]
    call_names = {
        "env steps": "env steps",
        "filtering (observe)": "filtering",
        "replay add": "replay add",
        "replay sampling": "replay sampling",
        "world model forward": "world model forward",
        "world model optimizer step": "world model optimizer step",
        "imagination rollout": "imagination rollout",
        "PPO steps (loss, backward, Adam)": "_policy_step",
        "barrier extra img_step": "barrier extra img_step",
        "on-policy model error (diagnostic)": "on-policy model error",
    }
    for name, value in mean_parts.items():
        count = calls.get(call_names.get(name, ""), 0) / n if name in call_names else ""
        count_text = f"{count:.0f}" if count != "" else ""
        lines.append(f"| {name} | {value:.3f} | {value / total_parts:.1%} | {count_text} |")
    wm = sum(mean_parts[f"world model {part}"] for part in ("forward", "backward + clip", "optimizer step"))
    lines += [
        f"| **sum of parts** | **{total_parts:.3f}** | | |",
        "",
        f"Wall time per iteration: profiled {mean_a:.3f} s (sum of parts / profiled wall: {total_parts / mean_a:.3f}), "
        f"unprofiled {mean_b:.3f} s (sum of parts / unprofiled wall: {total_parts / mean_b:.3f}; target within 10 %). "
        f"Env steps/s over a whole iteration, unprofiled: {n_steps / mean_b:.2f}. Medians: profiled "
        f"{np.median(wall['A']):.3f} s, unprofiled {np.median(wall['B']):.3f} s, per-iteration ratio profiled / "
        f"unprofiled {np.median(np.divide(wall['A'], wall['B'])):.3f}.",
        "",
        f"World-model update (forward + backward + clip + Adam): {wm:.3f} s per iteration, {wm / total_parts:.1%}; "
        f"{1e3 * wm / models['A'].collect_interval:.0f} ms per update in the iterations, "
        f"{1e3 * wm_wall:.0f} ms under torch.profiler; {wm_flops / 1e9:.2f} GFLOP per update (forward + backward, "
        "torch.utils.flop_counter: convolutions and matmuls only).",
        "",
        "Per-iteration wall times [s] (profiled / unprofiled): "
        + ", ".join(f"{a:.2f}/{b:.2f}" for a, b in zip(wall["A"], wall["B"], strict=True)),
        "",
        f"Seed phase ({seed_steps} random-action steps, filtering only): profiled {seed_wall['A']:.1f} s, "
        f"unprofiled {seed_wall['B']:.1f} s.",
        "",
        f"## torch.profiler: {args.profiler_updates} world-model updates, top ops by self CPU time",
        "",
        "```",
        table,
        "```",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as handle:
            handle.write(text)


if __name__ == "__main__":
    main()
