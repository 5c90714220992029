"""The bounded action distributions (common/distributions.py) and BEVPolicy's action_dist / advantage_scale options."""

import pathlib

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import TINY_WM
from test_latent_swppo import TINY, lanekeep  # TINY: that file's very dict (models change its policy_kwargs)
from torch.distributions import Beta, Normal

from sb3_latent_safe import LatentPPO, LatentSWPPO
from sb3_latent_safe.common.distributions import BetaDistribution, BoundedNormalDistribution, location, per_dimension
from sb3_latent_safe.latent_swppo import BEVPolicy

SYMMETRIC = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
SHIFTED = spaces.Box(np.array([-1.0, 0.0], dtype=np.float32), np.array([1.0, 4.0], dtype=np.float32))
DATA = pathlib.Path(__file__).parent / "data"


pytestmark = pytest.mark.usefixtures("one_thread_per_module")


# ----- the distributions against torch.distributions ------------------------------------------------------------


def test_bounded_normal_is_dreamerv3s_on_the_unit_box():
    dist = BoundedNormalDistribution(SYMMETRIC)
    raw_loc, raw_std = th.tensor([[0.3, -2.0]]), th.tensor([[0.0, -5.0]])
    dist.proba_distribution(th.cat([raw_loc, raw_std], -1))
    expected = Normal(th.tanh(raw_loc), 0.9 * th.sigmoid(raw_std + 2.0) + 0.1)
    actions = th.tensor([[0.5, 1.7]])  # a sample past a bound is a valid value of the unclipped Normal
    th.testing.assert_close(dist.log_prob(actions), expected.log_prob(actions).sum(-1))
    th.testing.assert_close(dist.entropy(), expected.entropy().sum(-1))
    th.testing.assert_close(dist.mode(), th.tanh(raw_loc))
    # the std stays in [0.1, 1] of the half range, whatever the head outputs
    dist.proba_distribution(th.tensor([[0.0, 0.0, -100.0, 100.0]]))
    th.testing.assert_close(dist.distribution.stddev, th.tensor([[0.1, 1.0]]))


def test_bounded_normal_scales_to_the_bounds():
    dist = BoundedNormalDistribution(SHIFTED)
    raw = th.tensor([[0.2, -0.4, 1.0, -1.0]])
    dist.proba_distribution(raw)
    centre, half = th.tensor([0.0, 2.0]), th.tensor([1.0, 2.0])
    loc = centre + half * th.tanh(raw[:, :2])
    std = half * (0.9 * th.sigmoid(raw[:, 2:] + 2.0) + 0.1)
    actions = th.tensor([[0.1, 3.0]])
    th.testing.assert_close(dist.log_prob(actions), Normal(loc, std).log_prob(actions).sum(-1))
    th.testing.assert_close(dist.entropy(), Normal(loc, std).entropy().sum(-1))
    loc_d, std_d, entropy_d = per_dimension(dist)
    th.testing.assert_close(loc_d, loc)
    th.testing.assert_close(std_d, std)
    th.testing.assert_close(entropy_d, Normal(loc, std).entropy())


def test_bounded_normal_keeps_a_gradient_at_099_of_a_bound():
    # the location at 0.99 of the upper bound: a clipped Gaussian mean past the bound would get nothing back
    dist = BoundedNormalDistribution(SYMMETRIC)
    raw = th.tensor([[float(np.arctanh(0.99)), float(np.arctanh(-0.99)), 0.0, 0.0]], requires_grad=True)
    dist.proba_distribution(raw)
    th.testing.assert_close(location(dist).detach(), th.tensor([[0.99, -0.99]]))
    advantage = th.tensor([-1.0])  # a negative advantage for the action at the bound: move the location away
    loss = -(advantage * dist.log_prob(th.tensor([[1.0, -1.0]]))).sum()
    (grad,) = th.autograd.grad(loss, raw)
    assert (grad[0, :2].abs() > 1e-4).all(), grad
    # gradient descent moves the location away from the bounds
    assert grad[0, 0] > 0 and grad[0, 1] < 0


def test_beta_matches_torch_beta_with_the_jacobian():
    dist = BetaDistribution(SHIFTED)
    raw = th.tensor([[0.5, -1.0, 2.0, 0.1]])
    dist.proba_distribution(raw)
    concentration = 1.0 + th.nn.functional.softplus(raw)
    alpha, beta = concentration[:, :2], concentration[:, 2:]
    low, scale = th.tensor([-1.0, 0.0]), th.tensor([2.0, 4.0])
    actions = th.tensor([[0.3, 1.0]])
    u = (actions - low) / scale
    th.testing.assert_close(dist.log_prob(actions), (Beta(alpha, beta).log_prob(u) - th.log(scale)).sum(-1))
    th.testing.assert_close(dist.entropy(), (Beta(alpha, beta).entropy() + th.log(scale)).sum(-1))
    th.testing.assert_close(location(dist), low + scale * alpha / (alpha + beta))
    samples = th.stack([dist.sample() for _ in range(500)])
    assert (samples >= low).all() and (samples <= low + scale).all()


def test_beta_keeps_a_gradient_at_099_of_a_bound():
    dist = BetaDistribution(SYMMETRIC)
    # mean alpha / (alpha + beta) = 0.995 in u, i.e. 0.99 in action units
    raw = th.tensor([[np.log(np.expm1(198.0)), 0.0, 0.0, 0.0]], dtype=th.float32)
    raw[0, 2] = float(np.log(np.expm1(1e-6)))  # beta = 1 + softplus -> about 1
    raw.requires_grad_(True)
    dist.proba_distribution(raw)
    assert float(location(dist)[0, 0].detach()) == pytest.approx(0.99, abs=1e-3)
    (grad,) = th.autograd.grad(dist.log_prob(th.tensor([[0.999, 0.0]])).sum(), raw)
    assert float(grad[0, 0].abs()) > 0 and float(grad[0, 2].abs()) > 0


# ----- BEVPolicy's options -------------------------------------------------------------------------------------


@pytest.mark.parametrize("action_dist", ["bounded_normal", "beta"])
def test_bounded_policies_act_inside_the_bounds_and_explore_by_themselves(action_dist):
    model = LatentSWPPO(
        "BEVPolicy", lanekeep(), seed=0, **{**TINY, "policy_kwargs": dict(net_arch=[32], action_dist=action_dist)}
    )
    assert model.policy.action_dist_name == action_dist and not hasattr(model.policy, "log_std")
    assert model.exploration_noise == 0.0  # the distribution explores
    features = th.randn(64, model.policy.world_model.feature_dim)
    with th.no_grad():
        dist = model.policy.get_distribution(features)
        deterministic = model.policy._predict(features, deterministic=True)
    th.testing.assert_close(deterministic, dist.mode())
    if action_dist == "bounded_normal":
        th.testing.assert_close(deterministic, location(dist))  # the deterministic action is the location
    low, high = th.as_tensor(model.action_space.low), th.as_tensor(model.action_space.high)
    assert ((deterministic >= low) & (deterministic <= high)).all()


def test_max_std_caps_the_bounded_normal_std_and_survives_save_load(tmp_path):
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**TINY, "policy_kwargs": dict(net_arch=[32], max_std=0.5)})
    features = th.randn(256, model.policy.world_model.feature_dim)
    with th.no_grad():
        std = model.policy.get_distribution(features).distribution.stddev
    half = th.as_tensor((model.action_space.high - model.action_space.low) / 2)
    # the head's outputs start near 0: std = half * (0.4 * sigmoid(2) + 0.1) = 0.45 half ranges, and never above 0.5
    th.testing.assert_close(std / half, th.full_like(std, 0.4 * float(th.sigmoid(th.tensor(2.0))) + 0.1), atol=0.02, rtol=0)
    with th.no_grad():
        huge = model.policy.action_dist.proba_distribution(th.full((1, 4), 50.0)).distribution.stddev
    th.testing.assert_close(huge / half, th.full_like(huge, 0.5))
    model.save(tmp_path / "m.zip")
    loaded = LatentSWPPO.load(tmp_path / "m.zip", device="cpu")
    assert loaded.policy.max_std == 0.5 and loaded.policy.action_dist.max_std == 0.5
    with th.no_grad():
        th.testing.assert_close(loaded.policy.get_distribution(features).distribution.stddev, std)


def test_defaults_are_the_chosen_schedule():
    # the ablation's and the TrainMix runs' choice (docs/latent_swppo_results.md): bounded normal, per-minibatch advantages,
    # learning rate 1e-4, three world-model updates per actor update, 60 of them per 100 real steps, no entropy bonus
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, device="cpu")
    assert model.policy.action_dist_name == "bounded_normal" and model.advantage_scale == "minibatch"
    assert (model.learning_rate, model.n_steps, model.collect_interval, model.policy_update_interval) == (1e-4, 100, 60, 3)
    assert model.ent_coef == 0.0 and model.cost_rate_limit is None  # the paper's objective unless a limit is given
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **TINY)
    assert model.exploration_noise == 0.0 and model.policy.slow_critic is not None
    clipped = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**TINY, "policy_kwargs": dict(action_dist="clipped_gaussian")})
    assert clipped.exploration_noise == 0.1  # the clipped Gaussian keeps the noise it always had


@pytest.mark.parametrize(
    "normalize_advantage, advantage_scale, expected",
    [(True, None, "minibatch"), (False, None, "none"), (None, "minibatch", "minibatch"), (True, "minibatch", "minibatch")],
)
def test_normalize_advantage_maps_onto_advantage_scale(normalize_advantage, advantage_scale, expected):
    kwargs = dict(normalize_advantage=normalize_advantage, advantage_scale=advantage_scale)
    assert LatentSWPPO("BEVPolicy", lanekeep(), **TINY, **kwargs).advantage_scale == expected


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(normalize_advantage=True, advantage_scale="percentile"), "say two different things"),
        (dict(normalize_advantage=False, advantage_scale="minibatch"), "say two different things"),
        (dict(advantage_scale="popart"), "advantage_scale must be one of"),
        (dict(policy_kwargs=dict(action_dist="bounded_normal", bounded_mean=True)), "bounded_mean=True was given"),
        (dict(policy_kwargs=dict(action_dist="tanh_normal")), "action_dist must be one of"),
        (dict(slow_critic_rate=0.0), "slow_critic_rate must be in"),
        (dict(slow_critic_rate=0.1, policy_kwargs=dict(slow_critic=False)), "needs a policy with a slow critic"),
        (dict(policy_update_interval=0), "policy_update_interval must be an integer >= 1"),
        (dict(policy_kwargs=dict(action_dist="beta", max_std=0.5)), "caps the std of 'bounded_normal' only"),
        (dict(policy_kwargs=dict(max_std=0.05)), "max_std must be a number in"),
    ],
)
def test_conflicting_or_bad_options_name_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LatentSWPPO("BEVPolicy", lanekeep(), **{**TINY, **kwargs})


def test_bounded_distributions_need_finite_bounds():
    frames = spaces.Box(0, 255, (3, 32, 32), np.uint8)
    unbounded = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    with pytest.raises(ValueError, match="needs finite action bounds"):
        BEVPolicy(frames, unbounded, lambda _: 3e-4, world_model_kwargs=TINY_WM, action_dist="bounded_normal")


# ----- training options --------------------------------------------------------------------------------------------


def test_percentile_scale_divides_the_advantages_and_survives_save_load(tmp_path):
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, advantage_scale="percentile", **TINY)
    model.learn(192)
    low, high = model._return_percentiles
    assert high > low  # the EMA moved
    # one more update moves each EMA a RETURN_SCALE_RATE share of the way to the buffer's 5th / 95th percentile
    p5, p95 = np.percentile(model.imagination_buffer.returns, (5.0, 95.0))
    rate = model.RETURN_SCALE_RATE
    scale = model._update_return_scale()
    assert model._return_percentiles == pytest.approx((low + rate * (p5 - low), high + rate * (p95 - high)), rel=1e-9)
    assert scale == pytest.approx(model._return_percentiles[1] - model._return_percentiles[0], rel=1e-12)
    model.save(tmp_path / "m.zip")
    loaded = LatentSWPPO.load(tmp_path / "m.zip", device="cpu")
    assert loaded._return_percentiles == model._return_percentiles
    assert loaded.advantage_scale == "percentile" and loaded.normalize_advantage is None
    # the advantages the PPO loss sees are divided by max(1, S): imagine afresh, so that the PPO ratio is 1
    batch = model.replay_buffer.sample(model.sequence_batch_size, model.chunk_length)
    with th.no_grad():
        posterior = model.policy.world_model.compute_loss(batch).posterior
    model._imagine(posterior.detach(), batch)
    data = next(model.imagination_buffer.get(model.batch_size))
    model._return_percentiles = (0.0, 4.0)
    seen = []
    original = model.policy.evaluate_actions

    def spy(obs, actions):
        values, log_prob, entropy = original(obs, actions)
        log_prob.register_hook(lambda grad: seen.append(grad.clone()) or grad)
        return values, log_prob, entropy

    model.policy.evaluate_actions = spy
    loss, _ = model._policy_loss(data, 0.2, None)
    loss.backward()
    # d(-mean(w * A/S * ratio))/d(log_prob) at ratio 1 = -w * A / S / sum(w)
    expected = -data.weights * data.advantages / 4.0 / data.weights.sum()
    th.testing.assert_close(seen[0], expected, rtol=1e-4, atol=1e-6)


def test_policy_update_interval_counts_actor_updates():
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**TINY, "collect_interval": 4, "policy_update_interval": 2})
    model.learn(128)  # two train() calls (after 64 and 128 steps) of 4 world-model updates: 2 imaginations each
    assert model._n_world_model_updates == 8 and model._n_updates == 4


def test_on_policy_model_error_leaves_training_unchanged():
    # the measurement samples from the RNG; it runs on a forked RNG, so training is the same with it or without it
    def train(measure: bool) -> dict:
        th.manual_seed(0)
        model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **TINY)
        if not measure:
            model._on_policy_model_error = lambda: {}
        model.learn(192)
        return model, {k: v.clone() for k, v in model.policy.state_dict().items()}

    measured, with_it = train(True)
    _, without = train(False)
    assert any(key.startswith("diagnostics/onpolicy_") for key in measured.train_diagnostics)
    assert with_it.keys() == without.keys() and all(th.equal(with_it[k], without[k]) for k in with_it)


@pytest.mark.parametrize("algo", [LatentSWPPO, LatentPPO])
def test_diagnostics_of_every_update(algo):
    model = algo("BEVPolicy", lanekeep(), seed=0, **TINY)
    model.learn(192)
    diagnostics = model.train_diagnostics
    for d in range(2):
        for stat in ("loc_mean", "loc_p05", "loc_p95", "at_bound", "std", "entropy"):
            assert np.isfinite(diagnostics[f"diagnostics/action{d}_{stat}"])
        assert diagnostics[f"diagnostics/action{d}_loc_p05"] <= diagnostics[f"diagnostics/action{d}_loc_p95"]
        assert 0.0 <= diagnostics[f"diagnostics/action{d}_at_bound"] <= 1.0
    for key in ("return_scale", "actor_grad_norm_ppo", "onpolicy_imagined_return", "onpolicy_real_return"):
        assert np.isfinite(diagnostics[f"diagnostics/{key}"])
    # LatentPPO's barrier never reaches the actor, so there is no barrier gradient on it to report
    assert ("diagnostics/actor_grad_norm_barrier" in diagnostics) == (algo is LatentSWPPO)


def test_checkpoint_from_before_action_dist_loads_as_clipped_gaussian_and_acts_as_before():
    # saved by tests/data at commit d8cb456 (see tests/data/README.md): SB3's diagonal Gaussian, normalize_advantage
    model = LatentSWPPO.load(DATA / "latent_swppo_d8cb456.zip", device="cpu")
    assert model.policy.action_dist_name == "clipped_gaussian" and hasattr(model.policy, "log_std")
    assert model.advantage_scale == "minibatch" and model.exploration_noise == 0.1
    assert model.policy.slow_critic is None and model.slow_critic_rate is None
    # it updated the actor after every world-model update: the default of 3 since then does not reach it
    assert (
        model.policy_update_interval == 1
        and LatentSWPPO.load(DATA / "latent_swppo_d8cb456.zip", device="cpu", policy_update_interval=2).policy_update_interval
        == 2
    )
    recorded = np.load(DATA / "latent_swppo_d8cb456_actions.npz")
    state = None
    for frame, expected in zip(recorded["frames"], recorded["actions"], strict=True):
        action, state = model.predict(frame[None], state=state, deterministic=True)
        np.testing.assert_allclose(action[0], expected, rtol=0, atol=1e-6)


def test_a_saved_policy_update_interval_is_kept_on_load(tmp_path):
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**TINY, "policy_update_interval": 3})
    model.save(tmp_path / "m.zip")
    assert LatentSWPPO.load(tmp_path / "m.zip", device="cpu").policy_update_interval == 3
