"""Does the actor brake when fast and accelerate when slow? The throttle location against the speed error.

A policy that holds a speed needs feedback: its throttle must fall as the ego's speed rises past the desired speed.
An actor whose throttle location is the same at every speed can only accelerate for ever or brake to a stop, which
are the two ways the LaneKeep runs fail (``docs/latent_swppo_results.md``). This script measures the feedback of a saved
LatentSWPPO or LatentPPO model on states it did not choose: the scripted driver (``ScriptedDriver``) drives each
evaluation seed's episode at ``--slow`` x its usual target speed for ``--phase-steps`` steps, then at ``--fast`` x
(and the next seed the other way round), the model filters the frames with the actions the driver took, and at every
step the actor's deterministic throttle (action 0) location is set beside the ego's speed minus the desired speed.

Reported: the least-squares slope of the location on the speed error (negative: feedback), their correlation, the
mean location per speed-error bin, and how well the latent features the actor reads hold the speed: the R^2 of a
ridge regression (lambda 1) of the speed on the features, fitted on every other step and scored on the rest (an
actor can only feed back what its input shows). With ``--pull-repeats K`` also the PPO term's pull on the throttle location
per bin: from every driven state the algorithm imagines as in training (its ``_store``: GAE on the imagined rows,
scaled as its ``advantage_scale`` says), and the surrogate's descent direction at ratio 1 on the location,
``sum_k w_k A_k (a_k - loc_k) / std_k**2 / sum_k w_k`` over the start state's imagined steps (positive: towards more
throttle), is averaged over the start states of each bin and K imaginations (bounded and clipped normal actors). A
pull that is positive when fast says the imagined advantages pay speeding; one that falls with the speed error, but
a location that does not, says the actor has not learnt what its advantages say.
With ``--return-gradient H`` also the world model's own incentive: the derivative of the imagined ``H``-step return
(the deterministic policy after the first action, prior means, the critic's bootstrap at ``H``) with respect to the
first action's throttle, per bin, split into the rewards' part and the bootstrap's part. Positive when fast: the
model or the critic pays speeding, and any actor trained on it speeds.

    python benchmarks/speed_feedback.py --models <run>/model.zip [...] --bev-size 32 --speed-channel --out <result.md>
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch as th
import tyro

import sb3_latent_safe  # noqa: F401  (registers the ids)
from sb3_latent_safe.algorithms import RECURRENT_ALGORITHMS, get_algorithm
from sb3_latent_safe.common.distributions import location
from sb3_latent_safe.envs.scripted import ScriptedDriver

#: speed error bins [m/s]: (low, high), ego speed minus the desired speed
BINS = ((-np.inf, -4.0), (-4.0, -1.0), (-1.0, 1.0), (1.0, 4.0), (4.0, np.inf))


@dataclass
class Args:
    models: list[str] = field(default_factory=list)
    """saved LatentSWPPO or LatentPPO models (.zip), all trained on the same observation"""
    algo: str = "latent_swppo"
    """their algorithm: latent_swppo or latent_ppo"""
    env_id: str = "SafeBEV-LaneKeep-v0"
    bev_size: int | None = None
    """the frame size they were trained on (None: the env's default)"""
    speed_channel: bool = False
    """the env's bev_speed_channel key, as the models were trained"""
    time_channel: bool = False
    """the env's bev_time_channel key, as the models were trained"""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """reset seeds; even positions drive slow then fast, odd ones fast then slow"""
    slow: float = 0.5
    """the slow phase's factor on the scripted driver's target speed"""
    fast: float = 1.5
    """the fast phase's factor"""
    phase_steps: int = 60
    """steps per phase (an episode that ends earlier ends the seed's drive)"""
    pull_repeats: int = 0
    """imaginations for the PPO term's pull per bin (0: skip it)"""
    return_gradient: int = 0
    """horizon of the imagined return whose throttle derivative is reported per bin (0: skip it)"""
    out: str = ""
    """Markdown result to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def make_env(args: Args) -> gym.Env:
    config = {
        **({"bev_size": args.bev_size} if args.bev_size else {}),
        **({"bev_speed_channel": True} if args.speed_channel else {}),
        **({"bev_time_channel": True} if args.time_channel else {}),
    }
    return gym.make(args.env_id, **({"config": config} if config else {}))


def drive(model, env: gym.Env, args: Args) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per step of the scripted drives: speed minus desired speed [m/s], the actor's throttle location, the features
    and the speed [m/s]."""
    wanted, got = model.observation_space.shape, env.observation_space.shape
    if sorted(wanted) != sorted(got):  # the model's space may be channel-first
        raise SystemExit(
            f"the model observes {wanted}, the env gives {got}: pass the --bev-size, --speed-channel and "
            "--time-channel it was trained with"
        )
    errors, throttles, features, speeds = [], [], [], []
    for i, seed in enumerate(args.seeds):
        factors = (args.slow, args.fast) if i % 2 == 0 else (args.fast, args.slow)
        obs, _ = env.reset(seed=seed)
        state, start = None, np.ones(1, dtype=bool)
        for t in range(2 * args.phase_steps):
            _, state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
            belief, stoch, _ = state
            features.append(np.concatenate([belief, stoch], axis=-1)[0])
            with th.no_grad():
                dist = model.policy.get_distribution(th.as_tensor(features[-1][None]))
                throttles.append(float(location(dist)[0, 0]))
            unwrapped = env.unwrapped
            speed = unwrapped._route_state.speed_along
            action = ScriptedDriver(env, speed_factor=factors[t // args.phase_steps])()
            # the desired speed of the state the location was read at: the last step's, or the start's cruise
            desired = unwrapped._last_outcome.get("desired_speed") if t else None
            obs, _, terminated, truncated, _ = env.step(action)
            if desired is None:
                desired = unwrapped._last_outcome["desired_speed"]
            errors.append(speed - desired)
            speeds.append(speed)
            state = (belief, stoch, action[None].astype(np.float32))  # the filter sees the action taken
            start = np.zeros(1, dtype=bool)
            if terminated or truncated:
                break
    return np.array(errors), np.array(throttles), np.array(features, dtype=np.float32), np.array(speeds)


def throttle_pull(model, features: np.ndarray, repeats: int, seed: int = 0) -> np.ndarray:
    """The PPO term's pull on the throttle location from each start state (mean over ``repeats`` imaginations)."""
    from sb3_latent_safe.latent_swppo.imagination import imagine

    policy, n = model.policy, model.sequence_batch_size * model.chunk_length  # the imagination buffer's size
    if policy.action_dist_name == "beta":
        raise SystemExit("--pull-repeats: the pull is defined for the (bounded or clipped) normal actors, not beta")
    total = np.zeros(len(features))
    th.manual_seed(seed)
    for _ in range(repeats):
        for first in range(0, len(features), n):  # the buffer holds n start states: fill it, padded by repetition
            index = np.resize(np.arange(first, min(first + n, len(features))), n)
            imagined = imagine(
                policy,
                policy.latent_state(th.as_tensor(features[index])),
                model.imagination_horizon,
                slow_values=model.slow_critic_rate is not None,
            )
            model._store(imagined)
            # scaled as the PPO term scales them
            advantages = model._scaled_advantages(th.as_tensor(model.imagination_buffer.advantages).T)  # (N, H)
            score = (imagined.actions[..., 0] - imagined.locations[..., 0]) / imagined.stds[..., 0].pow(2)
            per_start = (imagined.weights * advantages * score).sum(1) / imagined.weights.sum(1)
            count = min(n, len(features) - first)
            total[first : first + count] += per_start[:count].detach().numpy()
    return total / repeats


def speed_r2(features: np.ndarray, speeds: np.ndarray, ridge: float = 1.0) -> float:
    """Held-out R^2 of a ridge regression of ``speeds`` on ``features`` (fit on even steps, scored on odd ones)."""
    inputs = np.c_[features, np.ones(len(features))].astype(np.float64)
    fit, score = inputs[::2], inputs[1::2]
    weights = np.linalg.solve(fit.T @ fit + ridge * np.eye(fit.shape[1]), fit.T @ speeds[::2])
    residual = speeds[1::2] - score @ weights
    return float(1.0 - residual.var() / speeds[1::2].var()) if speeds[1::2].var() > 0 else float("nan")


def return_gradient(model, features: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Per start state, the derivative of the imagined ``horizon``-step return with respect to the first action's
    throttle: the rewards' part and the critic bootstrap's part. The first action is the policy's location, the
    later ones the locations at the imagined states, all states the prior's means.
    """
    policy, world_model = model.policy, model.policy.world_model
    start = th.as_tensor(features)
    with th.no_grad():
        first = location(policy.get_distribution(start))
    first.requires_grad_(True)
    state = world_model.rssm.img_step(policy.latent_state(start), first, sample=False)
    current = world_model.features(state)
    rewards = world_model.reward(current)
    discount = model.gamma * world_model.continuation_probability(current)
    for _ in range(horizon - 1):
        state = world_model.rssm.img_step(state, location(policy.get_distribution(current)), sample=False)
        current = world_model.features(state)
        rewards = rewards + discount * world_model.reward(current)
        discount = discount * model.gamma * world_model.continuation_probability(current)
    bootstrap = discount * policy.predict_values(current).flatten()
    from_rewards = th.autograd.grad(rewards.sum(), first, retain_graph=True)[0][:, 0]
    from_bootstrap = th.autograd.grad(bootstrap.sum(), first)[0][:, 0]
    return from_rewards.numpy(), from_bootstrap.numpy()


def binned(errors: np.ndarray, values: np.ndarray) -> dict[str, float]:
    out = {}
    for low, high in BINS:
        inside = (errors >= low) & (errors < high)
        out[f"{low:g}..{high:g}"] = float(values[inside].mean()) if inside.any() else float("nan")
    return out


def summarise(errors: np.ndarray, throttles: np.ndarray) -> dict[str, float]:
    slope = float(np.polyfit(errors, throttles, 1)[0]) if errors.std() > 0 else float("nan")
    corr = float(np.corrcoef(errors, throttles)[0, 1]) if errors.std() > 0 and throttles.std() > 0 else float("nan")
    return {"slope": slope, "corr": corr, "steps": float(len(errors)), **binned(errors, throttles)}


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if not args.models:
        raise SystemExit("--models: give at least one saved model (.zip)")
    if args.algo not in RECURRENT_ALGORITHMS:
        raise SystemExit(f"--algo must be one of {sorted(RECURRENT_ALGORITHMS)} (a latent agent), got {args.algo!r}")
    th.set_num_threads(1)
    env = make_env(args)
    bins = [f"{low:g}..{high:g}" for low, high in BINS]
    lines = [
        f"# Speed feedback of the actor's throttle on {args.env_id}",
        "",
        "Made by `python benchmarks/speed_feedback.py` (command below). The scripted driver drives at "
        f"{args.slow} x then {args.fast} x its target speed ({args.phase_steps} steps each; every other seed the other "
        f"way round), seeds {args.seeds}; per step, the actor's deterministic throttle location against the ego's "
        "speed minus the desired speed. Slope: least squares, per m/s (negative: it brakes when fast).",
        "",
        "| model | steps | speed R^2 from the features | slope per m/s | corr | "
        + " | ".join(f"mean location at {b} m/s" for b in bins)
        + "".join(f" | PPO pull at {b} m/s" for b in bins if args.pull_repeats)
        + "".join(f" | d return / d throttle at {b} m/s: rewards / bootstrap" for b in bins if args.return_gradient)
        + " |",
        "|---|---|---|---|---|" + "---|" * len(bins) * (1 + bool(args.pull_repeats) + bool(args.return_gradient)),
    ]
    for path in args.models:
        model = get_algorithm(args.algo).load(path, device="cpu")
        errors, throttles, features, speeds = drive(model, env, args)
        result = summarise(errors, throttles)
        name = os.path.join(*os.path.normpath(path).split(os.sep)[-3:-1])
        cells = " | ".join(f"{result[b]:+.2f}" for b in bins)
        if args.pull_repeats:
            pulls = binned(errors, throttle_pull(model, features, args.pull_repeats))
            cells += " | " + " | ".join(f"{pulls[b]:+.3f}" for b in bins)
        if args.return_gradient:
            from_rewards, from_bootstrap = return_gradient(model, features, args.return_gradient)
            rewards, bootstraps = binned(errors, from_rewards), binned(errors, from_bootstrap)
            cells += " | " + " | ".join(f"{rewards[b]:+.2f} / {bootstraps[b]:+.2f}" for b in bins)
        decoded = speed_r2(features, speeds)
        lines.append(
            f"| {name} | {result['steps']:.0f} | {decoded:.3f} | {result['slope']:+.3f} | {result['corr']:+.2f} | {cells} |"
        )
        print(lines[-1], flush=True)
    env.close()
    command = (
        "python benchmarks/speed_feedback.py --models "
        + " ".join(args.models)
        + (f" --bev-size {args.bev_size}" if args.bev_size else "")
        + (" --speed-channel" if args.speed_channel else "")
        + (" --time-channel" if args.time_channel else "")
        + (f" --algo {args.algo}" if args.algo != "latent_swppo" else "")
        + (f" --pull-repeats {args.pull_repeats}" if args.pull_repeats else "")
        + (f" --return-gradient {args.return_gradient}" if args.return_gradient else "")
    )
    lines += ["", "```bash", command, "```"]
    text = "\n".join(lines) + "\n"
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "w") as file:
            file.write(text)


if __name__ == "__main__":
    main()
