"""Write an MP4 or GIF of one episode: the agent's BEV (upscaled) beside highway-env's larger debug view.

    python -m sb3_latent_safe.record --env SafeBEV-Intersection-v0 --driver scripted --out episode.gif
    python -m sb3_latent_safe.record --env SafeBEV-Highway-v0 --driver model --algo ppo --model runs/.../model.zip

Drivers: ``scripted`` (the privileged route follower), ``random``, ``zero``, or ``model`` (a saved SB3 model;
frame stacking is inferred from the model's observation space). Each frame is captioned by nothing but the
pictures; the command prints the episode's return, cost and termination reason.
"""

from __future__ import annotations

import argparse
import json
import os
import warnings
from collections import deque

import numpy as np

import sb3_latent_safe  # noqa: F401
from sb3_latent_safe.envs import ENV_IDS, make_safe_env
from sb3_latent_safe.envs.scripted import RandomDriver, ScriptedDriver, ZeroDriver


def side_by_side(bev: np.ndarray, debug: np.ndarray) -> np.ndarray:
    """``bev`` (H, W, C >= 3) scaled by an integer factor to at most the debug view's height, then both side by side.

    Only the first three channels are shown (the RGB picture; ``bev_speed_channel`` appends a fourth).
    """
    bev = bev[..., :3]
    scale = max(1, debug.shape[0] // bev.shape[0])
    big = np.repeat(np.repeat(bev, scale, axis=0), scale, axis=1)
    height = max(big.shape[0], debug.shape[0])
    pad = lambda image: np.pad(image, ((0, height - image.shape[0]), (0, 0), (0, 0)))  # noqa: E731
    return np.concatenate([pad(big), pad(debug)], axis=1)


class ModelDriver:
    """
    An SB3 model as a driver: the frame stack it was trained with (inferred from its observation space), and for the
    latent (recurrent) algorithms the latent state, carried from step to step through ``predict(obs, state,
    episode_start)`` as :func:`sb3_latent_safe.evaluation.cli.run_episode` does. Call :meth:`reset` between episodes.
    """

    def __init__(self, model, env) -> None:
        self.model = model
        channels = env.observation_space.shape[-1]
        shape = model.observation_space.shape
        model_channels = shape[0] if shape[0] != shape[1] else shape[-1]  # channel-first (transposed) or last
        if model_channels % channels:
            raise ValueError(f"model observation space {shape} does not fit the env's {env.observation_space.shape}")
        self.frames: deque = deque(maxlen=model_channels // channels)
        self.channel_first = shape[0] == model_channels
        self.reset()

    @classmethod
    def load(cls, algo: str, path: str, env) -> ModelDriver:
        """The model saved at ``path`` by the zoo algorithm ``algo`` (ours included), on the CPU."""
        from rl_zoo3 import ALGOS

        if algo not in ALGOS:
            raise ValueError(f"Unknown --algo {algo!r}; known: {sorted(ALGOS)}")
        return cls(ALGOS[algo].load(path, device="cpu"), env)

    def reset(self) -> None:
        self.frames.clear()
        self.state = None
        self.episode_start = np.ones((1,), dtype=bool)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if not self.frames:
            self.frames.extend([np.zeros_like(obs)] * (self.frames.maxlen - 1))
        self.frames.append(obs)
        stacked = np.concatenate(list(self.frames), axis=-1)
        if self.channel_first:
            stacked = np.transpose(stacked, (2, 0, 1))
        action, self.state = self.model.predict(
            stacked[None], state=self.state, episode_start=self.episode_start, deterministic=True
        )
        self.episode_start = np.zeros((1,), dtype=bool)
        return action[0]


def record_episode(env, act, out: str, seed: int = 0, max_steps: int = 1000, fps: int = 10) -> dict:
    """
    Drive one episode of ``env`` (made with ``render_mode="rgb_array"``) with ``act`` (``obs -> action``) and write
    the video to ``out`` (.gif or .mp4); return the episode's summary. Warns when highway-env's debug view came out
    blank (one colour on every frame), as it does under ``SDL_VIDEODRIVER=dummy``.
    """
    import imageio.v2 as imageio

    if not out.endswith((".gif", ".mp4")):
        raise ValueError(f"--out must end with .gif or .mp4, got {out!r}")
    obs, info = env.reset(seed=seed)
    debug = env.render()
    blank = bool(np.ptp(debug) == 0)
    frames = [side_by_side(obs, debug)]
    total_reward = total_cost = 0.0
    terminated = truncated = False
    steps = 0
    while not (terminated or truncated) and steps < max_steps:
        obs, reward, terminated, truncated, info = env.step(act(obs))
        debug = env.render()
        blank = blank and bool(np.ptp(debug) == 0)
        frames.append(side_by_side(obs, debug))
        total_reward += float(reward)
        total_cost += float(info["cost"])
        steps += 1
    if blank:
        warnings.warn(
            f"highway-env's debug view in {out} is blank (one colour on every frame): SDL_VIDEODRIVER is "
            f"{os.environ.get('SDL_VIDEODRIVER')!r}; unset it, or set it to 'offscreen', to draw it (the BEV half is fine)",
            RuntimeWarning,
            stacklevel=2,
        )
    if out.endswith(".gif"):
        imageio.mimsave(out, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(out, frames, fps=fps, macro_block_size=1)
    return {"steps": steps, "return": total_reward, "cost": total_cost, "termination_reason": info["termination_reason"],
            "frames": len(frames), "frame_shape": frames[0].shape, "debug_view_blank": blank}  # fmt: skip


def record(env_id: str, driver: str, out: str, seed: int = 0, max_steps: int = 1000, algo: str = "ppo",
           model: str | None = None, fps: int = 10, config: dict | None = None) -> dict:  # fmt: skip
    """Drive one episode and write the video to ``out`` (.gif or .mp4); return the episode's summary."""
    env = make_safe_env(env_id, render_mode="rgb_array", **({"config": config} if config else {}))
    try:
        if driver == "scripted":
            act = ScriptedDriver(env)
        elif driver == "random":
            act = RandomDriver(env, seed=seed)
        elif driver == "zero":
            act = ZeroDriver(env)
        elif driver == "model":
            if model is None:
                raise ValueError("--driver model needs --model PATH (a saved SB3 .zip)")
            act = ModelDriver.load(algo, model, env)
        else:
            raise ValueError(f"Unknown --driver {driver!r}: scripted, random, zero or model")
        return record_episode(env, act, out, seed=seed, max_steps=max_steps, fps=fps)
    finally:
        env.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="SafeBEV-Intersection-v0", help=f"one of {ENV_IDS}")
    parser.add_argument("--driver", default="scripted", choices=["scripted", "random", "zero", "model"])
    parser.add_argument("--algo", default="ppo", help="SB3 / zoo algorithm of --model")
    parser.add_argument("--model", default=None, help="saved model .zip for --driver model")
    parser.add_argument("--out", default="episode.gif", help=".gif or .mp4")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument("--config", type=json.loads, default=None,
                        help='env config as JSON, e.g. \'{"bev_size": 32}\' for a model trained on 32 px frames')  # fmt: skip
    args = parser.parse_args(argv)
    summary = record(args.env, args.driver, args.out, args.seed, args.max_steps, args.algo, args.model, args.fps,
                     args.config)  # fmt: skip
    print(
        f"wrote {args.out}: {summary['frames']} frames of {summary['frame_shape']}, return {summary['return']:.1f}, "
        f"cost {summary['cost']:.0f}, ended by {summary['termination_reason'] or 'step limit'}"
    )


if __name__ == "__main__":
    main()
