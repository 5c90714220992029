"""
Imagined trajectories for PPO in latent space (paper section 4.4; docs/design.md section 5, step 3).

:class:`ImaginationBuffer` subclasses SB3's ``RolloutBuffer`` so that PPO-style code reads it the usual way
(``get(batch_size)``, ``values``, ``returns``), but it holds trajectories that the world model *imagined*: its
"observations" are latent features ``[belief, state]``, its "envs" are the ``N`` start states imagination
branched from, and its rows are the ``H`` imagined steps. Rewards, costs and continuations are the world model's
predictions, never real env outputs, and episode ends are soft: the continuation head gives ``P(the episode goes
on)``, which discounts the GAE recursion and weights each row (DreamerV2's discount weights).

Row ``k`` (``k = 0 .. H-1``) of start state ``n``::

    observations[k, n]   features of z_k            (z_0 = the posterior start state)
    actions[k, n]        a_k ~ pi(. | z_k)
    log_probs[k, n]      log pi(a_k | z_k)
    values[k, n]         v(z_k)
    rewards[k, n]        r_hat(z_{k+1})             received on arriving at z_{k+1}
    costs[k, n]          P(cost = 1 | z_{k+1})
    continuation[k, n]   P(cont = 1 | z_{k+1})      1 - P(z_{k+1} terminates the episode)
    weights[k, n]        prod_{j <= k} P(cont | z_j)  (z_k is still inside the episode)

and ``last_values = v(z_H)`` bootstraps the last row.
"""

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["ImaginationBuffer", "ImaginationBufferSamples"]


class ImaginationBufferSamples(NamedTuple):
    """
    A minibatch of imagined steps; the first six fields are those of SB3's ``RolloutBufferSamples``.

    :param observations: latent features ``(n, F)``
    :param actions: ``(n, A)``
    :param old_values: ``v(z_k)`` when imagined ``(n,)``
    :param old_log_prob: ``log pi_old(a_k | z_k)`` ``(n,)``
    :param advantages: GAE advantages ``(n,)``
    :param returns: TD(lambda) value targets ``(n,)``
    :param weights: continuation weights ``(n,)`` in [0, 1]
    :param costs: predicted cost of the state reached ``(n,)``
    """

    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    weights: th.Tensor
    costs: th.Tensor


class ImaginationBuffer(RolloutBuffer):
    """
    ``H`` imagined steps from each of ``N`` start states (see the module docstring for the row layout).

    :param buffer_size: the imagination horizon ``H``
    :param observation_space: ``Box`` of the latent features ``(F,)``
    :param action_space: the action space
    :param device: device of the sampled tensors
    :param gae_lambda: GAE lambda
    :param gamma: discount factor (multiplied by the continuation probability)
    :param n_envs: the number of start states ``N``
    """

    costs: np.ndarray
    continuation: np.ndarray
    weights: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        gae_lambda: float = 0.95,
        gamma: float = 0.99,
        n_envs: int = 1,
    ):
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"observation_space must be a 1-D Box of latent features, got {observation_space}")
        if int(buffer_size) < 1 or int(n_envs) < 1:
            raise ValueError(
                f"buffer_size (the horizon H) and n_envs (start states) must be >= 1, got {buffer_size}, {n_envs}"
            )
        super().__init__(
            buffer_size, observation_space, action_space, device, gae_lambda=gae_lambda, gamma=gamma, n_envs=n_envs
        )

    def reset(self) -> None:
        super().reset()
        shape = (self.buffer_size, self.n_envs)
        self.costs = np.zeros(shape, dtype=np.float32)
        self.continuation = np.ones(shape, dtype=np.float32)
        self.weights = np.ones(shape, dtype=np.float32)

    def add(self, *args, **kwargs) -> None:
        """Not supported: imagination writes all ``H`` rows at once with :meth:`store`."""
        raise NotImplementedError("ImaginationBuffer is filled by store(), with every imagined step at once")

    def store(
        self,
        observations: th.Tensor,
        actions: th.Tensor,
        log_probs: th.Tensor,
        values: th.Tensor,
        rewards: th.Tensor,
        costs: th.Tensor,
        continuation: th.Tensor,
        weights: th.Tensor,
    ) -> None:
        """
        Write every row (time first, as ``RolloutBuffer``); see the module docstring for what row ``k`` holds.

        :param observations: ``(H, N, F)``
        :param actions: ``(H, N, A)``
        :param log_probs: ``(H, N)``
        :param values: ``(H, N)``
        :param rewards: ``(H, N)``
        :param costs: ``(H, N)``
        :param continuation: ``(H, N)``
        :param weights: ``(H, N)``
        """
        self.reset()
        shape = (self.buffer_size, self.n_envs)
        arrays = {
            "observations": (observations, (*shape, *self.obs_shape)),
            "actions": (actions, (*shape, self.action_dim)),
            "log_probs": (log_probs, shape),
            "values": (values, shape),
            "rewards": (rewards, shape),
            "costs": (costs, shape),
            "continuation": (continuation, shape),
            "weights": (weights, shape),
        }
        for name, (value, expected) in arrays.items():
            array = value.detach().cpu().numpy() if isinstance(value, th.Tensor) else np.asarray(value)
            if array.shape != expected:
                raise ValueError(f"{name} must have shape {expected} (H, N, ...), got {array.shape}")
            getattr(self, name)[...] = array
        self.pos = self.buffer_size
        self.full = True

    def compute_returns_and_advantage(self, last_values: th.Tensor, dones: np.ndarray | None = None) -> None:
        """
        GAE(lambda) with the continuation head in place of ``dones``::

            delta_k = r_hat(z_{k+1}) + gamma * cont_{k+1} * v(z_{k+1}) - v(z_k)
            A_k     = delta_k + gamma * lambda * cont_{k+1} * A_{k+1}
            returns = A + values

        :param last_values: ``v(z_H)`` ``(N,)`` or ``(N, 1)``
        :param dones: unused (imagined episodes end through ``continuation``); kept for ``RolloutBuffer``'s signature
        """
        last = (
            last_values.detach().cpu().numpy().reshape(-1) if isinstance(last_values, th.Tensor) else np.asarray(last_values)
        )
        if last.shape != (self.n_envs,):
            raise ValueError(f"last_values must hold one value per start state ({self.n_envs},), got {last.shape}")
        next_values = np.concatenate([self.values[1:], last[None]], axis=0)  # v(z_{k+1}) for each row k: (H, N)
        deltas = self.rewards + self.gamma * self.continuation * next_values - self.values
        advantage = np.zeros(self.n_envs, dtype=np.float32)
        for step in reversed(range(self.buffer_size)):
            advantage = deltas[step] + self.gamma * self.gae_lambda * self.continuation[step] * advantage
            self.advantages[step] = advantage
        self.returns = self.advantages + self.values

    _FLAT_FIELDS = ("observations", "actions", "values", "log_probs", "advantages", "returns", "weights", "costs")

    def get(self, batch_size: int | None = None) -> Generator[ImaginationBufferSamples, None, None]:  # type: ignore[override]
        """
        Shuffled minibatches over all ``H * N`` imagined steps.

        :param batch_size: minibatch size; everything at once if ``None``
        :return: a generator of :class:`ImaginationBufferSamples`
        """
        assert self.full, "store() the imagined steps before get()"
        total = self.buffer_size * self.n_envs
        if not self.generator_ready:
            for name in self._FLAT_FIELDS:
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])  # (H, N, ...) -> (N*H, ...)
            self.generator_ready = True
        indices = np.random.permutation(total)
        batch_size = total if batch_size is None else batch_size
        for start in range(0, total, batch_size):
            yield self._get_samples(indices[start : start + batch_size])

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ImaginationBufferSamples:  # type: ignore[override]
        data = (
            self.observations[batch_inds],
            self.actions[batch_inds].astype(np.float32, copy=False),
            self.values[batch_inds].flatten(),
            self.log_probs[batch_inds].flatten(),
            self.advantages[batch_inds].flatten(),
            self.returns[batch_inds].flatten(),
            self.weights[batch_inds].flatten(),
            self.costs[batch_inds].flatten(),
        )
        return ImaginationBufferSamples(*(self.to_torch(array) for array in data))
