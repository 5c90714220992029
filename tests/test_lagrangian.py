"""LatentSWPPO's Lagrangian on the imagined cost (``cost_rate_limit``): the multiplier's rule, the priced reward, its
state on save/load, and the paper's objective when it is off."""

import numpy as np
import pytest
import torch as th
from helpers import lanekeep, tiny_latent

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe import LatentPPO, LatentSWPPO

TINY = tiny_latent()
#: steps of one learn() that reaches train() once after the seed phase
ONE_UPDATE = TINY["seed_steps"] + TINY["n_steps"]

pytestmark = pytest.mark.usefixtures("one_thread_per_module")


def _set_newest_costs(model: LatentSWPPO, costs: np.ndarray) -> None:
    buffer = model.replay_buffer
    rows = (buffer.pos[0] - len(costs) + np.arange(len(costs))) % buffer.buffer_size
    buffer.costs[rows, 0] = costs


def test_multiplier_moves_with_the_newest_rollouts_cost_rate():
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, cost_rate_limit=0.1, lagrangian_lr=0.5, **TINY)
    model.learn(ONE_UPDATE)
    model.lagrange_multiplier = 0.0
    n = TINY["n_steps"]
    # older rows must not count: only the newest n_steps are the current policy's
    model.replay_buffer.costs[:] = 1.0
    _set_newest_costs(model, np.r_[np.ones(n // 4), np.zeros(n - n // 4)])  # a cost rate of 0.25
    logs = model._update_lagrange_multiplier()
    assert logs["safety/rollout_cost_rate"] == pytest.approx(0.25)
    assert model.lagrange_multiplier == pytest.approx(0.5 * (0.25 - 0.1))
    # below the limit it falls, and never below 0
    _set_newest_costs(model, np.zeros(n))
    model._update_lagrange_multiplier()
    assert model.lagrange_multiplier == pytest.approx(0.5 * (0.25 - 0.1) - 0.5 * 0.1)
    for _ in range(3):
        model._update_lagrange_multiplier()
    assert model.lagrange_multiplier == 0.0


def test_priced_reward_reaches_the_imagination_buffer_and_only_there():
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, cost_rate_limit=0.0, **TINY)
    model.learn(ONE_UPDATE)
    batch = model._sample_world_model_batch()
    _, posterior = model._train_world_model(batch)
    buffer = model.imagination_buffer

    def imagine_with(multiplier: float):
        model.lagrange_multiplier = multiplier
        model._return_percentiles = (0.0, 0.0)
        th.manual_seed(3)
        logs = model._imagine(posterior, batch)
        return logs, buffer.rewards.copy(), buffer.costs.copy(), buffer.advantages.copy()

    logs_plain, rewards_plain, costs_plain, advantages_plain = imagine_with(0.0)
    logs_priced, rewards_priced, costs_priced, advantages_priced = imagine_with(2.0)
    np.testing.assert_array_equal(costs_priced, costs_plain)
    assert costs_plain.max() > 0.0  # the cost head's probabilities are never exactly 0: the price is visible
    np.testing.assert_allclose(rewards_priced, rewards_plain - 2.0 * costs_plain, rtol=0, atol=1e-6)
    assert not np.allclose(advantages_priced, advantages_plain)
    # the logs compare the world model's own return with the real one, unpriced
    assert logs_priced["train/imagined_return"] == pytest.approx(logs_plain["train/imagined_return"])


def test_without_a_limit_the_multiplier_stays_off_and_unlogged():
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **TINY)
    model.learn(ONE_UPDATE)
    assert model.cost_rate_limit is None and model.lagrange_multiplier == 0.0
    assert "safety/lagrange_multiplier" not in model.train_diagnostics
    _set_newest_costs(model, np.ones(TINY["n_steps"]))  # even with a cost on every step of the newest rollout
    assert model._update_lagrange_multiplier() == {} and model.lagrange_multiplier == 0.0
    limited = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, cost_rate_limit=0.0, **TINY)
    limited.learn(ONE_UPDATE)
    assert limited.train_diagnostics["safety/lagrange_multiplier"] == limited.lagrange_multiplier


def test_proportional_term_prices_a_rise_at_once_and_leaves_the_integral_as_dual_ascent():
    kp, lr, limit = 4.0, 0.5, 0.1
    model = LatentSWPPO(
        "BEVPolicy", lanekeep(), seed=0, cost_rate_limit=limit, lagrangian_lr=lr, lagrangian_kp=kp,
        initial_lagrangian=0.3, **TINY,
    )  # fmt: skip
    assert model.lagrange_multiplier == 0.3 and model.cost_price == 0.3  # before any update: the initial value
    model.learn(ONE_UPDATE)
    model.lagrange_multiplier, n = 0.3, TINY["n_steps"]
    _set_newest_costs(model, np.r_[np.ones(n // 2), np.zeros(n - n // 2)])  # a rate of 0.5: 0.4 above the limit
    logs = model._update_lagrange_multiplier()
    assert model.lagrange_multiplier == pytest.approx(0.3 + lr * 0.4)  # the integral: plain dual ascent
    assert model.cost_price == pytest.approx(0.3 + lr * 0.4 + kp * 0.4) == logs["safety/cost_price"]
    _set_newest_costs(model, np.zeros(n))  # back under the limit: the price falls below the integral at once
    model._update_lagrange_multiplier()
    assert model.lagrange_multiplier == pytest.approx(0.3 + lr * 0.4 - lr * 0.1)
    assert model.cost_price == pytest.approx(max(0.0, 0.3 + lr * 0.3 - kp * 0.1))


def test_upper_bound_stops_the_integral_and_the_price_and_lets_both_fall_at_once():
    kp, lr, limit, bound = 4.0, 0.5, 0.1, 1.0
    model = LatentSWPPO(
        "BEVPolicy", lanekeep(), seed=0, cost_rate_limit=limit, lagrangian_lr=lr, lagrangian_kp=kp,
        lagrangian_upper_bound=bound, **TINY,
    )  # fmt: skip
    model.learn(ONE_UPDATE)
    model.lagrange_multiplier, n = 0.0, TINY["n_steps"]
    _set_newest_costs(model, np.ones(n))  # a rate of 1, far above the limit: unbounded, lambda would reach 4.5
    for _ in range(10):
        logs = model._update_lagrange_multiplier()
    assert model.lagrange_multiplier == bound == model.cost_price == logs["safety/cost_price"]
    _set_newest_costs(model, np.zeros(n))  # under the limit: one update lowers both, no wound-up integral to undo
    model._update_lagrange_multiplier()
    assert model.lagrange_multiplier == pytest.approx(bound - lr * limit)
    assert model.cost_price == pytest.approx(bound - lr * limit - kp * limit)


def test_priced_reward_uses_the_proportional_price():
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, cost_rate_limit=0.0, lagrangian_kp=2.0, **TINY)
    model.learn(ONE_UPDATE)
    batch = model._sample_world_model_batch()
    _, posterior = model._train_world_model(batch)
    model.lagrange_multiplier, model._lagrange_proportional = 0.5, 1.0  # price 1.5
    model._return_percentiles = (0.0, 0.0)
    th.manual_seed(3)
    model._imagine(posterior, batch)
    priced = model.imagination_buffer.rewards.copy()
    model.lagrange_multiplier, model._lagrange_proportional = 0.0, 0.0
    model._return_percentiles = (0.0, 0.0)
    th.manual_seed(3)
    model._imagine(posterior, batch)
    plain, costs = model.imagination_buffer.rewards.copy(), model.imagination_buffer.costs.copy()
    np.testing.assert_allclose(priced, plain - 1.5 * costs, rtol=0, atol=1e-6)


def test_failure_cost_to_go_prices_a_costly_ending_as_an_absorbing_cost():
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, cost_rate_limit=0.0, failure_cost_to_go=True, **TINY)
    model.learn(ONE_UPDATE)
    batch = model._sample_world_model_batch()
    _, posterior = model._train_world_model(batch)
    buffer = model.imagination_buffer

    def imagine_with(multiplier: float, to_go: bool):
        model.lagrange_multiplier, model.failure_cost_to_go = multiplier, to_go
        model._return_percentiles = (0.0, 0.0)
        th.manual_seed(3)
        model._imagine(posterior, batch)
        return buffer.rewards.copy(), buffer.costs.copy(), buffer.continuation.copy()

    plain, costs, cont = imagine_with(0.0, True)  # no price: the flag changes nothing
    np.testing.assert_array_equal(imagine_with(0.0, False)[0], plain)
    priced, _, _ = imagine_with(1.5, True)
    to_go = model.gamma / (1.0 - model.gamma)
    np.testing.assert_allclose(priced, plain - 1.5 * costs * (1.0 + (1.0 - cont) * to_go), rtol=1e-5, atol=1e-5)
    assert ((1.0 - cont) * costs).max() > 0.0  # some step ends with a cost: the term is visible
    np.testing.assert_allclose(imagine_with(1.5, False)[0], plain - 1.5 * costs, rtol=0, atol=1e-6)


def test_failure_cost_to_go_needs_the_lagrangian_and_a_discount():
    with pytest.raises(ValueError, match="set cost_rate_limit"):
        LatentSWPPO("BEVPolicy", lanekeep(), failure_cost_to_go=True, **TINY)
    with pytest.raises(ValueError, match="gamma < 1"):
        LatentSWPPO("BEVPolicy", lanekeep(), cost_rate_limit=0.02, failure_cost_to_go=True, **{**TINY, "gamma": 1.0})
    with pytest.raises(ValueError, match="must be a bool"):
        LatentSWPPO("BEVPolicy", lanekeep(), cost_rate_limit=0.02, failure_cost_to_go=1, **TINY)


def test_the_default_gain_logs_no_price_and_prices_at_the_multiplier():
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, cost_rate_limit=0.0, **TINY)
    model.learn(ONE_UPDATE)
    assert "safety/cost_price" not in model.train_diagnostics
    assert model.cost_price == model.lagrange_multiplier > 0.0


@pytest.mark.parametrize("algo", [LatentSWPPO, LatentPPO])
def test_multiplier_survives_save_and_load(tmp_path, algo):
    model = algo("BEVPolicy", lanekeep(), seed=0, cost_rate_limit=0.05, lagrangian_lr=0.3, lagrangian_upper_bound=3.0, **TINY)
    model.learn(ONE_UPDATE)
    model.lagrange_multiplier, model._lagrange_proportional = 1.2345678901234567, -0.25
    model.save(tmp_path / "model.zip")
    loaded = algo.load(tmp_path / "model.zip", device="cpu")
    assert loaded.lagrange_multiplier == model.lagrange_multiplier
    assert loaded.cost_price == model.cost_price == pytest.approx(1.2345678901234567 - 0.25)
    assert (loaded.cost_rate_limit, loaded.lagrangian_lr, loaded.lagrangian_upper_bound) == (0.05, 0.3, 3.0)


@pytest.mark.parametrize(
    "name, value",
    [
        ("cost_rate_limit", -0.1),
        ("cost_rate_limit", 1.0),
        ("cost_rate_limit", "low"),
        ("lagrangian_lr", 0.0),
        ("lagrangian_lr", float("nan")),
        ("lagrangian_kp", -1.0),
        ("lagrangian_kp", float("inf")),
        ("initial_lagrangian", -0.5),
        ("lagrangian_upper_bound", 0.0),
        ("lagrangian_upper_bound", float("nan")),
        ("lagrangian_upper_bound", "high"),
    ],
)
def test_bad_lagrangian_arguments_name_the_argument(name, value):
    with pytest.raises(ValueError, match=name):
        LatentSWPPO("BEVPolicy", lanekeep(), **{**TINY, name: value})


def test_upper_bound_below_the_initial_multiplier_is_refused():
    with pytest.raises(ValueError, match=r"lagrangian_upper_bound .* >= initial_lagrangian \(2.0\), got 1.0"):
        LatentSWPPO("BEVPolicy", lanekeep(), initial_lagrangian=2.0, lagrangian_upper_bound=1.0, **TINY)
