"""
``GuardedSubprocVecEnv``: SB3's ``SubprocVecEnv`` that reports an env's exception and never leaves processes behind.

With SB3's ``SubprocVecEnv`` an exception inside an env kills its worker process (the traceback goes to that
process's stderr) and the main process sees a bare ``EOFError`` or ``ConnectionResetError`` from the pipe, without
the env's index or the original error; ``close()`` after that raises too, and a worker stuck in ``step()`` is joined
forever. Here the worker sends the exception back: the main process raises :class:`EnvWorkerError` naming the env
index, the command (``step``, ``reset``, ...) and the original exception with its traceback; ``close()`` tolerates
dead workers, joins each with a timeout and terminates those that do not exit.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections.abc import Callable
from typing import Any

import gymnasium as gym
from stable_baselines3.common.vec_env import SubprocVecEnv
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnv
from stable_baselines3.common.vec_env.subproc_vec_env import _worker

__all__ = ["EnvWorkerError", "GuardedSubprocVecEnv"]


class EnvWorkerError(RuntimeError):
    """An env inside a worker process raised; the message names the env index and the original exception."""

    def __init__(self, message: str, env_index: int, original: str):
        super().__init__(message)
        self.env_index = env_index
        self.original = original


class _WorkerFailure:
    """What a dying worker sends instead of a result: the exception as text (it may not be picklable)."""

    def __init__(self, error: BaseException):
        self.type_name = type(error).__name__
        self.message = str(error)
        self.traceback = "".join(traceback.format_exception(error))


def _guarded_worker(remote: Any, parent_remote: Any, env_fn_wrapper: CloudpickleWrapper) -> None:
    try:
        _worker(remote, parent_remote, env_fn_wrapper)
    except BaseException as error:  # report it: the main process is waiting on this pipe
        try:
            remote.send(_WorkerFailure(error))
        except (OSError, EOFError):  # the main process is gone already
            pass
        finally:
            remote.close()


class _CheckedRemote:
    """The main process's end of a worker pipe: a ``_WorkerFailure`` or a dead pipe becomes an ``EnvWorkerError``."""

    def __init__(self, connection: Any, env_index: int, process: Any):
        self.connection = connection
        self.env_index = env_index
        self.process = process
        self.failed = False
        # replies still to read: every command but "close" gets one (close() must not wait for one already read)
        self.pending = 0

    def send(self, message: Any) -> None:
        try:
            self.connection.send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError) as error:
            self.failed = True
            raise self._dead(error) from error
        if message[0] != "close":
            self.pending += 1

    def recv(self) -> Any:
        try:
            message = self.connection.recv()
        except (EOFError, ConnectionResetError) as error:
            self.failed = True
            raise self._dead(error) from error
        self.pending -= 1
        if isinstance(message, _WorkerFailure):
            self.failed = True
            raise EnvWorkerError(
                f"env {self.env_index} of the SubprocVecEnv raised {message.type_name}: {message.message}\n"
                f"--- traceback in the worker process (pid {self.process.pid}) ---\n{message.traceback}",
                self.env_index,
                f"{message.type_name}: {message.message}",
            )
        return message

    def _dead(self, error: BaseException) -> EnvWorkerError:
        return EnvWorkerError(
            f"env {self.env_index} of the SubprocVecEnv: its worker process (pid {self.process.pid}, exit code "
            f"{self.process.exitcode}) died without a report ({type(error).__name__})",
            self.env_index,
            type(error).__name__,
        )

    def close(self) -> None:
        self.connection.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.connection, name)


class GuardedSubprocVecEnv(SubprocVecEnv):
    """
    ``SubprocVecEnv`` whose env errors name the env (see the module docstring). Same arguments.

    :param env_fns: functions that build the envs, one per worker process
    :param start_method: ``forkserver`` (default where available), ``spawn`` or ``fork``
    :param close_timeout: seconds ``close()`` waits for each worker before terminating it
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]], start_method: str | None = None, close_timeout: float = 10.0):
        # As SubprocVecEnv.__init__, with _guarded_worker as the target.
        self.waiting = False
        self.closed = False
        self.close_timeout = close_timeout
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        remotes, work_remotes = zip(*[ctx.Pipe() for _ in range(len(env_fns))], strict=True)
        self.processes = []
        checked = []
        for index, (work_remote, remote, env_fn) in enumerate(zip(work_remotes, remotes, env_fns, strict=True)):
            args = (work_remote, remote, CloudpickleWrapper(env_fn))
            process = ctx.Process(target=_guarded_worker, args=args, daemon=True)  # type: ignore[attr-defined]
            process.start()
            self.processes.append(process)
            work_remote.close()
            checked.append(_CheckedRemote(remote, index, process))
        self.remotes = checked
        self.work_remotes = work_remotes
        try:
            self.remotes[0].send(("get_spaces", None))
            observation_space, action_space = self.remotes[0].recv()
        except BaseException:
            self.close()
            raise
        VecEnv.__init__(self, len(env_fns), observation_space, action_space)

    def close(self) -> None:
        """Close every env; dead or stuck workers are tolerated, joined with a timeout, then terminated."""
        if self.closed:
            return
        for remote in self.remotes:
            if remote.failed:
                continue
            try:
                while remote.pending > 0 and remote.poll(self.close_timeout):
                    remote.recv()
                remote.send(("close", None))
            except (EnvWorkerError, OSError):
                pass
        for process in self.processes:
            process.join(self.close_timeout)
            if process.is_alive():
                process.terminate()
                process.join(self.close_timeout)
        for remote in self.remotes:
            remote.close()
        self.waiting = False
        self.closed = True
