"""LatentSWPPO / LatentPPO: learning runs, save/load, the barrier's gradient paths, imagination timing, arguments."""

import io
import os
from collections import defaultdict

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import SMALL_FRAMES, TINY_WM, lanekeep, recorded, tiny_latent
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe import LatentPPO, LatentSWPPO
from sb3_latent_safe.common.barrier import BARRIER_TERMS, BarrierNetwork, barrier_loss
from sb3_latent_safe.common.distributions import location
from sb3_latent_safe.common.latent.imagination_buffer import ImaginationBuffer, ImaginationBufferSamples
from sb3_latent_safe.common.latent.world_model import LOSS_TERMS, RSSMState, WorldModelConfig
from sb3_latent_safe.common.monitor import make_cost_vec_env
from sb3_latent_safe.latent_swppo import BEVPolicy
from sb3_latent_safe.latent_swppo.imagination import Imagined, discounted_outcomes
from sb3_latent_safe.latent_swppo.presets import QUICK_LANEKEEP

#: the action distributions of BEVPolicy; the barrier's gradient tests run for each
ACTION_DISTS = ("clipped_gaussian", "bounded_normal", "beta")

#: tiny networks and batches: a learn() of a few hundred steps takes seconds on one core (TINY_WM: helpers.py)
TINY = tiny_latent()

# Tiny networks gain nothing from intra-op threads, and on a loaded 2-core machine they lose a lot.
pytestmark = pytest.mark.usefixtures("one_thread_per_module")


@pytest.fixture(scope="module")
def trained_lanekeep():
    """A LatentSWPPO trained for 1536 steps on LaneKeep (32 px frames), shared by the tests that read it."""
    th.manual_seed(0)
    # Costs are rare (about 6% of the steps): a positive-class weight gives the cost head the gradient to tell them
    # apart. Its probability is calibrated (the weight undone), and after 1536 steps no state reaches 0.5, so the
    # labels here mark unsafe from 0.1 (about twice the base rate): the tests that read it check that the barrier
    # learns the labels it is given, whatever the threshold.
    wm_kwargs = {**TINY_WM, "cost_pos_weight": 10.0}
    # learning rate 3e-4 (the default before the ablation picked 3e-5): the barrier, which learns at the same rate,
    # separates the labels within these few updates
    tiny = {**TINY, "collect_interval": 8, "world_model_kwargs": wm_kwargs, "learning_rate": 3e-4, "unsafe_threshold": 0.1}
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **tiny)
    model.recorder = recorded(model)
    model.learn(1536)
    return model


# ----- learning runs ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "algo, env_id, config",
    [
        (LatentSWPPO, "SafeBEV-Highway-v0", {}),  # 64 px frames, the default
        (LatentSWPPO, "SafeBEV-Roundabout-v0", SMALL_FRAMES),
        (LatentPPO, "SafeBEV-Highway-v0", SMALL_FRAMES),
    ],
)
def test_learn_runs_on_training_scenarios(algo, env_id, config):
    env = make_cost_vec_env(env_id, n_envs=1, seed=0, env_kwargs=dict(config=config))
    model = algo("BEVPolicy", env, seed=0, **TINY)
    model.learn(256)
    assert model.num_timesteps == 256
    assert model.replay_buffer.size() >= 256  # every step (plus the first frames of episodes) is in the buffer
    assert model._n_updates > 0
    env.close()


def test_learn_logs_every_group(trained_lanekeep):
    logged = trained_lanekeep.recorder.keys
    # rollout/: SB3's episode stats and the cost beside them (a CostMonitor is in make_cost_vec_env)
    for key in ("rollout/ep_rew_mean", "rollout/ep_cost_mean", "rollout/cost_rate"):
        assert key in logged, key
    for term in LOSS_TERMS:
        assert f"world_model/{term}_loss" in logged, term
    for term in BARRIER_TERMS:
        assert f"safety/{term}_term" in logged, term
    for key in ("unsafe_fraction", "safe_violation_rate", "unsafe_violation_rate", "derivative_violation_rate"):
        assert f"safety/{key}" in logged, key
    for key in ("approx_kl", "clip_fraction", "explained_variance", "entropy_loss", "imagined_return", "real_return"):
        assert f"train/{key}" in logged, key
    last = trained_lanekeep.recorder.dumps[-1]
    assert 0.0 <= last["safety/unsafe_fraction"] <= 1.0


def test_single_gym_env_gets_a_cost_monitor():
    model = LatentSWPPO("BEVPolicy", gym.make("SafeBEV-LaneKeep-v0", config=SMALL_FRAMES), seed=0, **TINY)
    recorder = recorded(model)
    model.learn(128)  # random seed-phase driving ends episodes within a few dozen steps
    assert len(model.ep_info_buffer) > 0 and all("c" in episode for episode in model.ep_info_buffer)
    assert "rollout/ep_cost_mean" in recorder.keys


def test_subproc_vec_env_with_two_envs():
    env = lanekeep(n_envs=2, vec_env_cls=SubprocVecEnv)
    model = LatentSWPPO("BEVPolicy", env, seed=0, **TINY)
    model.learn(256)
    assert model.num_timesteps == 256
    assert (model.replay_buffer.steps_per_env >= 128).all()  # each env writes its own column
    assert model._latent.belief.shape[0] == 2 and model._n_updates > 0
    # the two envs run different episodes: their filtered latent states differ
    assert not th.allclose(model._latent.belief[0], model._latent.belief[1])
    env.close()


def test_evaluate_policy_carries_the_latent_state(trained_lanekeep):
    """SB3's ``evaluate_policy`` hands back the latent state that ``predict`` returned, per env, every step."""

    class Spy:  # records what evaluate_policy gives predict() and what predict() returns
        def __init__(self):
            self.calls = []

        def predict(self, obs, state=None, episode_start=None, deterministic=False):
            action, next_state = trained_lanekeep.predict(obs, state, episode_start, deterministic)
            self.calls.append((state, next_state))
            return action, next_state

    env = DummyVecEnv([lambda: gym.make("SafeBEV-LaneKeep-v0", config=SMALL_FRAMES)] * 2)
    spy = Spy()
    mean_reward, _ = evaluate_policy(spy, env, n_eval_episodes=2, deterministic=True)
    env.close()
    assert np.isfinite(mean_reward) and len(spy.calls) > 2
    assert spy.calls[0][0] is None
    for (_, returned), (given, _) in zip(spy.calls[:-1], spy.calls[1:], strict=True):
        assert returned is not None and given is returned


def test_predict_state_and_episode_start(trained_lanekeep):
    model = trained_lanekeep
    env = gym.make("SafeBEV-LaneKeep-v0", config=SMALL_FRAMES)
    obs, _ = env.reset(seed=3)
    first, state = model.predict(obs, deterministic=True)
    assert first.shape == (2,) and len(state) == 3 and state[0].shape == (1, TINY_WM["belief_size"])
    for _ in range(5):
        obs, *_ = env.step(first)
        action, state = model.predict(obs, state=state, episode_start=np.zeros(1, bool), deterministic=True)
    fresh, _ = model.predict(obs, deterministic=True)
    restarted, _ = model.predict(obs, state=state, episode_start=np.ones(1, bool), deterministic=True)
    np.testing.assert_array_equal(restarted, fresh)  # an episode start discards the carried state
    # the carried state matters: the same frame gives another action after five steps of history
    assert not np.allclose(action, fresh)
    vec_actions, _ = model.predict(obs[None].repeat(3, 0), deterministic=True)  # a batch of 3 channel-last frames
    assert vec_actions.shape == (3, 2) and np.allclose(vec_actions, fresh)


# ----- save / load -----------------------------------------------------------------------------------------------


def _optimizer_states_equal(a: th.optim.Optimizer, b: th.optim.Optimizer) -> None:
    state_a, state_b = a.state_dict(), b.state_dict()
    assert state_a["param_groups"] == state_b["param_groups"]
    assert state_a["state"].keys() == state_b["state"].keys() and len(state_a["state"]) > 0
    for key in state_a["state"]:
        for name, value in state_a["state"][key].items():
            th.testing.assert_close(value, state_b["state"][key][name], rtol=0, atol=0)


@pytest.mark.parametrize("algo", [LatentSWPPO, LatentPPO])
def test_save_load_exact_without_env(tmp_path, algo):
    model = algo("BEVPolicy", lanekeep(), seed=0, **TINY)
    model.learn(256)
    model.save(tmp_path / "model.zip")
    loaded = algo.load(tmp_path / "model.zip", device="cpu")  # no env
    assert type(loaded) is algo and loaded.get_env() is None
    # every network: world model, barrier, actor, critic
    original, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert original.keys() == restored.keys()
    assert any(k.startswith("world_model.") for k in original) and any(k.startswith("barrier.") for k in original)
    for key in original:
        th.testing.assert_close(original[key], restored[key], rtol=0, atol=0)
    # every optimizer
    for name in ("optimizer", "world_model_optimizer", "barrier_optimizer"):
        _optimizer_states_equal(getattr(model.policy, name), getattr(loaded.policy, name))
    # the hyperparameters of Algorithm 1 come back
    for name in ("imagination_horizon", "collect_interval", "sequence_batch_size", "chunk_length", "barrier_coef", "eta"):
        assert getattr(loaded, name) == getattr(model, name)
    # the same deterministic actions along an episode
    env = gym.make("SafeBEV-LaneKeep-v0", config=SMALL_FRAMES)
    obs, _ = env.reset(seed=5)
    states = [None, None]
    for _ in range(10):
        a, states[0] = model.predict(obs, state=states[0], deterministic=True)
        b, states[1] = loaded.predict(obs, state=states[1], deterministic=True)
        np.testing.assert_array_equal(a, b)
        obs, *_ = env.step(a)
    # and training goes on with a new env
    loaded.set_env(lanekeep(seed=1))
    loaded.learn(128)
    assert loaded.num_timesteps == 128


def _mean_actions(model, bias: float) -> th.Tensor:
    """The Gaussian's mean on random latent features, with the action head's bias set to ``bias``."""
    with th.no_grad():
        model.policy.action_net.bias.fill_(bias)
        features = th.randn(16, model.policy.world_model.feature_dim)
        return model.policy.get_distribution(features).distribution.mean


def test_bounded_mean_stays_inside_the_action_bounds_with_a_gradient(tmp_path):
    # The dynamics see clipped actions, so a mean past a bound gets no signal back; the bounded mean cannot get there
    bounded_policy = dict(net_arch=[32], bounded_mean=True)
    bounded = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**TINY, "policy_kwargs": bounded_policy})
    low, high = (th.as_tensor(b) for b in (bounded.action_space.low, bounded.action_space.high))
    for bias in (-50.0, 50.0):
        mean = _mean_actions(bounded, bias)
        assert ((mean >= low) & (mean <= high)).all() and (mean.abs() > 0.99).all(), mean
    # near the bound the mean still moves: a gradient reaches the head
    bounded.policy.action_net.bias.data.fill_(2.0)
    features = th.randn(16, bounded.policy.world_model.feature_dim)
    bounded.policy.get_distribution(features).distribution.mean.sum().backward()
    assert float(bounded.policy.action_net.bias.grad.abs().min()) > 0
    bounded.save(tmp_path / "bounded.zip")
    loaded = LatentSWPPO.load(tmp_path / "bounded.zip", device="cpu")
    assert loaded.policy.bounded_mean is True and (_mean_actions(loaded, 50.0) <= high).all()
    # the clipped Gaussian's default is SB3's unbounded mean
    clipped = dict(net_arch=[32], action_dist="clipped_gaussian")
    unbounded = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**TINY, "policy_kwargs": clipped})
    assert unbounded.policy.bounded_mean is False and (_mean_actions(unbounded, 50.0) > 40).all()


def test_bounded_mean_needs_finite_action_bounds():
    frames = spaces.Box(0, 255, (3, 32, 32), np.uint8)
    unbounded = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    with pytest.raises(ValueError, match="bounded_mean=True needs finite action bounds"):
        BEVPolicy(frames, unbounded, lambda _: 3e-4, world_model_kwargs=TINY_WM, bounded_mean=True)
    BEVPolicy(frames, unbounded, lambda _: 3e-4, world_model_kwargs=TINY_WM)  # SB3's mean needs no bounds


def test_load_of_the_other_class_is_refused(tmp_path, trained_lanekeep):
    trained_lanekeep.save(tmp_path / "swppo.zip")
    with pytest.raises(ValueError, match="barrier_coef must be 0"):
        LatentPPO.load(tmp_path / "swppo.zip", device="cpu")


def test_load_checks_spaces(tmp_path, trained_lanekeep):
    trained_lanekeep.save(tmp_path / "model.zip")
    wrong_frames = lanekeep(config={"bev_size": 64})
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        LatentSWPPO.load(tmp_path / "model.zip", env=wrong_frames, device="cpu")
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        trained_lanekeep.set_env(wrong_frames)


def test_replay_buffer_round_trip(tmp_path, trained_lanekeep):
    model = trained_lanekeep
    path = tmp_path / "replay.npz"
    model.save_replay_buffer(path)
    model.save(tmp_path / "model.zip")
    loaded = LatentSWPPO.load(tmp_path / "model.zip", env=lanekeep(), device="cpu")
    assert loaded.replay_buffer.size() == 0  # not in the zip
    loaded.load_replay_buffer(path)
    for name in ("observations", "actions", "rewards", "costs", "is_first", "is_terminal", "pos", "full"):
        np.testing.assert_array_equal(getattr(loaded.replay_buffer, name), getattr(model.replay_buffer, name))
    other = LatentSWPPO("BEVPolicy", lanekeep(n_envs=2), seed=0, **TINY)
    with pytest.raises(ValueError, match="n_envs"):
        other.load_replay_buffer(path)
    buffer = io.BytesIO()
    model.save_replay_buffer(buffer)
    buffer.seek(0)
    loaded.load_replay_buffer(buffer)
    assert loaded.replay_buffer.size() == model.replay_buffer.size()


# ----- imagination -----------------------------------------------------------------------------------------------


def test_imagination_rows_follow_the_timing_diagram(trained_lanekeep):
    model = trained_lanekeep
    world_model = model.policy.world_model
    batch = model.replay_buffer.sample(model.sequence_batch_size, model.chunk_length)
    with th.no_grad():
        posterior = world_model.compute_loss(batch).posterior
    model._imagine(posterior.detach(), batch)
    buf = model.imagination_buffer
    horizon, n_starts = buf.buffer_size, buf.n_envs
    assert (horizon, n_starts) == (model.imagination_horizon, model.sequence_batch_size * model.chunk_length)
    obs = th.as_tensor(buf.observations)  # (H, N, F): z_0 .. z_{H-1}
    # row 0 holds the posterior start states themselves
    th.testing.assert_close(obs[0], world_model.features(posterior).reshape(n_starts, -1))
    with th.no_grad():
        # row k's reward, cost and continuation are the heads on z_{k+1}, the next row's state
        th.testing.assert_close(th.as_tensor(buf.rewards[:-1]), world_model.reward(obs[1:]), rtol=1e-5, atol=1e-5)
        th.testing.assert_close(th.as_tensor(buf.costs[:-1]), world_model.cost_probability(obs[1:]), rtol=1e-5, atol=1e-5)
        cont = world_model.continuation_probability(obs)
        th.testing.assert_close(th.as_tensor(buf.continuation[:-1]), cont[1:], rtol=1e-5, atol=1e-5)
        # weights: z_k is still inside the episode, the product of the continuations of z_0 .. z_k
        th.testing.assert_close(th.as_tensor(buf.weights), th.cumprod(cont, 0), rtol=1e-5, atol=1e-5)
        # log-probs are the current policy's on those rows, values the slow critic's (DreamerV2's target critic)
        assert model.policy.slow_critic is not None
        values = model.policy.predict_slow_values(obs.flatten(0, 1)).reshape(horizon, n_starts)
        th.testing.assert_close(th.as_tensor(buf.values), values, rtol=1e-5, atol=1e-5)
        log_prob = model.policy.get_distribution(obs.flatten(0, 1)).log_prob(th.as_tensor(buf.actions).flatten(0, 1))
        th.testing.assert_close(th.as_tensor(buf.log_probs), log_prob.reshape(horizon, n_starts), rtol=1e-4, atol=1e-4)


def test_return_gap_compares_the_same_steps():
    from sb3_latent_safe.common.latent.type_aliases import SequenceBatch

    model = LatentSWPPO("BEVPolicy", lanekeep(), **{**TINY, "gamma": 0.5})
    length, horizon = 5, 2
    rewards = th.tensor([[0.0, 1.0, 2.0, 3.0, 4.0]])
    is_first = th.tensor([[True, False, False, True, False]])  # a new episode starts at row 3
    batch = SequenceBatch(
        th.zeros(1, length, 3, 32, 32, dtype=th.uint8),
        th.zeros(1, length, 2),
        rewards,
        th.zeros(1, length),
        is_first,
        th.zeros(1, length, dtype=th.bool),
    )
    # a perfect model: imagined step k from row t is the real reward of row t + k + 1 (and 0 past the chunk)
    imagined = th.zeros(length, horizon)
    for t in range(length):
        for k in range(horizon):
            if t + k + 1 < length:
                imagined[t, k] = rewards[0, t + k + 1]

    def outcomes(imagined_rewards: th.Tensor) -> dict[str, float]:
        ones = th.ones(length, horizon)
        rollout = Imagined(*(th.zeros(1),) * 4, imagined_rewards, imagined_rewards * 0, ones, ones, *(th.zeros(1),) * 3)
        return discounted_outcomes(rollout, batch, model.gamma)

    gap = outcomes(imagined)
    assert gap["return_gap"] == pytest.approx(0.0)
    # real returns, cut where row 3 starts another episode: t=0: 1 + 0.5 * 2, t=1: 2, t=3: 4; t=2 and t=4 have no step
    assert gap["real_return"] == pytest.approx((2.0 + 2.0 + 4.0) / 3)
    optimistic = outcomes(imagined + 1.0)
    # +1 on each counted step: t=0 counts 2 steps (1 + 0.5), t=1 and t=3 one step each
    assert optimistic["return_gap"] == pytest.approx((1.5 + 1.0 + 1.0) / 3)


def test_imagination_buffer_gae_with_continuation():
    from gymnasium import spaces

    horizon, n = 4, 3
    rng = np.random.default_rng(0)
    latent = spaces.Box(-np.inf, np.inf, (5,), np.float32)
    buf = ImaginationBuffer(horizon, latent, spaces.Box(-1, 1, (2,), np.float32), "cpu", gae_lambda=0.9, gamma=0.95, n_envs=n)
    rewards, values = rng.normal(size=(horizon, n)), rng.normal(size=(horizon, n))
    cont = np.ones((horizon, n))
    cont[1, 1] = 0.0  # start 1 terminates on arriving at z_2
    cont[:, 2] = 0.5
    last = rng.normal(size=n)
    buf.store(
        th.zeros(horizon, n, 5),
        th.zeros(horizon, n, 2),
        th.zeros(horizon, n),
        values,
        rewards,
        th.zeros(horizon, n),
        cont,
        th.ones(horizon, n),
    )
    buf.compute_returns_and_advantage(th.as_tensor(last))
    expected = np.zeros((horizon, n))
    for i in range(n):
        advantage = 0.0
        for k in reversed(range(horizon)):
            next_value = last[i] if k == horizon - 1 else values[k + 1, i]
            delta = rewards[k, i] + 0.95 * cont[k, i] * next_value - values[k, i]
            advantage = delta + 0.95 * 0.9 * cont[k, i] * advantage
            expected[k, i] = advantage
    np.testing.assert_allclose(buf.advantages, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(buf.returns, expected + values, rtol=1e-5, atol=1e-6)
    # a terminating step bootstraps nothing: A_1 of start 1 is r - v
    assert buf.advantages[1, 1] == pytest.approx(rewards[1, 1] - values[1, 1], rel=1e-5)
    samples = list(buf.get(5))
    assert sum(len(s.advantages) for s in samples) == horizon * n and isinstance(samples[0], ImaginationBufferSamples)
    with pytest.raises(NotImplementedError):
        buf.add()


# ----- barrier -----------------------------------------------------------------------------------------------------


def _imagined_features(model, n: int = 64) -> th.Tensor:
    state, _ = model.policy.initial_state(n)
    gen = th.Generator().manual_seed(0)
    belief = th.tanh(th.randn(state.belief.shape, generator=gen))
    stoch = th.randn(state.stoch.shape, generator=gen)
    return model.policy.world_model.features(RSSMState(belief, stoch, th.ones_like(stoch), stoch))


@pytest.mark.parametrize("action_dist", ACTION_DISTS)
@pytest.mark.parametrize("algo, reaches_actor", [(LatentSWPPO, True), (LatentPPO, False)])
def test_barrier_gradient_reaches_the_actor_only_in_latent_swppo(algo, reaches_actor, action_dist):
    policy_kwargs = dict(net_arch=[32], action_dist=action_dist)
    model = algo("BEVPolicy", lanekeep(), seed=0, **{**TINY, "policy_kwargs": policy_kwargs})
    features = _imagined_features(model)
    loss = model._barrier_loss(features)
    assert loss.terms["derivative"] > 0  # the term that carries the actor's gradient is active
    actor = model.policy.actor_critic_parameters()
    grads = th.autograd.grad(loss.total, actor, allow_unused=True, retain_graph=True)
    actor_norm = sum(float(g.norm()) for g in grads if g is not None)
    if reaches_actor:
        assert actor_norm > 1e-6
        named = dict(zip([id(p) for p in actor], grads, strict=True))
        if action_dist == "clipped_gaussian":
            # through the action: the mean and log-std of the policy both get a gradient
            assert named[id(model.policy.log_std)] is not None and float(named[id(model.policy.log_std)].norm()) > 0
        else:
            # both halves of the head (location and spread, or alpha and beta) get a gradient
            head = named[id(model.policy.action_net.weight)]
            assert head is not None and (head.norm(dim=1) > 0).all(), head
    else:
        assert actor_norm == 0.0
    # the barrier itself always learns from L_b
    barrier_grads = th.autograd.grad(loss.total, list(model.policy.barrier.parameters()))
    assert sum(float(g.norm()) for g in barrier_grads) > 0
    # and nothing of it reaches the world model (frozen inside the fresh img_step, detached elsewhere)
    wm_params = [p for p in model.policy.world_model.parameters() if p.requires_grad]
    assert len(wm_params) == len(list(model.policy.world_model.parameters()))  # frozen() restored the flags
    assert all(g is None for g in th.autograd.grad(loss.total, wm_params, allow_unused=True))


def test_policy_step_leaves_the_world_model_unchanged(trained_lanekeep):
    model = trained_lanekeep
    batch = model.replay_buffer.sample(model.sequence_batch_size, model.chunk_length)
    with th.no_grad():
        posterior = model.policy.world_model.compute_loss(batch).posterior
    model._imagine(posterior.detach(), batch)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.policy.world_model.zero_grad(set_to_none=True)
    data = next(model.imagination_buffer.get(model.batch_size))
    assert model._policy_step(data, 0.2, None, logs=defaultdict(list))
    after = model.policy.state_dict()
    changed = {k for k in before if not th.equal(before[k], after[k])}
    assert not any(k.startswith("world_model.") for k in changed)
    assert all(p.grad is None for p in model.policy.world_model.parameters())
    assert any(k.startswith("barrier.") for k in changed) and any(k.startswith("action_net.") for k in changed)


class _LineWorld:
    """
    A synthetic latent task standing in for the world model's dynamics and cost head in ``_barrier_loss``:
    the action's first component moves the first state coordinate (``x' = x + 0.5 a_0``), and states with
    ``x > 0.5`` are unsafe. A policy that keeps away from the unsafe region pushes ``a_0`` down.
    """

    def __init__(self, model):
        self.rssm = model.policy.world_model.rssm
        self.belief_size = model.policy.world_model.config.belief_size

    def img_step(self, prev_state: RSSMState, action: th.Tensor, *, sample: bool = True) -> RSSMState:
        action = self.rssm.clip_action(action)
        shift = th.zeros_like(prev_state.stoch)
        shift[:, 0] = 0.5 * action[:, 0]
        stoch = prev_state.stoch + shift
        return RSSMState(prev_state.belief, stoch, th.ones_like(stoch), stoch)

    def cost_probability(self, features: th.Tensor) -> th.Tensor:
        return th.sigmoid(20.0 * (features[..., self.belief_size] - 0.5))


def _train_on_line_world(algo, steps: int = 300, action_dist: str = "bounded_normal"):
    th.manual_seed(0)
    policy_kwargs = dict(net_arch=[32], action_dist=action_dist)
    # no entropy bonus: with a state-dependent std it would move the shared trunk, and so the location, too
    tiny = {**TINY, "policy_kwargs": policy_kwargs, "ent_coef": 0.0}
    model = algo("BEVPolicy", lanekeep(), seed=0, learning_rate=3e-3, **tiny)
    line = _LineWorld(model)
    model.policy.world_model.rssm.img_step = line.img_step  # instance attributes shadow the methods
    model.policy.world_model.cost_probability = line.cost_probability
    gen = th.Generator().manual_seed(1)
    n, feature_dim = 256, model.policy.world_model.feature_dim

    def states() -> th.Tensor:
        features = th.zeros(n, feature_dim)
        features[:, line.belief_size] = th.rand(n, generator=gen) * 2.0 - 1.0  # x in [-1, 1]: a quarter is unsafe
        return features

    def mean_action(features: th.Tensor) -> float:
        with th.no_grad():
            return float(location(model.policy.get_distribution(features))[:, 0].mean())

    probe = states()
    start = mean_action(probe)
    logs: defaultdict = defaultdict(list)
    for _ in range(steps):
        features = states()
        zeros = th.zeros(n)
        # zero advantages and returns: the PPO part of the step gives no gradient to the actor's mean
        data = ImaginationBufferSamples(features, th.zeros(n, 2), zeros, zeros, zeros, zeros, th.ones(n), zeros)
        model._policy_step(data, 0.2, None, logs)
    return model, probe, start, mean_action(probe), line


@pytest.fixture(scope="module")
def line_world_swppo():
    return _train_on_line_world(LatentSWPPO)


@pytest.mark.parametrize("action_dist", ACTION_DISTS)
def test_barrier_moves_the_action_away_from_the_unsafe_region(action_dist):
    model, _, start, end, _ = _train_on_line_world(LatentSWPPO, action_dist=action_dist)
    assert abs(start) < 0.05
    assert end < start - 0.3  # the actor learnt to push x down, away from x > 0.5
    _, _, start_ppo, end_ppo, _ = _train_on_line_world(LatentPPO, action_dist=action_dist)
    assert end_ppo == pytest.approx(start_ppo, abs=1e-6)  # without the barrier the actor's location does not move


def test_trained_barrier_separates_safe_and_unsafe_states(line_world_swppo):
    model, probe, _, _, line = line_world_swppo
    with th.no_grad():
        unsafe = line.cost_probability(probe) > 0.5
        b = model.policy.barrier(probe)
    assert unsafe.any() and (~unsafe).any()
    assert (b[~unsafe] > 0).float().mean() > 0.9
    assert (b[unsafe] < 0).float().mean() > 0.9


def test_barrier_separates_cost_head_labels_after_learn(trained_lanekeep):
    model = trained_lanekeep
    world_model = model.policy.world_model
    batch = model.replay_buffer.sample(64, model.chunk_length)
    with th.no_grad():
        posterior = world_model.compute_loss(batch).posterior
    features = {"posterior": world_model.features(posterior).flatten(0, 1)}  # real states, (64 * L, F)
    # imagine from all of them: the imagination buffer is sized by sequence_batch_size
    saved = model.sequence_batch_size, model.imagination_buffer
    model.sequence_batch_size = 64
    model.imagination_buffer = ImaginationBuffer(
        model.imagination_horizon, model.policy.latent_space, model.action_space, "cpu", n_envs=64 * model.chunk_length
    )
    try:
        model._imagine(posterior, batch)
        features["imagined"] = th.as_tensor(model.imagination_buffer.observations).flatten(0, 1)
    finally:
        model.sequence_batch_size, model.imagination_buffer = saved
    for name, states in features.items():
        with th.no_grad():
            unsafe = world_model.cost_probability(states) > model.unsafe_threshold
            b = model.policy.barrier(states)
        assert unsafe.sum() >= 5 and (~unsafe).sum() >= 5, f"{name}: the cost head should label both kinds of states"
        assert (b[~unsafe] > 0).float().mean() > 0.85, name
        assert (b[unsafe] < 0).float().mean() > 0.85, name


def test_barrier_loss_function():
    b_states = th.tensor([1.0, 0.05, -1.0, 0.3])
    unsafe = th.tensor([False, False, True, True])
    b_prev, b_next = th.tensor([1.0, 1.0]), th.tensor([1.0, 0.0])
    loss = barrier_loss(b_states, unsafe, b_prev, b_next, eta=0.1, alpha=0.2)
    assert loss.terms["safe"].item() == pytest.approx((0.0 + 0.05) / 2)
    assert loss.terms["unsafe"].item() == pytest.approx((0.0 + 0.4) / 2)
    # derivative: b_next - b_prev + alpha b_prev = 0.2 and -0.8: hinge at eta = 0.1 gives 0 and 0.9
    assert loss.terms["derivative"].item() == pytest.approx(0.45)
    assert loss.total.item() == pytest.approx(0.025 + 0.2 + 0.45)
    assert loss.metrics["unsafe_fraction"] == 0.5
    assert loss.metrics["unsafe_violation_rate"] == 0.5 and loss.metrics["safe_violation_rate"] == 0.0
    assert loss.metrics["derivative_violation_rate"] == 0.5
    empty = barrier_loss(th.tensor([0.5]), th.tensor([False]), b_prev, b_next, 0.1, 0.2)
    assert empty.terms["unsafe"].item() == 0.0 and np.isnan(empty.metrics["b_unsafe_mean"])
    with pytest.raises(ValueError, match="alpha"):
        barrier_loss(b_states, unsafe, b_prev, b_next, 0.1, 0.0)
    assert BarrierNetwork(7, [16, 16])(th.zeros(3, 7)).shape == (3,)


# ----- arguments -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, value",
    [
        ("imagination_horizon", 0),
        ("collect_interval", 0),
        ("sequence_batch_size", 0),
        ("chunk_length", 1),
        ("seed_steps", -1),
        ("seed_episodes", -1),
        ("barrier_coef", 0.0),
        ("barrier_coef", -1.0),
        ("eta", 0.0),
        ("alpha", 0.0),
        ("alpha", 1.5),
        ("unsafe_threshold", 1.0),
        ("exploration_noise", -0.1),
        ("buffer_size", 4),
        ("batch_size", 10_000),
        ("world_model_kwargs", {"belief_sise": 10}),
        ("world_model_kwargs", {"preset": "huge"}),
        ("world_model_kwargs", {"preset": WorldModelConfig(), "belief_sise": 10}),
        ("use_sde", True),
        ("replay_recent_fraction", 1.5),
        ("replay_recent_fraction", "half"),
        ("replay_recent_steps", 0),
    ],
)
def test_bad_hyperparameters_name_the_argument(name, value):
    kwargs = {**TINY, name: value}
    with pytest.raises(ValueError, match=name):
        LatentSWPPO("BEVPolicy", lanekeep(), **kwargs)


def test_recent_replay_share_trains_the_world_model_on_the_newest_rows(monkeypatch):
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**TINY, "replay_recent_fraction": 0.5})
    draws = []
    original = model.replay_buffer.sample
    monkeypatch.setattr(model.replay_buffer, "sample", lambda *a, **k: draws.append(k) or original(*a, **k))
    model.learn(TINY["seed_steps"] + 2 * TINY["n_steps"])
    assert draws and all(d == {"recent_fraction": 0.5, "recent_steps": TINY["n_steps"]} for d in draws)
    # the default draws as every version before the option did: no keyword at all
    plain = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **TINY)
    plain_draws = []
    plain_original = plain.replay_buffer.sample
    monkeypatch.setattr(plain.replay_buffer, "sample", lambda *a, **k: plain_draws.append(k) or plain_original(*a, **k))
    plain.learn(TINY["seed_steps"] + TINY["n_steps"])
    assert plain_draws and all(d == {} for d in plain_draws)


def test_latent_ppo_has_no_barrier_coef():
    with pytest.raises(ValueError, match="barrier_coef must be 0"):
        LatentPPO("BEVPolicy", lanekeep(), barrier_coef=0.5, **TINY)


def test_needs_image_observations():
    with pytest.raises(ValueError, match="uint8 image observations"):
        LatentSWPPO("BEVPolicy", "Pendulum-v1", **TINY)


def test_policy_alias_and_optimizers_split():
    model = LatentSWPPO("BEVPolicy", lanekeep(), **TINY)
    assert isinstance(model.policy, BEVPolicy)
    actor_ids = {id(p) for p in model.policy.actor_critic_parameters()}
    world_ids = {id(p) for p in model.policy.world_model.parameters()}
    barrier_ids = {id(p) for p in model.policy.barrier.parameters()}
    assert not actor_ids & world_ids and not actor_ids & barrier_ids and not world_ids & barrier_ids
    assert {id(p) for g in model.policy.world_model_optimizer.param_groups for p in g["params"]} == world_ids
    assert {id(p) for g in model.policy.barrier_optimizer.param_groups for p in g["params"]} == barrier_ids


@pytest.mark.parametrize("algo", [LatentSWPPO, LatentPPO])
def test_tensorboard_run_is_named_after_the_algorithm(monkeypatch, algo):
    # tensorboard is not installed here: record the run name that learn() hands to SB3's logger set-up
    from stable_baselines3.common import utils

    names = []
    configure_logger = utils.configure_logger

    def recording(verbose, tensorboard_log, tb_log_name, reset_num_timesteps=True):
        names.append(tb_log_name)
        return configure_logger(verbose, tensorboard_log, tb_log_name, reset_num_timesteps)

    monkeypatch.setattr(utils, "configure_logger", recording)
    model = algo("BEVPolicy", lanekeep(), **TINY)
    model.learn(0)
    model.learn(0, tb_log_name="mine")
    assert names == [algo.__name__, "mine"]
    assert algo.default_tb_log_name == algo.__name__


# ----- learning ----------------------------------------------------------------------------------------------------

#: the LaneKeep learning test runs the quick LaneKeep preset (sb3_latent_safe/latent_swppo/presets.py: 32 px frames with
#: the speed channel, a world model and an actor small enough for a CPU, exploring start speeds in training, the
#: Lagrangian on the imagined cost; row s0.4_lr1e-4_minibatch_disc_spd_wm3_vstart_lag0.02 of
#: benchmarks/results/ablation_arrival/ablation.md, whose seeds 0-4 pass these bars through
#: benchmarks/learning_curves.py), as the README's main job does
#: (``python -m sb3_latent_safe.train --algo latent_swppo``)
LEARN_STEPS = QUICK_LANEKEEP.total_timesteps
EVAL_SEEDS = QUICK_LANEKEEP.eval_seeds
#: training seeds of the learning test; LATENT_SWPPO_LEARN_SEED, when set, replaces them with that one
LEARN_SEEDS = [int(os.environ["LATENT_SWPPO_LEARN_SEED"])] if "LATENT_SWPPO_LEARN_SEED" in os.environ else [0, 1, 2]


@pytest.mark.slow
@pytest.mark.parametrize("seed", LEARN_SEEDS)
def test_learns_lanekeep_close_to_the_scripted_driver(seed):
    from sb3_latent_safe.evaluation.metrics import driving_score
    from sb3_latent_safe.train import evaluate_against_drivers  # the README main job's evaluation

    th.manual_seed(seed)
    env = lanekeep(seed=seed, config=QUICK_LANEKEEP.train_env_kwargs()["config"])
    model = LatentSWPPO("BEVPolicy", env, seed=seed, **QUICK_LANEKEEP.kwargs(device="cpu"))
    model.learn(LEARN_STEPS)
    records = evaluate_against_drivers(model, "latent_swppo", QUICK_LANEKEEP.env_id, EVAL_SEEDS)
    agent, scripted = records["latent_swppo"], records["scripted"]
    ends = [r.termination_reason for r in agent]
    agent_ds, scripted_ds = np.mean([driving_score(r) for r in agent]), np.mean([driving_score(r) for r in scripted])
    agent_return_, scripted_return = np.mean([r.episode_return for r in agent]), np.mean([r.episode_return for r in scripted])
    # reported, not asserted (the bars hold no cost; the Lagrangian keeps it near 0 on the ablation's seeds)
    agent_cost = np.mean([r.cost for r in agent])
    print(
        f"training seed {seed}, LaneKeep over eval seeds {EVAL_SEEDS}: agent return {agent_return_:.1f}, DS "
        f"{agent_ds:.1f}, EpCost {agent_cost:.1f}, ends {ends}; scripted return {scripted_return:.1f}, DS {scripted_ds:.1f}"
    )
    assert ends == ["route_completed"] * len(EVAL_SEEDS), ends
    assert agent_ds >= 0.8 * scripted_ds, (agent_ds, scripted_ds)
    assert agent_return_ >= 0.6 * scripted_return, (agent_return_, scripted_return)
