"""The task solved exactly, as a diagnostic: value iteration on a step map tabulated from the
kernel (16 arm configurations x a gap grid, 8 joint actions, deterministic dynamics).

    python experiments/exact_solution.py --out DIR [--spacing 0.05] [--steps 16384]

Writes DIR/exact_values.npz (gap grid, V, the greedy joint action per configuration and the
discount) and prints, as JSON, the greedy policy's replay from the paper's start through the real env:
the ratio to a lone swimmer, the gap range, the stages and the lag. This is what a learned
agent can at best reach under the paper's reward; it is never used to train one.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl import joint  # noqa: E402
from marl.joint import arm_config, config_arms  # noqa: E402
from marl.config import SwimmerConfig  # noqa: E402
from marl.evaluate import detect_stages, paper_start  # noqa: E402
from marl.io import atomic_write_bytes  # noqa: E402
from marl.strokes import lag_between, single_swimmer_speed  # noqa: E402

CONFIGS = 16  # arm states of a pair: bit 0 swimmer 0 arm 1, bit 1 arm 2, bit 2 swimmer 1 arm 1, bit 3 arm 2


def step_map(sc: SwimmerConfig, grid: np.ndarray):
    """For every configuration, joint action and start gap: reward, terminated, next config,
    next gap. Arrays of shape (16, 8, G)."""
    n_act = joint.n_joint_actions(2)
    shape = (CONFIGS, n_act, len(grid))
    reward, term, nxt_c, nxt_d = np.zeros(shape), np.zeros(shape, bool), np.zeros(shape, int), np.zeros(shape)
    codes = joint.decode(np.arange(n_act), 2)
    tb = sc.task_batch(len(grid), 0)
    for c in range(CONFIGS):
        for a in range(n_act):
            for i, d in enumerate(grid):
                tb.reset_one(i, gaps=[float(d)], extended=config_arms(c, 2))
            res = tb.step(np.tile(codes[a], (len(grid), 1)))
            reward[c, a], term[c, a] = res.reward, res.terminated
            arms = res.state[:, :4] > 0.5
            nxt_c[c, a] = arm_config(arms.reshape(-1, 2, 2))
            nxt_d[c, a] = tb.gaps()[:, 0]
    return reward, term, nxt_c, nxt_d


def value_iteration(reward, term, nxt_c, nxt_d, grid, gamma, tol=1e-9, max_iter=200_000):
    """V(c, d) on the grid, linear interpolation in d for the next state."""
    h = grid[1] - grid[0]
    pos = np.clip((nxt_d - grid[0]) / h, 0, len(grid) - 1 - 1e-9)
    lo = pos.astype(int)
    w = pos - lo
    V = np.zeros((CONFIGS, len(grid)))
    alive = ~term
    for it in range(max_iter):
        vn = (1 - w) * V[nxt_c, lo] + w * V[nxt_c, lo + 1]
        Q = reward + gamma * alive * vn
        new = Q.max(axis=1)
        delta = np.abs(new - V).max()
        V = new
        if delta < tol * (1 - gamma):
            break
    return V, Q.argmax(axis=1), it + 1


def replay(sc: SwimmerConfig, policy, grid, steps: int) -> dict:
    from marl.env import JointActionEnv

    env = JointActionEnv(**{k: getattr(sc, k) for k in sc.__dataclass_fields__})
    state, info = env.reset(seed=0, options=paper_start(2))
    gaps, arms, disp = [info["swimmer_0"]["gaps"][0]], [state[:4].reshape(2, 2) > 0.5], []
    for _ in range(steps):
        c = int(arm_config(arms[-1]))
        i = int(np.clip(round((gaps[-1] - grid[0]) / (grid[1] - grid[0])), 0, len(grid) - 1))
        state, r, te, tr, info = env.step(int(policy[c, i]))
        disp.append(np.mean([info[a]["displacement"] for a in info]))
        gaps.append(info["swimmer_0"]["gaps"][0])
        arms.append(state[:4].reshape(2, 2) > 0.5)
        if te or tr:
            break
    gaps, arms = np.array(gaps), np.array(arms)
    v1 = single_swimmer_speed(**{k: getattr(sc, k) for k in ("radius", "arm_extended", "arm_contracted", "viscosity", "mobility", "integrator", "substeps")})
    q = slice(3 * len(gaps) // 4, len(gaps))
    out = {
        "steps": len(disp),
        "mean_displacement_per_step": float(np.sum(disp) / len(disp)),
        "ratio_to_single": float(np.sum(disp) / len(disp) / v1),
        "gap_min": float(gaps[q].min()),
        "gap_max": float(gaps[q].max()),
        "lag": lag_between(arms[q, 0], arms[q, 1]),
    }
    out.update(detect_stages(arms, gaps[:, None]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--spacing", type=float, default=0.05, help="gap grid spacing (default 0.05)")
    ap.add_argument("--gamma", type=float, default=0.9997, help="discount (default the paper's 0.9997)")
    ap.add_argument("--steps", type=int, default=16384, help="steps of the greedy replay")
    args = ap.parse_args(argv)
    if not 0 < args.spacing <= 1:
        ap.error(f"--spacing must lie in (0, 1], got {args.spacing}")
    if not 0 < args.gamma < 1:
        ap.error(f"--gamma must lie in (0, 1), got {args.gamma}")
    sc = SwimmerConfig()
    grid = np.arange(sc.d_lower + args.spacing, sc.d_upper, args.spacing)
    maps = step_map(sc, grid)
    V, policy, iters = value_iteration(*maps, grid, args.gamma)
    buf = io.BytesIO()
    np.savez(buf, grid=grid, V=V, policy=policy, gamma=args.gamma)
    atomic_write_bytes(args.out / "exact_values.npz", buf.getvalue())
    result = {"grid_points": len(grid), "spacing": args.spacing, "iterations": iters}
    i20 = int(np.argmin(np.abs(grid - 20.0)))
    result["V_paper_start"] = float(V[15, i20])
    result.update(replay(sc, policy, grid, args.steps))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
