"""
``BEVPolicy``: the actor-critic of Latent SW-PPO on the latent state of a world model (paper sections 4.2-4.4).

The policy owns three parts, each with its own optimizer:

- ``world_model`` (:class:`~sb3_latent_safe.common.latent.world_model.LatentWorldModel`, ``world_model_optimizer``):
  encodes BEV frames and filters them into the latent state ``z_t = (h_t, s_t)``;
- the actor and critic of SB3's ``ActorCriticPolicy`` (``optimizer``): MLPs on the latent features
  ``[h_t, s_t]``, an action distribution and a value ``v(z_t)``. ``action_dist`` picks the distribution:
  ``"bounded_normal"`` (DreamerV3's: location and std from the state, both bounded; what LatentSWPPO builds by
  default), ``"beta"`` (RoachPPO's) or ``"clipped_gaussian"`` (SB3's diagonal Gaussian with a state-independent
  std, clipped to the bounds in the env and the dynamics: the policy's own default, which checkpoints from before
  the option load as). A clipped Gaussian whose mean drifts past a bound gets no return signal back (every sample
  clips to the same action); in imagination it did (full brake, mean -4, after 9k TrainMix steps:
  docs/latent_swppo_results.md). ``slow_critic=True`` adds a slowly updated copy of the critic (``slow_critic``), which
  LatentSWPPO uses for the imagined values (DreamerV2's target critic);
- ``barrier`` (:class:`~sb3_latent_safe.common.barrier.BarrierNetwork`, ``barrier_optimizer``): ``B(z_t)``.

Inputs differ by method, as in sb3-contrib's recurrent policies: :meth:`BEVPolicy.predict` takes frames and a
recurrent state (it filters them through the world model), while ``forward``, ``evaluate_actions``,
``get_distribution`` and ``predict_values`` take latent features ``(N, F)``: that is what PPO trains on, in
imagination. ``observation_space`` is the frame space, as for every SB3 policy.
"""

import copy
from functools import partial
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_latent_safe.common.barrier import BarrierNetwork
from sb3_latent_safe.common.distributions import BetaDistribution, BoundedNormalDistribution
from sb3_latent_safe.common.latent.world_model import LatentWorldModel, RSSMState
from sb3_latent_safe.common.validation import check_observation

__all__ = ["ACTION_DISTRIBUTIONS", "BEVPolicy", "LatentFeatures"]

#: the values of ``BEVPolicy(action_dist=...)``
ACTION_DISTRIBUTIONS = ("clipped_gaussian", "bounded_normal", "beta")


class LatentFeatures(BaseFeaturesExtractor):
    """
    The identity on latent features: the world model, not a features extractor, turns frames into features.

    :param observation_space: the frame space (kept for SB3's bookkeeping)
    :param features_dim: size of the latent features ``F``
    """

    def __init__(self, observation_space: spaces.Space, features_dim: int):
        super().__init__(observation_space, features_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """:return: the latent features unchanged ``(N, F)``"""
        return observations


class BEVPolicy(ActorCriticPolicy):
    """
    Actor-critic on the latent features of a world model that filters BEV frames (see the module docstring).

    :param observation_space: channel-first ``uint8`` frames ``(C, H, W)``
    :param action_space: ``Box`` of actions ``(A,)``
    :param lr_schedule: learning-rate schedule of the actor-critic and barrier optimizers
    :param net_arch: actor and critic hidden layers, e.g. ``dict(pi=[256, 256], vf=[256, 256])``
    :param activation_fn: activation of the actor and critic
    :param ortho_init: orthogonal initialisation of the actor and critic
    :param use_sde: must be False (gSDE is not supported)
    :param log_std_init: initial log standard deviation of the clipped Gaussian (unused by the other distributions)
    :param optimizer_class: optimizer of the actor-critic and of the barrier
    :param optimizer_kwargs: its keyword arguments, without the learning rate
    :param world_model_kwargs: ``preset`` (``"default"`` or ``"paper"``) and any field of
        :class:`~sb3_latent_safe.common.latent.world_model.WorldModelConfig` (its ``learning_rate`` drives
        ``world_model_optimizer``)
    :param barrier_kwargs: ``net_arch`` and ``activation_fn`` of the
        :class:`~sb3_latent_safe.common.barrier.BarrierNetwork`
    :param action_dist: ``"clipped_gaussian"`` (default here; LatentSWPPO passes ``"bounded_normal"`` to new
        models), ``"bounded_normal"`` or ``"beta"`` (see the module docstring)
    :param bounded_mean: for ``"clipped_gaussian"`` only: squash the Gaussian's mean into the action bounds,
        ``centre + half_range * tanh(x)`` (the samples are still clipped, not squashed); None or False: SB3's
        unbounded mean. The other distributions are bounded already: giving it with them is an error
    :param slow_critic: keep a slowly updated copy of the critic, :attr:`slow_critic` (updated by
        :meth:`update_slow_critic`); False: none (checkpoints from before the option)
    :param max_std: for ``"bounded_normal"`` only: the largest std, as a fraction of the half range (None: DreamerV3's
        1.0, where the std starts at 0.89). A smaller cap starts the actor less noisy (0.5: at 0.45), so that the
        behaviour it trains on is closer to the deterministic one it is evaluated with
    """

    world_model: LatentWorldModel
    barrier: BarrierNetwork

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ELU,
        ortho_init: bool = True,
        use_sde: bool = False,
        log_std_init: float = -0.5,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        world_model_kwargs: dict[str, Any] | None = None,
        barrier_kwargs: dict[str, Any] | None = None,
        action_dist: str = "clipped_gaussian",
        bounded_mean: bool | None = None,
        slow_critic: bool = False,
        max_std: float | None = None,
    ):
        if use_sde:
            raise ValueError("BEVPolicy does not support gSDE: use_sde must be False")
        if action_dist not in ACTION_DISTRIBUTIONS:
            raise ValueError(f"action_dist must be one of {ACTION_DISTRIBUTIONS}, got {action_dist!r}")
        if bounded_mean is not None and action_dist != "clipped_gaussian":
            raise ValueError(
                f"bounded_mean={bounded_mean} was given with action_dist={action_dist!r}, which is bounded already: "
                "bounded_mean only modifies 'clipped_gaussian'; drop it"
            )
        bounded_mean = bool(bounded_mean)
        if max_std is not None:
            if action_dist != "bounded_normal":
                raise ValueError(
                    f"max_std={max_std} was given with action_dist={action_dist!r}: it caps the std of 'bounded_normal' "
                    "only; drop it or use action_dist='bounded_normal'"
                )
            if isinstance(max_std, bool) or not isinstance(max_std, (int, float)) or not 0.1 < max_std <= 1.0:
                raise ValueError(f"max_std must be a number in (0.1, 1] (the std's floor is 0.1), got {max_std!r}")
        # set before super().__init__, which calls _build()
        self.action_dist_name = action_dist
        self.max_std = None if max_std is None else float(max_std)
        if action_dist != "clipped_gaussian" and not (
            np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()
        ):
            raise ValueError(
                f"action_dist={action_dist!r} needs finite action bounds, got low={action_space.low}, "
                f"high={action_space.high}: bound the action space or pass policy_kwargs=dict(action_dist='clipped_gaussian')"
            )
        if bounded_mean and not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
            raise ValueError(
                f"bounded_mean=True needs finite action bounds, got low={action_space.low}, high={action_space.high}: "
                "bound the action space or pass policy_kwargs=dict(bounded_mean=False)"
            )
        world_model_kwargs = dict(world_model_kwargs or {})
        if "device" in world_model_kwargs:
            raise ValueError("world_model_kwargs must not hold 'device': the algorithm's device argument places the model")
        # Built first (on the CPU; the algorithm moves the policy) because the actor's input size is its feature size.
        world_model = LatentWorldModel(observation_space, action_space, device="cpu", **world_model_kwargs)
        if net_arch is None:
            net_arch = dict(pi=[128, 128], vf=[128, 128])
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            ortho_init=ortho_init,
            use_sde=False,
            log_std_init=log_std_init,
            features_extractor_class=LatentFeatures,
            features_extractor_kwargs=dict(features_dim=world_model.feature_dim),
            share_features_extractor=True,
            normalize_images=False,  # the actor and critic see latent features, never pixels
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )
        # self.optimizer, made by _build() above, covers the actor and critic only: the world model and the barrier
        # are added after it and get their own optimizers.
        self.world_model_kwargs = world_model_kwargs
        self.bounded_mean = bounded_mean
        low, high = (th.as_tensor(bound, dtype=th.float32) for bound in (action_space.low, action_space.high))
        # not persistent: derived from the action space, so checkpoints keep the same state_dict keys
        self.register_buffer("_action_centre", (high + low) / 2 if bounded_mean else th.zeros_like(low), persistent=False)
        self.register_buffer("_action_half_range", (high - low) / 2 if bounded_mean else th.ones_like(low), persistent=False)
        self.barrier_kwargs = dict(barrier_kwargs or {})
        self.slow_critic: nn.Module | None = None
        if slow_critic:
            # the critic's own layers, copied: features -> value (the features extractor is the identity)
            self.slow_critic = copy.deepcopy(nn.Sequential(self.mlp_extractor.value_net, self.value_net))
            self.slow_critic.requires_grad_(False)
        self.world_model = world_model
        self.barrier = BarrierNetwork(world_model.feature_dim, **self.barrier_kwargs)
        self.world_model_optimizer = world_model.make_optimizer()
        self.barrier_optimizer = self.optimizer_class(self.barrier.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
        feature_dim = world_model.feature_dim
        self.latent_space = spaces.Box(-np.inf, np.inf, (feature_dim,), dtype=np.float32)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for key in ("features_extractor_class", "features_extractor_kwargs", "normalize_images"):
            data.pop(key, None)
        for key in ("squash_output", "full_std", "use_expln"):  # gSDE options, which BEVPolicy does not take
            data.pop(key, None)
        data.update(
            world_model_kwargs=self.world_model_kwargs,
            barrier_kwargs=self.barrier_kwargs,
            action_dist=self.action_dist_name,
            bounded_mean=self.bounded_mean if self.action_dist_name == "clipped_gaussian" else None,
            slow_critic=self.slow_critic is not None,
            max_std=self.max_std,
        )
        return data

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)  # SB3's Gaussian head: replaced below for the bounded distributions
        if self.action_dist_name == "clipped_gaussian":
            return
        if self.action_dist_name == "bounded_normal":
            std_range = {} if self.max_std is None else {"max_std": self.max_std}
            self.action_dist = BoundedNormalDistribution(self.action_space, **std_range)  # type: ignore[assignment, arg-type]
        else:
            self.action_dist = BetaDistribution(self.action_space)  # type: ignore[assignment, arg-type]
        self.action_net = self.action_dist.proba_distribution_net(self.mlp_extractor.latent_dim_pi)  # type: ignore[call-arg]
        del self.log_std
        if self.ortho_init:
            # small outputs: the location starts at the centre and the std near its initial value
            self.action_net.apply(partial(self.init_weights, gain=0.01))
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_action_dist_from_latent(self, latent_pi: th.Tensor) -> Distribution:
        """The action distribution (``action_dist``); the clipped Gaussian's mean is squashed when ``bounded_mean``."""
        params = self.action_net(latent_pi)
        if self.action_dist_name != "clipped_gaussian":
            return self.action_dist.proba_distribution(params)  # type: ignore[call-arg]
        if self.bounded_mean:
            params = self._action_centre + self._action_half_range * th.tanh(params)
        return self.action_dist.proba_distribution(params, self.log_std)  # type: ignore[call-arg]

    def predict_slow_values(self, features: th.Tensor) -> th.Tensor:
        """:return: the slow critic's values ``(N, 1)`` (the online critic's when there is no slow critic)"""
        if self.slow_critic is None:
            return self.predict_values(features)
        return self.slow_critic(features)

    @th.no_grad()
    def update_slow_critic(self, rate: float) -> None:
        """Move the slow critic towards the online one: ``slow <- (1 - rate) * slow + rate * online``."""
        if self.slow_critic is None:
            return
        online = nn.Sequential(self.mlp_extractor.value_net, self.value_net)
        for slow, current in zip(self.slow_critic.parameters(), online.parameters(), strict=True):
            slow.lerp_(current, rate)

    def actor_critic_parameters(self) -> list[nn.Parameter]:
        """:return: the parameters of the actor and critic (those of ``optimizer``), without world model and barrier"""
        return [param for group in self.optimizer.param_groups for param in group["params"]]

    def actor_parameters(self) -> list[nn.Parameter]:
        """:return: the actor's parameters alone: its MLP, its head and (clipped Gaussian) ``log_std``"""
        params = [*self.mlp_extractor.policy_net.parameters(), *self.action_net.parameters()]
        return params + ([self.log_std] if isinstance(getattr(self, "log_std", None), nn.Parameter) else [])

    # ----- latent state -------------------------------------------------------------------------------------------

    def initial_state(self, n: int) -> tuple[RSSMState, th.Tensor]:
        """
        :param n: number of envs
        :return: the latent state before an episode and a zero previous action ``(n, A)``
        """
        state = self.world_model.rssm.initial(n)
        return state, th.zeros(n, self.world_model.rssm.action_dim, device=state.belief.device)

    def latent_state(self, features: th.Tensor) -> RSSMState:
        """
        The RSSM state behind latent features, enough for :meth:`RSSM.img_step` (it reads the belief and the sample).

        :param features: ``[belief, stoch]`` ``(N, F)``
        :return: the state; its ``mean`` is the sample and its ``std`` ones (the distribution is not stored in features)
        """
        belief, stoch = features.split([self.world_model.config.belief_size, self.world_model.config.state_size], -1)
        return RSSMState(belief, stoch, th.ones_like(stoch), stoch)

    def observe(
        self,
        obs: th.Tensor,
        state: RSSMState,
        prev_action: th.Tensor,
        episode_start: th.Tensor,
        *,
        sample: bool = True,
    ) -> RSSMState:
        """
        One filtering step of every env: the posterior ``z_t`` given frame ``o_t``.

        :param obs: ``o_t`` ``(n, C, H, W)``, ``uint8``
        :param state: ``z_{t-1}``, leading shape ``(n,)``
        :param prev_action: ``a_{t-1}`` as sent to the env ``(n, A)``
        :param episode_start: ``(n,)`` bool, ``o_t`` starts an episode (the state and action are reset)
        :param sample: sample the posterior or take its mean
        :return: the posterior ``z_t``
        """
        embed = self.world_model.encode(obs)
        post, _ = self.world_model.rssm.obs_step(state, prev_action, embed, episode_start.bool(), sample=sample)
        return post

    def _check_state(self, state: Any, n: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The ``(belief, stoch, previous action)`` of the last :meth:`predict` call as tensors, checked for ``n`` envs."""
        if not isinstance(state, (tuple, list)) or len(state) != 3:
            length = len(state) if isinstance(state, (tuple, list)) else type(state).__name__
            raise ValueError(f"state must be the (belief, stoch, previous action) of the last predict() call, got {length}")
        sizes = (self.world_model.config.belief_size, self.world_model.config.state_size, self.world_model.rssm.action_dim)
        tensors = []
        for name, value, size in zip(("belief", "stoch", "previous action"), state, sizes, strict=True):
            array = np.asarray(value)
            if not np.issubdtype(array.dtype, np.floating):
                raise TypeError(f"state[{name}] must be a float array, got dtype {array.dtype}")
            if array.shape != (n, size):
                raise ValueError(
                    f"state[{name}] has shape {array.shape}, expected ({n}, {size}): the state holds "
                    f"{array.shape[0] if array.ndim else 0} envs and the observation {n}"
                )
            if not np.isfinite(array).all():
                raise ValueError(f"state[{name}] holds non-finite values")
            tensors.append(th.as_tensor(array, dtype=th.float32, device=self.device))
        return tensors[0], tensors[1], tensors[2]

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Act from frames, carrying the latent state between calls like sb3-contrib's recurrent policies.

        :param observation: frames ``(n, C, H, W)`` or one frame ``(C, H, W)`` (channel-last is transposed)
        :param state: ``(belief, stoch, previous action)`` as returned by the last call; ``None`` starts afresh
        :param episode_start: ``(n,)``, true where ``observation`` is the first frame of an episode; ``None``: all
            false (with ``state=None`` the state is the initial one anyway)
        :param deterministic: the mean action from the posterior mean (reproducible); else sampled
        :return: the actions (clipped to the action bounds) and the next state
        """
        self.set_training_mode(False)
        # no silent casts: float or NaN frames, a wrong shape or an (obs, info) tuple name the field (validation.py)
        check_observation(observation, self.observation_space, "observation")
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        n = obs_tensor.shape[0]
        if state is None:
            latent, prev_action = self.initial_state(n)
        else:
            belief, stoch, prev = self._check_state(state, n)
            latent, prev_action = RSSMState(belief, stoch, th.ones_like(stoch), stoch), prev
        if episode_start is None:
            starts = np.zeros(n, dtype=bool)
        else:
            starts = np.asarray(episode_start)
            if starts.size != n or not (starts.dtype == np.bool_ or np.isin(starts, (0, 1)).all()):
                raise ValueError(
                    f"episode_start must hold one bool per observation ({n}), got shape {starts.shape} "
                    f"and dtype {starts.dtype}"
                )
            starts = starts.astype(bool).reshape(n)
        with th.no_grad():
            post = self.observe(
                obs_tensor, latent, prev_action, th.as_tensor(starts, device=self.device), sample=not deterministic
            )
            actions = self._predict(self.world_model.features(post), deterministic=deterministic)
        actions = np.clip(
            actions.cpu().numpy().reshape((-1, *self.action_space.shape)), self.action_space.low, self.action_space.high
        )
        next_state = (post.belief.cpu().numpy(), post.stoch.cpu().numpy(), actions.astype(np.float32))
        if not vectorized_env:
            actions = actions.squeeze(axis=0)
        return actions, next_state
