"""Scenario mixes: one env that draws a scenario per episode from the seed (the paper's train / test towns)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_latent_safe.envs.scenarios import SCENARIOS

TRAIN_MIX = ("SafeBEV-Highway-v0", "SafeBEV-Roundabout-v0", "SafeBEV-Intersection-v0")
TEST_MIX = ("SafeBEV-Merge-v0", "SafeBEV-Exit-v0", "SafeBEV-Racetrack-v0", "SafeBEV-TwoWay-v0", "SafeBEV-Crosswalk-v0")


class ScenarioMix(gym.Env):
    """Draws one of ``scenario_ids`` at every reset from the env's RNG (so the seed decides the scenario and the
    episode), and reports it in ``info["scenario"]``. All scenarios share the observation and action spaces.

    :param scenario_ids: SafeBEV scenario ids to mix
    :param config: configuration passed to every scenario (keys must be valid for all of them)
    :param render_mode: as for the scenarios
    """

    metadata = {"render_modes": ["human", "rgb_array"]}

    def __init__(self, scenario_ids: tuple[str, ...] | list[str], config: dict | None = None, render_mode: str | None = None):
        unknown = [i for i in scenario_ids if i not in SCENARIOS]
        if unknown or not scenario_ids:
            raise ValueError(f"ScenarioMix needs known scenario ids, got unknown {unknown}; known: {sorted(SCENARIOS)}")
        self.scenario_ids = tuple(scenario_ids)
        self.render_mode = render_mode
        self.envs = [SCENARIOS[i](config=config, render_mode=render_mode) for i in self.scenario_ids]
        self.observation_space = self.envs[0].observation_space
        self.action_space = self.envs[0].action_space
        for env_id, env in zip(self.scenario_ids, self.envs, strict=True):
            if env.observation_space != self.observation_space or env.action_space != self.action_space:
                raise ValueError(f"{env_id} has other spaces than {self.scenario_ids[0]}: it cannot be mixed with it")
        self.current = 0

    @property
    def current_env(self) -> gym.Env:
        return self.envs[self.current]

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.current = int(self.np_random.integers(len(self.envs)))
        return self.current_env.reset(seed=int(self.np_random.integers(2**31 - 1)), options=options)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.current_env.step(action)

    def render(self) -> np.ndarray | None:
        return self.current_env.render()

    def close(self) -> None:
        for env in self.envs:
            env.close()
