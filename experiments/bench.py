"""The project against what a researcher would use instead, in one table measured in one run:
the Rust kernel against the same physics in plain vectorized numpy (experiments/numpy_swimmers.py),
the envs, and training throughput of `marl.train` against Stable-Baselines3 PPO at the
paper's Table 1 settings. Medians over repeats; every ratio is computed within this run.

    pip install -e ".[train,bench]" && python experiments/bench.py [--repeats 3] [--updates 3] [--csv FILE]

Rows (steps are system-steps: one step of one system of two swimmers):
- kernel, one pair (`TaskBatch(1)`), and batched (`TaskBatch(1024)`, the kernel's thread pool);
- numpy physics at the same batch sizes (RK4 with 32 substeps, the fewest that keep it within
  1e-9 of the kernel per step from gaps of 5 radii up; 16 give 3e-9);
- the PettingZoo env (one system) and the batched TorchRL env (1024 systems);
- training: `marl.train --preset paper` (Table 1: one env, 16,384 steps per update, minibatch
  256, 10 epochs) for centralized and ctde, and the project's default (64 systems), each the
  whole loop (collection and update) as the run logs it; SB3 PPO with Table 1's settings
  (same networks, tanh, one env) on the project's `JointActionEnv` (Rust physics), timed per
  update after the first; the collection alone of marl.train's and SB3's one-env runs; the
  same update from 64 systems of 256 steps (Table 1 does not fix the number of
  environments): `marl.train --preset paper --n-envs 64` against SB3 PPO on SB3's
  `DummyVecEnv` of 64 `JointActionEnv`; the floor of any Table 1 update, the two networks
  alone (`bench_train.networks_alone`, 640 gradient steps per 16,384 env steps) as a cap on
  env steps/s; SB3 PPO on the numpy physics, timed over a shorter rollout with its update's
  cost taken from the Rust run (a Table 1 update on numpy collects for minutes); BenchMARL's
  MAPPO with its default configs (6,000 frames per iteration over 10 systems) on the same
  task, run in its own virtualenv (``--benchmarl-python``, default
  .venv-benchmarl/bin/python: the command that makes it is in experiments/benchmarl_swimmers.py),
  timed per iteration after the first (collection and training, as BenchMARL's own timers log
  them), against `marl.train --mode ctde` (the default: 64 systems). Without that virtualenv
  the BenchMARL row is left out, and the table says so.

Every trainer gets the same torch threads, ``--threads`` (default 1, marl.train's default).
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from bench_env import pettingzoo, raw_kernel, torchrl_env  # noqa: E402
from numpy_swimmers import NumpyJointEnv, NumpySwimmers  # noqa: E402

from sb3_swimmers import POLICY_KWARGS, TABLE1  # noqa: E402


VEC = 64  # systems of the batched Table 1 rows (marl.train's default batch)


def numpy_physics(b: int, steps: int, substeps: int = 32) -> float:
    """System-steps per second of `NumpySwimmers.step` with random actions (far from contact:
    a researcher's plain loop, no resets needed over these few steps)."""
    rng = np.random.default_rng(0)
    sw = NumpySwimmers(rng.uniform(15, 25, (b, 1)), rng.random((b, 2, 2)) < 0.5, substeps=substeps)
    acts = rng.integers(0, 3, (steps, b, 2))
    t0 = time.perf_counter()
    for t in range(steps):
        sw.step(acts[t])
    return b * steps / (time.perf_counter() - t0)


def sb3_ppo(make_env, updates: int, n_steps: int = TABLE1["n_steps"], n_envs: int = 1) -> tuple[float, float]:
    """(env steps/s of the whole PPO loop, collection-only steps/s), medians over the updates
    after the first, for SB3 PPO at Table 1's settings on one env, or on SB3's `DummyVecEnv`
    of `n_envs` (then `n_steps` per env: n_envs x n_steps steps per update)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    class Clock(BaseCallback):
        def __init__(self):
            super().__init__()
            self.starts, self.ends = [], []

        def _on_rollout_start(self):
            self.starts.append(time.perf_counter())

        def _on_rollout_end(self):
            self.ends.append(time.perf_counter())

        def _on_step(self):
            return True

    kw = {**TABLE1, "n_steps": n_steps}
    env = make_env() if n_envs == 1 else make_vec_env(make_env, n_envs=n_envs, seed=0)
    model = PPO("MlpPolicy", env, policy_kwargs=POLICY_KWARGS, device="cpu", seed=0, verbose=0, **kw)
    clock = Clock()
    batch = n_steps * n_envs
    model.learn(batch * (updates + 1), callback=clock)
    whole = [batch / (b - a) for a, b in zip(clock.starts[1:-1], clock.starts[2:])] or [batch / (time.perf_counter() - clock.starts[-1])]
    collect = [batch / (e - s) for s, e in zip(clock.starts[1:], clock.ends[1:])]
    return statistics.median(whole), statistics.median(collect)


def benchmarl_mappo(python: Path, iterations: int, threads: int = 1) -> float:
    """Env steps/s (BenchMARL's frames: steps of one system) of BenchMARL MAPPO with its
    defaults on the swimmer task, on `threads` threads: the median over the iterations after
    the first of frames / (collection + training time), read from BenchMARL's own timers (its
    csv logger)."""
    per_batch = 6000  # BenchMARL's on_policy_collected_frames_per_batch default
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(python), str(ROOT / "experiments" / "benchmarl_swimmers.py"), "--algorithm", "mappo", "--seed", "0",
               "--frames", str(per_batch * (iterations + 1)), "--evaluation-interval", str(per_batch * (iterations + 2)),
               "--eval-steps", "8", "--final-eval-steps", "8", "--out", tmp]
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "RAYON_NUM_THREADS": str(threads)}
        done = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"BenchMARL run failed ({' '.join(cmd)}): {done.stderr.strip()[-2000:]}")

        def timer(name):
            (f,) = Path(tmp).glob(f"*/*/scalars/{name}.csv")
            return [float(row[1]) for row in csv.reader(f.open())]

        frames, collect, train = timer("counters_current_frames"), timer("timers_collection_time"), timer("timers_training_time")
        rates = [f / (c + t) for f, c, t in zip(frames, collect, train)][1:]
        if not rates:
            raise RuntimeError(f"BenchMARL logged {len(frames)} iterations; expected {iterations + 1}")
        return statistics.median(rates)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--updates", type=int, default=3, help="training updates timed per training row (after a first one)")
    ap.add_argument("--csv", type=Path, default=None, help="also write the table here")
    ap.add_argument("--no-training", action="store_true", help="only the physics and env rows")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads of every training row: marl.train --threads, SB3's torch.set_num_threads, "
                         "BenchMARL's OMP_NUM_THREADS (default 1, marl.train's default)")
    ap.add_argument("--benchmarl-python", type=Path, default=ROOT / ".venv-benchmarl" / "bin" / "python",
                    help="the python of BenchMARL's virtualenv (default .venv-benchmarl/bin/python)")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.updates < 1 or args.threads < 1:
        ap.error("--repeats, --updates and --threads must be >= 1")
    if not args.no_training and not args.benchmarl_python.is_file():
        print(f"note: no BenchMARL virtualenv at {args.benchmarl_python} (--benchmarl-python): its row is left out", flush=True)
    from marl.config import SwimmerConfig
    from marl.env import JointActionEnv

    SwimmerConfig().task_batch(1, 0)  # the step table, built before any timing
    med = lambda f: statistics.median(f() for _ in range(args.repeats))
    rows = []

    def row(what, value, unit, against=None, ratio_name=""):
        rows.append({"what": what, "value": round(value, 1), "unit": unit,
                     "ratio": round(value / against, 2) if against else "", "ratio_of": ratio_name})
        r = f"{value / against:9.1f}x {ratio_name}" if against else ""
        print(f"{what:58s} {value:12.0f} {unit:14s} {r}", flush=True)

    k1, n1 = med(lambda: raw_kernel(1, 20_000)), med(lambda: numpy_physics(1, 100))
    kb, nb = med(lambda: raw_kernel(1024, 300)), med(lambda: numpy_physics(1024, 10))
    row("kernel, one pair (TaskBatch(1))", k1, "steps/s", n1, "of numpy's one pair")
    row("numpy physics, one pair", n1, "steps/s")
    row("kernel, 1024 pairs (thread pool)", kb, "steps/s", nb, "of numpy's 1024")
    row("numpy physics, 1024 pairs (vectorized)", nb, "steps/s")
    row("PettingZoo env, one system", med(lambda: pettingzoo(20_000, sample=False)), "steps/s", k1, "of the kernel's one pair")
    row("TorchRL env, 1024 systems", med(lambda: torchrl_env(1024, 300)), "frames/s", kb, "of the kernel's 1024")
    jenv = JointActionEnv()
    jenv.reset(seed=0)
    t0, steps = time.perf_counter(), 5000
    for _ in range(steps):
        _, _, term, trunc, _ = jenv.step(int(np.random.randint(8)))
        if term or trunc:
            jenv.reset()
    row("JointActionEnv (Gymnasium, Rust), one system", steps / (time.perf_counter() - t0), "steps/s")
    nenv = NumpyJointEnv(substeps=32)
    nenv.reset(seed=0)
    t0, steps = time.perf_counter(), 200
    for _ in range(steps):
        nenv.step(int(np.random.randint(8)))
    row("NumpyJointEnv (Gymnasium, numpy), one system", steps / (time.perf_counter() - t0), "steps/s")
    if not args.no_training:
        import torch
        from bench_train import networks_alone, run as run_train

        # The same torch threads for every trainer: marl.train's runs get --threads, SB3 and
        # the networks' floor run in this process.
        torch.set_num_threads(args.threads)
        run = lambda mode, updates, compile_, extra=(): run_train(mode, updates, compile_, (*extra, "--threads", str(args.threads)))
        ours, ours_collect = {}, {}
        for mode in ("centralized", "ctde"):
            ours[mode], ours_collect[mode] = run(mode, args.updates + 1, True, ("--preset", "paper"))
        default = run("centralized", args.updates + 1, True)[0]
        sb3, sb3_collect = sb3_ppo(JointActionEnv, args.updates)
        # numpy: collection over a short rollout, the update's time as on Rust.
        _, np_collect = sb3_ppo(lambda: NumpyJointEnv(substeps=32), 1, n_steps=256)
        update_s = TABLE1["n_steps"] / sb3 - TABLE1["n_steps"] / sb3_collect
        np_whole = TABLE1["n_steps"] / (TABLE1["n_steps"] / np_collect + update_s)
        row("marl.train --mode centralized --preset paper (Table 1)", ours["centralized"], "env steps/s", sb3, "of SB3 PPO (Rust)")
        row("marl.train --mode ctde --preset paper (Table 1)", ours["ctde"], "env steps/s", sb3, "of SB3 PPO (Rust)")
        row("marl.train --mode centralized (default: 64 systems)", default, "env steps/s", sb3, "of SB3 PPO (Rust)")
        row("SB3 PPO, Table 1, JointActionEnv (Rust physics)", sb3, "env steps/s", np_whole, "of SB3 PPO (numpy)")
        row("SB3 PPO, Table 1, NumpyJointEnv (numpy physics)", np_whole, "env steps/s")
        # Where one env's time goes: the collection alone (the update is the same 640 steps).
        row("marl.train centralized --preset paper, collection alone", ours_collect["centralized"], "env steps/s", sb3_collect, "of SB3's collection (one env)")
        row("SB3 PPO, Table 1, one env, collection alone", sb3_collect, "env steps/s")
        # Table 1 does not fix the number of environments: the same update (16,384 steps, 64
        # minibatches of 256, 10 epochs) from 64 systems of 256 steps, SB3's DummyVecEnv of
        # 64 JointActionEnv against marl.train's batched env of 64.
        vec = f"--n-envs {VEC}: {VEC} x {TABLE1['n_steps'] // VEC} steps per update"
        ours_vec = {m: run(m, args.updates + 1, True, ("--preset", "paper", "--n-envs", str(VEC)))[0] for m in ("centralized", "ctde")}
        sb3_vec, _ = sb3_ppo(JointActionEnv, args.updates, n_steps=TABLE1["n_steps"] // VEC, n_envs=VEC)
        row(f"marl.train --mode centralized --preset paper {vec}", ours_vec["centralized"], "env steps/s", sb3_vec, f"of SB3 PPO (Rust, VecEnv of {VEC})")
        row(f"marl.train --mode ctde --preset paper {vec}", ours_vec["ctde"], "env steps/s", sb3_vec, f"of SB3 PPO (Rust, VecEnv of {VEC})")
        row(f"SB3 PPO, Table 1, DummyVecEnv of {VEC} JointActionEnv", sb3_vec, "env steps/s", sb3, "of SB3 PPO on one env")
        # The update's floor: Table 1's two networks alone (raw observation, stand-in loss,
        # the run's compiled optimizer step), 640 gradient steps per 16,384 env steps: torch
        # trains these networks at this schedule no faster, whatever the collection costs.
        floor_ms = statistics.median(networks_alone(True, obs_encoding="raw") for _ in range(args.repeats))
        cap = TABLE1["n_steps"] / (TABLE1["n_steps"] // TABLE1["batch_size"] * TABLE1["n_epochs"] * floor_ms / 1e3)
        row(f"update floor: the two networks alone ({floor_ms:.2f} ms per gradient step)", cap, "env steps/s", sb3_vec, f"of SB3 PPO (Rust, VecEnv of {VEC})")
        if args.benchmarl_python.is_file():
            default_ctde = run("ctde", args.updates + 1, True)[0]
            bm = benchmarl_mappo(args.benchmarl_python, args.updates, args.threads)
            row("marl.train --mode ctde (default: 64 systems)", default_ctde, "env steps/s", bm, "of BenchMARL MAPPO")
            row("BenchMARL MAPPO (its defaults, 10 systems)", bm, "env steps/s")
    if args.csv is not None:
        from marl.io import write_csv

        write_csv(args.csv, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
