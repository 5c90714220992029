"""
Which loss term moves the actor: the step that Adam takes on the actor's weights, split by the term whose gradient
it came from, and mapped to the change of the policy's mean location per action dimension.

Gradient norms do not say this. A term whose gradient is large but changes sign from one minibatch to the next
(the PPO term on noisy imagined advantages) fills Adam's second moment and averages out of its first; a small
term that always points the same way (the barrier's push to slow down) then makes most of the step. Adam's first
moment is linear in the gradients, ``m = sum_k beta1^(t-k) (1 - beta1) g_k``, so with one shadow first moment per
term, started from zero with the optimiser, the terms' moments sum to Adam's own and the step
``-lr / (1 - beta1^t) * m / (sqrt(v / (1 - beta2^t)) + eps)`` splits exactly into per-term parts (one ``v``,
shared). The change of the mean location over the minibatch's states is then, to first order, the Jacobian of
that mean times each part: ``pull_<term>``, in action units per actor step, beside the change really measured
(``loc_step``). Nothing here touches a gradient, a weight or a random draw of the training.
"""

import torch as th
from torch import nn

#: the optimiser this attribution reproduces; another one gets no ``pull_*`` logs
SUPPORTED_OPTIMIZER = th.optim.Adam


class AdamPull:
    """
    Shadow first moments of Adam, one per loss term, over the actor's parameters (module docstring).

    :param terms: the names of the loss terms whose gradients are summed into the actor's step
    """

    def __init__(self, terms: tuple[str, ...]):
        self.terms = terms
        self._momenta: dict[str, list[th.Tensor]] | None = None

    def momenta(self, term: str) -> list[th.Tensor]:
        """:return: the shadow first moment of ``term``, per parameter (empty before the first step)"""
        return [] if self._momenta is None else self._momenta[term]

    def reset(self) -> None:
        """Forget the shadow moments (they restart from zero: exact again once Adam's own have decayed)."""
        self._momenta = None

    @staticmethod
    def supported(optimizer: th.optim.Optimizer) -> bool:
        """True for a plain Adam (no weight decay, no AMSGrad, not maximising): the step this class splits."""
        if type(optimizer) is not SUPPORTED_OPTIMIZER:
            return False
        return all(
            not group.get("amsgrad") and not group.get("weight_decay") and not group.get("maximize")
            for group in optimizer.param_groups
        )

    @staticmethod
    def location_jacobians(mean_locations: th.Tensor, params: list[nn.Parameter]) -> list[list[th.Tensor]]:
        """
        :param mean_locations: the policy's location averaged over states ``(A,)``, with its graph to ``params``
        :return: per action dimension, the gradient of that mean with respect to each parameter
        """
        jacobians = []
        for d in range(mean_locations.shape[0]):
            grads = th.autograd.grad(mean_locations[d], params, retain_graph=True, allow_unused=True)
            jacobians.append([th.zeros_like(p) if g is None else g for p, g in zip(params, grads, strict=True)])
        return jacobians

    def step(
        self,
        optimizer: th.optim.Optimizer,
        params: list[nn.Parameter],
        term_grads: dict[str, list[th.Tensor]],
        clip_factor: float,
        jacobians: list[list[th.Tensor]],
    ) -> dict[str, list[float]]:
        """
        Call after ``optimizer.step()``: advance the shadow moments by this step's gradients and split the step.

        :param optimizer: the Adam that just stepped ``params``
        :param params: the actor's parameters (a subset of the optimiser's)
        :param term_grads: per term, its gradient on each parameter before clipping
        :param clip_factor: the factor gradient clipping multiplied every gradient by (1 when it did not act)
        :param jacobians: :meth:`location_jacobians` at the weights before the step
        :return: per term, the first-order change of the mean location per action dimension
        """
        if self._momenta is None:
            self._momenta = {term: [th.zeros_like(p) for p in params] for term in self.terms}
        group = next(g for g in optimizer.param_groups if any(p is params[0] for p in g["params"]))
        beta1, beta2 = group["betas"]
        lr, eps = float(group["lr"]), group["eps"]
        denominators, t = [], 0.0
        for p in params:
            state = optimizer.state.get(p, {})
            if "exp_avg_sq" not in state:  # never had a gradient: Adam has not moved it
                denominators.append(th.full_like(p, float("inf")))
                continue
            t = float(state["step"])
            denominators.append((state["exp_avg_sq"] / (1 - beta2**t)).sqrt() + eps)
        if t == 0.0:
            return {term: [0.0] * len(jacobians) for term in self.terms}
        bias1 = 1 - beta1**t
        pulls: dict[str, list[float]] = {}
        for term in self.terms:
            momenta = self._momenta[term]
            grads = term_grads.get(term)
            for i, m in enumerate(momenta):
                m.mul_(beta1)
                if grads is not None:
                    m.add_(grads[i], alpha=(1 - beta1) * clip_factor)
            updates = [-lr / bias1 * m / denom for m, denom in zip(momenta, denominators, strict=True)]
            pulls[term] = [float(sum((j * u).sum() for j, u in zip(jac, updates, strict=True))) for jac in jacobians]
        return pulls
