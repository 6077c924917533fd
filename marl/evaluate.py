"""Evaluation of a policy as in the paper: a replay from all arms extended at d = 20.

    python -m marl.evaluate RUN_DIR [--deterministic] [--steps N] [--checkpoint best.pt] [--n-swimmers M] [--start-gap G]

prints JSON (progress goes to stderr). Keys: ``run``, ``checkpoint`` (best.pt, or last.pt
when the run has not been evaluated yet and ``--checkpoint`` is not given), ``mode``,
``deterministic``, and from `summarize`: ``steps`` (steps the episode lasted within the
replay), ``terminated`` (it ended at a bound or in contact), ``return`` (sum of the paper's
rewards, Eq. 4), ``mean_displacement_per_step`` (the swimmers' mean centroid displacement),
``single_displacement_per_step`` (a lone N-G swimmer's), ``ratio_to_single`` (their ratio),
``gap_min`` / ``gap_max`` over the last quarter, ``ratio_last_quarter`` (the ratio over the
last quarter of the steps it lasted: the gait it holds, without the approach from d = 20 that
the whole-episode ratio pays for; what compares with the prescribed chains of
`marl.strokes`, which start closed up), ``switch_step`` (where the approach ends: the
arm states and gaps repeat with period ``gait_period`` for 5 periods; None if they never
do), ``stages`` (each with ``name``, ``start``, ``end``) and ``lag`` (the front swimmer lags
the back one by k steps when a_front(t) = a_back(t - k) for the N-G stroke 1, 2, 1, 2, k mod
4; a list, neighbour by neighbour, for N > 2; None unless both swim it). Decentralized
policies act per swimmer from their own observations. The reward is always the paper's.
``--n-swimmers M`` replays a policy that acts at any chain length (`marl.policy`) in a chain of
M. ``--start-gap G`` starts it from every gap G instead of 20 (``start_gap`` in the output), a
diagnostic: a learned gait that settles at the same gaps from every start holds them itself.
The replay runs on one thread (``--threads``): a one-system replay is several times slower
on more.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from marl.cli import ArgumentParser, check_threads, nonnegative_int, use_threads
from marl.config import SwimmerConfig
from marl.layout import state_arms
from marl.strokes import lag_between, single_swimmer_speed

PAPER_GAP = 20.0
NO_MOTION = 1e-6
"""Mean displacement per step (radii) below which a repeating gait gets nowhere."""


def paper_start(n_swimmers: int, gap: float = PAPER_GAP) -> dict:
    """The paper's evaluation start: every arm extended, every gap 20 (or `gap`)."""
    return {"gaps": [gap] * (n_swimmers - 1), "extended": [[True, True]] * n_swimmers}


def rollout(actor, mode: str, config: SwimmerConfig, steps: int, deterministic: bool, batch: int = 1, seed: int = 0, progress: bool = False,
            start_gap: float = PAPER_GAP) -> dict:
    """Runs `batch` episodes of at most `steps` steps from the paper's start (every gap
    `start_gap` instead of 20 for a diagnostic: which gap a gait settles at). Returns arrays
    over time: reward (T, B), displacement (T, B, N), gaps (T+1, B, N-1), arms (T+1, B, N, 2),
    alive (T, B) (False after an episode's end), ended (B,): the episode ended (terminated or
    truncated) within the budget, and terminated (B,): it ended at a bound or in contact.
    `progress` shows a bar on stderr.

    A loop of its own rather than `EnvBase.rollout`: it records the kernel's float64 gaps
    (the TensorDict holds them scaled, in float32) and restarts a finished system from the
    paper's start, where rollout's partial reset would draw a random one. A TorchRL
    `ProbabilisticActor` acts as `marl.models.sampler` (the same actions, its network
    unrolled); any other TensorDict policy acts as it is."""
    import torch
    from torchrl.modules import ProbabilisticActor

    from marl import algorithms, models
    from marl.torchrl_env import SwimmerEnv

    env = base = SwimmerEnv(batch_size=batch, seed=seed, joint_action=algorithms.get(mode).joint_action, **dataclasses.asdict(config))
    if isinstance(actor, ProbabilisticActor):
        actor = models.sampler(actor, deterministic=deterministic)
    n = config.n_swimmers
    start = paper_start(n, start_gap)
    td = base.reset_to(**start)
    rewards, disps, alive = [], [], []
    gaps, arms = [base.gaps().copy()], [_arms(td, n)]
    live = np.ones(batch, bool)
    ended = np.zeros(batch, bool)
    terminated = np.zeros(batch, bool)
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from tqdm import tqdm

    kind = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(kind):
        for _ in tqdm(range(steps), disable=not progress, unit="step", file=sys.stderr, leave=False):
            td = actor(td)
            out = env.step(td)["next"]
            rewards.append(np.where(live, out["reward"][:, 0].numpy(), 0.0))
            disps.append(out["displacement"].numpy() * live[:, None])
            alive.append(live.copy())
            gaps.append(base.gaps().copy())
            arms.append(_arms(out, n))
            done = out["done"][:, 0].numpy()
            ended |= done & live
            terminated |= out["terminated"][:, 0].numpy() & live
            live &= ~done
            if not live.any():
                break
            if done.any():
                # Finished systems start over so the others can go on; `alive` masks them.
                idx = np.flatnonzero(done)
                out = base.reset_to(**start, indices=idx)
            td = out
    return {
        "reward": np.array(rewards),
        "displacement": np.array(disps),
        "gaps": np.array(gaps),
        "arms": np.array(arms),
        "alive": np.array(alive),
        "ended": ended,
        "terminated": terminated,
    }


def _arms(td, n: int) -> np.ndarray:
    return state_arms(td["state"].numpy(), n) > 0.5


def detect_stages(arms: np.ndarray, gaps: np.ndarray, cycles: int = 5, max_period: int = 16, tol: float = 1e-3,
                  displacement: np.ndarray | None = None) -> dict:
    """Approach until the pattern of arm states and gaps repeats with some period P for
    `cycles` periods in a row, then synchronization. `arms` (T, N, 2), `gaps` (T, N-1). With
    the steps' `displacement` (T-1, N): a repeating pattern in which the swimmers do not move
    (idle, or reciprocal strokes that by the scallop theorem get nowhere) is "no net motion",
    not a synchronized gait."""
    T = len(gaps)
    best = None
    for p in range(1, max_period + 1):
        if T < (cycles + 1) * p:
            break
        same = np.all(arms[p:] == arms[:-p], axis=(1, 2)) & np.all(np.abs(gaps[p:] - gaps[:-p]) < tol, axis=1)
        run = cycles * p
        if len(same) < run:
            continue
        window = np.convolve(same.astype(int), np.ones(run, int), "valid")
        hits = np.flatnonzero(window == run)
        if hits.size and (best is None or hits[0] < best[0]):
            best = (int(hits[0]), p)
    if best is None:
        return {"switch_step": None, "gait_period": None, "stages": [{"name": "approach", "start": 0, "end": T - 1}]}
    t, p = best
    moving = displacement is None or float(np.abs(displacement[t:].mean(axis=1).mean())) > NO_MOTION
    stages = ([{"name": "approach", "start": 0, "end": t}] if t > 0 else []) + [
        {"name": "synchronization" if moving else "no net motion", "start": t, "end": T - 1}
    ]
    return {"switch_step": t, "gait_period": p, "stages": stages}


def summarize(trace: dict, config: SwimmerConfig) -> dict:
    """The evaluation numbers of the first episode of a `rollout` trace."""
    alive = trace["alive"][:, 0]
    steps = int(alive.sum())
    n = config.n_swimmers
    disp = trace["displacement"][:steps, 0]
    gaps = trace["gaps"][: steps + 1, 0]
    arms = trace["arms"][: steps + 1, 0]
    kernel = {k: getattr(config, k) for k in ("radius", "arm_extended", "arm_contracted", "viscosity", "mobility", "integrator", "substeps")}
    v_single = single_swimmer_speed(**kernel)
    own = disp.sum(axis=0) / max(steps, 1)  # each swimmer's mean displacement per step
    mean = float(own.mean())
    q = slice(3 * (steps + 1) // 4, steps + 1)
    out = {
        "steps": steps,
        "terminated": bool(trace["terminated"][0]),
        "return": float(trace["reward"][:steps, 0].sum()),
        "mean_displacement_per_step": mean,
        "single_displacement_per_step": v_single,
        "ratio_to_single": mean / v_single,
        "ratio_last_quarter": float(disp[3 * steps // 4 :].mean()) / v_single if steps else 0.0,
        # Each swimmer's own (rear first): in a chain that loses a swimmer, who it is.
        "swimmer_ratios": (own / v_single).tolist(),
        "gap_min": float(gaps[q].min()) if n > 1 else None,
        "gap_max": float(gaps[q].max()) if n > 1 else None,
    }
    out.update(detect_stages(arms, gaps, displacement=disp))
    if n > 1:
        lags = [lag_between(arms[q, k], arms[q, k + 1]) for k in range(n - 1)]
        out["lag"] = lags[0] if n == 2 else lags
    return out


def evaluate_policy(algorithm, actor, index: int) -> dict:
    """The evaluation of a training run (its `marl.algorithms.Algorithm`, with the run's
    `TrainConfig` and task): a deterministic and `eval_episodes` stochastic replays of
    `eval_steps` steps from the paper's start, on their own RNG so that evaluating does not
    change the training run. The actor acts as the algorithm's evaluation and collection
    policies (`marl.models.sampler`: the same actions as the actor's, cheaper)."""
    import torch

    cfg, sc = algorithm.cfg, algorithm.sc
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(evaluation_seed(cfg.seed, index))
        det = rollout(algorithm.evaluation_policy(actor), cfg.mode, sc, cfg.eval_steps, True)
        sto = rollout(algorithm.collection_policy(actor), cfg.mode, sc, cfg.eval_steps, False, batch=cfg.eval_episodes)
    return _evaluation(det, sto, sc)


def evaluation_seed(seed: int, index: int) -> int:
    """The seed of a run's `index`-th evaluation's stochastic replays: ``seed * 100003 +
    index``, modulo 2**63 (torch's seeds are 64-bit integers; a run's seed may be any in
    [0, 2**63))."""
    return (seed * 100_003 + index) % 2**63


def evaluate_replicas(replicas, index: int, sc: SwimmerConfig | None = None) -> list[dict]:
    """The evaluations of every replica of a training run (`marl.replicas.Replicas`), as
    `evaluate_policy` makes a single run's, in one batched replay: each replica's deterministic
    replay and its `eval_episodes` stochastic ones are systems of one env, its draws from its
    own generator seeded as a single run's evaluation is (`evaluation_seed`). `sc`:
    the task to replay (default the run's; another chain length for an actor of any length)."""
    import torch

    from marl.replicas import replica_policy

    algorithm, K = replicas.algorithm, replicas.K
    cfg, sc = algorithm.cfg, (algorithm.sc if sc is None else sc)
    E = cfg.eval_episodes
    generators = [torch.Generator().manual_seed(evaluation_seed(a.cfg.seed, index)) for a in replicas.algorithms]
    deterministic = replica_policy(replicas, algorithm.evaluation_policy(replicas.actor))
    stochastic = replica_policy(replicas, algorithm.collection_policy(replicas.actor), generators)
    with torch.no_grad():
        det = rollout(deterministic, cfg.mode, sc, cfg.eval_steps, True, batch=K)
        sto = rollout(stochastic, cfg.mode, sc, cfg.eval_steps, False, batch=K * E)
    return [_evaluation(_systems(det, r, 1), _systems(sto, r * E, E), sc) for r in range(K)]


def evaluate_lengths(replicas, index: int, lengths: tuple) -> list[dict]:
    """`evaluate_replicas` of a run that trains at each of `lengths`: the run's own length's
    evaluation, and with several lengths also each one's deterministic ratio, return, steps
    largest gap and last quarter's ratio (``det_ratio_n3``, ...), their mean ratio
    (``det_ratio_lengths_mean``) and what picks best.pt, ``det_reach_lengths_mean``: the mean over
    the lengths of each ratio times the share of the replay's ``eval_steps`` it lasted (a chain
    that loses a swimmer a quarter of the way in counts a quarter of its ratio, as a single
    length's return counts only the steps it lasted)."""
    from marl.train_config import swimmer_config

    cfg = replicas.algorithm.cfg
    if len(lengths) == 1:
        return evaluate_replicas(replicas, index)
    per_length = {m: evaluate_replicas(replicas, index, swimmer_config(cfg, m)) for m in lengths}
    out = []
    for r in range(replicas.K):
        ev = dict(per_length[cfg.n_swimmers][r])
        for m in lengths:
            e = per_length[m][r]
            ev.update({f"det_ratio_n{m}": e["det_ratio_to_single"], f"det_return_n{m}": e["det_return"],
                       f"det_steps_n{m}": e["det_steps"], f"det_gap_max_n{m}": e["det_gap_max"],
                       f"det_ratio_last_quarter_n{m}": e["det_ratio_last_quarter"]})
        ev["det_ratio_lengths_mean"] = float(np.mean([per_length[m][r]["det_ratio_to_single"] for m in lengths]))
        ev["det_reach_lengths_mean"] = float(np.mean([per_length[m][r]["det_ratio_to_single"] * per_length[m][r]["det_steps"] / cfg.eval_steps
                                                      for m in lengths]))
        out.append(ev)
    return out


def score(ev: dict, best_by: str = "mean") -> float:
    """What picks best.pt among a run's evaluations: the deterministic replay's return (with
    several training lengths and `best_by` "own", the run's own length's), or with several
    training lengths the mean of their ratios (returns grow with the length), each counted for
    the share of the replay it lasted (``det_reach_lengths_mean``: a snapshot whose chain loses
    a swimmer early is not picked for its speed until then). Evaluations written before that
    key existed are scored by their mean ratio."""
    if best_by == "own":
        return ev["det_return"]
    if "det_reach_lengths_mean" in ev:
        return ev["det_reach_lengths_mean"]
    return ev.get("det_ratio_lengths_mean", ev["det_return"])


def closing_summary(metrics: list, evals: list, last_row: dict | None = None, best_by: str = "mean") -> dict:
    """A run's closing summary: its last metrics row and its best deterministic evaluation
    (``best_ratio_to_single``, ``best_frames``, as `score` picks best.pt)."""
    row = dict(last_row if last_row is not None else (metrics[-1] if metrics else {}))
    if evals:
        top = max(evals, key=lambda ev: score(ev, best_by))
        row["best_ratio_to_single"] = top["det_ratio_to_single"]
        row["best_frames"] = top["frames"]
    return row


def _systems(trace: dict, first: int, count: int) -> dict:
    """The part of a `rollout` trace of systems first .. first + count - 1."""
    part = slice(first, first + count)
    return {k: (v[part] if k in ("ended", "terminated") else v[:, part]) for k, v in trace.items()}


def _evaluation(det_trace: dict, sto: dict, sc: SwimmerConfig) -> dict:
    det = summarize(det_trace, sc)
    returns = sto["reward"].sum(0)
    ratios = sto["displacement"].mean(-1).sum(0) / np.maximum(sto["alive"].sum(0), 1) / det["single_displacement_per_step"]
    return {
        "det_return": det["return"],
        "det_ratio_to_single": det["ratio_to_single"],
        "det_ratio_last_quarter": det["ratio_last_quarter"],
        "det_gap_min": det["gap_min"],
        "det_gap_max": det["gap_max"],
        "det_lag": det.get("lag"),
        "det_switch_step": det["switch_step"],
        "det_steps": det["steps"],
        "stoch_return_mean": float(returns.mean()),
        "stoch_ratio_mean": float(ratios.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m marl.evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--deterministic", action="store_true", help="take the most likely action (default: sample)")
    ap.add_argument("--steps", type=int, default=16384, help="steps of the replay (default: one episode, 16384)")
    ap.add_argument("--checkpoint", default=None, help="checkpoint file in RUN_DIR (default best.pt, last.pt if the run has no best.pt yet)")
    ap.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the stochastic replay")
    ap.add_argument("--n-swimmers", type=int, default=None, help="replay in a chain of this many swimmers (an actor that acts at any length)")
    ap.add_argument("--sense-behind", choices=["all", "head", "none"], default=None,
                    help="replay with these swimmers sensing their neighbour behind (default: the run's own sensing)")
    ap.add_argument("--start-gap", type=float, default=PAPER_GAP,
                    help=f"every gap at the start, all arms extended (default the paper's {PAPER_GAP:g}; another for a diagnostic)")
    ap.add_argument("--threads", type=int, default=1, help="torch and kernel threads (default 1)")
    args = ap.parse_args(argv)
    if not 8 <= args.steps <= 2**24:
        ap.error(f"--steps must be an integer in [8, 16777216], got {args.steps}")
    lo, hi = SwimmerConfig.d_lower, SwimmerConfig.d_upper
    if not lo < args.start_gap < hi:  # NaN fails too
        ap.error(f"--start-gap must lie in ({lo:g}, {hi:g}) (d_lower, d_upper), got {args.start_gap}")
    check_threads(ap, args.threads)
    from marl.run_folder import find_checkpoint

    try:
        path = find_checkpoint(args.run_dir, args.checkpoint)
    except FileNotFoundError as e:
        ap.error(str(e))
    print(f"evaluating {path}", file=sys.stderr)
    use_threads(args.threads)
    import torch

    from marl.policy import load_policy

    torch.manual_seed(args.seed)
    try:
        actor, cfg, config = load_policy(path, args.n_swimmers, args.sense_behind)
    except ValueError as e:
        ap.error(str(e))
    trace = rollout(actor, cfg.mode, config, args.steps, args.deterministic, seed=args.seed, progress=True, start_gap=args.start_gap)
    result = {"run": str(args.run_dir), "checkpoint": path.name, "mode": cfg.mode, "deterministic": args.deterministic,
              "n_swimmers": config.n_swimmers, "sense_behind": config.sense_behind, "start_gap": args.start_gap}
    result.update(summarize(trace, config))
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0



if __name__ == "__main__":
    raise SystemExit(main())
