"""PPO for the swimmer task: the paper's centralized agent, CTDE (MAPPO) and IPPO.

    python -m marl.train --mode centralized            # the paper's agent (joint actions)
    python -m marl.train --mode ctde                   # per-swimmer actors, critic on the joint state
    python -m marl.train --mode ippo                   # per-swimmer actors and critics
    python -m marl.train --preset paper ...            # exactly Table 1 of the paper
    python -m marl.train --resume RUN_DIR [--total-steps N]

Every `TrainConfig` field is a flag (``--learning-rate 3e-4``, ``--hidden 128,128,64``, ...).
A run folder (``--out``, default ``runs/<mode>-<timestamp>``) holds config.json, metrics.csv,
eval.csv, TensorBoard events under tb/, last.pt (everything needed to resume) and best.pt (the
best evaluated policy), each written atomically. The loop is TorchRL's: a `Collector` over
the batched Rust env, GAE under no_grad, epochs x minibatches of `ClipPPOLoss` (centralized)
or `MAPPOLoss` / `IPPOLoss`, a clipped Adam step; the loss and the update are compiled with
torch.compile unless ``--compile false``.

The pieces live beside it: `marl.train_config` (the settings and this command line),
`marl.ppo` (losses, estimators, optimizer, gradient step), `marl.run_folder` (checkpoints,
CSVs, loading a trained policy) and `marl.evaluate` (the replays from the paper's start).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.envs import RewardScaling, TransformedEnv

from marl import models
from marl.evaluate import evaluate_policy
from marl.io import atomic_write_text, remove_stale_temps
from marl.ppo import EpisodeTracker, build_loss, load_optimizer_state, make_estimator, make_gradient_step, make_optimizer, make_schedule, policy_entropy
from marl.run_folder import load_checkpoint, load_module_state, module_state, record_provenance, save_checkpoint, write_csv
from marl.shaping import PotentialShaping
from marl.torchrl_env import SwimmerEnv, stack_observations
from marl.train_config import TrainConfig, parse_args, swimmer_config


class _NoProfilerNotes(logging.Filter):
    """TorchRL's losses mark their forward with torch.profiler.record_function, which
    torch.compile ignores with a one-time note that lands in the middle of the progress bar."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "will be ignored" not in record.getMessage()


logging.getLogger("torch._dynamo.variables.ctx_manager").addFilter(_NoProfilerNotes())


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: bool = True) -> dict:
    """Runs (or continues) one training run in `run_dir`; returns the last metrics row."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    run_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(run_dir)  # left by a run killed (kill -9) during a write
    # Before the kernel's pool starts (the first env builds the step table on it).
    os.environ.setdefault("RAYON_NUM_THREADS", str(cfg.threads))
    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    sc = swimmer_config(cfg)
    torch.manual_seed(cfg.seed)
    env_kwargs = {**dataclasses.asdict(sc), "max_steps": cfg.train_episode_steps}
    base_env = SwimmerEnv(batch_size=cfg.n_envs, seed=cfg.seed, joint_action=(cfg.mode == "centralized"), **env_kwargs)
    env = base_env
    if cfg.shaping_coef:
        env = TransformedEnv(env, PotentialShaping(cfg.shaping_coef, cfg.gamma, cfg.n_swimmers))
    if cfg.reward_scale != 1.0:
        env = TransformedEnv(env, RewardScaling(0.0, cfg.reward_scale, in_keys=list(base_env.reward_keys)))
    env = stack_observations(env, cfg.obs_frames)
    actor, critic = models.build_for(cfg, sc)
    actor, critic = actor.to(device), critic.to(device)
    loss = build_loss(cfg, actor, critic).to(device)
    estimate = make_estimator(loss, cfg)
    value_norm = models.value_norm_of(critic)
    params = list(loss.parameters())
    # The loss reads these from a minibatch once advantages are in (no "next" entries).
    ks = loss.tensor_keys
    minibatch_keys = [k for k in loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
    minibatch_keys += [ks.advantage, ks.value_target, ks.value]
    optim = make_optimizer(params, cfg.learning_rate, cfg.compile)
    gradient_step = make_gradient_step(loss, optim, cfg.max_grad_norm, cfg.compile)
    tracker = EpisodeTracker(cfg.n_envs, cfg.reward_scale)
    metrics, evals = [], []
    frames, updates, best, elapsed = 0, 0, -math.inf, 0.0
    ck = None
    if resume:
        ck = load_checkpoint(run_dir / "last.pt", map_location=device)
        load_module_state(actor, ck["actor"])
        load_module_state(critic, ck["critic"])
        load_optimizer_state(optim, ck["optim"], cfg.compile)
        tracker.load_state_dict(ck["tracker"])
        frames, updates, best, elapsed = ck["frames"], ck["updates"], ck["best"], ck["elapsed"]
        metrics, evals = ck["metrics"], ck["evals"]
        base_env.restore_on_next_reset(ck["env"])
    else:
        atomic_write_text(run_dir / "config.json", json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
    schedule = make_schedule(optim, cfg, frames)
    remaining = cfg.total_steps - frames
    if remaining <= 0:
        print(f"{run_dir} is complete at {frames} steps (--total-steps {cfg.total_steps}); "
              f"resume with a larger --total-steps to continue", file=sys.stderr)
        return metrics[-1] if metrics else {}
    record_provenance(run_dir, frames)
    if remaining % cfg.steps_per_update:
        end = frames + math.ceil(remaining / cfg.steps_per_update) * cfg.steps_per_update
        print(f"note: updates are whole ({cfg.steps_per_update} steps): the run stops at {end} steps, "
              f"not {cfg.total_steps}", file=sys.stderr)
    # The collector's policy is the actor as one TensorDict module (`models.sampler`: the same
    # draws), without trajectory ids (nothing reads them) and, on the CPU, without a device to
    # cast every step's tensordict to: a one-environment step (`--preset paper`) costs a third
    # less. The collector calls a policy without a spec once to learn what it writes: that
    # draw is kept off the run's generator (the runs draw what they drew before).
    policy = models.sampler(actor)
    with torch.random.fork_rng(devices=[]):
        collector = Collector(
            env, policy, frames_per_batch=cfg.steps_per_update, total_frames=-1,
            device=None if device.type == "cpu" else device, track_traj_ids=False, auto_register_policy_transforms=False,
        )
    if ck is not None:
        torch.set_rng_state(ck["torch_rng"])
    # A resumed run drops the events logged after its checkpoint (step `frames` itself was
    # saved with it and stays).
    writer = SummaryWriter(str(run_dir / "tb"), purge_step=frames + 1 if resume else None)
    bar = tqdm(total=cfg.total_steps, initial=frames, unit="step", disable=not progress, dynamic_ncols=True)
    n_updates = math.ceil(cfg.total_steps / cfg.steps_per_update)
    last_row: dict = metrics[-1] if metrics else {}
    try:
        t_batch = time.perf_counter()
        for data in collector:
            t_collect = time.perf_counter() - t_batch
            t0 = time.perf_counter()
            tracker.update(data, cfg.mode)
            # The schedule's value itself (Adam holds it as a float32 tensor).
            lr = schedule.base_lrs[0] * schedule.lr_lambdas[0](schedule.last_epoch)
            with torch.no_grad():
                estimate(data)
            if value_norm is not None:
                # MAPPO's order: the statistics move to this batch's targets, then the critic
                # learns them in the new units (its loss weighed by 1 / var, `ValueNorm`).
                value_norm.update(data.get(ks.value_target))
                loss.critic_coeff.fill_(cfg.vf_coef / float(value_norm.std) ** 2)
            # Only what the loss reads travels into the minibatches.
            flat = data.reshape(-1).select(*minibatch_keys, strict=False)
            stats = []
            for _ in range(cfg.epochs):
                # One gather per epoch; the minibatches are slices (views) of it.
                shuffled = flat[torch.randperm(flat.shape[0], device=device)]
                for start in range(0, flat.shape[0] - cfg.minibatch_size + 1, cfg.minibatch_size):
                    stats.append(gradient_step(shuffled[start : start + cfg.minibatch_size]))
            schedule.step()
            frames += flat.shape[0]
            updates += 1
            t_train = time.perf_counter() - t0
            elapsed += t_collect + t_train
            s = torch.stack(stats)
            mean = lambda k: float(s[k].float().mean()) if k in s.keys() else float("nan")
            row = {
                "frames": frames,
                "updates": updates,
                "time_s": round(elapsed, 3),
                "perf/env_steps_per_s": flat.shape[0] / (t_collect + t_train),
                "perf/collect_steps_per_s": flat.shape[0] / max(t_collect, 1e-9),
                "charts/episodic_reward_ma100": tracker.moving_average(),
                "charts/learning_rate": lr,
                "charts/episodes": tracker.count,
                "charts/terminations": tracker.terminations,
                "losses/policy": mean("loss_objective"),
                "losses/value": mean("loss_critic"),
                "losses/entropy": policy_entropy(policy, flat),
                "losses/approx_kl": mean("kl_approx"),
                "losses/clip_fraction": mean("clip_fraction"),
                "losses/explained_variance": mean("explained_variance"),
            }
            prev_evals = (frames - flat.shape[0]) // cfg.eval_every
            if frames // cfg.eval_every > prev_evals or frames >= cfg.total_steps:
                ev = evaluate_policy(actor, cfg, sc, len(evals))
                ev = {"frames": frames, **ev}
                evals.append(ev)
                score = ev["det_return"]
                if score > best:
                    best = score
                    save_checkpoint(run_dir / "best.pt", {"config": dataclasses.asdict(cfg), "actor": module_state(actor), "frames": frames, "eval": ev})
                for k, v in ev.items():
                    if k != "frames" and isinstance(v, (int, float)) and v is not None:
                        writer.add_scalar(f"eval/{k}", v, frames)
                bar.set_postfix(ratio=f"{ev['det_ratio_to_single']:.3f}", lag=ev["det_lag"], refresh=False)
                write_csv(run_dir / "eval.csv", evals)
            for k, v in row.items():
                if "/" in k:
                    writer.add_scalar(k, v, frames)
            metrics.append(row)
            last_row = row
            write_csv(run_dir / "metrics.csv", metrics)
            save_checkpoint(
                run_dir / "last.pt",
                {
                    "config": dataclasses.asdict(cfg),
                    "actor": module_state(actor),
                    "critic": module_state(critic),
                    "optim": optim.state_dict(),
                    "tracker": tracker.state_dict(),
                    "env": base_env.kernel_state(),
                    "torch_rng": torch.get_rng_state(),
                    "frames": frames,
                    "updates": updates,
                    "best": best,
                    "elapsed": elapsed,
                    "metrics": metrics,
                    "evals": evals,
                },
            )
            writer.flush()
            bar.update(flat.shape[0])
            bar.set_description(f"{cfg.mode} {updates}/{n_updates} {row['perf/env_steps_per_s']:.0f} steps/s")
            if frames >= cfg.total_steps:
                break
            t_batch = time.perf_counter()
    finally:
        bar.close()
        writer.close()
        collector.shutdown()
    return last_row


class Stopped(KeyboardInterrupt):
    """A run stopped by a signal other than SIGINT (SIGTERM): handled like Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum, frame):
    raise Stopped(signum)


def main(argv: list[str] | None = None) -> int:
    cfg, out, resume = parse_args(argv)
    if resume is not None:
        run_dir = resume
        if not (run_dir / "last.pt").is_file():
            print(f"error: {run_dir} has no last.pt to resume from", file=sys.stderr)
            return 2
        try:
            load_checkpoint(run_dir / "last.pt")
        except ValueError as e:
            print(f"error: cannot resume {run_dir}: {e}", file=sys.stderr)
            return 2
    else:
        run_dir = out or Path("runs") / f"{cfg.mode}-{time.strftime('%Y%m%d-%H%M%S')}"
        if (run_dir / "last.pt").exists():
            print(f"error: {run_dir} already holds a run; use --resume {run_dir} or another --out", file=sys.stderr)
            return 2
    print(f"run folder: {run_dir}", file=sys.stderr)
    # SIGTERM (a scheduler's preemption, `kill`) stops a run like Ctrl-C: after the last
    # complete update, resumable. (Background jobs of a script ignore SIGINT, so this is
    # also the way to stop those.)
    # The binding loads numpy's C API on its first array; a KeyboardInterrupt raised inside
    # that import would reach Rust as a failed import. Load it before a signal can arrive.
    from marl import _kernel

    _kernel.Swimmers(np.full((1, 1), 12.0), np.ones((1, 2, 2), bool), tabulate=False).gaps()
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        row = train(cfg, run_dir, resume=resume is not None)
    except KeyboardInterrupt as e:
        if (run_dir / "last.pt").exists():
            print(f"\ninterrupted; continue with: python -m marl.train --resume {run_dir}", file=sys.stderr)
        else:
            print("\ninterrupted before the first update: nothing was saved to resume, start the run again", file=sys.stderr)
        # The shell's convention for a process ended by a signal: 128 + its number (130, 143).
        return 128 + getattr(e, "signum", signal.SIGINT)
    finally:
        signal.signal(signal.SIGTERM, previous)  # main may run inside a longer-lived process
    print(json.dumps({"run_dir": str(run_dir), **row}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
