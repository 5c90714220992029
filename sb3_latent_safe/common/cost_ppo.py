"""
Shared base of the model-free safe PPO variants (PPOLagrangian, SWPPO, RoachPPO): stock PPO that sees the cost.

:class:`CostPPO` changes three things of SB3's PPO and nothing else:

- costs reach the algorithm from ``info["cost"]`` of every step through ``_update_info_buffer`` (the one SB3 hook
  that sees the infos inside ``collect_rollouts``) into a :class:`CostRolloutBuffer`; a single gym env is given a
  :class:`CostMonitor` and :class:`EpisodeCostCallback` is added to ``learn()``'s callbacks, so
  ``rollout/ep_cost_mean`` and ``rollout/cost_rate`` are logged beside ``ep_rew_mean``;
- ``train()`` is PPO's update split into small methods: :meth:`CostPPO._before_update` (the subclass's work on the
  whole rollout: a multiplier, a barrier, reshaped rewards), :meth:`CostPPO._minibatch_loss` (PPO's clipped
  surrogate + value loss - entropy, which a subclass extends) and the optimizer step;
- episode costs finished during the last rollout are kept in ``_rollout_episode_costs``.
"""

from collections import defaultdict
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import explained_variance
from stable_baselines3.common.vec_env import VecEnv
from torch import nn
from torch.nn import functional as F

from sb3_latent_safe.common.cost_aware import CostAwareMixin
from sb3_latent_safe.common.cost_rollout_buffer import CostRolloutBuffer, CostRolloutBufferSamples
from sb3_latent_safe.common.monitor import step_cost
from sb3_latent_safe.common.persistence import PersistenceMixin
from sb3_latent_safe.common.validation import InputCheckMixin

__all__ = ["CostPPO", "check_argument", "ppo_loss"]


def check_argument(condition: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``condition``: hyperparameter checks that name the argument."""
    if not condition:
        raise ValueError(message)


def ppo_loss(
    values: th.Tensor,
    log_prob: th.Tensor,
    entropy: th.Tensor | None,
    data: CostRolloutBufferSamples,
    advantages: th.Tensor,
    clip_range: float,
    clip_range_vf: float | None,
    normalize_advantage: bool,
) -> dict[str, th.Tensor]:
    """
    PPO's loss terms on one minibatch (as ``stable_baselines3.PPO.train`` computes them).

    :param values: ``V(o)`` of the current critic ``(N,)``
    :param log_prob: ``log pi(a | o)`` of the current actor ``(N,)``
    :param entropy: the actor's entropy ``(N,)``, or None (then ``-log_prob`` estimates it)
    :param data: the minibatch (old log-probs and values, value targets)
    :param advantages: the advantages to use in the surrogate ``(N,)``
    :param clip_range: PPO's ratio clip
    :param clip_range_vf: value clip, or None
    :param normalize_advantage: normalise ``advantages`` over the minibatch
    :return: ``policy_gradient_loss``, ``value_loss``, ``entropy_loss`` (with gradients) and ``clip_fraction``,
        ``approx_kl`` (without)
    """
    if normalize_advantage and len(advantages) > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    ratio = th.exp(log_prob - data.old_log_prob)
    surrogate = th.min(advantages * ratio, advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range))
    if clip_range_vf is None:
        values_pred = values
    else:
        values_pred = data.old_values + th.clamp(values - data.old_values, -clip_range_vf, clip_range_vf)
    entropy_loss = -th.mean(entropy) if entropy is not None else th.mean(log_prob)
    with th.no_grad():
        log_ratio = log_prob - data.old_log_prob
        clip_fraction = ((ratio - 1).abs() > clip_range).float().mean()
        approx_kl = ((th.exp(log_ratio) - 1) - log_ratio).mean()
    return {
        "policy_gradient_loss": -surrogate.mean(),
        "value_loss": F.mse_loss(data.returns, values_pred),
        "entropy_loss": entropy_loss,
        "clip_fraction": clip_fraction,
        "approx_kl": approx_kl,
    }


class CostPPO(CostAwareMixin, PersistenceMixin, InputCheckMixin, PPO):
    """
    PPO with the cost plumbing of the module docstring; not meant to be used on its own (it trains like PPO).

    Like LatentSWPPO, it saves atomically with the RNG states, reports damaged checkpoints clearly and checks the
    observations given to ``predict`` (:mod:`sb3_latent_safe.common.persistence`, :mod:`~.validation`).

    Takes PPO's arguments. ``rollout_buffer_class`` must be a :class:`CostRolloutBuffer` (sub)class; the default is
    the class attribute ``rollout_buffer_default``.
    """

    rollout_buffer_default: ClassVar[type[CostRolloutBuffer]] = CostRolloutBuffer
    rollout_buffer: CostRolloutBuffer

    def _check_arguments(self) -> None:
        """Validate the hyperparameters (subclasses extend it); called by ``_setup_model``, so ``load()`` checks too."""
        check_argument(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        check_argument(0.0 <= self.gae_lambda <= 1.0, f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        check_argument(self.ent_coef >= 0.0, f"ent_coef must be >= 0, got {self.ent_coef}")
        check_argument(self.vf_coef >= 0.0, f"vf_coef must be >= 0, got {self.vf_coef}")
        check_argument(self.max_grad_norm > 0.0, f"max_grad_norm must be > 0, got {self.max_grad_norm}")
        check_argument(
            not isinstance(self.observation_space, spaces.Dict), f"{type(self).__name__} does not support Dict observations"
        )
        if self.rollout_buffer_class is not None:
            check_argument(
                isinstance(self.rollout_buffer_class, type)
                and issubclass(self.rollout_buffer_class, self.rollout_buffer_default),
                f"rollout_buffer_class must be {self.rollout_buffer_default.__name__} or a subclass, "
                f"got {self.rollout_buffer_class!r}",
            )

    def _setup_model(self) -> None:
        self._check_arguments()
        if self.rollout_buffer_class is None:
            self.rollout_buffer_class = self.rollout_buffer_default
        super()._setup_model()
        self._running_episode_cost = np.zeros(self.n_envs)
        self._rollout_episode_costs: list[float] = []

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_running_episode_cost", "_rollout_episode_costs"]

    # ----- collection ---------------------------------------------------------------------------------------------

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        super()._update_info_buffer(infos, dones)
        if dones is None:
            return
        costs = np.array(
            [
                step_cost(info, "error", f"{type(self).__name__}: env {i} at timestep {self.num_timesteps}")
                for i, info in enumerate(infos)
            ],
            dtype=np.float32,
        )
        self.rollout_buffer.record_step(costs, infos, dones)
        self._running_episode_cost += costs
        for env_idx in np.flatnonzero(dones):
            self._rollout_episode_costs.append(float(self._running_episode_cost[env_idx]))
            self._running_episode_cost[env_idx] = 0.0

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: CostRolloutBuffer, n_rollout_steps: int  # type: ignore[override]
    ) -> bool:
        """SB3's rollout (costs recorded on every step), then :meth:`_after_rollout` on the full buffer."""
        self._rollout_episode_costs = []
        if not super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps):
            return False
        self._after_rollout()
        return True

    def _after_rollout(self) -> None:
        """Work on the full rollout buffer before ``train()`` (the default: nothing)."""

    # ----- training -----------------------------------------------------------------------------------------------

    def _optimizers(self) -> list[th.optim.Optimizer]:
        """The optimizers whose learning rate follows ``learning_rate``."""
        return [self.policy.optimizer]

    def _before_update(self, logs: dict[str, list[float]]) -> None:
        """Work on the whole rollout before the PPO epochs (buffer arrays still ``(n_steps, n_envs)``)."""

    def _actions(self, data: CostRolloutBufferSamples) -> th.Tensor:
        """The minibatch's actions as the policy takes them (discrete actions as long integers, as PPO does)."""
        if isinstance(self.action_space, spaces.Discrete):
            return data.actions.long().flatten()
        return data.actions

    def _minibatch_loss(
        self, data: CostRolloutBufferSamples, clip_range: float, clip_range_vf: float | None
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        The loss of one minibatch: PPO's ``policy_gradient_loss + ent_coef * entropy_loss + vf_coef * value_loss``.

        :return: the loss and its terms (logged under ``train/``; ``approx_kl`` decides ``target_kl``'s early stop)
        """
        values, log_prob, entropy = self.policy.evaluate_actions(data.observations, self._actions(data))
        terms = ppo_loss(
            values.flatten(), log_prob, entropy, data, data.advantages, clip_range, clip_range_vf, self.normalize_advantage
        )
        loss = terms["policy_gradient_loss"] + self.ent_coef * terms["entropy_loss"] + self.vf_coef * terms["value_loss"]
        return loss, terms

    def train(self) -> None:
        """PPO's update (see the module docstring), logged as SB3's PPO logs it plus the subclass's terms."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self._optimizers())
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf = None if self.clip_range_vf is None else self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        logs: dict[str, list[float]] = defaultdict(list)
        self._before_update(logs)
        params = [p for group in self.policy.optimizer.param_groups for p in group["params"]]
        loss = th.zeros(())
        for epoch in range(self.n_epochs):
            continue_training = True
            for data in self.rollout_buffer.get(self.batch_size):
                loss, terms = self._minibatch_loss(data, clip_range, clip_range_vf)
                approx_kl = float(terms["approx_kl"])
                logs["train/approx_kl"].append(approx_kl)
                if self.target_kl is not None and approx_kl > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl:.2f}")
                    break
                self.policy.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(params, self.max_grad_norm)
                self.policy.optimizer.step()
                for name, value in terms.items():
                    if name != "approx_kl":
                        logs[f"train/{name}"].append(float(value.detach()))
            self._n_updates += 1
            if not continue_training:
                break
        for name, values in logs.items():
            self.logger.record(name, float(np.mean(values)))
        self.logger.record("train/loss", float(loss.detach()))
        self.logger.record(
            "train/explained_variance",
            float(explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten())),
        )
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)
