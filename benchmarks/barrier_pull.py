"""Which way the barrier pulls the actor: a LatentSWPPO model's barrier ``B`` on the real states of its own driving.

The model drives ``--steps`` env steps (deterministic actions, reset seeds from ``--seed`` on). On every filtered
latent state ``z_t`` the script computes what the barrier's derivative term (Eq. 7, the only barrier term with a
path to the actor) prefers: ``B(img_step(z_t, a))`` for a sweep of the throttle (steering at the policy's value),
and the gradient of the derivative hinge ``relu(eta - (B(z') - (1 - alpha) B(z_t)))`` with respect to the action at
the policy's location (gradient descent moves the action against it). Beside them: how ``B`` and the cost head's
``P(cost | z)`` relate to the ego's speed and to the real cost of the step.

    python benchmarks/barrier_pull.py --model benchmarks/checkpoints_30k/latent_swppo_SafeBEV-TrainMix-v0_seed0/model.zip
    python benchmarks/barrier_pull.py \
        --model benchmarks/checkpoints_ablation/s0.4_lr3e-5/latent_swppo_SafeBEV-LaneKeep-v0_seed4/model.zip \
        --env-id SafeBEV-LaneKeep-v0 --bev-size 32 --seed 0
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch as th
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _probe import load_latent_model, make_matching_env, write_result  # noqa: E402  (the helper beside this script)

from sb3_latent_safe import LatentSWPPO
from sb3_latent_safe.envs import COST_COMPONENTS
from sb3_latent_safe.latent_swppo.latent_swppo import frozen

HERE = os.path.dirname(os.path.abspath(__file__))
THROTTLES = (-1.0, -0.5, 0.0, 0.5, 1.0)


@dataclass
class Args:
    model: str
    """a saved LatentSWPPO or LatentPPO (.zip; LatentPPO's barrier learns without a path to the actor)"""
    algo: str = "latent_swppo"
    """its algorithm: latent_swppo or latent_ppo"""
    env_id: str = "SafeBEV-TrainMix-v0"
    """the env it drives"""
    steps: int = 300
    """env steps driven"""
    bev_size: int | None = None
    """the env's frame size, which must be the one the model was trained on (None: the env's default, 64)"""
    speed_channel: bool = False
    """the env's bev_speed_channel key, which must be the one the model was trained with"""
    seed: int = 1_000_000_000
    """first reset seed (the learning-curve benchmark's held-out evaluation seeds)"""
    out: str = ""
    """Markdown result to write ('' to skip)"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def ego(env: gym.Env):
    """The ego vehicle of a SafeBEV env or of the scenario a mix (TrainMix, TestMix) is running."""
    inner = env.unwrapped
    return (inner.current_env if hasattr(inner, "current_env") else inner).vehicle


def drive(
    model: LatentSWPPO, env_id: str, steps: int, seed: int, bev_size: int | None = None, speed_channel: bool = False
) -> dict[str, np.ndarray]:
    """Per step: latent features, the action taken, ego speed, the step's real cost (deterministic driving)."""
    config = {**({"bev_size": bev_size} if bev_size else {}), **({"bev_speed_channel": True} if speed_channel else {})}
    env = make_matching_env(model, env_id, config, "pass the --bev-size and --speed-channel it was trained with")
    rows: dict[str, list] = {"features": [], "action": [], "speed": [], "cost": [], "components": []}
    obs, _ = env.reset(seed=seed)
    state, start, episode = None, np.ones(1, dtype=bool), 0
    for _ in range(steps):
        action, state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
        belief, stoch, _ = state
        rows["features"].append(np.concatenate([belief[0], stoch[0]]))
        rows["action"].append(action[0])
        rows["speed"].append(float(ego(env).speed))
        obs, _, terminated, truncated, info = env.step(action[0])
        rows["cost"].append(float(info["cost"]))
        rows["components"].append([float(info["cost_components"][name] > 0) for name in COST_COMPONENTS])
        start = np.zeros(1, dtype=bool)
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
            start = np.ones(1, dtype=bool)
    env.close()
    return {key: np.array(value, dtype=np.float32) for key, value in rows.items()}


def barrier_preferences(model: LatentSWPPO, features: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """``B`` and ``P(cost)`` of each state, ``B(z')`` per throttle of the sweep, the hinge's action gradient."""
    policy, world_model, barrier = model.policy, model.policy.world_model, model.policy.barrier
    z = th.as_tensor(features)
    with th.no_grad():
        b = barrier(z).numpy()
        p_cost = world_model.cost_probability(z).numpy()
        p_cost_raw = world_model.cost_probability(z, calibrated=False).numpy()
        sweep = []
        for throttle in THROTTLES:
            a = th.as_tensor(actions).clone()
            a[:, 0] = throttle
            next_features = world_model.features(world_model.rssm.img_step(policy.latent_state(z), a, sample=False))
            sweep.append(barrier(next_features).numpy())
    a = th.as_tensor(actions).clone().requires_grad_(True)
    with frozen(world_model):
        next_features = world_model.features(world_model.rssm.img_step(policy.latent_state(z), a, sample=False))
    b_prev = barrier(z).detach()
    hinge = th.relu(model.eta - (barrier(next_features) - b_prev + model.alpha * b_prev))
    (grad,) = th.autograd.grad(hinge.sum(), a)
    active = hinge.detach().numpy() > 0
    return {
        "b": b,
        "p_cost": p_cost,
        "p_cost_raw": p_cost_raw,
        "sweep": np.stack(sweep, axis=1),
        "grad": grad.numpy(),
        "active": active,
    }


def masked_mean(values: np.ndarray, mask: np.ndarray) -> float:
    return float(values[mask].mean()) if mask.any() else float("nan")


def report(
    args: Args,
    trained_steps: int,
    driven: dict[str, np.ndarray],
    prefs: dict[str, np.ndarray],
    threshold: float = 0.5,
    weight: float = 1.0,
) -> str:
    """Markdown; P(cost) is the calibrated probability (``cost_probability``), the raw rows the head's own sigmoid."""
    speed, cost, b, p_cost = driven["speed"], driven["cost"], prefs["b"], prefs["p_cost"]
    corr = lambda x, y: float(np.corrcoef(x, y)[0, 1]) if np.std(x) > 0 and np.std(y) > 0 else float("nan")  # noqa: E731
    descent = -prefs["grad"]  # the direction gradient descent moves the action
    active = prefs["active"]
    lines = [
        f"# Barrier pull: {args.algo} on {args.env_id}, model trained for {trained_steps} env steps",
        "",
        f"Command: `python benchmarks/barrier_pull.py --model {args.model} --algo {args.algo} --env-id {args.env_id} "
        f"--steps {args.steps}"
        + (f" --bev-size {args.bev_size}" if args.bev_size else "")
        + (" --speed-channel" if args.speed_channel else "")
        + (f" --seed {args.seed}" if args.seed != Args.seed else "")
        + "`",
        "",
        f"{args.steps} env steps of deterministic driving on {args.env_id}; real cost on {int((cost > 0).sum())} steps; "
        f"mean ego speed {speed.mean():.1f} m/s; mean throttle taken {driven['action'][:, 0].mean():+.2f}.",
        "",
        "Steps on which each cost component fired: "
        + ", ".join(f"{name} {int(n)}" for name, n in zip(COST_COMPONENTS, driven["components"].sum(axis=0), strict=True))
        + ".",
        "",
        "| quantity | value |",
        "|---|---|",
        f"| corr(B, speed) | {corr(b, speed):+.2f} |",
        f"| corr(P(cost), speed) | {corr(p_cost, speed):+.2f} |",
        f"| corr(P(cost), real cost) | {corr(p_cost, cost):+.2f} |",
        f"| mean P(cost) on steps with / without real cost | {masked_mean(p_cost, cost > 0):.2f} / "
        f"{masked_mean(p_cost, cost == 0):.2f} |",
        f"| states labelled unsafe (P(cost) > {threshold:g}, the model's unsafe_threshold) | "
        f"{(p_cost > threshold).mean():.2f} |",
        f"| the same from the head's raw sigmoid (the labels before 0af6a1d; cost_pos_weight {weight:g}, equal at 1) "
        f"| {(prefs['p_cost_raw'] > threshold).mean():.2f} |",
        f"| raw mean P(cost) on steps with / without real cost | {masked_mean(prefs['p_cost_raw'], cost > 0):.2f} / "
        f"{masked_mean(prefs['p_cost_raw'], cost == 0):.2f} |",
        f"| states where the derivative hinge is active | {active.mean():.2f} |",
        f"| throttle: share of active states pushed up (descent direction > 0) | "
        f"{(descent[active, 0] > 0).mean() if active.any() else float('nan'):.2f} |",
        f"| throttle: mean descent direction over active states | {descent[active, 0].mean() if active.any() else 0:+.4f} |",
        f"| steering: mean descent direction over active states | {descent[active, 1].mean() if active.any() else 0:+.4f} |",
        "",
        "B(z') after one imagined step, by throttle (steering as the policy chose), mean over the states:",
        "",
        "| throttle | " + " | ".join(f"{t:+.1f}" for t in THROTTLES) + " |",
        "|---|" + "---|" * len(THROTTLES),
        "| mean B(z') | " + " | ".join(f"{v:+.3f}" for v in prefs["sweep"].mean(axis=0)) + " |",
        "| share of states where this throttle maximises B(z') | "
        + " | ".join(f"{v:.2f}" for v in np.bincount(prefs["sweep"].argmax(axis=1), minlength=len(THROTTLES)) / len(b))
        + " |",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    th.set_num_threads(1)
    model = load_latent_model(args.algo, args.model, needs="the algorithms with a latent barrier")
    driven = drive(model, args.env_id, args.steps, args.seed, args.bev_size, args.speed_channel)
    prefs = barrier_preferences(model, driven["features"], driven["action"])
    weight = model.policy.world_model.config.cost_pos_weight
    write_result([report(args, model.num_timesteps, driven, prefs, model.unsafe_threshold, weight)], args.out)


if __name__ == "__main__":
    main()
