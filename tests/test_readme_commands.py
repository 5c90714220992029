"""
The README's commands, read from the README itself (``tests/readme_commands.py``), run as a user runs them: each in
a subprocess of the installed package, in an empty folder, with a small budget put in place of the README's
(``-n``, ``--episodes``, ``--timesteps``, ``--max-steps``), then checked for what the README says it writes.

- ``## Main job: a short training run``: its fenced block (``python -m sb3_latent_safe.train``); slow: it trains.
- ``## Any algorithm on any scenario: the RL Zoo``: its fenced block (``rl_zoo3.train``, then ``rl_zoo3.enjoy``); slow.
- ``## Evaluation``: its fenced block; the reference-driver command in the default suite, the one with ``--model``
  (its model made by the README's ``python -m sb3_latent_safe.train`` command) in the slow one.
- the README's ``python -m sb3_latent_safe.record`` command.
- ``## Set up (fresh machine)`` and ``## Tests``: ``.ci/run`` runs the first from the README and the same test commands.

A command the tests do not know how to shrink fails, naming it: add its budget override here.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from readme_commands import (
    EVALUATION,
    MAIN_JOB,
    SETUP,
    TESTS,
    ZOO_JOB,
    ReadmeError,
    commands,
    fenced_block,
    fenced_blocks,
    inline_command,
    option_values,
    section,
    with_option,
)

REPO = Path(__file__).resolve().parents[1]
NUMBER = r"-?\d+(\.\d+)?(e[+-]?\d+)?"
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg", "SDL_VIDEODRIVER": "dummy"}


def run(argv: list[str], cwd: Path, timeout: int = 600) -> str:
    """Run a README command (its ``python`` is this interpreter) in ``cwd``; stdout and stderr together."""
    assert argv[0] == "python", f"a README command that does not start with python: {' '.join(argv)}"
    result = subprocess.run([sys.executable, *argv[1:]], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout)
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"README command {' '.join(argv)} failed ({result.returncode}):\n{output[-4000:]}"
    return output


def module(argv: list[str]) -> str:
    assert argv[:2] == ["python", "-m"], f"a README command that is not `python -m ...`: {' '.join(argv)}"
    return argv[2]


def option(argv: list[str], flag: str) -> str:
    assert flag in argv, f"the README command {' '.join(argv)} has no {flag}"
    return argv[argv.index(flag) + 1]


def readme_commands(heading: str) -> list[list[str]]:
    found = commands(fenced_block(heading))
    assert found, f"the fenced block under README.md's {heading!r} has no command"
    return found


# ----- the README is where the tests and CI look ---------------------------------------------------------------------


def test_readme_sections_are_where_the_tests_and_ci_read_them():
    for heading in (SETUP, MAIN_JOB, ZOO_JOB, TESTS, EVALUATION):
        readme_commands(heading)
    assert [module(argv) for argv in readme_commands(MAIN_JOB)] == ["sb3_latent_safe.train"], "one main-job command"
    assert [module(argv) for argv in readme_commands(ZOO_JOB)][:1] == ["rl_zoo3.train"], "the zoo job trains first"
    for prefix in ("python -m sb3_latent_safe.record", "python -m sb3_latent_safe.train"):
        inline_command(prefix)
    ci = (REPO / ".ci" / "run").read_text()
    assert "readme_commands.py" in ci and f'"{SETUP}"' in ci, ".ci/run no longer reads the set-up command from the README"
    for line in fenced_block(TESTS).splitlines():
        command = line.split("#")[0].strip()
        assert command in ci, f".ci/run does not run the README's test command {command!r}"


def test_constraints_pin_what_the_setup_installs_and_the_readme_setup_does_not_read_them():
    import configparser

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    setup = fenced_block(SETUP)
    uses_pins = "constraint" in setup.lower() or re.search(r"pip [^;|&]*\s-c\s", setup)
    assert not uses_pins, f"the README's set-up must not use constraints.txt: {setup}"
    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version = line.split("==")
            pins[canonicalize_name(name)] = version
    assert not [name for name in pins if name.startswith("nvidia")], "constraints.txt pins CUDA libraries"
    readme_torch = re.search(r"torch==([\w.+]+)", setup)
    assert readme_torch and pins.get("torch", "").split("+")[0] == readme_torch.group(1).split("+")[0], pins.get("torch")
    assert pins["torch"].endswith("+cpu"), f"constraints.txt pins torch {pins['torch']}, not a CPU build"
    config = configparser.ConfigParser()
    config.read(REPO / "setup.cfg")
    extras = re.search(r'-e "\.\[([\w,]+)\]"', setup)
    assert extras, f"the README set-up installs no extras as expected: {setup}"
    declared = config["options"]["install_requires"].splitlines()
    for extra in extras.group(1).split(","):
        declared += config["options.extras_require"][extra].splitlines()
    missing = [line for line in declared if line.strip() and not line.strip().startswith("#")
               and canonicalize_name(Requirement(line.strip()).name) not in pins]  # fmt: skip
    assert not missing, f"setup.cfg declares {missing}, which constraints.txt does not pin: bash .ci/freeze-constraints"


def test_missing_heading_or_block_fails_with_a_clear_message(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\n## Set up\n\ntext only\n\n## Other\n\n```bash\nls\n```\n")
    with pytest.raises(ReadmeError, match=r"no heading 'Main job'; its headings: \['x', 'Set up', 'Other'\]"):
        section("Main job", readme)
    with pytest.raises(ReadmeError, match=r"section 'Set up' has no fenced ```bash block"):
        fenced_blocks("Set up", readme=readme)
    assert fenced_block("Other", readme=readme) == "ls"
    with pytest.raises(ReadmeError, match="no inline code span starting with 'python -m nothing'"):
        inline_command("python -m nothing", readme)


def test_with_option_replaces_a_flag_and_all_its_values():
    argv = ["python", "-m", "x", "--seeds", "0", "1", "2", "--out", "o", "-n", "1000"]
    assert with_option(argv, "--seeds", "0") == ["python", "-m", "x", "--seeds", "0", "--out", "o", "-n", "1000"]
    assert with_option(argv, "-n", "5") == [*argv[:-1], "5"]
    assert with_option(argv, "--episodes", "1") == [*argv, "--episodes", "1"]
    assert with_option(["a", "--eval-freq", "-1", "-P"], "--eval-freq", "2") == ["a", "--eval-freq", "2", "-P"]


# ----- main job: sb3_latent_safe.train; then the zoo's train and enjoy ---------------------------------------------


#: the main job's budget here: the 1000 random-action steps of the preset's seed phase and one training iteration
MAIN_JOB_TIMESTEPS = "1100"


@pytest.mark.slow
def test_readme_main_job(tmp_path):
    (argv,) = readme_commands(MAIN_JOB)
    assert module(argv) == "sb3_latent_safe.train", f"the main job is not `python -m sb3_latent_safe.train`: {argv}"
    output = run(with_option(argv, "--timesteps", MAIN_JOB_TIMESTEPS), tmp_path, timeout=1200)
    algo, seed = option(argv, "--algo"), option(argv, "--seed")
    assert re.search(rf"ep_rew_mean\s*\|\s*{NUMBER}", output) and re.search(rf"ep_cost_mean\s*\|\s*{NUMBER}", output)
    for name in (algo, "zero", "scripted"):
        line = rf"{name}\s+return\s+{NUMBER} ± +{NUMBER}\s+EpCost\s+{NUMBER}\s+route completion\s+{NUMBER}%\s+DS\s+{NUMBER}"
        assert re.search(line, output), f"no evaluation line for {name}:\n{output[-3000:]}"
    assert re.search(rf"DS: {NUMBER} x the scripted driver's", output), output[-3000:]
    run_dir = tmp_path / "runs" / f"{algo}_SafeBEV-LaneKeep-v0_seed{seed}"
    assert f"model saved to {Path('runs') / run_dir.name / 'model.zip'}" in output
    assert (run_dir / "model.zip").is_file() and list(run_dir.glob("*.monitor.csv"))
    assert (run_dir / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (run_dir / "episode.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    assert "debug view" in output and "is blank" in output, "record did not warn of the blank view under SDL dummy"


@pytest.mark.slow
def test_readme_zoo_job(tmp_path):
    from test_zoo_runs import assert_logged_reward_and_cost, tiny  # tiny networks, a few hundred steps

    trained = None
    for argv in readme_commands(ZOO_JOB):
        algo, env_id = option(argv, "--algo"), option(argv, "--env")
        if module(argv) == "rl_zoo3.train":
            budget = tiny(algo)
            assert budget[0] == "-n"
            argv = [*with_option(argv, "-n", budget[1]), *budget[2:], "--seed", "0", "--num-threads", "1", "--eval-freq", "-1"]
            output = run(argv, tmp_path)
            assert_logged_reward_and_cost(output)
            folder = tmp_path / (option(argv, "-f") if "-f" in argv else "logs") / algo
            runs = sorted(folder.glob(f"{env_id}_*"))
            assert len(runs) == 1, f"expected one run folder under {folder}, found {runs}"
            trained = runs[0] / f"{env_id}.zip"
            assert trained.is_file(), f"{trained} missing after {' '.join(argv)}"
        elif module(argv) == "rl_zoo3.enjoy":
            assert trained is not None, "the README's zoo job enjoys before it trains"
            output = run([*with_option(argv, "-n", "300"), "--num-threads", "1"], tmp_path)
            assert re.search(rf"Episode Reward: {NUMBER}", output), output[-2000:]
            assert re.search(rf"Episode Cost: {NUMBER}", output), output[-2000:]
        else:
            pytest.fail(f"the README's zoo job has a command this test does not know how to shrink: {' '.join(argv)}")


# ----- evaluation and videos --------------------------------------------------------------------------------------


def _evaluate_cases() -> list:
    try:
        found = commands(fenced_block(EVALUATION))
    except ReadmeError as error:  # reported by test_readme_sections_are_where_the_tests_and_ci_read_them
        return [pytest.param(None, id="missing", marks=pytest.mark.skip(reason=str(error)))]
    return [
        pytest.param(argv, id=option(argv, "--algo"), marks=[pytest.mark.slow] if "--model" in argv else []) for argv in found
    ]


@pytest.mark.parametrize("argv", _evaluate_cases())
def test_readme_evaluate(argv, tmp_path):
    assert module(argv) == "sb3_latent_safe.evaluate", f"a command under {EVALUATION!r} that is not the evaluation CLI"
    if "--model" in argv:  # made by the README's stock-baseline training command, with a small budget
        train = inline_command("python -m sb3_latent_safe.train")
        train = with_option(with_option(with_option(train, "--timesteps", "256"), "--n-envs", "1"), "--eval-episodes", "1")
        output = run(train, tmp_path)
        model = option(argv, "--model")
        assert f"model saved to {model}" in output, f"the README's training command does not save the model {model}"
        assert (tmp_path / model).is_file()
    argv = [*with_option(with_option(argv, "--episodes", "1"), "--seeds", "0"), "--no-progress"]
    output = run(argv, tmp_path)
    paths = re.search(r"episodes: (\S+\.csv)\ntables: (\S+\.md)", output)
    assert paths, f"no 'episodes: ... tables: ...' line:\n{output[-2000:]}"
    out = option(argv, "--out") if "--out" in argv else "eval_results"
    table, episodes = tmp_path / paths.group(2), tmp_path / paths.group(1)
    assert episodes.parent == table.parent == tmp_path / out
    with open(episodes) as file:
        rows = list(csv.DictReader(file))
    from sb3_latent_safe.evaluate import resolve_scenarios

    scenarios = resolve_scenarios(option_values(argv, "--scenarios") or ["test"])
    assert sorted(row["env_id"] for row in rows) == sorted(scenarios), f"expected one episode per scenario in {episodes}"
    assert all(row["label"] == rows[0]["label"] for row in rows)
    report = table.read_text()
    for scenario in scenarios:
        assert scenario in report, f"{scenario} missing from {table}:\n{report[:2000]}"


def test_readme_record(tmp_path):
    argv = with_option(inline_command("python -m sb3_latent_safe.record"), "--max-steps", "15")
    output = run(argv, tmp_path)
    gif = tmp_path / option(argv, "--out")
    assert gif.is_file() and gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a"), f"no GIF at {gif}: {output[-2000:]}"
    assert re.search(r"wrote \S+: \d+ frames", output), output[-2000:]
