"""Environment throughput: the PettingZoo env, and the batched TorchRL env against the raw
batched kernel, for several batch sizes. Prints medians of repeated timings.

    python experiments/bench_env.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl.config import SwimmerConfig  # noqa: E402
from marl.env import parallel_env  # noqa: E402
from marl.torchrl_env import SwimmerEnv  # noqa: E402


def raw_kernel(b: int, steps: int, n_swimmers: int = 2) -> float:
    """System-steps per second of `TaskBatch.step` with random actions and resets of finished
    systems."""
    k = SwimmerConfig(n_swimmers=n_swimmers).task_batch(b, 0)
    acts = np.random.default_rng(0).integers(0, 3, (steps, b, n_swimmers))
    t0 = time.perf_counter()
    for t in range(steps):
        res = k.step(acts[t])
        done = res.terminated | res.truncated
        if done.any():
            k.reset(done)
    return b * steps / (time.perf_counter() - t0)


def torchrl_env(b: int, steps: int) -> float:
    """Frames per second of `SwimmerEnv.step_and_maybe_reset`, the collectors' call."""
    env = SwimmerEnv(batch_size=b)
    acts = torch.randint(0, 3, (steps, b, 2))
    td = env.reset()
    t0 = time.perf_counter()
    for t in range(steps):
        td["swimmer", "action"] = acts[t]
        _, td = env.step_and_maybe_reset(td)
    return b * steps / (time.perf_counter() - t0)


def pettingzoo(steps: int, sample: bool) -> float:
    """Steps per second of the PettingZoo env with random actions (pre-drawn or sampled)."""
    env = parallel_env()
    env.reset(seed=0)
    acts = np.random.default_rng(0).integers(0, 3, (steps, 2)).tolist()
    names = env.possible_agents
    t0 = time.perf_counter()
    for t in range(steps):
        if not env.agents:
            env.reset()
        if sample:
            env.step({a: env.action_space(a).sample() for a in names})
        else:
            env.step({names[0]: acts[t][0], names[1]: acts[t][1]})
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    med = lambda f: statistics.median(f() for _ in range(args.repeats))
    SwimmerConfig().task_batch(1, 0)  # build the step table before timing
    print(f"torch threads {torch.get_num_threads()}, repeats {args.repeats}, medians")
    pz = med(lambda: pettingzoo(20_000, sample=False))
    pz_s = med(lambda: pettingzoo(20_000, sample=True))
    raw1 = med(lambda: raw_kernel(1, 20_000))
    print(f"PettingZoo env, pre-drawn random actions: {pz:10.0f} steps/s ({1e6 / pz:.1f} us/step)")
    print(f"PettingZoo env, action_space.sample():    {pz_s:10.0f} steps/s ({1e6 / pz_s:.1f} us/step)")
    print(f"raw kernel, batch of 1:                   {raw1:10.0f} steps/s ({1e6 / raw1:.1f} us/step)")
    print(f"PettingZoo step overhead over the kernel: {1e6 / pz - 1e6 / raw1:.1f} us/step")
    print(f"{'B':>6} {'TorchRL env frames/s':>22} {'raw kernel steps/s':>20} {'ratio':>7}")
    for b, steps in [(1, 3000), (64, 2000), (1024, 500)]:
        env_fps = med(lambda: torchrl_env(b, steps))
        raw = med(lambda: raw_kernel(b, steps))
        print(f"{b:>6} {env_fps:>22.0f} {raw:>20.0f} {raw / env_fps:>7.2f}")
    # Chains of three and four: no step table, every step integrated (collocation).
    for n in (3, 4):
        raw = med(lambda: raw_kernel(256, 100, n))
        print(f"raw kernel, 256 systems of {n} swimmers:   {raw:10.0f} system-steps/s")


if __name__ == "__main__":
    main()
