"""
Beta-distribution actor-critic policies (RoachPPO): bounded actions without clipping or squashing.

Each action dimension ``d`` is ``a_d = low_d + (high_d - low_d) u_d`` with ``u_d ~ Beta(alpha_d, beta_d)``, and
``alpha, beta = 1 + softplus(action_net(latent))``: both above 1, so every density is unimodal and finite on the
closed interval (Roach, Zhang et al. ICCV 2021, section 3.2).
"""

from functools import partial
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn
from torch.distributions import Beta
from torch.nn import functional as F

__all__ = ["BetaActorCriticCnnPolicy", "BetaActorCriticPolicy", "BetaDistribution", "CnnPolicy", "MlpPolicy"]

SelfBetaDistribution = TypeVar("SelfBetaDistribution", bound="BetaDistribution")

#: samples and evaluated actions are kept this far (in ``u``) inside the open interval (0, 1)
BETA_EPS = 1e-6


class BetaDistribution(Distribution):
    """
    Independent Beta distributions over a ``Box`` action space, rescaled to its bounds (module docstring).

    Samples are clamped to ``[BETA_EPS, 1 - BETA_EPS]`` in ``u``, so they lie strictly inside the bounds even where
    float32 sampling rounds to 0 or 1; ``log_prob`` clamps its input the same way, so it stays finite for actions
    on (or, after a clip, beyond) the bounds.

    :param action_space: a bounded 1-D ``Box``
    """

    def __init__(self, action_space: spaces.Box):
        super().__init__()
        if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
            raise ValueError(f"BetaDistribution needs a 1-D Box action space, got {action_space}")
        low, high = np.asarray(action_space.low, dtype=np.float64), np.asarray(action_space.high, dtype=np.float64)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise ValueError(f"BetaDistribution needs finite bounds with high > low, got low={low}, high={high}")
        self.action_dim = int(action_space.shape[0])
        self.low, self.high = low.astype(np.float32), high.astype(np.float32)
        self.distribution: Beta

    def proba_distribution_net(self, latent_dim: int) -> nn.Module:  # type: ignore[override]
        """A linear layer to the ``2 * action_dim`` raw concentrations (``alpha`` first, then ``beta``)."""
        return nn.Linear(latent_dim, 2 * self.action_dim)

    def proba_distribution(self: SelfBetaDistribution, params: th.Tensor) -> SelfBetaDistribution:  # type: ignore[override]
        """:param params: raw output of ``proba_distribution_net`` ``(N, 2 * action_dim)``"""
        concentration = 1.0 + F.softplus(params)
        alpha, beta = concentration.split(self.action_dim, dim=-1)
        self.distribution = Beta(alpha, beta)
        self._low = th.as_tensor(self.low, device=params.device)
        self._scale = th.as_tensor(self.high - self.low, device=params.device)
        return self

    @property
    def alpha(self) -> th.Tensor:
        return self.distribution.concentration1

    @property
    def beta(self) -> th.Tensor:
        return self.distribution.concentration0

    def to_unit(self, actions: th.Tensor) -> th.Tensor:
        """Actions -> ``u`` in ``[BETA_EPS, 1 - BETA_EPS]``."""
        return ((actions - self._low) / self._scale).clamp(BETA_EPS, 1.0 - BETA_EPS)

    def from_unit(self, u: th.Tensor) -> th.Tensor:
        return self._low + self._scale * u.clamp(BETA_EPS, 1.0 - BETA_EPS)

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        """``sum_d log p(a_d)``, the Beta density of ``u`` times the Jacobian ``1 / (high - low)`` ``(N,)``"""
        return (self.distribution.log_prob(self.to_unit(actions)) - th.log(self._scale)).sum(dim=-1)

    def entropy(self) -> th.Tensor:
        return (self.distribution.entropy() + th.log(self._scale)).sum(dim=-1)

    def sample(self) -> th.Tensor:
        return self.from_unit(self.distribution.rsample())

    def mode(self) -> th.Tensor:
        # (alpha - 1) / (alpha + beta - 2), defined because alpha, beta > 1
        alpha, beta = self.alpha, self.beta
        return self.from_unit((alpha - 1.0) / (alpha + beta - 2.0).clamp(min=1e-6))

    def actions_from_params(self, params: th.Tensor, deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        self.proba_distribution(params)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, params: th.Tensor) -> tuple[th.Tensor, th.Tensor]:  # type: ignore[override]
        actions = self.actions_from_params(params)
        return actions, self.log_prob(actions)


class BetaActorCriticPolicy(ActorCriticPolicy):
    """
    SB3's :class:`~stable_baselines3.common.policies.ActorCriticPolicy` with a :class:`BetaDistribution` actor (no
    ``log_std`` parameter; gSDE is not supported). Takes ActorCriticPolicy's arguments.
    """

    action_dist: BetaDistribution  # type: ignore[assignment]

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Schedule, *args: Any, **kwargs: Any
    ):
        if kwargs.get("use_sde", False):
            raise ValueError("use_sde must be False: the Beta policy has no state-dependent exploration")
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        # The parent builds a Gaussian head (mean net and log_std): replace it by the Beta head.
        super()._build(lr_schedule)
        self.action_dist = BetaDistribution(self.action_space)  # type: ignore[arg-type]
        self.action_net = self.action_dist.proba_distribution_net(self.mlp_extractor.latent_dim_pi)
        del self.log_std
        if self.ortho_init:
            self.action_net.apply(partial(self.init_weights, gain=0.01))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_action_dist_from_latent(self, latent_pi: th.Tensor) -> BetaDistribution:  # type: ignore[override]
        return self.action_dist.proba_distribution(self.action_net(latent_pi))

    def evaluate_actions_and_distribution(
        self, obs: PyTorchObs, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, BetaDistribution]:
        """
        ``evaluate_actions`` that also returns the distribution (for losses on its parameters).

        :return: ``V(o)`` ``(N,)``, ``log pi(a | o)`` ``(N,)``, entropy ``(N,)``, the distribution
        """
        features = self.extract_features(obs)
        if self.share_features_extractor:
            latent_pi, latent_vf = self.mlp_extractor(features)
        else:
            pi_features, vf_features = features
            latent_pi = self.mlp_extractor.forward_actor(pi_features)
            latent_vf = self.mlp_extractor.forward_critic(vf_features)
        distribution = self._get_action_dist_from_latent(latent_pi)
        return self.value_net(latent_vf).flatten(), distribution.log_prob(actions), distribution.entropy(), distribution


class BetaActorCriticCnnPolicy(BetaActorCriticPolicy, ActorCriticCnnPolicy):
    """:class:`BetaActorCriticPolicy` with SB3's ``NatureCNN`` features extractor (ActorCriticCnnPolicy's defaults)."""


MlpPolicy = BetaActorCriticPolicy
CnnPolicy = BetaActorCriticCnnPolicy
