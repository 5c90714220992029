"""``benchmarks/throttle_value.py``: the real H-step returns it compares with imagination, the throttle shift, and a run
on an untrained model that writes one row per shift and the PPO term's pull."""

import numpy as np
import pytest
from benchmark_scripts import load
from helpers import save_untrained_latent

throttle_value = load("throttle_value")


def test_real_returns_are_discounted_and_cut_at_the_episode_end():
    rows = {
        "reward": np.array([1.0, 2.0, 4.0, 8.0]),
        "episode": np.array([0, 0, 1, 1]),
        "terminal": np.array([False, True, False, False]),
    }
    out = throttle_value.real_outcomes(rows, horizon=3, gamma=0.5)
    # step 0: 1 + 0.5 * 2, then its episode ends; step 2: 4 + 0.5 * 8, then the data ends (not an episode end)
    np.testing.assert_allclose(out["return"], [2.0, 2.0, 8.0, 8.0])
    np.testing.assert_array_equal(out["end"], [1.0, 1.0, 0.0, 0.0])


def test_the_shift_moves_the_throttle_only_and_stays_inside_the_bounds():
    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    np.testing.assert_allclose(throttle_value.shifted(np.array([[0.9, 0.3]]), 0.25, low, high), [[1.0, 0.3]])
    np.testing.assert_allclose(throttle_value.shifted(np.array([[-0.5, -0.3]]), -0.25, low, high), [[-0.75, -0.3]])


@pytest.fixture
def untrained_model(tmp_path):
    """An untrained LatentSWPPO on 32 px LaneKeep frames, saved; its path."""
    path = tmp_path / "model.zip"
    save_untrained_latent(path)
    return path


def test_a_run_writes_one_row_per_shift_and_the_ppo_pull(tmp_path, untrained_model):
    path = untrained_model
    out = tmp_path / "value.md"
    throttle_value.main(
        [
            "--model", str(path), "--env-id", "SafeBEV-LaneKeep-v0", "--bev-size", "32", "--shifts", "-0.5", "0", "0.5",
            "--steps", "5", "--horizon", "3", "--repeats", "2", "--out", str(out),
        ]
    )  # fmt: skip
    text = out.read_text()
    rows = [line for line in text.splitlines() if line.startswith(("| -", "| +"))]
    assert [row.split("|")[1].strip() for row in rows] == ["-0.50", "+0.00", "+0.50"]
    assert "PPO term's pull on the location at shift 0" in text and "throttle " in text


def test_a_model_trained_on_other_frames_is_refused(untrained_model):
    with pytest.raises(SystemExit, match="--bev-size and --speed-channel"):
        throttle_value.main(["--model", str(untrained_model), "--env-id", "SafeBEV-LaneKeep-v0", "--bev-size", "48"])
