"""
Barrier-like function of state-wise safe RL (paper section 4.3, Eq. 6-9), shared by LatentSWPPO and SWPPO.

:class:`BarrierNetwork` maps a state representation ``z`` (latent features for LatentSWPPO, CNN features for the
model-free SWPPO) to a scalar ``B(z)``. :func:`barrier_loss` is Eq. 9 as a pure function of barrier values and
safety labels::

    L_b = mean_{z safe}   ReLU(eta - B(z))                                      (Eq. 6, "safe" term)
        + mean_{t}        ReLU(eta - (B(z_t) - B(z_{t-1}) + alpha * B(z_{t-1})))  (Eq. 7, "derivative" term)
        + mean_{z unsafe} ReLU(eta + B(z))                                      (Eq. 8, "unsafe" term)

with ``alpha`` the slope of a linear class-K function. The paper writes ``alpha(B(E[z_t | z_{t-1}]))`` in Eq. 7
and ``alpha(B(z_{t-1}))`` in its explanation of Eq. 9; we use the latter, the discrete-time barrier condition of
the works the paper cites: ``B(z_t) >= (1 - alpha) B(z_{t-1}) + eta``, so the barrier may decay by at most a
fraction ``alpha`` per step, and a state with ``B < 0`` must climb back.

Which gradient goes where is the caller's choice, and it matters (docs/design.md section 5): the barrier's parameters
learn from all three terms, while a policy should learn only from the derivative term, through a ``z_t`` that
depends on its action. Pass the classification terms barrier values of states *detached* from the policy:
otherwise the unsafe term would reward the policy for reaching states the barrier already scores as unsafe.
"""

from typing import NamedTuple

import torch as th
from torch import nn

__all__ = ["BARRIER_TERMS", "BarrierLoss", "BarrierNetwork", "barrier_loss", "unsafe_labels"]

BARRIER_TERMS = ("safe", "derivative", "unsafe")


class BarrierNetwork(nn.Module):
    """
    ``B(z)``: dense layers on a state representation, one scalar out (paper section 5.2: three dense layers).

    :param input_dim: size of ``z``
    :param net_arch: hidden layer sizes (two hidden layers and the output make the paper's three layers)
    :param activation_fn: activation class between the hidden layers
    """

    def __init__(
        self, input_dim: int, net_arch: list[int] | tuple[int, ...] = (128, 128), activation_fn: type[nn.Module] = nn.ELU
    ):
        super().__init__()
        if input_dim < 1:
            raise ValueError(f"input_dim must be >= 1, got {input_dim}")
        if any(int(width) < 1 for width in net_arch):
            raise ValueError(f"net_arch must hold positive layer sizes, got {list(net_arch)}")
        self.input_dim = input_dim
        self.net_arch = [int(width) for width in net_arch]
        layers: list[nn.Module] = []
        previous = input_dim
        for width in self.net_arch:
            layers += [nn.Linear(previous, width), activation_fn()]
            previous = width
        layers.append(nn.Linear(previous, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, z: th.Tensor) -> th.Tensor:
        """
        :param z: ``(..., input_dim)``
        :return: ``B(z)`` ``(...)``
        """
        return self.net(z).squeeze(-1)


class BarrierLoss(NamedTuple):
    """
    :param total: the sum of the three terms (a scalar with gradients)
    :param terms: the unweighted terms, keys :data:`BARRIER_TERMS`
    :param metrics: diagnostics as floats: ``unsafe_fraction`` (share of the labelled states that are unsafe),
        and the violation rates of the conditions without their margin: ``safe_violation_rate`` (safe states with
        ``B <= 0``, which the barrier calls unsafe), ``unsafe_violation_rate`` (unsafe states with ``B >= 0``),
        ``derivative_violation_rate`` (transitions with ``B(z_t) - B(z_{t-1}) + alpha B(z_{t-1}) < 0``); and
        ``b_safe_mean``, ``b_unsafe_mean`` (NaN without such states), ``b_mean``
    """

    total: th.Tensor
    terms: dict[str, th.Tensor]
    metrics: dict[str, float]


def unsafe_labels(cost_probability: th.Tensor, threshold: float = 0.5) -> th.Tensor:
    """
    Safety labels from a cost predictor: ``z`` is unsafe where ``P(cost = 1 | z) > threshold``.

    :param cost_probability: ``(...)`` in [0, 1]
    :param threshold: in (0, 1)
    :return: bool ``(...)``, true on unsafe states
    """
    return cost_probability > threshold


def _class_mean(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
    # Mean over one class, zero (with a graph) when the class is empty: rare unsafe labels are the normal case.
    weights = mask.to(values.dtype)
    return (values * weights).sum() / weights.sum().clamp(min=1.0)


def barrier_loss(
    b_states: th.Tensor,
    unsafe: th.Tensor,
    b_prev: th.Tensor,
    b_next: th.Tensor,
    eta: float,
    alpha: float,
) -> BarrierLoss:
    """
    Eq. 9 (see the module docstring). Each class term is a mean over the states of its class, so a batch with
    few unsafe states still weighs the unsafe term fully.

    :param b_states: ``B(z)`` of the labelled states ``(M,)``
    :param unsafe: their labels, bool ``(M,)``
    :param b_prev: ``B(z_{t-1})`` of transitions ``(N,)``
    :param b_next: ``B(z_t)`` of the same transitions ``(N,)``
    :param eta: margin ``eta > 0``
    :param alpha: slope of the class-K function, in (0, 1]
    :return: the total, the three terms and diagnostics
    """
    if b_states.shape != unsafe.shape:
        raise ValueError(f"b_states {tuple(b_states.shape)} and unsafe {tuple(unsafe.shape)} must have the same shape")
    if b_prev.shape != b_next.shape:
        raise ValueError(f"b_prev {tuple(b_prev.shape)} and b_next {tuple(b_next.shape)} must have the same shape")
    if eta <= 0:
        raise ValueError(f"eta must be > 0, got {eta}")
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    unsafe = unsafe.bool()
    safe = ~unsafe
    derivative = b_next - b_prev + alpha * b_prev  # (N,)
    terms = {
        "safe": _class_mean(th.relu(eta - b_states), safe),
        "derivative": th.relu(eta - derivative).mean(),
        "unsafe": _class_mean(th.relu(eta + b_states), unsafe),
    }
    total = terms["safe"] + terms["derivative"] + terms["unsafe"]
    with th.no_grad():
        nan = b_states.new_tensor(float("nan"))
        diagnostics = {
            "unsafe_fraction": unsafe.float().mean(),
            "safe_violation_rate": _class_mean((b_states <= 0).float(), safe),
            "unsafe_violation_rate": _class_mean((b_states >= 0).float(), unsafe),
            "derivative_violation_rate": (derivative < 0).float().mean(),
            "b_safe_mean": b_states[safe].mean() if safe.any() else nan,
            "b_unsafe_mean": b_states[unsafe].mean() if unsafe.any() else nan,
            "b_mean": b_states.mean(),
        }
        values = th.stack(list(diagnostics.values())).tolist()  # one device sync
    return BarrierLoss(total, terms, dict(zip(diagnostics, values, strict=True)))
