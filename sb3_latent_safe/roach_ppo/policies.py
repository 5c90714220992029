"""
Beta-distribution actor-critic policies (RoachPPO): bounded actions without clipping or squashing.

Each action dimension ``d`` is ``a_d = low_d + (high_d - low_d) u_d`` with ``u_d ~ Beta(alpha_d, beta_d)``, and
``alpha, beta = 1 + softplus(action_net(latent))``: both above 1, so every density is unimodal and finite on the
closed interval (Roach, Zhang et al. ICCV 2021, section 3.2). The distribution itself lives in
:mod:`sb3_latent_safe.common.distributions` (the latent agents' ``BEVPolicy`` uses it too).
"""

from functools import partial
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from sb3_latent_safe.common.distributions import BETA_EPS, BetaDistribution

__all__ = ["BETA_EPS", "BetaActorCriticCnnPolicy", "BetaActorCriticPolicy", "BetaDistribution", "CnnPolicy", "MlpPolicy"]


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
