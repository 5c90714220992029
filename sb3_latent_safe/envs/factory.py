"""Give any highway-env environment (ours or stock) this project's observation, action, reward and costs.

It cannot be a ``gym.Wrapper`` around ``gym.make``: ``roundabout-v0``, ``merge-v0`` and ``two-way-v0`` compute
their discrete-action reward inside their own constructor and crash with continuous actions. The factory
instead builds a subclass with :class:`~sb3_latent_safe.envs.safe_driving.SafeDrivingMixin` first in the MRO,
so reward, info and termination are ours before the first reset. Where the env has no route, one is planned
from the ego's lane with seeded choices at branches (:func:`~sb3_latent_safe.envs.route.plan_route`).

Limits: the stock env's own ``step`` is replaced by ours, so per-step extras of a stock ``step`` do not run,
except traffic spawning of envs that have ``_spawn_vehicle``/``_clear_vehicles`` (``intersection-v0``).
The ``observation`` and ``action`` entries of a registered env's configuration are ignored (ours replace them).

Stock envs on which no route can be followed are refused with a ``ValueError`` naming the env and the reason
(:data:`UNSUPPORTED`: the parking envs and ``lane-keeping-v0``). Roads with tight curves (roundabouts, racetracks,
the U-turn) get the steering range and route tolerance of our scenario on the same road (:data:`ROAD_DEFAULTS`):
with the default 0.15 rad the ego cannot turn as tightly as the lanes do and leaves the route in the first curve.
``tests/test_envs_stock.py`` drives every id the installed highway-env registers with the scripted driver.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import load_env_creator
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.lane_keeping_env import LaneKeepingEnv
from highway_env.envs.parking_env import ParkingEnv
from highway_env.envs.racetrack_env import RacetrackEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.envs.u_turn_env import UTurnEnv

from sb3_latent_safe.envs.safe_driving import _OWNED_KEYS, SafeDrivingMixin
from sb3_latent_safe.envs.scenarios import SafeIntersectionEnv, SafeRacetrackEnv, SafeRoundaboutEnv, _TrafficObeysLimits

#: stock env classes (and their subclasses) on which no route can be followed, with the reason
UNSUPPORTED: dict[type, str] = {
    ParkingEnv: (
        "it is a goal-conditioned parking task (reach a parking spot), with no road to drive along: every step leaves "
        "the route, so every episode ends at its first step with cost 1"
    ),
    LaneKeepingEnv: (
        "its ego is a steering-only bicycle model that starts off its lane, so every episode ends off route at its "
        "first step (its constructor takes no render_mode either); SafeBEV-LaneKeep-v0 is this project's "
        "lane-keeping scenario"
    ),
}

_CURVE_KEYS = ("steering_range", "reward_d_max")
#: default configuration of stock envs on roads with tight curves (the user's and the registered config win):
#: the steering range and route tolerance of our scenario on that road; the U-turn takes the racetrack's
ROAD_DEFAULTS: dict[type, dict] = {
    RoundaboutEnv: {key: SafeRoundaboutEnv.scenario_config()[key] for key in _CURVE_KEYS},
    RacetrackEnv: {key: SafeRacetrackEnv.scenario_config()[key] for key in _CURVE_KEYS},
    UTurnEnv: {"steering_range": SafeRacetrackEnv.scenario_config()["steering_range"]},
    # IntersectionEnv sets IDM parameters on its traffic class at every reset: a class of its own (traffic_control.py)
    IntersectionEnv: {"other_vehicles_type": SafeIntersectionEnv.scenario_config()["other_vehicles_type"]},
}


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
    name = repr(env_id) if env_id is not None else getattr(base, "__name__", repr(base))
    for unsupported, reason in UNSUPPORTED.items():
        if isinstance(base, type) and issubclass(base, unsupported):
            raise ValueError(
                f"make_safe_highway_env does not support {name} ({base.__name__}): {reason}. Use a highway-env env "
                f"whose ego drives along roads (highway, merge, exit, intersection, roundabout, racetrack, two-way, "
                f"u-turn) or a SafeBEV-* id"
            )
    road_defaults = next(
        (defaults for road, defaults in ROAD_DEFAULTS.items() if isinstance(base, type) and issubclass(base, road)), {}
    )
    cls = safe_env_class(base)
    instance = cls(config={**road_defaults, **base_config, **(config or {})}, render_mode=render_mode, **kwargs)
    instance.scenario_id = env_id or base.__name__
    return instance
