"""Compact traces of SafeBEV episodes, to check that a speed-up of the env leaves every step bit-identical.

A trace drives one scenario from one seed for a number of steps with a reference driver (zero action or the scripted
route follower of :mod:`sb3_latent_safe.envs.scripted`), resetting with ``seed + 1000 * k`` when episode ``k``
ends. Every step (and every reset) becomes one JSON record: the SHA-256 of the observation's bytes, its shape and
dtype, the reward, ``terminated``, ``truncated`` and the whole ``info`` dict (floats as Python's shortest exact
repr, so two records are equal only if every number is bit-identical). The trace keeps a running SHA-256 over the
records and stores its first 16 hex digits every ``window`` steps: two traces agree up to step ``n`` exactly when
their checkpoints up to ``n`` agree, and the first differing checkpoint names the window of the first difference.

``tests/data/make_env_traces.py`` records the reference traces with the code of a reference commit;
``tests/test_env_exactness.py`` compares the current code with them.

numpy picks its SIMD kernels by CPU, and the last bits of float64 results can depend on the pick: the references
recorded on the machine of 2026-12-16 differed on the next day's (AMD EPYC with AVX2 and no AVX-512), same code,
on 17 of 36 traces (LaneKeep's from its first 20 scripted steps). So traces are recorded and compared in a process with numpy's
AVX-512 kernels switched off (``PORTABLE_NUMPY_ENV``, read by numpy at import): ``traces_in_subprocess``.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from typing import Any

import gymnasium as gym
import numpy as np

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.envs import SCENARIOS
from sb3_latent_safe.envs.scripted import ScriptedDriver, ZeroDriver

DRIVERS = {"zero": ZeroDriver, "scripted": ScriptedDriver}
WINDOW = 20
PORTABLE_NUMPY_ENV = {"NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"}


def numpy_is_portable() -> bool:
    """True in a process started with ``PORTABLE_NUMPY_ENV`` (numpy reads it once, at import)."""
    return all(os.environ.get(key) == value for key, value in PORTABLE_NUMPY_ENV.items())


def _default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable in an info dict: {type(value).__name__}")


def step_record(obs: np.ndarray, reward: float | None, terminated: bool, truncated: bool, info: dict) -> bytes:
    """One step as canonical JSON bytes (a reset has ``reward`` None)."""
    obs = np.ascontiguousarray(obs)
    record = [
        hashlib.sha256(obs.tobytes()).hexdigest(),
        list(obs.shape),
        str(obs.dtype),
        None if reward is None else float(reward),
        bool(terminated),
        bool(truncated),
        info,
    ]
    return json.dumps(record, sort_keys=True, default=_default, allow_nan=True).encode()


def trace(env_id: str, driver: str, seed: int, steps: int, window: int = WINDOW) -> list[str]:
    """Running-digest checkpoints every ``window`` steps of ``steps`` steps (``steps // window`` of them)."""
    # The references were recorded before the ego's start varied with the seed: that draw is not a speed-up to check.
    fixed_start = {"start_spread": False} if "start_spread" in SCENARIOS[env_id].default_config() else {}
    env = gym.make(env_id, config=fixed_start) if fixed_start else gym.make(env_id)
    try:
        drive = DRIVERS[driver](env)
        digest = hashlib.sha256()
        obs, info = env.reset(seed=seed)
        digest.update(step_record(obs, None, False, False, info))
        checkpoints, episode = [], 0
        for step in range(1, steps + 1):
            obs, reward, terminated, truncated, info = env.step(drive(obs))
            digest.update(step_record(obs, reward, terminated, truncated, info))
            if terminated or truncated:
                episode += 1
                obs, info = env.reset(seed=seed + 1000 * episode)
                digest.update(step_record(obs, None, False, False, info))
            if step % window == 0:
                checkpoints.append(digest.hexdigest()[:16])
        return checkpoints
    finally:
        env.close()


def trace_key(env_id: str, driver: str, seed: int) -> str:
    return f"{env_id}|{driver}|{seed}"


def all_traces(
    seeds: list[int], steps: int, window: int = WINDOW, verbose: bool = False, env_ids: list[str] | None = None
) -> dict[str, list[str]]:
    """Traces of every scenario (or of ``env_ids``) x driver x seed."""
    traces = {}
    for env_id in sorted(SCENARIOS) if env_ids is None else env_ids:
        for driver in DRIVERS:
            for seed in seeds:
                traces[trace_key(env_id, driver, seed)] = trace(env_id, driver, seed, steps, window)
                if verbose:
                    print(f"{env_id} {driver} seed {seed}: {traces[trace_key(env_id, driver, seed)][-1]}", flush=True)
    return traces


def first_difference(reference: list[str], current: list[str], window: int = WINDOW) -> str | None:
    """None when the traces agree; otherwise which steps hold the first difference."""
    for k, (a, b) in enumerate(zip(reference, current, strict=False)):
        if a != b:
            return f"steps {k * window + 1}-{(k + 1) * window} (checkpoint {k}: reference {a}, now {b})"
    if len(reference) != len(current):
        return f"different lengths: reference {len(reference)} checkpoints, now {len(current)}"
    return None


def traces_in_subprocess(jobs: list[tuple[str, str, int]], steps: int, window: int = WINDOW) -> dict[str, list[str]]:
    """``trace`` of every (env id, driver, seed) in ``jobs``, computed in a fresh process with ``PORTABLE_NUMPY_ENV``."""
    env = {**os.environ, **PORTABLE_NUMPY_ENV}
    request = json.dumps({"jobs": jobs, "steps": steps, "window": window})
    result = subprocess.run(
        [sys.executable, os.path.abspath(__file__)], input=request, capture_output=True, text=True, env=env, check=False
    )
    if result.returncode != 0:
        raise RuntimeError(f"the trace subprocess failed ({result.returncode}):\n{result.stderr[-4000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    # The subprocess side of traces_in_subprocess: a JSON request on stdin, one JSON line of traces on stdout.
    if not numpy_is_portable():
        raise SystemExit(f"run with {PORTABLE_NUMPY_ENV} in the environment")
    request = json.loads(sys.stdin.read())
    answer = {trace_key(e, d, s): trace(e, d, s, request["steps"], request["window"]) for e, d, s in request["jobs"]}
    print(json.dumps(answer))
