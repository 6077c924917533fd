"""A trained agent (centralized, ctde or ippo) against the exact solution of the task (a diagnostic).

    python experiments/exact_solution.py --out runs/exact --spacing 0.1
    python experiments/compare_exact.py RUN_DIR --exact runs/exact/exact_values.npz

Replays the run's policy deterministically from the paper's start and, at every visited
state s, looks one step ahead with the kernel under every joint action: Q*(s, a) = r +
gamma V*(s') with V* of the exact solution (value iteration, linear in the gap). The
decentralized modes choose among 9 joint actions (both swimmers idle included; the
centralized agent's 8 exclude it), and are judged over those. Prints JSON:

- per stage (approach / synchronization): how often the policy takes a greedy action of Q*,
  and the mean regret Q*(s, a*) - Q*(s, a_policy) per step (in the paper's reward units);
- the policy's own discounted return from the start against V* there;
- with a checkpoint that holds a critic of the joint state (last.pt of centralized or ctde): the critic's value (divided by the run's
  reward scale) against the policy's own return-to-go along the replay and against V*, and
  both as a function of the gap from the paper's arm state (every arm extended): does the
  critic know that a smaller gap is worth more, and by how much?

The exact solution only judges here; it never trains anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl import algorithms, joint  # noqa: E402
from marl.joint import arm_config, config_arms  # noqa: E402
from marl.config import SwimmerConfig  # noqa: E402
from marl.evaluate import detect_stages, paper_start  # noqa: E402
from marl.torchrl_env import GROUP, SwimmerEnv  # noqa: E402
from marl.run_folder import load_checkpoint, load_module_state  # noqa: E402
from marl.train_config import config_from_dict, swimmer_config  # noqa: E402

PROFILE_GAPS = (6.5, 7.0, 7.5, 8.0, 9.0, 10.0, 11.0, 12.0, 14.0, 17.0, 20.0, 25.0)


def interp_v(V: np.ndarray, grid: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """V*(c, d), linear in d on the grid (as the value iteration itself)."""
    h = grid[1] - grid[0]
    pos = np.clip((d - grid[0]) / h, 0, len(grid) - 1 - 1e-9)
    lo = pos.astype(int)
    w = pos - lo
    return (1 - w) * V[c, lo] + w * V[c, lo + 1]


def action_codes(mode: str) -> np.ndarray:
    """The joint actions a mode chooses among, as per-swimmer codes (A, 2): the centralized
    agent's 8 (joint action j is row j), and for the decentralized modes also both idle (row 8)."""
    codes = joint.decode(np.arange(joint.n_joint_actions(2)), 2)
    return codes if algorithms.get(mode).joint_action else np.vstack([codes, [[0, 0]]])


def lookahead(sc, V, grid, gamma, configs: np.ndarray, gaps: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """Q*(s, a) for states (configs[i], gaps[i]) and every joint action of `codes` (A, 2): (T, A)."""
    n_act = len(codes)
    T = len(configs)
    tb = sc.task_batch(T * n_act, 0)
    for i in range(T):
        for a in range(n_act):
            tb.reset_one(i * n_act + a, gaps=[float(gaps[i])], extended=config_arms(int(configs[i]), 2))
    res = tb.step(np.tile(codes, (T, 1)))
    nxt_c = arm_config((res.state[:, :4] > 0.5).reshape(-1, 2, 2))
    nxt_d = tb.gaps()[:, 0]
    q = res.reward + gamma * (~res.terminated) * interp_v(V, grid, nxt_c, nxt_d)
    return q.reshape(T, n_act)


def load(path: Path):
    ck = load_checkpoint(path)
    cfg = config_from_dict(ck["config"])
    if cfg.n_swimmers != 2:
        raise ValueError(f"this diagnostic is for runs of two swimmers, got n_swimmers {cfg.n_swimmers}")
    sc = swimmer_config(cfg)
    actor, critic = algorithms.make(cfg, sc).networks()
    load_module_state(actor, ck["actor"])
    # The values here are of the joint state: a critic that reads only a swimmer's own
    # observation (ippo's) is not compared.
    has_critic = "critic" in ck and algorithms.get(cfg.mode).centralized_critic
    if has_critic:
        load_module_state(critic, ck["critic"])
    return cfg, sc, actor, (critic if has_critic else None), ck.get("frames")


def replay(actor, mode: str, sc, steps: int):
    """Deterministic replay from the paper's start: configs, gaps, inputs (T+1: what the
    critic reads, the joint state and the swimmers' observations), actions (rows of
    `action_codes(mode)`), rewards (T)."""
    joint_action = algorithms.get(mode).joint_action
    env = base = SwimmerEnv(batch_size=1, seed=0, joint_action=joint_action, **dataclasses.asdict(sc))
    rows = {tuple(c): i for i, c in enumerate(action_codes(mode))}
    td = base.reset_to(**paper_start(2))
    keep = lambda td: td.select("state", (GROUP, "observation"))[0].clone()
    states, actions, rewards, gaps = [keep(td)], [], [], [float(base.gaps()[0, 0])]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(steps):
            td = actor(td)
            if joint_action:
                actions.append(int(td["action"][0]))
            else:
                actions.append(rows[tuple(int(a) for a in td[GROUP, "action"][0])])
            out = env.step(td)["next"]
            rewards.append(float(out["reward"][0, 0]))
            states.append(keep(out))
            gaps.append(float(base.gaps()[0, 0]))
            if bool(out["done"][0, 0]):
                break
            td = out
    states = torch.stack(states)
    configs = arm_config((states["state"][:, :4].numpy() > 0.5).reshape(-1, 2, 2))
    return configs, np.array(gaps), states, np.array(actions), np.array(rewards)


def state_value(critic, states) -> np.ndarray:
    """The critic's value of the replay's inputs (T,) (ctde's: the front swimmer's, which
    with the joint state alone is every swimmer's)."""
    with torch.no_grad():
        out = critic(states.clone())
    v = out.get((GROUP, "state_value"), None)
    return (out["state_value"][..., 0] if v is None else v[..., 0, 0]).numpy().astype(float)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--exact", type=Path, required=True, help="exact_values.npz of experiments/exact_solution.py")
    ap.add_argument("--checkpoint", default="last.pt", help="checkpoint in RUN_DIR (last.pt holds the critic; default last.pt)")
    ap.add_argument("--steps", type=int, default=4096, help="steps of the replay (default 4096)")
    args = ap.parse_args(argv)
    if args.steps < 8:
        ap.error(f"--steps must be >= 8, got {args.steps}")
    for p in (args.run_dir / args.checkpoint, args.exact):
        if not p.is_file():
            ap.error(f"no file at {p}")
    try:
        cfg, sc, actor, critic, frames = load(args.run_dir / args.checkpoint)
    except ValueError as e:
        ap.error(str(e))
    ex = np.load(args.exact)
    if "n_swimmers" in ex and int(ex["n_swimmers"]) != 2:
        ap.error(f"{args.exact} is the exact solution of a chain of {int(ex['n_swimmers'])}: this judges pairs (exact_solution.py --n-swimmers 2)")
    if "d_soft" in ex and float(ex["d_soft"]) != SwimmerConfig().d_soft:
        ap.error(f"{args.exact} solves a task with d_soft {float(ex['d_soft']):g}: runs are judged on the paper's reward (d_soft {SwimmerConfig().d_soft:g})")
    grid, V = ex["grid"], ex["V"]
    gamma = cfg.gamma
    if "gamma" not in ex or not np.isclose(float(ex["gamma"]), gamma, rtol=0, atol=1e-12):
        found = float(ex["gamma"]) if "gamma" in ex else "none"
        ap.error(f"{args.exact} solves the task with discount {found}, the run trains with {gamma}: solve it again with --gamma {gamma}")

    configs, gaps, states, actions, rewards = replay(actor, cfg.mode, sc, args.steps)
    T = len(actions)
    Q = lookahead(sc, V, grid, gamma, configs[:T], gaps[:T], action_codes(cfg.mode))
    best = Q.max(axis=1)
    regret = best - Q[np.arange(T), actions]
    greedy = regret <= 1e-9 * np.maximum(1.0, np.abs(best))
    arms = (states["state"][:, :4].numpy() > 0.5).reshape(-1, 2, 2)
    st = detect_stages(arms, gaps[:, None])
    switch = st["switch_step"] if st["switch_step"] is not None else T
    # The policy's own discounted return-to-go along the replay; the tail beyond the replay
    # is bootstrapped with V* at the last state (a small term: gamma^T V*).
    G = np.zeros(T + 1)
    G[T] = 0.0 if T < args.steps else float(interp_v(V, grid, configs[T : T + 1], gaps[T : T + 1])[0])
    for t in range(T - 1, -1, -1):
        G[t] = rewards[t] + gamma * G[t + 1]
    vstar = interp_v(V, grid, configs, gaps)

    def stage(sl):
        n = len(range(*sl.indices(T)))
        if n == 0:
            return None
        return {"steps": n, "greedy_fraction": float(greedy[sl].mean()), "mean_regret_per_step": float(regret[sl].mean())}

    out = {
        "run": str(args.run_dir),
        "mode": cfg.mode,
        "checkpoint": args.checkpoint,
        "frames": frames,
        "steps": T,
        "switch_step": st["switch_step"],
        "approach": stage(slice(0, switch)),
        "synchronization": stage(slice(switch, T)),
        "return_from_start": float(G[0]),
        "V_star_start": float(vstar[0]),
        "return_over_V_star": float(G[0] / vstar[0]),
    }
    if critic is not None:
        v = state_value(critic, states) / cfg.reward_scale
        sl = slice(0, T - T // 4)  # return-to-go is exact enough away from the replay's end
        out["critic"] = {
            "start": float(v[0]),
            "relative_error_vs_own_return": float(np.median(np.abs(v[sl] - G[sl]) / np.abs(G[sl]))),
            "relative_error_vs_V_star": float(np.median(np.abs(v[sl] - vstar[sl]) / np.abs(vstar[sl]))),
        }
        # V(d) from every arm extended (config 15): the critic against V*.
        # (A critic that reads observations sees each swimmer's as at an episode's start.)
        base = SwimmerEnv(batch_size=len(PROFILE_GAPS), seed=0, joint_action=True, **dataclasses.asdict(sc))
        for i, d in enumerate(PROFILE_GAPS):
            td = base.reset_to(gaps=[d], extended=[[True, True], [True, True]], indices=[i])  # every system's state
        vp = state_value(critic, td.select("state", (GROUP, "observation"))) / cfg.reward_scale
        vs = interp_v(V, grid, np.full(len(PROFILE_GAPS), 15), np.array(PROFILE_GAPS))
        out["profile_all_extended"] = [
            {"gap": d, "critic": round(float(a), 3), "V_star": round(float(b), 3)} for d, a, b in zip(PROFILE_GAPS, vp, vs)
        ]
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
