"""
Benchmark of the latent world model: speed of both presets, and held-out quality after training.

Prints and writes (``--output``) in one run:

- seconds per update of the ``default`` and ``paper`` presets at ``B = 16`` and ``L = 32, 50``, frames per second,
  imagined steps per second, peak memory (each preset measured in its own process, so peaks do not mix);
- after ``--updates`` updates of ``--eval-preset`` on recorded episodes, on held-out episodes: reconstruction error,
  IoU of the vehicle layer (channel 2 == 255 in rgb mode), reward error, ROC-AUC of the cost head, and the
  ``H``-step open-loop reward and cost error along the real action sequences.

Data come from a SafeBEV env when ``sb3_latent_safe.envs`` imports (driven by a mix of a noisy scripted driver
and a random one, so that crashes and other costs occur), else from the synthetic generator; the output says which.

    python benchmarks/world_model.py                      # about 20-25 minutes on a 2-core CPU
    python benchmarks/world_model.py --updates 50 --train-steps 800 --test-steps 400 --output /tmp/wm.txt  # smoke run
"""

import json
import multiprocessing as mp
import os
import platform
import resource
import shlex
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
import tyro
from gymnasium import spaces
from stable_baselines3.common.utils import get_device

from sb3_latent_safe.common.latent.sequence_replay_buffer import SequenceReplayBuffer
from sb3_latent_safe.common.latent.type_aliases import SequenceBatch
from sb3_latent_safe.common.latent.world_model import LatentWorldModel, binary_iou, roc_auc

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from synthetic_env import SyntheticBEVEnv, record_rows  # noqa: E402  (tests/synthetic_env.py)


@dataclass
class Args:
    env_id: str = "SafeBEV-Highway-v0"
    """gymnasium id of the SafeBEV env that supplies the data"""
    synthetic: bool = False
    """use the synthetic generator even when the SafeBEV envs import"""
    train_steps: int = 6000
    """real steps recorded for training"""
    test_steps: int = 2500
    """held-out real steps (other seeds)"""
    random_driver_fraction: float = 0.25
    """fraction of episodes driven by uniform random actions (the others: the scripted driver plus noise)"""
    updates: int = 1600
    """world-model updates before the held-out evaluation"""
    eval_preset: str = "default"
    """preset trained for the quality figures"""
    world_model_kwargs: str = "{}"
    """JSON overrides of the trained model's config, e.g. '{"cost_pos_weight": 3}'"""
    compare_recon_loss: str = ""
    """if set (e.g. "mse"), also train a model with this recon_loss and report its vehicle IoU"""
    batch_size: int = 16
    """B of the training and timing batches"""
    chunk_length: int = 32
    """L of the training batches"""
    timing_chunk_lengths: tuple[int, ...] = (32, 50)
    """L values timed for each preset"""
    timing_updates: int = 6
    """timed updates per (preset, L), after two warm-up updates; the median is reported"""
    imagine_horizon: int = 15
    """horizon of the imagination timing"""
    open_loop_context: int = 10
    """steps filtered with the posterior before an open-loop rollout"""
    open_loop_horizon: int = 15
    """H: open-loop steps predicted with the prior along the real actions"""
    threads: int = 1
    """torch CPU threads for training and evaluation (1 is faster when other jobs share the CPU)"""
    timing_threads: tuple[int, ...] = (1, 2)
    """torch CPU thread counts timed for each preset"""
    device: str = "auto"
    """torch device"""
    seed: int = 0
    """seed of data collection and training"""
    data_cache: str = ""
    """.npz file holding the recorded rows: loaded if it exists (and matches the data arguments), else written"""
    output: str = "benchmarks/results/world_model.txt"
    """where the report is written"""
    presets: tuple[str, ...] = field(default=("default", "paper"))
    """presets timed"""


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])


# ----- data ---------------------------------------------------------------------------------------------------------


def safebev_available(env_id: str) -> bool:
    try:
        import gymnasium as gym

        import sb3_latent_safe.envs  # noqa: F401
    except ImportError:
        return False
    return env_id in gym.registry


class MixedDriver:
    """
    Per episode: uniform random actions (crashes, leaving the road), or the scripted route follower plus Gaussian
    noise, driving at the desired speed or 4 or 8 m/s above it (the faster ones tailgate: most SafeBEV costs).
    """

    SPEED_MARGINS = (0.5, -4.0, -8.0)
    NOISE_SCALES = (0.0, 0.2, 0.4)

    def __init__(self, env: Any, random_fraction: float):
        from sb3_latent_safe.envs.scripted import ScriptedDriver

        self.scripted = ScriptedDriver(env)
        self.space = env.action_space
        self.random_fraction = random_fraction
        self.mode, self.noise = "random", 0.0

    def on_reset(self, rng: np.random.Generator) -> None:
        self.mode = "random" if rng.random() < self.random_fraction else "scripted"
        self.scripted.speed_margin = float(rng.choice(self.SPEED_MARGINS))
        self.noise = float(rng.choice(self.NOISE_SCALES))

    def __call__(self, rng: np.random.Generator, previous: np.ndarray, obs: np.ndarray) -> np.ndarray:
        if self.mode == "random":
            return rng.uniform(self.space.low, self.space.high).astype(np.float32)
        action = self.scripted(obs) + self.noise * rng.normal(size=self.space.shape)
        return np.clip(action, self.space.low, self.space.high).astype(np.float32)


def collect(args: Args) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], str]:
    key = json.dumps([args.env_id, args.synthetic, args.train_steps, args.test_steps, args.random_driver_fraction, args.seed])
    if args.data_cache and os.path.exists(args.data_cache):
        with np.load(args.data_cache) as data:
            if str(data["key"]) == key:
                train = {k[6:]: data[k] for k in data.files if k.startswith("train_")}
                test = {k[5:]: data[k] for k in data.files if k.startswith("test_")}
                return train, test, str(data["source"]) + f" (loaded from {args.data_cache})"
    train, test, source = _record(args)
    if args.data_cache:
        arrays = {f"train_{k}": v for k, v in train.items()} | {f"test_{k}": v for k, v in test.items()}
        np.savez(args.data_cache, key=np.array(key), source=np.array(source), **arrays)
    return train, test, source


def _record(args: Args) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], str]:
    if not args.synthetic and safebev_available(args.env_id):
        import gymnasium as gym

        rows = []
        for n_steps, seed in ((args.train_steps, args.seed), (args.test_steps, args.seed + 10_000)):
            env = gym.make(args.env_id)
            driver = MixedDriver(env, args.random_driver_fraction)
            rows.append(record_rows(env, n_steps, seed, driver=driver, on_reset=driver.on_reset))
            env.close()
        source = (
            f"{args.env_id} (SafeBEV, rgb mode); per episode a random driver (probability {args.random_driver_fraction}) or "
            f"the scripted driver at speed margin {MixedDriver.SPEED_MARGINS} m/s, action noise {MixedDriver.NOISE_SCALES}"
        )
    else:
        env = SyntheticBEVEnv()
        rows = [record_rows(env, args.train_steps, args.seed), record_rows(env, args.test_steps, args.seed + 10_000)]
        source = "synthetic generator (tests/synthetic_env.py: SyntheticBEVEnv), smooth random driver"
        if not args.synthetic:
            source += f" ({args.env_id} not importable)"
    return rows[0], rows[1], source


def describe(rows: dict[str, np.ndarray]) -> str:
    episodes = int(rows["is_first"].sum())
    real = ~rows["is_first"]
    return (
        f"{len(real)} rows, {episodes} episodes, {int(rows['is_terminal'].sum())} terminations, "
        f"cost rate {rows['costs'][real].mean():.3f}, reward mean {rows['rewards'][real].mean():.3f} "
        f"std {rows['rewards'][real].std():.3f}"
    )


def to_buffer(rows: dict[str, np.ndarray], device: th.device) -> SequenceReplayBuffer:
    n, *frame = rows["observations"].shape
    action_dim = rows["actions"].shape[1]
    buffer = SequenceReplayBuffer(
        n, spaces.Box(0, 255, tuple(frame), np.uint8), spaces.Box(-1, 1, (action_dim,), np.float32), device=device
    )
    for t in range(n):
        buffer.add(*(rows[k][t : t + 1] for k in ("observations", "actions", "rewards", "costs", "is_first", "is_terminal")))
    return buffer


# ----- speed --------------------------------------------------------------------------------------------------------


def time_preset(preset: str, obs_shape: tuple[int, ...], args: Args, queue: Any) -> None:
    """Runs in its own process: seconds per update (wall and CPU) per thread count, imagined steps/s, peak memory."""
    th.manual_seed(args.seed)
    device = get_device(args.device)
    obs_space = spaces.Box(0, 255, obs_shape, np.uint8)
    model = LatentWorldModel(obs_space, spaces.Box(-1, 1, (2,), np.float32), preset=preset, device=device)
    optimizer = model.make_optimizer()
    result: dict[str, Any] = {"parameters": sum(p.numel() for p in model.parameters())}
    batch_size = args.batch_size
    for threads in args.timing_threads:
        th.set_num_threads(threads)
        for length in args.timing_chunk_lengths:
            gen = th.Generator().manual_seed(length)
            frames = (th.rand(batch_size, length, *obs_shape, generator=gen) < 0.05).to(th.uint8) * 255
            batch = SequenceBatch(
                frames,
                th.rand(batch_size, length, 2, generator=gen) * 2 - 1,
                th.randn(batch_size, length, generator=gen),
                (th.rand(batch_size, length, generator=gen) < 0.1).float(),
                th.zeros(batch_size, length, dtype=th.bool),
                th.zeros(batch_size, length, dtype=th.bool),
            )
            batch = SequenceBatch(*(x.to(device) for x in batch))
            wall, cpu = [], []
            for i in range(args.timing_updates + 2):
                start, start_cpu = time.perf_counter(), time.process_time()
                _, posterior = model.update(batch, optimizer)
                if device.type == "cuda":
                    th.cuda.synchronize()
                if i >= 2:
                    wall.append(time.perf_counter() - start)
                    cpu.append(time.process_time() - start_cpu)
            result[f"update_T{threads}_L{length}"] = (float(np.median(wall)), float(np.min(wall)), float(np.median(cpu)))
    # imagination from every posterior state of the last batch, the policy a small MLP, with the first thread count
    th.set_num_threads(args.timing_threads[0])
    actor = th.nn.Sequential(th.nn.Linear(model.feature_dim, 64), th.nn.ELU(), th.nn.Linear(64, 2), th.nn.Tanh()).to(device)
    n_starts = posterior.belief.shape[0] * posterior.belief.shape[1]
    with th.no_grad():
        model.rssm.imagine(posterior, actor, args.imagine_horizon)
        times = []
        for _ in range(3):
            start = time.perf_counter()
            states, _ = model.rssm.imagine(posterior, actor, args.imagine_horizon)
            feat = model.features(states)
            model.reward(feat), model.cost_probability(feat), model.continuation_probability(feat)
            if device.type == "cuda":
                th.cuda.synchronize()
            times.append(time.perf_counter() - start)
    result["imagine"] = (n_starts, n_starts * args.imagine_horizon / float(np.median(times)))
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if device.type == "cuda":
        result["peak_cuda_mib"] = th.cuda.max_memory_allocated() / 2**20
    queue.put(result)


def time_presets(obs_shape: tuple[int, ...], args: Args) -> dict[str, dict[str, Any]]:
    context = mp.get_context("spawn")
    results = {}
    for preset in args.presets:
        queue = context.Queue()
        process = context.Process(target=time_preset, args=(preset, obs_shape, args, queue))
        process.start()
        results[preset] = queue.get()
        process.join()
    return results


# ----- quality ------------------------------------------------------------------------------------------------------


def train(model: LatentWorldModel, buffer: SequenceReplayBuffer, args: Args, log: Any) -> float:
    optimizer = model.make_optimizer()
    start = time.perf_counter()
    for i in range(args.updates):
        metrics, _ = model.update(buffer.sample(args.batch_size, args.chunk_length), optimizer)
        if (i + 1) % max(args.updates // 6, 1) == 0:
            keys = ("recon_loss", "kl", "reward_loss", "cost_loss", "cont_loss")
            log(
                f"  update {i + 1:5d} ({time.perf_counter() - start:6.0f} s): "
                + ", ".join(f"{k} {metrics[k]:.4g}" for k in keys)
            )
    return time.perf_counter() - start


def episodes(rows: dict[str, np.ndarray]) -> list[slice]:
    starts = [*np.flatnonzero(rows["is_first"]), len(rows["is_first"])]
    return [slice(a, b) for a, b in zip(starts[:-1], starts[1:], strict=False) if b - a > 1]


@th.no_grad()
def evaluate(model: LatentWorldModel, rows: dict[str, np.ndarray], train_reward_mean: float, args: Args) -> dict[str, float]:
    """Filter each held-out episode with the posterior (means), then score the reconstructions and the heads."""
    model.eval()
    device = model.device
    sq_err, veh_pred, veh_true, rewards, reward_pred, costs, cost_prob = [], [], [], [], [], [], []
    ol_reward_err = np.zeros(args.open_loop_horizon)
    ol_counts = np.zeros(args.open_loop_horizon)
    ol_cost_prob: list[list[float]] = [[] for _ in range(args.open_loop_horizon)]
    ol_cost_true: list[list[float]] = [[] for _ in range(args.open_loop_horizon)]
    for episode in episodes(rows):
        obs = th.as_tensor(rows["observations"][episode], device=device)[None]  # (1, T, C, H, W)
        actions = th.as_tensor(rows["actions"][episode], device=device)[None]
        is_first = th.as_tensor(rows["is_first"][episode], device=device)[None]
        post, _ = model.rssm.observe(model.encode(obs), actions, is_first, sample=False)
        feat = model.features(post)[0]
        recon = th.sigmoid(model.decode(feat)) * 255.0  # (T, C, H, W)
        target = obs[0].float()
        sq_err.append(((recon - target) / 255.0).pow(2).mean((0, 2, 3)).cpu().numpy() * len(target))
        veh_pred.append((recon[:, 2] > 227.5).cpu().numpy())  # vehicles 255; pedestrians 200, obstacles 150
        veh_true.append((obs[0, :, 2] == 255).cpu().numpy())
        real = slice(1, None)  # row 0 is the is_first row of the episode
        rewards.append(rows["rewards"][episode][real])
        costs.append(rows["costs"][episode][real])
        reward_pred.append(model.reward(feat)[real].cpu().numpy())
        cost_prob.append(model.cost_probability(feat)[real].cpu().numpy())
        # open loop: from the posterior at step k, the prior along the real actions a_k .. a_{k+H-1}
        length = feat.shape[0]
        horizon = args.open_loop_horizon
        for k in range(args.open_loop_context - 1, length - 1, horizon):
            state = post.map(lambda x, k=k: x[0, k : k + 1])
            for h in range(min(horizon, length - 1 - k)):
                t = k + 1 + h
                state = model.rssm.img_step(state, actions[0, t : t + 1], sample=False)
                f = model.features(state)
                ol_reward_err[h] += abs(float(model.reward(f)) - rows["rewards"][episode][t])
                ol_counts[h] += 1
                ol_cost_prob[h].append(float(model.cost_probability(f)))
                ol_cost_true[h].append(rows["costs"][episode][t])
    n_frames = sum(len(p) for p in veh_pred)
    channel_mse = np.sum(sq_err, axis=0) / n_frames
    rewards, reward_pred = np.concatenate(rewards), np.concatenate(reward_pred)
    costs, cost_prob = np.concatenate(costs), np.concatenate(cost_prob)
    result = {
        "frames": n_frames,
        "recon_mse": float(channel_mse.mean()),
        "recon_mse_per_channel": [float(x) for x in channel_mse],
        "vehicle_iou": binary_iou(np.concatenate(veh_pred), np.concatenate(veh_true)),
        "vehicle_pixel_fraction": float(np.concatenate(veh_true).mean()),
        "reward_mae": float(np.abs(reward_pred - rewards).mean()),
        "reward_rmse": float(np.sqrt(np.mean((reward_pred - rewards) ** 2))),
        "reward_mae_constant": float(np.abs(train_reward_mean - rewards).mean()),
        "cost_auc": roc_auc(cost_prob, costs),
        "cost_rate": float(costs.mean()),
        "cost_brier": float(np.mean((cost_prob - costs) ** 2)),
        "cost_brier_constant": float(np.mean((costs.mean() - costs) ** 2)),
        "open_loop_reward_mae": [float(x) for x in ol_reward_err / np.maximum(ol_counts, 1)],
        "open_loop_cost_auc": [roc_auc(p, y) for p, y in zip(ol_cost_prob, ol_cost_true, strict=True)],
        "open_loop_cost_brier": [
            float(np.mean((np.subtract(p, y)) ** 2)) for p, y in zip(ol_cost_prob, ol_cost_true, strict=True)
        ],
        "open_loop_counts": [int(x) for x in ol_counts],
    }
    return result


# ----- report -------------------------------------------------------------------------------------------------------


def main() -> None:
    args = parse_args()
    th.set_num_threads(args.threads)
    lines: list[str] = []

    def log(line: str = "") -> None:
        print(line, flush=True)
        lines.append(line)

    started = time.perf_counter()
    log(f"$ python {shlex.join(sys.argv)}")
    log(
        f"date {time.strftime('%Y-%m-%d %H:%M:%S')}, torch {th.__version__}, python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs, torch threads {args.threads}, device {args.device}"
    )
    log(f"load average at start (other jobs share this machine): {os.getloadavg()[0]:.2f}")
    log()

    train_rows, test_rows, source = collect(args)
    log(f"data: {source}; collected in {time.perf_counter() - started:.0f} s")
    log(f"  train: {describe(train_rows)}")
    log(f"  test:  {describe(test_rows)}")
    obs_shape = tuple(train_rows["observations"].shape[1:])
    log(f"  frames {obs_shape} uint8")
    log()

    log(
        f"== speed (B={args.batch_size}; median of {args.timing_updates} updates after 2 warm-ups: wall s/update "
        "[fastest], CPU s/update, frames/s; each preset in its own process) =="
    )
    timing = time_presets(obs_shape, args)
    for preset, result in timing.items():
        log(
            f"{preset}: {result['parameters']:,} parameters, peak RSS {result['peak_rss_mib']:.0f} MiB"
            + (f", peak CUDA {result['peak_cuda_mib']:.0f} MiB" if "peak_cuda_mib" in result else "")
        )
        for threads in args.timing_threads:
            for length in args.timing_chunk_lengths:
                median, low, cpu = result[f"update_T{threads}_L{length}"]
                fps = args.batch_size * length / median
                log(
                    f"  threads {threads}, L={length:3d}: {median:.3f} s/update [{low:.3f}], CPU {cpu:.3f} s, "
                    f"{fps:,.0f} frames/s"
                )
        n_starts, rate = result["imagine"]
        log(
            f"  imagination ({args.timing_threads[0]} thread): {rate:,.0f} imagined steps/s "
            f"({n_starts} starts x H={args.imagine_horizon}, heads included, no grad)"
        )
    log()

    th.manual_seed(args.seed)
    np.random.seed(args.seed)
    device = get_device(args.device)
    buffer = to_buffer(train_rows, device)
    overrides = json.loads(args.world_model_kwargs)
    train_reward_mean = float(train_rows["rewards"][~train_rows["is_first"]].mean())
    runs = [("", overrides)]
    if args.compare_recon_loss:
        runs.append((f" (recon_loss={args.compare_recon_loss})", {**overrides, "recon_loss": args.compare_recon_loss}))
    quality = {}
    for suffix, kwargs in runs:
        th.manual_seed(args.seed)
        model = LatentWorldModel(
            buffer.observation_space, buffer.action_space, preset=args.eval_preset, device=device, **kwargs
        )
        log(
            f"== quality{suffix}: preset {args.eval_preset!r} overrides {kwargs}, {args.updates} updates at "
            f"B={args.batch_size}, L={args.chunk_length} =="
        )
        seconds = train(model, buffer, args, log)
        log(f"  trained in {seconds:.0f} s ({seconds / max(args.updates, 1):.3f} s/update)")
        result = evaluate(model, test_rows, train_reward_mean, args)
        quality[suffix] = result
        log(f"held-out ({result['frames']} frames, posterior means):")
        log(
            f"  reconstruction MSE (pixels in [0, 1]): {result['recon_mse']:.5f}, per channel "
            + ", ".join(f"{x:.5f}" for x in result["recon_mse_per_channel"])
        )
        log(
            f"  vehicle-layer IoU (channel 2 == 255): {result['vehicle_iou']:.3f} "
            f"(vehicles cover {result['vehicle_pixel_fraction']:.4%} of the pixels)"
        )
        log(
            f"  reward: MAE {result['reward_mae']:.4f}, RMSE {result['reward_rmse']:.4f} "
            f"(predicting the train mean: MAE {result['reward_mae_constant']:.4f})"
        )
        log(
            f"  cost head: ROC-AUC {result['cost_auc']:.3f} (cost rate {result['cost_rate']:.3f}), Brier "
            f"{result['cost_brier']:.4f} (constant rate: {result['cost_brier_constant']:.4f})"
        )
        log(f"  open loop ({args.open_loop_context} context steps, then the prior along the real actions):")
        log("     h  reward MAE  cost AUC  cost Brier  windows")
        for h in sorted({0, 1, 2, 4, 9, args.open_loop_horizon - 1} & set(range(args.open_loop_horizon))):
            log(
                f"    {h + 1:2d}  {result['open_loop_reward_mae'][h]:10.4f}  {result['open_loop_cost_auc'][h]:8.3f}  "
                f"{result['open_loop_cost_brier'][h]:10.4f}  {result['open_loop_counts'][h]:7d}"
            )
        log()

    default = timing.get("default")
    log("== targets ==")
    if default is not None and 32 in args.timing_chunk_lengths:
        for threads in args.timing_threads:
            seconds = default[f"update_T{threads}_L32"][0]
            verdict = "met" if seconds <= 0.5 else "NOT met"
            log(
                f"default preset <= 0.5 s/update at B={args.batch_size}, L=32, {threads} thread(s): "
                f"{seconds:.3f} s -> {verdict}"
            )
    auc = quality[""]["cost_auc"]
    log(f"cost-head ROC-AUC >= 0.9 held out: {auc:.3f} -> {'met' if auc >= 0.9 else 'NOT met'}")
    log(f"load average at end: {os.getloadavg()[0]:.2f}; total {time.perf_counter() - started:.0f} s")

    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as file:
        file.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
