"""``benchmarks/speed_feedback.py``: the slope and bins on known data, and a run on an untrained model that writes one
row per model with the PPO term's pull per speed bin."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from benchmark_scripts import load
from helpers import tiny_latent

from sb3_latent_safe.common.distributions import location
from sb3_latent_safe.latent_swppo import LatentSWPPO

speed_feedback = load("speed_feedback")


def test_slope_and_bins_of_a_known_feedback():
    errors = np.array([-6.0, -2.0, 0.0, 2.0, 6.0])
    throttles = 0.1 - 0.05 * errors  # brakes 0.05 per m/s too fast
    result = speed_feedback.summarise(errors, throttles)
    assert result["slope"] == pytest.approx(-0.05) and result["corr"] == pytest.approx(-1.0)
    assert result["-inf..-4"] == pytest.approx(0.4) and result["-1..1"] == pytest.approx(0.1)
    assert result["4..inf"] == pytest.approx(-0.2) and result["steps"] == 5
    flat = speed_feedback.summarise(errors, np.full(5, 0.3))  # a bias, no feedback: no correlation to report
    assert flat["slope"] == pytest.approx(0.0, abs=1e-12) and np.isnan(flat["corr"])


def test_speed_r2_of_features_that_hold_the_speed_and_of_noise():
    rng = np.random.default_rng(0)
    speeds = rng.uniform(3.0, 15.0, 200)
    holding = np.c_[0.1 * speeds + 0.01 * rng.normal(size=200), rng.normal(size=(200, 5))]
    assert speed_feedback.speed_r2(holding, speeds) > 0.99
    assert speed_feedback.speed_r2(rng.normal(size=(200, 6)), speeds) < 0.2


@pytest.fixture
def untrained_model(tmp_path):
    env = gym.make("SafeBEV-LaneKeep-v0", config={"bev_size": 32, "bev_speed_channel": True})
    path = tmp_path / "model.zip"
    LatentSWPPO("BEVPolicy", env, seed=0, **tiny_latent()).save(path)
    env.close()
    return path


def test_a_run_writes_one_row_per_model_with_the_pull(tmp_path, untrained_model):
    out = tmp_path / "feedback.md"
    speed_feedback.main(
        [
            "--models", str(untrained_model), str(untrained_model), "--bev-size", "32", "--speed-channel",
            "--seeds", "0", "1", "--phase-steps", "6", "--pull-repeats", "1", "--return-gradient", "3",
            "--out", str(out),
        ]
    )  # fmt: skip
    rows = [line for line in out.read_text().splitlines() if line.startswith("| ") and "model.zip" not in line]
    rows = [row for row in rows if not row.startswith("| model")]
    assert len(rows) == 2 and rows[0] == rows[1]  # the same model twice: the same figures
    cells = [cell.strip() for cell in rows[0].split("|")[1:-1]]
    assert cells[1] == "24" and len(cells) == 5 + 3 * len(speed_feedback.BINS)  # 2 seeds x 2 phases x 6 steps
    assert "--pull-repeats 1 --return-gradient 3" in out.read_text()
    assert all(" / " in cell for cell in cells[-len(speed_feedback.BINS) :])  # rewards / bootstrap per bin


def test_the_return_gradient_is_the_derivative_of_the_imagined_return(untrained_model):
    model = LatentSWPPO.load(untrained_model, device="cpu")
    features = th.randn(8, model.policy.world_model.feature_dim)
    from_rewards, from_bootstrap = speed_feedback.return_gradient(model, features.numpy(), horizon=1)
    # one step, by central differences on the first throttle: reward(z_1) and gamma * p(z_1) * v(z_1)
    policy, world_model = model.policy, model.policy.world_model

    def parts(shift: float) -> tuple[th.Tensor, th.Tensor]:
        with th.no_grad():
            actions = location(policy.get_distribution(features)).clone()
            actions[:, 0] += shift
            nxt = world_model.features(world_model.rssm.img_step(policy.latent_state(features), actions, sample=False))
            boot = model.gamma * world_model.continuation_probability(nxt) * policy.predict_values(nxt).flatten()
            return world_model.reward(nxt), boot

    (r_up, b_up), (r_down, b_down) = parts(1e-3), parts(-1e-3)
    np.testing.assert_allclose(from_rewards, ((r_up - r_down) / 2e-3).numpy(), rtol=0.02, atol=1e-4)
    np.testing.assert_allclose(from_bootstrap, ((b_up - b_down) / 2e-3).numpy(), rtol=0.02, atol=1e-4)


def test_a_model_trained_on_other_frames_is_refused(untrained_model):
    with pytest.raises(SystemExit, match="--speed-channel"):
        speed_feedback.main(["--models", str(untrained_model), "--bev-size", "32"])  # no speed channel here
