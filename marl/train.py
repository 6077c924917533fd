"""PPO for the swimmer task: the paper's centralized agent, CTDE (MAPPO) and IPPO.

    python -m marl.train --mode centralized            # the paper's agent (joint actions)
    python -m marl.train --mode ctde                   # per-swimmer actors, critic on the joint state
    python -m marl.train --mode ippo                   # per-swimmer actors and critics
    python -m marl.train --preset paper ...            # exactly Table 1 of the paper
    python -m marl.train --mode ctde --n-swimmers 3    # a chain: --preset chain, the chain curriculum
                                                       # (`marl.curriculum`: pair agents, the best chain they
                                                       # make, distilled), then PPO from it
    python -m marl.train --mode ippo --share-actor true --swimmer-index false --train-lengths 2,3,4
                                                       # one swimmer policy over chains of 2, 3 and 4
    python -m marl.train --mode ctde --share-actor true --swimmer-index false --critic-input neighbours --train-lengths 2,3,4
                                                       # the same with a critic on each swimmer's neighbours
    python -m marl.train --mode ctde ... --init-actor STUDENT --kickstart TEACHER [--kickstart-coef 1 --kickstart-decay-steps N]
                                                       # PPO from a student, kept near its teacher's labels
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

import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from marl.io import atomic_write_text, remove_stale_temps
from marl.run_folder import RunLock, RunFolderBusy
from marl.train_config import TrainConfig, lengths_of, parse_args, swimmer_config


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: bool = True) -> dict:
    """Runs (or continues) one training run in `run_dir`: `train_replicas` of one seed."""
    return train_replicas([cfg], [run_dir], resume, progress)[0]


def train_replicas(configs: list[TrainConfig], run_dirs: list[Path], resume: bool = False, progress: bool = True) -> list[dict]:
    """Runs (or continues) the runs of `configs` (the same settings but the seed) as replicas
    in one process, one run folder each (`marl.replicas`); returns each run's last metrics row
    and its best evaluation so far (``best_ratio_to_single``, ``best_frames``). Holds each
    folder's lock while it writes (`RunFolderBusy` if another process holds one)."""
    locks = []
    try:
        for run_dir in run_dirs:
            locks.append(RunLock(run_dir).acquire())
        run_dirs = [Path(d) for d in run_dirs]
        return _train(configs, run_dirs, _prepare_start(configs, run_dirs, resume, progress), progress)
    finally:
        for lock in locks:
            lock.release()


def resumable(cfg: TrainConfig, run_dir: Path) -> bool:
    """--resume has something to continue: last.pt, or the run's curriculum (--pair-candidates)."""
    from marl import curriculum

    return (run_dir / "last.pt").is_file() or bool(cfg.pair_candidates and curriculum.folder(run_dir).is_dir())


def _in_curriculum(cfg: TrainConfig, run_dir: Path) -> bool:
    """The run makes its start (--pair-candidates) and has not begun its own PPO (no last.pt)."""
    return bool(cfg.pair_candidates) and not (Path(run_dir) / "last.pt").is_file()


def _prepare_start(configs: list[TrainConfig], run_dirs: list[Path], resume: bool, progress: bool) -> bool:
    """Runs the chain curriculum (`marl.curriculum`) of runs that make their start and have
    not begun their PPO, config.json written first so that --resume finds the run; returns
    whether `_train` resumes (not where it starts after the curriculum)."""
    if not any(_in_curriculum(c, d) for c, d in zip(configs, run_dirs)):
        return resume
    from marl import curriculum

    for c, run_dir in zip(configs, run_dirs):
        atomic_write_text(run_dir / "config.json", json.dumps(dataclasses.asdict(c), indent=2) + "\n")
    curriculum.prepare(configs, run_dirs, progress)
    return False


def _train(configs: list[TrainConfig], run_dirs: list[Path], resume: bool, progress: bool) -> list[dict]:
    cfg = configs[0]  # the settings the replicas share
    K = len(configs)
    # Before the kernel's pool starts (the first env builds the step table on it).
    os.environ.setdefault("RAYON_NUM_THREADS", str(cfg.threads))
    import torch
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from tqdm import tqdm

    from marl import algorithms
    from marl.evaluate import evaluate_lengths
    from marl.models import value_norm_of
    from marl.ppo import EpisodeTracker, make_estimator, make_gradient_step, make_optimizer, make_schedule
    from marl.replicas import Replicas, replica_policy
    from marl.run_folder import load_checkpoint, record_provenance, save_checkpoint, write_csv
    from marl.torchrl_env import fold_swimmers

    _quiet_profiler_notes()
    for run_dir in run_dirs:
        remove_stale_temps(run_dir)  # left by a run killed (kill -9) during a write; the lock says none is writing
    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    sc = swimmer_config(cfg)
    algos = [algorithms.make(c, sc) for c in configs]
    E = cfg.n_envs
    # One env per chain length trained on (one, unless --train-lengths); the run's own length
    # is `own`, whose env, tracker and evaluation are the run's headline ones.
    lengths = lengths_of(cfg)
    own = lengths.index(cfg.n_swimmers)
    pooled = len(lengths) > 1  # the swimmers' samples of every length pooled (`fold_swimmers`)
    base_envs, envs = zip(*(_training_env(configs, m, algos[0]) for m in lengths))
    update_frames = cfg.steps_per_update * len(lengths)  # a replica's steps per update
    replicas = Replicas(algos, device)
    started = bool(cfg.init_actor or cfg.pair_candidates) and not resume  # from a start, evaluated before the first update
    if started:
        for r, c in enumerate(configs):  # each replica's own start where --init-actor names "{seed}", or its curriculum's
            replicas.load_module_states(r, initial_actor(c, run_dirs[r]), None)
    teachers = kickstart_teachers(configs) if cfg.kickstart else None
    labels_key = replicas.kickstart_key  # where a batch holds the teachers' labels
    loss = replicas.base
    estimate = make_estimator(loss, cfg)
    value_norm = value_norm_of(replicas.critic)
    # The loss reads these from a minibatch once advantages are in (no "next" entries).
    ks = loss.tensor_keys
    minibatch_keys = [k for k in loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
    minibatch_keys += [ks.advantage, ks.value_target, ks.value] + ([labels_key] if teachers else [])
    optim = make_optimizer(replicas.trainable, cfg.learning_rate, cfg.compile)
    gradient_step = make_gradient_step(replicas, optim, cfg.max_grad_norm, cfg.compile)
    trackers = [[EpisodeTracker(E, cfg.reward_scale) for _ in range(K)] for _ in lengths]  # [length][replica]
    metrics, evals = [[] for _ in range(K)], [[] for _ in range(K)]
    frames, updates, elapsed = 0, 0, 0.0
    best = [-math.inf] * K
    cks = None
    if resume:
        cks = [load_checkpoint(d / "last.pt", map_location=device) for d in run_dirs]
        at = {(ck["frames"], ck["updates"]) for ck in cks}
        if len(at) > 1:
            raise ValueError(f"the runs stand at different steps ({sorted(at)}): resume them separately")
        for r, ck in enumerate(cks):
            replicas.load_module_states(r, ck["actor"], ck["critic"])
            for i, m in enumerate(lengths):
                trackers[i][r].load_state_dict(_length_state(ck, "tracker", m))
            metrics[r], evals[r], best[r] = ck["metrics"], ck["evals"], ck["best"]
        replicas.load_optimizer_states(optim, [ck["optim"] for ck in cks], cfg.compile)
        frames, updates = cks[0]["frames"], cks[0]["updates"]
        elapsed = max(ck["elapsed"] for ck in cks)
        for m, env_m in zip(lengths, base_envs):
            states = [_length_state(ck, "env", m) for ck in cks]
            env_m.restore_on_next_reset({k: np.concatenate([st[k] for st in states]) for k in states[0]})
    else:
        for c, run_dir in zip(configs, run_dirs):
            atomic_write_text(run_dir / "config.json", json.dumps(dataclasses.asdict(c), indent=2) + "\n")
    schedule = make_schedule(optim, cfg, frames, update_frames)
    remaining = cfg.total_steps - frames
    if remaining <= 0:
        print(f"{', '.join(map(str, run_dirs))}: complete at {frames} steps (--total-steps {cfg.total_steps}); "
              f"resume with a larger --total-steps to continue", file=sys.stderr)
        return [_closing(m, e, best_by=c.best_by) for m, e, c in zip(metrics, evals, configs)]
    for run_dir in run_dirs:
        record_provenance(run_dir, frames)
    end = frames + math.ceil(remaining / update_frames) * update_frames
    if end != cfg.total_steps:
        print(f"note: updates are whole ({update_frames} steps): the run stops at {end} steps, "
              f"not {cfg.total_steps}", file=sys.stderr)
    # The collector's policy: each replica's actor on its systems, its draws from its own
    # generator (`marl.replicas`); without trajectory ids (nothing reads them) and, on the CPU,
    # without a device to cast every step's tensordict to. The collector calls a policy
    # without a spec once to learn what it writes: that draw is kept off the replicas' streams.
    policy = replica_policy(replicas, algos[0].collection_policy(replicas.actor))
    saved_streams = [g.get_state() for g in replicas.generators]
    collectors = [
        Collector(
            env, policy, frames_per_batch=K * cfg.steps_per_update, total_frames=-1,
            device=None if device.type == "cpu" else device, track_traj_ids=False, auto_register_policy_transforms=False,
        )
        for env in envs
    ]
    for g, state in zip(replicas.generators, saved_streams if cks is None else [ck["torch_rng"] for ck in cks]):
        g.set_state(state)
    # A resumed run drops the events logged after its checkpoint (step `frames` itself was
    # saved with it and stays).
    writers = [SummaryWriter(str(d / "tb"), purge_step=frames + 1 if resume else None) for d in run_dirs]
    # The bar counts each replica's steps to where the run stops (whole updates).
    bar = tqdm(total=end, initial=frames, unit="step", disable=not progress, dynamic_ncols=True, smoothing=0.1)
    n_updates = math.ceil(end / update_frames)
    samplers = [a.collection_policy(replicas.actor) for a in algos]  # each replica's, for its logs
    last_rows: list = [m[-1] if m else {} for m in metrics]

    def record(r: int, ev: dict) -> None:
        """Replica r's evaluation `ev`: eval.csv, TensorBoard, best.pt where it scores best."""
        evals[r].append(ev)
        score = _score(ev, configs[r].best_by)
        if score > best[r]:
            best[r] = score
            actor_state, _ = replicas.module_states(r)
            save_checkpoint(run_dirs[r] / "best.pt", {"config": dataclasses.asdict(configs[r]), "actor": actor_state, "frames": ev["frames"], "eval": ev})
        for k, v in ev.items():
            if k != "frames" and isinstance(v, (int, float)) and v is not None:
                writers[r].add_scalar(f"eval/{k}", v, ev["frames"])
        write_csv(run_dirs[r] / "eval.csv", evals[r])
        if r == 0:
            bar.set_postfix(ratio=f"{ev['det_ratio_to_single']:.3f}", lag=ev["det_lag"], refresh=False)

    if started:  # the start is a policy of the run's: best.pt is never worse than it
        for r, ev in enumerate(evaluate_lengths(replicas, 0, lengths)):
            record(r, {"frames": 0, **ev})
    try:
        t_batch = time.perf_counter()
        for batches in zip(*collectors):  # one batch per length
            t_collect = time.perf_counter() - t_batch
            t0 = time.perf_counter()
            for i, data in enumerate(batches):
                for r in range(K):
                    trackers[i][r].update(data[r * E : (r + 1) * E])
            # The schedule's value itself (Adam holds it as a float32 tensor).
            lr = schedule.base_lrs[0] * schedule.lr_lambdas[0](schedule.last_epoch)
            with torch.no_grad():
                for data in batches:
                    replicas.values(data)
                    estimate(data)
                    if teachers:  # each replica's systems labelled by its teacher
                        data.set(labels_key, kickstart_labels(teachers, data, E, algos[0].joint_action).to(device))
            if teachers:
                kick = kickstart_weight(cfg, frames)  # this update's, logged below
                replicas.kickstart_weight.fill_(kick)
            # Each replica's batch, flat: (K, E x T); only what the loss reads travels into the
            # minibatches. Several lengths: each swimmer's step one sample, pooled over lengths.
            flats = [data.reshape(K, -1).select(*minibatch_keys, strict=False) for data in batches]
            n_steps = sum(f.shape[1] for f in flats)  # a replica's steps this update
            flat = torch.cat([fold_swimmers(f) for f in flats], 1) if pooled else flats[0]
            if value_norm is not None:
                # MAPPO's order: the statistics move to this batch's targets, then the critic
                # learns them in the new units (its loss weighed by 1 / var, `ValueNorm`).
                for r in range(K):
                    with replicas.replica(r):
                        value_norm.update(flat[r].get(ks.value_target))
                        loss.critic_coeff.fill_(cfg.vf_coef / float(value_norm.std) ** 2)
            n = flat.shape[1]
            # As many gradient steps as a single length's run takes for this many steps; pooled,
            # a minibatch holds the swimmers of minibatch_size steps on average.
            n_minibatches = n_steps // cfg.minibatch_size
            size = n // n_minibatches
            rows = torch.arange(K, device=device)[:, None]
            warming = frames < cfg.critic_warmup_steps  # only the critic learns (--critic-warmup-steps)
            replicas.freeze_actor(warming)
            stats = []
            for _ in range(cfg.epochs):
                # One gather per epoch (each replica its own permutation); the minibatches are
                # slices (views) of it.
                shuffled = flat[rows, replicas.permutations(n, device)]
                for b in range(n_minibatches):
                    stats.append(gradient_step(shuffled[:, b * size : (b + 1) * size]))
            schedule.step()
            frames += n_steps
            updates += 1
            if warming and frames >= cfg.critic_warmup_steps:
                replicas.restart_actor_moments(optim)
            t_train = time.perf_counter() - t0
            elapsed += t_collect + t_train
            s = torch.stack(stats)  # (gradient steps, K)
            prev_evals = (frames - n_steps) // cfg.eval_every
            due = frames // cfg.eval_every > prev_evals or frames >= cfg.total_steps
            # Every replica's evaluation in one batched replay (per length).
            new_evals = evaluate_lengths(replicas, len(evals[0]), lengths) if due else None
            # A stop waits until every replica's outputs of this update are written: the runs of
            # a group stay at one update, and metrics.csv never runs ahead of last.pt.
            with signals_deferred():
                for r in range(K):
                    mean = lambda k: float(s[k][:, r].float().mean()) if k in s.keys() else float("nan")
                    with replicas.replica(r):
                        logged = algos[r].logs(samplers[r], flat[r])
                    row = {
                        "frames": frames,
                        "updates": updates,
                        "time_s": round(elapsed, 3),
                        "perf/env_steps_per_s": K * n_steps / (t_collect + t_train),
                        "perf/collect_steps_per_s": K * n_steps / max(t_collect, 1e-9),
                        "charts/episodic_reward_ma100": trackers[own][r].moving_average(),
                        "charts/learning_rate": lr,
                        "charts/episodes": trackers[own][r].count,
                        "charts/terminations": trackers[own][r].terminations,
                        **{f"charts/episodic_reward_ma100_n{m}": trackers[i][r].moving_average() for i, m in enumerate(lengths) if pooled},
                        "losses/policy": mean("loss_objective"),
                        "losses/value": mean("loss_critic"),
                        **logged,
                        "losses/approx_kl": mean("kl_approx"),
                        "losses/clip_fraction": mean("clip_fraction"),
                        "losses/explained_variance": mean("explained_variance"),
                        **({"losses/kickstart": mean("loss_kickstart"), "charts/kickstart_agreement": mean("kickstart_agreement"),
                            "charts/kickstart_coef": kick} if teachers else {}),
                    }
                    if due:
                        record(r, {"frames": frames, **new_evals[r]})
                    for k, v in row.items():
                        if "/" in k:
                            writers[r].add_scalar(k, v, frames)
                    metrics[r].append(row)
                    last_rows[r] = row
                    write_csv(run_dirs[r] / "metrics.csv", metrics[r])
                env_states = [e.kernel_state() for e in base_envs]
                others = [i for i in range(len(lengths)) if i != own]
                for r in range(K):
                    mine = lambda state: {k: v[r * E : (r + 1) * E] for k, v in state.items()}
                    # The own length's env and tracker where a single length's run keeps them, the others' by length.
                    per_length = {"env_lengths": {str(lengths[i]): mine(env_states[i]) for i in others},
                                  "tracker_lengths": {str(lengths[i]): trackers[i][r].state_dict() for i in others}} if pooled else {}
                    actor_state, critic_state = replicas.module_states(r)
                    save_checkpoint(
                        run_dirs[r] / "last.pt",
                        {
                            "config": dataclasses.asdict(configs[r]),
                            "actor": actor_state,
                            "critic": critic_state,
                            "optim": replicas.optimizer_state(optim, r),
                            "tracker": trackers[own][r].state_dict(),
                            "env": mine(env_states[own]),
                            **per_length,
                            "torch_rng": replicas.generators[r].get_state(),
                            "frames": frames,
                            "updates": updates,
                            "best": best[r],
                            "elapsed": elapsed,
                            "metrics": metrics[r],
                            "evals": evals[r],
                        },
                    )
                    writers[r].flush()
            bar.update(n_steps)
            bar.set_description(f"{cfg.mode} {'' if K == 1 else f'x{K} '}update {updates}/{n_updates}")
            if frames >= cfg.total_steps:
                break
            t_batch = time.perf_counter()
    finally:
        bar.close()
        for w in writers:
            w.close()
        for collector in collectors:
            collector.shutdown()
    return [_closing(m, e, row, best_by=c.best_by) for m, e, row, c in zip(metrics, evals, last_rows, configs)]


def _closing(metrics: list, evals: list, last_row: dict | None = None, best_by: str = "mean") -> dict:
    """The closing summary: the last metrics row and the best deterministic evaluation."""
    row = dict(last_row if last_row is not None else (metrics[-1] if metrics else {}))
    if evals:
        top = max(evals, key=lambda ev: _score(ev, best_by))
        row["best_ratio_to_single"] = top["det_ratio_to_single"]
        row["best_frames"] = top["frames"]
    return row


def _length_state(ck: dict, key: str, m: int) -> dict:
    """A last.pt's `key` ("env" or "tracker") state at chain length `m`: the run's own
    length's under `key`, another training length's under ``key + "_lengths"``."""
    own = ck["config"]["n_swimmers"]
    return ck[key] if m == own else ck[f"{key}_lengths"][str(m)]


def _score(ev: dict, best_by: str = "mean") -> float:
    """What picks best.pt among a run's evaluations: the deterministic replay's return (with
    several training lengths and `best_by` "own", the run's own length's), or with several
    training lengths the mean of their ratios (returns grow with the length),
    each counted for the share of the replay it lasted (``det_reach_lengths_mean``: a snapshot
    whose chain loses a swimmer early is not picked for its speed until then). Evaluations
    written before that key existed are scored by their mean ratio."""
    if best_by == "own":
        return ev["det_return"]
    if "det_reach_lengths_mean" in ev:
        return ev["det_reach_lengths_mean"]
    return ev.get("det_ratio_lengths_mean", ev["det_return"])


def _training_env(configs: list[TrainConfig], m: int, algo):
    """(the kernel's env, the transformed env the collector steps) of the replicas of
    `configs` in chains of `m` swimmers, with the transforms of the mode `algo`'s networks:
    replica r steps systems r*E .. (r+1)*E - 1, drawing its resets from its own seed (at
    another length than the run's own, a stream of its own derived from that seed)."""
    from torchrl.envs import RewardScaling

    from marl.shaping import IdleCost, OwnCredit, PotentialShaping, TrainingBound
    from marl.torchrl_env import SwimmerEnv, stack_observations, with_transforms

    cfg = configs[0]
    sc = swimmer_config(cfg, m)
    seeds = [c.seed if m == cfg.n_swimmers else int(np.random.SeedSequence([c.seed, m]).generate_state(1, np.uint64)[0] >> 1) for c in configs]
    env_kwargs = {**dataclasses.asdict(sc), "max_steps": cfg.train_episode_steps}
    base_env = SwimmerEnv(batch_size=len(configs) * cfg.n_envs, seed=seeds, joint_action=algo.joint_action, **env_kwargs)
    transforms = []  # one TransformedEnv over the base, its transforms in turn
    if cfg.train_gap_bound:  # first: shaping then sees the step as terminal
        transforms.append(TrainingBound(cfg.train_gap_bound, m, sc.d_lower, sc.d_upper, sc.r_terminate))
    if cfg.own_credit:
        transforms.append(OwnCredit(cfg.own_credit, m))
    if cfg.idle_cost:
        transforms.append(IdleCost(cfg.idle_cost))
    if cfg.shaping_coef:
        transforms.append(PotentialShaping(cfg.shaping_coef, cfg.gamma, m))
    if cfg.reward_scale != 1.0:
        transforms.append(RewardScaling(0.0, cfg.reward_scale, in_keys=list(base_env.reward_keys)))
    env = stack_observations(with_transforms(base_env, transforms), cfg.obs_frames)
    return base_env, with_transforms(env, algo.env_transforms())


def initial_actor(cfg: TrainConfig, run_dir: Path | None = None) -> dict:
    """The actor state of the run or checkpoint `cfg.init_actor` names (with --pair-candidates,
    the curriculum's student in `run_dir`), checked to fit this run's actor: the same actor
    settings, the same mode or another decentralized one (ctde's and ippo's actors are one
    network; their critics differ and start afresh), and an actor that acts at each of this
    run's lengths. ValueError saying what does not fit."""
    from marl import algorithms, curriculum
    from marl.policy import check_length
    from marl.run_folder import find_checkpoint, load_checkpoint
    from marl.train_config import config_from_dict

    path = Path(cfg.init_actor) if cfg.init_actor else curriculum.student_dir(run_dir)
    flag = f"--init-actor {cfg.init_actor}" if cfg.init_actor else f"the curriculum's student {path}"
    try:
        ck = load_checkpoint(path if path.is_file() else find_checkpoint(path))
    except FileNotFoundError as e:  # not a failure to write: name the start that is missing
        raise ValueError(f"{flag}: {e}, expected a run folder or a checkpoint") from None
    src = config_from_dict(ck["config"])
    fields = ("hidden", "obs_encoding", "obs_frames", "share_actor", "swimmer_index", "sense_neighbour_arms", "sense_chain_ends", "sense_behind")

    def same_inputs(k: str) -> bool:  # a pair senses with sense_behind "head" as with "all": a pair's actor of either fits
        return getattr(src, k) == getattr(cfg, k) or (
            k == "sense_behind" and lengths_of(src) == (2,) and {src.sense_behind, cfg.sense_behind} == {"all", "head"})

    differ = [f"{k}: {getattr(src, k)!r} there, {getattr(cfg, k)!r} here" for k in fields if not same_inputs(k)]
    if src.mode != cfg.mode and not (algorithms.get(src.mode).decentralized and algorithms.get(cfg.mode).decentralized):
        differ.insert(0, f"mode: {src.mode!r} there, {cfg.mode!r} here")
    if differ:
        raise ValueError(f"{flag}: its actor is not this run's ({'; '.join(differ)})")
    for m in lengths_of(cfg):
        check_length(src, m)
    return ck["actor"]


def kickstart_teachers(configs: list[TrainConfig]) -> list:
    """Each run's kickstarting teacher (--kickstart; `marl.distill.Teacher`, loaded once per
    folder), checked to label every chain length the run trains on and, when it is
    decentralized, to read the run's own observations (a run that chooses joint actions learns
    from a teacher that reads the joint state). ValueError naming what does not fit."""
    from marl import algorithms
    from marl.distill import Teacher

    loaded = {}
    for c in configs:
        if c.kickstart in loaded:
            continue
        try:
            teacher = Teacher(Path(c.kickstart))
        except FileNotFoundError as e:
            raise ValueError(f"--kickstart {c.kickstart}: {e}, expected a run folder or a checkpoint") from None
        for m in lengths_of(c):
            teacher.check_length(m, f"--kickstart {c.kickstart}: the run's --n-swimmers / --train-lengths")
        if algorithms.get(c.mode).joint_action and not teacher.joint:
            raise ValueError(f"--kickstart {c.kickstart}: a {teacher.cfg.mode} run, whose actor reads each swimmer's observation; "
                             f"--mode {c.mode} reads the joint state: expected a teacher that does too (a centralized run)")
        teacher.check_student(c)
        loaded[c.kickstart] = teacher
    return [loaded[c.kickstart] for c in configs]


def kickstart_labels(teachers: list, data, E: int, joint_action: bool) -> torch.Tensor:
    """The teachers' labels of a batch (K*E systems, replica r's systems labelled by teacher
    r): each swimmer's most likely action (K*E, T, N), or for a mode that chooses joint actions
    the joint action they make (`marl.joint`'s index, (K*E, T))."""
    import torch

    from marl import joint

    codes = [t.act(data[r * E : (r + 1) * E].cpu()) for r, t in enumerate(teachers)]
    return torch.from_numpy(np.concatenate([joint.encode(c) if joint_action else c for c in codes]))


def kickstart_weight(cfg: TrainConfig, frames: int) -> float:
    """The kickstarting term's weight in the update after `frames` steps: --kickstart-coef,
    falling linearly to 0 at --kickstart-decay-steps when that is set."""
    if not cfg.kickstart_decay_steps:
        return cfg.kickstart_coef
    return cfg.kickstart_coef * max(0.0, 1.0 - frames / cfg.kickstart_decay_steps)


class Stopped(KeyboardInterrupt):
    """A run stopped by a signal other than SIGINT (SIGTERM): handled like Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum, frame):
    raise Stopped(signum)


@contextlib.contextmanager
def signals_deferred():
    """SIGINT and SIGTERM wait while the block runs: one that arrives meanwhile is raised again
    once it is done, to the handlers there were before (in the main thread, where Python
    handles signals; elsewhere the block runs as it is). An update's outputs are written
    inside it, so that a Ctrl-C or a scheduler's SIGTERM never leaves one replica of a group
    at the new update and another at the last."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = []
    previous = {s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        if pending:
            signal.raise_signal(pending[0])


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
    from marl.train_config import changed_settings, config_from_dict

    saved = dataclasses.asdict(config_from_dict(load_checkpoint(run_dir / "last.pt")["config"]))
    differ = changed_settings(saved, dataclasses.asdict(cfg), ("in last.pt", "in config.json"))
    if differ and not accept_changes:
        raise ValueError(f"config.json was edited since last.pt was written ({'; '.join(differ)}); "
                         "resume with --accept-config-changes to train on with the edit, or restore config.json")


def main(argv: list[str] | None = None) -> int:
    command = parse_args(argv)
    configs, run_dirs, resume = command.configs, command.run_dirs, command.resume
    cfg = configs[0]
    if cfg.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            print(f"python -m marl.train: error: --device {cfg.device}: no CUDA device is available here", file=sys.stderr)
            return 2
    from marl import curriculum

    for c, run_dir in zip(configs, run_dirs):
        if resume and not resumable(c, run_dir):
            print(f"error: {run_dir} has no last.pt to resume from", file=sys.stderr)
            return 2
        if not resume and ((run_dir / "last.pt").exists() or curriculum.folder(run_dir).exists()):
            print(f"error: {run_dir} already holds a run{' (its curriculum)' if not (run_dir / 'last.pt').exists() else ''}; "
                  f"use --resume {run_dir} or another --out", file=sys.stderr)
            return 2
    locks = []

    def release():
        for lock in locks:
            lock.release()

    try:
        for run_dir in run_dirs:
            locks.append(RunLock(run_dir).acquire())
        if resume:
            for c, run_dir in zip(configs, run_dirs):
                if not _in_curriculum(c, run_dir):
                    _check_resume(run_dir, c, command.accept_config_changes)
        else:  # a start or a teacher that does not fit is refused before anything is written
            if cfg.init_actor:
                for c in configs:
                    initial_actor(c)
            if cfg.kickstart:
                kickstart_teachers(configs)
    except RunFolderBusy as e:
        release()
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        release()
        print(f"error: cannot write into {e.filename or run_dirs[0]}: {e.strerror}", file=sys.stderr)
        return 2
    except ValueError as e:
        release()
        print(f"error: cannot {'resume' if resume else 'start'} {', '.join(map(str, run_dirs))}: {e}", file=sys.stderr)
        return 2
    print(f"run folder{'s' if len(run_dirs) > 1 else ''}: {', '.join(map(str, run_dirs))}", file=sys.stderr)
    # SIGTERM (a scheduler's preemption, `kill`) stops a run like Ctrl-C: after the last
    # complete update, resumable. (Background jobs of a script ignore SIGINT, so this is
    # also the way to stop those.)
    # The binding loads numpy's C API on its first array; a KeyboardInterrupt raised inside
    # that import would reach Rust as a failed import. Load it before a signal can arrive.
    from marl import _kernel

    _kernel.Swimmers(np.full((1, 1), 12.0), np.ones((1, 2, 2), bool), tabulate=False).gaps()
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        rows = _train(configs, run_dirs, _prepare_start(configs, run_dirs, resume, True), True)
    except KeyboardInterrupt as e:
        if all(resumable(c, d) for c, d in zip(configs, run_dirs)):
            print(f"\ninterrupted; continue with: python -m marl.train --resume {' '.join(map(str, run_dirs))}", file=sys.stderr)
        else:
            print("\ninterrupted before the first update: nothing was saved to resume, start the run again", file=sys.stderr)
        # The shell's convention for a process ended by a signal: 128 + its number (130, 143).
        return 128 + getattr(e, "signum", signal.SIGINT)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: cannot write into {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)  # main may run inside a longer-lived process
        release()
    for run_dir, row in zip(run_dirs, rows):
        print(json.dumps({"run_dir": str(run_dir), **row}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
