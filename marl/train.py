"""PPO for the swimmer task: the paper's centralized agent, CTDE (MAPPO) and IPPO.

    python -m marl.train --mode centralized            # the paper's agent (joint actions)
    python -m marl.train --mode ctde                   # per-swimmer actors, critic on the joint state
    python -m marl.train --mode ippo                   # per-swimmer actors and critics
    python -m marl.train --preset paper ...            # exactly Table 1 of the paper
    python -m marl.train --resume RUN_DIR [--total-steps N]

Every `TrainConfig` field is a flag (``--learning-rate 3e-4``, ``--hidden 128,128,64``, ...).
A run folder (``--out``, default ``runs/<mode>-<timestamp>``) holds config.json, metrics.csv,
eval.csv, TensorBoard events under tb/, last.pt (everything needed to resume) and best.pt (the
best evaluated policy), each written atomically; one process writes it at a time (a lock).
The loop is TorchRL's: a `Collector` over the batched Rust env, GAE under no_grad, epochs x
minibatches of the mode's loss (`marl.algorithms`: `ClipPPOLoss`, `MAPPOLoss`, `IPPOLoss`), a
clipped Adam step; the loss and the update are compiled with torch.compile unless
``--compile false``.

The pieces live beside it: `marl.train_config` (the settings and this command line),
`marl.algorithms` (each mode's networks, loss and policies), `marl.ppo` (estimators,
optimizer, gradient step), `marl.run_folder` (checkpoints, CSVs) and `marl.evaluate` (the
replays from the paper's start).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from marl.io import atomic_write_text, remove_stale_temps
from marl.run_folder import RunLock, RunFolderBusy
from marl.train_config import RESUMABLE, TrainConfig, parse_args, swimmer_config


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: bool = True) -> dict:
    """Runs (or continues) one training run in `run_dir`; returns the last metrics row and the
    best evaluation so far (``best_ratio_to_single`` and ``best_frames``). Holds the folder's
    lock while it writes (`RunFolderBusy` if another process holds it)."""
    with RunLock(run_dir):
        return _train(cfg, Path(run_dir), resume, progress)


def _train(cfg: TrainConfig, run_dir: Path, resume: bool, progress: bool) -> dict:
    # Before the kernel's pool starts (the first env builds the step table on it).
    os.environ.setdefault("RAYON_NUM_THREADS", str(cfg.threads))
    import torch
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from torchrl.envs import RewardScaling, TransformedEnv
    from tqdm import tqdm

    from marl import algorithms
    from marl.evaluate import evaluate_policy
    from marl.ppo import EpisodeTracker, load_optimizer_state, make_estimator, make_gradient_step, make_optimizer, make_schedule
    from marl.run_folder import load_checkpoint, load_module_state, module_state, record_provenance, save_checkpoint, write_csv
    from marl.shaping import PotentialShaping
    from marl.torchrl_env import SwimmerEnv, stack_observations

    _quiet_profiler_notes()
    remove_stale_temps(run_dir)  # left by a run killed (kill -9) during a write; the lock says none is writing
    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    sc = swimmer_config(cfg)
    algorithm = algorithms.make(cfg, sc)
    torch.manual_seed(cfg.seed)
    env_kwargs = {**dataclasses.asdict(sc), "max_steps": cfg.train_episode_steps}
    base_env = SwimmerEnv(batch_size=cfg.n_envs, seed=cfg.seed, joint_action=algorithm.joint_action, **env_kwargs)
    env = base_env
    if cfg.shaping_coef:
        env = TransformedEnv(env, PotentialShaping(cfg.shaping_coef, cfg.gamma, cfg.n_swimmers))
    if cfg.reward_scale != 1.0:
        env = TransformedEnv(env, RewardScaling(0.0, cfg.reward_scale, in_keys=list(base_env.reward_keys)))
    env = stack_observations(env, cfg.obs_frames)
    actor, critic = algorithm.networks()
    if cfg.init_actor and not resume:
        load_module_state(actor, initial_actor(cfg))
    actor, critic = actor.to(device), critic.to(device)
    loss = algorithm.loss(actor, critic).to(device)
    estimate = make_estimator(loss, cfg)
    from marl.models import value_norm_of

    value_norm = value_norm_of(critic)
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
        return _closing(metrics, evals)
    record_provenance(run_dir, frames)
    end = frames + math.ceil(remaining / cfg.steps_per_update) * cfg.steps_per_update
    if end != cfg.total_steps:
        print(f"note: updates are whole ({cfg.steps_per_update} steps): the run stops at {end} steps, "
              f"not {cfg.total_steps}", file=sys.stderr)
    # The collector's policy is the algorithm's (`marl.models.sampler`: the actor's draws),
    # without trajectory ids (nothing reads them) and, on the CPU, without a device to cast
    # every step's tensordict to. The collector calls a policy without a spec once to learn
    # what it writes: that draw is kept off the run's generator.
    policy = algorithm.collection_policy(actor)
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
    # The bar counts to where the run stops (whole updates), with one rate: the run's.
    bar = tqdm(total=end, initial=frames, unit="step", disable=not progress, dynamic_ncols=True, smoothing=0.1)
    n_updates = math.ceil(end / cfg.steps_per_update)
    last_row: dict = metrics[-1] if metrics else {}
    try:
        t_batch = time.perf_counter()
        for data in collector:
            t_collect = time.perf_counter() - t_batch
            t0 = time.perf_counter()
            tracker.update(data)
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
                **algorithm.logs(policy, flat),
                "losses/approx_kl": mean("kl_approx"),
                "losses/clip_fraction": mean("clip_fraction"),
                "losses/explained_variance": mean("explained_variance"),
            }
            prev_evals = (frames - flat.shape[0]) // cfg.eval_every
            if frames // cfg.eval_every > prev_evals or frames >= cfg.total_steps:
                ev = {"frames": frames, **evaluate_policy(algorithm, actor, len(evals))}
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
            bar.set_description(f"{cfg.mode} update {updates}/{n_updates}")
            if frames >= cfg.total_steps:
                break
            t_batch = time.perf_counter()
    finally:
        bar.close()
        writer.close()
        collector.shutdown()
    return _closing(metrics, evals, last_row)


def _closing(metrics: list, evals: list, last_row: dict | None = None) -> dict:
    """The closing summary: the last metrics row and the best deterministic evaluation."""
    row = dict(last_row if last_row is not None else (metrics[-1] if metrics else {}))
    if evals:
        top = max(evals, key=lambda e: e["det_return"])
        row["best_ratio_to_single"] = top["det_ratio_to_single"]
        row["best_frames"] = top["frames"]
    return row


def initial_actor(cfg: TrainConfig) -> dict:
    """The actor state of the run or checkpoint `cfg.init_actor` names, checked to fit this
    run's actor: the same mode and actor settings, and an actor that acts at this run's
    length. ValueError saying what does not fit."""
    from marl.policy import check_length
    from marl.run_folder import find_checkpoint, load_checkpoint
    from marl.train_config import config_from_dict

    path = Path(cfg.init_actor)
    ck = load_checkpoint(path if path.is_file() else find_checkpoint(path))
    src = config_from_dict(ck["config"])
    fields = ("mode", "hidden", "obs_encoding", "obs_frames", "share_actor", "swimmer_index", "sense_neighbour_arms", "sense_chain_ends")
    differ = [f"{k}: {getattr(src, k)!r} there, {getattr(cfg, k)!r} here" for k in fields if getattr(src, k) != getattr(cfg, k)]
    if differ:
        raise ValueError(f"--init-actor {cfg.init_actor}: its actor is not this run's ({'; '.join(differ)})")
    check_length(src, cfg.n_swimmers)
    return ck["actor"]


class Stopped(KeyboardInterrupt):
    """A run stopped by a signal other than SIGINT (SIGTERM): handled like Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum, frame):
    raise Stopped(signum)


def _quiet_profiler_notes() -> None:
    """TorchRL's losses mark their forward with torch.profiler.record_function, which
    torch.compile ignores with a one-time note that lands in the middle of the progress bar."""
    import logging

    class NoProfilerNotes(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return "will be ignored" not in record.getMessage()

    logging.getLogger("torch._dynamo.variables.ctx_manager").addFilter(NoProfilerNotes())


def _check_resume(run_dir: Path, cfg: TrainConfig, accept_changes: bool) -> None:
    """A resumed run continues last.pt: its settings must be config.json's (less what may
    change on resume), unless the user accepts the edit."""
    from marl.run_folder import load_checkpoint
    from marl.train_config import config_from_dict

    saved = dataclasses.asdict(config_from_dict(load_checkpoint(run_dir / "last.pt")["config"]))
    now = dataclasses.asdict(cfg)
    differ = [f"{k}: {saved[k]!r} in last.pt, {now[k]!r} in config.json" for k in now if k not in RESUMABLE and saved[k] != now[k]]
    if differ and not accept_changes:
        raise ValueError(f"config.json was edited since last.pt was written ({'; '.join(differ)}); "
                         "resume with --accept-config-changes to train on with the edit, or restore config.json")


def main(argv: list[str] | None = None) -> int:
    cfg, out, resume, accept_changes = parse_args(argv)
    if cfg.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            print(f"python -m marl.train: error: --device {cfg.device}: no CUDA device is available here", file=sys.stderr)
            return 2
    if resume is not None:
        run_dir = resume
        if not (run_dir / "last.pt").is_file():
            print(f"error: {run_dir} has no last.pt to resume from", file=sys.stderr)
            return 2
    else:
        run_dir = out or Path("runs") / f"{cfg.mode}-{time.strftime('%Y%m%d-%H%M%S')}"
        if (run_dir / "last.pt").exists():
            print(f"error: {run_dir} already holds a run; use --resume {run_dir} or another --out", file=sys.stderr)
            return 2
    try:
        lock = RunLock(run_dir).acquire()
    except RunFolderBusy as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: cannot write into {run_dir}: {e.strerror}", file=sys.stderr)
        return 2
    try:
        if resume is not None:
            _check_resume(run_dir, cfg, accept_changes)
        if cfg.init_actor and resume is None:
            initial_actor(cfg)  # refused before anything is written
    except ValueError as e:
        lock.release()
        print(f"error: cannot {'resume' if resume else 'start'} {run_dir}: {e}", file=sys.stderr)
        return 2
    print(f"run folder: {run_dir}", file=sys.stderr)
    # SIGTERM (a scheduler's preemption, `kill`) stops a run like Ctrl-C: after the last
    # complete update, resumable. (Background jobs of a script ignore SIGINT, so this is
    # also the way to stop those.)
    # The binding loads numpy's C API on its first array; a KeyboardInterrupt raised inside
    # that import would reach Rust as a failed import. Load it before a signal can arrive.
    import numpy as np

    from marl import _kernel

    _kernel.Swimmers(np.full((1, 1), 12.0), np.ones((1, 2, 2), bool), tabulate=False).gaps()
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        row = _train(cfg, run_dir, resume is not None, True)
    except KeyboardInterrupt as e:
        if (run_dir / "last.pt").exists():
            print(f"\ninterrupted; continue with: python -m marl.train --resume {run_dir}", file=sys.stderr)
        else:
            print("\ninterrupted before the first update: nothing was saved to resume, start the run again", file=sys.stderr)
        # The shell's convention for a process ended by a signal: 128 + its number (130, 143).
        return 128 + getattr(e, "signum", signal.SIGINT)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: cannot write into {run_dir}: {e.strerror} ({e.filename})", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)  # main may run inside a longer-lived process
        lock.release()
    print(json.dumps({"run_dir": str(run_dir), **row}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
