"""
A ``RolloutBuffer`` that also carries the safety cost of every real step, for the model-free safe PPO variants
(PPOLagrangian, SWPPO, RoachPPO).

Row ``t`` of env ``e`` holds SB3's ``(o_t, a_t, r_t, episode_start_t, v(o_t), log pi(a_t | o_t))`` and, beside it,
``c_t = info["cost"]`` of the same step: the cost of *arriving* at ``o_{t+1}`` by taking ``a_t`` in ``o_t``. When
the episode ended on that step, SB3's VecEnv has already reset the env, so ``o_{t+1}`` is not the next row: it is
kept in :attr:`CostRolloutBuffer.terminal_observations` (a collision's state is always such a terminal one).

Costs are written by :meth:`CostRolloutBuffer.record_step`, which the algorithm calls from
``_update_info_buffer`` (SB3 calls it on every step, after ``env.step`` and *before* ``add`` writes the same
row, so ``self.pos`` is that row). Cost values and their GAE are filled after the rollout by
:meth:`CostRolloutBuffer.compute_cost_returns_and_advantage`.
"""

from collections.abc import Generator
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["CostRolloutBuffer", "CostRolloutBufferSamples"]


class CostRolloutBufferSamples(NamedTuple):
    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    costs: th.Tensor
    old_cost_values: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor


class CostRolloutBuffer(RolloutBuffer):
    """
    :class:`~stable_baselines3.common.buffers.RolloutBuffer` with per-step costs, cost values, cost returns and
    cost advantages (GAE with the same ``gamma`` and ``gae_lambda`` as the reward), see the module docstring.

    :param buffer_size: steps per env
    :param observation_space: observation space (not a ``Dict``)
    :param action_space: action space
    :param device: PyTorch device
    :param gae_lambda: GAE lambda
    :param gamma: discount factor
    :param n_envs: number of envs
    """

    costs: np.ndarray
    cost_values: np.ndarray
    cost_returns: np.ndarray
    cost_advantages: np.ndarray
    truncated: np.ndarray
    #: ``(row, env) -> o_{t+1}`` for the steps that ended an episode (the reset observation is in the next row)
    terminal_observations: dict[tuple[int, int], np.ndarray]

    #: arrays flattened by ``get()`` beside SB3's own, in the order of the extra sample fields
    _extra_tensor_names: tuple[str, ...] = ("costs", "cost_values", "cost_advantages", "cost_returns")
    #: the NamedTuple of SB3's sample fields followed by one field per name of ``_extra_tensor_names``
    samples_class: ClassVar[type] = CostRolloutBufferSamples

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
    ):
        if isinstance(observation_space, spaces.Dict):
            raise ValueError("CostRolloutBuffer does not support Dict observation spaces")
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def reset(self) -> None:
        shape = (self.buffer_size, self.n_envs)
        self.costs = np.zeros(shape, dtype=np.float32)
        self.cost_values = np.zeros(shape, dtype=np.float32)
        self.cost_returns = np.zeros(shape, dtype=np.float32)
        self.cost_advantages = np.zeros(shape, dtype=np.float32)
        self.truncated = np.zeros(shape, dtype=bool)
        self.terminal_observations = {}
        super().reset()

    def record_step(self, costs: np.ndarray, infos: list[dict[str, Any]], dones: np.ndarray) -> None:
        """
        Store the costs of the step that ``add`` will write next (row ``self.pos``) and, for the envs whose episode
        ended, the terminal observation and whether it was a truncation.

        :param costs: ``info["cost"]`` per env ``(n_envs,)``
        :param infos: the step's infos
        :param dones: the step's dones ``(n_envs,)``
        """
        if self.full:
            raise RuntimeError("record_step() on a full buffer: call reset() first")
        self.costs[self.pos] = np.asarray(costs, dtype=np.float32)
        for env_idx in np.flatnonzero(dones):
            info = infos[env_idx]
            self.truncated[self.pos, env_idx] = bool(info.get("TimeLimit.truncated", False))
            terminal = info.get("terminal_observation")
            if terminal is not None:
                self.terminal_observations[(self.pos, int(env_idx))] = np.asarray(terminal)

    def compute_cost_returns_and_advantage(self, last_cost_values: th.Tensor | np.ndarray, dones: np.ndarray) -> None:
        """
        GAE on the costs, exactly as SB3 computes it on the rewards (``cost_values`` must be filled first).

        :param last_cost_values: cost value of the observation after the last row ``(n_envs,)``
        :param dones: whether the last row ended an episode ``(n_envs,)``
        """
        if isinstance(last_cost_values, th.Tensor):
            last_cost_values = last_cost_values.detach().cpu().numpy()
        last_cost_values = np.asarray(last_cost_values, dtype=np.float32).flatten()
        last_gae = np.zeros(self.n_envs, dtype=np.float32)
        for step in reversed(range(self.buffer_size)):
            if step == self.buffer_size - 1:
                next_non_terminal = 1.0 - np.asarray(dones, dtype=np.float32)
                next_values = last_cost_values
            else:
                next_non_terminal = 1.0 - self.episode_starts[step + 1]
                next_values = self.cost_values[step + 1]
            delta = self.costs[step] + self.gamma * next_values * next_non_terminal - self.cost_values[step]
            last_gae = delta + self.gamma * self.gae_lambda * next_non_terminal * last_gae
            self.cost_advantages[step] = last_gae
        self.cost_returns = self.cost_advantages + self.cost_values

    def get(self, batch_size: int | None = None) -> Generator[Any, None, None]:  # type: ignore[override]
        assert self.full, "get() needs a full buffer"
        if not self.generator_ready:
            # SB3 flattens its own arrays (n_steps, n_envs, ...) -> (n_steps * n_envs, ...) in super().get()
            for name in self._extra_tensor_names:
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
        yield from super().get(batch_size)

    def _extra_samples(self, batch_inds: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(
            self.__dict__[name][batch_inds].reshape(len(batch_inds), -1).squeeze(-1) for name in self._extra_tensor_names
        )

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> Any:  # type: ignore[override]
        base = super()._get_samples(batch_inds, env)
        extra = tuple(map(self.to_torch, self._extra_samples(batch_inds)))
        return self.samples_class(*base, *extra)
