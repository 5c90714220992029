"""LatentWorldModel: shapes, presets, is_first resets, action clipping, learning, row alignment, metrics."""

import itertools

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from synthetic_env import SyntheticBEVEnv, record_rows

from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer
from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.latent.world_model import (
    LOSS_TERMS,
    LatentWorldModel,
    RSSMState,
    WorldModelConfig,
    binary_iou,
    reconstruction_loss,
    roc_auc,
)
from sb3_latent_safe.common.latent.world_model.losses import foreground_weights, symexp, symlog

ACT_SPACE = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
#: a tiny model for 32 x 32 frames: learning tests run in seconds
SMALL = dict(
    encoder_channels=(8, 16, 32),
    kernel_size=3,
    belief_size=48,
    state_size=8,
    rssm_hidden_size=48,
    head_hidden_size=48,
    head_layers=2,
    learning_rate=1e-3,
)


def obs_space(channels: int = 3, size: int = 32) -> spaces.Box:
    return spaces.Box(0, 255, (channels, size, size), dtype=np.uint8)


def random_batch(batch: int, length: int, channels: int = 3, size: int = 32, seed: int = 0) -> SequenceBatch:
    gen = th.Generator().manual_seed(seed)
    is_first = th.zeros(batch, length, dtype=th.bool)
    is_first[:, 0] = True
    return SequenceBatch(
        observations=th.randint(0, 256, (batch, length, channels, size, size), dtype=th.uint8, generator=gen),
        actions=th.rand(batch, length, 2, generator=gen) * 2 - 1,
        rewards=th.randn(batch, length, generator=gen),
        costs=(th.rand(batch, length, generator=gen) < 0.2).float(),
        is_first=is_first,
        is_terminal=th.zeros(batch, length, dtype=th.bool),
    )


def buffer_from_rows(rows: dict[str, np.ndarray]) -> SequenceReplayBuffer:
    n, *frame = rows["observations"].shape
    buffer = SequenceReplayBuffer(n, spaces.Box(0, 255, tuple(frame), np.uint8), ACT_SPACE, device="cpu")
    for t in range(n):
        buffer.add(
            rows["observations"][t : t + 1],
            rows["actions"][t : t + 1],
            rows["rewards"][t : t + 1],
            rows["costs"][t : t + 1],
            rows["is_first"][t : t + 1],
            rows["is_terminal"][t : t + 1],
        )
    return buffer


@pytest.mark.parametrize(
    "preset, channels, size",
    [("default", 3, 64), ("default", 9, 64), ("default", 3, 32), ("default", 3, 128), ("paper", 3, 64)],
)
def test_shapes_through_every_method(preset, channels, size):
    th.manual_seed(0)
    model = LatentWorldModel(obs_space(channels, size), ACT_SPACE, preset=preset, device="cpu")
    cfg = model.config
    B, T, H = 2, 3, 4
    batch = random_batch(B, T, channels, size)
    feat_dim = cfg.belief_size + cfg.state_size
    assert model.feature_dim == feat_dim

    embed = model.encode(batch.observations)
    assert embed.shape == (B, T, model.encoder.embed_dim)
    state = model.rssm.initial(B)
    assert isinstance(state, RSSMState)
    assert state.belief.shape == (B, cfg.belief_size) and state.stoch.shape == (B, cfg.state_size)
    post, prior = model.rssm.obs_step(state, batch.actions[:, 0], embed[:, 0], batch.is_first[:, 0])
    for s in (post, prior):
        assert [tuple(x.shape) for x in s] == [(B, cfg.belief_size)] + [(B, cfg.state_size)] * 3
    assert model.rssm.img_step(post, batch.actions[:, 1]).mean.shape == (B, cfg.state_size)

    post, prior = model.rssm.observe(embed, batch.actions, batch.is_first)
    assert [tuple(x.shape) for x in post] == [(B, T, cfg.belief_size)] + [(B, T, cfg.state_size)] * 3
    feat = model.features(post)
    assert feat.shape == (B, T, feat_dim)
    assert model.decode(feat).shape == (B, T, channels, size, size)
    for head in (model.reward, model.cost_logits, model.cost_probability, model.cont_logits):
        assert head(feat).shape == (B, T)
    loss, kl = model.rssm.kl_loss(post, prior, free_nats=1.0, balance=0.8)
    assert loss.shape == () and kl.shape == (B, T)

    states, actions = model.rssm.imagine(post, lambda f: th.tanh(f[:, :2]), H)
    assert states.belief.shape == (B * T, H + 1, cfg.belief_size) and actions.shape == (B * T, H, 2)
    th.testing.assert_close(states.belief[:, 0], post.belief.reshape(B * T, -1))

    total, terms, metrics = model.loss(batch)
    assert set(terms) == set(LOSS_TERMS) and total.shape == ()
    assert th.isfinite(total) and all(th.isfinite(v) for v in terms.values())
    assert all(np.isfinite(v) for v in metrics.values()), metrics


def test_loss_terms_are_finite_and_sum_to_the_total():
    th.manual_seed(0)
    model = LatentWorldModel(obs_space(), ACT_SPACE, loss_scales={"kl": 0.5, "cost": 3.0}, **SMALL)
    total, terms, metrics = model.loss(random_batch(4, 6))
    scales = model.config.loss_scales
    assert scales == {"kl": 0.5, "recon": 1.0, "reward": 1.0, "cost": 3.0, "cont": 1.0}
    th.testing.assert_close(total, sum(scales[k] * terms[k] for k in LOSS_TERMS))
    assert all(term.requires_grad for term in terms.values())
    for key in ("kl", "recon_mse", "reward_mae", "cost_rate", "cost_pred_rate", "cont_accuracy", "recon_loss"):
        assert isinstance(metrics[key], float) and np.isfinite(metrics[key])
    optimizer = model.make_optimizer()
    metrics, posterior = model.update(random_batch(4, 6), optimizer)
    assert np.isfinite(metrics["grad_norm"]) and not posterior.belief.requires_grad
    assert posterior.belief.shape == (4, 6, model.config.belief_size)


def test_symlog_reward_head_regresses_the_squashed_reward_and_predicts_in_reward_units():
    x = th.tensor([-150.0, -1.0, 0.0, 0.5, 2.0, 140.0])
    th.testing.assert_close(symexp(symlog(x)), x)
    assert symlog(th.tensor(140.0)).item() == pytest.approx(np.log(141.0))
    th.manual_seed(0)
    model = LatentWorldModel(obs_space(), ACT_SPACE, reward_transform="symlog", **SMALL)
    batch = random_batch(2, 5)
    batch = batch._replace(rewards=batch.rewards.clone().index_put_((th.tensor([0]), th.tensor([3])), th.tensor(120.0)))
    head_output = 0.7
    with th.no_grad():  # a head that outputs a constant: its loss and its reward are known
        last = model.reward_head[-1]
        last.weight.zero_()
        last.bias.fill_(head_output)
    _, terms, metrics = model.loss(batch)
    valid = ~batch.is_first
    expected_loss = ((head_output - symlog(batch.rewards)) ** 2)[valid].mean()
    th.testing.assert_close(terms["reward"].detach(), expected_loss)
    expected_mae = (symexp(th.tensor(head_output)) - batch.rewards).abs()[valid].mean()
    assert metrics["reward_mae"] == pytest.approx(float(expected_mae), rel=1e-5)
    features = th.zeros(3, model.feature_dim)
    th.testing.assert_close(model.reward(features), symexp(th.full((3,), head_output)))
    with pytest.raises(ValueError, match="reward_transform"):
        WorldModelConfig(reward_transform="log")


def test_presets_and_overrides():
    paper = LatentWorldModel(obs_space(3, 64), ACT_SPACE, preset="paper")
    assert paper.config.encoder_channels == (32, 64, 128, 256) and paper.config.kernel_size == 3
    assert paper.encoder.embed_dim == 1024
    assert (paper.config.belief_size, paper.config.state_size, paper.feature_dim) == (200, 30, 230)
    linears = [m for m in paper.cost_head if isinstance(m, th.nn.Linear)]
    assert [m.out_features for m in linears] == [128, 128, 128, 1]
    convs = [m for m in paper.encoder.net if isinstance(m, th.nn.Conv2d)]
    assert [(m.out_channels, m.kernel_size, m.stride) for m in convs] == [(c, (3, 3), (2, 2)) for c in (32, 64, 128, 256)]
    # world_model_kwargs-style: a preset and any overrides, YAML lists accepted
    kwargs = {"preset": "paper", "belief_size": 64, "encoder_channels": [8, 16, 32, 64]}
    model = LatentWorldModel(obs_space(3, 64), ACT_SPACE, **kwargs)
    assert model.config.belief_size == 64 and model.config.encoder_channels == (8, 16, 32, 64)
    assert model.config.embed_dim == 1024
    assert LatentWorldModel(obs_space(), ACT_SPACE, WorldModelConfig(), state_size=5).config.state_size == 5
    with pytest.raises(TypeError, match="beleif_size"):
        LatentWorldModel(obs_space(), ACT_SPACE, beleif_size=3)
    with pytest.raises(ValueError, match="unknown world-model preset 'huge'"):
        LatentWorldModel(obs_space(), ACT_SPACE, preset="huge")
    # one resolver for a preset name and a config: the same check of the override names
    assert WorldModelConfig.resolve("paper", belief_size=64) == WorldModelConfig.from_preset("paper", belief_size=64)
    assert WorldModelConfig.resolve(WorldModelConfig(), state_size=5) == WorldModelConfig(state_size=5)
    for preset in ("default", WorldModelConfig()):
        with pytest.raises(TypeError, match="unknown world-model arguments \\['beleif_size'\\]"):
            LatentWorldModel(obs_space(), ACT_SPACE, preset, beleif_size=3)
    with pytest.raises(ValueError, match="loss_scales has unknown keys"):
        WorldModelConfig(loss_scales={"image": 1.0})
    with pytest.raises(ValueError, match="multiples of 2\\*\\*len\\(encoder_channels\\) = 16"):
        LatentWorldModel(obs_space(3, 40), ACT_SPACE)
    with pytest.raises(TypeError, match="uint8"):
        LatentWorldModel(spaces.Box(0, 1, (3, 32, 32), np.float32), ACT_SPACE)


def test_encode_rejects_bad_frames():
    model = LatentWorldModel(obs_space(), ACT_SPACE, **SMALL)
    with pytest.raises(TypeError, match="obs must be uint8"):
        model.encode(th.zeros(2, 3, 32, 32))
    with pytest.raises(ValueError, match=r"obs must have shape \(\.\.\., 3, 32, 32\)"):
        model.encode(th.zeros(2, 32, 32, 3, dtype=th.uint8))


def test_is_first_resets_the_state_inside_a_chunk():
    th.manual_seed(0)
    model = LatentWorldModel(obs_space(), ACT_SPACE, **SMALL)
    batch = random_batch(3, 8)
    is_first = batch.is_first.clone()
    is_first[:, 5] = True
    embed = model.encode(batch.observations)
    post, _ = model.rssm.observe(embed, batch.actions, is_first)
    # the state at t=5 equals the state from `initial` fed the same embed (belief, mean, std are deterministic)
    fresh, _ = model.rssm.obs_step(model.rssm.initial(3), th.zeros(3, 2), embed[:, 5], th.ones(3, dtype=th.bool))
    for field in ("belief", "mean", "std"):
        th.testing.assert_close(getattr(post, field)[:, 5], getattr(fresh, field))
    # ... and the rest of the chunk equals a chunk that starts at t=5 (no leak from the first episode)
    tail, _ = model.rssm.observe(embed[:, 5:], batch.actions[:, 5:], is_first[:, 5:], sample=False)
    head_then_tail, _ = model.rssm.observe(embed, batch.actions, is_first, sample=False)
    th.testing.assert_close(head_then_tail.belief[:, 5:], tail.belief)
    # without the reset the state differs
    no_reset, _ = model.rssm.observe(embed, batch.actions, batch.is_first, sample=False)
    assert not th.allclose(no_reset.belief[:, 5], head_then_tail.belief[:, 5])


def test_actions_are_clipped_to_the_action_space():
    th.manual_seed(0)
    model = LatentWorldModel(obs_space(), ACT_SPACE, **SMALL)
    state = model.rssm.initial(2)
    inside = model.rssm.img_step(state, th.tensor([[1.0, -1.0], [0.3, 1.0]]), sample=False)
    outside = model.rssm.img_step(state, th.tensor([[7.0, -3.0], [0.3, 1.5]]), sample=False)
    th.testing.assert_close(inside, outside)
    wide = LatentWorldModel(obs_space(), spaces.Box(-2.0, 2.0, (2,), np.float32), **SMALL)
    assert wide.rssm.clip_action(th.tensor([[3.0, -3.0]])).tolist() == [[2.0, -2.0]]


def test_imagine_follows_the_policy_and_passes_gradients():
    th.manual_seed(0)
    model = LatentWorldModel(obs_space(), ACT_SPACE, **SMALL)
    post, _ = model.rssm.observe(
        model.encode(random_batch(2, 4).observations), th.zeros(2, 4, 2), th.ones(2, 4, dtype=th.bool)
    )
    actor = th.nn.Linear(model.feature_dim, 2)
    states, actions = model.rssm.imagine(post.detach(), lambda f: th.tanh(actor(f)), horizon=5)
    th.testing.assert_close(actions[:, 2], th.tanh(actor(model.features(states.map(lambda x: x[:, 2])))))
    stepped = model.rssm.img_step(states.map(lambda x: x[:, 2]), actions[:, 2], sample=False)
    th.testing.assert_close(stepped.mean, states.mean[:, 3])
    model.reward(model.features(states)).sum().backward()
    assert actor.weight.grad is not None and actor.weight.grad.abs().sum() > 0


def test_device_argument():
    model = LatentWorldModel(obs_space(), ACT_SPACE, device="cpu", **SMALL)
    assert model.device == th.device("cpu")
    assert model.rssm.initial(1).belief.device == th.device("cpu")


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
def test_loss_on_cuda():
    cuda = LatentWorldModel(obs_space(), ACT_SPACE, device="cuda", **SMALL)
    batch = SequenceBatch(*(x.cuda() for x in random_batch(2, 3)))
    assert th.isfinite(cuda.loss(batch)[0])


def test_balanced_reconstruction_weighs_small_objects():
    frames = th.zeros(1, 3, 32, 32, dtype=th.uint8)
    frames[0, 2, 10:13, 4:6] = 255  # a 3 x 2 px car: 6 of 1024 pixels
    frames[0, 1, :, 8:24] = 60  # road
    weights = foreground_weights(frames, foreground_share=0.5)
    car = frames[0, 2] > 0
    assert weights[0, 2][car].sum() == pytest.approx(512) and weights[0, 2][~car].sum() == pytest.approx(512)
    assert th.all(weights[0, 0] == 1.0)  # an empty channel keeps plain weights
    # a decoder that draws the road but misses the car: the balanced loss rises by half a channel's weight
    # (512 px x BCE of logit -6 for a target 1), a plain MSE by six pixels' worth
    target = frames.float() / 255
    perfect = th.logit(target.clamp(1e-3, 1 - 1e-3))
    missed = perfect.clone()
    missed[0, 2] = perfect[0, 2].min()
    increase = {
        mode: (reconstruction_loss(missed, frames, mode) - reconstruction_loss(perfect, frames, mode)).item()
        for mode in ("balanced_bce", "mse")
    }
    assert increase["balanced_bce"] > 512 * 6.0, increase
    assert increase["mse"] < 6.0, increase


def test_roc_auc_and_iou():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, 300)
    scores = np.round(labels * 0.3 + rng.normal(size=300), 1)  # ties included
    pairs = [(s_p > s_n) + 0.5 * (s_p == s_n) for s_p, s_n in itertools.product(scores[labels == 1], scores[labels == 0])]
    assert roc_auc(scores, labels) == pytest.approx(np.mean(pairs))
    assert roc_auc([0.1, 0.9], [0, 1]) == 1.0 and roc_auc([0.9, 0.1], [0, 1]) == 0.0
    assert np.isnan(roc_auc([0.1, 0.2], [1, 1]))
    assert binary_iou([[1, 1, 0]], [[1, 0, 0]]) == 0.5 and np.isnan(binary_iou([0, 0], [0, 0]))


def held_out_losses(model: LatentWorldModel, batch: SequenceBatch) -> dict[str, float]:
    model.eval()
    th.manual_seed(123)
    with th.no_grad():
        _, terms, metrics = model.loss(batch)
    return {**{k: float(v) for k, v in terms.items()}, "recon_mse": metrics["recon_mse"]}


@pytest.mark.slow  # a learning test (hundreds of world-model updates): the default suite stays under 10 min
def test_training_on_recorded_episodes_lowers_the_losses(one_thread):
    th.manual_seed(0)
    env = SyntheticBEVEnv(size=32, max_steps=60)
    train = buffer_from_rows(record_rows(env, 3000, seed=0))
    held_out = buffer_from_rows(record_rows(env, 600, seed=1))
    np.random.seed(0)
    test_batch = held_out.sample(32, 16)
    model = LatentWorldModel(train.observation_space, ACT_SPACE, **SMALL)
    optimizer = model.make_optimizer()
    before = held_out_losses(model, test_batch)
    for _ in range(300):
        model.update(train.sample(16, 16), optimizer)
    after = held_out_losses(model, test_batch)
    # the BCE of soft targets (road = 60/255) has a floor: the pixel error shows the progress better
    assert after["recon"] < 0.7 * before["recon"] and after["recon_mse"] < 0.5 * before["recon_mse"], (before, after)
    assert after["reward"] < 0.5 * before["reward"], (before, after)
    # cost = 1 on a few percent of the steps: 300 updates take the BCE from log 2 (0.69) to about 0.53, on the way
    # to the base-rate entropy; a 15% drop is the margin that holds on CPU with one thread
    assert after["cost"] < 0.85 * before["cost"], (before, after)
    assert after["cont"] < before["cont"], (before, after)


def flash_rows(n_steps: int, seed: int, size: int = 32) -> dict[str, np.ndarray]:
    """
    A stream where the cost of row t is a function of o_t alone: a bright 8x8 block appears in frame t with
    probability 0.3, independently of every other step, and c_t = 1 exactly when it does. A model trained on rows
    whose cost is one step off cannot predict it; one trained on aligned rows can, from the posterior at t only.
    """
    rng = np.random.default_rng(seed)
    obs = np.zeros((n_steps, 3, size, size), dtype=np.uint8)
    obs[:, 1, :, size // 4 : 3 * size // 4] = 60  # a road, to give the frames some content
    flash = rng.random(n_steps) < 0.3
    for t in np.flatnonzero(flash):
        r, c = rng.integers(0, size - 8, 2)
        obs[t, 2, r : r + 8, c : c + 8] = 255
    actions = rng.uniform(-1, 1, (n_steps, 2)).astype(np.float32)
    is_first = np.zeros(n_steps, dtype=bool)
    is_first[::40] = True
    actions[is_first] = 0.0
    rewards = np.zeros(n_steps, dtype=np.float32)
    costs = np.where(is_first, 0.0, flash).astype(np.float32)
    return dict(
        observations=obs, actions=actions, rewards=rewards, costs=costs, is_first=is_first, is_terminal=np.zeros(n_steps, bool)
    )


@pytest.mark.slow  # a learning test (hundreds of world-model updates): the default suite stays under 10 min
def test_cost_head_fires_at_the_step_it_belongs_to(one_thread):
    """Guards the row convention end to end: rows -> buffer -> sample -> observe -> heads."""
    th.manual_seed(0)
    np.random.seed(0)
    train = buffer_from_rows(flash_rows(2000, seed=0))
    test = flash_rows(400, seed=1)
    model = LatentWorldModel(train.observation_space, ACT_SPACE, **SMALL)
    optimizer = model.make_optimizer()
    for _ in range(250):
        model.update(train.sample(16, 16), optimizer)
    model.eval()
    with th.no_grad():
        post, _ = model.rssm.observe(
            model.encode(th.as_tensor(test["observations"])[None]),
            th.as_tensor(test["actions"])[None],
            th.as_tensor(test["is_first"])[None],
            sample=False,
        )
        feat = model.features(post)[0]
        cost_prob = model.cost_probability(feat).numpy()
    valid = ~test["is_first"]
    valid[[0, -1]] = False  # shifted labels need both neighbours

    def shifted(x: np.ndarray, shift: int) -> np.ndarray:
        return np.roll(x, -shift)[valid]

    auc = {shift: roc_auc(cost_prob[valid], shifted(test["costs"], shift)) for shift in (-1, 0, 1)}
    assert auc[0] > 0.95 and auc[-1] < 0.7 and auc[1] < 0.7, auc


@pytest.mark.slow  # a learning test, as above
def test_training_on_recorded_safebev_episodes_lowers_the_losses(one_thread):
    import sb3_latent_safe.envs  # noqa: F401  (registers the ids)
    from sb3_latent_safe.envs.scripted import RandomDriver

    th.manual_seed(0)
    env = gym.make("SafeBEV-LaneKeep-v0")
    driver = RandomDriver(env, seed=0)
    rows = record_rows(env, 1200, seed=0, driver=lambda rng, previous, obs: driver(obs))
    env.close()
    assert rows["observations"].shape[1:] == (3, 64, 64) and rows["costs"].any()
    train = buffer_from_rows({k: v[:1000] for k, v in rows.items()})
    held_out = buffer_from_rows({k: v[1000:] for k, v in rows.items()})
    np.random.seed(0)
    test_batch = held_out.sample(16, 16)
    model = LatentWorldModel(train.observation_space, ACT_SPACE, **{**SMALL, "encoder_channels": (8, 16, 32, 32)})
    optimizer = model.make_optimizer()
    before = held_out_losses(model, test_batch)
    for _ in range(150):
        model.update(train.sample(8, 16), optimizer)
    after = held_out_losses(model, test_batch)
    assert after["recon"] < 0.7 * before["recon"] and after["recon_mse"] < 0.3 * before["recon_mse"], (before, after)
    assert after["reward"] < before["reward"] and after["cost"] < before["cost"], (before, after)


@pytest.mark.parametrize("reward_transform, cost_pos_weight", [("identity", 1.0), ("symlog", 10.0)])
def test_overshooting_scores_each_window_against_the_row_it_reaches(reward_transform, cost_pos_weight):
    th.manual_seed(0)
    model = LatentWorldModel(
        obs_space(),
        ACT_SPACE,
        overshooting_steps=2,
        reward_transform=reward_transform,
        cost_pos_weight=cost_pos_weight,
        **SMALL,
    )
    batch = random_batch(2, 5)
    is_first, is_terminal = batch.is_first.clone(), batch.is_terminal.clone()
    is_first[1, 3] = True  # chunk 1: a new episode at row 3, so no window may step from row <= 2 across it
    is_terminal[0, 2] = True  # chunk 0: the episode ends on row 2
    is_terminal[1, 2] = True
    batch = batch._replace(is_first=is_first, is_terminal=is_terminal)
    post = model.compute_loss(batch).posterior.detach()
    bce = th.nn.functional.binary_cross_entropy_with_logits
    with th.no_grad():
        got = model.overshooting_losses(post, *batch[1:], sample=False)
        sums, count = {"reward": 0.0, "cost": 0.0, "cont": 0.0}, 0
        for b, t, k in itertools.product(range(2), range(5), (1, 2)):
            rows = range(t + 1, t + k + 1)
            if t + k >= 5 or any(is_first[b, r] for r in rows):
                continue
            state = post.map(lambda x, b=b, t=t: x[b, t][None])
            for r in rows:
                state = model.rssm.img_step(state, batch.actions[b, r][None], sample=False)
            f = model.features(state)
            target = t + k
            # in the heads' own spaces, as the main loss: symlog targets, the positive cost term weighted
            reward_target = batch.rewards[b, target]
            if reward_transform == "symlog":
                reward_target = symlog(reward_target)
            sums["reward"] += float((model.reward_head(f).squeeze(-1) - reward_target).pow(2))
            weight = th.tensor(cost_pos_weight)
            sums["cost"] += float(bce(model.cost_logits(f), batch.costs[b, target][None], pos_weight=weight))
            cont = 1.0 - is_terminal[b, target].float()[None]
            sums["cont"] += float(bce(model.cont_logits(f), cont))
            count += 1
    assert count == 4 + 3 + 3 + 1  # one- and two-step windows: chunk 0 4 + 3; chunk 1 3 + 1 (row 3 starts an episode)
    for name in sums:
        assert got[name].item() == pytest.approx(sums[name] / count, rel=1e-5), name


def test_overshooting_adds_its_head_losses_and_trains_the_prior():
    th.manual_seed(0)
    model = LatentWorldModel(obs_space(), ACT_SPACE, overshooting_steps=3, overshooting_scale=0.5, **SMALL)
    batch = random_batch(3, 6)
    th.manual_seed(1)
    total, terms, metrics, post = model.compute_loss(batch)
    base = sum(model.config.loss_scales[k] * terms[k] for k in LOSS_TERMS)
    overshoot = {k: metrics[f"overshoot_{k}_loss"] for k in ("reward", "cost", "cont")}
    # float32 totals of a few thousand: compare to a few of their ulps
    assert float(total - base) == pytest.approx(0.5 * sum(overshoot.values()), abs=1e-6 * float(total))
    assert all(np.isfinite(v) and v > 0 for v in overshoot.values())
    # the overshooting term alone reaches the prior's GRU (the dynamics learn to carry what the heads need)
    th.manual_seed(1)
    extra = model.overshooting_losses(post, *batch[1:])
    model.zero_grad()
    sum(extra.values()).backward()
    assert model.rssm.gru.weight_hh.grad is not None and model.rssm.gru.weight_hh.grad.abs().sum() > 0
    # off by default: no overshooting metrics, the total is the five terms
    plain = LatentWorldModel(obs_space(), ACT_SPACE, **SMALL)
    total, terms, metrics, _ = plain.compute_loss(batch)
    assert not any(key.startswith("overshoot") for key in metrics)
    th.testing.assert_close(total, sum(plain.config.loss_scales[k] * terms[k] for k in LOSS_TERMS))


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"overshooting_steps": -1}, "overshooting_steps"),
        ({"overshooting_steps": True}, "overshooting_steps"),
        ({"overshooting_steps": 2.0}, "overshooting_steps"),
        ({"overshooting_scale": 0.0}, "overshooting_scale"),
        ({"overshooting_scale": float("nan")}, "overshooting_scale"),
    ],
)
def test_bad_overshooting_settings_are_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        WorldModelConfig(**overrides)
