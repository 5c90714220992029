"""RL Zoo integration, in process and in quick subprocesses: canary, registration, hyperparameter files, samplers, start-up."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
import rl_zoo3
import rl_zoo3.exp_manager
import rl_zoo3.hyperparams_opt
import rl_zoo3.utils
import yaml
from stable_baselines3 import PPO, SAC

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.algorithms import ALGORITHMS, RECURRENT_ALGORITHMS
from sb3_latent_safe.envs.registration import ENV_IDS
from sb3_latent_safe.zoo import _finder, _hook, register
from sb3_latent_safe.zoo.samplers import SAFETY_PARAMETERS, _accepted, convert_params, make_converter, make_sampler

#: the module (the package attribute of the same name is the function)
register_module = importlib.import_module("sb3_latent_safe.zoo.register")
OURS = ["latent_swppo", "latent_ppo", "swppo", "ppo_lagrangian", "roach_ppo"]
#: keys rl_zoo3 consumes itself (not constructor arguments)
ZOO_KEYS = {"n_timesteps", "n_envs", "frame_stack", "env_wrapper", "callback", "normalize", "policy", "monitor_kwargs"}


def need(name: str):
    assert name in ALGORITHMS, f"{name!r} is missing from sb3_latent_safe.algorithms.ALGORITHMS"
    return ALGORITHMS[name]


def python(code: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env={**os.environ, **(env or {})}
    )


# ----- canary --------------------------------------------------------------------------------------------------------


def test_canary_rl_zoo3_still_has_what_registration_relies_on():
    problems = register_module.compatibility_problems(deep=True)
    assert (
        not problems
    ), f"rl_zoo3 {rl_zoo3.__version__} changed what sb3_latent_safe.zoo relies on (checked against 2.9.2): " + "; ".join(
        problems
    )


def test_canary_fails_when_the_zoo_changes(monkeypatch):
    monkeypatch.setattr(rl_zoo3.utils, "ALGOS", dict(rl_zoo3.utils.ALGOS))  # a copy: no longer shared by reference
    text = {"rl_zoo3.train": "parser.add_argument('--algo', choices=['ppo'])"}
    monkeypatch.setattr(register_module, "_source", lambda name: text.get(name, ""))
    problems = register_module.compatibility_problems(deep=True)
    assert any("not the same dict" in p for p in problems)
    assert any("rl_zoo3.train no longer builds --algo" in p for p in problems)
    with pytest.raises(register_module.ZooCompatibilityError, match=rf"rl_zoo3 {rl_zoo3.__version__} changed"):
        register_module._check(deep=True)


# ----- registration --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", OURS)
def test_register_adds_algorithm_sampler_and_converter(name):
    cls = need(name)
    register()
    assert rl_zoo3.ALGOS[name] is cls
    assert rl_zoo3.exp_manager.ALGOS[name] is cls  # the dict the experiment manager reads
    assert callable(rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[name])
    assert callable(rl_zoo3.exp_manager.HYPERPARAMS_CONVERTER[name])


def test_register_takes_algorithms_table_at_call_time_and_is_idempotent(monkeypatch):
    class Newcomer(PPO):
        pass

    register()
    before = dict(rl_zoo3.utils.ALGOS)
    monkeypatch.setitem(ALGORITHMS, "newcomer_ppo", Newcomer)
    try:
        register()
        register()
        assert rl_zoo3.utils.ALGOS["newcomer_ppo"] is Newcomer
        assert rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["newcomer_ppo"].__name__ == "sample_Newcomer_params"
        assert {k: v for k, v in rl_zoo3.utils.ALGOS.items() if k != "newcomer_ppo"} == before
    finally:
        rl_zoo3.utils.ALGOS.pop("newcomer_ppo", None)
        rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER.pop("newcomer_ppo", None)
        rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER.pop("newcomer_ppo", None)
    # the stock names keep the zoo's classes and samplers
    assert rl_zoo3.utils.ALGOS["ppo"] is PPO and rl_zoo3.utils.ALGOS["sac"] is SAC
    assert rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["ppo"] is rl_zoo3.hyperparams_opt.sample_ppo_params
    init = rl_zoo3.exp_manager.ExperimentManager.__init__
    assert getattr(init, "__sb3_latent_safe_zoo__", False) and not hasattr(init.__wrapped__, "__sb3_latent_safe_zoo__")


def test_register_keeps_a_zoo_algorithm_of_the_same_name(monkeypatch):
    class ZooOwn(PPO):
        pass

    monkeypatch.setitem(rl_zoo3.utils.ALGOS, "latent_swppo", ZooOwn)
    with pytest.warns(RuntimeWarning, match="already has an algorithm 'latent_swppo'"):
        register()
    assert rl_zoo3.utils.ALGOS["latent_swppo"] is ZooOwn


def test_hook_registers_before_the_parser_is_built_and_unknown_algo_error_lists_ours():
    result = subprocess.run(
        [sys.executable, "-m", "rl_zoo3.train", "--algo", "latent_swpo", "--env", "SafeBEV-Highway-v0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert "invalid choice: 'latent_swpo'" in result.stderr and "latent_swppo" in result.stderr


def test_finder_wraps_only_rl_zoo3_and_hands_the_real_loader_back():
    finder = _finder.ZooHookFinder()
    assert finder.find_spec("json") is None and finder.find_spec("rl_zoo3.train") is None
    spec = finder.find_spec("rl_zoo3")
    assert isinstance(spec.loader, _hook.RegisterAfterExec) and spec.origin == rl_zoo3.__spec__.origin
    # the module the zoo sees has its real loader back (checked on the imported package)
    assert type(rl_zoo3.__loader__).__name__ == "SourceFileLoader"
    assert rl_zoo3.__spec__.loader is rl_zoo3.__loader__


def test_broken_registration_warns_and_leaves_the_zoo_usable():
    code = (
        "import importlib; r = importlib.import_module('sb3_latent_safe.zoo.register')\n"
        "def broken(): raise RuntimeError('boom')\n"
        "r.register = broken\n"
        "import warnings; warnings.simplefilter('always')\n"
        "import rl_zoo3; print('ppo' in rl_zoo3.ALGOS, 'latent_swppo' in rl_zoo3.ALGOS)\n"
    )
    result = python(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "True False"
    assert "sb3_latent_safe.zoo.register() failed (RuntimeError: boom)" in result.stderr
    assert _finder.DISABLE_VARIABLE in result.stderr


# ----- hyperparameter files ------------------------------------------------------------------------------------------


def manager(algo: str, env_id: str, tmp_path: Path, config: str | None = None):
    register()
    return rl_zoo3.exp_manager.ExperimentManager(argparse.Namespace(), algo, env_id, str(tmp_path), config=config)


@pytest.mark.parametrize("name", OURS)
def test_our_algorithms_find_their_yaml_without_conf_file(name, tmp_path):
    need(name)
    for env_id in ("SafeBEV-Highway-v0", "CartPole-v1"):
        assert manager(name, env_id, tmp_path).config == str(register_module.hyperparams_dir() / f"{name}.yml")


def test_stock_algorithms_use_our_yaml_only_on_our_envs(tmp_path):
    ours = register_module.hyperparams_dir()
    assert manager("ppo", "SafeBEV-Highway-v0", tmp_path).config == str(ours / "ppo.yml")
    assert manager("sac", "SafeBEV-LaneKeep-v0", tmp_path).config == str(ours / "sac.yml")
    zoo_own = manager("ppo", "CartPole-v1", tmp_path).config
    assert Path(zoo_own).parent.parent == Path(rl_zoo3.__file__).parent and zoo_own.endswith("ppo.yml")
    assert manager("latent_swppo", "SafeBEV-Highway-v0", tmp_path, config="mine.yml").config == "mine.yml"


def test_missing_yaml_names_the_file_and_the_fix(monkeypatch, tmp_path):
    monkeypatch.setitem(ALGORITHMS, "newcomer_ppo", PPO)
    monkeypatch.setattr(register_module, "hyperparams_dir", lambda: tmp_path)
    with pytest.raises(FileNotFoundError, match=r"newcomer_ppo.yml does not exist. Add zoo_hyperparams/newcomer_ppo.yml"):
        register_module.hyperparams_file("newcomer_ppo", "SafeBEV-Highway-v0")
    assert register_module.hyperparams_file("ppo", "SafeBEV-Highway-v0") is None  # stock: the zoo's own file


def yaml_files() -> dict[str, Path]:
    return {path.stem: path for path in sorted(register_module.hyperparams_dir().glob("*.yml"))}


def test_one_yaml_per_algorithm_with_default_anchors_and_tuning_note():
    files = yaml_files()
    assert set(files) == set(ALGORITHMS) | set(OURS), "one zoo_hyperparams/<algo>.yml per algorithm, no stray files"
    for path in files.values():
        text = path.read_text()
        table = yaml.safe_load(text)
        assert "default" in table, f"{path} has no 'default:' entry"
        assert set(table) - {"default"} <= set(ENV_IDS), f"{path}: keys that are not SafeBEV ids"
        assert "&" in text and "*" in text, f"{path}: shared settings should be YAML anchors"
        assert "Tuning status:" in text, f"{path}: say which entries were tuned and how"


@pytest.mark.parametrize("name", [*OURS, "ppo", "sac"])
def test_yaml_entries_are_arguments_of_the_algorithm(name):
    cls = need(name)
    table = yaml.safe_load(yaml_files()[name].read_text())
    accepted = _accepted(cls)
    for env_id, entry in table.items():
        unknown = set(entry) - ZOO_KEYS - accepted
        assert not unknown, f"{name}.yml[{env_id}]: {sorted(unknown)} are not arguments of {cls.__name__}"
        assert entry["policy"] in cls.policy_aliases, f"{name}.yml[{env_id}]: unknown policy {entry['policy']!r}"
        assert entry["env_wrapper"] == "sb3_latent_safe.common.monitor.CostMonitor"
        assert entry["callback"] == "sb3_latent_safe.zoo.callbacks.ZooEpisodeCostCallback"
        # model-free policies see speed only from stacked frames; the latent ones carry a belief
        assert entry.get("frame_stack") == (None if name in RECURRENT_ALGORITHMS else 4)


# ----- samplers ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", OURS)
def test_samplers_keep_safety_parameters_fixed_and_converter_round_trips(name):
    cls = need(name)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    accepted = _accepted(cls)
    for _ in range(5):
        trial = study.ask()
        kwargs = make_sampler(cls)(trial, 2, 1, {})
        assert kwargs, f"the {name} sampler samples nothing"
        assert not set(kwargs) & SAFETY_PARAMETERS, f"the {name} sampler tunes safety parameters on reward"
        assert set(kwargs) <= accepted, f"the {name} sampler samples {sorted(set(kwargs) - accepted)}, not arguments"
        assert make_converter(cls)(trial.params) == kwargs
        assert 0.9 < kwargs["gamma"] < 1.0
        study.tell(trial, 0.0)


@pytest.mark.parametrize("name", ["barrier_coef", "violation_penalty_coef"])
def test_converter_refuses_a_study_that_tuned_safety(name):
    with pytest.raises(ValueError, match=rf"\['{name}'\] must not be tuned on reward"):
        convert_params({"learning_rate": 1e-3, name: 0.0})


# ----- start-up ------------------------------------------------------------------------------------------------------

STARTUP = (
    "import sys; m = sorted(sys.modules); p = [getattr(f, '__name__', type(f).__name__) for f in sys.meta_path]; "
    "import json; print(json.dumps([m, p]))"
)


def test_startup_imports_nothing_and_adds_one_finder():
    with_hook = python(STARTUP)
    without = python(STARTUP, env={_finder.DISABLE_VARIABLE: "1"})
    assert with_hook.returncode == 0 and without.returncode == 0, with_hook.stderr + without.stderr
    (modules_on, path_on), (modules_off, path_off) = json.loads(with_hook.stdout), json.loads(without.stdout)
    assert modules_on == modules_off
    assert not any(name == "torch" or name.startswith(("torch.", "sb3_latent_safe", "rl_zoo3")) for name in modules_on)
    assert path_on == ["ZooHookFinder", *path_off], "no zoo hook at start-up: is the package installed (pip install -e .)?"


@pytest.mark.parametrize("bytecode", ["marshal", "source"])
def test_pth_line_installs_the_finder_from_bytecode_or_from_source(bytecode):
    from sb3_latent_safe._build import pth_line

    line = pth_line()
    assert line.count("\n") == 1 and line.startswith("import ")  # site runs one-line `import ...` entries only
    if bytecode == "source":  # as an interpreter with another bytecode version sees it
        line = line.replace(repr(sys.implementation.cache_tag), repr("cpython-0"))
    code = f"exec({line!r}); import sys; print(type(sys.meta_path[0]).__name__, len(sys.meta_path))"
    result = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True, timeout=60)  # no site: no hook
    assert result.returncode == 0, result.stderr
    name, count = result.stdout.split()
    plain = [sys.executable, "-S", "-c", "import sys; print(len(sys.meta_path))"]
    baseline = subprocess.run(plain, capture_output=True, text=True, timeout=60)
    assert name == "ZooHookFinder" and int(count) == int(baseline.stdout) + 1
