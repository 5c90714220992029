"""Gymnasium ids of the SafeBEV scenarios, registered on ``import sb3_latent_safe``."""

from __future__ import annotations

import difflib
from typing import Any

import gymnasium as gym

from sb3_latent_safe.envs.mix import TEST_MIX, TRAIN_MIX
from sb3_latent_safe.envs.scenarios import SCENARIOS

MIXES = {"SafeBEV-TrainMix-v0": TRAIN_MIX, "SafeBEV-TestMix-v0": TEST_MIX}
ENV_IDS = sorted(SCENARIOS) + sorted(MIXES)


def register_envs() -> None:
    """Register every SafeBEV id with gymnasium (idempotent)."""
    for env_id, cls in SCENARIOS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"{cls.__module__}:{cls.__name__}")
    for env_id, scenario_ids in MIXES.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="sb3_latent_safe.envs.mix:ScenarioMix", kwargs={"scenario_ids": scenario_ids})


def make_safe_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make`` for a SafeBEV id, with an error that lists the known ids when the id is unknown."""
    if env_id not in ENV_IDS:
        close = difflib.get_close_matches(env_id, ENV_IDS, n=3)
        hint = f" Did you mean {close}?" if close else ""
        raise ValueError(f"Unknown SafeBEV scenario id {env_id!r}.{hint} Known ids: {ENV_IDS}")
    register_envs()
    return gym.make(env_id, **kwargs)
