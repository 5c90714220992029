"""LatentSWPPO's opt-in dynamics gradient (``dynamics_coef``): the imagined return differentiated through the frozen
world model into the actions, reaching the actor only."""

import numpy as np
import pytest
import torch as th
from helpers import lanekeep, tiny_latent

from sb3_latent_safe import LatentPPO, LatentSWPPO

TINY = tiny_latent()

pytestmark = pytest.mark.usefixtures("one_thread_per_module")


def _model(**kwargs):
    return LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**TINY, **kwargs})


def test_the_gradient_reaches_the_actor_and_nothing_else():
    model = _model(dynamics_coef=1.0)
    policy = model.policy
    features = th.randn(32, policy.world_model.feature_dim)
    loss = model._dynamics_loss(features, th.ones(32))
    loss.backward()
    actor = {id(p) for p in policy.actor_parameters()}
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.actor_parameters())
    for name, p in policy.named_parameters():
        if id(p) not in actor:  # world model, critic, slow critic, barrier
            assert p.grad is None or not p.grad.any(), name
    assert all(p.requires_grad for p in policy.world_model.parameters())  # unfrozen again
    assert all(p.requires_grad for p in policy.value_net.parameters())


@pytest.mark.parametrize("gamma", [0.0, 0.5])
def test_one_step_is_the_reward_plus_the_discounted_continued_value(gamma):
    model = _model(dynamics_coef=1.0, dynamics_horizon=1, gamma=gamma)
    policy, world_model = model.policy, model.policy.world_model
    features = th.randn(16, world_model.feature_dim)
    weights = th.rand(16)
    model._return_percentiles = (2.0, 6.0)  # S = 4: the loss is divided by 4
    th.manual_seed(1)
    loss = model._dynamics_loss(features, weights)
    th.manual_seed(1)  # the same fresh action
    with th.no_grad():
        actions = policy.get_distribution(features).get_actions()
        next_features = world_model.features(world_model.rssm.img_step(policy.latent_state(features), actions, sample=False))
        one_step = (
            world_model.reward(next_features)
            + gamma * world_model.continuation_probability(next_features) * policy.predict_values(next_features).flatten()
        )
    expected = -(weights * one_step).sum() / weights.sum() / 4.0
    assert float(loss) == pytest.approx(float(expected), rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("algo", [LatentSWPPO, LatentPPO])
def test_training_logs_the_term_and_its_pull(algo):
    model = algo("BEVPolicy", lanekeep(), seed=0, **{**TINY, "dynamics_coef": 1.0})
    model.learn(192)
    diagnostics = model.train_diagnostics
    assert np.isfinite(diagnostics["train/dynamics_loss"]) and diagnostics["diagnostics/actor_grad_norm_dynamics"] > 0
    for d in range(2):
        moved = diagnostics[f"diagnostics/action{d}_loc_step"]
        parts = sum(diagnostics.get(f"diagnostics/action{d}_pull_{term}", 0.0) for term in ("ppo", "barrier", "dynamics"))
        assert np.isfinite(diagnostics[f"diagnostics/action{d}_pull_dynamics"])
        assert parts == pytest.approx(moved, rel=0.05, abs=1e-7)


def test_off_by_default_and_saved_with_the_model(tmp_path):
    assert _model().dynamics_coef == 0.0
    model = _model(dynamics_coef=0.3, dynamics_horizon=3)
    model.save(tmp_path / "m.zip")
    loaded = LatentSWPPO.load(tmp_path / "m.zip", device="cpu")
    assert (loaded.dynamics_coef, loaded.dynamics_horizon) == (0.3, 3)
    assert "dynamics" in loaded._actor_pull.terms


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(dynamics_coef=-1.0), "dynamics_coef must be a finite number >= 0"),
        (dict(dynamics_coef=float("nan")), "dynamics_coef must be a finite number >= 0"),
        (dict(dynamics_horizon=0), "dynamics_horizon must be an integer >= 1"),
    ],
)
def test_bad_settings_name_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _model(**kwargs)
