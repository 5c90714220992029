"""
Imagination for the latent agents: the policy rolled through the world model's prior, and the measurements that
compare what the model imagines with what really happened.

- :func:`imagine`: ``H`` imagined steps from every start state, with the heads' rewards, costs, continuations and
  the critic's values, plus the policy distribution's location, std and entropy at every imagined state;
- :func:`discounted_outcomes`: imagined against real discounted return and cost from the same start states of
  real chunks, over the real steps each chunk holds after its start;
- :func:`newest_rollout`: the last real steps of every env in the replay buffer (acted by the current policy);
- :func:`action_statistics`: where the policy's locations sit, per action dimension, and how often its samples
  reach a bound (the collapse of docs/latent_swppo_results.md: every sample clipped to full brake).

Timing, for one start state (real row ``t`` of a chunk; docs/design.md section 4's row convention)::

    real rows      o_t, a_{t-1}, r_t, c_t, is_first_t   (is_first_t: the RSSM reset before z_t)
    start          z_0 = posterior(o_t)        (detached: no gradient into the filter)

    imagined step k:   0        1        2      ...   H-1        H
    state              z_0      z_1      z_2          z_{H-1}    z_H
    action             a_0      a_1      a_2          a_{H-1}
    value              v_0      v_1      v_2          v_{H-1}    v_H (bootstrap only)
    reward r_hat(z_k)  (real)   r_1      r_2          r_{H-1}    r_H
    cost   c_hat(z_k)  (real)   c_1      c_2          c_{H-1}    c_H
    cont   p(z_k)      p_0      p_1      p_2          p_{H-1}    p_H

    buffer row k   = (z_k, a_k, log pi(a_k|z_k), v_k, reward r_{k+1}, cost c_{k+1}, cont p_{k+1},
                      weight p_0 * ... * p_k)
    delta_k        = r_{k+1} + gamma * p_{k+1} * v_{k+1} - v_k
    advantage_k    = delta_k + gamma * lambda * p_{k+1} * advantage_{k+1}      (advantage_H = 0)

The heads on ``z_k`` predict what is received on *arriving* at ``z_k``, so the reward of taking ``a_k`` in ``z_k``
is ``r_hat(z_{k+1})``; ``r_hat(z_0)`` belongs to the real step that led to ``o_t`` and is never used.
"""

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch as th

from sb3_latent_safe.common.distributions import per_dimension
from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer
from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.latent.world_model import RSSMState

if TYPE_CHECKING:
    from sb3_latent_safe.latent_swppo.policies import BEVPolicy

__all__ = ["Imagined", "action_statistics", "discounted_outcomes", "imagine", "newest_rollout"]

#: a sample counts as "at a bound" within this fraction of the action range of it (or past it)
AT_BOUND_FRACTION = 0.01


class Imagined(NamedTuple):
    """
    ``H`` imagined steps from ``N`` start states (module docstring), start state first.

    :param features: ``z_0 .. z_H`` ``(N, H + 1, F)``
    :param actions: ``a_0 .. a_{H-1}`` as sampled (unclipped) ``(N, H, A)``
    :param log_probs: ``log pi(a_k | z_k)`` ``(N, H)``
    :param values: ``v(z_0) .. v(z_H)`` of the critic that gives the baseline and bootstrap ``(N, H + 1)``
    :param rewards: ``r_hat(z_1) .. r_hat(z_H)`` ``(N, H)``
    :param costs: ``P(c = 1 | z_1) .. P(c = 1 | z_H)`` ``(N, H)``
    :param continuation: ``p_0 .. p_H`` ``(N, H + 1)``
    :param weights: ``p_0 * ... * p_k`` ``(N, H)``
    :param locations: the policy's location at ``z_k`` ``(N, H, A)``
    :param stds: its std ``(N, H, A)``
    :param entropies: its entropy per dimension ``(N, H, A)``
    """

    features: th.Tensor
    actions: th.Tensor
    log_probs: th.Tensor
    values: th.Tensor
    rewards: th.Tensor
    costs: th.Tensor
    continuation: th.Tensor
    weights: th.Tensor
    locations: th.Tensor
    stds: th.Tensor
    entropies: th.Tensor


@th.no_grad()
def imagine(policy: "BEVPolicy", start: RSSMState, horizon: int, slow_values: bool = False) -> Imagined:
    """
    Roll ``policy`` ``horizon`` steps through the world model's prior from ``start`` (sampled actions and states).

    :param policy: the latent agent's policy (world model, actor, critic)
    :param start: start states, leading shape ``(N,)`` or ``(B, L)``; detached here
    :param horizon: ``H``
    :param slow_values: take the values from the slow critic (:meth:`BEVPolicy.predict_slow_values`)
    :return: the imagined steps
    """
    world_model = policy.world_model
    log_probs: list[th.Tensor] = []
    stats: list[tuple[th.Tensor, th.Tensor, th.Tensor]] = []

    def act(features: th.Tensor) -> th.Tensor:
        distribution = policy.get_distribution(features)
        actions = distribution.get_actions()
        log_probs.append(distribution.log_prob(actions))
        stats.append(per_dimension(distribution))
        return actions

    states, actions = world_model.rssm.imagine(start.detach(), act, horizon)  # (N, H + 1), actions (N, H, A)
    features = world_model.features(states)  # (N, H + 1, F)
    n_starts = features.shape[0]
    critic = policy.predict_slow_values if slow_values else policy.predict_values
    values = critic(features.flatten(0, 1)).reshape(n_starts, horizon + 1)
    cont = world_model.continuation_probability(features)  # p_0 .. p_H: (N, H + 1)
    locations, stds, entropies = (th.stack(parts, 1) for parts in zip(*stats, strict=True))  # H x (N, A) -> (N, H, A)
    return Imagined(
        features=features,
        actions=actions,
        log_probs=th.stack(log_probs, 1),
        values=values,
        rewards=world_model.reward(features[:, 1:]),  # r_hat(z_{k+1}): (N, H)
        costs=world_model.cost_probability(features[:, 1:]),
        continuation=cont,
        weights=th.cumprod(cont[:, :-1], dim=1),  # p_0 * ... * p_k: (N, H)
        locations=locations,
        stds=stds,
        entropies=entropies,
    )


def discounted_outcomes(imagined: Imagined, batch: SequenceBatch, gamma: float) -> dict[str, float]:
    """
    Imagined against real discounted return and cost from the start states of ``batch``'s rows, over the real
    steps each chunk holds after its start (at most ``H``, cut at a new episode), so both sums cover the same steps.

    :param imagined: imagination from the posterior of every row of ``batch`` (``N = B * L`` start states)
    :param batch: the real chunks ``(B, L)``
    :param gamma: discount factor
    :return: ``imagined_return``, ``real_return``, ``return_gap`` (imagined minus real), ``imagined_cost`` and
        ``real_cost``: means over the start states that have at least one real step after them
    """
    n_chunks, length = batch.rewards.shape
    horizon = imagined.rewards.shape[1]
    assert imagined.rewards.shape[0] == n_chunks * length, (imagined.rewards.shape, batch.rewards.shape)
    device = batch.rewards.device
    predicted = {
        "return": (imagined.rewards * imagined.weights).reshape(n_chunks, length, horizon),
        "cost": (imagined.costs * imagined.weights).reshape(n_chunks, length, horizon),
    }
    real = {"return": batch.rewards, "cost": batch.costs}
    is_first, is_terminal = batch.is_first, batch.is_terminal
    inside = th.ones(n_chunks, length, dtype=th.bool, device=device)  # step j is in the start's episode
    alive = ~is_terminal  # the real episode goes on after step j - 1
    sums = {f"{kind}_{name}": th.zeros(n_chunks, length, device=device) for kind in ("imagined", "real") for name in real}
    has_step = th.zeros_like(inside)
    for j in range(1, min(horizon, length - 1) + 1):
        inside = inside.clone()
        inside[:, length - j :] = False
        inside[:, : length - j] &= ~is_first[:, j:]
        has_step |= inside
        discount = gamma ** (j - 1)
        for name, values in real.items():
            real_next = th.zeros(n_chunks, length, device=device)
            real_next[:, : length - j] = values[:, j:]
            sums[f"real_{name}"] += discount * real_next * (inside & alive)
            sums[f"imagined_{name}"] += discount * predicted[name][:, :, j - 1] * inside
        terminal_next = th.zeros_like(inside)
        terminal_next[:, : length - j] = is_terminal[:, j:]
        alive = alive & ~terminal_next
    count = has_step.sum().clamp(min=1)
    means = {key: float((value * has_step).sum() / count) for key, value in sums.items()}
    means["return_gap"] = means["imagined_return"] - means["real_return"]
    return means


def newest_rows(buffer: SequenceReplayBuffer, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(rows, cols)`` of the newest ``length`` rows of every env, oldest first: ``array[rows, cols]`` is
    ``(n_envs, length)``."""
    rows = (buffer.pos[:, None] - length + np.arange(length)) % buffer.buffer_size
    return rows, np.arange(buffer.n_envs)[:, None]


def newest_rollout(buffer: SequenceReplayBuffer, length: int) -> SequenceBatch | None:
    """
    The newest ``length`` rows of every env of ``buffer`` (one chunk per env, oldest row first), or None while an
    env holds fewer. After a collection of ``length`` steps per env these are the steps the current policy acted.
    """
    if length < 2 or int(buffer.steps_per_env.min()) < length:
        return None
    rows, cols = newest_rows(buffer, length)

    def to_torch(array: np.ndarray) -> th.Tensor:
        return th.from_numpy(array).to(buffer.device)

    return SequenceBatch(
        observations=to_torch(buffer.observations[rows, cols]),
        actions=to_torch(buffer.actions[rows, cols]),
        rewards=to_torch(buffer.rewards[rows, cols]),
        costs=to_torch(buffer.costs[rows, cols]),
        is_first=to_torch(buffer.is_first[rows, cols]),
        is_terminal=to_torch(buffer.is_terminal[rows, cols]),
    )


def action_statistics(imagined: Imagined, low: np.ndarray, high: np.ndarray) -> dict[str, float]:
    """
    Per action dimension ``d`` over every imagined state: the mean of the policy's location and its 5th and 95th
    percentiles, the fraction of sampled actions within :data:`AT_BOUND_FRACTION` of the range of a bound (or
    past it), the mean std and the mean entropy.

    :return: ``action{d}_loc_mean``, ``action{d}_loc_p05``, ``action{d}_loc_p95``, ``action{d}_at_bound``,
        ``action{d}_std``, ``action{d}_entropy``
    """
    locations = imagined.locations.flatten(0, 1)  # (N, H, A) -> (N*H, A)
    actions = imagined.actions.flatten(0, 1)
    low_t = th.as_tensor(low, dtype=actions.dtype, device=actions.device)
    high_t = th.as_tensor(high, dtype=actions.dtype, device=actions.device)
    margin = AT_BOUND_FRACTION * (high_t - low_t)
    at_bound = ((actions <= low_t + margin) | (actions >= high_t - margin)).float().mean(0)
    quantiles = th.quantile(locations, th.tensor([0.05, 0.95], device=locations.device), dim=0)  # (2, A)
    stats: dict[str, float] = {}
    for d in range(locations.shape[1]):
        stats[f"action{d}_loc_mean"] = float(locations[:, d].mean())
        stats[f"action{d}_loc_p05"] = float(quantiles[0, d])
        stats[f"action{d}_loc_p95"] = float(quantiles[1, d])
        stats[f"action{d}_at_bound"] = float(at_bound[d])
        stats[f"action{d}_std"] = float(imagined.stds[..., d].mean())
        stats[f"action{d}_entropy"] = float(imagined.entropies[..., d].mean())
    return stats
