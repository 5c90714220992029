"""
Registration with the RL Zoo (rl_zoo3), without a fork and without a wrapper script (docs/design.md section 9).

:func:`register` is called by the start-up hook (``zoo/_finder.py``) right after the ``rl_zoo3`` package is
imported, before ``rl_zoo3.train``/``enjoy``/``record_video`` build their parsers. It relies on these facts of
rl_zoo3 (checked against 2.9.2; :func:`compatibility_problems` checks them and a canary test runs it):

1. ``ALGOS`` (``rl_zoo3.utils``), ``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER`` (``rl_zoo3.hyperparams_opt``)
   are module-level dicts that the other modules import by reference, and the scripts build ``--algo``'s choices
   from ``ALGOS`` when they run: adding keys to them is enough.
2. ``ExperimentManager.__init__`` takes ``algo``, ``env_id`` and ``config`` and sets ``self.config = config or
   <rl_zoo3's own hyperparams/{algo}.yml>``: wrapping it points the zoo at our ``zoo_hyperparams/{algo}.yml`` when
   no ``--conf-file`` is given (our algorithms on any env; stock ``ppo``/``sac`` on ``SafeBEV-*`` ids).
3. ``enjoy`` and ``record_video`` make their env with ``create_test_env`` looked up in ``rl_zoo3``/``rl_zoo3.utils``
   when they run: wrapping it adds an ``Episode Cost`` line next to enjoy's ``Episode Reward``.

Everything here is idempotent: a second call changes nothing.
"""

from __future__ import annotations

import functools
import inspect
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from sb3_latent_safe.algorithms import ALGORITHMS
from sb3_latent_safe.envs.registration import ENV_IDS
from sb3_latent_safe.zoo.samplers import make_converter, make_sampler

__all__ = [
    "STOCK_ALGORITHMS",
    "VecCostReport",
    "ZooCompatibilityError",
    "compatibility_problems",
    "hyperparams_dir",
    "hyperparams_file",
    "our_algorithms",
    "register",
]

#: names of ALGORITHMS that are rl_zoo3's own algorithms (their samplers and classes stay the zoo's)
STOCK_ALGORITHMS = frozenset({"ppo", "sac"})
#: the marker set on what register() wrapped, so that it never wraps twice
_MARK = "__sb3_latent_safe_zoo__"
_PACKAGED_HYPERPARAMS = Path(__file__).resolve().parent / "hyperparams"  # regular install (copied by _build.py)
_SOURCE_HYPERPARAMS = Path(__file__).resolve().parents[2] / "zoo_hyperparams"  # editable install / source tree


class ZooCompatibilityError(RuntimeError):
    """rl_zoo3 no longer has what :func:`register` relies on (the message names the version and what changed)."""


def our_algorithms() -> dict[str, type]:
    """The algorithms this package adds to the zoo: :data:`ALGORITHMS` as it is now, less the stock ones."""
    return {name: cls for name, cls in ALGORITHMS.items() if name not in STOCK_ALGORITHMS}


def hyperparams_dir() -> Path:
    """The folder of our zoo YAMLs: package data in a regular install, the top-level ``zoo_hyperparams/`` otherwise."""
    for folder in (_PACKAGED_HYPERPARAMS, _SOURCE_HYPERPARAMS):
        if folder.is_dir():
            return folder
    raise FileNotFoundError(
        f"sb3_latent_safe's zoo hyperparameters are missing: neither {_PACKAGED_HYPERPARAMS} (regular install) nor "
        f"{_SOURCE_HYPERPARAMS} (source tree) exists. Reinstall sb3-latent-safe, or pass --conf-file."
    )


def hyperparams_file(algo: str, env_id: str) -> Path | None:
    """
    Our YAML for ``algo`` on ``env_id``, or None where the zoo's own file applies.

    :param algo: the ``--algo`` name
    :param env_id: the ``--env`` id
    :return: ``zoo_hyperparams/{algo}.yml`` for our algorithms (any env) and for stock ``ppo``/``sac`` on a
        ``SafeBEV-*`` id; None for every other case
    :raises FileNotFoundError: one of our algorithms has no YAML
    """
    ours = algo in our_algorithms()
    if not ours and not (algo in STOCK_ALGORITHMS and (env_id in ENV_IDS or env_id.startswith("SafeBEV-"))):
        return None
    path = hyperparams_dir() / f"{algo}.yml"
    if not path.is_file():
        if not ours:
            return None
        raise FileNotFoundError(
            f"no zoo hyperparameters for {algo!r}: {path} does not exist. Add zoo_hyperparams/{algo}.yml (keyed by env "
            "id, with a 'default:' entry), or pass --conf-file."
        )
    return path


# ----- compatibility ------------------------------------------------------------------------------------------------


def _source(module_name: str) -> str:
    import importlib.util

    spec = importlib.util.find_spec(module_name)  # finds the file without running it (rl_zoo3.train may be __main__)
    if spec is None or spec.origin is None:
        return ""
    return Path(spec.origin).read_text(encoding="utf-8")


def compatibility_problems(deep: bool = True) -> list[str]:
    """
    What of the facts in the module docstring the installed rl_zoo3 breaks (empty list: all hold).

    :param deep: also read the scripts' source (``--algo`` choices built from ``ALGOS``, the sampler call, the
        ``create_test_env`` imports); :func:`register` runs only the quick checks
    :return: one line per broken fact
    """
    import rl_zoo3
    import rl_zoo3.exp_manager as exp_manager
    import rl_zoo3.hyperparams_opt as hyperparams_opt
    import rl_zoo3.utils as utils

    problems = []
    if not isinstance(getattr(utils, "ALGOS", None), dict):
        problems.append("rl_zoo3.utils.ALGOS is not a dict")
    elif getattr(rl_zoo3, "ALGOS", None) is not utils.ALGOS or getattr(exp_manager, "ALGOS", None) is not utils.ALGOS:
        problems.append("rl_zoo3.ALGOS / rl_zoo3.exp_manager.ALGOS are not the same dict as rl_zoo3.utils.ALGOS")
    for name in ("HYPERPARAMS_SAMPLER", "HYPERPARAMS_CONVERTER"):
        table = getattr(hyperparams_opt, name, None)
        if not isinstance(table, dict):
            problems.append(f"rl_zoo3.hyperparams_opt.{name} is not a dict")
        elif getattr(exp_manager, name, None) is not table:
            problems.append(f"rl_zoo3.exp_manager.{name} is not rl_zoo3.hyperparams_opt.{name}")
    manager = getattr(exp_manager, "ExperimentManager", None)
    if manager is None:
        problems.append("rl_zoo3.exp_manager.ExperimentManager is gone")
    else:
        init = getattr(manager.__init__, "__wrapped__", manager.__init__)
        params = inspect.signature(init).parameters
        missing = {"algo", "env_id", "config"} - params.keys()
        if missing:
            problems.append(f"ExperimentManager.__init__ lacks the arguments {sorted(missing)}")
        if deep and "self.config = config or" not in inspect.getsource(init):
            problems.append("ExperimentManager.__init__ no longer sets self.config = config or <default file>")
    if not callable(getattr(utils, "create_test_env", None)):
        problems.append("rl_zoo3.utils.create_test_env is gone")
    if deep:
        train, enjoy, record = _source("rl_zoo3.train"), _source("rl_zoo3.enjoy"), _source("rl_zoo3.record_video")
        for script, text in (("train", train), ("enjoy", enjoy), ("record_video", record)):
            if "choices=list(ALGOS.keys())" not in text:
                problems.append(f"rl_zoo3.{script} no longer builds --algo's choices from ALGOS when it runs")
        if "from rl_zoo3 import ALGOS, create_test_env" not in enjoy:
            problems.append("rl_zoo3.enjoy no longer imports ALGOS and create_test_env from rl_zoo3")
        if "create_test_env" not in record or "from rl_zoo3.utils import" not in record:
            problems.append("rl_zoo3.record_video no longer imports create_test_env from rl_zoo3.utils")
        objective = inspect.getsource(manager.objective) if manager is not None else ""
        if "HYPERPARAMS_SAMPLER[self.algo](trial, self.n_actions, n_envs, additional_args)" not in objective:
            problems.append("ExperimentManager.objective no longer calls HYPERPARAMS_SAMPLER[algo](trial, n_actions, ...)")
    return problems


def _check(deep: bool) -> None:
    problems = compatibility_problems(deep=deep)
    if problems:
        import rl_zoo3

        raise ZooCompatibilityError(
            f"rl_zoo3 {rl_zoo3.__version__} changed what sb3_latent_safe's zoo registration relies on "
            f"(checked against rl_zoo3 2.9.2): {'; '.join(problems)}. Install a supported rl_zoo3 "
            "(see setup.cfg: rl-zoo3>=...,<...) or update sb3_latent_safe/zoo/register.py."
        )


# ----- the wrapped zoo pieces ---------------------------------------------------------------------------------------


def _wrap_experiment_manager(manager: type) -> None:
    original = getattr(manager, "__init__")  # noqa: B009  (mypy refuses manager.__init__ on a class object)
    if getattr(original, _MARK, False):
        return
    signature = inspect.signature(original)

    @functools.wraps(original)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        original(self, *args, **kwargs)
        arguments = signature.bind(self, *args, **kwargs).arguments
        if not arguments.get("config"):
            path = hyperparams_file(str(arguments["algo"]), str(arguments["env_id"]))
            if path is not None:
                self.config = str(path)

    setattr(__init__, _MARK, True)
    setattr(manager, "__init__", __init__)  # noqa: B010  (mypy refuses a plain assignment to __init__)


class VecCostReport(VecEnvWrapper):
    """
    Prints ``Episode Cost: c`` at each episode end of env 0 (``enjoy`` prints ``Episode Reward`` right after) and the
    mean episode cost on ``close()``. Wrapped around the test envs of ``SafeBEV-*`` ids by ``register()``.

    :param venv: the vectorised env; its infos must carry ``"cost"``
    """

    def __init__(self, venv: VecEnv):
        super().__init__(venv)
        self.episode_cost = np.zeros(venv.num_envs)
        self.episode_costs: list[float] = []

    def reset(self) -> Any:
        self.episode_cost[:] = 0.0
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        self.episode_cost += [float(info.get("cost", 0.0)) for info in infos]
        for i in np.flatnonzero(dones):
            if i == 0:
                print(f"Episode Cost: {self.episode_cost[i]:.2f}")
            self.episode_costs.append(float(self.episode_cost[i]))
            self.episode_cost[i] = 0.0
        return obs, rewards, dones, infos

    def close(self) -> None:
        if self.episode_costs:
            print(f"Mean episode cost: {np.mean(self.episode_costs):.2f} +/- {np.std(self.episode_costs):.2f}")
        self.venv.close()


def _wrap_create_test_env(original: Callable[..., VecEnv]) -> Callable[..., VecEnv]:
    if getattr(original, _MARK, False):
        return original

    @functools.wraps(original)
    def create_test_env(env_id: str, *args: Any, **kwargs: Any) -> VecEnv:
        env = original(env_id, *args, **kwargs)
        if str(env_id) in ENV_IDS:
            env = VecCostReport(env)
        return env

    setattr(create_test_env, _MARK, True)
    return create_test_env


def register() -> None:
    """
    Make rl_zoo3's scripts know our algorithms (see the module docstring); idempotent.

    Adds every entry of :data:`sb3_latent_safe.algorithms.ALGORITHMS` (as it is at call time) to ``ALGOS``, with a
    sampler and a converter for ``--optimize``; stock names keep the zoo's class and sampler.

    :raises ZooCompatibilityError: the installed rl_zoo3 lacks what the registration relies on
    """
    _check(deep=False)
    import rl_zoo3
    import rl_zoo3.exp_manager as exp_manager
    import rl_zoo3.hyperparams_opt as hyperparams_opt
    import rl_zoo3.utils as utils

    for name, cls in our_algorithms().items():
        known = utils.ALGOS.get(name)
        if known is not None and known is not cls:
            warnings.warn(
                f"rl_zoo3 {rl_zoo3.__version__} already has an algorithm {name!r} ({known.__module__}.{known.__name__}); "
                f"sb3_latent_safe leaves it in place, so --algo {name} is not {cls.__name__}",
                RuntimeWarning,
                stacklevel=2,
            )
            continue
        utils.ALGOS[name] = cls
        hyperparams_opt.HYPERPARAMS_SAMPLER.setdefault(name, make_sampler(cls))  # type: ignore[arg-type]
        hyperparams_opt.HYPERPARAMS_CONVERTER.setdefault(name, make_converter(cls))  # type: ignore[arg-type]
    _wrap_experiment_manager(exp_manager.ExperimentManager)
    wrapped = _wrap_create_test_env(utils.create_test_env)
    utils.create_test_env = wrapped
    rl_zoo3.create_test_env = wrapped
