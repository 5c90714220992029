"""
Recurrent state-space model (PlaNet/Dreamer RSSM; paper section 4.2 and the transition model of section 5.2).

The latent state at step ``t`` is ``(h_t, s_t)``: ``h_t`` a deterministic GRU belief, ``s_t`` a diagonal-Gaussian
stochastic state. The prior ``p(s_t | h_t)`` comes from the belief alone; the posterior ``q(s_t | h_t, e_t)`` also
sees the embedding ``e_t`` of frame ``o_t``::

    h_t = GRU(h_{t-1}, dense([s_{t-1}, clip(a_{t-1})]))
    prior      s_t ~ N(mu(h_t), sigma(h_t))
    posterior  s_t ~ N(mu(h_t, e_t), sigma(h_t, e_t))

Actions are clipped to the action bounds before they enter the model (:meth:`RSSM.img_step`).
"""

from collections.abc import Callable
from typing import NamedTuple

import torch as th
from torch import nn

from sb3_latent_safe.common.latent.world_model.losses import kl_balance_loss
from sb3_latent_safe.common.latent.world_model.networks import dense, mlp

__all__ = ["RSSM", "RSSMState"]


class RSSMState(NamedTuple):
    """
    Latent state of the RSSM; every field has the same leading shape (``(B,)`` for one step, ``(B, T)`` for a
    sequence).

    :param belief: deterministic GRU state ``h`` ``(..., belief_size)``
    :param mean: mean of the stochastic state's Gaussian ``(..., state_size)``
    :param std: its standard deviation ``(..., state_size)``
    :param stoch: the stochastic state ``s`` (a sample, or the mean) ``(..., state_size)``
    """

    belief: th.Tensor
    mean: th.Tensor
    std: th.Tensor
    stoch: th.Tensor

    def map(self, fn: Callable[[th.Tensor], th.Tensor]) -> "RSSMState":
        """
        Apply ``fn`` to every field, e.g. ``state.map(lambda x: x[:, -1])`` for the last step of a sequence.

        :param fn: tensor -> tensor
        :return: the new state
        """
        return RSSMState(*(fn(x) for x in self))

    def detach(self) -> "RSSMState":
        """:return: the state with every field detached from the graph"""
        return self.map(th.Tensor.detach)


def _stack(states: list[RSSMState], dim: int) -> RSSMState:
    return RSSMState(*(th.stack(fields, dim) for fields in zip(*states, strict=True)))


class RSSM(nn.Module):
    """
    :param action_dim: ``A``
    :param embed_dim: size of the frame embeddings
    :param belief_size: GRU belief size (paper: 200)
    :param state_size: stochastic state size (paper: 30)
    :param hidden_size: width of the dense layers before and after the GRU (paper: 256)
    :param activation: activation class
    :param min_std: floor of the predicted std, which is ``2 * sigmoid(raw / 2) + min_std`` (DreamerV2's bounded
        std): with an unbounded std (softplus) nothing pins the latent scale, posterior means and stds grow together
        (|mean| ~ 50 after a few hundred updates on SafeBEV frames) and the GRU input saturates until the prior
        ignores the action
    :param action_low: lower action bound (scalar or ``(A,)``), ``-1`` by default
    :param action_high: upper action bound (scalar or ``(A,)``), ``1`` by default
    :param layer_norm: normalise the hidden dense layers (DreamerV2/V3; not in the paper)
    """

    def __init__(
        self,
        action_dim: int,
        embed_dim: int,
        belief_size: int = 200,
        state_size: int = 30,
        hidden_size: int = 256,
        activation: type[nn.Module] = nn.ELU,
        min_std: float = 0.1,
        action_low: float | th.Tensor = -1.0,
        action_high: float | th.Tensor = 1.0,
        layer_norm: bool = False,
    ):
        super().__init__()
        self.action_dim = action_dim
        self.belief_size = belief_size
        self.state_size = state_size
        self.min_std = min_std
        self.register_buffer("action_low", th.as_tensor(action_low, dtype=th.float32).expand(action_dim).clone())
        self.register_buffer("action_high", th.as_tensor(action_high, dtype=th.float32).expand(action_dim).clone())
        self.img_in = nn.Sequential(*dense(state_size + action_dim, hidden_size, activation, layer_norm))
        self.gru = nn.GRUCell(hidden_size, belief_size)
        self.prior_net = mlp(belief_size, 2 * state_size, hidden_size, 1, activation, layer_norm)
        self.post_net = mlp(belief_size + embed_dim, 2 * state_size, hidden_size, 1, activation, layer_norm)

    @property
    def feature_dim(self) -> int:
        """Size of :meth:`features`: ``belief_size + state_size``."""
        return self.belief_size + self.state_size

    def initial(self, batch: int) -> RSSMState:
        """
        The state before the first step of an episode: zero belief and state (unit std).

        :param batch: ``B``
        :return: a state of leading shape ``(B,)``
        """
        param = self.action_low
        zeros = th.zeros(batch, self.state_size, device=param.device)
        return RSSMState(th.zeros(batch, self.belief_size, device=param.device), zeros, th.ones_like(zeros), zeros)

    def features(self, state: RSSMState) -> th.Tensor:
        """
        :param state: any leading shape
        :return: ``[belief, stoch]`` ``(..., belief_size + state_size)``, the input of the heads and the policy
        """
        return th.cat([state.belief, state.stoch], -1)

    def clip_action(self, action: th.Tensor) -> th.Tensor:
        """:return: ``action`` clipped to ``[action_low, action_high]``"""
        return th.maximum(th.minimum(action, self.action_high), self.action_low)

    def _gaussian(self, net: nn.Module, x: th.Tensor, belief: th.Tensor, sample: bool) -> RSSMState:
        mean, raw_std = net(x).chunk(2, -1)
        std = 2.0 * th.sigmoid(raw_std / 2.0) + self.min_std
        stoch = mean + std * th.randn_like(std) if sample else mean  # reparameterised
        return RSSMState(belief, mean, std, stoch)

    def img_step(self, prev_state: RSSMState, action: th.Tensor, *, sample: bool = True) -> RSSMState:
        """
        One step of the prior: ``(h_{t-1}, s_{t-1}), a_{t-1} -> (h_t, s_t ~ p(s_t | h_t))``.

        :param prev_state: state at ``t-1``, leading shape ``(B,)``
        :param action: ``a_{t-1}`` ``(B, A)``, clipped to the action bounds here
        :param sample: sample ``s_t`` (reparameterised) or take the mean
        :return: the prior state at ``t``
        """
        x = self.img_in(th.cat([prev_state.stoch, self.clip_action(action)], -1))
        belief = self.gru(x, prev_state.belief)
        return self._gaussian(self.prior_net, belief, belief, sample)

    def obs_step(
        self,
        prev_state: RSSMState,
        prev_action: th.Tensor,
        embed: th.Tensor,
        is_first: th.Tensor | None = None,
        *,
        sample: bool = True,
    ) -> tuple[RSSMState, RSSMState]:
        """
        One filtering step: the prior from ``(prev_state, prev_action)``, then the posterior given ``embed``.
        Where ``is_first`` is true, ``prev_state`` is replaced by :meth:`initial` and ``prev_action`` by zeros, so the
        state does not depend on the previous episode.

        :param prev_state: state at ``t-1``, leading shape ``(B,)``
        :param prev_action: ``a_{t-1}`` ``(B, A)``
        :param embed: embedding of ``o_t`` ``(B, E)``
        :param is_first: ``(B,)`` bool, ``o_t`` starts an episode
        :param sample: sample the stochastic states or take their means
        :return: ``(posterior, prior)`` at ``t``
        """
        if is_first is not None:
            reset = is_first.reshape(-1, 1).bool()  # (B,) -> (B, 1)
            init = self.initial(reset.shape[0])
            prev_state = RSSMState(*(th.where(reset, i, x) for i, x in zip(init, prev_state, strict=True)))
            prev_action = th.where(reset, th.zeros_like(prev_action), prev_action)
        prior = self.img_step(prev_state, prev_action, sample=sample)
        post = self._gaussian(self.post_net, th.cat([prior.belief, embed], -1), prior.belief, sample)
        return post, prior

    def observe(
        self,
        embed: th.Tensor,
        actions: th.Tensor,
        is_first: th.Tensor,
        state: RSSMState | None = None,
        *,
        sample: bool = True,
    ) -> tuple[RSSMState, RSSMState]:
        """
        Filter a sequence: :meth:`obs_step` over ``t = 0 .. T-1``. Row ``t`` follows the replay buffer's convention:
        ``actions[:, t]`` is ``a_{t-1}``, the action that led to the frame embedded in ``embed[:, t]``.

        :param embed: ``(B, T, E)``
        :param actions: ``(B, T, A)``
        :param is_first: ``(B, T)`` bool
        :param state: state before step 0 (leading shape ``(B,)``); :meth:`initial` if ``None``
        :param sample: sample the stochastic states or take their means
        :return: ``(posterior, prior)``, leading shape ``(B, T)``
        """
        batch, length = embed.shape[:2]
        assert actions.shape[:2] == (batch, length) and is_first.shape == (batch, length), (
            embed.shape,
            actions.shape,
            is_first.shape,
        )
        if state is None:
            state = self.initial(batch)
        posts, priors = [], []
        for t in range(length):
            state, prior = self.obs_step(state, actions[:, t], embed[:, t], is_first[:, t], sample=sample)
            posts.append(state)
            priors.append(prior)
        return _stack(posts, 1), _stack(priors, 1)

    def imagine(
        self,
        start: RSSMState,
        policy: Callable[[th.Tensor], th.Tensor],
        horizon: int,
        *,
        sample: bool = True,
    ) -> tuple[RSSMState, th.Tensor]:
        """
        Roll ``policy`` ``horizon`` steps through the prior from ``start``. Gradients flow as the caller's grad mode
        allows: detach ``start`` (``start.detach()``) to keep them out of the filtering that produced it.

        Timing (``k`` counts imagined steps; the heads follow the replay buffer's row convention, in which row ``t``
        holds what is received on *arriving* at ``o_t``)::

            real row t       (o_t, a_{t-1}, r_t, c_t)  --observe-->  posterior z_t = start
            imagined step k  0                1                2            ...   H
            state            z_0 = start      z_1              z_2          ...   z_H
            action           a_0 = pi(z_0)    a_1 = pi(z_1)    a_2          ...   (none)
            transition       z_{k+1} = img_step(z_k, clip(a_k))
            heads on z_k     r_k, c_k, cont_k = outcome of a_{k-1} (k >= 1); at k = 0 they re-predict the real row t

        So the reward and cost of taking ``a_k`` in ``z_k`` are ``reward(z_{k+1})`` and ``cost(z_{k+1})``, and a
        TD error reads ``delta_k = r_{k+1} + gamma * cont_{k+1} * v(z_{k+1}) - v(z_k)``.

        :param start: start states, leading shape ``(N,)`` or ``(B, T)`` (flattened to ``N = B * T``)
        :param policy: features ``(N, F)`` -> actions ``(N, A)``
        :param horizon: ``H``
        :param sample: sample the stochastic states or take their means
        :return: ``(states, actions)``: states with leading shape ``(N, H + 1)`` (``states[:, 0]`` is ``start``),
            actions ``(N, H, A)`` as the policy returned them (the dynamics saw them clipped)
        """
        state = start.map(lambda x: x.reshape(-1, x.shape[-1]))  # (B, T, D) -> (B*T, D)
        states, actions = [state], []
        for _ in range(horizon):
            action = policy(self.features(state))
            state = self.img_step(state, action, sample=sample)
            states.append(state)
            actions.append(action)
        if actions:
            stacked_actions = th.stack(actions, 1)
        else:
            stacked_actions = state.belief.new_zeros(state.belief.shape[0], 0, self.action_dim)
        return _stack(states, 1), stacked_actions

    def kl_loss(
        self, post: RSSMState, prior: RSSMState, free_nats: float = 1.0, balance: float = 0.8
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Balanced KL with free nats (see :func:`sb3_latent_safe.common.latent.world_model.losses.kl_balance_loss`).

        :param post: posterior states ``(B, T)``
        :param prior: prior states ``(B, T)``
        :param free_nats: per-step floor of each KL term
        :param balance: weight of the term that trains the prior
        :return: the scalar loss and ``KL(post || prior)`` per step ``(B, T)`` (detached)
        """
        return kl_balance_loss(post.mean, post.std, prior.mean, prior.std, free_nats, balance)
