"""
Bounded action distributions for SB3 policies, shared by RoachPPO and the latent agents' ``BEVPolicy``.

- :class:`BetaDistribution`: independent Beta distributions rescaled to a ``Box``'s bounds (Roach, Zhang et al.
  ICCV 2021, section 3.2). Every sample lies inside the bounds.
- :class:`BoundedNormalDistribution`: DreamerV3's bounded normal (Hafner et al. 2023): a diagonal Normal whose
  location is ``tanh``-squashed into the bounds and whose std is a sigmoid in ``[0.1, 1]`` times the half range,
  both from the state. Log-prob and entropy are those of the unclipped Normal; samples may leave the bounds and
  are clipped only where they are used (the env and the world model's dynamics), so a location near a bound keeps
  a gradient, unlike a clipped Gaussian whose mean has drifted past it.

Both follow SB3's :class:`~stable_baselines3.common.distributions.Distribution` interface: a policy builds the head
with ``proba_distribution_net(latent_dim)`` and feeds its raw output to ``proba_distribution(params)``.
"""

from typing import TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import Distribution
from torch import nn
from torch.distributions import Beta, Normal
from torch.nn import functional as F

__all__ = ["BETA_EPS", "BetaDistribution", "BoundedNormalDistribution", "location", "per_dimension"]

SelfBoundedNormal = TypeVar("SelfBoundedNormal", bound="BoundedNormalDistribution")


def _finite_bounds(action_space: spaces.Space, name: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
        raise ValueError(f"{name} needs a 1-D Box action space, got {action_space}")
    low, high = np.asarray(action_space.low, dtype=np.float64), np.asarray(action_space.high, dtype=np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
        raise ValueError(f"{name} needs finite bounds with high > low, got low={low}, high={high}")
    return low.astype(np.float32), high.astype(np.float32)


SelfBetaDistribution = TypeVar("SelfBetaDistribution", bound="BetaDistribution")

#: samples and evaluated actions are kept this far (in ``u``) inside the open interval (0, 1)
BETA_EPS = 1e-6


class BetaDistribution(Distribution):
    """
    Independent Beta distributions over a ``Box`` action space, rescaled to its bounds (module docstring).

    Samples are clamped to ``[BETA_EPS, 1 - BETA_EPS]`` in ``u``, so they lie strictly inside the bounds even where
    float32 sampling rounds to 0 or 1; ``log_prob`` clamps its input the same way, so it stays finite for actions
    on (or, after a clip, beyond) the bounds.

    :param action_space: a bounded 1-D ``Box``
    """

    def __init__(self, action_space: spaces.Box):
        super().__init__()
        self.low, self.high = _finite_bounds(action_space, "BetaDistribution")
        self.action_dim = int(action_space.shape[0])
        self.distribution: Beta

    def proba_distribution_net(self, latent_dim: int) -> nn.Module:  # type: ignore[override]
        """A linear layer to the ``2 * action_dim`` raw concentrations (``alpha`` first, then ``beta``)."""
        return nn.Linear(latent_dim, 2 * self.action_dim)

    def proba_distribution(self: SelfBetaDistribution, params: th.Tensor) -> SelfBetaDistribution:  # type: ignore[override]
        """:param params: raw output of ``proba_distribution_net`` ``(N, 2 * action_dim)``"""
        concentration = 1.0 + F.softplus(params)
        alpha, beta = concentration.split(self.action_dim, dim=-1)
        self.distribution = Beta(alpha, beta)
        self._low = th.as_tensor(self.low, device=params.device)
        self._scale = th.as_tensor(self.high - self.low, device=params.device)
        return self

    @property
    def alpha(self) -> th.Tensor:
        return self.distribution.concentration1

    @property
    def beta(self) -> th.Tensor:
        return self.distribution.concentration0

    def to_unit(self, actions: th.Tensor) -> th.Tensor:
        """Actions -> ``u`` in ``[BETA_EPS, 1 - BETA_EPS]``."""
        return ((actions - self._low) / self._scale).clamp(BETA_EPS, 1.0 - BETA_EPS)

    def from_unit(self, u: th.Tensor) -> th.Tensor:
        return self._low + self._scale * u.clamp(BETA_EPS, 1.0 - BETA_EPS)

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        """``sum_d log p(a_d)``, the Beta density of ``u`` times the Jacobian ``1 / (high - low)`` ``(N,)``"""
        return (self.distribution.log_prob(self.to_unit(actions)) - th.log(self._scale)).sum(dim=-1)

    def entropy(self) -> th.Tensor:
        return (self.distribution.entropy() + th.log(self._scale)).sum(dim=-1)

    def sample(self) -> th.Tensor:
        return self.from_unit(self.distribution.rsample())

    def mode(self) -> th.Tensor:
        # (alpha - 1) / (alpha + beta - 2), defined because alpha, beta > 1
        alpha, beta = self.alpha, self.beta
        return self.from_unit((alpha - 1.0) / (alpha + beta - 2.0).clamp(min=1e-6))

    def actions_from_params(self, params: th.Tensor, deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        self.proba_distribution(params)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, params: th.Tensor) -> tuple[th.Tensor, th.Tensor]:  # type: ignore[override]
        actions = self.actions_from_params(params)
        return actions, self.log_prob(actions)


class BoundedNormalDistribution(Distribution):
    """
    DreamerV3's bounded normal over a ``Box`` (module docstring): per dimension ``d``,
    ``loc_d = centre_d + half_d * tanh(x_d)`` and ``std_d = half_d * ((max_std - min_std) * sigmoid(y_d + 2) + min_std)``
    from the head's raw outputs ``(x, y)``. With the bounds ``[-1, 1]`` this is DreamerV3's actor exactly.

    :param action_space: a bounded 1-D ``Box``
    :param min_std: smallest std, as a fraction of the half range (DreamerV3: 0.1)
    :param max_std: largest std, as a fraction of the half range (DreamerV3: 1.0)
    """

    def __init__(self, action_space: spaces.Box, min_std: float = 0.1, max_std: float = 1.0):
        super().__init__()
        low, high = _finite_bounds(action_space, "BoundedNormalDistribution")
        if not 0.0 < min_std < max_std:
            raise ValueError(f"BoundedNormalDistribution needs 0 < min_std < max_std, got {min_std}, {max_std}")
        self.action_dim = int(action_space.shape[0])
        self.centre, self.half_range = (high + low) / 2, (high - low) / 2
        self.min_std, self.max_std = float(min_std), float(max_std)
        self.distribution: Normal

    def proba_distribution_net(self, latent_dim: int) -> nn.Module:  # type: ignore[override]
        """A linear layer to the ``2 * action_dim`` raw outputs (location first, then std)."""
        return nn.Linear(latent_dim, 2 * self.action_dim)

    def proba_distribution(self: SelfBoundedNormal, params: th.Tensor) -> SelfBoundedNormal:  # type: ignore[override]
        """:param params: raw output of ``proba_distribution_net`` ``(N, 2 * action_dim)``"""
        raw_loc, raw_std = params.split(self.action_dim, dim=-1)
        centre = th.as_tensor(self.centre, device=params.device)
        half = th.as_tensor(self.half_range, device=params.device)
        loc = centre + half * th.tanh(raw_loc)
        # the +2 starts the std near its top (0.9 * sigmoid(2) + 0.1 = 0.89) when the head outputs ~0
        std = half * ((self.max_std - self.min_std) * th.sigmoid(raw_std + 2.0) + self.min_std)
        self.distribution = Normal(loc, std)
        return self

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        """``sum_d log N(a_d; loc_d, std_d)`` of the unclipped Normal ``(N,)``"""
        return self.distribution.log_prob(actions).sum(dim=-1)

    def entropy(self) -> th.Tensor:
        return self.distribution.entropy().sum(dim=-1)

    def sample(self) -> th.Tensor:
        """A reparameterised sample, not clipped (the env and the dynamics clip it)."""
        return self.distribution.rsample()

    def mode(self) -> th.Tensor:
        return self.distribution.mean

    def actions_from_params(self, params: th.Tensor, deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        self.proba_distribution(params)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, params: th.Tensor) -> tuple[th.Tensor, th.Tensor]:  # type: ignore[override]
        actions = self.actions_from_params(params)
        return actions, self.log_prob(actions)


def location(distribution: Distribution) -> th.Tensor:
    """
    Where a policy distribution sits, in action units ``(N, A)``: the mean of a Gaussian (before any clipping, so
    it may lie past a bound), the location of a bounded normal, the mean of a rescaled Beta.
    """
    if isinstance(distribution, BetaDistribution):
        alpha, beta = distribution.alpha, distribution.beta
        return distribution._low + distribution._scale * alpha / (alpha + beta)
    return distribution.distribution.mean  # type: ignore[attr-defined]


def per_dimension(distribution: Distribution) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    :return: per action dimension, in action units, the location (:func:`location`), the std and the entropy of
        a policy distribution, each ``(N, A)``
    """
    inner = distribution.distribution  # type: ignore[attr-defined]
    if isinstance(distribution, BetaDistribution):
        scale = distribution._scale
        return location(distribution), inner.variance.sqrt() * scale, inner.entropy() + th.log(scale)
    return location(distribution), inner.stddev, inner.entropy()
