"""
Reliability of every algorithm in ``ALGORITHMS``: save/load, bad input, determinism, exact resume, NaN guards,
faults and memory (issue 9). The env is ``reliability_envs.TickEnv``: tiny, deterministic, fixed-length episodes.

The stock SB3 classes (``STOCK``) cannot be changed: they are checked through our functions
(``save_checkpoint``/``load_checkpoint``) and wrappers (``CostMonitor``), and ``test_stock_sb3_predict_gaps``
pins what SB3's own ``predict`` lets through. Every other class must pass through its own methods.
"""

import gc
import os
import signal
import subprocess
import sys
import textwrap
import time
import zipfile

import numpy as np
import pytest
import torch as th
from reliability_envs import (
    ALGO_NAMES,
    RESUME_PIECES,
    STOCK,
    TickEnv,
    count_rejected,
    has_replay_buffer,
    learn_bad_inputs,
    load_model,
    make_model,
    make_tick_vec_env,
    max_abs_delta,
    optimizer_names,
    predict_bad_inputs,
    resume_delta,
    rss_bytes,
    save_model,
    state_tensors,
    tick_env_fn,
)
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.save_util import recursive_getattr
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_latent_safe.algorithms import ALGORITHMS
from sb3_latent_safe.common.monitor import CostMonitor
from sb3_latent_safe.common.persistence import CorruptCheckpointError, PersistenceMixin, save_checkpoint
from sb3_latent_safe.common.validation import InputCheckMixin
from sb3_latent_safe.common.vec_env import EnvWorkerError, GuardedSubprocVecEnv

OURS = [name for name in ALGO_NAMES if name not in STOCK]
LATENT = [name for name in ALGO_NAMES if name.startswith("latent_")]


def needing(mixin: type, names: list[str]) -> list:
    """
    ``names``, with a strict xfail on the non-stock classes that do not inherit ``mixin``: their own ``save``,
    ``load`` or ``predict`` lacks the check, which the test shows (it must fail; once the class inherits the mixin
    the mark goes away by itself).
    """
    params = []
    for name in names:
        cls = ALGORITHMS[name]
        if name in STOCK or issubclass(cls, mixin):
            params.append(name)
        else:
            reason = f"{cls.__name__} does not inherit {mixin.__name__} (sb3_latent_safe.common)"
            params.append(pytest.param(name, marks=pytest.mark.xfail(strict=True, reason=reason)))
    return params


pytestmark = pytest.mark.usefixtures("one_thread_per_module")


def trained(name: str, steps: int = 32, **env_kwargs):
    model = make_model(name, make_tick_vec_env(**env_kwargs))
    model.learn(steps)
    return model


# ----- save / load -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ALGO_NAMES)
def test_randomised_parameters_round_trip_exactly(tmp_path, name):
    model = trained(name)
    gen = th.Generator().manual_seed(1)
    with th.no_grad():
        for key, tensor in state_tensors(model).items():
            if tensor.is_floating_point() and not key.endswith(".step"):
                tensor.copy_(th.randn(tensor.shape, generator=gen, dtype=tensor.dtype))
    optimizers = optimizer_names(model)
    assert optimizers and all(len(recursive_getattr(model, opt).state) > 0 for opt in optimizers)
    save_model(model, tmp_path / "model.zip")
    loaded = load_model(type(model), tmp_path / "model.zip", device="cpu")
    assert max_abs_delta(model, loaded) == 0.0
    assert state_tensors(model).keys() == state_tensors(loaded).keys()
    for opt in optimizers:  # hyperparameters of every param group too (lr, betas, eps, ...)
        groups = [recursive_getattr(m, opt).state_dict()["param_groups"] for m in (model, loaded)]
        assert groups[0] == groups[1]


def _fail_inside_torch_save(monkeypatch, error: BaseException) -> None:
    import stable_baselines3.common.save_util as save_util

    real_save = th.save

    def failing_save(obj, file, *args, **kwargs):
        real_save(obj, file, *args, **kwargs)  # bytes of the new checkpoint reach the file, then the "disk fills"
        raise error

    monkeypatch.setattr(save_util.th, "save", failing_save)


@pytest.mark.parametrize("error", [OSError(28, "No space left on device"), KeyboardInterrupt()])
@pytest.mark.parametrize("name", needing(PersistenceMixin, ALGO_NAMES))
def test_failed_save_leaves_the_old_file_whole(tmp_path, monkeypatch, name, error):
    model = trained(name, steps=16)
    path = tmp_path / "model.zip"
    save_model(model, path)
    before = path.read_bytes()
    with monkeypatch.context() as patch:
        _fail_inside_torch_save(patch, error)
        with pytest.raises(type(error)):
            save_model(model, path)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["model.zip"]  # no temporary file left behind
    load_model(type(model), path, device="cpu")


def test_stock_sb3_save_is_not_atomic(tmp_path, monkeypatch):
    # why save_checkpoint exists: SB3's own save writes in place and a failure destroys the old checkpoint
    model = trained("ppo", steps=16)
    path = tmp_path / "model.zip"
    model.save(path)
    before = path.read_bytes()
    _fail_inside_torch_save(monkeypatch, OSError(28, "No space left on device"))
    with pytest.raises(OSError):
        model.save(path)
    assert path.read_bytes() != before


def test_save_keeps_sb3_suffix_rule_and_file_mode(tmp_path):
    model = trained("ppo", steps=16)
    save_checkpoint(model, tmp_path / "model")  # SB3 appends .zip to a name without a suffix
    assert (tmp_path / "model.zip").is_file() and not (tmp_path / "model").exists()
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "model.zip").stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's private 0600


def _damaged_copies(path) -> dict[str, bytes]:
    data = path.read_bytes()
    copies = {f"truncated to {fraction:.0%}": data[: int(len(data) * fraction)] for fraction in (0.0, 0.1, 0.5, 0.9)}
    copies["last byte cut"] = data[:-1]
    copies["not a zip"] = b"this is not a checkpoint\n" * 10
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            if info.file_size < 4:
                continue
            # the middle byte of the member's data (local header: 30 bytes + name + extra field)
            with open(path, "rb") as file:
                file.seek(info.header_offset + 26)
                name_len, extra_len = np.frombuffer(file.read(4), dtype="<u2")
            offset = info.header_offset + 30 + int(name_len) + int(extra_len) + info.compress_size // 2
            flipped = bytearray(data)
            flipped[offset] ^= 0xFF
            copies[f"byte flipped in {info.filename}"] = bytes(flipped)
    return copies


@pytest.mark.parametrize("name", needing(PersistenceMixin, ALGO_NAMES))
def test_truncated_or_corrupt_file_raises_a_clear_error(tmp_path, name):
    model = trained(name, steps=16)
    path = tmp_path / "model.zip"
    save_model(model, path)
    copies = _damaged_copies(path)
    assert sum(label.startswith("byte flipped") for label in copies) >= 3  # data, policy, optimizer(s)
    for label, content in copies.items():
        damaged = tmp_path / "damaged.zip"
        damaged.write_bytes(content)
        with pytest.raises(CorruptCheckpointError, match="truncated or corrupt") as info:
            load_model(type(model), damaged, device="cpu")
        assert str(damaged) in str(info.value), label
        assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("name", LATENT)
def test_damaged_replay_buffer_raises_corrupt_checkpoint_error_and_keeps_the_model_buffer(tmp_path, name):
    model = trained(name, steps=16)
    path = tmp_path / "replay_buffer.npz"
    model.save_replay_buffer(path)
    good = path.read_bytes()
    buffer = model.replay_buffer
    damaged = {"truncated": good[: len(good) // 2], "random bytes": np.random.default_rng(0).bytes(len(good))}
    for label, content in damaged.items():
        bad = tmp_path / "damaged.npz"
        bad.write_bytes(content)
        with pytest.raises(CorruptCheckpointError, match="truncated or corrupt") as info:
            model.load_replay_buffer(bad)
        assert str(bad) in str(info.value) and "Load a good copy" in str(info.value), label
        assert bad.read_bytes() == content, label  # a failed load writes nothing
        assert model.replay_buffer is buffer, label  # and the model keeps the buffer it had
    model.load_replay_buffer(path)
    assert path.read_bytes() == good and model.replay_buffer.size() == buffer.size()


@pytest.mark.parametrize("name", ALGO_NAMES)
def test_mismatched_spaces_raise_value_error_naming_both(tmp_path, name):
    model = trained(name, steps=16)
    save_model(model, tmp_path / "model.zip")
    saved_obs, saved_act = str(model.observation_space), str(model.action_space)
    for env_kwargs, saved in ((dict(frame_size=24), saved_obs), (dict(action_dim=3), saved_act)):
        env = make_tick_vec_env(**env_kwargs)
        other = env.observation_space if "frame_size" in env_kwargs else env.action_space
        with pytest.raises(ValueError) as info:
            load_model(type(model), tmp_path / "model.zip", env=env, device="cpu")
        assert saved in str(info.value) and str(other) in str(info.value)
        with pytest.raises(ValueError, match="do not match"):
            model.set_env(env)
        env.close()


# ----- bad input -----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", needing(InputCheckMixin, OURS))
def test_predict_rejects_every_bad_input_with_a_typed_error(name):
    model = make_model(name, make_tick_vec_env())
    cases = predict_bad_inputs(model)
    rejected, accepted, unclear = count_rejected(cases)  # rejected: a TypeError or ValueError naming the field
    assert accepted == [] and unclear == {}, f"{name} predict() let through {accepted}, failed unclearly on {unclear}"
    assert len(rejected) == len(cases) >= 13


#: what stock SB3 predict() accepts without an error (SB3 2.9.2): it casts them silently
SB3_PREDICT_GAPS = {
    "empty batch",
    "float frames in [0, 1]",
    "float frames in [0, 255]",
    "int64 frames",
    "uint16 frames",
}
#: ... and where it fails with an error that names no field: torch's distribution check on the NaN it produced,
#: numpy's transpose, an AttributeError inside maybe_transpose
SB3_PREDICT_UNCLEAR = {
    "NaN": "ValueError",
    "inf": "ValueError",
    "python list": "AttributeError",
    "extra dimension": "ValueError",  # numpy's "axes don't match array" from the transpose
}


@pytest.mark.parametrize("name", sorted(STOCK))
def test_stock_sb3_predict_gaps(name):
    model = make_model(name, make_tick_vec_env())
    rejected, accepted, unclear = count_rejected(predict_bad_inputs(model))
    assert set(accepted) == SB3_PREDICT_GAPS, accepted  # the README's list of what SB3 does not check
    assert {label: error.split(":")[0] for label, error in unclear.items()} == SB3_PREDICT_UNCLEAR, unclear


def test_input_check_mixin_closes_the_sb3_gaps():
    class CheckedPPO(InputCheckMixin, PPO):
        pass

    model = CheckedPPO("MlpPolicy", make_tick_vec_env(), n_steps=16, batch_size=16, policy_kwargs=dict(net_arch=[8]))
    rejected, accepted, unclear = count_rejected(predict_bad_inputs(model))
    assert accepted == [] and unclear == {} and len(rejected) == 13
    action, _ = model.predict(np.zeros((3, 16, 16), dtype=np.uint8))  # a good frame still works
    assert action.shape == (2,)


@pytest.mark.parametrize("case", sorted(learn_bad_inputs()))
@pytest.mark.parametrize("name", ALGO_NAMES)
def test_learn_rejects_bad_env_input_naming_env_and_step(name, case):
    model = make_model(name, make_tick_vec_env(**learn_bad_inputs()[case]))
    with pytest.raises((TypeError, ValueError)) as info:
        model.learn(32)
    message = str(info.value)
    field = "observation" if "observation" in case else case.split()[1]
    assert field in message and "TickEnv" in message and "step 4" in message, message
    assert model.num_timesteps == 8  # caught at the bad step (the 5th of each of the 2 envs), not later


# ----- NaN guards and large values -------------------------------------------------------------------------------------


class ValueRecorder(KVWriter):
    def __init__(self):
        self.values: dict[str, list[float]] = {}

    def write(self, key_values, key_excluded, step=0):
        for key, value in key_values.items():
            if isinstance(value, (int, float, np.floating)) and key.split("/")[0] in ("train", "world_model", "safety"):
                self.values.setdefault(key, []).append(float(value))

    def close(self):
        pass


@pytest.mark.parametrize("name", ALGO_NAMES)
def test_losses_stay_finite_with_rewards_and_costs_scaled_by_1e4(name):
    # the latent algorithms' cost head is a Bernoulli: their costs stay in {0, 1} (a scaled cost is refused below)
    cost_scale = 1.0 if name in LATENT else 1e4
    model = make_model(name, make_tick_vec_env(scale=1e4, cost_scale=cost_scale))
    recorder = ValueRecorder()
    model.set_logger(Logger(folder=None, output_formats=[recorder]))
    model.learn(128)
    losses = {key: values for key, values in recorder.values.items() if "loss" in key}
    assert losses, "no loss was logged"
    for key, values in recorder.values.items():
        assert np.isfinite(values).all(), (key, values)
    assert all(th.isfinite(t).all() for t in state_tensors(model).values())


@pytest.mark.parametrize("name", LATENT)
def test_latent_algorithms_refuse_costs_outside_0_1(name):
    model = make_model(name, make_tick_vec_env(cost_scale=1e4))
    with pytest.raises(ValueError, match=r"env \d returned info\['cost'\] = 10000.0 at timestep \d+"):
        model.learn(64)


# ----- determinism -----------------------------------------------------------------------------------------------------


class SumRecorder(BaseCallback):
    def __init__(self):
        super().__init__()
        self.action_sum = self.reward_sum = self.cost_sum = 0.0

    def _on_step(self) -> bool:
        actions = self.locals.get("clipped_actions", self.locals.get("actions"))
        self.action_sum += float(np.sum(actions, dtype=np.float64))
        self.reward_sum += float(np.sum(np.asarray(self.locals["rewards"], dtype=np.float32), dtype=np.float64))
        self.cost_sum += sum(float(info["cost"]) for info in self.locals["infos"])
        return True


def _run(name: str, vec_env_cls, seed: int = 3):
    kwargs = dict(start_method="fork") if vec_env_cls is SubprocVecEnv else {}
    env = vec_env_cls([tick_env_fn(rank) for rank in range(2)], **kwargs)
    model = make_model(name, env, seed=seed)
    recorder = SumRecorder()
    model.learn(64, callback=recorder)
    env.close()
    return (recorder.action_sum, recorder.reward_sum, recorder.cost_sum), model


@pytest.mark.parametrize("name", ALGO_NAMES)
def test_deterministic_with_dummy_and_subproc_vec_env(name):
    sums = {}
    for vec_env_cls in (DummyVecEnv, SubprocVecEnv):
        first, model_a = _run(name, vec_env_cls)
        second, model_b = _run(name, vec_env_cls)
        assert first == second, vec_env_cls.__name__  # exactly equal, not approximately
        assert max_abs_delta(model_a, model_b) == 0.0
        sums[vec_env_cls] = first
    assert sums[DummyVecEnv] == sums[SubprocVecEnv]
    other_seed, _ = _run(name, DummyVecEnv, seed=4)
    assert other_seed != sums[DummyVecEnv]  # the sums do depend on the seed


# ----- exact resume ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", needing(PersistenceMixin, ALGO_NAMES))
def test_exact_resume(tmp_path, name):
    assert resume_delta(name, str(tmp_path)) == 0.0


@pytest.mark.parametrize("vec_env_cls", [SubprocVecEnv, GuardedSubprocVecEnv])
def test_exact_resume_with_subproc_vec_env(tmp_path, vec_env_cls):
    # the env RNG states are read and written through the worker pipes
    assert resume_delta("latent_swppo", str(tmp_path), vec_env_cls=vec_env_cls) == 0.0
    assert resume_delta("latent_swppo", str(tmp_path), drop="rng_env", vec_env_cls=vec_env_cls) > 0.0


def test_replay_buffer_save_is_atomic(tmp_path, monkeypatch):
    model = trained("latent_swppo", steps=32)
    path = tmp_path / "replay.npz"
    model.save_replay_buffer(path)
    before = path.read_bytes()

    def failing_savez(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", failing_savez)
    with pytest.raises(OSError):
        model.save_replay_buffer(path)
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["replay.npz"]


@pytest.mark.parametrize("piece", RESUME_PIECES)
@pytest.mark.parametrize("name", ALGO_NAMES)
def test_dropping_one_piece_of_the_checkpoint_is_detected(tmp_path, name, piece):
    if piece == "replay_buffer" and not has_replay_buffer(make_model(name, make_tick_vec_env())):
        pytest.skip(f"{name} has no replay buffer")
    assert resume_delta(name, str(tmp_path), drop=piece) > 0.0


# ----- faults --------------------------------------------------------------------------------------------------------


def _gone(pid: int, timeout: float = 60.0) -> bool:  # generous: the machines are shared
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as stat:
                if stat.read().split(")")[-1].split()[0] == "Z":
                    return True  # a zombie has exited (its parent, the forkserver, reaps it)
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("start_method", ["forkserver", "fork"])
def test_env_error_in_subproc_names_the_env_and_the_exception(start_method):
    env = GuardedSubprocVecEnv(
        [tick_env_fn(0), tick_env_fn(1, raise_at=3)], start_method=start_method  # env 1 raises at its step 3
    )
    pids = [process.pid for process in env.processes]
    env.reset()
    actions = np.zeros((2, 2), dtype=np.float32)
    env.step(actions)
    env.step(actions)
    with pytest.raises(EnvWorkerError, match=r"env 1 .*RuntimeError: TickEnv failure injected at step 3") as info:
        env.step(actions)
    assert info.value.env_index == 1 and "Traceback" in str(info.value)
    env.close()
    assert all(_gone(pid) for pid in pids)


def test_learn_with_a_failing_subproc_env_names_the_env():
    env = GuardedSubprocVecEnv([tick_env_fn(0, raise_at=5), tick_env_fn(1)], start_method="fork")
    model = make_model("latent_swppo", env)
    with pytest.raises(EnvWorkerError, match="env 0 .*TickEnv failure injected at step 5"):
        model.learn(64)
    pids = [process.pid for process in env.processes]
    env.close()
    assert all(_gone(pid) for pid in pids)


@pytest.mark.parametrize("vec_env_cls", [SubprocVecEnv, GuardedSubprocVecEnv])
def test_close_after_learn_leaves_no_child_processes(vec_env_cls):
    env = vec_env_cls([tick_env_fn(rank) for rank in range(2)], start_method="fork")
    model = make_model("ppo", env)
    model.learn(32)
    pids = [process.pid for process in env.processes]
    env.close()
    assert all(_gone(pid) for pid in pids)
    assert all(not process.is_alive() for process in env.processes)


# A non-interactive shell starts background children with SIGINT ignored, and Python then installs no
# KeyboardInterrupt handler: the child restores it (SIG_DFL would kill it without a KeyboardInterrupt).
_CTRL_C_SCRIPT = textwrap.dedent("""
    import signal
    import sys
    import torch as th
    from stable_baselines3.common.callbacks import CheckpointCallback
    from reliability_envs import make_model, make_tick_vec_env

    signal.signal(signal.SIGINT, signal.default_int_handler)
    th.set_num_threads(1)
    model = make_model(sys.argv[1], make_tick_vec_env())
    print("learning", flush=True)
    model.learn(10**7, callback=CheckpointCallback(save_freq=8, save_path=sys.argv[2], name_prefix="ckpt"))
    """)


@pytest.mark.parametrize("name", ["latent_swppo"])
def test_ctrl_c_during_learn_leaves_a_loadable_checkpoint(tmp_path, name):
    checkpoints = tmp_path / "checkpoints"
    tests_dir = os.path.dirname(__file__)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([tests_dir, os.environ.get("PYTHONPATH", "")])}
    process = subprocess.Popen(
        [sys.executable, "-c", _CTRL_C_SCRIPT, name, str(checkpoints)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # generous limits: in a full-suite run on a loaded 2-core machine the 60 s used before once ran out
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and len(list(checkpoints.glob("ckpt_*.zip"))) < 3:
            assert process.poll() is None, process.communicate()
            time.sleep(0.05)
        process.send_signal(signal.SIGINT)  # Ctrl-C, while it is saving every 8 steps
        _, stderr = process.communicate(timeout=240)
    finally:
        process.kill()
    assert "KeyboardInterrupt" in stderr, stderr
    zips = sorted(checkpoints.glob("ckpt_*.zip"), key=lambda p: int(p.stem.split("_")[1]))
    assert len(zips) >= 3
    assert not [p for p in checkpoints.iterdir() if p.suffix == ".tmp"]  # no half-written temporary file left
    loaded = load_model(ALGORITHMS[name], zips[-1], env=make_tick_vec_env(), device="cpu")
    loaded.learn(16, reset_num_timesteps=False)


# ----- memory ------------------------------------------------------------------------------------------------------------


def _rss_after(action) -> int:
    action()
    gc.collect()
    return rss_bytes()


@pytest.mark.parametrize("name", ["latent_swppo", "sac"])
def test_rss_flat_once_the_replay_buffer_is_full(name):
    model = make_model(name, make_tick_vec_env(), buffer_size=256)
    model.learn(512)  # the buffer (128 rows per env for the latent models, 256 for SAC) is full
    assert model.replay_buffer.full if name == "sac" else model.replay_buffer.full.all()
    model.learn(256, reset_num_timesteps=False)  # warm-up: allocator caches, logger keys
    start = _rss_after(lambda: None)
    end = _rss_after(lambda: model.learn(768, reset_num_timesteps=False))
    assert end < 1.05 * start, (start, end)


def test_rss_flat_over_create_learn_close_cycles():
    def cycle():
        for name in ("latent_swppo", "ppo"):
            env = make_tick_vec_env()
            model = make_model(name, env)
            model.learn(32)
            env.close()
            del model, env

    for _ in range(2):  # warm-up: imports, allocator caches
        cycle()
    start = _rss_after(lambda: None)
    for _ in range(10):
        cycle()
    end = _rss_after(lambda: None)
    assert end < 1.05 * start, (start, end)


def test_cost_monitor_reward_guard_names_env_and_step():
    env = CostMonitor(TickEnv(nan_at=3))
    env.reset()
    env.step(np.zeros(2, np.float32))
    env.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match=r"CostMonitor\(TickEnv\), step 2 of the episode .*reward is nan"):
        env.step(np.zeros(2, np.float32))
