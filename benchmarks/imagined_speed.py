"""Does imagination keep the ego's speed? Imagined against real speed, k steps ahead, from the same start states.

A LatentSWPPO or LatentPPO model trained with the env key ``bev_speed_channel`` drives ``--steps`` deterministic
steps on the env; from the posterior state of every step its world model imagines ``--horizon`` steps with the
same deterministic policy. The speed plane of the decoded frames gives the imagined speed, mapped onto speed over
the limit by a least-squares fit of the decoded plane against the real one at k = 0 (the posterior), and is set
beside the real speed at step t + k of the same episode, with the share of speeding states (over the limit +
``--speeding-margin``) and the imagined P(cost). A world model whose imagination slows the ego down rates the cost
of speeding too low, and the barrier and the actor, which train on imagined states, never see it.

    python benchmarks/imagined_speed.py --model <model.zip> --env-id SafeBEV-LaneKeep-v0 --bev-size 32
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import numpy as np
import torch as th
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _probe import load_latent_model, make_matching_env, write_result  # noqa: E402  (the helper beside this script)

from sb3_latent_safe.envs.safe_driving import SPEED_LEVEL_AT_LIMIT


@dataclass
class Args:
    model: str
    """a saved LatentSWPPO or LatentPPO trained with bev_speed_channel (.zip)"""
    algo: str = "latent_swppo"
    """its algorithm: latent_swppo or latent_ppo"""
    env_id: str = "SafeBEV-LaneKeep-v0"
    """the env it drives (with bev_speed_channel on)"""
    bev_size: int | None = None
    """the frame size it was trained on (None: the env's default)"""
    steps: int = 300
    """env steps driven (deterministic)"""
    horizon: int = 15
    """imagined steps from each start state"""
    seed: int = 0
    """first reset seed"""
    speeding_margin: float = 0.5
    """speeding: above the limit by more than this [m/s], as the traffic_violation cost (at a 12 m/s limit)"""
    out: str = ""
    """Markdown result to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    model = load_latent_model(args.algo, args.model)
    config = {"bev_speed_channel": True, **({"bev_size": args.bev_size} if args.bev_size else {})}
    env = make_matching_env(model, args.env_id, config, "the model must be trained with bev_speed_channel and this --bev-size")
    policy, world_model = model.policy, model.policy.world_model
    obs, _ = env.reset(seed=args.seed)
    state, start, episode = None, np.ones(1, dtype=bool), 0
    features, real, episodes = [], [], []
    for _ in range(args.steps):
        action, state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
        features.append(np.concatenate([state[0][0], state[1][0]]))
        real.append(obs[0, 0, -1] / SPEED_LEVEL_AT_LIMIT)
        episodes.append(episode)
        obs, _, terminated, truncated, _ = env.step(action[0])
        start = np.zeros(1, dtype=bool)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=args.seed + episode)
            start = np.ones(1, dtype=bool)
    env.close()
    real_speed, episodes = np.array(real), np.array(episodes)

    def act(f: th.Tensor) -> th.Tensor:
        return policy.get_distribution(f).get_actions(deterministic=True)

    with th.no_grad():
        states, _ = world_model.rssm.imagine(
            policy.latent_state(th.as_tensor(np.array(features))), act, args.horizon, sample=False
        )
        planes, p_cost = [], []
        for k in range(args.horizon + 1):
            f = world_model.features(states.map(lambda x, k=k: x[:, k]))
            frames = world_model.decode(f)
            channel_axis = 1 if frames.shape[1] == env.observation_space.shape[-1] else frames.dim() - 1
            plane = frames.select(channel_axis, frames.shape[channel_axis] - 1)
            planes.append(plane.reshape(len(plane), -1).mean(1).numpy())
            p_cost.append(world_model.cost_probability(f).numpy())
    fit = np.polyfit(planes[0], real_speed, 1)
    corr0 = float(np.corrcoef(planes[0], real_speed)[0, 1])
    speeding = 1.0 + args.speeding_margin / 12.0
    lines = [
        f"# Imagined against real speed: {args.algo} on {args.env_id}",
        "",
        f"Command: `python benchmarks/imagined_speed.py --model {args.model} --algo {args.algo} --env-id {args.env_id}"
        + (f" --bev-size {args.bev_size}" if args.bev_size else "")
        + f" --steps {args.steps} --horizon {args.horizon} --seed {args.seed}`",
        "",
        f"{args.steps} deterministic steps ({episode + 1} episodes begun); speed in units of the lane's limit. Decoded "
        f"speed plane at k = 0 (the posterior) against the real one: correlation {corr0:.3f}, fitted line "
        f"{fit[0]:.3f} x plane + {fit[1]:.3f}, applied at every k. Speeding: above {speeding:.3f} x the limit.",
        "",
        "| k (imagined steps) | real speed at t + k | imagined speed | real share speeding | imagined share speeding "
        "| imagined P(cost) |",
        "|---|---|---|---|---|---|",
    ]
    for k in sorted({0, 1, 5, 10, args.horizon}):
        if k > args.horizon:
            continue
        idx = np.array([t for t in range(len(real_speed) - k) if episodes[t + k] == episodes[t]], dtype=int)
        if not len(idx):
            continue
        imagined = np.polyval(fit, planes[k][idx])
        lines.append(
            f"| {k} | {real_speed[idx + k].mean():.3f} | {imagined.mean():.3f} | "
            f"{np.mean(real_speed[idx + k] > speeding):.2f} | "
            f"{np.mean(imagined > speeding):.2f} | {p_cost[k][idx].mean():.3f} |"
        )
    write_result(lines, args.out)


if __name__ == "__main__":
    main()
