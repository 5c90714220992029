"""Actor-critic policies with a barrier network on the actor's features (SWPPO)."""

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy, BaseModel
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from sb3_latent_safe.common.barrier import BarrierNetwork

__all__ = ["BarrierActorCriticCnnPolicy", "BarrierActorCriticPolicy", "CnnPolicy", "MlpPolicy"]


class BarrierActorCriticPolicy(ActorCriticPolicy):
    """
    SB3's :class:`~stable_baselines3.common.policies.ActorCriticPolicy` plus ``barrier``, a
    :class:`~sb3_latent_safe.common.barrier.BarrierNetwork` ``B(z)`` on the actor's features ``z`` (the CNN
    features for ``CnnPolicy``), with its own optimizer ``barrier_optimizer``. The barrier reads detached features:
    it never trains the features extractor.

    :param barrier_kwargs: ``net_arch`` and ``activation_fn`` of the barrier network
    :param args: ActorCriticPolicy's arguments
    """

    barrier: BarrierNetwork
    barrier_optimizer: th.optim.Optimizer

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        *args: Any,
        barrier_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ):
        self.barrier_kwargs = dict(barrier_kwargs or {})
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)  # the actor-critic's optimizer does not hold the barrier
        self.barrier = BarrierNetwork(self.features_dim, **self.barrier_kwargs)
        self.barrier_optimizer = self.optimizer_class(self.barrier.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "barrier_kwargs": self.barrier_kwargs}

    def barrier_features(self, obs: PyTorchObs) -> th.Tensor:
        """The actor's features ``z`` of ``obs`` ``(N, features_dim)``, the barrier's input."""
        return BaseModel.extract_features(self, obs, self.pi_features_extractor)


class BarrierActorCriticCnnPolicy(BarrierActorCriticPolicy, ActorCriticCnnPolicy):
    """:class:`BarrierActorCriticPolicy` with SB3's ``NatureCNN`` features extractor (ActorCriticCnnPolicy's defaults)."""


MlpPolicy = BarrierActorCriticPolicy
CnnPolicy = BarrierActorCriticCnnPolicy
