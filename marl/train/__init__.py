"""PPO for the swimmer task: the paper's centralized agent, CTDE (MAPPO) and IPPO.

    python -m marl.train --mode centralized            # the paper's agent (joint actions)
    python -m marl.train --mode ctde                   # per-swimmer actors, critic on the joint state
    python -m marl.train --mode ippo                   # per-swimmer actors and critics
    python -m marl.train --preset paper ...            # exactly Table 1 of the paper
    python -m marl.train --mode ctde --n-swimmers 3    # a chain: --preset chain, the chain curriculum
                                                       # (`marl.curriculum`), then PPO from its start
    python -m marl.train --resume RUN_DIR [--total-steps N]

The loop is TorchRL's: a `Collector` over the batched Rust env (`marl.torchrl_env.training_env`),
GAE under no_grad, epochs x minibatches of the mode's loss (`marl.algorithms`: `ClipPPOLoss`,
`MAPPOLoss`, `IPPOLoss`) in a clipped Adam step (compiled with torch.compile unless
``--compile false``), an evaluation from the paper's start every ``eval_every`` steps
(`marl.evaluate`, which also says which evaluation makes best.pt), and the run folder's files
after every update (`marl.run_folder`: config.json, metrics.csv, eval.csv, TensorBoard events,
last.pt, best.pt, each written atomically under the folder's lock). Several seeds train as
replicas in one process (`marl.replicas`): each of the functions below works on all of them.

This module trains from a start or from scratch; the command line is `marl.train.__main__`,
the chain curriculum (which makes a chain's start and then calls `train_replicas`) is
`marl.curriculum`, the settings `marl.train_config`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from marl.io import atomic_write_text, remove_stale_temps
from marl.run_folder import RunLock
from marl.train_config import TrainConfig, lengths_of, swimmer_config


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: bool = True, start: Path | None = None) -> dict:
    """Runs (or continues) one training run in `run_dir`: `train_replicas` of one seed."""
    return train_replicas([cfg], [run_dir], resume, progress, None if start is None else [start])[0]


def train_replicas(configs: list[TrainConfig], run_dirs: list[Path], resume: bool = False, progress: bool = True,
                   starts: list | None = None) -> list[dict]:
    """Runs (or continues) the runs of `configs` (the same settings but the seed) as replicas
    in one process, one run folder each (`marl.replicas`); returns each run's last metrics row
    and its best evaluation so far (``best_ratio_to_single``, ``best_frames``). A run that is
    not resumed starts from the actor of ``cfg.init_actor``, or of `starts` (a run folder or
    checkpoint per run: the chain curriculum's students), evaluated before the first update;
    otherwise from scratch. Holds each folder's lock while it writes (`RunFolderBusy` if another
    process holds one)."""
    locks = []
    try:
        for run_dir in run_dirs:
            locks.append(RunLock(run_dir).acquire())
        return Trainer(configs, [Path(d) for d in run_dirs], progress).run(resume, starts)
    finally:
        for lock in locks:
            lock.release()


class Trainer:
    """The replicas of one training run, and its loop: `run` reads straight down, each step of
    it one method below."""

    def __init__(self, configs: list[TrainConfig], run_dirs: list[Path], progress: bool):
        self.configs, self.run_dirs, self.progress = configs, run_dirs, progress
        self.cfg = cfg = configs[0]  # the settings the replicas share
        self.K = len(configs)
        # Before the kernel's pool starts (the first env builds the step table on it).
        os.environ.setdefault("RAYON_NUM_THREADS", str(cfg.threads))
        import torch

        from marl import algorithms
        from marl.ppo import EpisodeTracker, make_estimator, make_gradient_step, make_optimizer
        from marl.replicas import Replicas
        from marl.torchrl_env import training_env

        _quiet_profiler_notes()
        for run_dir in run_dirs:
            remove_stale_temps(run_dir)  # left by a run killed (kill -9) during a write; the lock says none is writing
        torch.set_num_threads(cfg.threads)
        self.device = torch.device(cfg.device)
        self.algos = [algorithms.make(c, swimmer_config(cfg)) for c in configs]
        # One env per chain length trained on (one, unless --train-lengths); the run's own
        # length is `own`, whose tracker is the run's headline one.
        self.lengths = lengths_of(cfg)
        self.own = self.lengths.index(cfg.n_swimmers)
        self.pooled = len(self.lengths) > 1  # the swimmers' samples of every length pooled (`fold_swimmers`)
        self.base_envs, self.envs = zip(*(training_env(configs, m, self.algos[0]) for m in self.lengths))
        self.update_frames = cfg.steps_per_update * len(self.lengths)  # a replica's steps per update
        self.replicas = Replicas(self.algos, self.device)
        loss = self.replicas.base
        self.estimate = make_estimator(loss, cfg)
        # The loss reads these from a minibatch once advantages are in (no "next" entries).
        ks = loss.tensor_keys
        self.minibatch_keys = [k for k in loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
        self.minibatch_keys += [ks.advantage, ks.value_target, ks.value]
        self.optim = make_optimizer(self.replicas.trainable, cfg.learning_rate, cfg.compile)
        self.gradient_step = make_gradient_step(self.replicas, self.optim, cfg.max_grad_norm, cfg.compile)
        self.trackers = [[EpisodeTracker(cfg.n_envs, cfg.reward_scale) for _ in range(self.K)] for _ in self.lengths]  # [length][replica]
        self.metrics, self.evals = [[] for _ in range(self.K)], [[] for _ in range(self.K)]
        self.frames, self.updates, self.elapsed = 0, 0, 0.0
        self.best = [-math.inf] * self.K
        self.checkpoints = None  # the last.pt of each run, when resumed

    def run(self, resume: bool, starts: list | None) -> list[dict]:
        """Trains to ``total_steps`` and returns each run's closing summary."""
        from marl.evaluate import closing_summary
        from marl.ppo import make_schedule

        cfg = self.cfg
        started = bool(cfg.init_actor or starts) and not resume
        if started:  # each replica's own start where --init-actor names "{seed}", or the curriculum's student
            for r, c in enumerate(self.configs):
                self.replicas.load_module_states(r, initial_actor(c, None if starts is None else starts[r]), None)
        if resume:
            self.restore()
        else:
            for c, run_dir in zip(self.configs, self.run_dirs):
                atomic_write_text(run_dir / "config.json", json.dumps(dataclasses.asdict(c), indent=2) + "\n")
        self.schedule = make_schedule(self.optim, cfg, self.frames, self.update_frames)
        if self.frames >= cfg.total_steps:
            print(f"{', '.join(map(str, self.run_dirs))}: complete at {self.frames} steps (--total-steps {cfg.total_steps}); "
                  f"resume with a larger --total-steps to continue", file=sys.stderr)
            return [closing_summary(m, e, best_by=c.best_by) for m, e, c in zip(self.metrics, self.evals, self.configs)]
        self.open_outputs(resume)
        last_rows: list = [m[-1] if m else {} for m in self.metrics]
        if started:  # the start is a policy of the run's: best.pt is never worse than it
            self.evaluate(0)
        try:
            t_batch = time.perf_counter()
            for batches in zip(*self.collectors):  # one batch per length
                t_collect = time.perf_counter() - t_batch
                t0 = time.perf_counter()
                lr = self.advantages(batches)
                flat, n_steps, stats = self.learn(batches)
                t_train = time.perf_counter() - t0
                self.elapsed += t_collect + t_train
                prev_evals = (self.frames - n_steps) // cfg.eval_every
                due = self.frames // cfg.eval_every > prev_evals or self.frames >= cfg.total_steps
                new_evals = self.replay() if due else None  # every replica's in one batched replay
                last_rows = self.write(flat, stats, lr, n_steps / (t_collect + t_train), n_steps / max(t_collect, 1e-9), new_evals)
                self.bar.update(n_steps)
                self.bar.set_description(f"{cfg.mode} {'' if self.K == 1 else f'x{self.K} '}update {self.updates}/{self.n_updates}")
                if self.frames >= cfg.total_steps:
                    break
                t_batch = time.perf_counter()
        finally:
            self.close_outputs()
        return [closing_summary(m, e, row, best_by=c.best_by) for m, e, row, c in zip(self.metrics, self.evals, last_rows, self.configs)]

    def restore(self) -> None:
        """Continues from each run's last.pt: networks, Adam, trackers, the envs' episodes,
        the logs and the step count (the replicas of a group stand at one step)."""
        from marl.run_folder import length_state, load_checkpoint

        cks = [load_checkpoint(d / "last.pt", map_location=self.device) for d in self.run_dirs]
        at = {(ck["frames"], ck["updates"]) for ck in cks}
        if len(at) > 1:
            raise ValueError(f"the runs stand at different steps ({sorted(at)}): resume them separately")
        for r, ck in enumerate(cks):
            self.replicas.load_module_states(r, ck["actor"], ck["critic"])
            for i, m in enumerate(self.lengths):
                self.trackers[i][r].load_state_dict(length_state(ck, "tracker", m))
            self.metrics[r], self.evals[r], self.best[r] = ck["metrics"], ck["evals"], ck["best"]
        self.replicas.load_optimizer_states(self.optim, [ck["optim"] for ck in cks], self.cfg.compile)
        self.frames, self.updates = cks[0]["frames"], cks[0]["updates"]
        self.elapsed = max(ck["elapsed"] for ck in cks)
        for m, env_m in zip(self.lengths, self.base_envs):
            states = [length_state(ck, "env", m) for ck in cks]
            env_m.restore_on_next_reset({k: np.concatenate([st[k] for st in states]) for k in states[0]})
        self.checkpoints = cks

    def open_outputs(self, resume: bool) -> None:
        """The collectors (one per length), the TensorBoard writers, the progress bar, and
        each run's provenance record for this stretch."""
        from torch.utils.tensorboard import SummaryWriter
        from torchrl.collectors import Collector
        from tqdm import tqdm

        from marl.replicas import replica_policy
        from marl.run_folder import record_provenance

        cfg, K, replicas = self.cfg, self.K, self.replicas
        for run_dir in self.run_dirs:
            record_provenance(run_dir, self.frames)
        remaining = cfg.total_steps - self.frames
        end = self.frames + math.ceil(remaining / self.update_frames) * self.update_frames
        if end != cfg.total_steps:
            print(f"note: updates are whole ({self.update_frames} steps): the run stops at {end} steps, "
                  f"not {cfg.total_steps}", file=sys.stderr)
        # The collector's policy: each replica's actor on its systems, its draws from its own
        # generator (`marl.replicas`); without trajectory ids (nothing reads them) and, on the
        # CPU, without a device to cast every step's tensordict to. The collector calls a policy
        # without a spec once to learn what it writes: that draw is kept off the replicas' streams.
        policy = replica_policy(replicas, self.algos[0].collection_policy(replicas.actor))
        saved_streams = [g.get_state() for g in replicas.generators]
        self.collectors = [
            Collector(
                env, policy, frames_per_batch=K * cfg.steps_per_update, total_frames=-1,
                device=None if self.device.type == "cpu" else self.device, track_traj_ids=False, auto_register_policy_transforms=False,
            )
            for env in self.envs
        ]
        streams = saved_streams if self.checkpoints is None else [ck["torch_rng"] for ck in self.checkpoints]
        for g, state in zip(replicas.generators, streams):
            g.set_state(state)
        # A resumed run drops the events logged after its checkpoint (step `frames` itself was
        # saved with it and stays).
        self.writers = [SummaryWriter(str(d / "tb"), purge_step=self.frames + 1 if resume else None) for d in self.run_dirs]
        # The bar counts each replica's steps to where the run stops (whole updates).
        self.bar = tqdm(total=end, initial=self.frames, unit="step", disable=not self.progress, dynamic_ncols=True, smoothing=0.1)
        self.n_updates = math.ceil(end / self.update_frames)
        self.samplers = [a.collection_policy(replicas.actor) for a in self.algos]  # each replica's, for its logs

    def close_outputs(self) -> None:
        self.bar.close()
        for w in self.writers:
            w.close()
        for collector in self.collectors:
            collector.shutdown()

    def advantages(self, batches) -> float:
        """Updates the episode trackers from the collected `batches` (one per length) and
        writes their values and GAE advantages; returns this update's learning rate (the
        schedule's value itself: Adam holds it as a float32 tensor)."""
        import torch

        E = self.cfg.n_envs
        for i, data in enumerate(batches):
            for r in range(self.K):
                self.trackers[i][r].update(data[r * E : (r + 1) * E])
        lr = self.schedule.base_lrs[0] * self.schedule.lr_lambdas[0](self.schedule.last_epoch)
        with torch.no_grad():
            for data in batches:
                self.replicas.values(data)
                self.estimate(data)
        return lr

    def learn(self, batches) -> tuple:
        """Epochs x minibatches of gradient steps on each replica's batch, flat (K, E x T; with
        several lengths each swimmer's step one sample, pooled over lengths); returns (the flat
        batch, a replica's steps this update, the steps' loss terms (gradient steps, K))."""
        import torch

        from marl.torchrl_env import fold_swimmers

        cfg, K, replicas = self.cfg, self.K, self.replicas
        flats = [data.reshape(K, -1).select(*self.minibatch_keys, strict=False) for data in batches]
        n_steps = sum(f.shape[1] for f in flats)
        flat = torch.cat([fold_swimmers(f) for f in flats], 1) if self.pooled else flats[0]
        n = flat.shape[1]
        # As many gradient steps as a single length's run takes for this many steps; pooled,
        # a minibatch holds the swimmers of minibatch_size steps on average.
        n_minibatches = n_steps // cfg.minibatch_size
        size = n // n_minibatches
        rows = torch.arange(K, device=self.device)[:, None]
        warming = self.frames < cfg.critic_warmup_steps  # only the critic learns (--critic-warmup-steps)
        replicas.freeze_actor(warming)
        stats = []
        for _ in range(cfg.epochs):
            # One gather per epoch (each replica its own permutation); the minibatches are
            # slices (views) of it.
            shuffled = flat[rows, replicas.permutations(n, self.device)]
            for b in range(n_minibatches):
                stats.append(self.gradient_step(shuffled[:, b * size : (b + 1) * size]))
        self.schedule.step()
        self.frames += n_steps
        self.updates += 1
        if warming and self.frames >= cfg.critic_warmup_steps:
            replicas.restart_actor_moments(self.optim)
        return flat, n_steps, torch.stack(stats)

    def replay(self) -> list[dict]:
        """Every replica's evaluation now, at each training length (`marl.evaluate`)."""
        from marl.evaluate import evaluate_lengths

        return evaluate_lengths(self.replicas, len(self.evals[0]), self.lengths)

    def evaluate(self, frames: int) -> None:
        """Evaluates every replica and records it (the start of a run that has one)."""
        for r, ev in enumerate(self.replay()):
            self.record(r, {"frames": frames, **ev})

    def record(self, r: int, ev: dict) -> None:
        """Replica r's evaluation `ev`: eval.csv, TensorBoard, best.pt where it scores best."""
        from marl.evaluate import score
        from marl.run_folder import save_best, write_csv

        self.evals[r].append(ev)
        s = score(ev, self.configs[r].best_by)
        if s > self.best[r]:
            self.best[r] = s
            save_best(self.run_dirs[r], dataclasses.asdict(self.configs[r]), self.replicas.module_states(r)[0], ev)
        for k, v in ev.items():
            if k != "frames" and isinstance(v, (int, float)) and v is not None:
                self.writers[r].add_scalar(f"eval/{k}", v, ev["frames"])
        write_csv(self.run_dirs[r] / "eval.csv", self.evals[r])
        if r == 0:
            self.bar.set_postfix(ratio=f"{ev['det_ratio_to_single']:.3f}", lag=ev["det_lag"], refresh=False)

    def write(self, flat, stats, lr: float, steps_per_s: float, collect_steps_per_s: float, new_evals: list | None) -> list[dict]:
        """Each run's outputs of this update: its metrics row (metrics.csv, TensorBoard), its
        evaluation where one was due, and last.pt; a stop waits until they are all written, so
        that a group's runs stay at one update and metrics.csv never runs ahead of last.pt."""
        from marl.run_folder import signals_deferred, write_csv

        rows = []
        with signals_deferred():
            for r in range(self.K):
                row = self.metrics_row(r, flat, stats, lr, steps_per_s, collect_steps_per_s)
                if new_evals is not None:
                    self.record(r, {"frames": self.frames, **new_evals[r]})
                for k, v in row.items():
                    if "/" in k:
                        self.writers[r].add_scalar(k, v, self.frames)
                self.metrics[r].append(row)
                rows.append(row)
                write_csv(self.run_dirs[r] / "metrics.csv", self.metrics[r])
            self.save_last()
        return rows

    def metrics_row(self, r: int, flat, stats, lr: float, steps_per_s: float, collect_steps_per_s: float) -> dict:
        """Replica r's metrics.csv row of this update."""
        mean = lambda k: float(stats[k][:, r].float().mean()) if k in stats.keys() else float("nan")
        with self.replicas.replica(r):
            logged = self.algos[r].logs(self.samplers[r], flat[r])
        own = self.trackers[self.own][r]
        return {
            "frames": self.frames,
            "updates": self.updates,
            "time_s": round(self.elapsed, 3),
            "perf/env_steps_per_s": self.K * steps_per_s,
            "perf/collect_steps_per_s": self.K * collect_steps_per_s,
            "charts/episodic_reward_ma100": own.moving_average(),
            "charts/learning_rate": lr,
            "charts/episodes": own.count,
            "charts/terminations": own.terminations,
            **{f"charts/episodic_reward_ma100_n{m}": self.trackers[i][r].moving_average() for i, m in enumerate(self.lengths) if self.pooled},
            "losses/policy": mean("loss_objective"),
            "losses/value": mean("loss_critic"),
            **logged,
            "losses/approx_kl": mean("kl_approx"),
            "losses/clip_fraction": mean("clip_fraction"),
            "losses/explained_variance": mean("explained_variance"),
        }

    def save_last(self) -> None:
        """Each run's last.pt (`marl.run_folder.save_last`): the own length's env and tracker
        where a single length's run keeps them, the other lengths' by length."""
        from marl.run_folder import save_last

        E, lengths = self.cfg.n_envs, self.lengths
        env_states = [e.kernel_state() for e in self.base_envs]
        others = [i for i in range(len(lengths)) if i != self.own]
        for r in range(self.K):
            mine = lambda state: {k: v[r * E : (r + 1) * E] for k, v in state.items()}
            per_length = {"env_lengths": {str(lengths[i]): mine(env_states[i]) for i in others},
                          "tracker_lengths": {str(lengths[i]): self.trackers[i][r].state_dict() for i in others}} if self.pooled else {}
            actor_state, critic_state = self.replicas.module_states(r)
            save_last(self.run_dirs[r], {
                "config": dataclasses.asdict(self.configs[r]), "actor": actor_state, "critic": critic_state,
                "optim": self.replicas.optimizer_state(self.optim, r), "tracker": self.trackers[self.own][r].state_dict(),
                "env": mine(env_states[self.own]), **per_length, "torch_rng": self.replicas.generators[r].get_state(),
                "frames": self.frames, "updates": self.updates, "best": self.best[r], "elapsed": self.elapsed,
                "metrics": self.metrics[r], "evals": self.evals[r],
            })
            self.writers[r].flush()


def initial_actor(cfg: TrainConfig, start: Path | None = None) -> dict:
    """The actor state of the run or checkpoint `start` names (default ``cfg.init_actor``),
    checked to fit this run's actor: the same actor settings, the same mode or another
    decentralized one (ctde's and ippo's actors are one network; their critics differ and start
    afresh), and an actor that acts at each of this run's lengths. ValueError saying what does
    not fit."""
    from marl import algorithms
    from marl.policy import check_length
    from marl.run_folder import find_checkpoint, load_checkpoint
    from marl.train_config import config_from_dict

    path = Path(cfg.init_actor if start is None else start)
    flag = f"--init-actor {cfg.init_actor}" if start is None else f"the start {path}"
    try:
        ck = load_checkpoint(path if path.is_file() else find_checkpoint(path))
    except FileNotFoundError as e:  # not a failure to write: name the start that is missing
        raise ValueError(f"{flag}: {e}, expected a run folder or a checkpoint") from None
    src = config_from_dict(ck["config"])
    fields = ("hidden", "obs_encoding", "share_actor", "swimmer_index", "sense_neighbour_arms", "sense_chain_ends")
    differ = [f"{k}: {getattr(src, k)!r} there, {getattr(cfg, k)!r} here" for k in fields if getattr(src, k) != getattr(cfg, k)]
    if src.mode != cfg.mode and not (algorithms.get(src.mode).decentralized and algorithms.get(cfg.mode).decentralized):
        differ.insert(0, f"mode: {src.mode!r} there, {cfg.mode!r} here")
    if differ:
        raise ValueError(f"{flag}: its actor is not this run's ({'; '.join(differ)})")
    for m in lengths_of(cfg):
        check_length(src, m)
    return ck["actor"]


def _quiet_profiler_notes() -> None:
    """TorchRL's losses mark their forward with torch.profiler.record_function, which
    torch.compile ignores with a one-time note that lands in the middle of the progress bar."""
    import logging

    class NoProfilerNotes(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return "will be ignored" not in record.getMessage()

    logging.getLogger("torch._dynamo.variables.ctx_manager").addFilter(NoProfilerNotes())
