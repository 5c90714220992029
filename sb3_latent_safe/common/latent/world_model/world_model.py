"""
The latent world model: encoder, RSSM, decoder and the reward, cost and continuation heads, with the loss of Eq. 5.

Build it from a preset and overrides, as an algorithm's ``world_model_kwargs`` would::

    model = LatentWorldModel(env.observation_space, env.action_space, preset="default", device="auto")
    model = LatentWorldModel(obs_space, act_space, **dict(preset="paper", belief_size=300))
    optimizer = model.make_optimizer()
    batch = replay_buffer.sample(16, 32)
    metrics, posterior = model.update(batch, optimizer)   # one gradient step; posterior (B, L) detached
"""

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import get_device
from torch import nn

from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.latent.world_model.losses import (
    RECON_LOSSES,
    REWARD_TRANSFORMS,
    bernoulli_loss,
    bernoulli_targets,
    gaussian_entropy,
    masked_mean,
    reconstruction_loss,
    symexp,
    symlog,
)
from sb3_latent_safe.common.latent.world_model.memory import retain_freed_memory
from sb3_latent_safe.common.latent.world_model.networks import (
    ACTIVATIONS,
    INPLACE_ACTIVATIONS,
    ConvDecoder,
    ConvEncoder,
    mlp,
)
from sb3_latent_safe.common.latent.world_model.rssm import RSSM, RSSMState

__all__ = ["LOSS_TERMS", "PRESETS", "LatentWorldModel", "WorldModelConfig", "WorldModelLoss"]

LOSS_TERMS = ("kl", "recon", "reward", "cost", "cont")


def _default_scales() -> dict[str, float]:
    # Unit weights, as Eq. 5. Weighting reward and cost x10 (with free nats 3 and lr 1e-3) trained the cost head
    # faster in benchmarks/world_model.py, but then the LaneKeep learning test and the barrier-separation test of
    # tests/test_latent_swppo.py failed; the RL-validated settings stay the default.
    return {name: 1.0 for name in LOSS_TERMS}


@dataclass(frozen=True)
class WorldModelConfig:
    """
    Sizes and loss settings of :class:`LatentWorldModel`. Start from a preset with :meth:`from_preset`.

    :param encoder_channels: conv channels of the encoder, each layer stride 2 (the decoder mirrors them)
    :param kernel_size: kernel of the (transposed) convolutions
    :param embed_dim: linear layer after the convs (paper: 1024); ``None`` uses the flattened conv output
    :param belief_size: GRU belief ``h`` (paper: 200)
    :param state_size: Gaussian stochastic state ``s`` (paper: 30)
    :param rssm_hidden_size: dense layers around the GRU (paper: 256)
    :param head_hidden_size: units per hidden layer of the reward, cost and continuation heads (paper: 128)
    :param head_layers: hidden layers per head (paper: 3)
    :param activation: ``"elu"``, ``"relu"``, ``"silu"`` or ``"tanh"``
    :param layer_norm: LayerNorm before the activation of every hidden dense layer (RSSM and heads), as in
        DreamerV2/V3; much faster early learning of the heads through the latent (not in the paper)
    :param min_std: floor of the stochastic state's std
    :param free_nats: per-step floor of each KL term (no gradient below it)
    :param kl_balance: weight of ``KL(sg(post) || prior)`` (trains the prior) against ``KL(post || sg(prior))``
    :param recon_loss: ``"balanced_bce"`` (per-channel foreground-balanced BCE, keeps small cars), ``"bce"`` or ``"mse"``
    :param foreground_share: in ``"balanced_bce"``, the share of a channel's weight on its foreground pixels
    :param reward_transform: ``"identity"`` (the paper's MSE on the reward) or ``"symlog"`` (the head regresses
        ``symlog(r)``, the model's reward is its ``symexp``: a rare large reward no longer dominates the loss; see
        :mod:`~sb3_latent_safe.common.latent.world_model.losses`)
    :param cost_pos_weight: weight of the ``cost = 1`` term of the cost head's BCE (costs are rare)
    :param loss_scales: weight of each term in the total: keys ``kl``, ``recon``, ``reward``, ``cost``, ``cont``
        (missing keys keep 1.0)
    :param learning_rate: Adam learning rate of :meth:`LatentWorldModel.make_optimizer`
    :param adam_eps: Adam epsilon
    :param max_grad_norm: gradient-norm clip of :meth:`LatentWorldModel.update`
    :param inplace_activations: opt-in speed flag (default off): the activations of the encoder and decoder
        (after each convolution and after their linear layers) run in place, ``"elu"`` and ``"relu"`` only. That
        saves a full-size output per layer, and for ELU the backward computes the derivative from the output
        (``y + 1`` where ``x <= 0``) instead of ``exp(x)``: the same function, with float32 rounding differences
        (ReLU's gradients stay exact). ``benchmarks/results/world_model_speed.md`` measures it
    :param overshooting_steps: opt-in (default 0: off, the loss bit-identical to before). With ``K`` > 0 the reward,
        cost and continuation heads are also trained on open-loop prior states: from every posterior state of a
        chunk the prior steps ``k = 1 .. K`` along the recorded actions, and the heads at each step answer for the
        real row ``t + k`` (windows that cross an episode start or the chunk's end are left out). Imagination reads
        the heads on prior states only; trained on posterior states alone they missed most failure endings one to
        five steps ahead (``benchmarks/open_loop_endings.py``). The same unroll-and-predict as MuZero's and
        TD-MPC's (both ``K = 5``), here for the heads beside the usual filtering loss; not in the paper
    :param overshooting_scale: weight of those head losses (each also weighted by its ``loss_scales`` entry), averaged
        over the valid windows and steps
    :param retain_freed_memory: on (the default), the first :meth:`LatentWorldModel.update` raises glibc's mmap and
        trim thresholds for the whole process (:func:`~sb3_latent_safe.common.latent.world_model.memory.retain_freed_memory`),
        so that the activation buffers freed after an update are reused instead of being faulted in again; the same
        results bit for bit and the same peak memory (measured), but the process keeps its peak memory between updates.
        A no-op off Linux/glibc and where ``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_`` is set;
        ``False`` leaves malloc alone (once set, the thresholds stay for the process)
    """

    encoder_channels: tuple[int, ...] = (8, 16, 32, 64)
    kernel_size: int = 3
    embed_dim: int | None = None
    belief_size: int = 200
    state_size: int = 30
    rssm_hidden_size: int = 200
    head_hidden_size: int = 128
    head_layers: int = 3
    activation: str = "elu"
    layer_norm: bool = True
    min_std: float = 0.1
    free_nats: float = 1.0
    kl_balance: float = 0.8
    recon_loss: str = "balanced_bce"
    foreground_share: float = 0.5
    cost_pos_weight: float = 1.0
    reward_transform: str = "identity"
    loss_scales: dict[str, float] = field(default_factory=_default_scales)
    learning_rate: float = 6e-4
    adam_eps: float = 1e-5
    max_grad_norm: float = 100.0
    inplace_activations: bool = False
    overshooting_steps: int = 0
    overshooting_scale: float = 1.0
    retain_freed_memory: bool = True

    def __post_init__(self) -> None:
        # YAML gives lists; a frozen dataclass needs object.__setattr__ to normalise them
        object.__setattr__(self, "encoder_channels", tuple(int(c) for c in self.encoder_channels))
        unknown = set(self.loss_scales) - set(LOSS_TERMS)
        if unknown:
            raise ValueError(f"loss_scales has unknown keys {sorted(unknown)}; valid keys are {list(LOSS_TERMS)}")
        object.__setattr__(self, "loss_scales", {**_default_scales(), **self.loss_scales})
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {list(ACTIVATIONS)}, got {self.activation!r}")
        if self.recon_loss not in RECON_LOSSES:
            raise ValueError(f"recon_loss must be one of {RECON_LOSSES}, got {self.recon_loss!r}")
        if not 0.0 < self.foreground_share < 1.0:
            raise ValueError(f"foreground_share must be in (0, 1), got {self.foreground_share}")
        if not 0.0 <= self.kl_balance <= 1.0:
            raise ValueError(f"kl_balance must be in [0, 1], got {self.kl_balance}")
        if not self.encoder_channels:
            raise ValueError("encoder_channels must hold at least one layer")
        if self.kernel_size not in (3, 4, 5):
            raise ValueError(f"kernel_size must be 3, 4 or 5, got {self.kernel_size}")
        if self.reward_transform not in REWARD_TRANSFORMS:
            raise ValueError(f"reward_transform must be one of {REWARD_TRANSFORMS}, got {self.reward_transform!r}")
        if self.cost_pos_weight <= 0:
            raise ValueError(f"cost_pos_weight must be > 0, got {self.cost_pos_weight}")
        for name in ("inplace_activations", "retain_freed_memory"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be a bool, got {getattr(self, name)!r}")
        steps = self.overshooting_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            raise ValueError(f"overshooting_steps must be an int >= 0 (0: off), got {steps!r}")
        scale = self.overshooting_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"overshooting_scale must be a finite number > 0, got {self.overshooting_scale!r}")
        if self.inplace_activations and self.activation not in INPLACE_ACTIVATIONS:
            raise ValueError(f"inplace_activations needs activation in {list(INPLACE_ACTIVATIONS)}, got {self.activation!r}")

    @classmethod
    def from_preset(cls, preset: str = "default", **overrides: Any) -> "WorldModelConfig":
        """
        :param preset: a key of :data:`PRESETS`
        :param overrides: any field of this class
        :return: the preset's config with ``overrides`` applied
        """
        if preset not in PRESETS:
            raise ValueError(f"unknown world-model preset {preset!r}; choose one of {list(PRESETS)}")
        cls._check_names(overrides)
        return cls(**{**PRESETS[preset], **overrides})

    @classmethod
    def resolve(cls, preset: "str | WorldModelConfig" = "default", **overrides: Any) -> "WorldModelConfig":
        """
        The one resolver of a world-model ``preset`` argument: :class:`LatentWorldModel` builds its config with it, and
        the latent algorithms check their ``world_model_kwargs`` with it.

        :param preset: a key of :data:`PRESETS`, or a :class:`WorldModelConfig` to start from
        :param overrides: any field of this class
        :return: the preset's config (or a copy of the given one) with ``overrides`` applied
        """
        if isinstance(preset, WorldModelConfig):
            cls._check_names(overrides)
            return dataclasses.replace(preset, **overrides)
        return cls.from_preset(preset, **overrides)

    @classmethod
    def _check_names(cls, overrides: dict[str, Any]) -> None:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(overrides) - names
        if unknown:
            raise TypeError(f"unknown world-model arguments {sorted(unknown)}; valid ones are {sorted(names)}")


#: ``paper``: the sizes of section 5.2 (ReLU, no LayerNorm). ``default`` (the field defaults above): 4x narrower convs
#: (8-16-32-64) without the 1024 linear, and LayerNorm, sized for a 2-core CPU; belief, state and heads as the paper.
#: Loss settings (free nats, scales, learning rate) are shared. ``benchmarks/results/world_model.txt`` times both.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": dict(
        encoder_channels=(32, 64, 128, 256),
        kernel_size=3,
        embed_dim=1024,
        belief_size=200,
        state_size=30,
        rssm_hidden_size=256,
        head_hidden_size=128,
        head_layers=3,
        activation="relu",
        layer_norm=False,
    ),
}


class WorldModelLoss(NamedTuple):
    """
    :param total: the scalar to minimise, ``sum(loss_scales[k] * terms[k])``
    :param terms: unscaled loss terms (scalars with gradients), keys :data:`LOSS_TERMS`
    :param metrics: diagnostics as floats
    :param posterior: posterior states of the batch, leading shape ``(B, L)`` (with gradients)
    """

    total: th.Tensor
    terms: dict[str, th.Tensor]
    metrics: dict[str, float]
    posterior: RSSMState


class LatentWorldModel(nn.Module):
    """
    RSSM world model on channel-first ``uint8`` frames (paper section 4.2, Eq. 5).

    :param observation_space: ``Box`` of frames ``(C, H, W)``, ``uint8``; ``H`` and ``W`` multiples of
        ``2 ** len(encoder_channels)`` (32, 64 and 128 work with the presets)
    :param action_space: ``Box`` of actions ``(A,)``; its bounds clip the actions fed to the dynamics
    :param preset: ``"default"``, ``"paper"`` or a :class:`WorldModelConfig`
    :param device: ``"auto"``, ``"cpu"``, ``"cuda"``, ...
    :param overrides: fields of :class:`WorldModelConfig` that replace the preset's
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        preset: str | WorldModelConfig = "default",
        device: th.device | str = "auto",
        **overrides: Any,
    ):
        super().__init__()
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
            raise ValueError(f"observation_space must be a Box of channel-first frames (C, H, W), got {observation_space}")
        if observation_space.dtype != np.uint8:
            raise TypeError(f"observation_space must have dtype uint8, got {observation_space.dtype}")
        if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
            raise ValueError(f"action_space must be a 1-D Box, got {action_space}")
        config = WorldModelConfig.resolve(preset, **overrides)
        self.config = config
        self.observation_space = observation_space
        self.action_space = action_space
        self.obs_shape: tuple[int, int, int] = tuple(observation_space.shape)  # type: ignore[assignment]
        channels, height, width = self.obs_shape
        action_dim = int(action_space.shape[0])
        activation = ACTIVATIONS[config.activation]

        inplace = config.inplace_activations
        self.encoder = ConvEncoder(
            channels, height, width, config.encoder_channels, config.kernel_size, config.embed_dim, activation, inplace
        )
        self.rssm = RSSM(
            action_dim,
            self.encoder.embed_dim,
            belief_size=config.belief_size,
            state_size=config.state_size,
            hidden_size=config.rssm_hidden_size,
            activation=activation,
            min_std=config.min_std,
            action_low=th.as_tensor(action_space.low, dtype=th.float32),
            action_high=th.as_tensor(action_space.high, dtype=th.float32),
            layer_norm=config.layer_norm,
        )
        feature_dim = self.rssm.feature_dim
        self.decoder = ConvDecoder(
            feature_dim, channels, height, width, config.encoder_channels, config.kernel_size, activation, inplace
        )

        def head() -> nn.Sequential:
            return mlp(feature_dim, 1, config.head_hidden_size, config.head_layers, activation, config.layer_norm)

        self.reward_head = head()
        self.cost_head = head()
        self.cont_head = head()
        self.to(get_device(device))

    @property
    def device(self) -> th.device:
        """Device of the parameters."""
        return self.rssm.action_low.device

    @property
    def feature_dim(self) -> int:
        """Size of the latent features ``[belief, state]``."""
        return self.rssm.feature_dim

    # ----- encoding and heads -------------------------------------------------------------------------------------

    def encode(self, obs: th.Tensor) -> th.Tensor:
        """
        :param obs: frames ``(..., C, H, W)``, ``uint8`` (as stored; scaled to [-0.5, 0.5] here)
        :return: embeddings ``(..., E)``
        """
        if obs.dtype != th.uint8:
            raise TypeError(f"obs must be uint8 frames (..., C, H, W), got dtype {obs.dtype}")
        if tuple(obs.shape[-3:]) != self.obs_shape:
            raise ValueError(f"obs must have shape (..., {', '.join(map(str, self.obs_shape))}), got {tuple(obs.shape)}")
        lead = obs.shape[:-3]
        return self._encode_frames(obs.reshape(-1, *self.obs_shape)).reshape(*lead, -1)

    def _encode_frames(self, frames: th.Tensor) -> th.Tensor:
        """
        :param frames: ``(N, C, H, W)`` ``uint8``, any memory layout
        :return: embeddings ``(N, E)``
        """
        # Permute the uint8 frames to the encoder's channels-last layout before the float conversion: the same values
        # as converting first, at a quarter of the bytes moved, and the encoder's own layout change becomes a no-op.
        frames = frames.contiguous(memory_format=th.channels_last)
        return self._encode_scaled(bernoulli_targets(frames))

    def _encode_scaled(self, scaled: th.Tensor) -> th.Tensor:
        """:param scaled: ``frames / 255`` (:func:`bernoulli_targets`), ``(N, C, H, W)``, kept unchanged"""
        return self.encoder(scaled.sub(0.5))  # the encoder's input is frames / 255 - 0.5

    def decode(self, features: th.Tensor) -> th.Tensor:
        """
        :param features: ``(..., F)``
        :return: per-pixel logits ``(..., C, H, W)``; ``255 * sigmoid(logits)`` is the reconstructed frame
        """
        lead = features.shape[:-1]
        return self.decoder(features.reshape(-1, features.shape[-1])).reshape(*lead, *self.obs_shape)

    def features(self, state: RSSMState) -> th.Tensor:
        """:return: ``[belief, stoch]`` of ``state`` (see :meth:`RSSM.features`)"""
        return self.rssm.features(state)

    def reward(self, features: th.Tensor) -> th.Tensor:
        """:return: predicted reward ``r_t`` received on arriving at the latent state, ``(...)``"""
        raw = self.reward_head(features).squeeze(-1)
        return symexp(raw) if self.config.reward_transform == "symlog" else raw

    def cost_logits(self, features: th.Tensor) -> th.Tensor:
        """:return: logits of ``P(c_t = 1)``, ``(...)``"""
        return self.cost_head(features).squeeze(-1)

    def cost_probability(self, features: th.Tensor, calibrated: bool = True) -> th.Tensor:
        """
        :param calibrated: undo ``cost_pos_weight``: a BCE whose positive term weighs ``w`` learns odds ``w`` times the
            true ones, so the head's logit minus ``log(w)`` is the logit of ``P(c_t = 1)``. ``False`` gives the head's
            own sigmoid, which is what this method returned before (the barrier's unsafe labels then marked
            most states unsafe at ``w = 10``: docs/latent_swppo_results.md). With ``w = 1`` both are the same.
        :return: ``P(c_t = 1)``, ``(...)``
        """
        logits = self.cost_logits(features)
        if calibrated and self.config.cost_pos_weight != 1.0:
            logits = logits - math.log(self.config.cost_pos_weight)
        return th.sigmoid(logits)

    def cont_logits(self, features: th.Tensor) -> th.Tensor:
        """:return: logits of ``P(cont_t = 1)`` with ``cont = 1 - is_terminal``, ``(...)``"""
        return self.cont_head(features).squeeze(-1)

    def continuation_probability(self, features: th.Tensor) -> th.Tensor:
        """:return: ``P(the episode goes on after this state)``, ``(...)``"""
        return th.sigmoid(self.cont_logits(features))

    # ----- loss and training --------------------------------------------------------------------------------------

    def compute_loss(self, batch: SequenceBatch) -> WorldModelLoss:
        """
        Eq. 5 on a batch of chunks (see :mod:`sb3_latent_safe.common.latent.world_model.losses` for each term). The reward
        and cost terms skip ``is_first`` rows, whose reward and cost are placeholders (zeros).

        :param batch: ``(B, L, ...)`` tensors on :attr:`device`
        :return: total, terms, metrics and the posterior states
        """
        cfg = self.config
        obs, actions, rewards, costs, is_first, is_terminal = batch
        batch_size, length = obs.shape[:2]
        for name, value in zip(SequenceBatch._fields[1:], batch[1:], strict=True):
            assert value.shape[:2] == (batch_size, length), f"{name} has shape {tuple(value.shape)}, expected (B, L) first"

        # (B*L, C, H, W) uint8 in the conv stacks' channels-last layout, shared by the encoder and the reconstruction
        # loss (whose elementwise passes over the decoder's channels-last logits then run on matching layouts)
        frames = obs.flatten(0, 1).contiguous(memory_format=th.channels_last)
        scaled = bernoulli_targets(frames)  # frames / 255: the encoder's input (minus 0.5) and the BCE targets
        embed = self._encode_scaled(scaled).reshape(batch_size, length, -1)  # (B, L, E)
        post, prior = self.rssm.observe(embed, actions, is_first)
        feat = self.features(post)  # (B, L, F)
        kl_loss, kl_value = self.rssm.kl_loss(post, prior, cfg.free_nats, cfg.kl_balance)

        logits = self.decode(feat)  # (B, L, C, H, W)
        recon_loss = reconstruction_loss(
            logits.flatten(0, 1), frames, cfg.recon_loss, cfg.foreground_share, targets=scaled.to(logits.dtype)
        )

        valid = ~is_first
        reward_raw = self.reward_head(feat).squeeze(-1)
        if cfg.reward_transform == "symlog":
            reward_loss = masked_mean((reward_raw - symlog(rewards)).pow(2), valid)
            reward_pred = symexp(reward_raw)
        else:
            reward_loss = masked_mean((reward_raw - rewards).pow(2), valid)
            reward_pred = reward_raw
        cost_logit = self.cost_logits(feat)
        cost_loss = masked_mean(bernoulli_loss(cost_logit, costs, cfg.cost_pos_weight), valid)
        cont_target = 1.0 - is_terminal.float()
        cont_logit = self.cont_logits(feat)
        cont_loss = bernoulli_loss(cont_logit, cont_target).mean()

        terms = {"kl": kl_loss, "recon": recon_loss.mean(), "reward": reward_loss, "cost": cost_loss, "cont": cont_loss}
        assert terms.keys() == cfg.loss_scales.keys(), (terms.keys(), cfg.loss_scales.keys())
        total = sum(cfg.loss_scales[name] * term for name, term in terms.items())
        overshoot: dict[str, th.Tensor] = {}
        if cfg.overshooting_steps > 0:
            overshoot = self.overshooting_losses(post, actions, rewards, costs, is_first, is_terminal)
            total = total + cfg.overshooting_scale * sum(cfg.loss_scales[name] * overshoot[name] for name in overshoot)

        with th.no_grad():
            # the calibrated probability, as cost_probability gives it (the same when cost_pos_weight is 1)
            shift = math.log(cfg.cost_pos_weight) if cfg.cost_pos_weight != 1.0 else 0.0
            cost_prob = th.sigmoid(cost_logit - shift) if shift else th.sigmoid(cost_logit)
            diagnostics = {
                "kl": kl_value.mean(),
                "prior_entropy": gaussian_entropy(prior.std).mean(),
                "post_entropy": gaussian_entropy(post.std).mean(),
                # on the first chunk only: a full-batch pass over the frames costs about 5% of an update on a CPU
                "recon_mse": (th.sigmoid(logits[0]) - obs[0].float() / 255.0).pow(2).mean(),
                "reward_mae": masked_mean((reward_pred - rewards).abs(), valid),
                "cost_rate": masked_mean(costs, valid),
                "cost_pred_rate": masked_mean(cost_prob, valid),
                "cost_accuracy": masked_mean(((cost_prob > 0.5).float() == (costs > 0.5).float()).float(), valid),
                "cont_accuracy": ((cont_logit > 0).float() == cont_target).float().mean(),
            }
            diagnostics |= {f"{name}_loss": term.detach() for name, term in terms.items()}
            diagnostics |= {f"overshoot_{name}_loss": term.detach() for name, term in overshoot.items()}
            values = th.stack(list(diagnostics.values())).tolist()  # one device sync for all metrics
        metrics = dict(zip(diagnostics, values, strict=True))
        return WorldModelLoss(total, terms, metrics, post)

    def overshooting_losses(
        self,
        post: RSSMState,
        actions: th.Tensor,
        rewards: th.Tensor,
        costs: th.Tensor,
        is_first: th.Tensor,
        is_terminal: th.Tensor,
        sample: bool = True,
    ) -> dict[str, th.Tensor]:
        """
        The heads' losses on open-loop prior states (``overshooting_steps``): from the posterior at every row ``t``,
        ``k = 1 .. K`` prior steps (sampled, as imagination samples) along the recorded actions ``a_t .. a_{t+k-1}``
        (rows ``t + 1 .. t + k``), each scored against row ``t + k``'s reward, cost and continuation. A window is
        valid while ``t + k`` is inside the chunk and no row in ``t + 1 .. t + k`` starts an episode. Gradients reach
        the heads, the prior and (through the start states) the filter.

        :param post: posterior states ``(B, L)``
        :param sample: sample the prior states (imagination does) or take their means
        :return: ``reward``, ``cost`` and ``cont`` losses, each the mean over the valid (window, step) pairs
        """
        cfg = self.config
        batch_size, length = rewards.shape
        steps = min(cfg.overshooting_steps, length - 1)
        state = post.map(lambda x: x.flatten(0, 1))  # (B*L, D): start row t = index % L
        start_row = th.arange(length, device=rewards.device).repeat(batch_size)
        chunk = th.arange(batch_size, device=rewards.device).repeat_interleave(length)
        valid = th.ones(batch_size * length, dtype=th.bool, device=rewards.device)
        cont_target = 1.0 - is_terminal.float()
        sums = {name: rewards.new_zeros(()) for name in ("reward", "cost", "cont")}
        count = rewards.new_zeros(())
        for k in range(1, steps + 1):
            row = (start_row + k).clamp(max=length - 1)
            valid = valid & (start_row + k < length) & ~is_first[chunk, row]
            state = self.rssm.img_step(state, actions[chunk, row], sample=sample)
            feat = self.features(state)
            weight = valid.float()
            reward_raw = self.reward_head(feat).squeeze(-1)
            target = symlog(rewards[chunk, row]) if cfg.reward_transform == "symlog" else rewards[chunk, row]
            sums["reward"] = sums["reward"] + ((reward_raw - target).pow(2) * weight).sum()
            cost_loss = bernoulli_loss(self.cost_logits(feat), costs[chunk, row], cfg.cost_pos_weight)
            sums["cost"] = sums["cost"] + (cost_loss * weight).sum()
            cont_loss = bernoulli_loss(self.cont_logits(feat), cont_target[chunk, row], 1.0)
            sums["cont"] = sums["cont"] + (cont_loss * weight).sum()
            count = count + weight.sum()
        return {name: value / count.clamp(min=1.0) for name, value in sums.items()}

    def loss(self, batch: SequenceBatch) -> tuple[th.Tensor, dict[str, th.Tensor], dict[str, float]]:
        """
        :param batch: ``(B, L, ...)`` tensors on :attr:`device`
        :return: ``(total, terms, metrics)`` of :meth:`compute_loss`
        """
        total, terms, metrics, _ = self.compute_loss(batch)
        return total, terms, metrics

    def make_optimizer(self, learning_rate: float | None = None, **adam_kwargs: Any) -> th.optim.Adam:
        """
        :param learning_rate: Adam learning rate; ``config.learning_rate`` if ``None``
        :param adam_kwargs: more keyword arguments of ``th.optim.Adam`` (``eps`` defaults to ``config.adam_eps``)
        :return: an Adam optimizer over every parameter of the model
        """
        lr = self.config.learning_rate if learning_rate is None else learning_rate
        return th.optim.Adam(self.parameters(), lr=lr, **{"eps": self.config.adam_eps, **adam_kwargs})

    def update(
        self, batch: SequenceBatch, optimizer: th.optim.Optimizer, max_grad_norm: float | None = None
    ) -> tuple[dict[str, float], RSSMState]:
        """
        One gradient step on Eq. 5.

        :param batch: ``(B, L, ...)`` tensors on :attr:`device`
        :param optimizer: e.g. from :meth:`make_optimizer`
        :param max_grad_norm: gradient-norm clip; ``config.max_grad_norm`` if ``None``
        :return: the metrics (with ``grad_norm``) and the detached posterior states ``(B, L)``, the start states of
            imagination
        """
        if self.config.retain_freed_memory:
            retain_freed_memory()
        self.train()
        total, _, metrics, post = self.compute_loss(batch)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        clip = self.config.max_grad_norm if max_grad_norm is None else max_grad_norm
        metrics["grad_norm"] = float(nn.utils.clip_grad_norm_(self.parameters(), clip))
        optimizer.step()
        return metrics, post.detach()

    def extra_repr(self) -> str:
        return f"obs_shape={self.obs_shape}, config={self.config}"
