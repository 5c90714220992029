"""
Cost-aware ``Monitor``: SB3's episode statistics plus the episode cost of the info contract.

:class:`CostMonitor` is a drop-in replacement for :class:`stable_baselines3.common.monitor.Monitor`.
At the end of an episode ``info["episode"]`` holds ``c`` (the sum of ``info["cost"]`` over the
episode) beside SB3's ``r``, ``l`` and ``t``, so ``model.ep_info_buffer`` carries it, and the monitor
CSV gets a ``c`` column that :func:`stable_baselines3.common.monitor.load_results` reads like any
other column::

    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_latent_safe.common.callbacks import EpisodeCostCallback
    from sb3_latent_safe.common.monitor import CostMonitor, make_cost_vec_env

    env = DummyVecEnv([lambda: CostMonitor(gym.make("SafeBEV-Highway-v0"), "logs/0")])
    # or, with make_vec_env's signature and one CSV per env rank:
    env = make_cost_vec_env("SafeBEV-Highway-v0", n_envs=4, monitor_dir="logs/")
    PPO("CnnPolicy", env).learn(10_000, callback=EpisodeCostCallback())

``make_vec_env(env_id, wrapper_class=CostMonitor)`` (and the RL Zoo's ``env_wrapper``) also works for
``ep_info_buffer``: CostMonitor is then the outermost monitor and its ``info["episode"]`` replaces
the one of the stock ``Monitor`` inside; only the stock monitor's CSV, which lacks ``c``, is written.

Besides the per-episode ``c`` the monitor keeps running totals over its whole life, episodes cut
short by an early reset included: ``total_cost`` and ``total_steps`` (``CostRate = total_cost /
total_steps``, see :func:`sb3_latent_safe.evaluation.metrics.cost_rate`).
"""

import math
import os
from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
from gymnasium.core import ActType, ObsType
from stable_baselines3.common.monitor import Monitor, ResultsWriter
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from sb3_latent_safe.common.validation import check_observation

__all__ = ["MISSING_COST_MODES", "CostMonitor", "env_name", "make_cost_vec_env", "step_cost"]

MISSING_COST_MODES = ("error", "zero")


def env_name(env: gym.Env) -> str:
    """
    A name for ``env`` in error messages: its registered id, else the class of the unwrapped env.

    :param env: the environment (wrapped or not)
    :return: the name
    """
    if env.spec is not None:
        return env.spec.id
    return type(env.unwrapped).__name__


def step_cost(info: dict[str, Any], missing_cost: str, where: str) -> float:
    """
    Read and check ``info["cost"]`` of one step (shared by :class:`CostMonitor` and the callbacks).

    :param info: the step's info dict
    :param missing_cost: ``"error"`` raises a ``KeyError`` when the key is absent, ``"zero"`` reads 0.0
    :param where: names the env and the step in error messages
    :return: the cost as a float
    """
    if "cost" not in info:
        if missing_cost == "zero":
            return 0.0
        raise KeyError(
            f"{where}: info has no 'cost' key. The env must follow the info contract "
            "(docs/design.md section 3: a float info['cost'] on every step); "
            "pass missing_cost='zero' to count a missing cost as 0.0."
        )
    cost = float(info["cost"])
    if not math.isfinite(cost):
        raise ValueError(f"{where}: info['cost'] is {cost}, expected a finite float (0.0 or 1.0 by the info contract)")
    return cost


def _check_missing_cost(missing_cost: str) -> None:
    if missing_cost not in MISSING_COST_MODES:
        raise ValueError(f"missing_cost must be one of {MISSING_COST_MODES}, got {missing_cost!r}")


class CostMonitor(Monitor):
    """
    A ``Monitor`` that also records the episode cost ``c`` (sum of ``info["cost"]``).

    ``c`` is added to ``info["episode"]`` and written as a CSV column right after ``r``, ``l``, ``t``.
    With ``override_existing=False`` the monitor appends to an existing file and keeps its header, so
    append only to files written by a ``CostMonitor``.

    :param env: the environment; every step's info must carry ``"cost"`` (the info contract)
    :param filename: the location to save a log file, can be None for no log
    :param allow_early_resets: allows the reset of the environment before it is done
    :param reset_keywords: extra keywords for the reset call, if extra parameters are needed at reset
    :param info_keywords: extra information to log, from the information return of ``env.step()``
    :param override_existing: appends to file if ``filename`` exists, otherwise override existing files (default)
    :param missing_cost: ``"error"`` (default) raises a ``KeyError`` on a step whose info has no
        ``"cost"``; ``"zero"`` counts it as 0.0 (for envs without costs)
    :param check_observations: refuse an observation from ``reset()``/``step()`` that does not fit the observation
        space (dtype, shape, NaN/inf) with an error naming the env and the step, before a ``VecEnv`` silently casts
        it into its buffer (:func:`~sb3_latent_safe.common.validation.check_observation`)

    A NaN or infinite reward or ``info["cost"]`` raises a ``ValueError`` naming the env and the step.
    """

    def __init__(
        self,
        env: gym.Env,
        filename: str | None = None,
        allow_early_resets: bool = True,
        reset_keywords: tuple[str, ...] = (),
        info_keywords: tuple[str, ...] = (),
        override_existing: bool = True,
        missing_cost: str = "error",
        check_observations: bool = True,
    ):
        _check_missing_cost(missing_cost)
        if "c" in info_keywords or "c" in reset_keywords:
            raise ValueError("'c' is the episode-cost column of CostMonitor: remove it from info_keywords/reset_keywords")
        # The parent would open the file with a header lacking "c": open it here instead.
        super().__init__(
            env,
            filename=None,
            allow_early_resets=allow_early_resets,
            reset_keywords=reset_keywords,
            info_keywords=info_keywords,
            override_existing=override_existing,
        )
        if filename is not None:
            self.results_writer = ResultsWriter(
                filename,
                header={"t_start": self.t_start, "env_id": str(env.spec.id if env.spec is not None else None)},
                extra_keys=("c", *reset_keywords, *info_keywords),
                override_existing=override_existing,
            )
        self.missing_cost = missing_cost
        self.check_observations = check_observations
        self.episode_cost = 0.0
        self.episode_costs: list[float] = []
        self.total_cost = 0.0

    def reset(self, **kwargs) -> tuple[ObsType, dict[str, Any]]:
        """
        Reset the environment and the running episode cost (the total cost is kept).

        :param kwargs: passed to ``Monitor.reset``
        :return: the first observation and the reset info
        """
        result = super().reset(**kwargs)
        self.episode_cost = 0.0
        if self.check_observations:
            where = f"CostMonitor({env_name(self.env)}): observation of reset() (step {self.total_steps} since creation)"
            check_observation(result[0], self.observation_space, where, batched=False)
        return result

    def step(self, action: ActType) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        """
        Step the environment, accumulate the cost and, at episode end, add ``c`` to ``info["episode"]``.

        :param action: the action
        :return: observation, reward, terminated, truncated, information
        """
        # The parent writes the CSV row inside step(), before "c" is known: hold the writer back
        # for that call and write the complete row below.
        writer, self.results_writer = self.results_writer, None
        try:
            observation, reward, terminated, truncated, info = super().step(action)
        finally:
            self.results_writer = writer
        # super().step() already counted this step in total_steps (1-based count).
        where = (
            f"CostMonitor({env_name(self.env)}), step {len(self.rewards) - 1} of the episode "
            f"(step {self.total_steps - 1} since the monitor was created)"
        )
        if not math.isfinite(float(reward)):
            raise ValueError(f"{where}: reward is {float(reward)}, expected a finite float")
        cost = step_cost(info, self.missing_cost, where)
        if self.check_observations:
            check_observation(observation, self.observation_space, f"{where}: observation", batched=False)
        self.episode_cost += cost
        self.total_cost += cost
        if terminated or truncated:
            ep_info = info["episode"]
            ep_info["c"] = round(self.episode_cost, 6)
            self.episode_costs.append(self.episode_cost)
            if self.results_writer is not None:
                self.results_writer.write_row(ep_info)
        return observation, reward, terminated, truncated, info

    def get_episode_costs(self) -> list[float]:
        """
        :return: the cost of every finished episode
        """
        return self.episode_costs

    def get_total_cost(self) -> float:
        """
        :return: all cost seen since the monitor was created, unfinished episodes included
        """
        return self.total_cost


def make_cost_vec_env(
    env_id: str | Callable[..., gym.Env],
    n_envs: int = 1,
    seed: int | None = None,
    start_index: int = 0,
    monitor_dir: str | None = None,
    wrapper_class: Callable[[gym.Env], gym.Env] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    vec_env_cls: type[DummyVecEnv | SubprocVecEnv] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    monitor_kwargs: dict[str, Any] | None = None,
    wrapper_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """
    ``stable_baselines3.common.env_util.make_vec_env`` with :class:`CostMonitor` in place of ``Monitor``.

    Same arguments and the same wrapping order (``wrapper_class`` goes outside the monitor); the CSV
    of env rank ``i`` is ``monitor_dir/i.monitor.csv`` with the extra ``c`` column.
    ``monitor_kwargs`` may hold ``missing_cost``. One difference: ``env_kwargs`` go to ``gym.make``
    unchanged, where ``make_vec_env`` adds ``render_mode="rgb_array"``; pass it yourself for videos.

    :return: the wrapped ``VecEnv``
    """
    env_kwargs = env_kwargs or {}
    monitor_kwargs = monitor_kwargs or {}
    wrapper_kwargs = wrapper_kwargs or {}
    _check_missing_cost(monitor_kwargs.get("missing_cost", "error"))

    def make_env(rank: int) -> Callable[[], gym.Env]:
        def _init() -> gym.Env:
            env = gym.make(env_id, **env_kwargs) if isinstance(env_id, str) else env_id(**env_kwargs)
            if seed is not None:
                # As make_vec_env: only the action space here, the env is seeded at the first reset.
                env.action_space.seed(seed + rank)
            monitor_path = None
            if monitor_dir is not None:
                os.makedirs(monitor_dir, exist_ok=True)
                monitor_path = os.path.join(monitor_dir, str(rank))
            env = CostMonitor(env, filename=monitor_path, **monitor_kwargs)
            if wrapper_class is not None:
                env = wrapper_class(env, **wrapper_kwargs)
            return env

        return _init

    vec_env_cls = vec_env_cls or DummyVecEnv
    vec_env = vec_env_cls([make_env(i + start_index) for i in range(n_envs)], **(vec_env_kwargs or {}))
    vec_env.seed(seed)
    return vec_env
