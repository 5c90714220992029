"""The actor-pull diagnostic: Adam's step split by loss term, mapped to the policy's location, changing no training."""

import numpy as np
import pytest
import torch as th
from helpers import lanekeep, tiny_latent
from torch import nn

from sb3_latent_safe import LatentPPO, LatentSWPPO
from sb3_latent_safe.latent_swppo.actor_pull import AdamPull

TINY = tiny_latent()

pytestmark = pytest.mark.usefixtures("one_thread_per_module")


def _toy_run(steps: int, clip: float | None = None):
    """A linear 'actor' trained by Adam on a steady term and a term whose sign flips every step."""
    th.manual_seed(0)
    actor = nn.Linear(4, 2)
    optimizer = th.optim.Adam(actor.parameters(), lr=1e-3, eps=1e-5)
    params = list(actor.parameters())
    pull = AdamPull(("steady", "noisy"))
    states = th.randn(64, 4)
    totals = {"steady": np.zeros(2), "noisy": np.zeros(2), "moved": np.zeros(2)}
    for step in range(steps):
        locations = actor(states).mean(0)
        jacobians = AdamPull.location_jacobians(locations, params)
        steady = -actor(states)[:, 0].mean()  # always pushes action 0 up
        noisy = (1.0 if step % 2 else -1.0) * 30.0 * actor(states)[:, 1].mean()  # large, alternating, on action 1
        grads = {}
        for name, loss in (("steady", steady), ("noisy", noisy)):
            grads[name] = list(th.autograd.grad(loss, params))
        optimizer.zero_grad()
        for p, g_s, g_n in zip(params, grads["steady"], grads["noisy"], strict=True):
            p.grad = g_s + g_n
        factor = 1.0
        if clip is not None:
            norm = float(nn.utils.clip_grad_norm_(params, clip))
            factor = min(1.0, clip / (norm + 1e-6))
        optimizer.step()
        pulls = pull.step(optimizer, params, grads, factor, jacobians)
        with th.no_grad():
            totals["moved"] += (actor(states).mean(0) - locations.detach()).numpy()
        totals["steady"] += pulls["steady"]
        totals["noisy"] += pulls["noisy"]
    return actor, optimizer, pull, totals


@pytest.mark.parametrize("clip", [None, 0.5])
def test_shadow_moments_sum_to_adams_own(clip):
    actor, optimizer, pull, _ = _toy_run(25, clip=clip)
    for i, p in enumerate(actor.parameters()):
        summed = pull.momenta("steady")[i] + pull.momenta("noisy")[i]
        th.testing.assert_close(summed, optimizer.state[p]["exp_avg"], rtol=1e-5, atol=1e-8)


def test_pulls_add_up_to_the_measured_move_and_name_the_steady_term():
    _, _, _, totals = _toy_run(200)
    # a linear actor: the first-order split is exact up to float error
    np.testing.assert_allclose(totals["steady"] + totals["noisy"], totals["moved"], rtol=1e-3, atol=1e-6)
    # the steady term moved action 0 up; the noisy one, 30x larger, left action 1 about where it was
    assert totals["steady"][0] > 0.1
    assert abs(totals["noisy"][1]) < 0.1 * totals["steady"][0]


def test_unsupported_optimizers_are_named():
    actor = nn.Linear(2, 2)
    assert AdamPull.supported(th.optim.Adam(actor.parameters()))
    assert not AdamPull.supported(th.optim.Adam(actor.parameters(), weight_decay=0.1))
    assert not AdamPull.supported(th.optim.SGD(actor.parameters(), lr=0.1))


@pytest.mark.parametrize("algo", [LatentSWPPO, LatentPPO])
def test_training_logs_the_pulls_and_they_add_up(algo):
    model = algo("BEVPolicy", lanekeep(), seed=0, **TINY)
    model.learn(192)
    diagnostics = model.train_diagnostics
    for d in range(2):
        moved = diagnostics[f"diagnostics/action{d}_loc_step"]
        ppo = diagnostics[f"diagnostics/action{d}_pull_ppo"]
        barrier = diagnostics.get(f"diagnostics/action{d}_pull_barrier", 0.0)
        assert np.isfinite(moved) and np.isfinite(ppo)
        # first order at the training's learning rate: the terms' parts add up to the move measured
        assert ppo + barrier == pytest.approx(moved, rel=0.05, abs=1e-7)
    assert ("diagnostics/action0_pull_barrier" in diagnostics) == (algo is LatentSWPPO)


def test_the_diagnostic_leaves_training_unchanged(monkeypatch):
    def train(measure: bool) -> dict:
        th.manual_seed(0)
        model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **TINY)
        if not measure:
            monkeypatch.setattr(AdamPull, "supported", staticmethod(lambda optimizer: False))
        model.learn(192)
        monkeypatch.undo()
        return model, {k: v.clone() for k, v in model.policy.state_dict().items()}

    measured, with_it = train(True)
    unmeasured, without = train(False)
    assert "diagnostics/action0_pull_ppo" in measured.train_diagnostics
    assert "diagnostics/action0_pull_ppo" not in unmeasured.train_diagnostics
    assert with_it.keys() == without.keys() and all(th.equal(with_it[k], without[k]) for k in with_it)
