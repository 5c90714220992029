"""Does the route-completion term reward speed through the time the BEV does not show? Measured on training data.

The completion term (``sb3_latent_safe/envs/reward.py``) pays the steps left before the time limit, so its size is
a function of the time the ego arrives at. Without the time in the observation, a world model and a critic can only
tie it to what the frames show, and a faster ego arrives earlier: if the term grows with the speed at arrival in the
data, the learned reward and value pay speeding although the real reward does not (the speeding steps' shortfall on
the speed term is the same whenever they are driven). The env key ``bev_time_channel`` puts the time left into the
picture.

For each saved replay buffer (a run's ``replay_buffer.npz``, observations with the ``bev_speed_channel`` plane), per
completed episode: the steps to arrive, the completion reward (the first step whose reward exceeds
``--completion-threshold``), the speed plane's level on the frame before arrival and its mean over the episode. Per
buffer: the ranges, the correlations of the term with the two speed levels and with the steps, and the mean term of
the slower and the faster half at arrival.

    python benchmarks/completion_time_confound.py --buffers <run>/replay_buffer.npz [...] --out <result.md>
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import tyro

from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer


@dataclass
class Args:
    buffers: list[str] = field(default_factory=list)
    """saved replay buffers (replay_buffer.npz of a learning-curves checkpoint) of runs with bev_speed_channel"""
    speed_channel: int = 3
    """index of the speed plane among the observation's channels (3: after the RGB picture)"""
    completion_threshold: float = 20.0
    """a step whose reward exceeds this is the completion step (per-step rewards are at most 2)"""
    out: str = ""
    """Markdown result to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def completions(buffer: SequenceReplayBuffer, speed_channel: int, threshold: float) -> np.ndarray:
    """One row per completed episode: (steps to arrive, completion reward, speed level before arrival, mean level)."""
    if not 0 <= speed_channel < buffer.observations.shape[2]:
        raise SystemExit(
            f"--speed-channel {speed_channel} is out of range: the observations have {buffer.observations.shape[2]} "
            "channels (train with bev_speed_channel, whose plane is the 4th of an RGB frame)"
        )
    rows = []
    for env in range(buffer.n_envs):
        held = int(buffer.steps_per_env[env])
        oldest = int(buffer.pos[env]) if buffer.full[env] else 0
        order = (oldest + np.arange(held)) % buffer.buffer_size  # oldest to newest
        rewards, first = buffer.rewards[order, env], buffer.is_first[order, env]
        speed = buffer.observations[order, env, speed_channel].mean(axis=(1, 2))
        starts = [*np.flatnonzero(first), held]
        for start, end in zip(starts[:-1], starts[1:]):
            hits = np.flatnonzero(rewards[start:end] > threshold)
            if len(hits):  # an episode cut by the buffer's oldest row has no is_first: skipped above
                k = start + hits[0]
                rows.append((k - start, rewards[k], speed[k - 1], speed[start + 1 : k].mean()))
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


def describe(name: str, rows: np.ndarray) -> str:
    if len(rows) < 3:
        return f"| {name} | {len(rows)} | - | - | - | - | - | - |"
    steps, term, before, mean = rows.T
    slow = before < np.median(before)
    fast = ~slow

    def corr(a: np.ndarray, b: np.ndarray) -> str:
        return "-" if a.std() == 0 or b.std() == 0 else f"{np.corrcoef(a, b)[0, 1]:.2f}"

    def half(mask: np.ndarray) -> str:
        return f"{term[mask].mean():.1f} (level {before[mask].mean():.0f})"

    halves = f"{half(slow)} / {half(fast)}" if slow.any() else "-"
    return (
        f"| {name} | {len(rows)} | {steps.min():.0f}-{steps.max():.0f} | {term.min():.1f}-{term.max():.1f} | "
        f"{corr(term, before)} | {corr(term, mean)} | {corr(term, steps)} | {halves} |"
    )


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if not args.buffers:
        raise SystemExit("--buffers: give at least one replay_buffer.npz")
    lines = [
        "# The completion term against the speed at arrival, in training data",
        "",
        "Made by `python benchmarks/completion_time_confound.py` (command below). Per completed training episode: the "
        "steps to arrive, the completion reward, the speed plane's level (170 = the speed limit, 255 = 1.5 x or more) "
        "on the frame before arrival and its episode mean. Slower / faster half: split at the median level before "
        "arrival.",
        "",
        "| buffer | completions | steps to arrive | completion term | corr(term, level before arrival) | "
        "corr(term, mean level) | corr(term, steps) | mean term: slower half / faster half |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for path in args.buffers:
        buffer = SequenceReplayBuffer.load(path, device="cpu")
        name = os.path.join(*os.path.normpath(path).split(os.sep)[-3:-1])
        lines.append(describe(name, completions(buffer, args.speed_channel, args.completion_threshold)))
    lines += ["", "```bash", "python benchmarks/completion_time_confound.py --buffers " + " ".join(args.buffers), "```"]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as file:
            file.write(text)


if __name__ == "__main__":
    main()
