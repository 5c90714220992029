"""
RoachPPO: PPO with a Beta-distribution policy and an exploration loss, after Roach (Zhang, Liniger, Dai, Yu and
Van Gool, "End-to-End Urban Driving by Imitating a Reinforcement Learning Coach", ICCV 2021, section 3.2),
written from the paper (Roach's code is CC-BY-NC and none of it is used here).

Roach's loss is ``L_ppo + L_ent + L_exp``: the clipped surrogate and value loss, an entropy term, and
``L_exp = lambda_exp * 1[T - N_z < t <= T] * KL(pi(. | o_t) || p_z)``, which pulls the action distribution of the
last ``N_z`` steps before an episode-ending event ``z`` towards a prior ``p_z`` that would have avoided it. Here the
events come from the info contract (docs/design.md section 3), on the acceleration (``a_0``) and steering (``a_1``) dims:

===========================================================  ============================  ===================
event                                                         steps pulled                  prior (on ``u``)
===========================================================  ============================  ===================
``info["must_stop"]`` (red light or obstacle ahead)           that step                     accel ``Beta(1, 2.5)``
episode ends in ``collision`` or ``red_light``                its last ``exploration_window`` accel ``Beta(1, 2.5)``
``infractions["agent_blocked"]`` (stalled)                    its last ``exploration_window`` accel ``Beta(2.5, 1)``
episode ends ``off_route``                                    its last ``exploration_window`` steer ``Beta(1, 1)``
===========================================================  ============================  ===================

``Beta(1, 2.5)`` puts its mass near ``u = 0``, i.e. ``a_0 = -1`` (full brake); ``Beta(2.5, 1)`` near full throttle;
``Beta(1, 1)`` is uniform steering. An end-of-episode event overrides ``must_stop`` on the same dimension. Windows
stop at the episode's first step inside the current rollout buffer. Roach's entropy term is the KL to the uniform
``Beta(1, 1)``, which is the negative entropy plus a constant: here it is SB3's ``ent_coef`` times the negative
entropy.
"""

from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from torch.distributions import Beta, kl_divergence

from sb3_latent_safe.common.cost_ppo import CostPPO, check_argument, ppo_loss
from sb3_latent_safe.common.cost_rollout_buffer import CostRolloutBuffer
from sb3_latent_safe.roach_ppo.policies import BetaActorCriticPolicy, CnnPolicy, MlpPolicy

__all__ = ["NO_PRIOR", "PRIOR_ACCELERATE", "PRIOR_BRAKE", "ExplorationRolloutBuffer", "RoachPPO"]

#: codes of ``ExplorationRolloutBuffer.accel_prior``
NO_PRIOR, PRIOR_BRAKE, PRIOR_ACCELERATE = 0.0, 1.0, 2.0

SelfRoachPPO = TypeVar("SelfRoachPPO", bound="RoachPPO")


class ExplorationRolloutBufferSamples(NamedTuple):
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
    accel_prior: th.Tensor
    steer_prior: th.Tensor


class ExplorationRolloutBuffer(CostRolloutBuffer):
    """
    :class:`CostRolloutBuffer` with the exploration-loss labels of each row (module docstring's table):
    ``accel_prior`` in {``NO_PRIOR``, ``PRIOR_BRAKE``, ``PRIOR_ACCELERATE``} and ``steer_prior`` (1.0: pull the
    steering towards uniform). ``exploration_window`` (``N_z``) is set by the algorithm.
    """

    accel_prior: np.ndarray
    steer_prior: np.ndarray
    exploration_window: int = 50
    _extra_tensor_names = (*CostRolloutBuffer._extra_tensor_names, "accel_prior", "steer_prior")
    samples_class = ExplorationRolloutBufferSamples

    def reset(self) -> None:
        self.accel_prior = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.steer_prior = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        # the row where each env's current episode starts inside this buffer (earlier rows are gone)
        self._episode_start_row = np.zeros(self.n_envs, dtype=np.int64)
        super().reset()

    def record_step(self, costs: np.ndarray, infos: list[dict[str, Any]], dones: np.ndarray) -> None:
        row = self.pos
        super().record_step(costs, infos, dones)
        for env_idx, info in enumerate(infos):
            if info.get("must_stop", False):
                self.accel_prior[row, env_idx] = PRIOR_BRAKE
            if not dones[env_idx]:
                continue
            window = slice(max(int(self._episode_start_row[env_idx]), row - self.exploration_window + 1), row + 1)
            reason = info.get("termination_reason")
            if info.get("infractions", {}).get("agent_blocked", 0) or reason == "stalled":
                self.accel_prior[window, env_idx] = PRIOR_ACCELERATE
            elif reason in ("collision", "red_light"):
                self.accel_prior[window, env_idx] = PRIOR_BRAKE
            if reason == "off_route":
                self.steer_prior[window, env_idx] = 1.0
            self._episode_start_row[env_idx] = row + 1


class RoachPPO(CostPPO):
    """
    PPO with a :class:`~sb3_latent_safe.roach_ppo.policies.BetaDistribution` policy and Roach's exploration loss
    (module docstring). The minibatch loss is::

        L = L_clip + vf_coef * L_value - ent_coef * H(pi)
            + exploration_coef * mean_batch( sum_{d in {accel, steer}} 1[row labelled for d] KL(pi_d(. | o) || p_d) )

    with ``pi_d`` the Beta of dimension ``d`` (in ``u``, where the priors live) and ``KL`` in closed form.

    Takes PPO's arguments (``policy``: ``"MlpPolicy"``, ``"CnnPolicy"`` or a
    :class:`~sb3_latent_safe.roach_ppo.policies.BetaActorCriticPolicy` subclass; ``use_sde`` must be False) and:

    :param exploration_coef: ``lambda_exp`` (>= 0; Roach: 0.05)
    :param exploration_window: ``N_z``, steps before an episode-ending event that are pulled towards its prior
        (>= 1; default 50 = 10 s at the SafeBEV envs' 5 Hz, Roach's 100 steps at 10 Hz)
    :param brake_prior: ``(alpha, beta)`` of the acceleration prior for ``must_stop``, collisions and red lights
    :param accelerate_prior: ``(alpha, beta)`` of the acceleration prior for ``agent_blocked``
    :param acceleration_index: the action dimension that accelerates (+) and brakes (-)
    :param steering_index: the steering dimension, or None for no steering prior
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    rollout_buffer_default: ClassVar[type[CostRolloutBuffer]] = ExplorationRolloutBuffer
    rollout_buffer: ExplorationRolloutBuffer
    policy: BetaActorCriticPolicy

    def __init__(
        self,
        policy: str | type[BetaActorCriticPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 3e-4,
        n_steps: int = 2048,
        batch_size: int = 64,
        n_epochs: int = 10,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: float | Schedule | None = None,
        normalize_advantage: bool = True,
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        rollout_buffer_class: type[CostRolloutBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        target_kl: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        exploration_coef: float = 0.05,
        exploration_window: int = 50,
        brake_prior: tuple[float, float] = (1.0, 2.5),
        accelerate_prior: tuple[float, float] = (2.5, 1.0),
        acceleration_index: int = 0,
        steering_index: int | None = 1,
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            n_steps=n_steps,
            batch_size=batch_size,
            n_epochs=n_epochs,
            gamma=gamma,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            clip_range_vf=clip_range_vf,
            normalize_advantage=normalize_advantage,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            rollout_buffer_class=rollout_buffer_class,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            target_kl=target_kl,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.exploration_coef = exploration_coef
        self.exploration_window = exploration_window
        self.brake_prior = tuple(brake_prior)
        self.accelerate_prior = tuple(accelerate_prior)
        self.acceleration_index = acceleration_index
        self.steering_index = steering_index
        if _init_setup_model:
            self._setup_model()

    def _check_arguments(self) -> None:
        super()._check_arguments()
        check_argument(not self.use_sde, "use_sde must be False: RoachPPO's Beta policy has no gSDE")
        check_argument(
            isinstance(self.action_space, spaces.Box) and len(self.action_space.shape) == 1,
            f"RoachPPO needs a 1-D Box action space, got {self.action_space}",
        )
        check_argument(self.exploration_coef >= 0.0, f"exploration_coef must be >= 0, got {self.exploration_coef}")
        check_argument(
            isinstance(self.exploration_window, (int, np.integer)) and self.exploration_window >= 1,
            f"exploration_window must be an integer >= 1, got {self.exploration_window!r}",
        )
        for name in ("brake_prior", "accelerate_prior"):
            prior = getattr(self, name)
            check_argument(
                len(prior) == 2 and all(float(x) > 0 for x in prior),
                f"{name} must be (alpha, beta) with both > 0, got {prior!r}",
            )
        action_dim = self.action_space.shape[0]  # type: ignore[index]
        check_argument(
            isinstance(self.acceleration_index, (int, np.integer)) and 0 <= self.acceleration_index < action_dim,
            f"acceleration_index must be an action dimension in [0, {action_dim}), got {self.acceleration_index!r}",
        )
        if self.steering_index is not None:
            check_argument(
                isinstance(self.steering_index, (int, np.integer))
                and 0 <= self.steering_index < action_dim
                and self.steering_index != self.acceleration_index,
                f"steering_index must be None or an action dimension in [0, {action_dim}) other than "
                f"acceleration_index, got {self.steering_index!r}",
            )

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.policy, BetaActorCriticPolicy):
            raise TypeError(
                f"policy must be a BetaActorCriticPolicy (alias MlpPolicy/CnnPolicy), got {type(self.policy).__name__}"
            )
        self.rollout_buffer.exploration_window = int(self.exploration_window)

    def _exploration_loss(
        self, distribution: Any, data: ExplorationRolloutBufferSamples
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        ``mean_batch(sum_d 1[labelled] KL(pi_d || p_d))`` (class docstring), and the labelled fractions.
        """
        alpha, beta = distribution.alpha, distribution.beta  # (N, A)
        i = self.acceleration_index
        accel = Beta(alpha[:, i], beta[:, i])
        brake = data.accel_prior == PRIOR_BRAKE
        accelerate = data.accel_prior == PRIOR_ACCELERATE
        ones = th.ones_like(alpha[:, i])
        brake_kl = kl_divergence(accel, Beta(ones * self.brake_prior[0], ones * self.brake_prior[1]))
        accelerate_kl = kl_divergence(accel, Beta(ones * self.accelerate_prior[0], ones * self.accelerate_prior[1]))
        per_row = th.where(brake, brake_kl, th.zeros_like(brake_kl)) + th.where(
            accelerate, accelerate_kl, th.zeros_like(brake_kl)
        )
        steer = data.steer_prior > 0
        if self.steering_index is not None:
            j = self.steering_index
            steer_kl = kl_divergence(Beta(alpha[:, j], beta[:, j]), Beta(ones, ones))
            per_row = per_row + th.where(steer, steer_kl, th.zeros_like(steer_kl))
        stats = {
            "exploration_brake_fraction": brake.float().mean(),
            "exploration_accelerate_fraction": accelerate.float().mean(),
            "exploration_steer_fraction": steer.float().mean(),
        }
        return per_row.mean(), stats

    def _minibatch_loss(
        self, data: ExplorationRolloutBufferSamples, clip_range: float, clip_range_vf: float | None  # type: ignore[override]
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        values, log_prob, entropy, distribution = self.policy.evaluate_actions_and_distribution(
            data.observations, data.actions
        )
        terms = ppo_loss(values, log_prob, entropy, data, data.advantages, clip_range, clip_range_vf, self.normalize_advantage)  # type: ignore[arg-type]
        exploration, stats = self._exploration_loss(distribution, data)
        terms["exploration_loss"] = exploration
        loss = (
            terms["policy_gradient_loss"]
            + self.ent_coef * terms["entropy_loss"]
            + self.vf_coef * terms["value_loss"]
            + self.exploration_coef * exploration
        )
        with th.no_grad():
            terms["beta_concentration_mean"] = (distribution.alpha + distribution.beta).mean()
        return loss, {**terms, **stats}

    def learn(
        self: SelfRoachPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "RoachPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfRoachPPO:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
