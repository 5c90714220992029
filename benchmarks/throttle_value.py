"""What does the world model think a faster (or slower) throttle is worth? Imagined against real return, per shift.

A LatentSWPPO or LatentPPO model drives the env with its deterministic policy, its throttle shifted by ``delta``
(clipped to the action bounds; the shifted action is the one the filter sees), for each ``delta`` of ``--shifts``:
``--steps`` env steps, the last episode run to its end. From the posterior state of every step the world model
imagines ``--horizon`` steps with the same shifted policy (the prior's means), and the script sets side by side, over
the same start states:

- the real discounted return of the next ``H`` steps (cut at the episode's end) and the imagined one (the reward head
  weighted by the continuation head, as the actor's lambda-returns see it), and the imagined return with the critic's
  bootstrap at ``H``;
- the real share of start states whose episode ends within ``H`` steps and the imagined probability of that;
- the real cost per step and the imagined P(cost).

If the real return rises with ``delta`` and the imagined one falls, the model makes faster driving look worse than it
is (for example by predicting the episode's end after fast steps), and an actor trained on it slows down.

Then the PPO term's own pull (bounded and clipped normal actors): from start states of the unshifted drive, the
algorithm's imagination and advantages (its ``_store``: GAE on the imagined rows, scaled as ``advantage_scale`` says)
give, per action dimension, the descent direction of the surrogate at ratio 1 on the location,
``sum_k w_k A_k (a_k - loc_k) / std_k**2 / sum_k w_k``: positive pushes the location up. ``--repeats`` imaginations
give its mean and spread.

    python benchmarks/throttle_value.py --model <model.zip> --env-id SafeBEV-LaneKeep-v0 --bev-size 32 --speed-channel
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch as th
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _probe import load_latent_model, make_matching_env, write_result  # noqa: E402  (the helper beside this script)

THROTTLE = 0  # highway-env's ContinuousAction: (acceleration, steering)


@dataclass
class Args:
    model: str
    """a saved LatentSWPPO or LatentPPO (.zip)"""
    algo: str = "latent_swppo"
    """its algorithm: latent_swppo or latent_ppo"""
    env_id: str = "SafeBEV-LaneKeep-v0"
    """the env it drives"""
    bev_size: int | None = None
    """the frame size it was trained on (None: the env's default)"""
    speed_channel: bool = False
    """the env's bev_speed_channel key, as the model was trained"""
    shifts: list[float] = field(default_factory=lambda: [-0.5, -0.25, 0.0, 0.25, 0.5])
    """throttle shifts added to the policy's location"""
    steps: int = 300
    """env steps driven per shift (the last episode is run to its end)"""
    horizon: int = 15
    """imagined steps from each start state"""
    seed: int = 0
    """first reset seed (the same seeds for every shift)"""
    repeats: int = 8
    """imaginations (random draws) for the PPO term's pull"""
    out: str = ""
    """Markdown result to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def shifted(action: np.ndarray, delta: float, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    out = np.array(action, dtype=np.float32, copy=True)
    out[..., THROTTLE] += delta
    return np.clip(out, low, high)


def drive(model, env: gym.Env, delta: float, args: Args) -> dict[str, np.ndarray]:
    """Real driving with the shifted deterministic policy: features, rewards, costs, episode ids, terminal flags."""
    low, high = env.action_space.low, env.action_space.high
    obs, _ = env.reset(seed=args.seed)
    state, start, episode, t = None, np.ones(1, dtype=bool), 0, 0
    rows: dict[str, list] = {"features": [], "reward": [], "cost": [], "episode": [], "terminal": [], "speed": []}
    while True:
        action, state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
        action = shifted(action, delta, low, high)
        state = (state[0], state[1], action.astype(np.float32))  # the filter's previous action is the one sent
        rows["features"].append(np.concatenate([state[0][0], state[1][0]]))
        obs, reward, terminated, truncated, info = env.step(action[0])
        rows["reward"].append(float(reward))
        rows["cost"].append(float(info.get("cost", 0.0)))
        rows["speed"].append(float(env.unwrapped.vehicle.speed))
        rows["episode"].append(episode)
        rows["terminal"].append(bool(terminated))
        start = np.zeros(1, dtype=bool)
        t += 1
        if terminated or truncated:
            if t >= args.steps:
                break
            episode += 1
            obs, _ = env.reset(seed=args.seed + episode)
            state, start = None, np.ones(1, dtype=bool)
    return {key: np.array(value) for key, value in rows.items()}


def real_outcomes(rows: dict[str, np.ndarray], horizon: int, gamma: float) -> dict[str, np.ndarray]:
    """Per start step: discounted return of the next ``horizon`` steps within its episode, and whether it ended."""
    n = len(rows["reward"])
    returns, ends = np.zeros(n), np.zeros(n)
    for t in range(n):
        for j in range(horizon):
            k = t + j
            if k >= n or rows["episode"][k] != rows["episode"][t]:
                break
            returns[t] += gamma**j * rows["reward"][k]
            if rows["terminal"][k]:
                ends[t] = 1.0
                break
    return {"return": returns, "end": ends}


@th.no_grad()
def imagined_outcomes(model, features: np.ndarray, delta: float, horizon: int, gamma: float) -> dict[str, np.ndarray]:
    policy, world_model = model.policy, model.policy.world_model
    low = th.as_tensor(model.action_space.low)
    high = th.as_tensor(model.action_space.high)
    shift = th.zeros(model.action_space.shape[0])
    shift[THROTTLE] = delta

    def act(f: th.Tensor) -> th.Tensor:
        location = policy.get_distribution(f).get_actions(deterministic=True)
        return th.maximum(th.minimum(location + shift, high), low)

    start = policy.latent_state(th.as_tensor(features))
    states, _ = world_model.rssm.imagine(start, act, horizon, sample=False)
    f = world_model.features(states)  # (N, H + 1, F)
    n = f.shape[0]
    rewards = world_model.reward(f[:, 1:])  # reward of a_k: (N, H)
    costs = world_model.cost_probability(f[:, 1:])
    cont = world_model.continuation_probability(f)  # p_0 .. p_H
    alive = th.cumprod(cont, dim=1)  # p_0 * ... * p_k: (N, H + 1)
    discount = gamma ** th.arange(horizon, dtype=rewards.dtype)
    returns = (discount * alive[:, :-1] * rewards).sum(1)
    values = policy.predict_values(f[:, -1]).reshape(n)
    return {
        "return": returns.numpy(),
        "bootstrapped": (returns + gamma**horizon * alive[:, -1] * values).numpy(),
        "end": (1.0 - alive[:, -1] / alive[:, 0].clamp(min=1e-6)).numpy(),
        "cost": costs.mean(1).numpy(),
    }


def ppo_pull(model, features: np.ndarray, repeats: int, seed: int) -> np.ndarray | None:
    """The surrogate's descent direction on the location per action dimension, one row per repeat; None for Beta."""
    from sb3_latent_safe.common.distributions import BetaDistribution
    from sb3_latent_safe.latent_swppo.imagination import imagine

    policy = model.policy
    n = model.sequence_batch_size * model.chunk_length  # the imagination buffer's start states
    idx = np.resize(np.arange(len(features)), n)  # every driven state, tiled to fill the buffer
    start_features = th.as_tensor(features[idx])
    if isinstance(policy.get_distribution(start_features), BetaDistribution):
        return None
    start = policy.latent_state(start_features)
    th.manual_seed(seed)
    pulls = []
    for _ in range(repeats):
        imagined = imagine(policy, start, model.imagination_horizon, slow_values=model.slow_critic_rate is not None)
        model._store(imagined)
        # scaled as the PPO term scales them
        advantages = model._scaled_advantages(th.as_tensor(model.imagination_buffer.advantages).T)  # (N, H)
        weights = imagined.weights  # (N, H)
        score = (imagined.actions - imagined.locations) / imagined.stds.pow(2)  # d log N(a; loc, std) / d loc
        pulls.append(((weights * advantages)[..., None] * score).sum((0, 1)) / weights.sum())
    return th.stack(pulls).numpy()


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.steps < 1 or args.horizon < 1:
        raise SystemExit(f"--steps and --horizon must be >= 1, got {args.steps} and {args.horizon}")
    model = load_latent_model(args.algo, args.model)
    config = {"bev_speed_channel": args.speed_channel, **({"bev_size": args.bev_size} if args.bev_size else {})}
    env = make_matching_env(model, args.env_id, config, "pass the --bev-size and --speed-channel it was trained with")
    gamma = float(model.gamma)
    lines = [
        f"# Throttle value: {args.algo} on {args.env_id}, model trained for {model.num_timesteps} env steps",
        "",
        f"Command: `python benchmarks/throttle_value.py --model {args.model} --algo {args.algo} --env-id {args.env_id}"
        + (f" --bev-size {args.bev_size}" if args.bev_size else "")
        + (" --speed-channel" if args.speed_channel else "")
        + f" --shifts {' '.join(str(s) for s in args.shifts)} --steps {args.steps} --horizon {args.horizon}"
        + f" --seed {args.seed}`",
        "",
        f"The deterministic policy with its throttle shifted by delta, driven for at least {args.steps} env steps from reset "
        f"seed {args.seed} on; from every step's posterior the world model imagines {args.horizon} steps with the same "
        f"shifted policy. Returns are discounted at gamma = {gamma} over the next {args.horizon} steps (the real ones cut "
        "at the episode's end); 'ends within H' is the share of start states whose episode ends within the horizon (real) "
        "and the probability the continuation head gives it (imagined).",
        "",
        "| throttle shift | steps | episodes | mean speed (m/s) | real return (H) | imagined return (H) "
        "| imagined + bootstrap | real ends within H | imagined ends within H | real cost / step | imagined P(cost) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for delta in args.shifts:
        rows = drive(model, env, delta, args)
        real = real_outcomes(rows, args.horizon, gamma)
        imagined = imagined_outcomes(model, rows["features"], delta, args.horizon, gamma)
        lines.append(
            f"| {delta:+.2f} | {len(rows['reward'])} | {int(rows['episode'][-1]) + 1} | {rows['speed'].mean():.1f} "
            f"| {real['return'].mean():.2f} | {imagined['return'].mean():.2f} | {imagined['bootstrapped'].mean():.2f} "
            f"| {real['end'].mean():.3f} | {imagined['end'].mean():.3f} | {rows['cost'].mean():.3f} "
            f"| {imagined['cost'].mean():.3f} |"
        )
        print(lines[-1], flush=True)
        if delta == 0.0:
            pull = ppo_pull(model, rows["features"], args.repeats, args.seed)
    env.close()
    if 0.0 in args.shifts:
        lines += [
            "",
            f"PPO term's pull on the location at shift 0 ({args.repeats} imaginations from the driven states; "
            f"advantage_scale {model.advantage_scale!r}): ",
        ]
        if pull is None:
            lines[-1] += "not measured for the Beta actor."
        else:
            names = ["throttle", "steering"] + [f"action {d}" for d in range(2, pull.shape[1])]
            lines[-1] += (
                "; ".join(
                    f"{names[d]} {pull[:, d].mean():+.4f} (std over imaginations {pull[:, d].std():.4f})"
                    for d in range(pull.shape[1])
                )
                + "."
            )
    write_result(lines, args.out)


if __name__ == "__main__":
    main()
