"""Record the reference env traces of ``tests/env_traces.py`` with the code on ``PYTHONPATH``.

Usage (reference: the commit before the env speed-ups, in a worktree)::

    git worktree add /tmp/ref <commit>
    PYTHONPATH=/tmp/ref python tests/data/make_env_traces.py tests/data/env_traces.json --seeds 0,1,2,3,4 --steps 500

With ``--env-ids A,B`` it records those scenarios only and replaces their traces in an existing FILE, keeping the
rest (LaneKeep's were recorded again when its road got a run-off beyond the route: see tests/data/README.md).

With ``--check FILE`` it records the same traces with the current code and compares them with FILE instead (the
slow, full check: every scenario, both drivers, every seed of the file, every step).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))

from env_traces import PORTABLE_NUMPY_ENV, WINDOW, all_traces, first_difference, numpy_is_portable  # noqa: E402

from sb3_latent_safe.envs import SCENARIOS  # noqa: E402

if not numpy_is_portable():  # numpy reads its CPU-feature switches at import: start again with them set
    os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **PORTABLE_NUMPY_ENV})

import sb3_latent_safe  # noqa: E402


def _commit(path: str) -> str:
    try:
        result = subprocess.run(["git", "-C", path, "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
        return result.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("path", help="JSON file to write (or, with --check, to compare with)")
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--check", action="store_true", help="compare the current code with the file instead")
    parser.add_argument("--env-ids", default="", help="record only these scenarios (comma-separated) into the existing file")
    args = parser.parse_args()
    package = os.path.dirname(os.path.dirname(os.path.abspath(sb3_latent_safe.__file__)))
    start = time.perf_counter()
    if args.check:
        if args.env_ids:
            raise SystemExit("--check compares every recorded trace: run it without --env-ids")
        with open(args.path) as handle:
            reference = json.load(handle)
        seeds = reference["seeds"]
        current = all_traces(seeds, reference["steps"], reference["window"], verbose=True)
        bad = {key: first_difference(reference["traces"][key], value, reference["window"]) for key, value in current.items()}
        bad = {key: why for key, why in bad.items() if why is not None}
        print(f"code {package} ({_commit(package)}) against {args.path} (commit {reference['commit']}): "
              f"{len(current)} traces x {reference['steps']} steps, {len(bad)} differ, {time.perf_counter() - start:.0f} s")
        for key, why in bad.items():
            print(f"  {key}: {why}")
        sys.exit(1 if bad else 0)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.env_ids:
        env_ids = args.env_ids.split(",")
        unknown = sorted(set(env_ids) - set(SCENARIOS))
        if unknown:
            raise SystemExit(f"--env-ids: unknown scenario ids {unknown}; the recorded ones are {sorted(SCENARIOS)}")
        with open(args.path) as handle:
            data = json.load(handle)
        if (data["seeds"], data["steps"], data["window"]) != (seeds, args.steps, WINDOW):
            raise SystemExit(
                f"{args.path} has seeds {data['seeds']} x {data['steps']} steps: record with the same --seeds and --steps"
            )
        data["traces"].update(all_traces(seeds, args.steps, WINDOW, verbose=True, env_ids=env_ids))
        data.setdefault("recorded_again", {}).update({env_id: _commit(package) for env_id in env_ids})
        with open(args.path, "w") as handle:
            json.dump(data, handle, indent=0, sort_keys=True)
            handle.write("\n")
        print(f"updated {args.path}: {', '.join(env_ids)} from {package} in {time.perf_counter() - start:.0f} s")
        return
    traces = all_traces(seeds, args.steps, WINDOW, verbose=True)
    data = {
        "commit": _commit(package),
        "numpy_env": PORTABLE_NUMPY_ENV,
        "seeds": seeds,
        "steps": args.steps,
        "window": WINDOW,
        "traces": traces,
    }
    with open(args.path, "w") as handle:
        json.dump(data, handle, indent=0, sort_keys=True)
        handle.write("\n")
    print(f"wrote {args.path}: {len(traces)} traces from {package} in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
