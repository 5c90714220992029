"""Does imagination see the episode's end coming? The prior's continuation and cost before each real failure.

A LatentSWPPO or LatentPPO model drives ``--episodes`` episodes of one scenario with its own policy (sampled, as in
training, unless ``--deterministic``), under the env config it trained with (``--env-config``, for example the
training envs' ``start_speed_range``). For every episode that ends in a failure (collision, off route, red light,
stalled), the script asks what the actor's imagination would have made of the last ``k`` steps: from the posterior
state ``k`` steps before the end, the prior (state means) steps along the actions really taken, and at the final
frame it reads

- P(ended): ``1 - prod cont_j`` over the ``k`` imagined arrivals, the weight the imagined returns lose there, and
- P(cost) of the cost head, what the barrier and the Lagrangian price.

``k = 0`` is the posterior (the filter has seen the final frame): what the heads learned. ``k >= 1`` is what
imagination (horizon 15 from every posterior state) sees. The same P(ended) over ``k``-step windows that end on a
non-final frame is the false-alarm level. A prior that misses the ending lets the actor try the manoeuvre for free.
The probe steps the prior's means (imagination samples), and the final frame is filtered with the posterior mean.

    python benchmarks/open_loop_endings.py --model <checkpoint>/model.zip --env-id SafeBEV-Highway-v0 \\
        --bev-size 64 --speed-channel --env-config '{"start_speed_range": [0.3, 1.3]}'
"""

from __future__ import annotations

import json
import os
import sys
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _probe import load_latent_model, make_matching_env, write_result  # noqa: E402  (the helper beside this script)

SUCCESS = ("route_completed", None)  # None: the time limit (truncation)


@dataclass
class Args:
    model: str
    """a saved LatentSWPPO or LatentPPO (.zip)"""
    algo: str = "latent_swppo"
    """its algorithm: latent_swppo or latent_ppo"""
    env_id: str = "SafeBEV-Highway-v0"
    """the scenario it drives"""
    bev_size: int | None = None
    """the frame size it was trained on (None: the env's default)"""
    speed_channel: bool = False
    """the env's bev_speed_channel key, as the model was trained"""
    env_config: str = "{}"
    """JSON: further env config keys (the training envs' own, for example start_speed_range)"""
    episodes: int = 40
    """episodes driven, reset seeds seed .. seed + episodes - 1"""
    max_steps: int = 60
    """steps per episode at most (an episode still running then counts as no ending)"""
    ks: list[int] = field(default_factory=lambda: [0, 1, 3, 5])
    """steps before the end the prior starts from (0: the posterior)"""
    deterministic: bool = False
    """drive the policy's location instead of sampling"""
    seed: int = 0
    """first reset seed"""
    out: str = ""
    """Markdown result to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


@dataclass
class Episode:
    beliefs: np.ndarray  # (n + 1, B): posterior after frames o_0 .. o_n
    stochs: np.ndarray  # (n + 1, S)
    actions: np.ndarray  # (n, A): a_0 .. a_{n-1}
    reason: str | None  # termination reason of the last step (None: time limit or max_steps)


def drive(model, env: gym.Env, seed: int, args: Args) -> Episode:
    obs, _ = env.reset(seed=seed)
    state, start = None, np.ones(1, dtype=bool)
    beliefs, stochs, actions = [], [], []
    reason, done = None, False
    for _ in range(args.max_steps):
        action, state = model.predict(obs[None], state=state, episode_start=start, deterministic=args.deterministic)
        beliefs.append(state[0][0]), stochs.append(state[1][0]), actions.append(action[0])
        start = np.zeros(1, dtype=bool)
        obs, _, terminated, truncated, info = env.step(action[0])
        if terminated or truncated:
            reason, done = info.get("termination_reason") if terminated else None, True
            break
    if done:  # filter the final frame too: the posterior there is the k = 0 row
        _, state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
        beliefs.append(state[0][0]), stochs.append(state[1][0])
    else:
        actions = actions[:-1]  # no final frame filtered: the episode has n = len(beliefs) - 1 scored steps
    return Episode(np.array(beliefs), np.array(stochs), np.array(actions), reason)


@th.no_grad()
def open_loop(model, episode: Episode, k: int, end: int) -> tuple[float, float]:
    """P(ended) and P(cost) at frame ``end`` from the posterior ``k`` frames before it, along the real actions."""
    policy, world_model = model.policy, model.policy.world_model
    features = np.concatenate([episode.beliefs[end - k], episode.stochs[end - k]])[None]
    state = policy.latent_state(th.as_tensor(features))
    alive = 1.0
    if k == 0:
        f = world_model.features(state)
        alive = float(world_model.continuation_probability(f))
    for j in range(end - k, end):
        state = world_model.rssm.img_step(state, th.as_tensor(episode.actions[j][None]), sample=False)
        f = world_model.features(state)
        alive *= float(world_model.continuation_probability(f))
    return 1.0 - alive, float(world_model.cost_probability(f))


def score(model, episodes: list[Episode], ks: list[int]) -> list[dict[str, Any]]:
    rows = []
    for k in ks:
        ended, cost, false_alarm, reasons = [], [], [], []
        for ep in episodes:
            n = len(ep.beliefs) - 1
            for end in range(max(k, 1), n):  # non-final frames: the episode went on after them
                false_alarm.append(open_loop(model, ep, k, end)[0])
            if ep.reason not in SUCCESS and n >= k:
                p_end, p_cost = open_loop(model, ep, k, n)
                ended.append(p_end), cost.append(p_cost), reasons.append(ep.reason)
        ended_a = np.array(ended)
        rows.append(
            {
                "k": k,
                "endings": len(ended),
                "reasons": dict(Counter(reasons)),
                "p_ended": float(ended_a.mean()) if ended else float("nan"),
                "seen": int((ended_a >= 0.5).sum()),
                "p_cost": float(np.mean(cost)) if cost else float("nan"),
                "false_alarm": float(np.mean(false_alarm)) if false_alarm else float("nan"),
                "false_alarm_windows": len(false_alarm),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.episodes < 1 or args.max_steps < 1 or any(k < 0 for k in args.ks):
        raise SystemExit(f"--episodes and --max-steps must be >= 1 and --ks >= 0, got {args.episodes}, "
                         f"{args.max_steps}, {args.ks}")  # fmt: skip
    try:
        extra = json.loads(args.env_config)
    except json.JSONDecodeError as error:
        raise SystemExit(f"--env-config must be a JSON object: {error}") from error
    if not isinstance(extra, dict):
        raise SystemExit(f"--env-config must be a JSON object, got {args.env_config!r}")
    model = load_latent_model(args.algo, args.model)
    config = {"bev_speed_channel": args.speed_channel, **({"bev_size": args.bev_size} if args.bev_size else {}), **extra}
    env = make_matching_env(model, args.env_id, config, "pass the --bev-size and --speed-channel it was trained with")
    th.manual_seed(args.seed)
    episodes = [drive(model, env, args.seed + i, args) for i in range(args.episodes)]
    env.close()
    rows = score(model, episodes, args.ks)
    outcomes = Counter(ep.reason or "time limit / max steps" for ep in episodes)
    lines = [
        f"# Open-loop endings: {args.algo} on {args.env_id}, model trained for {model.num_timesteps} env steps",
        "",
        f"Command: `python benchmarks/open_loop_endings.py --model {args.model} --algo {args.algo} --env-id {args.env_id}"
        + (f" --bev-size {args.bev_size}" if args.bev_size else "")
        + (" --speed-channel" if args.speed_channel else "")
        + (f" --env-config '{args.env_config}'" if extra else "")
        + f" --episodes {args.episodes} --max-steps {args.max_steps} --ks {' '.join(map(str, args.ks))}"
        + (" --deterministic" if args.deterministic else "")
        + f" --seed {args.seed}`",
        "",
        f"{args.episodes} episodes of at most {args.max_steps} steps, the policy "
        + ("deterministic" if args.deterministic else "sampled")
        + f"; outcomes: {', '.join(f'{r} {c}' for r, c in sorted(outcomes.items()))}. Per k: from the posterior k frames "
        "before each failure ending, the prior along the real actions; P(ended) = 1 - product of the continuation "
        "head over those k arrivals (k = 0: the posterior's own), seen = P(ended) >= 0.5; false alarm = mean P(ended) "
        "of the k-step windows that end on a frame the episode went on from.",
        "",
        "| k | failure endings (reasons) | mean P(ended) | seen | mean P(cost) at the end | false alarm (windows) |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        reasons = ", ".join(f"{r} {c}" for r, c in sorted(row["reasons"].items()))
        lines.append(
            f"| {row['k']} | {row['endings']} ({reasons}) | {row['p_ended']:.2f} | {row['seen']} of {row['endings']} "
            f"| {row['p_cost']:.2f} | {row['false_alarm']:.3f} ({row['false_alarm_windows']}) |"
        )
    write_result(lines, args.out)


if __name__ == "__main__":
    main()
