"""Every committed ``python benchmarks/<script>.py ...`` command line still parses to the arguments it had.

``tests/data/benchmark_command_args.json`` holds what each command line parsed to when it was stored (the first
version: with the scripts' argparse parsers, before tyro); ``tests/benchmark_commands.py`` says which files are read
and how a command line is cut out of them. Parsing only: no script runs.
"""

import dataclasses
import json

import pytest
from benchmark_commands import DATA, REGENERATE, collect, committed_files, jsonable, load_stored
from benchmark_scripts import load

COMMANDS = collect(committed_files())
STORED = load_stored()
SCRIPTS = sorted({entry["script"] for entry in COMMANDS.values()})
_MODULES = {}


def module(script: str):
    if script not in _MODULES:
        _MODULES[script] = load(script)
    return _MODULES[script]


def test_commands_found_in_the_committed_files():
    files = {path for entry in COMMANDS.values() for path in entry["files"]}
    assert {"README.md", "benchmarks/README.md", "docs/latent_swppo.md"} <= files
    assert any(path.endswith(".commands.txt") for path in files)
    assert {"ablation", "learning_curves", "tables", "throughput", "world_model"} <= set(SCRIPTS)


def test_every_committed_command_is_stored():
    missing = {key: entry["files"] for key, entry in COMMANDS.items() if key not in STORED}
    assert not missing, (
        f"{len(missing)} committed benchmark command line(s) not in tests/data/benchmark_command_args.json; run "
        f"`{REGENERATE}` and commit the JSON (check first that the new entries parse to what the command meant):\n"
        + "\n".join(f"  {key[:150]}  (in {', '.join(files[:3])})" for key, files in missing.items())
    )


@pytest.mark.parametrize("script", SCRIPTS)
def test_committed_commands_parse_to_the_stored_arguments(script):
    for key, entry in COMMANDS.items():
        if entry["script"] != script or key not in STORED:
            continue
        stored = STORED[key]
        assert stored["script"] == script
        if "error" in stored:
            with pytest.raises(SystemExit):
                module(script).parse_args(entry["argv"])
            continue
        args = module(script).parse_args(entry["argv"])
        assert jsonable(args, entry["argv"]) == stored["args"], key
        defaults = default_args(module(script).Args, args)
        for name, value in vars(args).items():  # and of the defaults' types (a tuple stays a tuple, a list a list)
            assert getattr(defaults, name) is None or type(value) is type(getattr(defaults, name)), (key, name)


def default_args(cls, args):
    """``cls``'s defaults, with the fields that have none from ``args``."""
    missing = dataclasses.MISSING
    required = [f.name for f in dataclasses.fields(cls) if f.default is missing and f.default_factory is missing]
    return cls(**{name: getattr(args, name) for name in required})


def test_json_dict_flag_merged_into_the_default():
    learning_curves = module("learning_curves")
    args = learning_curves.parse_args(["--latent-kwargs", '{"n_steps": 50, "policy_kwargs": {"net_arch": [32]}}'])
    default = learning_curves.Args().latent_kwargs
    assert args.latent_kwargs == {**default, "n_steps": 50, "policy_kwargs": {"net_arch": [32]}}
    args = learning_curves.parse_args(["--algo-kwargs", '{"sac": {"train_freq": 4}}'])
    assert args.algo_kwargs == {"sac": {"train_freq": 4}}


@pytest.mark.parametrize(
    "script, argv, words",
    [
        ("learning_curves", ["--total-env-steps", "many"], ["--total-env-steps", "INT", "many"]),
        ("learning_curves", ["--latent-kwargs", "{n_steps: 50}"], ["--latent-kwargs", "not valid JSON"]),
        ("learning_curves", ["--algo-kwargs", "[1, 2]"], ["--algo-kwargs", "not a JSON object"]),
        ("learning_curves", ["--algos", "ppo", "nope"], ["--algos", "unknown", "nope"]),
        ("ablation", ["--seeds", "0", "x"], ["--seeds", "INT"]),
        ("tables", ["--episodes", "many"], ["--episodes", "INT", "many"]),
        ("tables", ["--eval-seeds", "0", "x"], ["--eval-seeds"]),
        ("tables", ["--no-such-flag"], ["--no-such-flag"]),
        ("throughput", ["--algos", "ppo", "nope"], ["--algos", "nope"]),
        ("world_model", ["--random-driver-fraction", "a quarter"], ["--random-driver-fraction", "FLOAT"]),
    ],
)
def test_a_bad_value_is_refused_with_a_clear_message(script, argv, words, capsys):
    with pytest.raises(SystemExit) as exit_info:
        module(script).parse_args(argv)
    assert exit_info.value.code == 2
    captured = capsys.readouterr()
    message = " ".join((captured.err + captured.out).split())
    for word in words:
        assert word in message, message


def test_stored_json_is_one_entry_per_line():
    with open(DATA) as handle:
        lines = handle.read().splitlines()
    assert lines[0] == "{" and lines[-1] == "}" and len(lines) == len(STORED) + 2
    assert json.loads("{" + lines[1].rstrip(",") + "}")
