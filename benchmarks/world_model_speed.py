"""World-model update time: this checkout's LatentWorldModel against a base commit's, and its opt-in speed flags.

The world model is the TrainMix benchmark's (``TRAINMIX_BENCHMARK``'s ``world_model_kwargs``: 64 px RGB frames,
encoder channels 16-32-64-128, kernel 3, belief 64, state 16), trained on one fixed synthetic batch of 16 sequences
x 16 steps (sparse frames: about 15 % of the pixels non-zero, costs on about 10 % of the steps), one torch thread.

How it keeps the comparison honest: every variant lives in its own worker process (one torch thread each), the base
one importing ``sb3_latent_safe`` from a git worktree of ``--base-commit`` (made with ``git worktree add`` if
``--base-root`` does not exist), the others from this checkout. The workers build the model from the same seed and
the same batch, and the parent drives them in turn, one at a time (rounds of ``--updates`` updates each; the order
rotates every round), so machine load hits every variant alike; the figure of a variant is the median over rounds of
its time divided by the base's time in the same round. A second base worker (``base (A/A)``) shows the noise of that
ratio. Each worker also reports its minor page faults and system CPU time per update (``getrusage``). Exactness:
each worker builds a fresh model and runs ``--exact-updates`` updates on the batch; its parameters are compared with
the base's (``torch.equal``, else the largest absolute difference).

Usage::

    python benchmarks/world_model_speed.py --rounds 7 --updates 5
"""

from __future__ import annotations

import json
import os
import platform
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Any

import tyro

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
_WORKER_ENV = "WORLD_MODEL_SPEED_WORKER"

#: TRAINMIX_BENCHMARK's world_model_kwargs (sb3_latent_safe/latent_swppo/presets.py), copied so that the base
#: worktree needs no presets module
BENCHMARK_WORLD_MODEL = dict(
    encoder_channels=(16, 32, 64, 128),
    kernel_size=3,
    belief_size=64,
    state_size=16,
    rssm_hidden_size=64,
    head_hidden_size=64,
    head_layers=2,
    learning_rate=1e-3,
)

#: glibc malloc settings that keep freed large blocks for reuse instead of returning them to the kernel (no fresh
#: pages, hence no page faults, for every full-size activation of every update)
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(1 << 28), "MALLOC_TRIM_THRESHOLD_": str(1 << 30)}

#: (name, source, extra world_model_kwargs, extra environment variables of the worker); source "base" is the base
#: worktree, "head" this checkout
VARIANTS: list[tuple[str, str, dict[str, Any], dict[str, str]]] = [
    ("base", "base", {}, {}),
    ("base (A/A)", "base", {}, {}),
    ("default", "head", {}, {}),
    ("inplace_activations", "head", {"inplace_activations": True}, {}),
    ("retain_freed_memory=False", "head", {"retain_freed_memory": False}, {}),
    ("base + malloc env", "base", {}, MALLOC_ENV),
]


@dataclass
class Args:
    rounds: int = 7
    """timed rounds; every variant runs --updates updates per round"""
    updates: int = 5
    """world-model updates per variant and round"""
    warmup: int = 2
    """untimed updates per worker before the first round"""
    exact_updates: int = 3
    """updates from a fresh model before the parameters are compared with the base's"""
    seed: int = 0
    """seed of the models and of the synthetic batch"""
    base_commit: str = "732d2f7"
    """the commit timed as the base"""
    base_root: str = "/tmp/wm_base"
    """a git worktree of --base-commit (created if missing)"""
    out: str = os.path.join(RESULTS, "world_model_speed.md")
    """markdown output ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


# ----- worker ---------------------------------------------------------------------------------------------------------


def _worker() -> None:
    spec = json.loads(os.environ[_WORKER_ENV])
    sys.path.insert(0, spec["root"])
    import numpy as np
    import torch as th
    from gymnasium import spaces

    import sb3_latent_safe
    from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
    from sb3_latent_safe.common.latent.world_model import LatentWorldModel

    assert os.path.abspath(sb3_latent_safe.__file__).startswith(os.path.abspath(spec["root"])), sb3_latent_safe.__file__
    th.set_num_threads(1)
    seed = spec["seed"]

    generator = th.Generator().manual_seed(seed)
    batch_size, length, shape = 16, 16, (3, 64, 64)
    frames = th.zeros(batch_size, length, *shape, dtype=th.uint8)
    mask = th.rand(batch_size, length, *shape, generator=generator) < 0.15
    frames[mask] = th.randint(1, 256, (int(mask.sum()),), generator=generator).to(th.uint8)
    is_first = th.zeros(batch_size, length, dtype=th.bool)
    is_first[:, 0] = True
    batch = SequenceBatch(
        frames,
        th.rand(batch_size, length, 2, generator=generator) * 2 - 1,
        th.rand(batch_size, length, generator=generator),
        (th.rand(batch_size, length, generator=generator) < 0.1).float(),
        is_first,
        th.rand(batch_size, length, generator=generator) < 0.02,
    )

    def build():
        th.manual_seed(seed)
        obs_space = spaces.Box(0, 255, shape, np.uint8)
        act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        model = LatentWorldModel(obs_space, act_space, device="cpu", **BENCHMARK_WORLD_MODEL, **spec["kwargs"])
        return model, model.make_optimizer()

    model, optimizer = build()
    for _ in range(spec["warmup"]):
        model.update(batch, optimizer)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        command = json.loads(line)
        if command["op"] == "time":
            usage = resource.getrusage(resource.RUSAGE_SELF)
            start = time.perf_counter()
            for _ in range(command["n"]):
                model.update(batch, optimizer)
            seconds = time.perf_counter() - start
            after = resource.getrusage(resource.RUSAGE_SELF)
            result = dict(seconds=seconds, minflt=after.ru_minflt - usage.ru_minflt, stime=after.ru_stime - usage.ru_stime)
            print(json.dumps(result), flush=True)
        elif command["op"] == "exact":
            th.manual_seed(seed + 1)  # the same sampling noise in every worker
            fresh, fresh_optimizer = build()
            th.manual_seed(seed + 1)
            for _ in range(command["n"]):
                fresh.update(batch, fresh_optimizer)
            th.save({k: v.detach().clone() for k, v in fresh.state_dict().items()}, command["path"])
            print(json.dumps({"saved": command["path"]}), flush=True)
        else:
            return


class Worker:
    def __init__(self, name: str, root: str, kwargs: dict[str, Any], extra_env: dict[str, str], args: Args):
        self.name = name
        spec = dict(root=root, kwargs=kwargs, seed=args.seed, warmup=args.warmup)
        env = {**os.environ, _WORKER_ENV: json.dumps(spec), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **extra_env}
        self.process = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True
        )
        self.ready = False

    def call(self, **command: Any) -> dict[str, Any]:
        assert self.process.stdin is not None and self.process.stdout is not None
        if not self.ready:
            assert json.loads(self.process.stdout.readline())["ready"], self.name
            self.ready = True
        self.process.stdin.write(json.dumps(command) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.name} exited with {self.process.wait()}")
        return json.loads(line)

    def close(self) -> None:
        if self.process.poll() is None:
            assert self.process.stdin is not None
            self.process.stdin.write(json.dumps({"op": "quit"}) + "\n")
            self.process.stdin.close()
            self.process.wait()


# ----- parent ---------------------------------------------------------------------------------------------------------


def ensure_base(args: Args) -> str:
    if not os.path.isdir(args.base_root):
        subprocess.run(["git", "-C", REPO, "worktree", "add", "--detach", args.base_root, args.base_commit], check=True)
    head = subprocess.run(["git", "-C", args.base_root, "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
    want = subprocess.run(["git", "-C", REPO, "rev-parse", args.base_commit], capture_output=True, text=True, check=True)
    if head.stdout.strip() != want.stdout.strip():
        raise SystemExit(f"{args.base_root} is at {head.stdout.strip()}, not {args.base_commit}")
    return head.stdout.strip()


def main(args: Args) -> None:
    import torch as th

    command = "python benchmarks/world_model_speed.py " + shlex.join(sys.argv[1:])
    base_sha = ensure_base(args)
    head_sha = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout
    dirty = subprocess.run(
        ["git", "-C", REPO, "status", "--porcelain", "sb3_latent_safe"], capture_output=True, text=True
    ).stdout.strip()
    load_start = os.getloadavg()
    roots = {"base": args.base_root, "head": REPO}
    workers = [Worker(name, roots[source], kwargs, env, args) for name, source, kwargs, env in VARIANTS]
    try:
        # exactness first (fresh models in every worker)
        params: dict[str, dict[str, Any]] = {}
        with tempfile.TemporaryDirectory() as tmp:
            for worker in workers:
                path = os.path.join(tmp, f"{len(params)}.pt")
                worker.call(op="exact", n=args.exact_updates, path=path)
                params[worker.name] = th.load(path)
        exact: dict[str, str] = {}
        for name, state in params.items():
            ref = params["base"]
            same = state.keys() == ref.keys() and all(th.equal(state[k], ref[k]) for k in ref)
            if same:
                exact[name] = "bit-identical"
            else:
                diff = max(float((state[k].float() - ref[k].float()).abs().max()) for k in ref)
                exact[name] = f"differs: max abs difference {diff:.3g}"
            print(f"{name}: {exact[name]}", flush=True)

        times: dict[str, list[float]] = {w.name: [] for w in workers}
        faults: dict[str, list[float]] = {w.name: [] for w in workers}
        system: dict[str, list[float]] = {w.name: [] for w in workers}
        for r in range(args.rounds):
            order = workers[r % len(workers) :] + workers[: r % len(workers)]
            for worker in order:
                result = worker.call(op="time", n=args.updates)
                times[worker.name].append(result["seconds"] / args.updates)
                faults[worker.name].append(result["minflt"] / args.updates)
                system[worker.name].append(result["stime"] / args.updates)
            latest = ", ".join(f"{k} {v[-1] * 1e3:.0f} ms" for k, v in times.items())
            print(f"round {r + 1}/{args.rounds}: {latest}", flush=True)
    finally:
        for worker in workers:
            worker.close()
    load_end = os.getloadavg()

    rows = []
    for name, source, kwargs, env in VARIANTS:
        ratios = [t / b for t, b in zip(times[name], times["base"], strict=True)]
        rows.append(
            f"| {name} | {'base worktree' if source == 'base' else 'this checkout'} | "
            f"{json.dumps(kwargs) if kwargs else 'defaults'} | {' '.join(f'{k}={v}' for k, v in env.items()) or '-'} | "
            f"{statistics.median(times[name]) * 1e3:.0f} | {statistics.median(faults[name]):.0f} | "
            f"{statistics.median(system[name]) * 1e3:.0f} | "
            f"{statistics.median(ratios):.3f} | {min(ratios):.3f} - {max(ratios):.3f} | {exact[name]} |"
        )
    load = "{:.2f} / {:.2f} / {:.2f}"
    text = "\n".join(
        [
            "# World-model update time: this checkout against the base commit, and the opt-in flags",
            "",
            f"Command: `{command}`",
            "",
            f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, torch "
            f"{th.__version__}, one torch thread per worker; load average (1/5/15 min) {load.format(*load_start)} at the "
            f"start, {load.format(*load_end)} at the end. The machine was shared with other long-running processes "
            "(training runs): read the milliseconds as noisy and the ratios (each measured against the base in the same "
            "round, the A/A row shows their noise) as the result.",
            "",
            f"Base: `{base_sha[:10]}` (git worktree at `{args.base_root}`); this checkout: `{head_sha.strip()}`"
            + (" with uncommitted changes under sb3_latent_safe/" if dirty else "")
            + ". Model: TRAINMIX_BENCHMARK's world_model_kwargs, 64 px RGB, batch 16 x 16 (synthetic, seed "
            f"{args.seed}). {args.rounds} rounds of {args.updates} updates per variant (order rotating), after "
            f"{args.warmup} warm-up updates. Exactness: parameters after {args.exact_updates} updates from the same "
            "seed and batch, against the base's.",
            "",
            "| variant | code | world_model_kwargs on top | worker environment | ms / update (median) | "
            "minor page faults / update | system ms / update | time / base (median over rounds) | range | exactness |",
            "|---|---|---|---|---|---|---|---|---|---|",
            *rows,
            "",
            "Per-round ms / update: " + "; ".join(f"{k}: " + ", ".join(f"{t * 1e3:.0f}" for t in v) for k, v in times.items()),
            "",
        ]
    )
    print(text)
    if args.out:
        with open(args.out, "w") as handle:
            handle.write(text)


if __name__ == "__main__":
    if _WORKER_ENV in os.environ:
        _worker()
    else:
        main(parse_args())
