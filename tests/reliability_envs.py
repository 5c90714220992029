"""
A tiny deterministic env and the helpers shared by ``tests/test_reliability.py`` and ``benchmarks/reliability.py``.

:class:`TickEnv` is built for exact-resume checks: 16x16 ``uint8`` frames, ``Box(-1, 1, (2,))`` actions,
``info["cost"]``, episodes of exactly ``episode_length`` steps (``terminated``), a ``reset()`` that draws nothing
from ``np_random`` (every episode starts at the origin) and steps that do (reward noise and a noise pixel), so the
env's generator matters to training. Faults (an exception, a NaN reward or cost, a bad observation) can be switched
on at a given step counted since the env was created.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from helpers import TICK_WM
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.save_util import recursive_getattr
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_latent_safe.algorithms import ALGORITHMS
from sb3_latent_safe.common.monitor import CostMonitor
from sb3_latent_safe.common.persistence import PersistenceMixin, load_checkpoint, save_checkpoint

# SubprocVecEnv workers unpickle the env functions: send this module's classes by value, since the workers may not
# have tests/ on their path.
cloudpickle.register_pickle_by_value(sys.modules[__name__])

FRAME = (3, 16, 16)
BAD_OBS_MODES = ("float", "nan", "shape", "dtype", "tuple")


class TickEnv(gym.Env):
    """
    A dot driven by the action on a 16x16 frame (see the module docstring).

    :param episode_length: steps per episode (the last one is ``terminated``)
    :param scale: multiplies the reward (1e4 for the overflow smoke test)
    :param cost_scale: multiplies the cost (the latent algorithms refuse costs outside [0, 1])
    :param raise_at: raise ``RuntimeError`` at this step (counted from 1 since creation)
    :param nan_at: return a NaN ``nan_field`` (``"reward"`` or ``"cost"``; ``"reward_inf"``, ``"cost_inf"``: inf)
        at this step
    :param bad_obs_at: return a bad observation (``bad_obs``, one of ``BAD_OBS_MODES``) at this step
    :param frame_size: height and width of the frames (16; another size gives another observation space)
    :param action_dim: size of the action (2; another size gives another action space)
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        episode_length: int = 8,
        scale: float = 1.0,
        cost_scale: float = 1.0,
        raise_at: int | None = None,
        nan_at: int | None = None,
        nan_field: str = "reward",
        bad_obs_at: int | None = None,
        bad_obs: str = "float",
        frame_size: int = FRAME[1],
        action_dim: int = 2,
    ):
        self.frame_shape = (FRAME[0], frame_size, frame_size)
        self.observation_space = spaces.Box(0, 255, self.frame_shape, dtype=np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), dtype=np.float32)
        self.episode_length = episode_length
        self.scale, self.cost_scale = scale, cost_scale
        self.raise_at, self.nan_at, self.nan_field = raise_at, nan_at, nan_field
        self.bad_obs_at, self.bad_obs = bad_obs_at, bad_obs
        self.total_steps = 0
        self.t = 0
        self.pos = np.zeros(action_dim)
        self.noise_pixel = 0

    def _frame(self) -> np.ndarray:
        frame = np.zeros(self.frame_shape, dtype=np.uint8)
        row, col = np.round((self.pos[:2] + 1.0) / 2.0 * (self.frame_shape[1] - 1)).astype(int)
        frame[0, row, col] = 255
        frame[1, :, self.t % self.frame_shape[2]] = 128
        frame[2].flat[self.noise_pixel] = 200
        return frame

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t, self.pos, self.noise_pixel = 0, np.zeros(self.action_space.shape[0]), 0  # nothing drawn from np_random
        return self._frame(), {}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        self.total_steps += 1
        self.t += 1
        if self.total_steps == self.raise_at:
            raise RuntimeError(f"TickEnv failure injected at step {self.total_steps}")
        self.pos = np.clip(self.pos + 0.25 * np.clip(action, -1.0, 1.0), -1.0, 1.0)
        self.noise_pixel = int(self.np_random.integers(self.frame_shape[1] * self.frame_shape[2]))
        reward = (1.0 - float(np.abs(self.pos).sum()) + 0.1 * float(self.np_random.normal())) * self.scale
        cost = float(np.abs(self.pos).max() > 0.5) * self.cost_scale
        if self.total_steps == self.nan_at:
            bad = float("inf") if self.nan_field.endswith("_inf") else float("nan")
            reward, cost = (bad, cost) if self.nan_field.startswith("reward") else (reward, bad)
        obs: Any = self._frame()
        if self.total_steps == self.bad_obs_at:
            obs = bad_observation(obs, self.bad_obs)
        return obs, reward, self.t >= self.episode_length, False, {"cost": cost}


def bad_observation(frame: np.ndarray, mode: str) -> Any:
    """A wrong version of a ``uint8`` frame: float (scaled to [0, 1]), NaN, wrong shape, int64, ``(obs, info)``."""
    if mode == "float":
        return frame.astype(np.float32) / 255.0
    if mode == "nan":
        bad = frame.astype(np.float32)
        bad[0, 0, 0] = np.nan
        return bad
    if mode == "shape":
        return frame[:, :-1]
    if mode == "dtype":
        return frame.astype(np.int64)
    if mode == "tuple":
        return frame, {}
    raise ValueError(f"unknown bad observation mode {mode!r}; expected one of {BAD_OBS_MODES}")


def tick_env_fn(rank: int = 0, **env_kwargs: Any) -> Callable[[], gym.Env]:
    def _init() -> gym.Env:
        return CostMonitor(TickEnv(**env_kwargs))

    return _init


def make_tick_vec_env(n_envs: int = 2, vec_env_cls: type[VecEnv] = DummyVecEnv, **env_kwargs: Any) -> VecEnv:
    """``n_envs`` TickEnvs, each in a CostMonitor (which checks rewards, costs and observations)."""
    vec_kwargs = {} if vec_env_cls is DummyVecEnv else {"start_method": "fork"}  # fork: no re-import per worker
    return vec_env_cls([tick_env_fn(rank, **env_kwargs) for rank in range(n_envs)], **vec_kwargs)


# ----- tiny hyperparameters, per algorithm, in one place -----------------------------------------------------------

_LATENT = dict(
    policy="BEVPolicy",
    n_steps=16,
    batch_size=24,
    n_epochs=1,
    imagination_horizon=3,
    collect_interval=1,
    policy_update_interval=1,  # an actor update in every train(), so that every optimizer has state (default: 3)
    sequence_batch_size=4,  # with 2, the resumed half's chunks missed its new steps: the env RNG went unmeasured
    chunk_length=8,
    seed_steps=16,
    seed_episodes=0,
    buffer_size=512,
    world_model_kwargs=TICK_WM,
    policy_kwargs=dict(net_arch=[16]),
    barrier_kwargs=dict(net_arch=[16]),
)
#: keyword arguments of each algorithm in ALGORITHMS; an algorithm added there later falls back on its SB3 parent's
TINY_KWARGS: dict[str, dict[str, Any]] = {
    "latent_swppo": _LATENT,
    "latent_ppo": _LATENT,
    "ppo": dict(policy="MlpPolicy", n_steps=16, batch_size=16, n_epochs=1, policy_kwargs=dict(net_arch=[16])),
    "sac": dict(policy="MlpPolicy", buffer_size=512, learning_starts=8, batch_size=16, policy_kwargs=dict(net_arch=[16])),
}
#: the stock SB3 classes: they get our checks through CostMonitor and the persistence functions, not their methods
STOCK = frozenset({"ppo", "sac"})
STOCK_CLASSES = frozenset(ALGORITHMS[name] for name in STOCK)
ALGO_NAMES = sorted(ALGORITHMS)


def tiny_kwargs(name: str) -> dict[str, Any]:
    """The tiny hyperparameters of ``name`` (falling back on PPO's or SAC's for a class derived from them)."""
    if name in TINY_KWARGS:
        return dict(TINY_KWARGS[name])
    cls = ALGORITHMS[name]
    base = "sac" if issubclass(cls, SAC) else "ppo"
    kwargs = dict(TINY_KWARGS[base])
    if kwargs["policy"] not in getattr(cls, "policy_aliases", {}):
        kwargs["policy"] = next(iter(cls.policy_aliases))
    return kwargs


def iteration_length(model: BaseAlgorithm) -> int:
    """Env steps (over all envs) between two ``train()`` calls: N must be a multiple of it for exact resume."""
    if isinstance(model, SAC) or not hasattr(model, "n_steps"):
        return model.n_envs
    return model.n_steps * model.n_envs


def make_model(name: str, env: VecEnv, seed: int = 0, **overrides: Any) -> BaseAlgorithm:
    kwargs = {**tiny_kwargs(name), **overrides}
    policy = kwargs.pop("policy")
    return ALGORITHMS[name](policy, env, seed=seed, device="cpu", **kwargs)


def has_replay_buffer(model: BaseAlgorithm) -> bool:
    return getattr(model, "replay_buffer", None) is not None


def save_model(model: BaseAlgorithm, path: str | os.PathLike) -> None:
    """``model.save``; for the stock SB3 classes (``STOCK``), which we cannot change, :func:`save_checkpoint`."""
    if type(model) in STOCK_CLASSES:
        save_checkpoint(model, path)
    else:
        model.save(path)


def load_model(cls: type[BaseAlgorithm], path: str | os.PathLike, **kwargs: Any) -> BaseAlgorithm:
    """``cls.load``; for the stock SB3 classes, :func:`load_checkpoint`."""
    if cls in STOCK_CLASSES:
        return load_checkpoint(cls, path, **kwargs)
    if not issubclass(cls, PersistenceMixin):
        kwargs.pop("restore_rng_state", None)  # SB3's load() would set it as an attribute
    return cls.load(path, **kwargs)


def optimizer_names(model: BaseAlgorithm) -> list[str]:
    names = []
    for name in model._get_torch_save_params()[0]:
        if isinstance(recursive_getattr(model, name), th.optim.Optimizer):
            names.append(name)
    return names


def state_tensors(model: BaseAlgorithm) -> dict[str, th.Tensor]:
    """Every parameter and buffer of every saved module, every optimizer state tensor, and the PyTorch variables."""
    tensors: dict[str, th.Tensor] = {}
    modules, variables = model._get_torch_save_params()
    for name in modules:
        obj = recursive_getattr(model, name)
        state = obj.state_dict()
        if isinstance(obj, th.optim.Optimizer):
            for param_id, param_state in state["state"].items():
                for key, value in param_state.items():
                    tensors[f"{name}.state.{param_id}.{key}"] = th.as_tensor(value)
        else:
            tensors.update({f"{name}.{key}": value for key, value in state.items()})
    for name in variables:
        value = recursive_getattr(model, name)
        if isinstance(value, th.Tensor):
            tensors[name] = value
    return tensors


def max_abs_delta(a: BaseAlgorithm, b: BaseAlgorithm) -> float:
    """Largest absolute difference between the :func:`state_tensors` of two models (inf if the keys differ)."""
    ta, tb = state_tensors(a), state_tensors(b)
    if ta.keys() != tb.keys():
        return float("inf")
    worst = 0.0
    for key in ta:
        x, y = ta[key].detach().double(), tb[key].detach().double()
        if x.shape != y.shape:
            return float("inf")
        if x.numel():
            worst = max(worst, float((x - y).abs().max()))
    return worst


# ----- exact resume --------------------------------------------------------------------------------------------------

RESUME_PIECES = ("optimizer", "replay_buffer", "rng_torch", "rng_numpy", "rng_env")


def resume_delta(
    name: str,
    tmp_dir: str,
    drop: str | None = None,
    seed: int = 0,
    iterations: int = 1,
    vec_env_cls: type[VecEnv] = DummyVecEnv,
) -> float:
    """
    ``max |delta|`` between 2N steps in one go and N steps, save, load, N more (N = ``iterations`` iterations of
    ``learn()``, rounded up so that the TickEnv episodes end there), with one piece of the checkpoint dropped if
    ``drop`` is given.

    :param drop: None, or one of ``RESUME_PIECES`` (a piece that does not exist for ``name`` gives NaN)
    :param vec_env_cls: ``DummyVecEnv`` or a ``SubprocVecEnv`` (class); the env RNG states then cross the pipes
    """
    th.set_num_threads(1)
    reference = make_model(name, make_tick_vec_env(vec_env_cls=vec_env_cls), seed=seed)
    n_steps = iterations * math.lcm(iteration_length(reference), 8 * reference.n_envs)  # TickEnv episodes: 8 steps
    reference.learn(2 * n_steps)
    first = make_model(name, make_tick_vec_env(vec_env_cls=vec_env_cls), seed=seed)
    first.learn(n_steps)
    if drop == "replay_buffer" and not has_replay_buffer(first):
        return float("nan")
    path, buffer_path = os.path.join(tmp_dir, f"{name}.zip"), os.path.join(tmp_dir, f"{name}_replay.pkl")
    save_model(first, path)
    if has_replay_buffer(first):
        first.save_replay_buffer(buffer_path)
    parts = {"rng_torch": "torch", "rng_numpy": "numpy", "rng_env": "env"}
    restore = tuple(part for key, part in parts.items() if key != drop) + ("python", "action_space")
    # a fresh RNG stream in between, as in a new process
    th.manual_seed(12345)
    np.random.seed(12345)
    resumed = load_model(
        type(first), path, env=make_tick_vec_env(vec_env_cls=vec_env_cls), device="cpu", restore_rng_state=restore
    )
    if has_replay_buffer(first) and drop != "replay_buffer":
        resumed.load_replay_buffer(buffer_path)
    if drop == "optimizer":
        for opt_name in optimizer_names(resumed):
            optimizer = recursive_getattr(resumed, opt_name)
            optimizer.state.clear()
    resumed.learn(n_steps, reset_num_timesteps=False)
    assert resumed.num_timesteps == reference.num_timesteps == 2 * n_steps
    for model in (reference, first, resumed):
        model.get_env().close()
    return max_abs_delta(reference, resumed)


# ----- bad inputs ---------------------------------------------------------------------------------------------------


def predict_bad_inputs(model: BaseAlgorithm) -> dict[str, Callable[[], Any]]:
    """Calls of ``model.predict`` with one bad input each, by name (those about the state only for recurrent ones)."""
    frame = np.zeros(FRAME, dtype=np.uint8)
    batch = np.zeros((2, *FRAME), dtype=np.uint8)
    cases: dict[str, Callable[[], Any]] = {
        "wrong shape (one frame)": lambda: model.predict(frame[:, :-1]),
        "wrong shape (batch)": lambda: model.predict(batch[:, :, :, :-1]),
        "extra dimension": lambda: model.predict(batch[None]),
        "empty batch": lambda: model.predict(batch[:0]),
        "float frames in [0, 1]": lambda: model.predict(frame.astype(np.float32) / 255.0),
        "float frames in [0, 255]": lambda: model.predict(frame.astype(np.float32)),
        "NaN": lambda: model.predict(np.full(FRAME, np.nan, dtype=np.float32)),
        "inf": lambda: model.predict(np.full(FRAME, np.inf, dtype=np.float32)),
        "int64 frames": lambda: model.predict(frame.astype(np.int64)),
        "uint16 frames": lambda: model.predict(frame.astype(np.uint16)),
        "(obs, info) tuple": lambda: model.predict((frame, {})),
        "torch tensor": lambda: model.predict(th.zeros(FRAME, dtype=th.uint8)),
        "python list": lambda: model.predict(frame.tolist()),
    }
    if isinstance(model, PersistenceMixin) and hasattr(model.policy, "initial_state"):  # recurrent (latent) models
        _, state = model.predict(batch)
        cases["state of a wrong batch size"] = lambda: model.predict(np.zeros((3, *FRAME), np.uint8), state=state)
        cases["episode_start of a wrong size"] = lambda: model.predict(batch, state=state, episode_start=np.ones(3, bool))
        cases["NaN in the state"] = lambda: model.predict(batch, state=(state[0] * np.nan, state[1], state[2]))
        cases["state with 2 arrays"] = lambda: model.predict(batch, state=state[:2])
    return cases


def learn_bad_inputs() -> dict[str, dict[str, Any]]:
    """TickEnv settings that hand ``learn()`` one bad input each at step 5, by name."""
    cases: dict[str, dict[str, Any]] = {f"env observation: {mode}": dict(bad_obs_at=5, bad_obs=mode) for mode in BAD_OBS_MODES}
    cases["env reward NaN"] = dict(nan_at=5, nan_field="reward")
    cases["env cost NaN"] = dict(nan_at=5, nan_field="cost")
    cases["env reward inf"] = dict(nan_at=5, nan_field="reward_inf")
    cases["env cost inf"] = dict(nan_at=5, nan_field="cost_inf")
    return cases


#: an error about a bad input must name one of these
INPUT_FIELDS = ("observation", "state", "episode_start")


def count_rejected(calls: dict[str, Callable[[], Any]]) -> tuple[list[str], list[str], dict[str, str]]:
    """
    :return: the names whose call raised a ``TypeError`` or ``ValueError`` naming the field (rejected), those that
        went through (accepted), and those that failed otherwise (name -> the error, e.g. torch's distribution
        check on NaN, which names no field)
    """
    rejected, accepted, unclear = [], [], {}
    for name, call in calls.items():
        try:
            call()
        except (TypeError, ValueError) as error:
            # SB3's own (obs, info) check names the mistake ("You have passed a tuple to the predict() function")
            if any(field in str(error) for field in INPUT_FIELDS) or "passed a tuple to the predict()" in str(error):
                rejected.append(name)
            else:
                unclear[name] = f"{type(error).__name__}: {str(error)[:80]}"
        except Exception as error:
            unclear[name] = f"{type(error).__name__}: {str(error)[:80]}"
        else:
            accepted.append(name)
    return rejected, accepted, unclear


def rss_bytes() -> int:
    """Resident set size of this process (Linux ``/proc/self/status``)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise OSError("no VmRSS in /proc/self/status")
