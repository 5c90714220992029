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
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import gymnasium as gym
import numpy as np

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.envs import SCENARIOS
from sb3_latent_safe.envs.scripted import ScriptedDriver, ZeroDriver

DRIVERS = {"zero": ZeroDriver, "scripted": ScriptedDriver}
WINDOW = 20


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
    env = gym.make(env_id)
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


def all_traces(seeds: list[int], steps: int, window: int = WINDOW, verbose: bool = False) -> dict[str, list[str]]:
    """Traces of every scenario x driver x seed."""
    traces = {}
    for env_id in sorted(SCENARIOS):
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
