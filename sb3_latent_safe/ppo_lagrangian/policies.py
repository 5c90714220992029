"""Actor-critic policies with a second value head for the expected discounted cost (PPOLagrangian)."""

from functools import partial

import torch as th
from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

__all__ = ["CnnPolicy", "CostActorCriticCnnPolicy", "CostActorCriticPolicy", "MlpPolicy"]


class CostActorCriticPolicy(ActorCriticPolicy):
    """
    SB3's :class:`~stable_baselines3.common.policies.ActorCriticPolicy` plus ``cost_value_net``, a linear head
    ``V_c(o)`` on the critic's latent (beside ``value_net``), trained by the same optimizer.
    Takes ActorCriticPolicy's arguments.
    """

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        self.cost_value_net = nn.Linear(self.mlp_extractor.latent_dim_vf, 1)
        if self.ortho_init:
            self.cost_value_net.apply(partial(self.init_weights, gain=1))
        # the parent built the optimizer before the cost head existed
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _latents(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        features = self.extract_features(obs)
        if self.share_features_extractor:
            return self.mlp_extractor(features)
        pi_features, vf_features = features
        return self.mlp_extractor.forward_actor(pi_features), self.mlp_extractor.forward_critic(vf_features)

    def evaluate_actions_and_costs(
        self, obs: PyTorchObs, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor | None]:
        """
        ``evaluate_actions`` with the cost value, from one pass through the networks.

        :return: ``V(o)`` ``(N,)``, ``V_c(o)`` ``(N,)``, ``log pi(a | o)`` ``(N,)``, entropy ``(N,)`` or None
        """
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._get_action_dist_from_latent(latent_pi)
        values = self.value_net(latent_vf).flatten()
        cost_values = self.cost_value_net(latent_vf).flatten()
        return values, cost_values, distribution.log_prob(actions), distribution.entropy()

    def predict_cost_values(self, obs: PyTorchObs) -> th.Tensor:
        """
        :param obs: observations
        :return: ``V_c(o)`` ``(N, 1)``
        """
        features = super(ActorCriticPolicy, self).extract_features(obs, self.vf_features_extractor)
        return self.cost_value_net(self.mlp_extractor.forward_critic(features))


class CostActorCriticCnnPolicy(CostActorCriticPolicy, ActorCriticCnnPolicy):
    """:class:`CostActorCriticPolicy` with SB3's ``NatureCNN`` features extractor (ActorCriticCnnPolicy's defaults)."""


MlpPolicy = CostActorCriticPolicy
CnnPolicy = CostActorCriticCnnPolicy
