"""Give any highway-env environment (ours or stock) this project's observation, action, reward and costs.

It cannot be a ``gym.Wrapper`` around ``gym.make``: ``roundabout-v0``, ``merge-v0`` and ``two-way-v0`` compute
their discrete-action reward inside their own constructor and crash with continuous actions. The factory
instead builds a subclass with :class:`~sb3_latent_safe.envs.safe_driving.SafeDrivingMixin` first in the MRO,
so reward, info and termination are ours before the first reset. Where the env has no route, one is planned
from the ego's lane with seeded choices at branches (:func:`~sb3_latent_safe.envs.route.plan_route`).

Limits: the stock env's own ``step`` is replaced by ours, so per-step extras of a stock ``step`` do not run,
except traffic spawning of envs that have ``_spawn_vehicle``/``_clear_vehicles`` (``intersection-v0``).
The ``observation`` and ``action`` entries of a registered env's configuration are ignored (ours replace them).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import load_env_creator
from highway_env.envs.common.abstract import AbstractEnv

from sb3_latent_safe.envs.safe_driving import _OWNED_KEYS, SafeDrivingMixin
from sb3_latent_safe.envs.scenarios import _TrafficObeysLimits


class _SpawnLikeStockStep:
    """Run the traffic spawning that some stock envs do in their own ``step`` (which the mixin bypasses)."""

    def _after_simulate(self) -> None:
        if hasattr(self, "_clear_vehicles") and hasattr(self, "_spawn_vehicle") and "spawn_probability" in self.config:
            self._clear_vehicles()
            self._spawn_vehicle(spawn_probability=self.config["spawn_probability"])


@functools.cache
def safe_env_class(base: type) -> type:
    """The SafeBEV version of a highway-env env class."""
    if not (isinstance(base, type) and issubclass(base, AbstractEnv)):
        raise TypeError(f"safe_env_class needs a highway-env AbstractEnv subclass, got {base!r}")
    return type(f"Safe{base.__name__}", (SafeDrivingMixin, _SpawnLikeStockStep, _TrafficObeysLimits, base), {})


def make_safe_highway_env(env: str | type, config: dict | None = None, render_mode: str | None = None, **kwargs: Any):
    """Build ``env`` (a registered highway-env id such as ``"roundabout-v0"``, or an env class) with our
    observation, continuous action, reward, costs and info contract.

    :param env: gymnasium id or ``AbstractEnv`` subclass
    :param config: configuration (our keys, see ``SAFE_DRIVING_DEFAULTS``, and the base env's own keys)
    :param render_mode: ``None``, ``"rgb_array"`` or ``"human"``
    """
    env_id = None
    base_config: dict = {}
    if isinstance(env, str):
        env_id = env
        try:
            spec = gym.spec(env)
        except gym.error.Error as error:
            raise ValueError(f"Unknown env id {env!r} for make_safe_highway_env: {error}") from error
        base = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
        base_config = {k: v for k, v in dict(spec.kwargs.get("config") or {}).items() if k not in _OWNED_KEYS}
    else:
        base = env
    cls = safe_env_class(base)
    instance = cls(config={**base_config, **(config or {})}, render_mode=render_mode, **kwargs)
    instance.scenario_id = env_id or base.__name__
    return instance
