"""``benchmarks/open_loop_endings.py``: the prior's view of the last steps before a failure ending, scored along the
actions really taken, on a model whose ending the test knows."""

import numpy as np
import pytest
import torch as th
from benchmark_scripts import load
from helpers import save_untrained_latent

from sb3_latent_safe.latent_swppo import LatentSWPPO

open_loop_endings = load("open_loop_endings")


@pytest.fixture
def untrained_model(tmp_path):
    path = tmp_path / "model.zip"
    save_untrained_latent(path)
    return path


def test_the_prior_is_stepped_along_the_recorded_actions(untrained_model):
    model = LatentSWPPO.load(untrained_model, device="cpu")
    wm = model.policy.world_model
    rng = np.random.default_rng(0)
    b, s, a = wm.config.belief_size, wm.config.state_size, 2
    episode = open_loop_endings.Episode(
        beliefs=rng.normal(size=(4, b)).astype(np.float32),
        stochs=rng.normal(size=(4, s)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(3, a)).astype(np.float32),
        reason="collision",
    )
    p_end, p_cost = open_loop_endings.open_loop(model, episode, 2, 3)
    with th.no_grad():  # by hand: from the posterior of frame 1, the prior along a_1 and a_2
        state = model.policy.latent_state(th.as_tensor(np.concatenate([episode.beliefs[1], episode.stochs[1]])[None]))
        alive = 1.0
        for j in (1, 2):
            state = wm.rssm.img_step(state, th.as_tensor(episode.actions[j][None]), sample=False)
            alive *= float(wm.continuation_probability(wm.features(state)))
        cost = float(wm.cost_probability(wm.features(state)))
    assert p_end == pytest.approx(1.0 - alive) and p_cost == pytest.approx(cost)
    # k = 0 reads the posterior at the final frame itself
    features = th.as_tensor(np.concatenate([episode.beliefs[3], episode.stochs[3]])[None])
    with th.no_grad():
        cont0 = float(wm.continuation_probability(wm.features(model.policy.latent_state(features))))
    assert open_loop_endings.open_loop(model, episode, 0, 3)[0] == pytest.approx(1.0 - cont0)


def test_only_failure_endings_are_scored_and_every_window_is_a_false_alarm_candidate(untrained_model):
    model = LatentSWPPO.load(untrained_model, device="cpu")
    wm = model.policy.world_model
    rng = np.random.default_rng(1)

    def episode(n, reason):
        return open_loop_endings.Episode(
            rng.normal(size=(n + 1, wm.config.belief_size)).astype(np.float32),
            rng.normal(size=(n + 1, wm.config.state_size)).astype(np.float32),
            rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
            reason,
        )

    rows = open_loop_endings.score(model, [episode(6, "off_route"), episode(5, None), episode(2, "collision")], [0, 3])
    k0, k3 = rows
    assert (k0["endings"], k0["reasons"]) == (3 - 1, {"off_route": 1, "collision": 1})  # the time limit is no failure
    assert k3["endings"] == 1  # the 2-step collision episode has no frame 3 steps before its end
    assert k0["false_alarm_windows"] == 5 + 4 + 1  # frames 1 .. n - 1 of each episode
    assert k3["false_alarm_windows"] == 3 + 2 + 0  # frames 3 .. n - 1
    assert 0.0 <= k0["p_ended"] <= 1.0 and 0.0 <= k3["false_alarm"] <= 1.0


def test_a_run_writes_one_row_per_k(tmp_path, untrained_model):
    out = tmp_path / "endings.md"
    open_loop_endings.main(
        [
            "--model", str(untrained_model), "--env-id", "SafeBEV-LaneKeep-v0", "--bev-size", "32",
            "--episodes", "2", "--max-steps", "8", "--ks", "0", "2", "--out", str(out),
        ]
    )  # fmt: skip
    text = out.read_text()
    assert [line.split("|")[1].strip() for line in text.splitlines() if line.startswith("| ") and "|---" not in line][1:] == [
        "0",
        "2",
    ]
    assert "2 episodes of at most 8 steps" in text and "--ks 0 2" in text


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--bev-size", "48"], "--bev-size and --speed-channel"),
        (["--env-config", "[1]"], "JSON object"),
        (["--ks", "-1"], "--ks"),
    ],
)
def test_bad_arguments_are_refused(untrained_model, flags, match):
    with pytest.raises(SystemExit, match=match):
        open_loop_endings.main(["--model", str(untrained_model), "--env-id", "SafeBEV-LaneKeep-v0", *flags])
