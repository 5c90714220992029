"""
The callback our zoo hyperparameter files name: episode cost in the logs of ``rl_zoo3.train`` and of ``--optimize``.

rl_zoo3 wraps every env in SB3's own ``Monitor``, whose episode info has no cost; the YAMLs therefore also name
``env_wrapper: sb3_latent_safe.common.monitor.CostMonitor`` (outermost monitor: its ``info["episode"]`` carries ``c``).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from sb3_latent_safe.common.callbacks import EpisodeCostCallback

__all__ = ["ZooEpisodeCostCallback", "current_trial", "set_current_trial"]

_local = threading.local()


def set_current_trial(trial: Any) -> None:
    """Remember the Optuna trial being sampled in this thread (rl_zoo3 samples and trains a trial in one thread)."""
    _local.trial = trial


def current_trial() -> Any:
    """The Optuna trial last sampled in this thread, or None outside ``--optimize``."""
    return getattr(_local, "trial", None)


class ZooEpisodeCostCallback(EpisodeCostCallback):
    """
    :class:`~sb3_latent_safe.common.callbacks.EpisodeCostCallback` (``rollout/ep_cost_mean``, ``rollout/cost_rate``)
    that also sums the run up when training ends.

    At the end of ``learn()`` it prints one ``episode reward/cost`` line over the last training episodes (the
    zoo silences SB3's logger during ``--optimize`` trials), and inside an ``--optimize`` trial it stores the same
    figures as the trial's user attributes ``ep_rew_mean``, ``ep_cost_mean``, ``cost_rate`` and ``episodes``. They land
    in the study (and its report CSV as ``user_attrs_*``): rl_zoo3 maximises evaluation reward only, so the cost of
    each trial is there to be read next to its value.

    :param missing_cost: as :class:`EpisodeCostCallback`
    :param verbose: as :class:`EpisodeCostCallback`
    """

    def __init__(self, missing_cost: str = "error", verbose: int = 0):
        super().__init__(missing_cost=missing_cost, verbose=verbose)
        self.summary: dict[str, float] = {}

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self.summary = {}

    def _on_training_end(self) -> None:
        if self.summary:
            return  # rl_zoo3's learn() calls on_training_end() of its first callback a second time
        episodes = list(self.model.ep_info_buffer or [])
        summary: dict[str, float] = {"episodes": float(len(episodes))}
        if episodes:
            summary["ep_rew_mean"] = float(np.mean([ep["r"] for ep in episodes]))
            costs = [ep["c"] for ep in episodes if "c" in ep]
            if costs:
                summary["ep_cost_mean"] = float(np.mean(costs))
        if self.total_steps > 0:
            summary["cost_rate"] = self.total_cost / self.total_steps
        self.summary = summary
        print(
            f"sb3_latent_safe: last {len(episodes)} training episodes: "
            f"episode reward mean {summary.get('ep_rew_mean', float('nan')):.3f}, "
            f"episode cost mean {summary.get('ep_cost_mean', float('nan')):.3f}, "
            f"cost rate {summary.get('cost_rate', float('nan')):.4f}",
            flush=True,
        )
        trial = current_trial()
        if trial is not None:
            for key, value in summary.items():
                trial.set_user_attr(key, value)
