"""
SWPPO: the paper's SW-PPO ablation (Tables 1-3), model-free PPO with the state-wise barrier of Eq. 9 on the
features of real states and no world model.

Without a model, ``B(z_t)`` of the state an action leads to is not a differentiable function of that action, so the
barrier cannot reach the actor by gradient as it does in LatentSWPPO. Here its violations on the real transitions
of the rollout become a penalty in the reward, and PPO's objective carries it to the policy.
"""

import warnings
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import obs_as_tensor
from torch import nn

from sb3_latent_safe.common.barrier import barrier_loss
from sb3_latent_safe.common.cost_ppo import CostPPO, check_argument
from sb3_latent_safe.common.cost_rollout_buffer import CostRolloutBuffer
from sb3_latent_safe.common.persistence import PathLike
from sb3_latent_safe.swppo.policies import BarrierActorCriticPolicy, CnnPolicy, MlpPolicy

__all__ = ["SWPPO"]

SelfSWPPO = TypeVar("SelfSWPPO", bound="SWPPO")

#: the default of ``violation_penalty_coef``
DEFAULT_VIOLATION_PENALTY_COEF = 10.0


def _renamed_penalty_coef(barrier_coef: float, stacklevel: int) -> float:
    warnings.warn(
        "SWPPO's barrier_coef is now called violation_penalty_coef (barrier_coef is LatentSWPPO's actor-loss weight, "
        "a different quantity); barrier_coef is still accepted for SWPPO but will be removed",
        DeprecationWarning,
        stacklevel=stacklevel + 1,
    )
    return barrier_coef


class SWPPO(CostPPO):
    """
    PPO + the barrier-like function ``B(z)`` of Eq. 9 on the actor's features ``z`` of real observations
    (the CNN features for ``CnnPolicy``; detached, so the barrier never trains the features extractor).

    Notation for row ``t`` of the rollout: ``z_t`` = features of ``o_t``; ``z'_t`` = features of the state the step
    led to (``o_{t+1}``, or the terminal observation when the episode ended there); ``c_t = info["cost"]`` of the
    step, the label of ``z'_t`` (unsafe when ``c_t > 0``). Each ``train()``:

    1. **barrier**: ``barrier_epochs`` epochs of minibatches (``barrier_batch_size``) over the rollout's transitions
       on Eq. 9 (:func:`~sb3_latent_safe.common.barrier.barrier_loss`) with the real cost labels::

           L_b = mean_{c_t = 0} ReLU(eta - B(z'_t)) + mean_t ReLU(eta - (B(z'_t) - B(z_t) + alpha B(z_t)))
               + mean_{c_t > 0} ReLU(eta + B(z'_t))

       (only the barrier's weights learn from it, by ``policy.barrier_optimizer``);
    2. **penalty**: with the updated barrier, every transition's violation of the derivative condition
       ``v_t = ReLU(eta - (B(z'_t) - (1 - alpha) B(z_t)))`` is taken from its reward,
       ``r_t <- r_t - violation_penalty_coef * v_t``, and SB3's GAE is recomputed, so the value function learns the
       penalised return and the advantages of actions that lead towards states the barrier scores as unsafe fall;
    3. **PPO**: SB3's PPO update on the penalised advantages (clipped surrogate + ``vf_coef`` value loss -
       ``ent_coef`` entropy).

    Step 2 is the model-free counterpart of LatentSWPPO's ``barrier_coef * L_b`` in the actor loss (Eq. 12): the
    same derivative term, reaching the policy through the return instead of the dynamics. The two weights have
    different names because they weigh different things (a loss term there, a reward here) and differ in scale. A
    transition into an unsafe state (``B(z'_t) < 0`` once trained) is penalised by at least
    ``violation_penalty_coef * eta``.

    Takes PPO's arguments (``policy``: ``"MlpPolicy"``, ``"CnnPolicy"`` or a
    :class:`~sb3_latent_safe.swppo.policies.BarrierActorCriticPolicy` subclass; the barrier's layers are set by
    ``policy_kwargs=dict(barrier_kwargs=dict(net_arch=[...]))``) and:

    :param violation_penalty_coef: the weight of the violation penalty in the reward (> 0). Violations are of the
        order of ``eta``, so ``violation_penalty_coef * eta`` should be comparable to the reward of a step or more
    :param eta: margin ``eta`` of Eq. 9 (> 0)
    :param alpha: slope of the linear class-K function, in (0, 1]
    :param barrier_epochs: epochs of barrier updates per ``train()`` (>= 1)
    :param barrier_batch_size: transitions per barrier minibatch (>= 2)
    :param barrier_coef: deprecated name of ``violation_penalty_coef`` (a ``DeprecationWarning``; giving both with
        different values is a ``ValueError``). A checkpoint saved before the rename loads with its ``barrier_coef``
        as ``violation_penalty_coef``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: BarrierActorCriticPolicy

    def __init__(
        self,
        policy: str | type[BarrierActorCriticPolicy],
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
        violation_penalty_coef: float = DEFAULT_VIOLATION_PENALTY_COEF,
        eta: float = 0.1,
        alpha: float = 0.2,
        barrier_epochs: int = 5,
        barrier_batch_size: int = 256,
        barrier_coef: float | None = None,
        _init_setup_model: bool = True,
    ):
        if barrier_coef is not None:
            if violation_penalty_coef not in (DEFAULT_VIOLATION_PENALTY_COEF, barrier_coef):
                raise ValueError(
                    f"got violation_penalty_coef={violation_penalty_coef} and its deprecated name barrier_coef="
                    f"{barrier_coef}: give only violation_penalty_coef"
                )
            violation_penalty_coef = _renamed_penalty_coef(barrier_coef, stacklevel=2)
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
        self.violation_penalty_coef = violation_penalty_coef
        self.eta = eta
        self.alpha = alpha
        self.barrier_epochs = barrier_epochs
        self.barrier_batch_size = barrier_batch_size
        if _init_setup_model:
            self._setup_model()

    def _check_arguments(self) -> None:
        super()._check_arguments()
        check_argument(
            self.violation_penalty_coef > 0.0,
            f"violation_penalty_coef must be > 0 (use PPO for no barrier), got {self.violation_penalty_coef}",
        )
        check_argument(self.eta > 0.0, f"eta must be > 0 (the margin of Eq. 9), got {self.eta}")
        check_argument(0.0 < self.alpha <= 1.0, f"alpha must be in (0, 1] (the class-K slope of Eq. 7), got {self.alpha}")
        check_argument(
            isinstance(self.barrier_epochs, (int, np.integer)) and self.barrier_epochs >= 1,
            f"barrier_epochs must be an integer >= 1, got {self.barrier_epochs!r}",
        )
        check_argument(
            isinstance(self.barrier_batch_size, (int, np.integer)) and self.barrier_batch_size >= 2,
            f"barrier_batch_size must be an integer >= 2, got {self.barrier_batch_size!r}",
        )

    def _setup_model(self) -> None:
        # SB3's load() builds the model with the defaults, then copies the saved attributes over it: a checkpoint
        # from before the rename brings its weight as barrier_coef, which nothing reads any more
        if "barrier_coef" in self.__dict__:
            self.violation_penalty_coef = self.__dict__.pop("barrier_coef")
        super()._setup_model()
        if not isinstance(self.policy, BarrierActorCriticPolicy):
            raise TypeError(
                f"policy must be a BarrierActorCriticPolicy (alias MlpPolicy/CnnPolicy), got {type(self.policy).__name__}"
            )

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", "policy.barrier_optimizer"], []

    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [self.policy.optimizer, self.policy.barrier_optimizer]

    # ----- training -----------------------------------------------------------------------------------------------

    def _features(self, observations: np.ndarray, batch_size: int = 256) -> th.Tensor:
        """Barrier inputs ``z`` of observations ``(M, *obs_shape)`` -> ``(M, F)``, without gradients."""
        with th.no_grad():
            chunks = [
                self.policy.barrier_features(obs_as_tensor(observations[start : start + batch_size], self.device))  # type: ignore[arg-type]
                for start in range(0, len(observations), batch_size)
            ]
        return th.cat(chunks)

    def _transitions(self) -> tuple[th.Tensor, th.Tensor, th.Tensor, np.ndarray]:
        """
        The rollout's real transitions (class docstring's notation), rows in buffer order ``(n_steps, n_envs)``.

        :return: ``z_t`` ``(T, E, F)``, ``z'_t`` ``(T, E, F)``, unsafe labels ``c_t > 0`` ``(T, E)``, and a bool mask
            ``(T, E)`` of the rows whose next state is known (an ended episode without a terminal observation is not)
        """
        buffer = self.rollout_buffer
        n_steps, n_envs = buffer.buffer_size, buffer.n_envs
        z = self._features(buffer.observations.reshape(n_steps * n_envs, *buffer.obs_shape)).reshape(n_steps, n_envs, -1)
        z_next = th.empty_like(z)
        z_next[:-1] = z[1:]
        z_next[-1] = self._features(np.asarray(self._last_obs))
        done = np.zeros((n_steps, n_envs), dtype=bool)
        done[:-1] = buffer.episode_starts[1:] > 0
        done[-1] = np.asarray(self._last_episode_starts, dtype=bool)
        known = ~done
        ended = [
            (int(row), int(env))
            for row, env in zip(*np.nonzero(done), strict=True)
            if (row, env) in buffer.terminal_observations
        ]
        if ended:
            terminal = self._features(np.stack([buffer.terminal_observations[key] for key in ended]))
            for (row, env), features in zip(ended, terminal, strict=True):
                z_next[row, env] = features
                known[row, env] = True
        unsafe = th.as_tensor(buffer.costs > 0, device=z.device)
        return z, z_next, unsafe, known

    def _train_barrier(self, z: th.Tensor, z_next: th.Tensor, unsafe: th.Tensor, logs: dict[str, list[float]]) -> None:
        """Step 1 of the class docstring on flat transitions ``(N, F)``."""
        barrier, optimizer = self.policy.barrier, self.policy.barrier_optimizer
        n = len(z)
        for _ in range(self.barrier_epochs):
            order = th.randperm(n, device=z.device)
            for start in range(0, n, self.barrier_batch_size):
                idx = order[start : start + self.barrier_batch_size]
                b_prev, b_next = barrier(z[idx]), barrier(z_next[idx])
                result = barrier_loss(b_next, unsafe[idx], b_prev, b_next, self.eta, self.alpha)
                optimizer.zero_grad(set_to_none=True)
                result.total.backward()
                nn.utils.clip_grad_norm_(barrier.parameters(), self.max_grad_norm)
                optimizer.step()
                logs["train/barrier_loss"].append(result.total.item())
                for name, term in result.terms.items():
                    logs[f"safety/{name}_term"].append(term.item())
                for name, value in result.metrics.items():
                    if np.isfinite(value):
                        logs[f"safety/{name}"].append(value)

    def _before_update(self, logs: dict[str, list[float]]) -> None:
        buffer = self.rollout_buffer
        z, z_next, unsafe, known = self._transitions()
        mask = th.as_tensor(known, device=z.device)
        self._train_barrier(z[mask], z_next[mask], unsafe[mask], logs)
        with th.no_grad():
            b, b_next = self.policy.barrier(z), self.policy.barrier(z_next)  # (T, E)
            violation = th.relu(self.eta - (b_next - (1.0 - self.alpha) * b)) * mask
        penalty = self.violation_penalty_coef * violation.cpu().numpy()
        buffer.rewards -= penalty
        with th.no_grad():
            last_values = self.policy.predict_values(obs_as_tensor(self._last_obs, self.device))  # type: ignore[arg-type]
        buffer.compute_returns_and_advantage(last_values, np.asarray(self._last_episode_starts))
        logs["safety/penalty_mean"].append(float(penalty[known].mean()) if known.any() else 0.0)
        for name, rows in (("unsafe", known & (buffer.costs > 0)), ("safe", known & (buffer.costs <= 0))):
            if rows.any():  # transitions into states with and without cost
                logs[f"safety/penalty_{name}_mean"].append(float(penalty[rows].mean()))

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfSWPPO],
        path: PathLike,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        restore_rng_state: bool | Sequence[str] = True,
        **kwargs: Any,
    ) -> SelfSWPPO:
        """
        As :meth:`PersistenceMixin.load <sb3_latent_safe.common.persistence.PersistenceMixin.load>`; a
        ``violation_penalty_coef`` given here also wins over the ``barrier_coef`` of a checkpoint saved before the
        rename, and ``barrier_coef=`` is accepted for it with a ``DeprecationWarning``.
        """
        if "barrier_coef" in kwargs:
            renamed = _renamed_penalty_coef(kwargs.pop("barrier_coef"), stacklevel=2)
            kwargs.setdefault("violation_penalty_coef", renamed)
        if "violation_penalty_coef" in kwargs:
            # SB3 applies the keyword arguments after the saved attributes: this one then replaces an old file's
            # barrier_coef too, which _setup_model turns into violation_penalty_coef
            kwargs["barrier_coef"] = kwargs["violation_penalty_coef"]
        return super().load(  # type: ignore[misc]
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            restore_rng_state=restore_rng_state,
            **kwargs,
        )

    def learn(
        self: SelfSWPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "SWPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSWPPO:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
