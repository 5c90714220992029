"""
Checkpoints that survive crashes and resume exactly: atomic saves, clear errors on damaged files, RNG states.

SB3's ``save()`` writes the zip in place, so a crash or a full disk half-way through destroys the previous
checkpoint; its ``load()`` reports a truncated file as "wasn't a zip-file" and lets ``zlib``/``pickle``/``torch``
errors through for a damaged one; and it saves no random-number-generator state, so a loaded model continues with
``set_random_seed(seed)``'s fresh streams instead of the ones the run had reached. This module fixes the three for
any SB3 algorithm:

- :func:`save_checkpoint` writes the zip to a temporary file in the target's folder, flushes it to disk and
  renames it onto the target with ``os.replace``: the old file is either kept whole or replaced whole.
- :func:`load_checkpoint` first checks the zip (central directory, every member's CRC-32): a truncated or corrupt
  file raises :class:`CorruptCheckpointError` (a ``ValueError``) that names the file. A mismatched observation or
  action space raises SB3's ``ValueError`` naming both spaces.
- The states of torch's, numpy's and Python's global generators, of the model's ``action_space`` (SB3 samples the
  seed-phase actions from it) and of every env's ``np_random`` (when the envs expose one) are saved with the model
  (attribute ``_rng_state`` of the ``data`` entry) and, by default, restored by :func:`load_checkpoint`, after SB3's
  own ``load()`` re-seeded them. The env's pending reset seeds are then cleared, so the first ``reset()`` after
  loading continues the saved stream instead of re-seeding it. The env part needs the env at load time
  (``load(path, env=env)``, with as many envs as were saved); an env given later by ``set_env`` keeps its own.

:class:`PersistenceMixin` puts the two functions behind ``save()``/``load()``; LatentSWPPO and LatentPPO inherit
it. For stock SB3 classes call the functions (``save_checkpoint(model, path)``,
``load_checkpoint(PPO, path, env=env)``).

Exact resume (N steps, save, load, N more equals 2N in one go) also needs the replay buffer
(``save_replay_buffer``) and a save point between two iterations of ``learn()`` at which every episode has just
ended: a loaded model starts by resetting its env, while a run that goes on keeps its episodes. The env RNG state is
taken after the step that ended the episodes, that is after SB3's auto-reset drew from it; so the resumed first
episode is the continuing run's only for envs whose ``reset()`` draws nothing from ``np_random``.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pathlib
import pickle
import random
import tempfile
import warnings
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from typing import IO, Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import VecEnv

__all__ = [
    "RNG_PARTS",
    "RNG_STATE_KEY",
    "CorruptCheckpointError",
    "atomic_write",
    "PersistenceMixin",
    "get_rng_state",
    "load_checkpoint",
    "resolve_save_path",
    "save_checkpoint",
    "set_rng_state",
    "verify_checkpoint",
]

#: attribute (and ``data`` key in the zip) that carries the RNG states
RNG_STATE_KEY = "_rng_state"
_RNG_FORMAT_VERSION = 1
#: the generators :func:`get_rng_state` saves
RNG_PARTS = ("torch", "numpy", "python", "action_space", "env")

SelfAlgorithm = TypeVar("SelfAlgorithm", bound=BaseAlgorithm)
PathLike = str | pathlib.Path | io.BufferedIOBase


class CorruptCheckpointError(ValueError):
    """A checkpoint file that is truncated, corrupt or not a model zip at all."""


# ----- RNG states ---------------------------------------------------------------------------------------------------


def _generator_state(generator: Any) -> dict[str, Any] | None:
    bit_generator = getattr(generator, "bit_generator", None)
    return None if bit_generator is None else bit_generator.state


def _make_generator(state: dict[str, Any]) -> np.random.Generator:
    generator = np.random.Generator(getattr(np.random, state["bit_generator"])())
    generator.bit_generator.state = state
    return generator


def _env_rng_states(env: VecEnv | None) -> list[dict[str, Any] | None] | None:
    if env is None:
        return None
    try:
        generators = env.get_attr("np_random")
    except Exception:  # an env without np_random (or a VecEnv that cannot reach its envs): nothing to save
        return None
    return [_generator_state(generator) for generator in generators]


def get_rng_state(model: BaseAlgorithm | None = None) -> dict[str, Any]:
    """
    The state of every generator a training run draws from.

    :param model: adds its ``action_space`` generator and the ``np_random`` of each of its envs (when it has one)
    :return: a picklable dict (``torch``, ``torch_cuda``, ``numpy``, ``python``, ``action_space``, ``env``)
    """
    state: dict[str, Any] = {
        "version": _RNG_FORMAT_VERSION,
        "torch": th.get_rng_state(),
        "torch_cuda": th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "action_space": None,
        "env": None,
    }
    if model is not None:
        state["action_space"] = _generator_state(model.action_space.np_random)
        state["env"] = _env_rng_states(model.get_env())
    return state


def set_rng_state(
    state: dict[str, Any],
    model: BaseAlgorithm | None = None,
    parts: Sequence[str] = RNG_PARTS,
) -> list[str]:
    """
    Restore what :func:`get_rng_state` saved.

    :param state: the saved states
    :param model: its ``action_space`` and envs get their generators back (``"action_space"``, ``"env"``)
    :param parts: which generators to restore (tests leave one out to show that it matters)
    :return: the parts restored (the env part is skipped, with a warning, when the env count differs)
    """
    restored = []
    if "torch" in parts:
        th.set_rng_state(state["torch"])
        if state.get("torch_cuda") is not None and th.cuda.is_available():
            th.cuda.set_rng_state_all(state["torch_cuda"])
        restored.append("torch")
    if "numpy" in parts:
        np.random.set_state(state["numpy"])
        restored.append("numpy")
    if "python" in parts:
        random.setstate(state["python"])
        restored.append("python")
    if model is None:
        return restored
    if "action_space" in parts and state.get("action_space") is not None:
        model.action_space._np_random = _make_generator(state["action_space"])
        restored.append("action_space")
    env, env_states = model.get_env(), state.get("env")
    if "env" in parts and env is not None and env_states is not None:
        if len(env_states) != env.num_envs:
            warnings.warn(
                f"the checkpoint holds the RNG states of {len(env_states)} envs but the env has {env.num_envs}: "
                "the env's generators are left as they are",
                stacklevel=2,
            )
        elif all(env_state is not None for env_state in env_states):
            for index, env_state in enumerate(env_states):
                env.set_attr("np_random", _make_generator(env_state), indices=[index])
            # SB3's load() called env.seed(seed): without this the next reset() would re-seed what we just restored
            env.unwrapped._reset_seeds()  # type: ignore[attr-defined]
            restored.append("env")
    return restored


# ----- save -----------------------------------------------------------------------------------------------------------


def resolve_save_path(path: str | pathlib.Path) -> pathlib.Path:
    """The file SB3 writes for ``path``: ``.zip`` is appended to a name without a suffix, as ``open_path`` does."""
    path = pathlib.Path(path)
    return path.with_name(path.name + ".zip") if path.suffix == "" else path


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[IO[bytes]]:
    """
    A binary file that replaces ``path`` only when the block finishes without error: it is written as a temporary
    file in the same folder (same file system, so the rename is atomic), flushed to disk, then renamed onto ``path``
    by ``os.replace``.
    On an error (or Ctrl-C) the temporary file is removed and ``path`` is untouched.

    :param path: the file to write (its folder is created if needed)
    """
    target = pathlib.Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w+b") as file:
            # mkstemp makes the file private (0600): give it the mode a plain open() would have
            os.chmod(tmp_name, target.stat().st_mode & 0o777 if target.exists() else 0o666 & ~_umask())
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp_name, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    _fsync_dir(target.parent)


def save_checkpoint(
    model: BaseAlgorithm,
    path: PathLike,
    exclude: list[str] | None = None,
    include: list[str] | None = None,
    include_rng_state: bool = True,
    _base_save: Any = None,
) -> None:
    """
    ``model.save(path)`` made atomic, with the RNG states (see the module docstring).

    :param model: any SB3 algorithm
    :param path: target file (``.zip`` appended to a name without a suffix, as in SB3) or a binary file object
        (written directly: atomicity is then the caller's business)
    :param exclude: as in ``BaseAlgorithm.save``
    :param include: as in ``BaseAlgorithm.save``
    :param include_rng_state: save the generators' states (:func:`get_rng_state`)
    """
    base_save = _base_save if _base_save is not None else (lambda target, ex, inc: BaseAlgorithm.save(model, target, ex, inc))
    if include_rng_state:
        setattr(model, RNG_STATE_KEY, get_rng_state(model))
    try:
        if not isinstance(path, (str, pathlib.Path)):
            base_save(path, exclude, include)
            return
        with atomic_write(resolve_save_path(path)) as file:
            base_save(file, exclude, include)
    finally:
        if include_rng_state:
            delattr(model, RNG_STATE_KEY)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(folder: pathlib.Path) -> None:
    # the rename is durable only once the folder's entry is on disk (POSIX); not possible on every OS
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# ----- load -----------------------------------------------------------------------------------------------------------

_DAMAGE_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    EOFError,
    pickle.UnpicklingError,
    json.JSONDecodeError,
    UnicodeDecodeError,
)


def _corrupt(where: str, reason: str) -> CorruptCheckpointError:
    return CorruptCheckpointError(
        f"{where} is truncated or corrupt ({reason}); it cannot be loaded. Saves by sb3_latent_safe write a temporary "
        "file and then rename it, so a save that failed part-way left the previous checkpoint untouched: this file "
        "was damaged after it was written (copy, disk) or was not written by save()."
    )


def verify_checkpoint(path: PathLike) -> set[str]:
    """
    Check a model zip before loading it: readable as a zip, every member's CRC-32 correct, a ``data`` member.

    :param path: file path (``.zip`` appended as SB3 does when the name has no suffix and the file is missing) or a
        seekable binary file object (its position is restored)
    :return: the attribute names saved in its ``data`` member (empty if that member is not SB3's JSON)
    :raise CorruptCheckpointError: the file is truncated, corrupt or not a model zip
    """
    if isinstance(path, (str, pathlib.Path)):
        file_path = pathlib.Path(path)
        if not file_path.exists() and file_path.suffix == "":
            file_path = resolve_save_path(file_path)
        if not file_path.is_file():
            raise FileNotFoundError(f"no checkpoint at {path}")
        where: str = f"checkpoint {str(file_path)!r}"
        source: Any = file_path
    else:
        where, source = "checkpoint (file object)", path
        start = path.tell()
    try:
        with zipfile.ZipFile(source) as archive:
            bad_member = archive.testzip()  # reads every member and checks its CRC-32
            if bad_member is not None:
                raise _corrupt(where, f"member {bad_member!r} fails its CRC-32 check")
            if "data" not in archive.namelist():
                raise _corrupt(where, "no 'data' member: not an SB3 model zip")
            try:
                saved = json.loads(archive.read("data"))
            except ValueError:
                saved = {}  # SB3 then reports what it cannot read
            return set(saved) if isinstance(saved, dict) else set()
    except _DAMAGE_ERRORS as error:
        raise _corrupt(where, f"{type(error).__name__}: {error}") from error
    finally:
        if not isinstance(path, (str, pathlib.Path)):
            path.seek(start)


def load_checkpoint(
    cls: type[SelfAlgorithm],
    path: PathLike,
    env: GymEnv | None = None,
    device: th.device | str = "auto",
    custom_objects: dict[str, Any] | None = None,
    print_system_info: bool = False,
    force_reset: bool = True,
    restore_rng_state: bool | Sequence[str] = True,
    _base_load: Any = None,
    **kwargs: Any,
) -> SelfAlgorithm:
    """
    ``cls.load(path, env, ...)`` with a check of the file first and the saved RNG states restored.

    :param cls: the algorithm class
    :param path: the checkpoint
    :param env: as in ``BaseAlgorithm.load``; its spaces must equal the saved ones (``ValueError`` naming both)
    :param restore_rng_state: put the saved generator states back (after SB3's load re-seeded them): True for all,
        False for none, or a selection of :data:`RNG_PARTS`; a checkpoint without them (stock SB3 ``save()``) loads
        as SB3 loads it
    :param kwargs: ``device``, ``custom_objects``, ``print_system_info``, ``force_reset`` and the rest as in
        ``BaseAlgorithm.load``
    :raise CorruptCheckpointError: the file is truncated or corrupt
    """
    saved = verify_checkpoint(path)
    # attributes that a checkpoint from before their introduction lacks get the value it trained with, not today's
    # constructor default (SB3's load builds the model with the defaults, then sets what was saved)
    legacy = {name: value for name, value in getattr(cls, "absent_attribute_values", {}).items() if name not in saved}
    kwargs = {**legacy, **kwargs}
    base_load = _base_load if _base_load is not None else (lambda *args, **kw: BaseAlgorithm.load.__func__(cls, *args, **kw))  # type: ignore[attr-defined]
    where = f"checkpoint {str(path)!r}" if isinstance(path, (str, pathlib.Path)) else "checkpoint (file object)"
    try:
        model = base_load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
    except _DAMAGE_ERRORS as error:
        raise _corrupt(where, f"{type(error).__name__}: {error}") from error
    except RuntimeError as error:
        # torch.load of a damaged .pth member ("PytorchStreamReader failed ...", "invalid load key")
        if "PytorchStreamReader" in str(error) or "load key" in str(error):
            raise _corrupt(where, f"{type(error).__name__}: {error}") from error
        raise
    state = model.__dict__.pop(RNG_STATE_KEY, None)
    parts = RNG_PARTS if restore_rng_state is True else tuple(restore_rng_state or ())
    unknown = set(parts) - set(RNG_PARTS)
    if unknown:
        raise ValueError(f"restore_rng_state names unknown parts {sorted(unknown)}; known: {RNG_PARTS}")
    if parts and state is not None:
        set_rng_state(state, model, parts)
    return model


class PersistenceMixin:
    """
    ``save()`` through :func:`save_checkpoint` and ``load()`` through :func:`load_checkpoint`; put it before the
    SB3 class in the bases (``class LatentSWPPO(PersistenceMixin, PPO)``).
    """

    #: whether ``save()`` stores the RNG states by default
    save_rng_state: ClassVar[bool] = True
    #: the value of each attribute that checkpoints saved before it existed trained with, where the constructor's
    #: default has since changed: ``load()`` gives it to a checkpoint that lacks the attribute
    absent_attribute_values: ClassVar[dict[str, Any]] = {}

    def save(
        self,
        path: PathLike,
        exclude: list[str] | None = None,
        include: list[str] | None = None,
        include_rng_state: bool | None = None,
    ) -> None:
        """
        Save every parameter, optimizer state and hyperparameter (and the RNG states) to a zip, atomically: a
        temporary file in the same folder, then ``os.replace``. See :mod:`sb3_latent_safe.common.persistence`.

        :param path: target file (``.zip`` appended to a name without a suffix) or a binary file object
        :param exclude: attribute names not to save, beside the default ones
        :param include: attribute names to save even if excluded by default
        :param include_rng_state: save the torch / numpy / Python / action-space / env generator states
            (default: ``save_rng_state``)
        """
        include_rng = self.save_rng_state if include_rng_state is None else include_rng_state
        base_save = super().save  # type: ignore[misc]
        save_checkpoint(
            self,  # type: ignore[arg-type]
            path,
            exclude,
            include,
            include_rng_state=include_rng,
            _base_save=lambda target, ex, inc: base_save(target, exclude=ex, include=inc),
        )

    @classmethod
    def load(  # type: ignore[override, misc]
        cls: type[SelfAlgorithm],
        path: PathLike,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        restore_rng_state: bool | Sequence[str] = True,
        **kwargs: Any,
    ) -> SelfAlgorithm:
        """
        Load a model saved by :meth:`save` (or by SB3's). The file is checked first: a truncated or corrupt one
        raises :class:`CorruptCheckpointError`; an ``env`` whose spaces differ from the saved ones raises
        ``ValueError`` naming both. The saved RNG states are restored unless ``restore_rng_state=False``.

        :param path: the checkpoint
        :param env: the env to train on next (optional: prediction needs none)
        :param device: device of the networks
        :param custom_objects: as in ``BaseAlgorithm.load``
        :param print_system_info: as in ``BaseAlgorithm.load``
        :param force_reset: as in ``BaseAlgorithm.load``
        :param restore_rng_state: put the saved generator states back (True, False or a selection of ``RNG_PARTS``)
        :param kwargs: attributes to override on the loaded model
        """
        base_load = super().load  # type: ignore[misc]
        return load_checkpoint(
            cls,
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            restore_rng_state=restore_rng_state,
            _base_load=base_load,
            **kwargs,
        )
