"""
Latent SW-PPO (paper Algorithm 1): PPO in the latent space of a world model, with a state-wise barrier.

One iteration of ``learn()`` (DESIGN section 5):

1. :meth:`LatentSWPPO.collect_rollouts`: ``n_steps`` real steps per env from the filtered latent state, with
   exploration noise (uniform random actions during the seed phase), into the sequence replay buffer
   ``replay_buffer``;
2. :meth:`LatentSWPPO.train`, ``collect_interval`` (C) times: sample ``sequence_batch_size`` (B) chunks of
   ``chunk_length`` (L) steps, one world-model step on Eq. 5 (:meth:`_train_world_model`), imagine
   ``imagination_horizon`` (H) steps from every posterior state into the :class:`ImaginationBuffer`
   (:meth:`_imagine`), then ``n_epochs`` of PPO minibatches on ``_policy_loss`` (Eq. 10, 13, 14) +
   ``barrier_coef * _barrier_loss`` (Eq. 9, 12).

``LatentPPO`` is the paper's ablation without the barrier: the barrier network is still trained, as a probe whose
``safety/`` logs compare with LatentSWPPO's, but its gradient never reaches the actor.
"""

import contextlib
import dataclasses
import io
import pathlib
import warnings
from collections import defaultdict
from collections.abc import Iterator
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, explained_variance
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.patch_gym import _patch_env
from torch import nn

from sb3_latent_safe.common.barrier import BarrierLoss, barrier_loss, unsafe_labels
from sb3_latent_safe.common.buffers import SequenceReplayBuffer
from sb3_latent_safe.common.callbacks import with_episode_cost_callback
from sb3_latent_safe.common.imagination_buffer import ImaginationBuffer, ImaginationBufferSamples
from sb3_latent_safe.common.monitor import CostMonitor, step_cost
from sb3_latent_safe.common.persistence import PersistenceMixin, atomic_write
from sb3_latent_safe.common.type_aliases import SequenceBatch
from sb3_latent_safe.common.validation import InputCheckMixin
from sb3_latent_safe.common.world_model import RSSMState, WorldModelConfig
from sb3_latent_safe.latent_swppo.policies import BEVPolicy

__all__ = ["LatentPPO", "LatentSWPPO"]

SelfLatentSWPPO = TypeVar("SelfLatentSWPPO", bound="LatentSWPPO")


@contextlib.contextmanager
def frozen(module: nn.Module) -> Iterator[None]:
    """
    Turn off ``requires_grad`` of ``module``'s parameters inside the block: ops recorded there carry gradients to
    their other inputs (an action, a state) but never to these weights.
    """
    flags = [(param, param.requires_grad) for param in module.parameters()]
    for param, _ in flags:
        param.requires_grad_(False)
    try:
        yield
    finally:
        for param, flag in flags:
            param.requires_grad_(flag)


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


class LatentSWPPO(PersistenceMixin, InputCheckMixin, PPO):
    """
    State-wise safe PPO with latent dynamics (Wang & Wang, Sensors 2024, Algorithm 1; see the module docstring).

    The first arguments are PPO's, with these meanings here: ``n_steps`` counts *real* steps per env between two
    ``train()`` calls; ``batch_size`` and ``n_epochs`` are the PPO minibatch size and epochs over the
    ``sequence_batch_size * chunk_length * imagination_horizon`` imagined steps of each update;
    ``rollout_buffer_class`` must be an :class:`ImaginationBuffer` (sub)class.

    :param policy: ``"BEVPolicy"`` or a subclass of :class:`~sb3_latent_safe.latent_swppo.policies.BEVPolicy`
    :param env: an env with channel-first (or channel-last, transposed by SB3) ``uint8`` frames, a 1-D ``Box``
        action space and ``info["cost"]`` on every step; a single gym env gets a ``CostMonitor``
    :param learning_rate: learning rate of the actor-critic and the barrier (a float or a schedule)
    :param n_steps: real env steps per env per iteration (Algorithm 1's ``T / R``)
    :param batch_size: PPO minibatch size over imagined steps
    :param n_epochs: PPO epochs over each update's imagined steps
    :param gamma: discount factor (times the continuation head in imagination)
    :param gae_lambda: GAE lambda (Eq. 14 with lambda)
    :param clip_range: PPO clipping (Eq. 10), a float or a schedule
    :param clip_range_vf: value clipping, ``None`` for none
    :param normalize_advantage: normalise the advantages per minibatch
    :param ent_coef: entropy bonus coefficient
    :param vf_coef: value loss coefficient (Eq. 13)
    :param max_grad_norm: gradient-norm clip of the actor-critic and barrier updates
    :param use_sde: must be False
    :param sde_sample_freq: unused (gSDE is not supported)
    :param rollout_buffer_class: the imagination buffer class, :class:`ImaginationBuffer` if ``None``
    :param rollout_buffer_kwargs: its extra keyword arguments
    :param target_kl: stop an update's PPO epochs once the approximate KL passes ``1.5 * target_kl``
    :param stats_window_size: episodes averaged in ``rollout/`` logs
    :param tensorboard_log: TensorBoard log folder
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``log_std_init``, ...)
    :param verbose: 0 silent, 1 info, 2 debug
    :param seed: random seed
    :param device: ``"auto"``, ``"cpu"``, ``"cuda"``, ...
    :param imagination_horizon: ``H``, imagined steps from each start state
    :param collect_interval: ``C``, world-model and policy updates per iteration
    :param sequence_batch_size: ``B``, chunks per world-model batch (``B * L`` start states for imagination)
    :param chunk_length: ``L``, steps per chunk
    :param seed_steps: uniform random actions until the replay buffer holds this many steps (Algorithm 1's seed data)
    :param seed_episodes: ... and until this many episodes have finished
    :param exploration_noise: std of the Gaussian noise added to the sampled action in the real env (after the
        seed phase), clipped to the action bounds; 0 disables it
    :param buffer_size: real steps kept in the replay buffer, over all envs (SB3's convention)
    :param world_model_kwargs: ``preset`` (``"default"``, ``"paper"``) and overrides of
        :class:`~sb3_latent_safe.common.world_model.WorldModelConfig` (sizes, loss scales, ``learning_rate``)
    :param barrier_coef: ``beta`` of Eq. 12, the weight of ``L_b`` in the actor's loss (> 0; LatentPPO: 0)
    :param eta: margin ``eta`` of Eq. 9
    :param alpha: slope of the linear class-K function of the derivative condition, in (0, 1]
    :param unsafe_threshold: a latent state is labelled unsafe when the cost head's probability exceeds this
    :param barrier_kwargs: ``net_arch`` and ``activation_fn`` of the barrier network
    :param _init_setup_model: build the networks now (SB3's ``load`` passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"BEVPolicy": BEVPolicy}
    #: whether ``L_b`` reaches the actor; LatentPPO sets it to False
    barrier_to_actor: ClassVar[bool] = True

    policy: BEVPolicy
    replay_buffer: SequenceReplayBuffer
    imagination_buffer: ImaginationBuffer

    def __init__(
        self,
        policy: str | type[BEVPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 3e-4,
        n_steps: int = 500,
        batch_size: int = 1920,
        n_epochs: int = 2,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: None | float | Schedule = None,
        normalize_advantage: bool = True,
        ent_coef: float = 1e-3,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        rollout_buffer_class: type[ImaginationBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        target_kl: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        # Algorithm 1: world model, replay and imagination
        imagination_horizon: int = 15,
        collect_interval: int = 50,
        sequence_batch_size: int = 16,
        chunk_length: int = 32,
        seed_steps: int = 1000,
        seed_episodes: int = 5,
        exploration_noise: float = 0.1,
        buffer_size: int = 100_000,
        world_model_kwargs: dict[str, Any] | None = None,
        # Algorithm 1: barrier (Eq. 9, 12)
        barrier_coef: float = 1.0,
        eta: float = 0.1,
        alpha: float = 0.2,
        unsafe_threshold: float = 0.5,
        barrier_kwargs: dict[str, Any] | None = None,
        _init_setup_model: bool = True,
    ):
        # PPO.__init__ only adds checks of batch_size against n_steps * n_envs, which count real steps here, not
        # the imagined ones the minibatches come from: skip it and set PPO's attributes ourselves.
        OnPolicyAlgorithm.__init__(
            self,
            policy,
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            n_steps=n_steps,
            gamma=gamma,
            gae_lambda=gae_lambda,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            rollout_buffer_class=rollout_buffer_class,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            device=device,
            seed=seed,
            _init_setup_model=False,
            supported_action_spaces=(spaces.Box,),
        )
        self.batch_size = batch_size
        self.n_epochs = n_epochs
        self.clip_range = clip_range
        self.clip_range_vf = clip_range_vf
        self.normalize_advantage = normalize_advantage
        self.target_kl = target_kl
        self.imagination_horizon = imagination_horizon
        self.collect_interval = collect_interval
        self.sequence_batch_size = sequence_batch_size
        self.chunk_length = chunk_length
        self.seed_steps = seed_steps
        self.seed_episodes = seed_episodes
        self.exploration_noise = exploration_noise
        self.buffer_size = buffer_size
        self.world_model_kwargs = dict(world_model_kwargs or {})
        self.barrier_coef = barrier_coef
        self.eta = eta
        self.alpha = alpha
        self.unsafe_threshold = unsafe_threshold
        self.barrier_kwargs = dict(barrier_kwargs or {})
        # Finished episodes since the replay buffer started (for seed_episodes) and the per-env filter state
        self._finished_episodes = 0
        self._latent: RSSMState | None = None
        self._prev_actions: th.Tensor | None = None
        if _init_setup_model:
            self._setup_model()

    def _check_arguments(self) -> None:
        """Validate the hyperparameters early, with messages that name the argument to change."""
        for name in ("n_steps", "n_epochs", "imagination_horizon", "collect_interval", "sequence_batch_size"):
            value = getattr(self, name)
            _check(isinstance(value, (int, np.integer)) and value >= 1, f"{name} must be an integer >= 1, got {value!r}")
        for name in ("seed_steps", "seed_episodes"):
            value = getattr(self, name)
            _check(isinstance(value, (int, np.integer)) and value >= 0, f"{name} must be an integer >= 0, got {value!r}")
        _check(
            isinstance(self.chunk_length, (int, np.integer)) and self.chunk_length >= 2,
            f"chunk_length must be an integer >= 2 (the world model learns transitions), got {self.chunk_length!r}",
        )
        _check(
            isinstance(self.batch_size, (int, np.integer)) and self.batch_size >= 2,
            f"batch_size must be an integer >= 2 (advantages are normalised per minibatch), got {self.batch_size!r}",
        )
        _check(
            isinstance(self.buffer_size, (int, np.integer)) and self.buffer_size >= self.chunk_length,
            f"buffer_size must be an integer >= chunk_length ({self.chunk_length}), got {self.buffer_size!r}",
        )
        _check(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        _check(0.0 <= self.gae_lambda <= 1.0, f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        _check(self.exploration_noise >= 0.0, f"exploration_noise must be >= 0, got {self.exploration_noise}")
        _check(self.eta > 0.0, f"eta must be > 0 (the margin of Eq. 9), got {self.eta}")
        _check(0.0 < self.alpha <= 1.0, f"alpha must be in (0, 1] (the class-K slope of Eq. 7), got {self.alpha}")
        _check(0.0 < self.unsafe_threshold < 1.0, f"unsafe_threshold must be in (0, 1), got {self.unsafe_threshold}")
        if self.barrier_to_actor:
            _check(
                self.barrier_coef > 0.0,
                f"barrier_coef must be > 0 for {type(self).__name__}, got {self.barrier_coef}; "
                "LatentPPO is the ablation without the barrier",
            )
        else:
            _check(
                self.barrier_coef == 0.0,
                f"barrier_coef must be 0 for {type(self).__name__} (the barrier is off), got {self.barrier_coef}; "
                "use LatentSWPPO for a barrier in the actor's loss",
            )
        _check(not self.use_sde, "use_sde must be False: LatentSWPPO does not support gSDE")
        _check(self.ent_coef >= 0.0, f"ent_coef must be >= 0, got {self.ent_coef}")
        _check(self.vf_coef >= 0.0, f"vf_coef must be >= 0, got {self.vf_coef}")
        _check(self.max_grad_norm > 0.0, f"max_grad_norm must be > 0, got {self.max_grad_norm}")
        if self.rollout_buffer_class is not None:
            _check(
                isinstance(self.rollout_buffer_class, type) and issubclass(self.rollout_buffer_class, ImaginationBuffer),
                f"rollout_buffer_class must be ImaginationBuffer or a subclass, got {self.rollout_buffer_class!r}",
            )
        wm_kwargs = dict(self.world_model_kwargs)
        preset = wm_kwargs.pop("preset", "default")
        try:
            if isinstance(preset, WorldModelConfig):
                dataclasses.replace(preset, **wm_kwargs)
            else:
                WorldModelConfig.from_preset(preset, **wm_kwargs)
        except (TypeError, ValueError) as error:
            raise ValueError(f"world_model_kwargs: {error}") from error
        space = getattr(self, "observation_space", None)
        if space is not None:
            _check(
                isinstance(space, spaces.Box) and len(space.shape) == 3 and space.dtype == np.uint8,
                f"{type(self).__name__} needs uint8 image observations (C, H, W); the env gives {space}",
            )
        n_imagined = self.sequence_batch_size * self.chunk_length * self.imagination_horizon
        if self.batch_size > n_imagined:
            raise ValueError(
                f"batch_size ({self.batch_size}) exceeds the imagined steps per update, sequence_batch_size * chunk_length "
                f"* imagination_horizon = {n_imagined}: lower batch_size"
            )
        if n_imagined % self.batch_size:
            warnings.warn(
                f"batch_size ({self.batch_size}) does not divide the {n_imagined} imagined steps per update: the last "
                "minibatch of each epoch is smaller",
                stacklevel=4,
            )

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        # As SB3's, but a single env gets a CostMonitor, so rollout/ep_cost_mean is logged without extra setup.
        if not isinstance(env, VecEnv) and monitor_wrapper:
            env = _patch_env(env)
            if not is_wrapped(env, Monitor):
                env = CostMonitor(env)
        return OnPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    def _setup_model(self) -> None:
        # Checked here rather than in __init__ so that load() checks the saved hyperparameters too.
        self._check_arguments()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            use_sde=self.use_sde,
            world_model_kwargs=self.world_model_kwargs,
            barrier_kwargs=self.barrier_kwargs,
            **self.policy_kwargs,
        )
        if not isinstance(self.policy, BEVPolicy):
            raise TypeError(f"policy must be BEVPolicy or a subclass, got {type(self.policy).__name__}")
        self.policy = self.policy.to(self.device)
        self.replay_buffer = SequenceReplayBuffer(
            max(self.buffer_size // self.n_envs, self.chunk_length),
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,  # type: ignore[arg-type]
            device=self.device,
            n_envs=self.n_envs,
        )
        if self.rollout_buffer_class is None:
            self.rollout_buffer_class = ImaginationBuffer
        self.imagination_buffer = self.rollout_buffer_class(
            self.imagination_horizon,
            self.policy.latent_space,
            self.action_space,
            device=self.device,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            n_envs=self.sequence_batch_size * self.chunk_length,
            **self.rollout_buffer_kwargs,
        )
        # SB3's learn() hands self.rollout_buffer to collect_rollouts(), which writes real steps to the replay buffer
        # instead: the name points at the imagination buffer so that code reading it finds PPO's training data.
        self.rollout_buffer = self.imagination_buffer
        self.clip_range = FloatSchedule(self.clip_range)
        if self.clip_range_vf is not None:
            if isinstance(self.clip_range_vf, (float, int)):
                _check(self.clip_range_vf > 0, "clip_range_vf must be positive, or None for no value clipping")
            self.clip_range_vf = FloatSchedule(self.clip_range_vf)
        self._latent, self._prev_actions = None, None

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "imagination_buffer", "_latent", "_prev_actions"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", "policy.world_model_optimizer", "policy.barrier_optimizer"], []

    # ----- collection ---------------------------------------------------------------------------------------------

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        last_obs = self._last_obs
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if self._last_obs is not last_obs or self._latent is None:
            # The env was reset (or the filter state is gone, after load): new episodes start in every env.
            assert self.env is not None
            self._last_episode_starts = np.ones(self.env.num_envs, dtype=bool)
            obs = np.asarray(self._last_obs)
            # After load + load_replay_buffer at the end of an episode, the buffer's newest row may already be this
            # very first frame (SB3 auto-reset before the save): a second copy would make a one-step episode.
            buffer = self.replay_buffer
            newest = (buffer.pos - 1) % buffer.buffer_size
            envs = np.arange(buffer.n_envs)
            present = (buffer.steps_per_env > 0) & buffer.is_first[newest, envs]
            present &= (buffer.observations[newest, envs] == obs).reshape(buffer.n_envs, -1).all(axis=1)
            if not present.all():
                buffer.add_reset(obs[~present], envs[~present])
            self._latent, self._prev_actions = self.policy.initial_state(self.env.num_envs)
        return result

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        # rollout/ep_cost_mean and rollout/cost_rate beside ep_rew_mean, unless the caller already logs them
        return super()._init_callback(with_episode_cost_callback(callback), progress_bar)

    def _in_seed_phase(self) -> bool:
        return self.replay_buffer.size() < self.seed_steps or self._finished_episodes < self.seed_episodes

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: ImaginationBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """
        Act ``n_rollout_steps`` steps in every env from the filtered latent state and append them to
        ``replay_buffer`` (``rollout_buffer``, the imagination buffer, is left alone).

        :param env: the training env
        :param callback: called on every step, as in SB3
        :param rollout_buffer: unused
        :param n_rollout_steps: steps per env
        :return: False if a callback stopped training
        """
        assert self._last_obs is not None and self._latent is not None and self._prev_actions is not None
        self.policy.set_training_mode(False)
        callback.on_rollout_start()
        low, high = self.action_space.low, self.action_space.high  # type: ignore[attr-defined]
        n_steps = 0
        while n_steps < n_rollout_steps:
            with th.no_grad():
                obs = th.as_tensor(self._last_obs, device=self.device)
                starts = th.as_tensor(np.asarray(self._last_episode_starts, dtype=bool), device=self.device)
                self._latent = self.policy.observe(obs, self._latent, self._prev_actions, starts)
                if self._in_seed_phase():
                    actions = np.stack([self.action_space.sample() for _ in range(env.num_envs)])
                else:
                    features = self.policy.world_model.features(self._latent)
                    actions = self.policy.get_distribution(features).get_actions().cpu().numpy()
                    if self.exploration_noise > 0:
                        actions = actions + self.exploration_noise * np.random.randn(*actions.shape)
            clipped_actions = np.clip(actions, low, high).astype(np.float32)

            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            if not np.isfinite(rewards).all():
                bad = int(np.flatnonzero(~np.isfinite(rewards))[0])
                raise ValueError(
                    f"{type(self).__name__}: env {bad} returned reward {rewards[bad]} at timestep {self.num_timesteps}; "
                    "expected a finite float"
                )
            costs = np.array(
                [
                    step_cost(info, "error", f"{type(self).__name__}: env {i} at timestep {self.num_timesteps}")
                    for i, info in enumerate(infos)
                ],
                dtype=np.float32,
            )
            if ((costs < 0.0) | (costs > 1.0)).any():
                bad = int(np.flatnonzero((costs < 0.0) | (costs > 1.0))[0])
                raise ValueError(
                    f"{type(self).__name__}: env {bad} returned info['cost'] = {costs[bad]} at timestep "
                    f"{self.num_timesteps}; the cost head is a Bernoulli, so costs must be in [0, 1] (the info contract)"
                )
            self.replay_buffer.add_vec_step(new_obs, clipped_actions, rewards, costs, dones, infos)
            self._finished_episodes += int(np.sum(dones))
            self._prev_actions = th.as_tensor(clipped_actions, device=self.device)
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
            n_steps += 1

        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # ----- training -----------------------------------------------------------------------------------------------

    def _ready_to_train(self) -> bool:
        return not self._in_seed_phase() and int(self.replay_buffer.steps_per_env.max()) >= self.chunk_length

    def _train_world_model(self, batch: SequenceBatch) -> tuple[dict[str, float], RSSMState]:
        """
        One gradient step of the world model on Eq. 5.

        :param batch: ``B`` chunks of ``L`` real steps
        :return: the world model's metrics and its posterior states ``(B, L)``, detached
        """
        return self.policy.world_model.update(batch, self.policy.world_model_optimizer)

    def _imagine(self, posterior: RSSMState, batch: SequenceBatch) -> dict[str, float]:
        """
        Roll the current policy ``H`` steps through the prior from every posterior state, fill the imagination
        buffer and compute GAE. Timing, for one start state (real row ``t`` of a chunk; DESIGN section 4's rows)::

            real rows      o_t, a_{t-1}, r_t, c_t, is_first_t   (is_first_t: the RSSM reset before z_t)
            start          z_0 = posterior(o_t)        (detached: no gradient into the filter)

            imagined step k:   0        1        2      ...   H-1        H
            state              z_0      z_1      z_2          z_{H-1}    z_H
            action             a_0      a_1      a_2          a_{H-1}
            value              v_0      v_1      v_2          v_{H-1}    v_H (bootstrap only)
            reward r_hat(z_k)  (real)   r_1      r_2          r_{H-1}    r_H
            cost   c_hat(z_k)  (real)   c_1      c_2          c_{H-1}    c_H
            cont   p(z_k)      p_0      p_1      p_2          p_{H-1}    p_H

            buffer row k   = (z_k, a_k, log pi(a_k|z_k), v_k, reward r_{k+1}, cost c_{k+1}, cont p_{k+1},
                              weight p_0 * ... * p_k)
            delta_k        = r_{k+1} + gamma * p_{k+1} * v_{k+1} - v_k
            advantage_k    = delta_k + gamma * lambda * p_{k+1} * advantage_{k+1}      (advantage_H = 0)

        The heads on ``z_k`` predict what is received on *arriving* at ``z_k``, so the reward of taking ``a_k`` in
        ``z_k`` is ``r_hat(z_{k+1})``; ``r_hat(z_0)`` belongs to the real step that led to ``o_t`` and is never used.

        :param posterior: posterior states ``(B, L)`` of the world-model batch, detached
        :param batch: that batch (its real rewards give the real return compared in the logs)
        :return: diagnostics: imagined vs real return over the same start states and horizons, imagined cost
        """
        world_model = self.policy.world_model
        horizon = self.imagination_horizon
        n_chunks, length = posterior.belief.shape[:2]
        assert (n_chunks, length) == (self.sequence_batch_size, self.chunk_length), posterior.belief.shape
        start = posterior.detach()
        log_probs: list[th.Tensor] = []

        def act(features: th.Tensor) -> th.Tensor:
            distribution = self.policy.get_distribution(features)
            actions = distribution.get_actions()
            log_probs.append(distribution.log_prob(actions))
            return actions

        with th.no_grad():
            states, actions = world_model.rssm.imagine(start, act, horizon)  # (N, H + 1), actions (N, H, A)
            features = world_model.features(states)  # (N, H + 1, F)
            n_starts = features.shape[0]
            values = self.policy.predict_values(features.flatten(0, 1)).reshape(n_starts, horizon + 1)
            rewards = world_model.reward(features[:, 1:])  # r_hat(z_{k+1}): (N, H)
            costs = world_model.cost_probability(features[:, 1:])
            cont = world_model.continuation_probability(features)  # p_0 .. p_H: (N, H + 1)
            weights = th.cumprod(cont[:, :-1], dim=1)  # p_0 * ... * p_k: (N, H)
            self.imagination_buffer.store(
                observations=features[:, :-1].transpose(0, 1),  # (N, H, F) -> (H, N, F)
                actions=actions.transpose(0, 1),
                log_probs=th.stack(log_probs, 0),  # H tensors of (N,) -> (H, N)
                values=values[:, :-1].T,
                rewards=rewards.T,
                costs=costs.T,
                continuation=cont[:, 1:].T,
                weights=weights.T,
            )
            self.imagination_buffer.compute_returns_and_advantage(last_values=values[:, -1])
            gap = self._return_gap(rewards, weights, batch)
        imagined_cost = float((costs * weights).sum() / weights.sum().clamp(min=1e-8))
        return {**gap, "imagined_cost_rate": imagined_cost}

    def _return_gap(self, imagined_rewards: th.Tensor, weights: th.Tensor, batch: SequenceBatch) -> dict[str, float]:
        """
        Imagined vs real discounted return from the same start states, over the real steps the chunk holds after
        each start (at most ``H``, cut at a new episode): a measure of the world model's optimism. The real steps
        come from the behaviour policy (with its noise), so part of the gap is policy change, not model error.

        :param imagined_rewards: ``r_hat(z_{k+1})`` ``(N, H)``, ``N = B * L``
        :param weights: continuation weights ``(N, H)``
        :param batch: the world-model batch ``(B, L)``
        :return: ``imagined_return``, ``real_return`` and ``return_gap`` (imagined minus real)
        """
        n_chunks, length = batch.rewards.shape
        horizon = imagined_rewards.shape[1]
        imagined = (imagined_rewards * weights).reshape(n_chunks, length, horizon)
        real_rewards, is_first, is_terminal = batch.rewards, batch.is_first, batch.is_terminal
        inside = th.ones(n_chunks, length, dtype=th.bool, device=real_rewards.device)  # step j is in the chunk's episode
        alive = ~is_terminal  # the real episode goes on after step j - 1
        real_return = th.zeros(n_chunks, length, device=real_rewards.device)
        imagined_return = th.zeros_like(real_return)
        has_step = th.zeros_like(inside)
        for j in range(1, min(horizon, length - 1) + 1):
            inside = inside.clone()
            inside[:, length - j :] = False
            inside[:, : length - j] &= ~is_first[:, j:]
            has_step |= inside
            discount = self.gamma ** (j - 1)
            real_next = th.zeros_like(real_return)
            real_next[:, : length - j] = real_rewards[:, j:]
            real_return += discount * real_next * (inside & alive)
            imagined_return += discount * imagined[:, :, j - 1] * inside
            terminal_next = th.zeros_like(inside)
            terminal_next[:, : length - j] = is_terminal[:, j:]
            alive = alive & ~terminal_next
        count = has_step.sum().clamp(min=1)
        imagined_mean = float((imagined_return * has_step).sum() / count)
        real_mean = float((real_return * has_step).sum() / count)
        return {"imagined_return": imagined_mean, "real_return": real_mean, "return_gap": imagined_mean - real_mean}

    def _policy_loss(
        self, data: ImaginationBufferSamples, clip_range: float, clip_range_vf: float | None
    ) -> tuple[th.Tensor, dict[str, float]]:
        """
        PPO's loss on imagined steps, each weighted by its continuation weight: clipped surrogate (Eq. 10),
        ``vf_coef`` times the value loss (Eq. 13) and ``ent_coef`` times the negative entropy.

        :param data: a minibatch of the imagination buffer
        :param clip_range: PPO's clip range now
        :param clip_range_vf: value clip range now, or None
        :return: the loss and its diagnostics (``policy_gradient_loss``, ``value_loss``, ``entropy_loss``,
            ``clip_fraction``, ``approx_kl``)
        """
        values, log_prob, entropy = self.policy.evaluate_actions(data.observations, data.actions)
        values = values.flatten()
        weights = data.weights
        total_weight = weights.sum().clamp(min=1e-8)

        def weighted_mean(x: th.Tensor) -> th.Tensor:
            return (weights * x).sum() / total_weight

        advantages = data.advantages
        if self.normalize_advantage and len(advantages) > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        ratio = th.exp(log_prob - data.old_log_prob)
        surrogate = th.min(advantages * ratio, advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range))
        policy_loss = -weighted_mean(surrogate)
        if clip_range_vf is None:
            values_pred = values
        else:
            values_pred = data.old_values + th.clamp(values - data.old_values, -clip_range_vf, clip_range_vf)
        value_loss = weighted_mean((data.returns - values_pred).pow(2))
        entropy_loss = -weighted_mean(entropy) if entropy is not None else weighted_mean(log_prob)
        loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
        with th.no_grad():
            log_ratio = log_prob - data.old_log_prob
            stats = th.stack(
                [
                    policy_loss,
                    value_loss,
                    entropy_loss,
                    ((ratio - 1).abs() > clip_range).float().mean(),
                    ((th.exp(log_ratio) - 1) - log_ratio).mean(),
                ]
            ).tolist()
        names = ("policy_gradient_loss", "value_loss", "entropy_loss", "clip_fraction", "approx_kl")
        return loss, dict(zip(names, stats, strict=True))

    def _barrier_loss(self, features: th.Tensor) -> BarrierLoss:
        """
        Eq. 9 on imagined states, with a gradient path to the actor (DESIGN section 5).

        From each state ``z_{t-1}`` (imagined features, detached) a *fresh* reparameterised action
        ``a = rsample(pi(z_{t-1}))`` is taken and ``z_t = E[z_t | z_{t-1}, a]`` (the prior mean, Eq. 7's
        expectation) is computed by ``img_step`` with the world-model weights frozen, so ``L_b`` never updates the
        world model, while its derivative term reaches the actor through ``a``. The safe / unsafe terms use the
        cost head's labels on ``z_{t-1}`` and ``z_t``, with ``z_t`` detached from the actor there (see
        :mod:`sb3_latent_safe.common.barrier`). LatentPPO detaches the action: the barrier learns, the actor does not.

        :param features: latent features of ``z_{t-1}`` ``(N, F)``, without gradient
        :return: Eq. 9's total (gradients to the barrier and, for LatentSWPPO, the actor), terms and metrics
        """
        world_model, barrier = self.policy.world_model, self.policy.barrier
        features = features.detach()
        actions = self.policy.get_distribution(features).get_actions()
        if not self.barrier_to_actor:
            actions = actions.detach()
        with frozen(world_model):
            next_state = world_model.rssm.img_step(self.policy.latent_state(features), actions, sample=False)
            next_features = world_model.features(next_state)  # (N, F), differentiable in the action only
        with th.no_grad():
            unsafe = unsafe_labels(world_model.cost_probability(th.cat([features, next_features])), self.unsafe_threshold)
        b_prev = barrier(features)
        b_next = barrier(next_features)
        b_states = th.cat([b_prev, barrier(next_features.detach())])  # (2N,): classification terms, no actor path
        return barrier_loss(b_states, unsafe, b_prev, b_next, self.eta, self.alpha)

    def _policy_step(
        self, data: ImaginationBufferSamples, clip_range: float, clip_range_vf: float | None, logs: dict[str, list[float]]
    ) -> bool:
        """
        One minibatch step of the actor-critic (PPO loss + ``barrier_coef * L_b``) and of the barrier (``L_b``).

        :return: False when ``target_kl`` stops this update's epochs (nothing is stepped then)
        """
        loss, stats = self._policy_loss(data, clip_range, clip_range_vf)
        barrier = self._barrier_loss(data.observations)
        if self.target_kl is not None and stats["approx_kl"] > 1.5 * self.target_kl:
            if self.verbose >= 1:
                print(f"Early stopping an update at approx_kl {stats['approx_kl']:.3f}")
            return False
        actor_params = self.policy.actor_critic_parameters()
        barrier_params = list(self.policy.barrier.parameters())
        self.policy.optimizer.zero_grad(set_to_none=True)
        self.policy.barrier_optimizer.zero_grad(set_to_none=True)
        # The barrier learns from L_b alone; the actor-critic from the PPO loss and barrier_coef * L_b.
        barrier.total.backward(inputs=barrier_params, retain_graph=self.barrier_to_actor)
        actor_loss = loss + self.barrier_coef * barrier.total if self.barrier_to_actor else loss
        actor_loss.backward(inputs=actor_params)
        nn.utils.clip_grad_norm_(actor_params, self.max_grad_norm)
        nn.utils.clip_grad_norm_(barrier_params, self.max_grad_norm)
        self.policy.optimizer.step()
        self.policy.barrier_optimizer.step()
        for name, value in stats.items():
            logs[f"train/{name}"].append(value)
        logs["train/loss"].append(actor_loss.item())
        logs["train/barrier_loss"].append(barrier.total.item())
        for name, term in barrier.terms.items():
            logs[f"safety/{name}_term"].append(term.item())
        for name, value in barrier.metrics.items():
            logs[f"safety/{name}"].append(value)
        return True

    def train(self) -> None:
        """``collect_interval`` updates of world model, imagination, actor-critic and barrier (module docstring)."""
        if not self._ready_to_train():
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.policy.optimizer, self.policy.barrier_optimizer])
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf = None if self.clip_range_vf is None else self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        logs: dict[str, list[float]] = defaultdict(list)
        for _ in range(self.collect_interval):
            batch = self.replay_buffer.sample(self.sequence_batch_size, self.chunk_length)
            wm_metrics, posterior = self._train_world_model(batch)
            for name, value in wm_metrics.items():
                logs[f"world_model/{name}"].append(value)
            for name, value in self._imagine(posterior, batch).items():
                logs[f"train/{name}" if "return" in name else f"safety/{name}"].append(value)
            buffer = self.imagination_buffer
            logs["train/explained_variance"].append(
                float(explained_variance(buffer.values.flatten(), buffer.returns.flatten()))
            )
            continue_training = True
            for _epoch in range(self.n_epochs):
                for data in buffer.get(self.batch_size):
                    continue_training = self._policy_step(data, clip_range, clip_range_vf, logs)
                    if not continue_training:
                        break
                self._n_updates += 1
                if not continue_training:
                    break
        for name, values in logs.items():
            self.logger.record(name, float(np.nanmean(values)) if not np.all(np.isnan(values)) else float("nan"))
        self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)

    def learn(
        self: SelfLatentSWPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "LatentSWPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfLatentSWPPO:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # ----- replay buffer ------------------------------------------------------------------------------------------

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the replay buffer (an uncompressed ``.npz``, written at ``path`` as given, atomically), as SB3's off-policy
        algorithms do: ``save()`` leaves it out of the model zip.

        :param path: file path or binary file object
        """
        if isinstance(path, (str, pathlib.Path)):
            with atomic_write(path) as file:  # a failed save leaves the previous file whole
                self.replay_buffer.save(file)
        else:
            self.replay_buffer.save(path)  # type: ignore[arg-type]

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Load a replay buffer written by :meth:`save_replay_buffer`; its frames, actions and env count must match.

        :param path: file path or binary file object
        """
        buffer = SequenceReplayBuffer.load(path, device=self.device)  # type: ignore[arg-type]
        expected = (tuple(self.observation_space.shape), self.action_space.shape[0], self.n_envs)  # type: ignore[index, union-attr]
        found = (buffer.obs_shape, buffer.action_dim, buffer.n_envs)
        if found != expected:
            raise ValueError(
                f"replay buffer at {path} holds (frame shape, action size, n_envs) = {found}, but this model needs "
                f"{expected}"
            )
        self.replay_buffer = buffer


class LatentPPO(LatentSWPPO):
    """
    The paper's Latent PPO ablation: :class:`LatentSWPPO` with the barrier off. The barrier network is still
    trained on Eq. 9 (as a probe, so its ``safety/`` logs compare with LatentSWPPO's), from detached actions:
    ``L_b`` never reaches the actor. Takes LatentSWPPO's arguments; ``barrier_coef`` must stay 0.
    """

    barrier_to_actor: ClassVar[bool] = False

    def __init__(
        self, policy: str | type[BEVPolicy], env: GymEnv | str | None, *args: Any, barrier_coef: float = 0.0, **kwargs: Any
    ):
        super().__init__(policy, env, *args, barrier_coef=barrier_coef, **kwargs)

    def learn(
        self: SelfLatentSWPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "LatentPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfLatentSWPPO:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
