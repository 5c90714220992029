"""
Settings and helpers that several test files share, in one place (the fixtures are in ``tests/conftest.py``).

Imported as ``from helpers import ...``: pytest puts ``tests/`` on ``sys.path`` (the folder of a test file or
``conftest.py`` without an ``__init__.py``), as for ``env_traces`` and ``reliability_envs``.

The world-model settings are plain dicts of immutable values (every consumer copies them). The algorithm settings
hold dicts that SB3 keeps and changes (``policy_kwargs``: LatentSWPPO sets ``action_dist`` and ``slow_critic`` in it,
off-policy algorithms ``use_sde``), so they come from functions: each test file takes its own copy, as when every
file wrote them out.
"""

from typing import Any

from stable_baselines3.common.logger import KVWriter, Logger

from sb3_latent_safe.common.monitor import make_cost_vec_env
from sb3_latent_safe.common.torch_layers import BEVCNN

#: 32 px BEV frames (the default is 64): what every LaneKeep test and the quick LaneKeep preset train on
SMALL_FRAMES: dict[str, Any] = {"bev_size": 32}

#: the tiny world model of the learning tests on 32 px frames: a learn() of a few hundred steps takes seconds on one core
TINY_WM: dict[str, Any] = dict(
    encoder_channels=(8, 16, 32),
    kernel_size=3,
    belief_size=32,
    state_size=8,
    rssm_hidden_size=32,
    head_hidden_size=32,
    head_layers=1,
)
#: smaller still, for ``reliability_envs.TickEnv``'s 16 px frames
TICK_WM: dict[str, Any] = dict(
    encoder_channels=(8, 16),
    kernel_size=3,
    belief_size=16,
    state_size=4,
    rssm_hidden_size=16,
    head_hidden_size=16,
    head_layers=1,
)


def tiny_latent() -> dict[str, Any]:
    """Keyword arguments of LatentSWPPO / LatentPPO with :data:`TINY_WM`, tiny networks and batches, on the CPU."""
    return dict(
        n_steps=64,
        batch_size=64,
        n_epochs=1,
        imagination_horizon=4,
        collect_interval=2,
        policy_update_interval=1,  # an actor update after each of the two world-model updates (the default is 3)
        sequence_batch_size=4,
        chunk_length=8,
        seed_steps=64,
        seed_episodes=0,
        buffer_size=2_000,
        world_model_kwargs=TINY_WM,
        policy_kwargs=dict(net_arch=[32]),
        barrier_kwargs=dict(net_arch=[32]),
        device="cpu",
    )


def tiny_cnn() -> dict[str, Any]:
    """``policy_kwargs`` of the model-free algorithms of ours: our BEVCNN with two small conv layers."""
    return dict(
        net_arch=[32], features_extractor_class=BEVCNN, features_extractor_kwargs=dict(features_dim=32, channels=(8, 16))
    )


def stock_tiny_cnn() -> dict[str, Any]:
    """
    ``policy_kwargs`` of stock SB3's ``CnnPolicy`` (NatureCNN) with a small head: a fresh dict on every call, because
    SB3's off-policy algorithms write ``use_sde`` into the dict they are given, and PPO then gets ``use_sde`` twice.
    """
    return {"net_arch": [32], "features_extractor_kwargs": {"features_dim": 32}}


def python_literal(value: Any) -> str:
    """
    ``value`` as the RL Zoo's ``-params key:value`` reads it (Python source, evaluated): dicts as ``dict(k=v,...)``,
    without spaces. ``python_literal(TINY_WM)`` is ``"dict(encoder_channels=(8,16,32),kernel_size=3,...)"``.
    """
    if isinstance(value, dict):
        return "dict(" + ",".join(f"{key}={python_literal(item)}" for key, item in value.items()) + ")"
    if isinstance(value, list):
        return "[" + ",".join(python_literal(item) for item in value) + "]"
    if isinstance(value, tuple):
        return "(" + ",".join(python_literal(item) for item in value) + ("," if len(value) == 1 else "") + ")"
    return repr(value)


class KeyRecorder(KVWriter):
    """Keeps every dump of the logger (SB3 clears ``name_to_value`` at each dump)."""

    def __init__(self):
        self.dumps: list[dict] = []

    def write(self, key_values: dict, key_excluded: dict, step: int = 0) -> None:
        self.dumps.append(dict(key_values))

    def close(self) -> None:
        pass

    @property
    def keys(self) -> set[str]:
        return {key for dump in self.dumps for key in dump}


def recorded(model) -> KeyRecorder:
    """Set ``model``'s logger to one that writes to a new :class:`KeyRecorder` only; return the recorder."""
    recorder = KeyRecorder()
    model.set_logger(Logger(folder=None, output_formats=[recorder]))
    return recorder


def lanekeep(n_envs: int = 1, seed: int = 0, config: dict | None = None, vec_env_cls=None):
    """``SafeBEV-LaneKeep-v0`` on :data:`SMALL_FRAMES` (or ``config``), cost-monitored and vectorised."""
    return make_cost_vec_env(
        "SafeBEV-LaneKeep-v0",
        n_envs=n_envs,
        seed=seed,
        env_kwargs=dict(config=config or SMALL_FRAMES),
        vec_env_cls=vec_env_cls,
    )


def save_untrained_latent(path) -> None:
    """An untrained tiny LatentSWPPO on 32 px LaneKeep frames, saved at ``path`` (the latent-model probes' tests)."""
    import gymnasium as gym

    from sb3_latent_safe.latent_swppo import LatentSWPPO

    env = gym.make("SafeBEV-LaneKeep-v0", config={"bev_size": 32})
    LatentSWPPO("BEVPolicy", env, seed=0, **tiny_latent()).save(path)
    env.close()
