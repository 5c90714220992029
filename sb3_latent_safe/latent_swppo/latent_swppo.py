"""
Latent SW-PPO (paper Algorithm 1): PPO in the latent space of a world model, with a state-wise barrier.

One iteration of ``learn()`` (docs/design.md section 5):

1. :meth:`LatentSWPPO.collect_rollouts`: ``n_steps`` real steps per env from the filtered latent state, sampled
   from the policy (plus ``exploration_noise``; uniform random actions during the seed phase), into the sequence
   replay buffer ``replay_buffer``;
2. :meth:`LatentSWPPO.train`: first the on-policy model error (the world model's imagined return and cost from
   the start states of the rollout just collected, against the real ones); then ``collect_interval`` (C) times:
   sample ``sequence_batch_size`` (B) chunks of ``chunk_length`` (L) steps, one world-model step on Eq. 5
   (:meth:`_train_world_model`); after every ``policy_update_interval``-th world-model step, imagine
   ``imagination_horizon`` (H) steps afresh from every posterior state of that batch into the
   :class:`ImaginationBuffer` (:meth:`_imagine`, see :mod:`.imagination`), scale the advantages
   (``advantage_scale``), then ``n_epochs`` of PPO minibatches on ``_policy_loss`` (Eq. 10, 13, 14) +
   ``barrier_coef * _barrier_loss`` (Eq. 9, 12), and, when ``dynamics_coef > 0``, ``dynamics_coef *
   _dynamics_loss``: the negative ``dynamics_horizon``-step imagined return, differentiated through the world model
   into each action (DreamerV1/V2's actor gradient for continuous actions; not in the paper). With
   ``cost_rate_limit`` set, the imagined rewards are ``r_hat - lambda * c_hat`` first (a Lagrangian, not in the
   paper), ``lambda`` moved once per ``train()`` by the newest real rollout's cost rate against that limit.

The actor's learning per env step is ``collect_interval / policy_update_interval * n_epochs * ceil(B * L * H /
batch_size) / n_steps`` actor steps times the learning rate. With one epoch and one minibatch (``batch_size = B *
L * H``) every actor step sees fresh imagination, the PPO ratio is 1 and clipping never acts: the update is a
plain policy gradient on imagined advantages, as in the Dreamer agents.

``LatentPPO`` is the paper's ablation without the barrier: the barrier network is still trained, as a probe whose
``safety/`` logs compare with LatentSWPPO's, but its gradient never reaches the actor.
"""

import contextlib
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
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, explained_variance
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from sb3_latent_safe.common.barrier import BarrierLoss, barrier_loss, unsafe_labels
from sb3_latent_safe.common.cost_aware import CostAwareMixin
from sb3_latent_safe.common.distributions import location
from sb3_latent_safe.common.latent.imagination_buffer import ImaginationBuffer, ImaginationBufferSamples
from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer
from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.latent.world_model import RSSMState, WorldModelConfig
from sb3_latent_safe.common.monitor import step_cost
from sb3_latent_safe.common.persistence import PersistenceMixin, atomic_write
from sb3_latent_safe.common.validation import InputCheckMixin
from sb3_latent_safe.latent_swppo.actor_pull import AdamPull
from sb3_latent_safe.latent_swppo.imagination import (
    Imagined,
    action_statistics,
    discounted_outcomes,
    imagine,
    newest_rollout,
    newest_rows,
)
from sb3_latent_safe.latent_swppo.policies import BEVPolicy

#: ``advantage_scale`` values: DreamerV3's percentile return scale, SB3's per-minibatch normalisation, none
ADVANTAGE_SCALES = ("percentile", "minibatch", "none")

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


class LatentSWPPO(CostAwareMixin, PersistenceMixin, InputCheckMixin, PPO):
    """
    State-wise safe PPO with latent dynamics (Wang & Wang, Sensors 2024, Algorithm 1; see the module docstring).

    The first arguments are PPO's, with these meanings here: ``n_steps`` counts *real* steps per env between two
    ``train()`` calls; ``batch_size`` and ``n_epochs`` are the PPO minibatch size and epochs over the
    ``sequence_batch_size * chunk_length * imagination_horizon`` imagined steps of each update;
    ``rollout_buffer_class`` must be an :class:`ImaginationBuffer` (sub)class.

    The defaults of the update schedule are the ones the ablation picked and the TrainMix runs train with
    (docs/latent_swppo.md, Results): 100 real steps per iteration, 60 world-model updates and after every third of
    them one imagination and one PPO minibatch of all its steps (0.2 actor steps per env step) at learning rate 1e-4,
    advantages normalised per minibatch, no entropy bonus. ``cost_rate_limit`` stays off: the cost a task may spend
    is the user's to set (the presets in :mod:`sb3_latent_safe.latent_swppo.presets` set 0.02).

    :param policy: ``"BEVPolicy"`` or a subclass of :class:`~sb3_latent_safe.latent_swppo.policies.BEVPolicy`
    :param env: an env with channel-first (or channel-last, transposed by SB3) ``uint8`` frames, a 1-D ``Box``
        action space and ``info["cost"]`` on every step; a single gym env gets a ``CostMonitor``
    :param learning_rate: learning rate of the actor-critic and the barrier (a float or a schedule)
    :param n_steps: real env steps per env per iteration (Algorithm 1's ``T / R``; default 100)
    :param batch_size: PPO minibatch size over imagined steps; None (default): all of an update's imagined steps in one
        minibatch, so that every actor step sees fresh imagination (the schedule benchmarks/results/ablation picked)
    :param n_epochs: PPO epochs over each update's imagined steps
    :param gamma: discount factor (times the continuation head in imagination)
    :param gae_lambda: GAE lambda (Eq. 14 with lambda)
    :param clip_range: PPO clipping (Eq. 10), a float or a schedule
    :param clip_range_vf: value clipping, ``None`` for none
    :param normalize_advantage: the older spelling of ``advantage_scale``: True is ``"minibatch"``, False ``"none"``;
        None (default): given by ``advantage_scale`` (an error if both are given and disagree)
    :param advantage_scale: how the imagined advantages are scaled before the PPO loss: ``"minibatch"`` (default,
        None) normalises them per minibatch (SB3's PPO); ``"percentile"`` (DreamerV3) divides them by
        ``max(1, S)``, ``S`` an EMA (rate ``RETURN_SCALE_RATE``) of the 5th to 95th percentile range of the
        lambda-returns of each imagination (small returns are never scaled up; the EMA is saved with the model);
        ``"none"``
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
    :param collect_interval: ``C``, world-model updates per iteration (default 60)
    :param sequence_batch_size: ``B``, chunks per world-model batch (``B * L`` start states for imagination)
    :param chunk_length: ``L``, steps per chunk
    :param seed_steps: uniform random actions until the replay buffer holds this many steps (Algorithm 1's seed data)
    :param seed_episodes: ... and until this many episodes have finished
    :param replay_recent_fraction: share of each world-model batch's ``B`` chunks drawn from every env's newest
        ``replay_recent_steps`` rows instead of uniformly over the buffer (default 0: uniform, as before). A uniform
        draw over a growing buffer reaches the newest rows least, so the world model lags the policy that drives
        (``benchmarks/results/open_loop_speed/``); DreamerV3's replay mixes its newest data into every batch
    :param replay_recent_steps: the newest rows per env that the recent chunks lie in; ``None``: ``n_steps``, the
        newest rollout
    :param exploration_noise: std of the Gaussian noise added to the sampled action in the real env (after the
        seed phase), clipped to the action bounds; 0 disables it; None (default): 0.1 for the clipped Gaussian, 0 for
        the bounded distributions (their own std explores)
    :param policy_update_interval: world-model updates per imagination and actor-critic update (default 3, so that
        the world model keeps up with the policy; 1: after each, as checkpoints from before the option trained)
    :param slow_critic_rate: the imagined values (GAE baselines and bootstrap) come from a slow copy of the critic,
        moved towards the critic by this fraction after every actor-critic step (DreamerV2's target critic, as an
        EMA); None: the online critic (checkpoints from before the option)
    :param buffer_size: real steps kept in the replay buffer, over all envs (SB3's convention)
    :param world_model_kwargs: ``preset`` (``"default"``, ``"paper"``) and overrides of
        :class:`~sb3_latent_safe.common.latent.world_model.WorldModelConfig` (sizes, loss scales, ``learning_rate``)
    :param barrier_coef: ``beta`` of Eq. 12, the weight of ``L_b`` in the actor's loss (> 0; LatentPPO: 0)
    :param eta: margin ``eta`` of Eq. 9
    :param alpha: slope of the linear class-K function of the derivative condition, in (0, 1]
    :param unsafe_threshold: a latent state is labelled unsafe when the cost head's probability exceeds this (the
        calibrated probability, ``LatentWorldModel.cost_probability``: ``cost_pos_weight`` does not move the labels)
    :param barrier_kwargs: ``net_arch`` and ``activation_fn`` of the barrier network
    :param dynamics_coef: weight of :meth:`_dynamics_loss` in the actor's loss (default 0: off, PPO's gradient only).
        The PPO term credits an action only through the noisy advantage of the sample taken; this term gives every
        imagined state the derivative of its imagined return with respect to its action, through the frozen world
        model (DreamerV1/V2 train continuous actors this way). Not in the paper
    :param dynamics_horizon: imagined steps of that return, bootstrapped with the critic
    :param cost_rate_limit: the real cost per step the agent may spend (a Lagrangian constraint, not in the paper);
        None (default): off, the paper's objective. When set, every imagined reward becomes ``r_hat - lambda *
        P(c = 1)`` for the PPO term and its critic, and at the start of every ``train()`` the multiplier moves by
        ``lagrangian_lr * (rate - cost_rate_limit)`` (kept >= 0), ``rate`` the mean real cost per step of the newest
        rollout (the current policy's). The barrier's one-step condition cannot ask for a state that one step of
        braking does not reach; this term prices every unsafe imagined step of the horizon
    :param lagrangian_lr: the multiplier's step per unit of cost rate above the limit (the integral gain)
    :param lagrangian_kp: proportional gain (default 0: plain dual ascent). The imagined cost is then priced at
        ``max(0, lambda + lagrangian_kp * (rate - cost_rate_limit))``: a rise of the cost rate is priced at once,
        not only after the multiplier has integrated it (the PI Lagrangian of Stooke et al., 2020); ``lambda`` itself
        stays the dual-ascent integral
    :param initial_lagrangian: ``lambda`` before the first update (>= 0; default 0; PPOLagrangian's name and meaning)
    :param lagrangian_upper_bound: the most one unit of imagined cost may cost (None, default: no bound; OmniSafe's
        name). Both the integral ``lambda`` and the price stay in ``[0, bound]``: the integral stops growing there
        (anti-windup), so a cost rate that stays above an unreachable limit cannot price driving out of the objective,
        and once the rate falls the price falls with it at once. Not in the paper
    :param failure_cost_to_go: opt-in (default False; only with ``cost_rate_limit``). An imagined step that ends the
        episode with a cost is priced as entering an absorbing state that costs 1 per step from then on: its cost
        becomes ``P(c = 1) * (1 + (1 - cont) * gamma / (1 - gamma))``, ``cont`` the continuation head at the state
        it arrives in. Without it, once the priced reward of driving on falls below zero, a failure ending that
        imagination foresees is a way out of the priced costs (docs/latent_swppo_results.md, "Imagination does
        not see the failure endings coming"). Not in the paper. Caveats: ``P(c) * (1 - cont)`` treats the two heads as
        independent, so a route completion with a cost on its last step is priced as a failure, and the continuation
        head's small baseline ``1 - cont`` on ordinary steps (0.01-0.02) multiplies every cost by 2-3; and the
        multiplier still constrains the real cost rate, where a failure counts once
    :param _init_setup_model: build the networks now (SB3's ``load`` passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"BEVPolicy": BEVPolicy}
    #: whether ``L_b`` reaches the actor; LatentPPO sets it to False
    barrier_to_actor: ClassVar[bool] = True
    #: the TensorBoard run name of ``learn()`` when none is given (as SB3's own algorithms, the class name)
    default_tb_log_name: ClassVar[str] = "LatentSWPPO"
    #: EMA rate of the percentile return scale (DreamerV3: 0.01)
    RETURN_SCALE_RATE: ClassVar[float] = 0.01
    #: checkpoints from before ``policy_update_interval`` existed updated the actor after every world-model update
    absent_attribute_values: ClassVar[dict[str, Any]] = {"policy_update_interval": 1}

    policy: BEVPolicy
    replay_buffer: SequenceReplayBuffer
    imagination_buffer: ImaginationBuffer

    def __init__(
        self,
        policy: str | type[BEVPolicy],
        env: GymEnv | str | None,
        learning_rate: float | Schedule = 1e-4,
        n_steps: int = 100,
        batch_size: int | None = None,
        n_epochs: int = 1,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: None | float | Schedule = None,
        normalize_advantage: bool | None = None,
        ent_coef: float = 0.0,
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
        collect_interval: int = 60,
        sequence_batch_size: int = 16,
        chunk_length: int = 16,
        seed_steps: int = 1000,
        seed_episodes: int = 0,
        replay_recent_fraction: float = 0.0,
        replay_recent_steps: int | None = None,
        exploration_noise: float | None = None,
        buffer_size: int = 100_000,
        world_model_kwargs: dict[str, Any] | None = None,
        advantage_scale: str | None = None,
        policy_update_interval: int = 3,
        slow_critic_rate: float | None = 0.02,
        # Algorithm 1: barrier (Eq. 9, 12)
        barrier_coef: float = 1.0,
        eta: float = 0.1,
        alpha: float = 0.2,
        unsafe_threshold: float = 0.5,
        barrier_kwargs: dict[str, Any] | None = None,
        dynamics_coef: float = 0.0,
        dynamics_horizon: int = 5,
        cost_rate_limit: float | None = None,
        lagrangian_lr: float = 0.2,
        lagrangian_kp: float = 0.0,
        initial_lagrangian: float = 0.0,
        lagrangian_upper_bound: float | None = None,
        failure_cost_to_go: bool = False,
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
        self.replay_recent_fraction = replay_recent_fraction
        self.replay_recent_steps = replay_recent_steps
        self.exploration_noise = exploration_noise
        self.buffer_size = buffer_size
        self.world_model_kwargs = dict(world_model_kwargs or {})
        self.barrier_coef = barrier_coef
        self.eta = eta
        self.alpha = alpha
        self.unsafe_threshold = unsafe_threshold
        self.barrier_kwargs = dict(barrier_kwargs or {})
        self.advantage_scale = advantage_scale
        self.policy_update_interval = policy_update_interval
        self.slow_critic_rate = slow_critic_rate
        self.dynamics_coef = dynamics_coef
        self.dynamics_horizon = dynamics_horizon
        self.cost_rate_limit = cost_rate_limit
        self.lagrangian_lr = lagrangian_lr
        self.lagrangian_kp = lagrangian_kp
        self.initial_lagrangian = initial_lagrangian
        self.lagrangian_upper_bound = lagrangian_upper_bound
        self.failure_cost_to_go = failure_cost_to_go
        #: the Lagrange multiplier on the imagined cost, the dual-ascent integral (stays at its initial value while
        #: ``cost_rate_limit`` is None); saved with the model
        self.lagrange_multiplier = initial_lagrangian
        #: ``lagrangian_kp`` x the last update's (rate - limit); the price is ``max(0, lambda + this)``
        self._lagrange_proportional = 0.0
        if _init_setup_model:
            # A new model gets the bounded distribution and the slow critic unless told otherwise. SB3's load() passes
            # False and restores the saved policy_kwargs: a checkpoint from before these options has neither key, and
            # BEVPolicy's own defaults (clipped Gaussian, no slow critic) rebuild it as it was.
            if "action_dist" not in self.policy_kwargs and "bounded_mean" not in self.policy_kwargs:
                self.policy_kwargs["action_dist"] = "bounded_normal"
            self.policy_kwargs.setdefault("slow_critic", slow_critic_rate is not None)
        # Finished episodes since the replay buffer started (for seed_episodes) and the per-env filter state
        self._finished_episodes = 0
        # DreamerV3's return scale: EMAs of the 5th and 95th percentiles of the imagined lambda-returns
        self._return_percentiles = (0.0, 0.0)
        self._n_world_model_updates = 0
        #: every value the last train() logged (means over its updates), for callbacks and benchmark scripts
        self.train_diagnostics: dict[str, float] = {}
        self._latent: RSSMState | None = None
        self._prev_actions: th.Tensor | None = None
        if _init_setup_model:
            self._setup_model()

    def _check_arguments(self) -> None:
        """Validate the hyperparameters early, with messages that name the argument to change."""
        names = (
            "n_steps",
            "n_epochs",
            "imagination_horizon",
            "collect_interval",
            "sequence_batch_size",
            "policy_update_interval",
            "dynamics_horizon",
        )
        for name in names:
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
            self.batch_size is None or (isinstance(self.batch_size, (int, np.integer)) and self.batch_size >= 2),
            f"batch_size must be an integer >= 2 or None (one minibatch of every imagined step), got {self.batch_size!r}",
        )
        _check(
            isinstance(self.buffer_size, (int, np.integer)) and self.buffer_size >= self.chunk_length,
            f"buffer_size must be an integer >= chunk_length ({self.chunk_length}), got {self.buffer_size!r}",
        )
        _check(
            isinstance(self.replay_recent_fraction, (float, int)) and 0.0 <= self.replay_recent_fraction <= 1.0,
            f"replay_recent_fraction must be a number in [0, 1], got {self.replay_recent_fraction!r}",
        )
        _check(
            self.replay_recent_steps is None
            or (isinstance(self.replay_recent_steps, (int, np.integer)) and self.replay_recent_steps >= 1),
            f"replay_recent_steps must be an integer >= 1 or None (n_steps), got {self.replay_recent_steps!r}",
        )
        _check(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        _check(0.0 <= self.gae_lambda <= 1.0, f"gae_lambda must be in [0, 1], got {self.gae_lambda}")
        _check(
            self.exploration_noise is None or self.exploration_noise >= 0.0,
            f"exploration_noise must be >= 0 or None, got {self.exploration_noise}",
        )
        _check(
            self.advantage_scale is None or self.advantage_scale in ADVANTAGE_SCALES,
            f"advantage_scale must be one of {ADVANTAGE_SCALES}, got {self.advantage_scale!r}",
        )
        if self.normalize_advantage is not None and self.advantage_scale is not None:
            _check(
                self.advantage_scale == ("minibatch" if self.normalize_advantage else "none"),
                f"normalize_advantage={self.normalize_advantage} and advantage_scale={self.advantage_scale!r} say two "
                "different things: give advantage_scale alone (normalize_advantage=True is 'minibatch', False 'none')",
            )
        _check(
            self.slow_critic_rate is None or 0.0 < self.slow_critic_rate <= 1.0,
            f"slow_critic_rate must be in (0, 1] or None (no slow critic), got {self.slow_critic_rate}",
        )
        _check(
            isinstance(self.dynamics_coef, (int, float)) and np.isfinite(self.dynamics_coef) and self.dynamics_coef >= 0.0,
            f"dynamics_coef must be a finite number >= 0 (0: off), got {self.dynamics_coef!r}",
        )
        _check(
            self.cost_rate_limit is None
            or (isinstance(self.cost_rate_limit, (int, float)) and 0.0 <= self.cost_rate_limit < 1.0),
            f"cost_rate_limit must be a cost per step in [0, 1) or None (no Lagrangian), got {self.cost_rate_limit!r}",
        )
        _check(
            isinstance(self.lagrangian_lr, (int, float)) and np.isfinite(self.lagrangian_lr) and self.lagrangian_lr > 0.0,
            f"lagrangian_lr must be a finite number > 0, got {self.lagrangian_lr!r}",
        )
        for name in ("lagrangian_kp", "initial_lagrangian"):
            value = getattr(self, name)
            _check(
                isinstance(value, (int, float)) and np.isfinite(value) and value >= 0.0,
                f"{name} must be a finite number >= 0, got {value!r}",
            )
        bound = self.lagrangian_upper_bound
        _check(
            bound is None
            or (isinstance(bound, (int, float)) and np.isfinite(bound) and bound > 0.0 and bound >= self.initial_lagrangian),
            f"lagrangian_upper_bound must be None (no bound) or a finite number > 0 and >= initial_lagrangian "
            f"({self.initial_lagrangian!r}), got {bound!r}",
        )
        _check(
            isinstance(self.failure_cost_to_go, bool),
            f"failure_cost_to_go must be a bool, got {self.failure_cost_to_go!r}",
        )
        _check(
            not self.failure_cost_to_go or self.cost_rate_limit is not None,
            "failure_cost_to_go prices the imagined cost of the Lagrangian: set cost_rate_limit as well",
        )
        _check(
            not self.failure_cost_to_go or self.gamma < 1.0,
            f"failure_cost_to_go needs gamma < 1 (the absorbing cost's sum gamma / (1 - gamma)), got {self.gamma}",
        )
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
        try:
            WorldModelConfig.resolve(**self.world_model_kwargs)
        except (TypeError, ValueError) as error:
            raise ValueError(f"world_model_kwargs: {error}") from error
        space = getattr(self, "observation_space", None)
        if space is not None:
            _check(
                isinstance(space, spaces.Box) and len(space.shape) == 3 and space.dtype == np.uint8,
                f"{type(self).__name__} needs uint8 image observations (C, H, W); the env gives {space}",
            )
        n_imagined = self.sequence_batch_size * self.chunk_length * self.imagination_horizon
        if self.batch_size is not None and self.batch_size > n_imagined:
            raise ValueError(
                f"batch_size ({self.batch_size}) exceeds the imagined steps per update, sequence_batch_size * chunk_length "
                f"* imagination_horizon = {n_imagined}: lower batch_size"
            )
        elif self.batch_size is not None and n_imagined % self.batch_size:
            warnings.warn(
                f"batch_size ({self.batch_size}) does not divide the {n_imagined} imagined steps per update: the last "
                "minibatch of each epoch is smaller",
                stacklevel=4,
            )

    def _setup_model(self) -> None:
        # Checked here rather than in __init__ so that load() checks the saved hyperparameters too.
        self._check_arguments()
        if self.advantage_scale is None:  # normalize_advantage None: the default; a bool: its older meaning
            self.advantage_scale = "none" if self.normalize_advantage is False else "minibatch"
        # kept in step with advantage_scale (so that a reload checks as consistent): None for the percentile scale
        self.normalize_advantage = {"minibatch": True, "none": False}.get(self.advantage_scale)
        # SB3's load() restores the saved EMAs through JSON, as a list
        self._return_percentiles = (float(self._return_percentiles[0]), float(self._return_percentiles[1]))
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
        if self.exploration_noise is None:
            self.exploration_noise = 0.1 if self.policy.action_dist_name == "clipped_gaussian" else 0.0
        if self.slow_critic_rate is not None and self.policy.slow_critic is None and "slow_critic" not in self.policy_kwargs:
            self.slow_critic_rate = None  # a checkpoint from before the slow critic: the online critic, as it trained
        if self.slow_critic_rate is not None and self.policy.slow_critic is None:
            raise ValueError(
                f"slow_critic_rate={self.slow_critic_rate} needs a policy with a slow critic: pass "
                "policy_kwargs=dict(slow_critic=True), or slow_critic_rate=None"
            )
        #: which loss term moves the actor's location (diagnostics ``action<d>_pull_<term>``); not saved
        terms = ("ppo", "barrier") if self.barrier_to_actor else ("ppo",)
        self._actor_pull = AdamPull(terms + (("dynamics",) if self.dynamics_coef > 0 else ()))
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
        return [*super()._excluded_save_params(), "imagination_buffer", "_latent", "_prev_actions", "_actor_pull"]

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

    def _sample_world_model_batch(self) -> SequenceBatch:
        """``B`` chunks of ``L`` real steps, a ``replay_recent_fraction`` share of them from the newest rows."""
        if not self.replay_recent_fraction:  # the draw of the versions before the option, bit for bit
            return self.replay_buffer.sample(self.sequence_batch_size, self.chunk_length)
        recent = self.n_steps if self.replay_recent_steps is None else self.replay_recent_steps
        return self.replay_buffer.sample(
            self.sequence_batch_size, self.chunk_length, recent_fraction=self.replay_recent_fraction, recent_steps=recent
        )

    def _train_world_model(self, batch: SequenceBatch) -> tuple[dict[str, float], RSSMState]:
        """
        One gradient step of the world model on Eq. 5.

        :param batch: ``B`` chunks of ``L`` real steps
        :return: the world model's metrics and its posterior states ``(B, L)``, detached
        """
        return self.policy.world_model.update(batch, self.policy.world_model_optimizer)

    def _imagine(self, posterior: RSSMState, batch: SequenceBatch) -> dict[str, float]:
        """
        Roll the current policy ``H`` steps through the prior from every posterior state of a world-model batch
        (:func:`~sb3_latent_safe.latent_swppo.imagination.imagine`, whose docstring has the timing diagram), fill
        the imagination buffer, compute GAE and update the return scale.

        :param posterior: posterior states ``(B, L)`` of the world-model batch, detached
        :param batch: that batch (its real rewards and costs give the real outcomes compared in the logs)
        :return: diagnostics: imagined vs real return and cost over the same start states and horizons, the imagined
            cost rate, the return scale and the action statistics (keys as logged, with their prefixes)
        """
        n_chunks, length = posterior.belief.shape[:2]
        assert (n_chunks, length) == (self.sequence_batch_size, self.chunk_length), posterior.belief.shape
        imagined = imagine(self.policy, posterior, self.imagination_horizon, slow_values=self.slow_critic_rate is not None)
        price = self.cost_price if self.cost_rate_limit is not None else 0.0
        if price > 0.0:  # the PPO term and its critic see the priced reward; the logs the model's own
            costs = imagined.costs
            if self.failure_cost_to_go:  # a costly ending costs 1 per step for ever after: no way out by ending
                ending = 1.0 - imagined.continuation[:, 1:]  # of the state each step arrives in: (N, H)
                costs = costs * (1.0 + ending * (self.gamma / (1.0 - self.gamma)))
            self._store(imagined._replace(rewards=imagined.rewards - price * costs))
        else:
            self._store(imagined)
        outcomes = discounted_outcomes(imagined, batch, self.gamma)
        weights = imagined.weights
        low, high = self.action_space.low, self.action_space.high  # type: ignore[attr-defined]
        return {
            "train/imagined_return": outcomes["imagined_return"],
            "train/real_return": outcomes["real_return"],
            "train/return_gap": outcomes["return_gap"],
            "safety/imagined_cost": outcomes["imagined_cost"],
            "safety/real_cost": outcomes["real_cost"],
            "safety/imagined_cost_rate": float((imagined.costs * weights).sum() / weights.sum().clamp(min=1e-8)),
            "diagnostics/return_scale": self._update_return_scale(),
            **{f"diagnostics/{name}": value for name, value in action_statistics(imagined, low, high).items()},
        }

    def _store(self, imagined: Imagined) -> None:
        """Write the imagined steps into the imagination buffer (rows of the module docstring) and compute GAE."""
        self.imagination_buffer.store(
            observations=imagined.features[:, :-1].transpose(0, 1),  # (N, H, F) -> (H, N, F)
            actions=imagined.actions.transpose(0, 1),
            log_probs=imagined.log_probs.T,
            values=imagined.values[:, :-1].T,
            rewards=imagined.rewards.T,
            costs=imagined.costs.T,
            continuation=imagined.continuation[:, 1:].T,
            weights=imagined.weights.T,
        )
        self.imagination_buffer.compute_returns_and_advantage(last_values=imagined.values[:, -1])

    def _update_return_scale(self) -> float:
        """
        DreamerV3's return scale: EMAs (rate ``RETURN_SCALE_RATE``) of the 5th and 95th percentiles of the lambda-
        returns in the imagination buffer; ``S`` is their difference. Updated for every advantage scale, so that
        the logs compare; only ``"percentile"`` divides the advantages by ``max(1, S)``.

        :return: ``S``
        """
        low, high = np.percentile(self.imagination_buffer.returns, (5.0, 95.0))
        rate = self.RETURN_SCALE_RATE
        old_low, old_high = self._return_percentiles
        self._return_percentiles = (old_low + rate * (float(low) - old_low), old_high + rate * (float(high) - old_high))
        return self._return_percentiles[1] - self._return_percentiles[0]

    def _update_lagrange_multiplier(self) -> dict[str, float]:
        """
        Dual ascent on ``cost_rate_limit``: ``lambda <- max(0, lambda + lagrangian_lr * (rate - limit))``, ``rate`` the
        mean real cost per step of the newest rollout (``n_steps`` per env, acted by the policy before this update);
        with ``lagrangian_kp`` > 0 the proportional term ``lagrangian_kp * (rate - limit)`` is kept for
        :attr:`cost_price`.

        :return: ``safety/lagrange_multiplier`` and ``safety/rollout_cost_rate`` (and ``safety/cost_price`` when
            ``lagrangian_kp`` > 0); empty when the Lagrangian is off
        """
        if self.cost_rate_limit is None:
            return {}
        buffer = self.replay_buffer
        length = min(self.n_steps, int(buffer.steps_per_env.min()))
        if length < 1:
            return {}
        rate = float(buffer.costs[newest_rows(buffer, length)].mean())
        error = rate - self.cost_rate_limit
        self.lagrange_multiplier = self._bounded(self.lagrange_multiplier + self.lagrangian_lr * error)
        logs = {"safety/lagrange_multiplier": self.lagrange_multiplier, "safety/rollout_cost_rate": rate}
        if self.lagrangian_kp > 0.0:  # only then: the default's logs (and diagnostics columns) stay as they were
            self._lagrange_proportional = self.lagrangian_kp * error
            logs["safety/cost_price"] = self.cost_price
        return logs

    @property
    def cost_price(self) -> float:
        """What one unit of imagined cost costs in the imagined reward: ``max(0, lambda + lagrangian_kp * (rate -
        limit))`` of the last update (``lambda`` itself with the default ``lagrangian_kp = 0``), at most
        ``lagrangian_upper_bound``."""
        return self._bounded(self.lagrange_multiplier + self._lagrange_proportional)

    def _bounded(self, value: float) -> float:
        """``value`` kept in ``[0, lagrangian_upper_bound]`` (no upper bound when that is None)."""
        value = max(0.0, value)
        return value if self.lagrangian_upper_bound is None else min(self.lagrangian_upper_bound, value)

    def _on_policy_model_error(self) -> dict[str, float]:
        """
        The world model's error where the current policy drives: from the posterior of every step of the newest real
        rollout (``n_steps`` per env, acted by the policy before this update), imagined against real discounted return
        and cost over the same steps. Measured with the RNG state saved and restored, so it never changes training.

        :return: ``diagnostics/onpolicy_*`` keys; empty while the replay buffer holds too few steps
        """
        batch = newest_rollout(self.replay_buffer, min(self.n_steps, self.replay_buffer.buffer_size))
        if batch is None:
            return {}
        world_model = self.policy.world_model
        devices = [self.device.index or 0] if self.device.type == "cuda" else []
        with th.no_grad(), th.random.fork_rng(devices=devices):
            posterior, _ = world_model.rssm.observe(world_model.encode(batch.observations), batch.actions, batch.is_first)
            imagined = imagine(self.policy, posterior, self.imagination_horizon)
            outcomes = discounted_outcomes(imagined, batch, self.gamma)
        return {f"diagnostics/onpolicy_{name}": value for name, value in outcomes.items()}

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

        advantages = self._scaled_advantages(data.advantages)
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

    def _scaled_advantages(self, advantages: th.Tensor) -> th.Tensor:
        """The advantages as the PPO term sees them (``advantage_scale``): per-minibatch normalised, divided by
        ``max(1, S)``, or as they are."""
        if self.advantage_scale == "minibatch" and len(advantages) > 1:
            return (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        if self.advantage_scale == "percentile":
            low, high = self._return_percentiles
            return advantages / max(1.0, high - low)
        return advantages

    def _barrier_loss(self, features: th.Tensor) -> BarrierLoss:
        """
        Eq. 9 on imagined states, with a gradient path to the actor (docs/design.md section 5).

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

    def _dynamics_loss(self, features: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """
        The negative imagined return of ``dynamics_horizon`` steps from each state, differentiable in the actions.

        From each imagined state (detached) the actor takes fresh reparameterised actions, the prior means
        (``img_step(sample=False)``, as the barrier's step) carry the state on with the world-model weights frozen,
        and the return ``sum_j gamma^j w_j r_hat(z_{j+1}) + gamma^n w_n v(z_n)`` (``w_j`` the continuation
        probabilities' product, ``v`` the critic, frozen too) is averaged with the states' continuation weights and
        divided by ``max(1, S)``, DreamerV3's return scale (``S`` is kept for every ``advantage_scale``), so that
        ``dynamics_coef`` weighs it against the PPO term the same way at every return size.

        :param features: latent features of the minibatch's imagined states ``(N, F)``
        :param weights: their continuation weights ``(N,)``
        :return: the loss, with gradients to the actor only (the critic is frozen; callers backpropagate into the
            actor's parameters)
        """
        policy, world_model = self.policy, self.policy.world_model
        critic = nn.ModuleList([policy.mlp_extractor.value_net, policy.value_net])
        state = policy.latent_state(features.detach())
        current = features.detach()
        total = th.zeros(current.shape[0], device=current.device)
        discount = th.ones_like(total)
        with frozen(world_model), frozen(critic):
            for _ in range(self.dynamics_horizon):
                actions = policy.get_distribution(current).get_actions()
                state = world_model.rssm.img_step(state, actions, sample=False)
                current = world_model.features(state)
                total = total + discount * world_model.reward(current)
                discount = discount * self.gamma * world_model.continuation_probability(current)
            total = total + discount * policy.predict_values(current).flatten()
        low, high = self._return_percentiles
        mean_return = (weights * total).sum() / weights.sum().clamp(min=1e-8)
        return -mean_return / max(1.0, high - low)

    def _minibatch_size(self) -> int:
        """``batch_size``, or every imagined step of an update when it is None."""
        return self.batch_size or self.sequence_batch_size * self.chunk_length * self.imagination_horizon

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
        actor_critic_params = self.policy.actor_critic_parameters()
        actor_params = self.policy.actor_parameters()
        barrier_params = list(self.policy.barrier.parameters())
        self.policy.optimizer.zero_grad(set_to_none=True)
        self.policy.barrier_optimizer.zero_grad(set_to_none=True)
        # The barrier learns from L_b alone; the actor-critic from the PPO loss and barrier_coef * L_b, whose gradients
        # on the actor are measured apart (two backward passes accumulating into the same .grad).
        barrier.total.backward(inputs=barrier_params, retain_graph=self.barrier_to_actor)
        loss.backward(inputs=actor_critic_params)
        ppo_grads = [p.grad.clone() if p.grad is not None else th.zeros_like(p) for p in actor_params]
        logs["diagnostics/actor_grad_norm_ppo"].append(float(th.linalg.vector_norm(th.stack([g.norm() for g in ppo_grads]))))
        actor_loss = loss
        term_grads = {"ppo": ppo_grads}  # each term's gradient on the actor, before clipping
        so_far = ppo_grads  # the actor's accumulated .grad before the next term

        def add_term(name: str, term: th.Tensor) -> None:
            nonlocal so_far
            term.backward(inputs=actor_params)
            now = [th.zeros_like(g) if p.grad is None else p.grad.clone() for p, g in zip(actor_params, so_far, strict=True)]
            term_grads[name] = [n - g for n, g in zip(now, so_far, strict=True)]
            so_far = now
            norm = th.linalg.vector_norm(th.stack([g.norm() for g in term_grads[name]]))
            logs[f"diagnostics/actor_grad_norm_{name}"].append(float(norm))

        if self.barrier_to_actor:
            add_term("barrier", self.barrier_coef * barrier.total)
            actor_loss = loss + self.barrier_coef * barrier.total
        if self.dynamics_coef > 0:
            dynamics = self._dynamics_loss(data.observations, data.weights)
            add_term("dynamics", self.dynamics_coef * dynamics)
            actor_loss = actor_loss + self.dynamics_coef * dynamics
            logs["train/dynamics_loss"].append(dynamics.item())
        pull = AdamPull.supported(self.policy.optimizer)
        if pull:  # the location's Jacobian at the weights before the step (a graph of its own: no .grad touched)
            locations = location(self.policy.get_distribution(data.observations)).mean(0)
            jacobians = AdamPull.location_jacobians(locations, actor_params)
        total_norm = float(nn.utils.clip_grad_norm_(actor_critic_params, self.max_grad_norm))
        nn.utils.clip_grad_norm_(barrier_params, self.max_grad_norm)
        self.policy.optimizer.step()
        self.policy.barrier_optimizer.step()
        if pull:
            clip_factor = min(1.0, self.max_grad_norm / (total_norm + 1e-6))  # as clip_grad_norm_ scaled the grads
            pulls = self._actor_pull.step(self.policy.optimizer, actor_params, term_grads, clip_factor, jacobians)
            with th.no_grad():
                moved = location(self.policy.get_distribution(data.observations)).mean(0) - locations.detach()
            for d in range(len(moved)):
                logs[f"diagnostics/action{d}_loc_step"].append(float(moved[d]))
                for term, values in pulls.items():
                    logs[f"diagnostics/action{d}_pull_{term}"].append(values[d])
        if self.slow_critic_rate is not None:
            self.policy.update_slow_critic(self.slow_critic_rate)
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
        """``collect_interval`` world-model updates, with imagination, actor-critic and barrier updates (module docstring)."""
        if not self._ready_to_train():
            return
        logs: dict[str, list[float]] = defaultdict(list)
        for name, value in self._on_policy_model_error().items():  # before any update: the policy that acted
            logs[name].append(value)
        for name, value in self._update_lagrange_multiplier().items():
            logs[name].append(value)
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.policy.optimizer, self.policy.barrier_optimizer])
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf = None if self.clip_range_vf is None else self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        for _ in range(self.collect_interval):
            batch = self._sample_world_model_batch()
            wm_metrics, posterior = self._train_world_model(batch)
            self._n_world_model_updates += 1
            for name, value in wm_metrics.items():
                logs[f"world_model/{name}"].append(value)
            if self._n_world_model_updates % self.policy_update_interval:
                continue
            for name, value in self._imagine(posterior, batch).items():
                logs[name].append(value)
            buffer = self.imagination_buffer
            logs["train/explained_variance"].append(
                float(explained_variance(buffer.values.flatten(), buffer.returns.flatten()))
            )
            continue_training = True
            for _epoch in range(self.n_epochs):
                for data in buffer.get(self._minibatch_size()):
                    continue_training = self._policy_step(data, clip_range, clip_range_vf, logs)
                    if not continue_training:
                        break
                self._n_updates += 1
                if not continue_training:
                    break
        diagnostics = {
            name: float(np.nanmean(values)) if not np.all(np.isnan(values)) else float("nan") for name, values in logs.items()
        }
        stds = [
            value for name, value in diagnostics.items() if name.startswith("diagnostics/action") and name.endswith("_std")
        ]
        if stds:  # the policy's std, averaged over the action dimensions (and, for the bounded ones, the states)
            diagnostics["train/std"] = float(np.mean(stds))
        diagnostics["train/clip_range"] = float(clip_range)
        if clip_range_vf is not None:
            diagnostics["train/clip_range_vf"] = float(clip_range_vf)
        for name, value in diagnostics.items():
            self.logger.record(name, value)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.train_diagnostics = diagnostics

    def learn(
        self: SelfLatentSWPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfLatentSWPPO:
        """PPO's ``learn``; ``tb_log_name=None`` names the TensorBoard run :attr:`default_tb_log_name`."""
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=self.default_tb_log_name if tb_log_name is None else tb_log_name,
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
                f"replay buffer at {path} holds (frame shape, action size, n_envs) = {found}, but this model needs {expected}"
            )
        self.replay_buffer = buffer


class LatentPPO(LatentSWPPO):
    """
    The paper's Latent PPO ablation: :class:`LatentSWPPO` with the barrier off. The barrier network is still
    trained on Eq. 9 (as a probe, so its ``safety/`` logs compare with LatentSWPPO's), from detached actions:
    ``L_b`` never reaches the actor. Takes LatentSWPPO's arguments; ``barrier_coef`` must stay 0.
    """

    barrier_to_actor: ClassVar[bool] = False
    default_tb_log_name: ClassVar[str] = "LatentPPO"

    def __init__(
        self, policy: str | type[BEVPolicy], env: GymEnv | str | None, *args: Any, barrier_coef: float = 0.0, **kwargs: Any
    ):
        super().__init__(policy, env, *args, barrier_coef=barrier_coef, **kwargs)
