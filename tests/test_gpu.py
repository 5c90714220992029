"""The GPU path, skipped without CUDA: LatentSWPPO trained on the GPU, saved, loaded on the CPU, acts the same."""

import numpy as np
import pytest
import torch as th
from helpers import lanekeep, tiny_latent

from sb3_latent_safe import LatentSWPPO

#: the device the model trains on (the test's own check of its code path sets it to "cpu")
TRAIN_DEVICE = "cuda"

pytestmark = pytest.mark.skipif(TRAIN_DEVICE == "cuda" and not th.cuda.is_available(), reason="needs a CUDA device")


def test_trained_on_the_gpu_loads_on_the_cpu_and_acts_the_same(tmp_path):
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **{**tiny_latent(), "device": TRAIN_DEVICE})
    model.learn(192)
    assert next(model.policy.parameters()).device.type == TRAIN_DEVICE
    model.save(tmp_path / "model.zip")
    loaded = LatentSWPPO.load(tmp_path / "model.zip", device="cpu")
    assert next(loaded.policy.parameters()).device.type == "cpu"
    trained, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert trained.keys() == restored.keys()
    for name, tensor in trained.items():
        assert th.equal(tensor.cpu(), restored[name]), name  # the weights moved exactly
    # the same deterministic actions from the same frames, up to the devices' float rounding
    env = lanekeep(seed=1)
    obs = env.reset()
    on_gpu = on_cpu = None
    starts = np.ones(env.num_envs, dtype=bool)
    for _ in range(30):
        action_gpu, on_gpu = model.predict(obs, state=on_gpu, episode_start=starts, deterministic=True)
        action_cpu, on_cpu = loaded.predict(obs, state=on_cpu, episode_start=starts, deterministic=True)
        np.testing.assert_allclose(action_gpu, action_cpu, rtol=0, atol=1e-4)
        obs, _, starts, _ = env.step(action_cpu)
    env.close()
