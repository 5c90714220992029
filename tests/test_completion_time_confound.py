"""``benchmarks/completion_time_confound.py``: completed episodes read out of a replay buffer, wrapped or not."""

import numpy as np
import pytest
from benchmark_scripts import load
from gymnasium import spaces

from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer

confound = load("completion_time_confound")


def _buffer(size: int, episodes: list[tuple[list[int], float]]) -> SequenceReplayBuffer:
    """Episodes given as (speed levels of their frames, reward of the last step); per-step reward 1."""
    buffer = SequenceReplayBuffer(size, spaces.Box(0, 255, (4, 2, 2), np.uint8), spaces.Box(-1, 1, (2,)), device="cpu")
    for levels, last_reward in episodes:
        for t, level in enumerate(levels):
            frame = np.zeros((1, 4, 2, 2), np.uint8)
            frame[:, 3] = level
            last = t == len(levels) - 1
            buffer.add(
                frame,
                np.zeros((1, 2)),
                np.array([last_reward if last else 1.0]),
                np.zeros(1),
                np.array([t == 0]),
                np.array([last]),
            )
    return buffer


def test_one_row_per_completed_episode_with_its_arrival_speed():
    buffer = _buffer(32, [([0, 100, 200, 250], 90.0), ([0, 50, 60], -1.0), ([0, 170, 180], 120.0)])
    rows = confound.completions(buffer, speed_channel=3, threshold=20.0)
    # (steps to arrive, completion reward, level on the frame before arrival, mean level of frames 1 .. before it)
    np.testing.assert_allclose(rows, [[3, 90.0, 200, 150], [2, 120.0, 170, 170]])


def test_a_wrapped_buffer_is_read_oldest_first_and_skips_the_cut_episode():
    # 11 rows into 8: the first episode's first 3 rows are overwritten, so it has no first frame left
    buffer = _buffer(8, [([0, 10, 20, 30, 40], 50.0), ([0, 100, 200], 60.0), ([0, 120, 140], 70.0)])
    assert buffer.full[0]
    rows = confound.completions(buffer, speed_channel=3, threshold=20.0)
    np.testing.assert_allclose(rows, [[2, 60.0, 100, 100], [2, 70.0, 120, 120]])


def test_a_channel_out_of_range_is_refused():
    buffer = _buffer(8, [([0, 100], 50.0)])
    with pytest.raises(SystemExit, match="bev_speed_channel"):
        confound.completions(buffer, speed_channel=4, threshold=20.0)
