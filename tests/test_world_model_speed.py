"""World-model speed changes (issue 15): the default path computes exactly what it computed before, opt-in flags
compute nearly the same and survive a save/load round trip. ``benchmarks/world_model_speed.py`` times them."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import TINY_WM, lanekeep, tiny_latent
from torch import nn

from sb3_latent_safe import LatentSWPPO
from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.latent.world_model import LatentWorldModel, WorldModelConfig, memory, reconstruction_loss
from sb3_latent_safe.common.latent.world_model.losses import bernoulli_loss, bernoulli_targets, masked_mean

pytestmark = pytest.mark.usefixtures("one_thread")

OBS_SPACE = spaces.Box(0, 255, (3, 32, 32), dtype=np.uint8)
ACT_SPACE = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
SMALL = dict(encoder_channels=(8, 16, 32), kernel_size=3, belief_size=32, state_size=8, rssm_hidden_size=32)


def sparse_batch(seed: int = 0, batch: int = 3, length: int = 5) -> SequenceBatch:
    generator = th.Generator().manual_seed(seed)
    frames = th.zeros(batch, length, *OBS_SPACE.shape, dtype=th.uint8)
    mask = th.rand(frames.shape, generator=generator) < 0.15
    frames[mask] = th.randint(1, 256, (int(mask.sum()),), generator=generator).to(th.uint8)
    is_first = th.zeros(batch, length, dtype=th.bool)
    is_first[:, 0] = True
    return SequenceBatch(
        frames,
        th.rand(batch, length, 2, generator=generator) * 2 - 1,
        th.rand(batch, length, generator=generator),
        (th.rand(batch, length, generator=generator) < 0.3).float(),
        is_first,
        th.rand(batch, length, generator=generator) < 0.1,
    )


def model(seed: int = 0, **overrides) -> LatentWorldModel:
    th.manual_seed(seed)
    return LatentWorldModel(OBS_SPACE, ACT_SPACE, device="cpu", **{**SMALL, **overrides})


def reference_total(wm: LatentWorldModel, batch: SequenceBatch) -> th.Tensor:
    """The loss of Eq. 5 as the code before issue 15 computed it: frames converted to float in their stored
    (channel-first) layout, then permuted by the encoder; the reconstruction loss on the channel-first frames."""
    cfg = wm.config
    obs, actions, rewards, costs, is_first, is_terminal = batch
    frames = obs.reshape(-1, *wm.obs_shape).float().mul_(1.0 / 255.0).sub_(0.5)
    embed = wm.encoder(frames).reshape(*obs.shape[:2], -1)
    post, prior = wm.rssm.observe(embed, actions, is_first)
    feat = wm.features(post)
    kl_loss, _ = wm.rssm.kl_loss(post, prior, cfg.free_nats, cfg.kl_balance)
    logits = wm.decode(feat)
    recon = reconstruction_loss(logits.flatten(0, 1), obs.flatten(0, 1), cfg.recon_loss, cfg.foreground_share)
    valid = ~is_first
    terms = {
        "kl": kl_loss,
        "recon": recon.mean(),
        "reward": masked_mean((wm.reward(feat) - rewards).pow(2), valid),
        "cost": masked_mean(bernoulli_loss(wm.cost_logits(feat), costs, cfg.cost_pos_weight), valid),
        "cont": bernoulli_loss(wm.cont_logits(feat), 1.0 - is_terminal.float()).mean(),
    }
    return sum(cfg.loss_scales[name] * term for name, term in terms.items())


def loss_and_grads(wm: LatentWorldModel, batch: SequenceBatch, reference: bool = False):
    wm.zero_grad(set_to_none=True)
    th.manual_seed(123)  # the same posterior samples
    total = reference_total(wm, batch) if reference else wm.compute_loss(batch).total
    total.backward()
    return total.detach(), {name: p.grad.clone() for name, p in wm.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("recon_loss", ["balanced_bce", "bce", "mse"])
def test_default_path_is_bit_identical_to_the_reference(recon_loss):
    wm, batch = model(recon_loss=recon_loss), sparse_batch()
    total, grads = loss_and_grads(wm, batch)
    ref_total, ref_grads = loss_and_grads(wm, batch, reference=True)
    assert th.equal(total, ref_total)
    assert grads.keys() == ref_grads.keys() and len(grads) == len(list(wm.parameters()))
    for name in grads:
        assert th.equal(grads[name], ref_grads[name]), name


def test_encode_is_bit_identical_to_the_reference():
    wm, obs = model(), sparse_batch().observations
    with th.no_grad():
        reference = wm.encoder(obs.reshape(-1, *wm.obs_shape).float().mul_(1.0 / 255.0).sub_(0.5)).reshape(3, 5, -1)
        assert th.equal(wm.encode(obs), reference)
        one = obs[0, 0]  # one frame, no leading dims
        assert th.equal(wm.encode(one), wm.encoder(one[None].float().mul_(1.0 / 255.0).sub_(0.5))[0])


def test_reconstruction_loss_is_layout_independent():
    generator = th.Generator().manual_seed(1)
    logits = th.randn(6, 3, 32, 32, generator=generator).contiguous(memory_format=th.channels_last)
    frames = sparse_batch().observations.flatten(0, 1)[:6]
    for mode in ("balanced_bce", "bce", "mse"):
        a = reconstruction_loss(logits, frames, mode)
        b = reconstruction_loss(logits, frames.contiguous(memory_format=th.channels_last), mode)
        assert th.equal(a, b), mode


@pytest.mark.parametrize("activation", ["elu", "relu"])
def test_inplace_activations_close_to_the_default(activation):
    batch = sparse_batch()
    base = model(activation=activation)
    fast = model(activation=activation, inplace_activations=True)
    assert all(m.inplace for m in fast.encoder.modules() if isinstance(m, nn.ELU | nn.ReLU))
    assert all(m.inplace for m in fast.decoder.modules() if isinstance(m, nn.ELU | nn.ReLU))
    fast.load_state_dict(base.state_dict())  # the same parameter names: checkpoints load either way
    total, grads = loss_and_grads(base, batch)
    fast_total, fast_grads = loss_and_grads(fast, batch)
    assert grads.keys() == fast_grads.keys()
    if activation == "relu":  # the derivative from the output is the same 0/1 mask: exact
        assert th.equal(total, fast_total) and all(th.equal(grads[k], fast_grads[k]) for k in grads)
    else:  # ELU: the derivative y + 1 instead of exp(x), float32 rounding apart
        assert th.equal(total, fast_total)  # the forward is unchanged
        for name in grads:
            th.testing.assert_close(fast_grads[name], grads[name], rtol=1e-4, atol=1e-6, msg=name)


def test_inplace_activations_validated():
    assert WorldModelConfig().inplace_activations is False
    with pytest.raises(ValueError, match="inplace_activations"):
        WorldModelConfig(activation="tanh", inplace_activations=True)
    with pytest.raises(TypeError, match="inplace_activations"):
        WorldModelConfig(inplace_activations=1)


def test_inplace_activations_survives_save_and_load(tmp_path):
    kwargs = tiny_latent()
    kwargs["world_model_kwargs"] = {**TINY_WM, "inplace_activations": True}
    algo = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **kwargs)
    assert algo.policy.world_model.config.inplace_activations
    algo.save(tmp_path / "model.zip")
    loaded = LatentSWPPO.load(tmp_path / "model.zip", device="cpu")
    assert loaded.world_model_kwargs["inplace_activations"] is True
    assert loaded.policy.world_model.config.inplace_activations is True
    assert all(m.inplace for m in loaded.policy.world_model.encoder.modules() if isinstance(m, nn.ELU))
    for key, value in algo.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[key]), key


def test_reconstruction_loss_accepts_precomputed_targets():
    generator = th.Generator().manual_seed(2)
    logits = th.randn(6, 3, 32, 32, generator=generator).requires_grad_()
    frames = sparse_batch().observations.flatten(0, 1)[:6]
    for mode in ("balanced_bce", "bce"):
        a = reconstruction_loss(logits, frames, mode)
        (grad_a,) = th.autograd.grad(a.sum(), logits)
        b = reconstruction_loss(logits, frames, mode, targets=bernoulli_targets(frames))
        (grad_b,) = th.autograd.grad(b.sum(), logits)
        assert th.equal(a, b) and th.equal(grad_a, grad_b), mode
    with pytest.raises(ValueError, match="targets"):
        reconstruction_loss(logits, frames, "bce", targets=bernoulli_targets(frames, th.float64))


def test_retain_freed_memory_is_exact_and_validated(monkeypatch):
    batch = sparse_batch()
    results = []
    for flag in (False, True):
        wm = model(retain_freed_memory=flag)
        optimizer = wm.make_optimizer()
        th.manual_seed(5)
        for _ in range(2):
            wm.update(batch, optimizer)
        results.append(wm.state_dict())
    assert all(th.equal(results[0][k], results[1][k]) for k in results[0])
    assert memory.retain_freed_memory() is memory.retain_freed_memory()  # once per process, the same answer
    with pytest.raises(TypeError, match="retain_freed_memory"):
        WorldModelConfig(retain_freed_memory="yes")
    # an environment that sets glibc's own variables is left alone
    monkeypatch.setattr(memory, "_applied", None)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "1000")
    assert memory.retain_freed_memory() is False
