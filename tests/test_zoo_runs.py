"""
The RL Zoo's own commands on our algorithms, as a user runs them: ``python -m rl_zoo3.train`` / ``enjoy`` /
``record_video`` / ``plots`` and ``--optimize`` with a shared Optuna storage (SQLite; PostgreSQL started here).

Each run is a subprocess with tiny networks and a few hundred env steps (``-n`` and ``-params`` on top of the
``zoo_hyperparams/*.yml`` that the zoo finds by itself: no ``--conf-file``).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import optuna
import pytest
import yaml
from helpers import TINY_WM, python_literal, stock_tiny_cnn

from sb3_latent_safe.algorithms import ALGORITHMS, RECURRENT_ALGORITHMS
from sb3_latent_safe.zoo import hyperparams_dir

OURS = ["latent_swppo", "latent_ppo", "swppo", "ppo_lagrangian", "roach_ppo"]
ENV_ID = "SafeBEV-Highway-v0"
#: a few hundred steps, tiny networks: each run is mostly the zoo's start-up
TINY = {
    "latent": [
        "-n", "128", "--env-kwargs", "config:dict(bev_size=32)", "-params", "n_steps:64", "collect_interval:1",
        "seed_steps:64", "sequence_batch_size:4", "chunk_length:8", "imagination_horizon:4", "batch_size:128",
        f"world_model_kwargs:{python_literal(TINY_WM)}", "policy_kwargs:dict(net_arch=[32])",
        "barrier_kwargs:dict(net_arch=[32])",
    ],
    "model_free": [
        "-n", "64", "-params", "n_steps:32", "batch_size:32", "n_epochs:1",
        f"policy_kwargs:{python_literal(stock_tiny_cnn())}",
    ],
}  # fmt: skip
NUMBER = r"-?\d+(\.\d+)?(e[+-]?\d+)?"


def tiny(algo: str) -> list[str]:
    return TINY["latent" if algo in RECURRENT_ALGORITHMS else "model_free"]


def need(name: str) -> None:
    assert name in ALGORITHMS, f"{name!r} is missing from sb3_latent_safe.algorithms.ALGORITHMS"


def zoo(script: str, *args: str, cwd: Path, timeout: int = 300, check: bool = True) -> str:
    """Run ``python -m rl_zoo3.<script> args`` in ``cwd``; stdout and stderr together."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg", "SDL_VIDEODRIVER": "dummy"}
    result = subprocess.run(
        [sys.executable, "-m", f"rl_zoo3.{script}", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    output = result.stdout + result.stderr
    if check:
        assert result.returncode == 0, f"rl_zoo3.{script} {' '.join(args)} failed ({result.returncode}):\n{output[-4000:]}"
    return output


def train(algo: str, cwd: Path, *extra: str) -> str:
    return zoo("train", "--algo", algo, "--env", ENV_ID, "--seed", "0", "--num-threads", "1", "--eval-freq", "-1",
               "-f", "logs", *tiny(algo), *extra, cwd=cwd)  # fmt: skip


def assert_logged_reward_and_cost(output: str) -> None:
    assert re.search(rf"ep_rew_mean\s*\|\s*{NUMBER}", output), "no rollout/ep_rew_mean in the training log"
    assert re.search(rf"ep_cost_mean\s*\|\s*{NUMBER}", output), "no rollout/ep_cost_mean in the training log"
    assert re.search(rf"episode reward mean {NUMBER}, episode cost mean {NUMBER}", output), "no end-of-run summary"


#: the main job's algorithm in the default suite; the others (same code path, ~40 s each on a loaded machine) in the slow one
TRAIN_ENJOY = [algo if algo == "latent_swppo" else pytest.param(algo, marks=pytest.mark.slow) for algo in OURS]


@pytest.mark.parametrize("algo", TRAIN_ENJOY)
def test_train_then_enjoy(algo, tmp_path):
    need(algo)
    output = train(algo, tmp_path)
    assert f"Loading hyperparameters from: {hyperparams_dir() / f'{algo}.yml'}" in output  # found without --conf-file
    assert_logged_reward_and_cost(output)
    run = tmp_path / "logs" / algo / f"{ENV_ID}_1"
    for path in (run / f"{ENV_ID}.zip", run / "0.monitor.csv", run / ENV_ID / "config.yml", run / ENV_ID / "args.yml"):
        assert path.is_file(), f"{path} missing after rl_zoo3.train"
    config = dict(yaml.load((run / ENV_ID / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    assert config["env_wrapper"] == "sb3_latent_safe.common.monitor.CostMonitor"
    assert len((run / "0.monitor.csv").read_text().splitlines()) > 2, "no finished episode in the monitor file"

    enjoyed = zoo("enjoy", "--algo", algo, "--env", ENV_ID, "-f", "logs", "--no-render", "-n", "300", "--num-threads", "1",
                  cwd=tmp_path)  # fmt: skip
    assert re.search(rf"Episode Reward: {NUMBER}", enjoyed), enjoyed[-2000:]
    assert re.search(rf"Episode Cost: {NUMBER}", enjoyed), enjoyed[-2000:]
    assert re.search(rf"Mean episode cost: {NUMBER}", enjoyed), enjoyed[-2000:]


def optimize(algo: str, cwd: Path, storage: str, study: str, *extra: str) -> str:
    return train(algo, cwd, "-optimize", "--n-evaluations", "1", "--eval-episodes", "1", "--n-startup-trials", "2",
                 "--no-optim-plots", "--storage", storage, "--study-name", study, *extra)  # fmt: skip


def test_two_trial_optimize_with_sqlite(tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    output = optimize("latent_swppo", tmp_path, storage, "latent", "--n-trials", "2")
    assert "Trial 0 finished with value" in output and "Trial 1 finished with value" in output
    assert len(re.findall(rf"episode reward mean {NUMBER}, episode cost mean {NUMBER}", output)) == 2
    reports = list((tmp_path / "logs" / "latent_swppo").glob(f"report_{ENV_ID}_2-trials-128-*.csv"))
    assert len(reports) == 1 and reports[0].with_suffix(".pkl").is_file()
    header = reports[0].read_text().splitlines()[0]
    assert "user_attrs_ep_cost_mean" in header and "user_attrs_ep_rew_mean" in header
    study = optuna.load_study(study_name="latent", storage=storage)
    trials = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(trials) == 2
    for trial in trials:
        assert {"ep_cost_mean", "ep_rew_mean", "cost_rate"} <= set(trial.user_attrs)
        assert not {"barrier_coef", "eta", "alpha"} & set(trial.params)  # safety stays fixed


@pytest.mark.slow
def test_trial_id_trains_with_the_converted_trial(tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    optimize("latent_swppo", tmp_path, storage, "latent", "--n-trials", "2")
    params = optuna.load_study(study_name="latent", storage=storage).trials[1].params
    # trial 1: rl_zoo3 reads `if ... and self.trial_id:`, so --trial-id 0 is ignored
    output = train("latent_swppo", tmp_path, "--storage", storage, "--study-name", "latent", "--trial-id", "1")
    assert "Loading from Optuna study..." in output
    config = dict(yaml.load(next((tmp_path / "logs").rglob("config.yml")).read_text(), Loader=yaml.UnsafeLoader))
    assert config["learning_rate"] == params["learning_rate"]
    assert config["gamma"] == pytest.approx(1 - params["one_minus_gamma"])


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_stock_algorithms_on_our_env_use_our_yaml(algo, tmp_path):
    extra = ["-n", "48", "-params", "learning_starts:16", "buffer_size:200", "batch_size:16", "gradient_steps:1",
             "policy_kwargs:dict(net_arch=[32],features_extractor_kwargs=dict(features_dim=32))"]  # fmt: skip
    if algo == "sac":
        # SAC dumps its log every 4 episodes by default; 48 steps can hold fewer than 4 (the seeded starts made
        # Highway episodes longer), so ask for a dump after each episode
        output = zoo("train", "--algo", "sac", "--env", ENV_ID, "--seed", "0", "--num-threads", "1", "--eval-freq", "-1",
                     "--log-interval", "1", "-f", "logs", *extra, cwd=tmp_path)  # fmt: skip
    else:
        output = train(algo, tmp_path)
    assert f"Loading hyperparameters from: {hyperparams_dir() / f'{algo}.yml'}" in output
    assert "Stacking 4 frames" in output
    assert_logged_reward_and_cost(output)


@pytest.mark.slow
def test_record_video_and_plots(tmp_path):
    train("latent_swppo", tmp_path)
    zoo("record_video", "--algo", "latent_swppo", "--env", ENV_ID, "-f", "logs", "-n", "40", "-o", "videos", cwd=tmp_path)
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 0
    pytest.importorskip("seaborn", reason="rl_zoo3.plots needs seaborn (pip install seaborn)")
    plotted = zoo("plots.plot_train", "-a", "latent_swppo", "-e", ENV_ID, "-f", "logs", "-w", "1", cwd=tmp_path)
    assert "No artists with labels" not in plotted, "plot_train drew no curve from our monitor file"


# ----- one study, several workers ------------------------------------------------------------------------------------


def shared_study(storage: str, cwd: Path, workers: int = 2, total: int = 4) -> None:
    """``workers`` zoo processes on one study through ``storage``; checks that they shared it."""
    # The README recipe: create the study once (workers starting together race to create the tables), then start them.
    optuna.create_study(storage=storage, study_name="shared", direction="maximize", load_if_exists=True)
    command = [
        sys.executable, "-m", "rl_zoo3.train", "--algo", "latent_swppo", "--env", ENV_ID, "--num-threads", "1",
        "-f", "logs", *tiny("latent_swppo"), "-optimize", "--n-evaluations", "1", "--eval-episodes", "1",
        "--n-startup-trials", "2", "--no-optim-plots", "--storage", storage, "--study-name", "shared",
        "--n-trials", str(total), "--max-total-trials", str(total),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen([*command, "--seed", str(k)], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)  # fmt: skip
        for k in range(workers)
    ]
    outputs = [proc.communicate(timeout=480)[0] for proc in procs]
    for proc, output in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, output[-4000:]
    numbers = [{int(n) for n in re.findall(r"Trial (\d+) (?:finished|pruned)", output)} for output in outputs]
    assert all(numbers), f"a worker finished no trial: {numbers}"
    assert not set.intersection(*numbers), f"two workers ran the same trial: {numbers}"
    study = optuna.load_study(study_name="shared", storage=storage)
    finished = [t for t in study.trials if t.state.is_finished()]
    assert len(finished) >= total and {t.number for t in finished} == set.union(*numbers)


@pytest.mark.slow
def test_shared_study_sqlite_two_workers(tmp_path):
    shared_study(f"sqlite:///{tmp_path / 'shared.db'}", tmp_path)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def postgres_url():
    """A PostgreSQL server of our own, on loopback, in a temporary folder; skipped with the reason if it cannot start."""
    pytest.importorskip("psycopg2", reason="Optuna's PostgreSQL storage needs a driver: pip install psycopg2-binary")
    bindir = next((Path(p).parent for p in (shutil.which("pg_ctl"), *sorted(Path("/usr/lib/postgresql").glob("*/bin/pg_ctl")))
                   if p), None)  # fmt: skip
    if bindir is None or not (bindir / "initdb").exists():
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not found: apt-get install postgresql")
    prefix: list[str] = []
    folder = Path(tempfile.mkdtemp(prefix="sb3ls-pg-"))
    if os.geteuid() == 0:  # initdb refuses to run as root
        if shutil.which("runuser") is None or subprocess.run(["id", "postgres"], capture_output=True).returncode:
            pytest.skip("running as root, and there is no 'postgres' user (or runuser) to run initdb as")
        prefix = ["runuser", "-u", "postgres", "--"]
        shutil.chown(folder, "postgres")
    data, port = folder / "data", _free_port()
    steps = [
        [str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres", "--no-sync"],
        [str(bindir / "pg_ctl"), "-D", str(data), "-l", str(folder / "server.log"), "-w", "-t", "60", "-o",
         f"-p {port} -k {folder} -c listen_addresses=127.0.0.1 -c fsync=off", "start"],
    ]  # fmt: skip
    for step in steps:
        result = subprocess.run([*prefix, *step], capture_output=True, text=True, timeout=120)
        if result.returncode:
            log = (folder / "server.log").read_text()[-1000:] if (folder / "server.log").exists() else ""
            shutil.rmtree(folder, ignore_errors=True)
            pytest.skip(f"PostgreSQL could not start ({Path(step[0]).name}): {(result.stderr or result.stdout)[-1000:]} {log}")
    try:
        # explicit driver: SQLAlchemy 2.1 defaults postgresql:// to psycopg (3)
        yield f"postgresql+psycopg2://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*prefix, str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"], capture_output=True)
        shutil.rmtree(folder, ignore_errors=True)


@pytest.mark.slow
def test_shared_study_postgresql_two_workers(postgres_url, tmp_path):
    shared_study(postgres_url, tmp_path)
