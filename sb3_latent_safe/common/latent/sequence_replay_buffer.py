"""
Sequence replay buffer for the latent world model (docs/design.md section 4).

Frames are stored once, as ``uint8``, in a ring of shape ``(buffer_size, n_envs, C, H, W)``: column ``e``
holds the stream of env ``e`` in time order, with its own write pointer. Row ``t`` of a stream follows
Dreamer's convention::

    row t:  o_t   a_{t-1}   r_t   c_t   is_first_t   is_terminal_t

that is, the frame, the action that *led to* it, and the reward and cost received on *arriving* at it.
On an ``is_first`` row (the first frame of an episode, straight after ``reset()``) the action, reward
and cost are zeros. An episode that ends by termination has ``is_terminal = True`` on its last row; one
cut by a time limit does not (``cont = 1 - is_terminal``). With SB3's auto-resetting ``VecEnv`` an env that
finishes yields two rows in one step (its terminal frame, then the first frame of the next episode);
:meth:`SequenceReplayBuffer.add_vec_step` writes them, which is why each column has its own pointer.

:meth:`SequenceReplayBuffer.sample` draws chunks of ``L`` consecutive rows of one env: a chunk may span
episodes (``is_first`` resets the RSSM inside it) but never runs across a column's write pointer, so it
never joins the newest row to the oldest.
"""

import os
import warnings
import zipfile
import zlib
from typing import IO, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import get_device

from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.persistence import CorruptCheckpointError, atomic_write

try:  # SB3 does not need psutil; fall back to /proc/meminfo without it
    import psutil
except ImportError:  # pragma: no cover - depends on the machine
    psutil = None

__all__ = ["SequenceReplayBuffer", "available_memory_bytes"]

_SAVE_FORMAT_VERSION = 1
#: the members of a saved buffer beside the ``_ARRAYS`` (``np.savez`` stores each as ``<name>.npy``)
_SAVE_HEADER = ("version", "buffer_size", "n_envs", "obs_low", "obs_high", "action_low", "action_high", "action_dtype")
# what numpy and zipfile raise on a damaged .npz: a bad zip or CRC, a cut deflate stream, a short or garbled .npy
# header ("cannot reshape", "header does not contain ..."), pickled bytes where an array should be
_NPZ_DAMAGE_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, ValueError, KeyError, UnicodeDecodeError)


def available_memory_bytes() -> int | None:
    """
    Memory the OS can give this process now, in bytes.

    :return: ``psutil.virtual_memory().available`` if psutil is installed, else ``MemAvailable`` of
        ``/proc/meminfo``, else ``None`` (unknown)
    """
    if psutil is not None:
        return int(psutil.virtual_memory().available)
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # the value is in kB
    except OSError:
        pass
    return None


def _is_01_integer(array: np.ndarray) -> bool:
    return bool(np.issubdtype(array.dtype, np.integer) and np.isin(array, (0, 1)).all())


class SequenceReplayBuffer:
    """
    Replay buffer of real steps, sampled as chunks of consecutive steps for the world model.

    :param buffer_size: rows kept per env (the ring's length); the oldest rows are overwritten
    :param observation_space: ``Box`` of channel-first ``uint8`` frames ``(C, H, W)``
    :param action_space: ``Box`` of actions ``(A,)``
    :param device: device of the sampled tensors
    :param n_envs: number of envs writing to the buffer (one column each)
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    is_first: np.ndarray
    is_terminal: np.ndarray

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        device: th.device | str = "auto",
        n_envs: int = 1,
    ):
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
            raise ValueError(f"observation_space must be a Box of channel-first frames (C, H, W), got {observation_space}")
        if observation_space.dtype != np.uint8:
            raise TypeError(f"observation_space must have dtype uint8, got {observation_space.dtype}")
        if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
            raise ValueError(f"action_space must be a 1-D Box, got {action_space}")
        if int(buffer_size) < 1 or int(n_envs) < 1:
            raise ValueError(f"buffer_size and n_envs must be >= 1, got buffer_size={buffer_size}, n_envs={n_envs}")
        self.buffer_size = int(buffer_size)
        self.observation_space = observation_space
        self.action_space = action_space
        self.device = get_device(device)
        self.n_envs = int(n_envs)
        self.obs_shape: tuple[int, ...] = tuple(observation_space.shape)
        self.action_dim = int(action_space.shape[0])

        needed = self.estimate_nbytes(self.buffer_size, self.obs_shape, self.action_dim, self.n_envs)
        available = available_memory_bytes()
        if available is None:
            warnings.warn("cannot read the available memory; SequenceReplayBuffer skips its memory check", stacklevel=2)
        elif needed > available:
            per_row = needed // self.buffer_size
            raise MemoryError(
                f"SequenceReplayBuffer(buffer_size={self.buffer_size}, n_envs={self.n_envs}) needs {needed} bytes "
                f"({needed / 2**30:.2f} GiB) but only {available} bytes ({available / 2**30:.2f} GiB) are available: "
                f"use a smaller buffer_size (at most about {available // per_row})"
            )

        size, n = self.buffer_size, self.n_envs
        self.observations = np.zeros((size, n, *self.obs_shape), dtype=np.uint8)
        self.actions = np.zeros((size, n, self.action_dim), dtype=np.float32)
        self.rewards = np.zeros((size, n), dtype=np.float32)
        self.costs = np.zeros((size, n), dtype=np.float32)
        self.is_first = np.zeros((size, n), dtype=bool)
        self.is_terminal = np.zeros((size, n), dtype=bool)
        # Per-env write pointer and fill flag: envs that finish an episode write two rows in one VecEnv step.
        self.pos = np.zeros(n, dtype=np.int64)
        self.full = np.zeros(n, dtype=bool)

    @staticmethod
    def estimate_nbytes(buffer_size: int, obs_shape: tuple[int, ...], action_dim: int, n_envs: int = 1) -> int:
        """
        Bytes the buffer's arrays take.

        :param buffer_size: rows per env
        :param obs_shape: frame shape ``(C, H, W)``
        :param action_dim: action size ``A``
        :param n_envs: number of envs
        :return: the size in bytes
        """
        per_row = int(np.prod(obs_shape)) + 4 * action_dim + 4 + 4 + 1 + 1  # uint8 frame, f32 action/reward/cost, 2 bools
        return int(buffer_size) * int(n_envs) * per_row

    @property
    def steps_per_env(self) -> np.ndarray:
        """Rows held by each env's column, ``(n_envs,)``."""
        return np.where(self.full, self.buffer_size, self.pos)

    def size(self) -> int:
        """
        :return: rows held over all envs (SB3's buffers count per env; see :attr:`steps_per_env`)
        """
        return int(self.steps_per_env.sum())

    def reset(self) -> None:
        """Forget every row (the arrays are kept)."""
        self.pos[:] = 0
        self.full[:] = False

    def _check(self, name: str, value: Any, shape: tuple[int, ...], kind: str) -> np.ndarray:
        array = np.asarray(value)
        if kind == "uint8" and array.dtype != np.uint8:
            raise TypeError(f"{name} must have dtype uint8 (channel-first frames), got {array.dtype}")
        if kind == "bool" and array.dtype != np.bool_ and not _is_01_integer(array):
            raise TypeError(f"{name} must be bool (or 0/1 integers), got dtype {array.dtype}")
        if kind == "float" and not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
            raise TypeError(f"{name} must be a float array, got dtype {array.dtype}")
        if array.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
        if kind == "float" and not np.isfinite(array).all():
            raise ValueError(f"{name} must be finite, got {array.ravel()[~np.isfinite(array.ravel())][:4].tolist()}")
        return array

    def add(
        self,
        obs: np.ndarray,
        prev_action: np.ndarray,
        reward: np.ndarray,
        cost: np.ndarray,
        is_first: np.ndarray,
        is_terminal: np.ndarray,
        env_indices: np.ndarray | None = None,
    ) -> None:
        """
        Append one row to the column of each env (see the module docstring for the row convention).

        :param obs: ``o_t`` ``(n, C, H, W)``, ``uint8``
        :param prev_action: ``a_{t-1}``, the action that led to ``o_t``, ``(n, A)``; stored as zeros on ``is_first`` rows
        :param reward: ``r_t`` ``(n,)``; stored as zero on ``is_first`` rows
        :param cost: ``c_t`` in [0, 1] ``(n,)``; stored as zero on ``is_first`` rows
        :param is_first: ``(n,)`` bool, ``o_t`` is the first frame of an episode
        :param is_terminal: ``(n,)`` bool, the episode terminated on arriving at ``o_t`` (not a truncation)
        :param env_indices: the envs the rows belong to (``n`` distinct indices); all ``n_envs`` envs if ``None``
        """
        if env_indices is None:
            envs = np.arange(self.n_envs)
        else:
            envs = np.asarray(env_indices, dtype=np.int64).reshape(-1)
            if len(np.unique(envs)) != len(envs) or (len(envs) and (envs.min() < 0 or envs.max() >= self.n_envs)):
                raise ValueError(f"env_indices must be distinct indices in [0, {self.n_envs}), got {envs.tolist()}")
        n = len(envs)
        obs = self._check("obs", obs, (n, *self.obs_shape), "uint8")
        prev_action = self._check("prev_action", prev_action, (n, self.action_dim), "float")
        reward = self._check("reward", reward, (n,), "float")
        cost = self._check("cost", cost, (n,), "float")
        if ((cost < 0) | (cost > 1)).any():
            raise ValueError(f"cost must be in [0, 1] (the cost head is a Bernoulli), got {cost.tolist()}")
        is_first = self._check("is_first", is_first, (n,), "bool").astype(bool)
        is_terminal = self._check("is_terminal", is_terminal, (n,), "bool").astype(bool)
        if (is_first & is_terminal).any():
            raise ValueError("a row cannot be both is_first and is_terminal")

        rows = self.pos[envs]
        self.observations[rows, envs] = obs
        self.actions[rows, envs] = np.where(is_first[:, None], 0.0, prev_action)
        self.rewards[rows, envs] = np.where(is_first, 0.0, reward)
        self.costs[rows, envs] = np.where(is_first, 0.0, cost)
        self.is_first[rows, envs] = is_first
        self.is_terminal[rows, envs] = is_terminal
        self.pos[envs] += 1
        wrapped = self.pos[envs] == self.buffer_size
        self.full[envs[wrapped]] = True
        self.pos[envs[wrapped]] = 0

    def add_reset(self, obs: np.ndarray, env_indices: np.ndarray | None = None) -> None:
        """
        Append the first frame of an episode (an ``is_first`` row with zero action, reward and cost).

        :param obs: frames returned by ``reset()``, ``(n, C, H, W)``, ``uint8``
        :param env_indices: the envs they belong to; all envs if ``None``
        """
        n = self.n_envs if env_indices is None else len(np.asarray(env_indices).reshape(-1))
        self.add(
            obs,
            np.zeros((n, self.action_dim), dtype=np.float32),
            np.zeros(n, dtype=np.float32),
            np.zeros(n, dtype=np.float32),
            np.ones(n, dtype=bool),
            np.zeros(n, dtype=bool),
            env_indices,
        )

    def add_vec_step(
        self,
        new_obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        costs: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Append the outcome of one step of an SB3 (auto-resetting) ``VecEnv``.

        An env that did not finish gets one row ``(new_obs, action, reward, cost)``. An env that finished
        gets its terminal row, from ``infos[i]["terminal_observation"]`` (``is_terminal`` unless
        ``infos[i]["TimeLimit.truncated"]``), and then the ``is_first`` row of the next episode, from
        ``new_obs``. Call :meth:`add_reset` once with the frames of the first ``VecEnv.reset()``.

        :param new_obs: frames returned by ``step`` ``(n_envs, C, H, W)`` (after ``VecTransposeImage``)
        :param actions: the actions sent to ``step`` ``(n_envs, A)``
        :param rewards: ``(n_envs,)``
        :param costs: ``infos[i]["cost"]`` ``(n_envs,)``
        :param dones: ``(n_envs,)``
        :param infos: the step's infos
        """
        dones = np.asarray(dones, dtype=bool).reshape(-1)
        done_envs = np.flatnonzero(dones)
        arrived = np.array(new_obs, copy=True)
        truncated = np.zeros(self.n_envs, dtype=bool)
        for i in done_envs:
            if "terminal_observation" not in infos[i]:
                raise KeyError(f"infos[{i}] of a finished env has no 'terminal_observation' (is the env an SB3 VecEnv?)")
            arrived[i] = infos[i]["terminal_observation"]
            truncated[i] = bool(infos[i].get("TimeLimit.truncated", False))
        self.add(arrived, actions, rewards, costs, np.zeros(self.n_envs, dtype=bool), dones & ~truncated)
        if len(done_envs):
            self.add_reset(np.asarray(new_obs)[done_envs], env_indices=done_envs)

    def sample(
        self, batch_size: int, chunk_length: int, *, recent_fraction: float = 0.0, recent_steps: int = 0
    ) -> SequenceBatch:
        """
        Draw ``batch_size`` chunks of ``chunk_length`` consecutive rows, uniformly over every (env, start) pair
        whose chunk stays inside the rows written so far. Uses ``np.random`` (seeded by SB3's ``set_random_seed``).

        :param batch_size: ``B``
        :param chunk_length: ``L``
        :param recent_fraction: share of the ``B`` chunks drawn instead from each env's newest ``recent_steps`` rows
            (uniformly over those (env, start) pairs), so that the newest data, which a uniform draw over a growing
            buffer reaches least, are trained on at once (DreamerV3's replay mixes its newest data in the same way).
            ``0`` draws exactly as before, the same random numbers
        :param recent_steps: the newest rows per env that the recent chunks lie in (at least ``L``)
        :return: tensors ``(B, L, ...)`` on :attr:`device`
        """
        length = int(chunk_length)
        if length < 1 or length > self.buffer_size:
            raise ValueError(f"chunk_length must be in [1, buffer_size={self.buffer_size}], got {chunk_length}")
        if not 0.0 <= recent_fraction <= 1.0:
            raise ValueError(f"recent_fraction must be in [0, 1], got {recent_fraction}")
        held = self.steps_per_env
        starts = np.maximum(held - length + 1, 0)  # valid chunk starts per env
        if starts.sum() == 0:
            raise ValueError(
                f"cannot sample chunks of chunk_length={length}: the buffer holds {held.tolist()} steps per env, "
                f"fewer than {length} in every env; collect more steps first"
            )
        n_recent = int(round(int(batch_size) * recent_fraction))
        envs, offsets = _draw(starts, int(batch_size) - n_recent)
        if n_recent:
            # the newest starts of each env: those whose chunk ends within its newest max(recent_steps, L) rows
            recent = np.minimum(starts, max(int(recent_steps), length) - length + 1)
            recent_envs, recent_offsets = _draw(recent, n_recent)
            envs = np.concatenate([envs, recent_envs])
            offsets = np.concatenate([offsets, recent_offsets + starts[recent_envs] - recent[recent_envs]])
        oldest = np.where(self.full[envs], self.pos[envs], 0)  # physical row of each env's oldest step
        rows = (oldest[:, None] + offsets[:, None] + np.arange(length)) % self.buffer_size  # (B, L)
        cols = envs[:, None]

        def to_torch(array: np.ndarray) -> th.Tensor:
            return th.from_numpy(array).to(self.device)

        return SequenceBatch(
            observations=to_torch(self.observations[rows, cols]),  # (B, L, C, H, W) uint8
            actions=to_torch(self.actions[rows, cols]),
            rewards=to_torch(self.rewards[rows, cols]),
            costs=to_torch(self.costs[rows, cols]),
            is_first=to_torch(self.is_first[rows, cols]),
            is_terminal=to_torch(self.is_terminal[rows, cols]),
        )

    _ARRAYS = ("observations", "actions", "rewards", "costs", "is_first", "is_terminal", "pos", "full")

    def save(self, path: str | os.PathLike | IO[bytes]) -> None:
        """
        Write the buffer to an uncompressed ``.npz`` file (exact round-trip with :meth:`load`).

        :param path: file path (written as given, no suffix added, atomically: a temporary file in the same folder,
            then ``os.replace``, so a save that fails leaves the previous file whole) or binary file object
        """
        obs_space, act_space = self.observation_space, self.action_space
        fields = {name: getattr(self, name) for name in self._ARRAYS}
        fields |= {
            "version": np.array(_SAVE_FORMAT_VERSION),
            "buffer_size": np.array(self.buffer_size),
            "n_envs": np.array(self.n_envs),
            "obs_low": obs_space.low,
            "obs_high": obs_space.high,
            "action_low": act_space.low,
            "action_high": act_space.high,
            "action_dtype": np.array(str(act_space.dtype)),
        }
        if isinstance(path, (str, os.PathLike)):
            with atomic_write(path) as file:
                np.savez(file, **fields)
        else:
            np.savez(path, **fields)

    @classmethod
    def load(cls, path: str | os.PathLike | IO[bytes], device: th.device | str = "auto") -> "SequenceReplayBuffer":
        """
        Read a buffer written by :meth:`save`. The file is only read, never written.

        :param path: file path or binary file object
        :param device: device of the sampled tensors
        :return: the buffer
        :raise CorruptCheckpointError: (a ``ValueError``, as ``LatentSWPPO.load`` raises for a damaged model) the file
            is truncated, corrupt or not a saved buffer; the message names it
        :raise ValueError: the file was saved in another format version
        """
        where = f"replay buffer {os.fspath(path)!r}" if isinstance(path, (str, os.PathLike)) else "replay buffer (file object)"
        _check_buffer_zip(path, where)
        buffer, version_error = None, None
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [name for name in (*_SAVE_HEADER, *cls._ARRAYS) if name not in data.files]
                if "version" in missing:
                    raise _corrupt_buffer(where, f"no 'version' member (members: {data.files}): not a saved buffer")
                version = int(data["version"])
                if version != _SAVE_FORMAT_VERSION:
                    version_error = ValueError(
                        f"{where}: SequenceReplayBuffer save format version {version}, expected {_SAVE_FORMAT_VERSION}; "
                        "load it with the sb3_latent_safe version that saved it"
                    )
                elif missing:
                    raise _corrupt_buffer(where, f"members {missing} are missing")
                else:
                    buffer = cls(
                        int(data["buffer_size"]),
                        spaces.Box(data["obs_low"], data["obs_high"], dtype=np.uint8),
                        spaces.Box(data["action_low"], data["action_high"], dtype=np.dtype(str(data["action_dtype"]))),
                        device=device,
                        n_envs=int(data["n_envs"]),
                    )
                    for name in cls._ARRAYS:  # one at a time: a second copy of every frame would double peak memory
                        array, target = data[name], getattr(buffer, name)
                        if array.shape != target.shape:
                            reason = f"member {name!r} has shape {array.shape}, the header says {target.shape}"
                            raise _corrupt_buffer(where, reason)
                        target[...] = array
        except CorruptCheckpointError:
            raise
        except _NPZ_DAMAGE_ERRORS as error:
            raise _corrupt_buffer(where, f"{type(error).__name__}: {error}") from error
        if version_error is not None:
            raise version_error
        assert buffer is not None
        return buffer


def _corrupt_buffer(where: str, reason: str) -> CorruptCheckpointError:
    return CorruptCheckpointError(
        f"{where} is truncated or corrupt ({reason}); it cannot be loaded (the file was only read, not changed). "
        "Load a good copy (save_replay_buffer writes a temporary file and renames it, so a save that failed part-way "
        "left the previous file whole: this one was damaged afterwards, or was not written by save_replay_buffer), or "
        "go on without it: a model loaded without load_replay_buffer starts with an empty replay buffer and refills "
        "it, seed phase first."
    )


def _check_buffer_zip(path: str | os.PathLike | IO[bytes], where: str) -> None:
    """The file is a readable zip whose every member passes its CRC-32 check (a file object's position is kept)."""
    start = None if isinstance(path, (str, os.PathLike)) else path.tell()
    try:
        with zipfile.ZipFile(path) as archive:
            bad_member = archive.testzip()  # reads every member and checks its CRC-32
        if bad_member is not None:
            raise _corrupt_buffer(where, f"member {bad_member!r} fails its CRC-32 check")
    except (zipfile.BadZipFile, zlib.error, EOFError) as error:
        reason = f"{type(error).__name__}: {error}"
        if str(error) == "File is not a zip file":
            reason += ": the zip directory that ends every .npz is not there, so the file was cut short or is no .npz"
        raise _corrupt_buffer(where, reason) from error
    finally:
        if start is not None:
            path.seek(start)  # type: ignore[union-attr]


def _draw(counts: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uniform draws over the pairs (env ``e``, index ``< counts[e]``): the envs and the indices."""
    flat = np.random.randint(0, counts.sum(), size=n)
    ends = np.cumsum(counts)
    envs = np.searchsorted(ends, flat, side="right")  # (n,)
    return envs, flat - (ends[envs] - counts[envs])
