"""
Callbacks that log the safety cost next to SB3's episode reward, for any SB3 algorithm.

:class:`EpisodeCostCallback` records two values that land in the same logger dump as
``rollout/ep_rew_mean``, for on-policy (PPO, A2C, ours) and off-policy (SAC, TD3, ...) algorithms:

- ``rollout/ep_cost_mean``: mean episode cost ``c`` over the window SB3 averages ``ep_rew_mean`` on
  (``model.ep_info_buffer``, ``stats_window_size`` episodes). Needs ``c`` in ``info["episode"]``,
  that is a :class:`~sb3_latent_safe.common.monitor.CostMonitor`; without one this key is not logged.
- ``rollout/cost_rate``: all cost / all env steps since training started (CostRate in docs/design.md
  section 7; random ``learning_starts`` steps included). Read from ``info["cost"]`` of every step,
  so it needs no monitor.

Getting episode costs with stock ``PPO``/``SAC``::

    from stable_baselines3 import SAC
    from sb3_latent_safe.common.callbacks import EpisodeCostCallback
    from sb3_latent_safe.common.monitor import make_cost_vec_env

    env = make_cost_vec_env("SafeBEV-Highway-v0", n_envs=1, monitor_dir="logs/sac")  # CostMonitor per env
    model = SAC("CnnPolicy", env, verbose=1)
    model.learn(100_000, callback=EpisodeCostCallback())
    # logger: rollout/ep_rew_mean, rollout/ep_len_mean, rollout/ep_cost_mean, rollout/cost_rate;
    # logs/sac/0.monitor.csv has columns r, l, t, c.

``make_vec_env(env_id, wrapper_class=CostMonitor)`` gives the same logger values (see
:mod:`sb3_latent_safe.common.monitor`). With the RL Zoo: ``env_wrapper:
sb3_latent_safe.common.monitor.CostMonitor`` and ``callback:
sb3_latent_safe.common.callbacks.EpisodeCostCallback`` in the hyperparameter YAML.

Timing: SB3 calls ``on_step`` before it moves the step's finished episodes into ``ep_info_buffer``,
and off-policy algorithms dump the logger inside the step loop (at episode ends) while on-policy
ones dump after ``on_rollout_end``. The callback therefore records both values on every step, with
the episodes finished on that step already counted in the window, and again at rollout end.
"""

from collections.abc import Iterable
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_latent_safe.common.monitor import MISSING_COST_MODES, step_cost

__all__ = ["EpisodeCostCallback"]


class EpisodeCostCallback(BaseCallback):
    """
    Log ``rollout/ep_cost_mean`` and ``rollout/cost_rate`` (see the module docstring).

    The totals behind ``cost_rate`` (``total_cost``, ``total_steps``) restart when a ``learn()`` call
    restarts the timestep counter (``reset_num_timesteps=True``, the default) and carry over when
    it continues one (``reset_num_timesteps=False``).

    :param missing_cost: ``"error"`` (default) raises a ``KeyError`` on a step whose info has no
        ``"cost"``; ``"zero"`` counts it as 0.0
    :param verbose: verbosity level
    """

    def __init__(self, missing_cost: str = "error", verbose: int = 0):
        super().__init__(verbose=verbose)
        if missing_cost not in MISSING_COST_MODES:
            raise ValueError(f"missing_cost must be one of {MISSING_COST_MODES}, got {missing_cost!r}")
        self.missing_cost = missing_cost
        self.total_cost = 0.0
        self.total_steps = 0
        self._ep_cost_mean: float | None = None

    def _on_training_start(self) -> None:
        if self.model.num_timesteps == 0:
            self.total_cost = 0.0
            self.total_steps = 0
        self._ep_cost_mean = self._window_cost_mean(())

    def _on_step(self) -> bool:
        infos: list[dict[str, Any]] = self.locals["infos"]
        for env_idx, info in enumerate(infos):
            self.total_cost += step_cost(
                info, self.missing_cost, f"EpisodeCostCallback: env {env_idx} at timestep {self.model.num_timesteps}"
            )
        self.total_steps += len(infos)
        new_episodes = [info["episode"] for info in infos if "episode" in info]
        if new_episodes:
            self._ep_cost_mean = self._window_cost_mean(new_episodes)
        self._record()
        return True

    def _on_rollout_end(self) -> None:
        # ep_info_buffer is up to date here for every SB3 algorithm.
        self._ep_cost_mean = self._window_cost_mean(())
        self._record()

    def _window_cost_mean(self, new_episodes: Iterable[dict[str, Any]]) -> float | None:
        """
        Mean ``c`` over ``ep_info_buffer`` as it is (or will be, once ``new_episodes`` are added).

        :param new_episodes: ``info["episode"]`` dicts of the current step; those already in the buffer
            (same object) are not added twice
        :return: the mean, or None when no episode in the window has ``c``
        """
        buffer = self.model.ep_info_buffer
        if buffer is None:
            return None
        window = list(buffer)
        window += [ep for ep in new_episodes if not any(ep is seen for seen in window)]
        if buffer.maxlen is not None:
            window = window[-buffer.maxlen :]
        costs = [ep["c"] for ep in window if "c" in ep]
        return float(np.mean(costs)) if costs else None

    def _record(self) -> None:
        if self._ep_cost_mean is not None:
            self.logger.record("rollout/ep_cost_mean", self._ep_cost_mean)
        if self.total_steps > 0:
            self.logger.record("rollout/cost_rate", self.total_cost / self.total_steps)


def with_episode_cost_callback(callback: MaybeCallback) -> list[BaseCallback]:
    """
    ``callback`` (any form SB3's ``learn`` accepts) as a list, with an :class:`EpisodeCostCallback` appended unless
    the caller already gave one: our algorithms log ``rollout/ep_cost_mean`` and ``rollout/cost_rate`` beside
    ``ep_rew_mean`` without extra setup. Pass the result on to SB3's ``_init_callback``.
    """
    if callback is None:
        callbacks: list[BaseCallback] = []
    elif isinstance(callback, CallbackList):
        callbacks = list(callback.callbacks)
    elif isinstance(callback, list):
        callbacks = list(callback)
    elif isinstance(callback, BaseCallback):
        callbacks = [callback]
    else:
        callbacks = [ConvertCallback(callback)]
    if not any(isinstance(cb, EpisodeCostCallback) for cb in callbacks):
        callbacks.append(EpisodeCostCallback())
    return callbacks
