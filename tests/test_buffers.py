"""SequenceReplayBuffer: row convention, chunk sampling, memory checks, save/load and bad input."""

import io
import os
import tracemalloc
import zipfile

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecTransposeImage
from synthetic_env import SyntheticBEVEnv

from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer
from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.persistence import CorruptCheckpointError

OBS_SPACE = spaces.Box(0, 255, (3, 8, 8), dtype=np.uint8)
ACT_SPACE = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)


def make_buffer(buffer_size: int = 20, n_envs: int = 2) -> SequenceReplayBuffer:
    return SequenceReplayBuffer(buffer_size, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=n_envs)


def add_counted_step(buffer: SequenceReplayBuffer, t: int, is_first: bool = False, is_terminal: bool = False) -> None:
    """A row whose fields encode the step counter ``t`` (frame channel 0, action 0, reward) and the env (channel 1)."""
    n = buffer.n_envs
    env = np.arange(n)
    obs = np.full((n, *OBS_SPACE.shape), t % 256, dtype=np.uint8)
    obs[:, 1] = env[:, None, None]
    action = np.stack([np.full(n, float(t)), env.astype(float)], axis=1).astype(np.float32)
    buffer.add(
        obs,
        action,
        np.full(n, float(t)),
        np.full(n, float(t % 2)),
        np.full(n, is_first),
        np.full(n, is_terminal),
    )


def test_sample_shapes_and_dtypes():
    buffer = make_buffer()
    for t in range(10):
        add_counted_step(buffer, t, is_first=t == 0)
    batch = buffer.sample(5, 4)
    assert isinstance(batch, SequenceBatch)
    assert batch.observations.shape == (5, 4, 3, 8, 8) and batch.observations.dtype == th.uint8
    assert batch.actions.shape == (5, 4, 2) and batch.actions.dtype == th.float32
    for field in (batch.rewards, batch.costs, batch.is_first, batch.is_terminal):
        assert field.shape == (5, 4)
    assert batch.is_first.dtype == th.bool and batch.is_terminal.dtype == th.bool
    assert all(x.device.type == "cpu" for x in batch)
    assert buffer.size() == 20 and buffer.steps_per_env.tolist() == [10, 10]


def test_is_first_rows_store_zero_action_reward_cost():
    buffer = make_buffer(n_envs=1)
    buffer.add(np.zeros((1, 3, 8, 8), np.uint8), np.ones((1, 2)), np.ones(1), np.ones(1), np.ones(1, bool), np.zeros(1, bool))
    assert buffer.actions[0, 0].tolist() == [0.0, 0.0]
    assert buffer.rewards[0, 0] == 0.0 and buffer.costs[0, 0] == 0.0 and buffer.is_first[0, 0]


def test_chunks_are_consecutive_and_never_cross_the_write_pointer():
    buffer = make_buffer(buffer_size=20)
    for t in range(47):  # wraps twice; the oldest row is t = 27
        add_counted_step(buffer, t, is_first=t % 9 == 0)
    np.random.seed(0)
    batch = buffer.sample(500, 8)
    steps = batch.observations[:, :, 0, 0, 0].long()
    assert th.all(steps[:, 1:] - steps[:, :-1] == 1), "a chunk joined the newest row to the oldest"
    assert steps.min() >= 27 and steps.max() <= 46
    # every valid start is drawn, in both envs, and chunks span episodes (is_first inside a chunk)
    assert set(steps[:, 0].tolist()) == set(range(27, 46 - 8 + 2))
    assert set(batch.observations[:, 0, 1, 0, 0].tolist()) == {0, 1}
    assert batch.is_first[:, 1:].any()
    # the other fields travel with their frame; a, r, c are zeros on is_first rows
    not_first = ~batch.is_first
    assert th.equal(batch.actions[..., 0][not_first], steps[not_first].float())
    assert th.equal(batch.rewards[not_first], steps[not_first].float())
    assert th.all(batch.actions[batch.is_first] == 0) and th.all(batch.rewards[batch.is_first] == 0)


def test_recent_chunks_lie_in_the_newest_rows_and_a_zero_share_draws_as_before():
    buffer = make_buffer(buffer_size=20)
    for t in range(47):  # wrapped: rows t = 27 .. 46 are held
        add_counted_step(buffer, t, is_first=t % 9 == 0)
    np.random.seed(1)
    plain = buffer.sample(64, 4)
    np.random.seed(1)
    zero_share = buffer.sample(64, 4, recent_fraction=0.0, recent_steps=6)
    assert all(th.equal(a, b) for a, b in zip(plain, zero_share, strict=True))

    np.random.seed(2)
    batch = buffer.sample(400, 4, recent_fraction=0.25, recent_steps=6)
    steps = batch.observations[:, :, 0, 0, 0].long()
    assert th.all(steps[:, 1:] - steps[:, :-1] == 1)
    uniform, recent = steps[:300], steps[300:]
    # the recent chunks end within the newest 6 rows of their env (41 .. 46), both envs drawn, every such start
    assert set(recent[:, 0].tolist()) == {41, 42, 43}
    assert set(batch.observations[300:, 0, 1, 0, 0].tolist()) == {0, 1}
    assert uniform[:, 0].min() == 27  # the rest still reach the oldest rows
    # a window shorter than the chunk holds the newest chunk only
    only_newest = buffer.sample(10, 4, recent_fraction=1.0, recent_steps=2).observations[:, 0, 0, 0, 0]
    assert set(only_newest.tolist()) == {43}


@pytest.mark.parametrize("fraction", [-0.1, 1.5])
def test_recent_fraction_outside_zero_one_is_refused(fraction):
    buffer = make_buffer()
    for t in range(10):
        add_counted_step(buffer, t, is_first=t == 0)
    with pytest.raises(ValueError, match="recent_fraction must be in"):
        buffer.sample(4, 4, recent_fraction=fraction)


def test_sampling_needs_chunk_length_steps():
    buffer = make_buffer(buffer_size=20)
    for t in range(7):
        add_counted_step(buffer, t, is_first=t == 0)
    with pytest.raises(ValueError, match=r"chunk_length=8.*\[7, 7\] steps per env"):
        buffer.sample(4, 8)
    add_counted_step(buffer, 7)
    assert buffer.sample(4, 8).actions.shape == (4, 8, 2)  # exactly L steps: samples
    with pytest.raises(ValueError, match="chunk_length"):
        buffer.sample(4, 21)


def test_envs_written_separately_sample_only_where_enough_steps():
    buffer = make_buffer(buffer_size=20, n_envs=2)
    obs = np.zeros((1, 3, 8, 8), np.uint8)
    for t in range(6):
        buffer.add(obs + t, [[t, 0]], [t], [0], [t == 0], [False], env_indices=[1])
    buffer.add(obs, [[0, 0]], [0], [0], [True], [False], env_indices=[0])
    assert buffer.steps_per_env.tolist() == [1, 6]
    batch = buffer.sample(10, 5)
    steps = batch.observations[:, :, 0, 0, 0].long()
    assert th.all(steps[:, 1:] - steps[:, :-1] == 1)
    with pytest.raises(ValueError, match="env_indices"):
        buffer.add(obs.repeat(2, 0), np.zeros((2, 2)), [0, 0], [0, 0], [0, 0], [0, 0], env_indices=[1, 1])


def test_add_vec_step_writes_terminal_then_first_rows():
    venv = VecTransposeImage(DummyVecEnv([lambda: SyntheticBEVEnv(size=16, max_steps=5)] * 2))
    buffer = SequenceReplayBuffer(40, venv.observation_space, venv.action_space, device="cpu", n_envs=2)
    venv.seed(0)
    obs = venv.reset()
    buffer.add_reset(obs)
    terminal_frames = []
    for _ in range(7):
        actions = np.full((2, 2), 0.5, dtype=np.float32)
        obs, rewards, dones, infos = venv.step(actions)
        costs = np.array([info["cost"] for info in infos])
        buffer.add_vec_step(obs, actions, rewards, costs, dones, infos)
        terminal_frames += [info["terminal_observation"] for info in infos if "terminal_observation" in info]
    # max_steps=5: rows 0 (reset), 1..5 (steps, the 5th truncated, not terminal), 6 (next reset), 7, 8
    assert buffer.steps_per_env.tolist() == [9, 9]
    assert buffer.is_first[:9, 0].tolist() == [True, False, False, False, False, False, True, False, False]
    assert not buffer.is_terminal[:9].any()
    np.testing.assert_array_equal(buffer.observations[5, 0], terminal_frames[0])
    np.testing.assert_array_equal(buffer.actions[1:6, 0], np.full((5, 2), 0.5))
    assert buffer.actions[6, 0].tolist() == [0.0, 0.0]


def test_memory_check_refuses_a_buffer_that_cannot_fit():
    with pytest.raises(MemoryError, match=r"buffer_size=10000000000\b.*bytes.*smaller buffer_size"):
        SequenceReplayBuffer(10**10, spaces.Box(0, 255, (3, 64, 64), np.uint8), ACT_SPACE, device="cpu")


@pytest.mark.parametrize(
    "field, value, error, message",
    [
        ("obs", np.zeros((2, 3, 8, 9), np.uint8), ValueError, r"obs must have shape \(2, 3, 8, 8\)"),
        ("obs", np.zeros((2, 8, 8, 3), np.uint8), ValueError, r"obs must have shape \(2, 3, 8, 8\)"),
        ("obs", np.zeros((2, 3, 8, 8), np.float32), TypeError, "obs must have dtype uint8"),
        ("prev_action", np.zeros((2, 3)), ValueError, r"prev_action must have shape \(2, 2\)"),
        ("reward", np.array([0.0, np.nan]), ValueError, "reward must be finite"),
        ("cost", np.array([np.nan, 0.0]), ValueError, "cost must be finite"),
        ("cost", np.array([2.0, 0.0]), ValueError, r"cost must be in \[0, 1\]"),
        ("is_first", np.array([0.5, 0.0]), TypeError, "is_first must be bool"),
    ],
)
def test_bad_input_names_the_field(field, value, error, message):
    buffer = make_buffer()
    row = dict(
        obs=np.zeros((2, 3, 8, 8), np.uint8),
        prev_action=np.zeros((2, 2), np.float32),
        reward=np.zeros(2),
        cost=np.zeros(2),
        is_first=np.zeros(2, bool),
        is_terminal=np.zeros(2, bool),
    )
    row[field] = value
    with pytest.raises(error, match=message):
        buffer.add(**row)
    assert buffer.size() == 0


def test_bad_spaces():
    with pytest.raises(TypeError, match="uint8"):
        SequenceReplayBuffer(10, spaces.Box(0, 1, (3, 8, 8), np.float32), ACT_SPACE)
    with pytest.raises(ValueError, match=r"\(C, H, W\)"):
        SequenceReplayBuffer(10, spaces.Box(0, 255, (8, 8), np.uint8), ACT_SPACE)


@pytest.mark.parametrize("fill", [13, 45])
def test_save_load_exact_round_trip(tmp_path, fill):
    buffer = make_buffer(buffer_size=20)
    rng = np.random.default_rng(0)
    for t in range(fill):
        buffer.add(
            rng.integers(0, 256, (2, 3, 8, 8), dtype=np.uint8),
            rng.normal(size=(2, 2)),
            rng.normal(size=2),
            rng.integers(0, 2, 2),
            np.array([t % 7 == 0] * 2),
            np.array([t % 7 == 6, False]),
        )
    path = tmp_path / "buffer.npz"
    buffer.save(path)
    loaded = SequenceReplayBuffer.load(path, device="cpu")
    for name in SequenceReplayBuffer._ARRAYS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(buffer, name), err_msg=name)
        assert getattr(loaded, name).dtype == getattr(buffer, name).dtype
    assert loaded.observation_space == buffer.observation_space and loaded.action_space == buffer.action_space
    np.random.seed(3)
    first = buffer.sample(6, 5)
    np.random.seed(3)
    second = loaded.sample(6, 5)
    assert all(th.equal(a, b) for a, b in zip(first, second, strict=True))
    # file objects work too
    stream = io.BytesIO()
    buffer.save(stream)
    stream.seek(0)
    np.testing.assert_array_equal(SequenceReplayBuffer.load(stream).observations, buffer.observations)


def saved_buffer_bytes(tmp_path) -> bytes:
    buffer = make_buffer(buffer_size=20)
    for t in range(25):
        add_counted_step(buffer, t, is_first=t % 9 == 0)
    buffer.save(tmp_path / "saved.npz")
    return (tmp_path / "saved.npz").read_bytes()


def damaged_buffers(good: bytes) -> dict[str, bytes]:
    """Copies of a saved buffer damaged as a copy or a disk damages them, and files that are not buffers at all."""
    copies = {f"truncated to {fraction:.0%}": good[: int(len(good) * fraction)] for fraction in (0.0, 0.1, 0.5, 0.99)}
    copies["last byte cut"] = good[:-1]
    copies["random bytes"] = np.random.default_rng(0).integers(0, 256, len(good), dtype=np.uint8).tobytes()
    with zipfile.ZipFile(io.BytesIO(good)) as archive:
        info = archive.getinfo("observations.npy")  # stored (np.savez does not compress): its data starts after the header
    local_header = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    flipped = bytearray(good)
    flipped[local_header + info.compress_size // 2] ^= 0xFF
    copies["byte flipped in observations.npy"] = bytes(flipped)
    stream = io.BytesIO()
    np.save(stream, np.zeros(3))
    copies["a .npy array"] = stream.getvalue()
    version = io.BytesIO()
    np.save(version, np.array(1))
    stream = io.BytesIO()
    with zipfile.ZipFile(stream, "w") as archive:  # a valid zip with the version but without the arrays
        archive.writestr("version.npy", version.getvalue())
    copies["members missing"] = stream.getvalue()
    return copies


def test_truncated_or_corrupt_file_raises_corrupt_checkpoint_error_and_is_left_as_it_was(tmp_path):
    good = saved_buffer_bytes(tmp_path)
    copies = damaged_buffers(good)
    for label, content in copies.items():
        path = tmp_path / "damaged.npz"
        path.write_bytes(content)
        os.utime(path, ns=(1_000_000_000, 1_000_000_000))
        with pytest.raises(CorruptCheckpointError) as info:
            SequenceReplayBuffer.load(path, device="cpu")
        message = str(info.value)
        assert isinstance(info.value, ValueError), label  # as LatentSWPPO.load's error for a damaged model
        assert str(path) in message and "truncated or corrupt" in message, (label, message)
        assert "Load a good copy" in message and "without it" in message, (label, message)  # what to do
        assert path.read_bytes() == content and path.stat().st_mtime_ns == 1_000_000_000, label  # only read
        # the same from a file object
        with pytest.raises(CorruptCheckpointError, match=r"replay buffer \(file object\) is truncated or corrupt"):
            SequenceReplayBuffer.load(io.BytesIO(content), device="cpu")
    assert SequenceReplayBuffer.load(tmp_path / "saved.npz", device="cpu").size() == 40  # the good file still loads


def test_another_format_version_is_a_plain_value_error(tmp_path):
    good = saved_buffer_bytes(tmp_path)
    with np.load(io.BytesIO(good)) as data:
        fields = {name: data[name] for name in data.files}
    fields["version"] = np.array(99)
    np.savez(tmp_path / "future.npz", **fields)
    with pytest.raises(ValueError, match="save format version 99, expected 1") as info:
        SequenceReplayBuffer.load(tmp_path / "future.npz")
    assert not isinstance(info.value, CorruptCheckpointError)


def test_a_failed_save_leaves_the_previous_file_whole(tmp_path, monkeypatch):
    good = saved_buffer_bytes(tmp_path)

    def savez_then_fail(file, **fields):
        file.write(b"PK\x03\x04 half a buffer")
        raise OSError("No space left on device")

    monkeypatch.setattr(np, "savez", savez_then_fail)
    with pytest.raises(OSError, match="No space left"):
        make_buffer().save(tmp_path / "saved.npz")
    assert (tmp_path / "saved.npz").read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["saved.npz"]  # no temporary file left


def test_full_buffer_does_not_grow_memory():
    buffer = make_buffer(buffer_size=50)
    for t in range(50):
        add_counted_step(buffer, t, is_first=t == 0)
    assert buffer.full.all()
    arrays = {name: getattr(buffer, name) for name in ("observations", "actions", "rewards", "costs", "is_first")}
    nbytes = {name: a.nbytes for name, a in arrays.items()}
    tracemalloc.start()
    for t in range(50, 250):
        add_counted_step(buffer, t)
    current, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert current < 64 * 1024, f"{current} bytes still allocated after 200 adds to a full buffer"
    for name, array in arrays.items():
        assert getattr(buffer, name) is array and array.nbytes == nbytes[name]
    assert buffer.size() == 100
