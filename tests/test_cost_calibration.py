"""The cost head's probability is calibrated: ``cost_pos_weight`` changes the training gradient, not what P means."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_latent_safe.common.latent.world_model import LatentWorldModel
from sb3_latent_safe.common.latent.world_model.losses import bernoulli_loss

OBS = spaces.Box(0, 255, (3, 32, 32), np.uint8)
ACT = spaces.Box(-1.0, 1.0, (2,), np.float32)


def _model(weight: float) -> LatentWorldModel:
    return LatentWorldModel(OBS, ACT, preset="default", encoder_channels=(8, 16, 32), cost_pos_weight=weight, device="cpu")


@th.no_grad()
def test_weight_one_gives_the_heads_own_sigmoid_exactly():
    model = _model(1.0)
    features = th.randn(64, model.rssm.feature_dim) * 3
    raw = th.sigmoid(model.cost_logits(features))
    assert th.equal(model.cost_probability(features), raw)
    assert th.equal(model.cost_probability(features, calibrated=False), raw)


@pytest.mark.parametrize("weight", [0.5, 10.0])
@th.no_grad()
def test_calibration_divides_the_odds_by_the_weight(weight):
    model = _model(weight)
    features = th.randn(64, model.rssm.feature_dim) * 3
    raw = model.cost_probability(features, calibrated=False).double()
    calibrated = model.cost_probability(features).double()
    odds_ratio = (raw / (1 - raw)) / (calibrated / (1 - calibrated))
    np.testing.assert_allclose(odds_ratio.numpy(), weight, rtol=1e-4)


def test_a_head_fitted_with_weight_ten_recovers_the_true_rate():
    # Costs on 10 % of the steps, all on the same latent state: the best the head can do is the base rate.
    # The weighted BCE drives the raw sigmoid to 10 x the odds, about 0.53; the calibrated probability is the rate.
    th.manual_seed(0)
    model = _model(10.0)
    features = th.randn(1, model.rssm.feature_dim).expand(200, -1)  # one state: no label can be told apart
    costs = (th.arange(200) < 20).float()
    optimizer = th.optim.Adam(model.cost_head.parameters(), lr=1e-2)
    for _ in range(150):
        optimizer.zero_grad()
        bernoulli_loss(model.cost_logits(features), costs, model.config.cost_pos_weight).mean().backward()
        optimizer.step()
    with th.no_grad():
        rate = costs.mean().item()
        raw = model.cost_probability(features, calibrated=False).mean().item()
        calibrated = model.cost_probability(features).mean().item()
    assert raw == pytest.approx(10 * rate / (10 * rate + 1 - rate), abs=0.05)
    assert calibrated == pytest.approx(rate, abs=0.02)
