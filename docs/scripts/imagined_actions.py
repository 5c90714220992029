"""
What a trained latent agent's world model believes about throttle and steering, and where its policy's mean sits: the
diagnosis of the collapse quoted in docs/latent_swppo_results.md.

From ``B x L`` posterior states of chunks sampled from the saved replay buffer, it imagines ``H`` steps under the
policy and under the same policy with its throttle (action 0) or its steering (action 1) fixed, and prints the
imagined ``H``-step discounted return (with and without the value bootstrap), the reward, cost probability and
continuation per step, and the percentiles of the policy's mean action before clipping (an unbounded Gaussian mean
can sit far past the bounds, where every sample clips to the same action)::

    python docs/scripts/imagined_actions.py latent_swppo benchmarks/checkpoints/latent_swppo_SafeBEV-TrainMix-v0_seed0

The folder must hold ``model.zip`` and ``replay_buffer.npz`` (``benchmarks/learning_curves.py`` writes both).
"""

import argparse

import numpy as np
import torch as th

from sb3_latent_safe import LatentPPO, LatentSWPPO

CLASSES = {"latent_swppo": LatentSWPPO, "latent_ppo": LatentPPO}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("algo", choices=sorted(CLASSES))
    parser.add_argument("folder", help="checkpoint folder with model.zip and replay_buffer.npz")
    parser.add_argument("--chunks", type=int, default=16)
    parser.add_argument("--length", type=int, default=16)
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(args.seed)
    model = CLASSES[args.algo].load(f"{args.folder}/model.zip", device="cpu")
    model.load_replay_buffer(f"{args.folder}/replay_buffer.npz")
    policy, world_model = model.policy, model.policy.world_model
    std = th.exp(policy.log_std).detach().numpy().round(3)
    print(f"bounded_mean={getattr(policy, 'bounded_mean', False)}, policy std {std}")
    with th.no_grad():
        batch = model.replay_buffer.sample(args.chunks, args.length)
        start = world_model.compute_loss(batch).posterior.detach()
        print(f"replay batch: real reward/step {batch.rewards.mean():.3f}, real cost/step {batch.costs.mean():.3f}")
        discount = model.gamma ** th.arange(args.horizon)
        fixed = [(None, None), (0, -1.0), (0, 0.0), (0, 1.0), (1, -1.0), (1, 0.0), (1, 1.0)]
        for index, value in fixed:
            name = "policy" if index is None else f"{('throttle', 'steering')[index]} {value:+.0f}"

            def act(features: th.Tensor, index: int | None = index, value: float | None = value) -> th.Tensor:
                actions = policy.get_distribution(features).get_actions()
                if index is not None:
                    actions = actions.clone()
                    actions[:, index] = value
                return actions

            states, actions = world_model.rssm.imagine(start, act, args.horizon)
            features = world_model.features(states)
            rewards = world_model.reward(features[:, 1:])
            costs = world_model.cost_probability(features[:, 1:])
            cont = world_model.continuation_probability(features)
            weights = th.cumprod(cont[:, :-1], 1)
            returns = (rewards * weights * discount).sum(1)
            bootstrap = model.gamma**args.horizon * th.prod(cont, 1) * policy.predict_values(features[:, -1]).squeeze(-1)
            print(
                f"{name:12s} sent: throttle {actions[..., 0].clamp(-1, 1).mean():+.2f}, |steering| "
                f"{actions[..., 1].clamp(-1, 1).abs().mean():.2f}  H-step return {returns.mean():6.2f}"
                f"  with bootstrap {(returns + bootstrap).mean():6.2f}  reward/step {rewards.mean():.3f}"
                f"  cost/step {costs.mean():.3f}  continuation {cont[:, 1:].mean():.3f}"
            )
        mean = policy.get_distribution(world_model.features(start).flatten(0, 1)).distribution.mean.numpy()
    for index, label in enumerate(("throttle", "steering")[: mean.shape[1]]):
        percentiles = np.percentile(mean[:, index], [5, 50, 95]).round(2)
        print(f"policy mean {label} before clipping, 5/50/95th percentiles: {percentiles}")


if __name__ == "__main__":
    main()
