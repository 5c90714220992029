"""
PPO-Lagrangian: the constrained-MDP baseline that the paper argues against (Ray et al. 2019, "Benchmarking Safe
Exploration in Deep RL"; PID form from Stooke et al. 2020, "Responsive Safety in RL by PID Lagrangian Methods").

The problem is ``max_pi J_r(pi)`` subject to ``J_c(pi) <= d``, with ``J_c`` the expected *undiscounted episode cost*
(the sum of ``info["cost"]`` over an episode) and ``d = cost_limit``; its Lagrangian
``J_r(pi) - lambda (J_c(pi) - d)`` is maximised by PPO in ``pi`` and minimised in ``lambda >= 0``.
"""

import math
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import obs_as_tensor
from torch.nn import functional as F

from sb3_latent_safe.common.cost_ppo import CostPPO, check_argument, ppo_loss
from sb3_latent_safe.common.cost_rollout_buffer import CostRolloutBuffer, CostRolloutBufferSamples
from sb3_latent_safe.ppo_lagrangian.policies import CnnPolicy, CostActorCriticPolicy, MlpPolicy

__all__ = ["PPOLagrangian"]

SelfPPOLagrangian = TypeVar("SelfPPOLagrangian", bound="PPOLagrangian")


class PPOLagrangian(CostPPO):
    """
    PPO with a cost critic and a learned Lagrange multiplier on the expected episode cost.

    Per iteration:

    1. collect ``n_steps`` per env as PPO does; ``c_t = info["cost"]`` is stored beside ``r_t``; after the rollout
       the cost critic ``V_c`` gives the cost values and cost GAE ``A_c`` (same ``gamma``, ``gae_lambda``; a
       truncated episode is bootstrapped with ``gamma * V_c(o_T)`` as SB3 does with the reward);
    2. the multiplier, from the mean episode cost ``J_c`` of the episodes that *ended* during this rollout
       (left unchanged when none ended), with error ``e = J_c - cost_limit``::

           I      <- max(0, I + lagrangian_lr * e)
           lambda  = max(0, lagrangian_kp * e + I + lagrangian_kd * max(0, J_c - J_c_previous))

       With the default ``lagrangian_kp = lagrangian_kd = 0`` this is projected gradient descent on
       ``lambda (d - J_c)``: ``lambda`` rises while the cost is above the limit and falls (down to 0) below it;
       ``cost_limit = 0`` asks for no cost at all, so ``lambda`` then never falls;
    3. ``n_epochs`` of PPO minibatches on the clipped surrogate with the Lagrangian's advantage
       ``A = (A_r - lambda A_c) / (1 + lambda)`` (normalised per minibatch when ``normalize_advantage``, which
       cancels the ``1 + lambda``; the ratio of the two terms is kept), plus ``vf_coef`` times the reward value loss,
       ``cost_vf_coef`` times the cost value loss ``(V_c(o) - R_c)^2`` and ``ent_coef`` times the negative entropy.

    Takes PPO's arguments (``policy``: ``"MlpPolicy"``, ``"CnnPolicy"`` or a
    :class:`~sb3_latent_safe.ppo_lagrangian.policies.CostActorCriticPolicy` subclass) and:

    :param cost_limit: ``d``, the allowed expected cost per episode (>= 0)
    :param lagrangian_lr: the multiplier's step size per update, the integral gain ``K_I`` (> 0)
    :param lagrangian_kp: proportional gain ``K_P`` of the PID form (>= 0; 0: plain Lagrangian)
    :param lagrangian_kd: derivative gain ``K_D`` of the PID form (>= 0)
    :param initial_lagrangian: ``lambda`` before the first update (>= 0)
    :param cost_vf_coef: weight of the cost value loss
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: CostActorCriticPolicy

    def __init__(
        self,
        policy: str | type[CostActorCriticPolicy],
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
        cost_limit: float = 0.0,
        lagrangian_lr: float = 0.01,
        lagrangian_kp: float = 0.0,
        lagrangian_kd: float = 0.0,
        initial_lagrangian: float = 0.0,
        cost_vf_coef: float = 0.5,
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
        self.cost_limit = cost_limit
        self.lagrangian_lr = lagrangian_lr
        self.lagrangian_kp = lagrangian_kp
        self.lagrangian_kd = lagrangian_kd
        self.initial_lagrangian = initial_lagrangian
        self.cost_vf_coef = cost_vf_coef
        # The multiplier's state is set here, not in _setup_model, so that load() keeps the saved values.
        self.lagrangian = float(initial_lagrangian)
        self._lagrangian_integral = float(initial_lagrangian)
        self._previous_episode_cost: float | None = None
        if _init_setup_model:
            self._setup_model()

    def _check_arguments(self) -> None:
        super()._check_arguments()
        for name in ("cost_limit", "lagrangian_kp", "lagrangian_kd", "initial_lagrangian", "cost_vf_coef"):
            value = getattr(self, name)
            check_argument(
                isinstance(value, (int, float)) and math.isfinite(value) and value >= 0,
                f"{name} must be a finite number >= 0, got {value!r}",
            )
        check_argument(
            isinstance(self.lagrangian_lr, (int, float)) and math.isfinite(self.lagrangian_lr) and self.lagrangian_lr > 0,
            f"lagrangian_lr must be a finite number > 0 (the multiplier's step size), got {self.lagrangian_lr!r}",
        )

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.policy, CostActorCriticPolicy):
            raise TypeError(
                f"policy must be a CostActorCriticPolicy (alias MlpPolicy/CnnPolicy), got {type(self.policy).__name__}"
            )

    # ----- collection ---------------------------------------------------------------------------------------------

    def _cost_values(self, observations: np.ndarray, batch_size: int = 256) -> np.ndarray:
        """``V_c`` of a batch of observations ``(M, *obs_shape)`` -> ``(M,)``, without gradients."""
        out = []
        with th.no_grad():
            for start in range(0, len(observations), batch_size):
                obs = obs_as_tensor(observations[start : start + batch_size], self.device)
                out.append(self.policy.predict_cost_values(obs).flatten().cpu().numpy())  # type: ignore[arg-type]
        return np.concatenate(out) if out else np.zeros(0, dtype=np.float32)

    def _after_rollout(self) -> None:
        buffer = self.rollout_buffer
        n_steps, n_envs = buffer.buffer_size, buffer.n_envs
        # (n_steps, n_envs, *obs) -> (n_steps * n_envs, *obs): one batched pass instead of one per step
        buffer.cost_values[:] = self._cost_values(buffer.observations.reshape(n_steps * n_envs, *buffer.obs_shape)).reshape(
            n_steps, n_envs
        )
        truncated = [(row, env) for (row, env) in buffer.terminal_observations if buffer.truncated[row, env]]
        if truncated:
            terminal_values = self._cost_values(np.stack([buffer.terminal_observations[key] for key in truncated]))
            for (row, env), value in zip(truncated, terminal_values, strict=True):
                buffer.costs[row, env] += self.gamma * value
        last = self._cost_values(np.asarray(self._last_obs))
        buffer.compute_cost_returns_and_advantage(last, np.asarray(self._last_episode_starts))

    # ----- training -----------------------------------------------------------------------------------------------

    def _update_lagrangian(self, episode_costs: list[float]) -> bool:
        """
        One multiplier update (class docstring, step 2) from the costs of the episodes that ended.

        :return: whether it changed (False when no episode ended)
        """
        if not episode_costs:
            return False
        mean_cost = float(np.mean(episode_costs))
        error = mean_cost - self.cost_limit
        self._lagrangian_integral = max(0.0, self._lagrangian_integral + self.lagrangian_lr * error)
        derivative = 0.0 if self._previous_episode_cost is None else max(0.0, mean_cost - self._previous_episode_cost)
        self._previous_episode_cost = mean_cost
        self.lagrangian = max(0.0, self.lagrangian_kp * error + self._lagrangian_integral + self.lagrangian_kd * derivative)
        return True

    def _before_update(self, logs: dict[str, list[float]]) -> None:
        updated = self._update_lagrangian(self._rollout_episode_costs)
        logs["safety/lagrangian_updated"].append(float(updated))
        if self._rollout_episode_costs:
            logs["safety/episode_cost"].append(float(np.mean(self._rollout_episode_costs)))
        logs["safety/lagrangian"].append(self.lagrangian)
        logs["safety/cost_limit"].append(float(self.cost_limit))

    def _minibatch_loss(
        self, data: CostRolloutBufferSamples, clip_range: float, clip_range_vf: float | None
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        values, cost_values, log_prob, entropy = self.policy.evaluate_actions_and_costs(data.observations, self._actions(data))
        lam = self.lagrangian
        advantages = (data.advantages - lam * data.cost_advantages) / (1.0 + lam)
        terms = ppo_loss(values, log_prob, entropy, data, advantages, clip_range, clip_range_vf, self.normalize_advantage)
        terms["cost_value_loss"] = F.mse_loss(data.cost_returns, cost_values)
        loss = (
            terms["policy_gradient_loss"]
            + self.ent_coef * terms["entropy_loss"]
            + self.vf_coef * terms["value_loss"]
            + self.cost_vf_coef * terms["cost_value_loss"]
        )
        return loss, terms

    def learn(
        self: SelfPPOLagrangian,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "PPOLagrangian",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfPPOLagrangian:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
