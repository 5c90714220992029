"""
Loss terms of the latent world model (paper Eq. 5), as pure functions of tensors.

Eq. 5 is ``sum_t KL + MSE(r_hat, r) + MSE(kappa_hat, kappa) + MSE(o_hat, o)``. Where we differ, and why:

- **KL** (:func:`kl_balance_loss`): KL balancing (DreamerV2) splits ``KL(post || prior)`` into a term that
  trains the prior, ``KL(sg(post) || prior)``, weighted ``balance``, and one that trains the posterior,
  ``KL(post || sg(prior))``, weighted ``1 - balance``; each is clipped from below at ``free_nats`` per step
  (DreamerV3), so a step whose KL is already under the free nats passes no gradient. ``balance = 0.5`` and
  ``free_nats = 0`` give the plain KL of Eq. 5.
- **Cost** (:func:`bernoulli_loss`): the cost is a label in {0, 1}, so the head outputs Bernoulli logits trained by
  binary cross-entropy, with a positive-class weight because costs are rare (the paper writes an MSE).
- **Reward** (``reward_transform``): the paper's MSE by default. With ``"symlog"`` the head regresses
  ``symlog(r) = sign(r) log(1 + |r|)`` (DreamerV3's squashing; :func:`symlog`, :func:`symexp`) and the model's
  reward is ``symexp`` of it. A route-completion reward of 70-146 among per-step rewards of 0-2 dominates a plain
  MSE: the head, unable to place it, spreads part of it over the states around it (on a LaneKeep replay buffer:
  completion rewards predicted at 26-67, every other step overrated by 0.41 on average, MAE 1.26), and an actor
  trained in imagination sees value where there is none.
- **Reconstruction** (:func:`reconstruction_loss`): a plain MSE lets the decoder ignore 2-3 px cars (they are
  about 0.1% of the pixels). The default is a per-channel **foreground-balanced binary cross-entropy**: the frame
  channels are layers in [0, 255], read as Bernoulli targets ``o / 255``; in each frame and channel the
  foreground pixels (value > 0) share a fraction ``foreground_share`` of the channel's weight and the background
  pixels the rest (in SafeBEV's rgb mode a channel holds several layers: channel 2 is every actor, channel 0 the
  map; in semantic mode each channel is one layer). The weights of a channel sum to ``H * W``, so the term is on
  the scale of a per-frame *sum* of per-pixel losses, as in Dreamer, which keeps it comparable to the KL in nats.
  With the default
  ``foreground_share = 0.5`` a decoder that does not yet know where the cars are paints a faint haze over the
  lanes of the vehicle layer (the optimum of the balanced loss for an uncertain pixel); a smaller share trades
  that haze for weaker gradients on the cars.

Each term is weighted by :attr:`WorldModelConfig.loss_scales` (1 by default, as Eq. 5).
"""

from typing import Any

import torch as th
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

__all__ = [
    "RECON_LOSSES",
    "REWARD_TRANSFORMS",
    "bernoulli_loss",
    "bernoulli_targets",
    "foreground_weights",
    "gaussian_entropy",
    "gaussian_kl",
    "kl_balance_loss",
    "masked_mean",
    "reconstruction_loss",
    "symexp",
    "symlog",
]

RECON_LOSSES = ("balanced_bce", "bce", "mse")

#: how the reward head's target is squashed: the paper's raw reward, or DreamerV3's symlog
REWARD_TRANSFORMS = ("identity", "symlog")


def symlog(x: th.Tensor) -> th.Tensor:
    """``sign(x) * log(1 + |x|)``: close to ``x`` near 0, logarithmic for large ``|x|``."""
    return th.sign(x) * th.log1p(x.abs())


def symexp(x: th.Tensor) -> th.Tensor:
    """The inverse of :func:`symlog`: ``sign(x) * (exp(|x|) - 1)``."""
    return th.sign(x) * th.expm1(x.abs())


def gaussian_kl(mean_a: th.Tensor, std_a: th.Tensor, mean_b: th.Tensor, std_b: th.Tensor) -> th.Tensor:
    """
    ``KL(N(mean_a, std_a) || N(mean_b, std_b))`` of diagonal Gaussians, summed over the last dimension.

    :return: ``(...)``, in nats
    """
    var_ratio = (std_a / std_b).pow(2)
    mahalanobis = ((mean_a - mean_b) / std_b).pow(2)
    return 0.5 * (var_ratio + mahalanobis - 1.0 - var_ratio.log()).sum(-1)


def gaussian_entropy(std: th.Tensor) -> th.Tensor:
    """
    Entropy of a diagonal Gaussian, summed over the last dimension.

    :return: ``(...)``, in nats
    """
    return (0.5 * th.log(2 * th.pi * th.e * std.pow(2))).sum(-1)


def kl_balance_loss(
    post_mean: th.Tensor,
    post_std: th.Tensor,
    prior_mean: th.Tensor,
    prior_std: th.Tensor,
    free_nats: float,
    balance: float,
) -> tuple[th.Tensor, th.Tensor]:
    """
    Balanced, free-nats-clipped KL (see the module docstring).

    :param post_mean: posterior means ``(B, T, S)``
    :param post_std: posterior stds
    :param prior_mean: prior means
    :param prior_std: prior stds
    :param free_nats: per-step floor of each KL term
    :param balance: weight of the prior-training term ``KL(sg(post) || prior)``
    :return: the scalar loss, and ``KL(post || prior)`` per step ``(B, T)`` (detached, for logging)
    """
    prior_term = gaussian_kl(post_mean.detach(), post_std.detach(), prior_mean, prior_std)
    post_term = gaussian_kl(post_mean, post_std, prior_mean.detach(), prior_std.detach())
    loss = balance * prior_term.clamp(min=free_nats) + (1.0 - balance) * post_term.clamp(min=free_nats)
    return loss.mean(), prior_term.detach()


class _WeightedBCE(th.autograd.Function):
    """
    ``sum_{h,w} weight * BCE(logits, target)`` per frame and channel, with a hand-written backward: on a CPU the
    autograd version spends more time allocating full-frame temporaries than the convolutions take.
    """

    @staticmethod
    def forward(ctx: Any, logits: th.Tensor, target: th.Tensor, weights: th.Tensor | None) -> th.Tensor:
        pixel_loss = F.softplus(logits).addcmul_(target, logits, value=-1.0)  # BCE = softplus(x) - t * x
        if weights is not None:
            pixel_loss.mul_(weights)
        ctx.save_for_backward(logits, target, weights)
        return pixel_loss.sum((-2, -1))  # (N, C)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_output: th.Tensor) -> tuple[th.Tensor, None, None]:
        logits, target, weights = ctx.saved_tensors
        grad = th.sigmoid(logits).sub_(target)  # d BCE / d x = sigmoid(x) - t
        if weights is not None:
            grad.mul_(weights)
        return grad.mul_(grad_output[..., None, None]), None, None


def foreground_weights(frames: th.Tensor, foreground_share: float = 0.5) -> th.Tensor:
    """
    Per-pixel weights that give the foreground pixels (value > 0) of each frame and channel a share
    ``foreground_share`` of the channel's total weight ``H * W``, and the background the rest. A channel with no
    foreground (or no background) in a frame weighs every pixel 1.

    :param frames: ``(N, C, H, W)``, ``uint8``
    :param foreground_share: in (0, 1)
    :return: ``(N, C, H, W)`` float weights
    """
    foreground = frames > 0
    n_pixels = frames.shape[-2] * frames.shape[-1]
    n_fg = foreground.sum((-2, -1), keepdim=True, dtype=th.float32)  # (N, C, 1, 1)
    n_bg = n_pixels - n_fg
    one_sided = (n_fg == 0) | (n_bg == 0)
    w_fg = th.where(one_sided, 1.0, foreground_share * n_pixels / n_fg.clamp(min=1.0))
    w_bg = th.where(one_sided, 1.0, (1.0 - foreground_share) * n_pixels / n_bg.clamp(min=1.0))
    return th.where(foreground, w_fg, w_bg)


def bernoulli_targets(frames: th.Tensor, dtype: th.dtype = th.float32) -> th.Tensor:
    """
    :param frames: ``uint8`` frames, any shape and memory layout (kept)
    :return: ``frames / 255`` as computed for the BCE targets of :func:`reconstruction_loss` (a multiplication by
        ``1 / 255``), in ``dtype``
    """
    return frames.to(dtype).mul_(1.0 / 255.0)


def reconstruction_loss(
    logits: th.Tensor,
    frames: th.Tensor,
    mode: str = "balanced_bce",
    foreground_share: float = 0.5,
    targets: th.Tensor | None = None,
) -> th.Tensor:
    """
    Per-frame reconstruction loss (see the module docstring), summed over channels and pixels.

    :param logits: decoder logits ``(N, C, H, W)``
    :param frames: target frames ``(N, C, H, W)``, ``uint8``, read as Bernoulli targets ``frames / 255``
    :param mode: ``"balanced_bce"`` (BCE with :func:`foreground_weights`), ``"bce"`` (plain per-pixel BCE) or
        ``"mse"`` (squared error of ``sigmoid(logits)``: the plain baseline, which loses small objects)
    :param foreground_share: in ``"balanced_bce"``, the share of a channel's weight on its foreground pixels
    :param targets: ``bernoulli_targets(frames, logits.dtype)`` if the caller has it already (the BCE modes reuse
        it, not modifying it; ``"mse"`` ignores it)
    :return: ``(N,)``
    """
    if frames.dtype != th.uint8:
        raise TypeError(f"frames must be uint8, got dtype {frames.dtype}")
    if mode == "mse":
        return (th.sigmoid(logits) - frames.to(logits.dtype) / 255.0).pow(2).sum((-3, -2, -1))
    if mode == "bce":
        weights = None
    elif mode == "balanced_bce":
        weights = foreground_weights(frames, foreground_share).to(logits.dtype)
    else:
        raise ValueError(f"recon_loss must be one of {RECON_LOSSES}, got {mode!r}")
    if targets is None:
        targets = bernoulli_targets(frames, logits.dtype)
    elif targets.shape != frames.shape or targets.dtype != logits.dtype:
        raise ValueError(f"targets must be {tuple(frames.shape)} {logits.dtype}, got {tuple(targets.shape)} {targets.dtype}")
    return _WeightedBCE.apply(logits, targets, weights).sum(-1)


def bernoulli_loss(logits: th.Tensor, target: th.Tensor, pos_weight: float = 1.0) -> th.Tensor:
    """
    Binary cross-entropy of Bernoulli logits, with a weight on the positive class.

    :param logits: ``(...)``
    :param target: probabilities or labels in [0, 1], same shape
    :param pos_weight: weight of the ``target = 1`` term (above 1 for rare positives)
    :return: per-element loss ``(...)``
    """
    weight = th.as_tensor(pos_weight, dtype=logits.dtype, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), pos_weight=weight, reduction="none")


def masked_mean(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """
    Mean of ``values`` over the elements where ``mask`` is true (zero if none is).

    :param values: ``(...)``
    :param mask: bool, same shape
    :return: a scalar
    """
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp(min=1.0)
