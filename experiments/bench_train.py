"""End-to-end training throughput at the Table 1 update schedule (16,384 steps per update,
minibatch 256, 10 epochs: 640 gradient steps per update), with and without torch.compile,
and what the two networks alone cost per gradient step (the floor under any PPO loss).

    python experiments/bench_train.py [--updates 8] [--mode centralized]
    python experiments/bench_train.py --mode ctde --n-swimmers 2 3 [--repeats 3]

Each setting trains in a fresh process (`python -m marl.train`, evaluation off) and reports
the median over its updates after the first (which holds the compilation) of the env steps
per second that the run itself logs (collection and update, the whole loop). Then two runs
side by side, with one thread each (the default) and with all cores each, against one alone.
With ``--n-swimmers``, only the end-to-end rate (compiled, one thread) for each swimmer count,
the counts alternated ``--repeats`` times, medians, each against the first count.

    python experiments/bench_train.py --replicas 2 5 10 [--mode ctde] [--n-swimmers 3] [--threads 2]

trains K seeds as replicas in one process (``marl.train --seeds``, ``--threads`` threads,
default every core), and K seeds in each of two processes with one thread each, against
today's best use of the machine, two single-seed runs side by side with one thread each, and
prints seed-steps per second (every replica's steps) of each, the median over the updates
after the first, and their ratio.

    python experiments/bench_train.py --profile 5 [--mode ctde] [--n-swimmers 3]

profiles the gradient steps of K replicas (``marl.train --seeds``, one thread, in this
process, two updates): torch.profiler's table of 60 steps of the second update (after the
compilation) by self time, the median step and its share per replica.

    python experiments/bench_train.py --collection [--repeats 3]

times the pieces of a run outside its gradient steps, in this process on one thread:
microseconds per step of TorchRL's collector with the run's policy (`models.sampler`) for
centralized and ctde, from one env (``--preset paper``) and from 64 systems (medians over
``--repeats`` batches, at least 3, after a first), and seconds per training-time evaluation
(`evaluate_policy`, the defaults: a 4096-step deterministic replay and 8 stochastic ones).
Run it from two checkouts alternately (``PYTHONPATH=<checkout>``) to compare code.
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

import torch

ROOT = Path(__file__).resolve().parents[1]


def start(mode: str, updates: int, compile_: bool, out: Path, extra: tuple = ()) -> subprocess.Popen:
    """A short run of `marl.train` (evaluation off) in its own process."""
    cmd = [sys.executable, "-m", "marl.train", "--mode", mode, "--total-steps", str(16384 * updates),
           "--eval-every", str(10**9), "--compile", str(compile_).lower(), "--out", str(out), *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, out: Path) -> tuple[float, float]:
    """(median env steps/s, median collection steps/s) over the updates after the first."""
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"training failed ({proc.returncode}): {err[-2000:]}")
    rows = list(csv.DictReader((out / "metrics.csv").open()))[1:]
    med = lambda k: statistics.median(float(r[k]) for r in rows)
    return med("perf/env_steps_per_s"), med("perf/collect_steps_per_s")


def run(mode: str, updates: int, compile_: bool, extra: tuple = ()) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        return finish(start(mode, updates, compile_, out, extra), out)


def side_by_side(mode: str, updates: int, extra: tuple = ()) -> list[float]:
    """Env steps/s of two default runs started together (each against the other's load)."""
    with tempfile.TemporaryDirectory() as tmp:
        outs = [Path(tmp) / f"run{i}" for i in range(2)]
        procs = [start(mode, updates, True, out, extra) for out in outs]
        return [finish(p, out)[0] for p, out in zip(procs, outs)]


def networks_alone(compile_: bool, steps: int = 640, obs_encoding: str | None = None) -> float:
    """Milliseconds per gradient step of the run's own two networks (by default radial-basis
    gap features; ``obs_encoding="raw"`` is Table 1's plain observation; 128-128-64 tanh
    MLPs) on minibatches of 256, with a stand-in loss and the run's optimizer and clipping: no
    distribution, no TensorDict, no PPO terms."""
    import dataclasses

    from marl import algorithms, ppo
    from marl.train_config import TrainConfig, swimmer_config

    cfg = TrainConfig()
    cfg = dataclasses.replace(cfg, obs_encoding=cfg.obs_encoding if obs_encoding is None else obs_encoding)
    actor, critic = algorithms.make(cfg, swimmer_config(cfg)).networks()
    anet, cnet = actor.module[0].module, critic.module
    params = list(anet.parameters()) + list(cnet.parameters())
    optim = ppo.make_optimizer(params, cfg.learning_rate, compile_)
    x, a, target = torch.rand(16384, 5), torch.randint(0, 8, (16384,)), torch.randn(16384, 1)

    def losses(x, a, target):
        logp = torch.log_softmax(anet(x), -1).gather(-1, a[:, None])
        return -logp.mean() + ((cnet(x) - target) ** 2).mean()

    def update():
        torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=True)
        optim.step()

    if compile_:
        losses, update = torch.compile(losses), torch.compile(update)

    def step(idx):
        optim.zero_grad(set_to_none=True)
        losses(x[idx], a[idx], target[idx]).backward()
        update()

    for _ in range(3):
        step(torch.randperm(16384)[:256])
    t0 = time.perf_counter()
    for _ in range(steps):
        step(torch.randperm(16384)[:256])
    return (time.perf_counter() - t0) / steps * 1e3


def collection_step_us(mode: str, n_envs: int, repeats: int) -> float:
    """Microseconds per collector step (one step of all `n_envs` systems) of TorchRL's
    `Collector` over the run's env with `models.sampler(actor)`, as `marl.train` builds them
    at ``--preset paper --n-envs n_envs`` (untrained actor); the median over `repeats`
    batches after a first."""
    import dataclasses

    from torchrl.collectors import Collector

    from marl import algorithms
    from marl.torchrl_env import SwimmerEnv
    from marl.train_config import parse_args, swimmer_config

    cfg = parse_args(["--preset", "paper", "--mode", mode, "--n-envs", str(n_envs)]).configs[0]
    sc = swimmer_config(cfg)
    algorithm = algorithms.make(cfg, sc)
    env = SwimmerEnv(batch_size=n_envs, seed=0, joint_action=algorithm.joint_action,
                     **{**dataclasses.asdict(sc), "max_steps": cfg.train_episode_steps})
    actor, _ = algorithm.networks()
    steps = 4096 if n_envs == 1 else 256
    collector = Collector(env, algorithm.collection_policy(actor), frames_per_batch=steps * n_envs, total_frames=-1,
                          track_traj_ids=False, auto_register_policy_transforms=False)
    batches = iter(collector)
    next(batches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        next(batches)
        times.append((time.perf_counter() - t0) / steps * 1e6)
    collector.shutdown()
    return statistics.median(times)


def evaluation_s(mode: str) -> float:
    """Seconds of one training-time evaluation (`marl.evaluate.evaluate_policy`, the default
    settings) of an untrained actor."""
    from marl import algorithms
    from marl.evaluate import evaluate_policy
    from marl.train_config import parse_args, swimmer_config

    cfg = parse_args(["--mode", mode]).configs[0]
    algorithm = algorithms.make(cfg, swimmer_config(cfg))
    actor, _ = algorithm.networks()
    t0 = time.perf_counter()
    evaluate_policy(algorithm, actor, 0)
    return time.perf_counter() - t0


def replicas_against_pairs(mode: str, updates: int, n: int, counts: list[int], threads: int) -> None:
    """Seed-steps/s of K replicas in one process against two single-seed runs side by side."""
    common = ("--n-swimmers", str(n))
    with tempfile.TemporaryDirectory() as tmp:
        outs = [Path(tmp) / f"single{i}" for i in range(2)]
        procs = [start(mode, updates, True, out, (*common, "--seed", str(i))) for i, out in enumerate(outs)]
        pair = sum(finish(p, out)[0] for p, out in zip(procs, outs))
    print(f"{mode}, N = {n}: two single-seed runs side by side, one thread each: {pair:7.0f} seed-steps/s together", flush=True)
    for k in counts:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "group"
            proc = start(mode, updates, True, out, (*common, "--seeds", f"0-{k - 1}", "--threads", str(threads)))
            rate = finish(proc, out / f"{mode}-n{n}-s0")[0]
        print(f"{mode}, N = {n}: {k:2d} replicas in one process, {threads} threads: {rate:7.0f} seed-steps/s ({rate / pair:.2f}x the pair)", flush=True)
        # The same machine as two processes of k replicas each, one thread each.
        with tempfile.TemporaryDirectory() as tmp:
            outs = [Path(tmp) / f"group{i}" for i in range(2)]
            procs = [start(mode, updates, True, out, (*common, "--seeds", f"{i * k}-{i * k + k - 1}", "--threads", "1"))
                     for i, out in enumerate(outs)]
            both = sum(finish(p, out / f"{mode}-n{n}-s{i * k}")[0] for i, (p, out) in enumerate(zip(procs, outs)))
        print(f"{mode}, N = {n}: {k:2d} replicas in each of two processes, one thread each: {both:7.0f} seed-steps/s ({both / pair:.2f}x the pair)", flush=True)


def profile_gradient_steps(mode: str, n: int, k: int) -> None:
    """torch.profiler's view of 60 of K replicas' gradient steps in a real run (the second
    update's, after the compilation), and the median step over the second update."""
    import marl.ppo as ppo
    import marl.train.__main__ as train

    from marl.train_config import TrainConfig

    make, times = ppo.make_gradient_step, []
    c = TrainConfig()
    steps_per_update = c.steps_per_update // c.minibatch_size * c.epochs
    prof = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])

    def profiled(*a, **kw):
        step = make(*a, **kw)

        def timed(minibatches):
            i = len(times)
            if i == steps_per_update + 100:
                prof.__enter__()
            t0 = time.perf_counter()
            out = step(minibatches)
            times.append(time.perf_counter() - t0)
            if i == steps_per_update + 160:
                prof.__exit__(None, None, None)
            return out

        return timed

    ppo.make_gradient_step = profiled
    try:
        with tempfile.TemporaryDirectory() as tmp:
            train.main(["--mode", mode, "--n-swimmers", str(n), "--seeds", f"0-{k - 1}", "--threads", "1", "--total-steps",
                        str(2 * c.steps_per_update), "--eval-every", str(10**9), "--out", str(Path(tmp) / "runs")])
    finally:
        ppo.make_gradient_step = make
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    ms = statistics.median(times[steps_per_update:]) * 1e3
    print(f"{mode}, N = {n}, K = {k}, one thread: {ms:.2f} ms per gradient step (median of the second update), "
          f"{ms / k:.2f} ms per replica")


def compare_swimmer_counts(mode: str, updates: int, counts: list[int], repeats: int) -> None:
    """End-to-end and collection rates per swimmer count, counts alternated, medians."""
    rates: dict[int, list[tuple[float, float]]] = {n: [] for n in counts}
    for _ in range(repeats):
        for n in counts:
            rates[n].append(run(mode, updates, True, ("--n-swimmers", str(n))))
    print(f"{mode}, {updates} updates per run, compiled, one thread, medians of {repeats}:")
    base = statistics.median(r[0] for r in rates[counts[0]])
    for n in counts:
        total = statistics.median(r[0] for r in rates[n])
        collect = statistics.median(r[1] for r in rates[n])
        print(f"N = {n}: {total:7.0f} env steps/s end to end ({total / base:.2f}x N = {counts[0]}), "
              f"collection alone {collect:7.0f} steps/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--updates", type=int, default=8)
    ap.add_argument("--mode", default="centralized")
    ap.add_argument("--n-swimmers", type=int, nargs="+", help="compare these swimmer counts only")
    ap.add_argument("--repeats", type=int, default=1, help="runs per swimmer count (with --n-swimmers), batches (with --collection)")
    ap.add_argument("--collection", action="store_true", help="only the collector's step and the evaluation, in this process")
    ap.add_argument("--replicas", type=int, nargs="+", help="replica counts K to time against two single-seed runs side by side")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="threads of the replicated runs (default every core)")
    ap.add_argument("--profile", type=int, metavar="K", help="profile the gradient steps of K replicas")
    args = ap.parse_args()
    if args.profile:
        os.environ.setdefault("RAYON_NUM_THREADS", "1")
        for n in args.n_swimmers or [2]:
            profile_gradient_steps(args.mode, n, args.profile)
        return
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.collection:
        torch.set_num_threads(1)
        for mode in ("centralized", "ctde"):
            for n_envs in (1, 64):
                us = collection_step_us(mode, n_envs, max(args.repeats, 3))
                print(f"{mode:11s} collector step, {n_envs:2d} system(s): {us:7.0f} us ({n_envs * 1e6 / us:7.0f} env steps/s)", flush=True)
            print(f"{mode:11s} one training-time evaluation: {evaluation_s(mode):5.1f} s", flush=True)
        return
    if args.replicas:
        for n in args.n_swimmers or [2]:
            replicas_against_pairs(args.mode, args.updates, n, args.replicas, args.threads)
        return
    if args.n_swimmers:
        compare_swimmer_counts(args.mode, args.updates, args.n_swimmers, args.repeats)
        return
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.mode}, {args.updates} updates per run")
    for c in (False, True):
        total, collect = run(args.mode, args.updates, c)
        per_mb = (16384 / total - 16384 / collect) / 640 * 1e3
        print(f"compile={c!s:5}: {total:7.0f} env steps/s end to end, collection alone {collect:7.0f} steps/s, "
              f"~{per_mb:.2f} ms per gradient step")
    # Contention: two runs side by side on this machine, with the default one thread each and
    # with as many threads as there are cores (the old default).
    cores = str(os.cpu_count())
    for label, extra in (("--threads 1 (default)", ()), (f"--threads {cores}", ("--threads", cores))):
        alone = run(args.mode, args.updates, True, extra)[0]
        pair = side_by_side(args.mode, args.updates, extra)
        print(f"{label}: alone {alone:7.0f} env steps/s; two side by side {pair[0]:7.0f} and {pair[1]:7.0f} "
              f"({min(pair) / alone:.0%} and {max(pair) / alone:.0%} of alone)")
    for c in (False, True):
        ms = networks_alone(c)
        print(f"the two networks alone, compile={c!s:5}: {ms:.2f} ms per gradient step "
              f"(640 of them cap an update at {16384 / (640 * ms / 1e3):.0f} steps/s before any collection)")


if __name__ == "__main__":
    main()
