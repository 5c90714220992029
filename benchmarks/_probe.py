"""What the probes of a trained latent agent share (open_loop_endings, throttle_value, imagined_speed,
open_loop_speed, barrier_pull): loading the model, the env it drives, and writing the Markdown result.

Not a benchmark itself: the scripts beside it import it (``python benchmarks/<probe>.py`` puts this folder on the
path).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.algorithms import RECURRENT_ALGORITHMS, get_algorithm


def load_latent_model(algo: str, path: str, needs: str = "a world model to imagine with"):
    """The saved model of a latent algorithm, on the CPU; a clear exit for any other ``--algo``."""
    if algo not in RECURRENT_ALGORITHMS:
        raise SystemExit(f"--algo must be one of {sorted(RECURRENT_ALGORITHMS)} ({needs}), got {algo!r}")
    return get_algorithm(algo).load(path, device="cpu")


def make_matching_env(model, env_id: str, config: dict[str, Any], hint: str) -> gym.Env:
    """``gym.make(env_id, config=config)``, refused (and closed) unless its frames have the model's shape.

    The order of the axes is left free: the policy transposes channel-last frames itself.

    :param hint: what to pass to get the right shape (for example the flags the model was trained with)
    """
    env = gym.make(env_id, **({"config": config} if config else {}))
    wanted, got = model.observation_space.shape, env.observation_space.shape
    if sorted(wanted) != sorted(got):
        env.close()
        raise SystemExit(f"the model observes {wanted}, {env_id} with {config} gives {got}: {hint}")
    return env


def write_result(lines: list[str], out: str) -> str:
    """Print the Markdown result and write it to ``out`` ('' : print only); the text is returned."""
    text = "\n".join(lines) + "\n"
    print(text)
    if out:
        with open(out, "w") as file:
            file.write(text)
        print(f"wrote {out}")
    return text
