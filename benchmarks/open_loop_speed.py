"""Does the world model's prior keep the ego's speed and its cost? Open-loop prediction on a run's own replay buffer.

``benchmarks/imagined_speed.py`` found that a LaneKeep world model loses the ego's speeding in its first prior step,
so its imagination rates the cost of speeding too low. This script separates the world model from the policy that
collected its data: it trains fresh world models (each ``--variants`` entry: JSON overrides of the saved model's
world-model config, plus an optional ``"updates"`` count) on the first rows of a checkpoint's replay buffer, the same
batch and chunk sizes as the run, and scores each on the last ``--held-out`` rows (the newest policy's driving),
which no variant trained on.

Scoring: the posterior filters the held-out rows (state means); from every row ``t`` the prior steps ``k = 1 ..
--horizon`` ahead with the *recorded* actions, and the decoded speed plane (the last channel, the env key
``bev_speed_channel``) and the cost head at ``t + k`` are compared with the real frame and cost label there. So an
error at ``k >= 1`` is the prior's alone. The saved model itself is scored on the same rows as a reference; it
trained on them.

    python benchmarks/open_loop_speed.py --model <checkpoint>/model.zip --variants '{}' '{"updates": 3280}'
"""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _probe import load_latent_model, write_result  # noqa: E402  (the helper beside this script)

from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer
from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.latent.world_model import LatentWorldModel, roc_auc
from sb3_latent_safe.envs.safe_driving import SPEED_LEVEL_AT_LIMIT


@dataclass
class Args:
    model: str
    """a saved LatentSWPPO or LatentPPO checkpoint trained with bev_speed_channel (.zip)"""
    algo: str = "latent_swppo"
    """its algorithm: latent_swppo or latent_ppo"""
    replay: str = ""
    """its replay buffer (.npz); '' reads replay_buffer.npz beside --model"""
    variants: list[str] = field(default_factory=lambda: ["{}"])
    """JSON objects: world-model config overrides, and "updates": a count or a list of counts to score one training at"""
    updates: int = 0
    """updates of a variant that names none; 0 takes the run's own count of world-model updates"""
    held_out: int = 1000
    """newest buffer rows kept out of training and scored"""
    horizon: int = 15
    """prior steps ahead"""
    speeding_margin: float = 0.5
    """speeding: above the limit by more than this [m/s] at a 12 m/s limit, as the traffic_violation cost"""
    seed: int = 0
    """seed of each variant's initial weights and batch sampling"""
    out: str = ""
    """Markdown result to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


#: variant keys that set the training schedule, not the world model's config
SCHEDULE_KEYS = ("updates", "growing", "collect_interval", "recent_fraction", "recent_rows")


def _split(buffer: SequenceReplayBuffer, held_out: int) -> tuple[int, int]:
    """The held-out row range ``[start, end)`` of a single-env buffer: its newest rows."""
    if buffer.n_envs != 1 or buffer.full[0]:
        raise SystemExit("open_loop_speed reads single-env buffers that have not wrapped around")
    end = int(buffer.pos[0])
    start = end - int(held_out)
    if start < 100:
        raise SystemExit(f"the buffer holds {end} rows: too few to hold out {held_out} and train on the rest")
    return start, end


def _sample(
    buffer: SequenceReplayBuffer, high: int, n_chunks: int, length: int, recent_fraction: float, recent_rows: int
) -> SequenceBatch:
    """
    ``n_chunks`` chunks from rows ``[0, high)``: uniformly (as ``SequenceReplayBuffer.sample`` draws them, the same
    random numbers), except a ``recent_fraction`` share drawn from the newest ``recent_rows`` rows.
    """
    n_recent = int(round(n_chunks * recent_fraction))
    starts = np.random.randint(0, high - length + 1, size=n_chunks - n_recent)
    if n_recent:
        low = max(0, min(high - recent_rows, high - length))
        starts = np.concatenate([starts, np.random.randint(low, high - length + 1, size=n_recent)])
    rows = starts[:, None] + np.arange(length)

    def take(array: np.ndarray) -> th.Tensor:
        return th.from_numpy(array[rows, 0])

    return SequenceBatch(
        take(buffer.observations),
        take(buffer.actions),
        take(buffer.rewards),
        take(buffer.costs),
        take(buffer.is_first),
        take(buffer.is_terminal),
    )


def _growing_rows(buffer: SequenceReplayBuffer, start: int, seed_rows: int, n_steps: int) -> np.ndarray:
    """
    The rows the run's buffer held at each of its training iterations before row ``start``: the first when it held
    ``seed_rows`` rows (the end of the seed phase), then one every ``n_steps`` env steps.
    """
    transitions = np.cumsum(~buffer.is_first[:start, 0])  # env steps held after each row
    env_steps = np.arange(int(transitions[seed_rows - 1]), int(transitions[-1]) + 1, n_steps)
    return np.searchsorted(transitions, env_steps, side="left") + 1


def score(
    world_model: LatentWorldModel, buffer: SequenceReplayBuffer, start: int, end: int, horizon: int, margin: float
) -> dict[int, dict[str, float]]:
    """Open-loop speed and cost along the recorded actions of rows ``[start, end)`` (see the module docstring)."""
    rows = slice(start, end)
    obs = th.from_numpy(buffer.observations[rows, 0])
    actions = th.from_numpy(buffer.actions[rows, 0])
    costs = buffer.costs[rows, 0]
    is_first = buffer.is_first[rows, 0].copy()
    is_first[0] = True  # the filter starts here with no history
    real_speed = obs[:, -1].float().mean((1, 2)).numpy() / SPEED_LEVEL_AT_LIMIT
    world_model.eval()
    with th.no_grad():
        embed = world_model.encode(obs)[None]
        post, _ = world_model.rssm.observe(embed, actions[None], th.from_numpy(is_first)[None], sample=False)
        state = post.map(lambda x: x[0])
        n = end - start
        # start rows whose next `horizon` rows stay in the episode
        valid = np.array([t for t in range(n - horizon) if not is_first[t + 1 : t + horizon + 1].any()], dtype=int)
        state = state.map(lambda x: x[valid])
        speeding = 1.0 + margin / 12.0
        result = {}
        for k in range(horizon + 1):
            if k:
                state = world_model.rssm.img_step(state, actions[valid + k], sample=False)
            feat = world_model.features(state)
            plane = th.sigmoid(world_model.decode(feat)[:, -1]).mean((1, 2)).numpy() * 255.0 / SPEED_LEVEL_AT_LIMIT
            p_cost = world_model.cost_probability(feat).numpy()
            real, cost = real_speed[valid + k], costs[valid + k] > 0.5
            fast = real > speeding
            result[k] = {
                "real": float(real.mean()),
                "imagined": float(plane.mean()),
                "mae": float(np.abs(plane - real).mean()),
                "real_fast": float(real[fast].mean()) if fast.any() else float("nan"),
                "imagined_fast": float(plane[fast].mean()) if fast.any() else float("nan"),
                "share_fast": float(fast.mean()),
                "p_cost_on_cost": float(p_cost[cost].mean()) if cost.any() else float("nan"),
                "p_cost_on_safe": float(p_cost[~cost].mean()) if (~cost).any() else float("nan"),
                "cost_auc": roc_auc(p_cost, cost),
                "cost_rate": float(cost.mean()),
            }
    return result


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    variants: list[dict[str, Any]] = []
    for text in args.variants:
        try:
            variant = json.loads(text)
        except json.JSONDecodeError as error:
            raise SystemExit(f"--variants entry {text!r} is not JSON: {error}") from error
        if not isinstance(variant, dict):
            raise SystemExit(f"--variants entry {text!r} must be a JSON object")
        variants.append(variant)
    model = load_latent_model(args.algo, args.model, needs="a world model to retrain")
    saved = model.policy.world_model
    replay = args.replay or os.path.join(os.path.dirname(args.model), "replay_buffer.npz")
    buffer = SequenceReplayBuffer.load(replay, device="cpu")
    if buffer.obs_shape != saved.obs_shape:
        raise SystemExit(f"the buffer holds frames {buffer.obs_shape}, the model's world model {saved.obs_shape}")
    start, end = _split(buffer, args.held_out)
    default_updates = args.updates or int(model._n_world_model_updates)
    batch, chunk = int(model.sequence_batch_size), int(model.chunk_length)
    th.set_num_threads(1)
    margin = args.speeding_margin

    ks = sorted(k for k in {0, 1, 5, args.horizon} if k <= args.horizon)

    def rows(name: str, n_updates: int, seconds: float, table: dict[int, dict[str, float]]) -> list[str]:
        return [
            f"| {name} | {n_updates or '-'} | {seconds:.0f} | {k} | {r['real']:.3f} | {r['imagined']:.3f} | "
            f"{r['mae']:.3f} | {r['real_fast']:.3f} | {r['imagined_fast']:.3f} | {r['share_fast']:.2f} | "
            f"{r['p_cost_on_cost']:.3f} | {r['p_cost_on_safe']:.3f} | {r['cost_auc']:.3f} |"
            for k, r in ((k, table[k]) for k in ks)
        ]

    table_rows = rows("saved model (trained on these rows)", 0, 0.0, score(saved, buffer, start, end, args.horizon, margin))
    print(f"held-out rows {start}-{end}, training rows 0-{start}, B={batch}, L={chunk}", flush=True)
    print("\n".join(table_rows), flush=True)
    for variant in variants:
        overrides = {key: value for key, value in variant.items() if key not in SCHEDULE_KEYS}
        th.manual_seed(args.seed)
        np.random.seed(args.seed)
        world_model = LatentWorldModel(saved.observation_space, saved.action_space, saved.config, device="cpu", **overrides)
        optimizer = world_model.make_optimizer()
        name = json.dumps(variant) if variant else "the run's config"
        recent = (float(variant.get("recent_fraction", 0.0)), int(variant.get("recent_rows", model.n_steps)))
        if variant.get("growing"):  # the run's own schedule: C updates after every n_steps env steps
            interval = int(variant.get("collect_interval", model.collect_interval))
            visible = _growing_rows(buffer, start, int(model.seed_steps), int(model.n_steps))
            plan = [(len(visible) * interval, list(np.repeat(visible, interval)))]
        else:
            counts = variant.get("updates", default_updates)
            counts = sorted(int(c) for c in (counts if isinstance(counts, list) else [counts]))
            plan = [(count, [start] * (count - before)) for count, before in zip(counts, [0, *counts[:-1]], strict=True)]
        seconds = 0.0
        for count, highs in plan:  # one training, scored after every stage
            began = time.perf_counter()
            for high in highs:
                metrics, _ = world_model.update(_sample(buffer, int(high), batch, chunk, *recent), optimizer)
            seconds += time.perf_counter() - began
            print(f"  {name}: update {count}, kl {metrics['kl']:.2f}, recon {metrics['recon_loss']:.1f}", flush=True)
            new_rows = rows(name, count, seconds, score(world_model, buffer, start, end, args.horizon, margin))
            print("\n".join(new_rows), flush=True)
            table_rows += new_rows

    command = "python benchmarks/open_loop_speed.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    lines = [
        f"# Open-loop speed and cost of the prior: {args.model}",
        "",
        f"Command: `{command}`",
        "",
        f"Replay `{replay}`: trained on rows 0-{start}, scored on rows {start}-{end} (the newest). Speed in units of "
        f"the lane's limit, from the speed plane (real) and its decoded mean (imagined), k prior steps ahead along "
        f"the recorded actions; 'fast': rows whose real speed at t + k exceeds {1 + margin / 12:.3f} x "
        f"the limit. P(cost) is the cost head's calibrated probability on rows whose real cost at t + k is 1 / 0. "
        f"Each fresh world model starts from seed {args.seed}; 's' is its training time in seconds (this machine, "
        f"shared with other runs).",
        "",
        "| world model | updates | s | k | real speed | imagined | MAE | fast: real | fast: imagined | share fast "
        "| P(cost) on cost | on safe | cost AUC |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        *table_rows,
    ]
    write_result(lines, args.out)


if __name__ == "__main__":
    main()
