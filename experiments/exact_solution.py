"""The task solved exactly, as a diagnostic: dynamic programming on a step map tabulated from
the kernel (the swimmers' arm configurations x a grid of the gaps, every joint action,
deterministic dynamics), for a pair or a chain of three.

    python experiments/exact_solution.py --out DIR [--spacing 0.05] [--steps 16384]
    python experiments/exact_solution.py --out DIR --n-swimmers 3 [--spacing 0.25] [--coarse-from G]
        [--d-soft 5] [--solver modified|value]

Writes DIR/exact_values.npz (gap grid, V, the greedy joint action per configuration and grid
point, the discount, the number of swimmers and d_soft) and prints, as JSON, the greedy
policy's replay from the paper's start through the real env: the ratio to a lone swimmer, the
gap ranges, the stages and the lags. This is what a learned agent can at best reach under the
task's reward; no training recipe uses it (experiments/exact_students.py distils it into the
any-length actor as a diagnostic: what a decentralized swimmer that copies it holds).

A pair (16 arm configurations, 8 joint actions) is solved by value iteration on a uniform
grid up to d_upper. A chain of three (64 configurations, 26 joint actions, two gaps) is solved
by modified policy iteration in compiled Gauss-Seidel sweeps (numba; `--solver value` for
plain value iteration, 13x slower) until |V - V*| is bounded by 0.05 in the reward's units,
on a grid of both gaps that steps by `--spacing` (default 0.25) to d_upper, or up to
`--coarse-from` and by one radius beyond (cheaper, not resolved: docs/RESULTS.md); a swimmer
left behind still ends the episode at d_upper. The default grid takes 40 min and 18 GB on one
core (0.5: 7 min, 5 GB). For the chain the
replay also says how far the optimum is from a decentralized policy: for each swimmer, the
share of replay steps whose local view (its own arms, its neighbours' arms, the grid cells of
its adjacent gaps) recurs on the replay with a different own action, which no policy of that
view can reproduce (`local_view_conflicts`, and over the last quarter
`local_view_conflicts_held`). The replay's discounted return beside V at the start says
whether the grid keeps its promise.

Under the paper's reward (Eq. 4, the soft band paying r_soft instead of the displacement) a
chain of three earns more by a reciprocal stroke in the band than by swimming
(docs/RESULTS.md, "The soft band pays a stroke that goes nowhere"); `--d-soft 5` solves the
task without the band, the chains' training task, whose return is the displacement. There, at
the default grid, the greedy replay earns its V and swims the whole episode at 1.265; at 0.5
it does not (docs/RESULTS.md, "A chain of three").
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl import joint  # noqa: E402
from marl.joint import arm_config, config_arms  # noqa: E402
from marl.config import SwimmerConfig  # noqa: E402
from marl.evaluate import detect_stages, paper_start  # noqa: E402
from marl.io import atomic_write_bytes  # noqa: E402
from marl.strokes import lag_between, single_swimmer_speed  # noqa: E402

MAX_SWIMMERS = 3  # a chain of four would be 256 configurations x 80 actions x a 3-d grid


def n_configs(n: int) -> int:
    """Arm configurations of n swimmers (bit 2k + j: arm j + 1 of swimmer k, as marl.joint)."""
    return 4**n


def grid_points(grid: np.ndarray, n: int) -> np.ndarray:
    """Every combination of the n - 1 gaps on the grid, (G^(n-1), n-1), gap 1 slowest."""
    return np.stack(np.meshgrid(*[grid] * (n - 1), indexing="ij"), -1).reshape(-1, n - 1)


def start_state(sc: SwimmerConfig, base: dict, config: int, gaps: np.ndarray) -> dict:
    """A TaskBatch state (`base` from its get_state) with every system at arm configuration
    `config` and the gaps (B, N-1), nothing stepped yet."""
    n, B = sc.n_swimmers, len(gaps)
    ext = np.array(config_arms(config, n))
    lengths = np.where(ext, sc.arm_extended, sc.arm_contracted).sum(axis=1)
    rear = np.zeros((B, n))
    rear[:, 1:] = np.cumsum(lengths[:-1] + gaps, axis=1)  # rear sphere k+1 = front sphere k + gap k
    return dict(base, rear=rear, extended=np.broadcast_to(ext, (B, n, 2)).copy())


def step_map(sc: SwimmerConfig, grid: np.ndarray):
    """For every configuration, joint action and grid point of the gaps: reward, terminated,
    next configuration (arrays (C, A, P)) and next gaps (C, A, P, N-1), P = G^(N-1)."""
    n = sc.n_swimmers
    pts = grid_points(grid, n)
    n_act, P = joint.n_joint_actions(n), len(pts)
    shape = (n_configs(n), n_act, P)
    reward, term, nxt_c = np.zeros(shape), np.zeros(shape, bool), np.zeros(shape, np.int64)
    nxt_d = np.zeros(shape + (n - 1,))
    codes = joint.decode(np.arange(n_act), n)
    tb = sc.task_batch(P, 0)
    base = tb.get_state()
    for c in range(n_configs(n)):
        start = start_state(sc, base, c, pts)
        for a in range(n_act):
            tb.set_state(start)
            res = tb.step(np.tile(codes[a], (P, 1)))
            reward[c, a], term[c, a] = res.reward, res.terminated
            nxt_c[c, a] = arm_config(res.state[:, : 2 * n].reshape(P, n, 2) > 0.5)
            nxt_d[c, a] = tb.gaps()
    return reward, term, nxt_c, nxt_d


def corners(nxt_d: np.ndarray, grid: np.ndarray):
    """Multilinear interpolation on the grid (increasing, not necessarily uniform) of the gaps
    (..., N-1): flat grid-point indices and weights (..., 2^(N-1)), a gap off the grid valued
    at its edge."""
    G, m = len(grid), nxt_d.shape[-1]
    lo = np.clip(np.searchsorted(grid, nxt_d, side="right") - 1, 0, G - 2)
    w = np.clip((nxt_d - grid[lo]) / (grid[lo + 1] - grid[lo]), 0.0, 1.0)
    idx = np.zeros(nxt_d.shape[:-1] + (2**m,), np.int64)
    wt = np.ones(nxt_d.shape[:-1] + (2**m,))
    for k in range(2**m):
        for j in range(m):
            up = (k >> (m - 1 - j)) & 1
            idx[..., k] = idx[..., k] * G + lo[..., j] + up
            wt[..., k] *= w[..., j] if up else 1 - w[..., j]
    return idx, wt


def q_values(reward, term, nxt_c, idx, wt, V, gamma):
    """Q(c, a, p) = r + gamma V(next), V (C, P) interpolated at the next gaps."""
    vn = np.zeros(reward.shape)
    for k in range(idx.shape[-1]):
        vn = vn + wt[..., k] * V[nxt_c, idx[..., k]]
    return reward + gamma * ~term * vn


def value_iteration(reward, term, nxt_c, nxt_d, grid, gamma, tol=1e-9, max_iter=200_000):
    """V (C, P) by value iteration, linear in the gaps for the next state; the greedy policy
    (C, P) and the number of sweeps."""
    idx, wt = corners(nxt_d, grid)
    V = np.zeros((reward.shape[0], reward.shape[2]))
    for it in range(max_iter):
        Q = q_values(reward, term, nxt_c, idx, wt, V, gamma)
        new = Q.max(axis=1)
        delta = np.abs(new - V).max()
        V = new
        if delta < tol * (1 - gamma):
            break
    return V, Q.argmax(axis=1), it + 1


def _bellman_sweep(reward, alive, nxt_c, idx, wt, V, gamma, order, pi, p_reward, p_alive, p_nxt_c, p_idx, p_wt):
    """One Gauss-Seidel sweep of value iteration in place on V (C, P), the grid points in
    `order`, from the step map laid out grid point first (reward (P, C, A), idx (P, C, A, K)
    ...); writes the greedy action into pi (C, P) and its transition into the policy's own
    step map (p_reward (P, C), p_idx (P, C, K) ...), contiguous for the evaluation sweeps."""
    P, C, A = reward.shape
    K = idx.shape[3]
    for p in order:
        for c in range(C):
            best, arg = -np.inf, 0
            for a in range(A):
                q = reward[p, c, a]
                if alive[p, c, a]:
                    acc = 0.0
                    for k in range(K):
                        acc += wt[p, c, a, k] * V[nxt_c[p, c, a], idx[p, c, a, k]]
                    q += gamma * acc
                if q > best:
                    best, arg = q, a
            V[c, p] = best
            pi[c, p] = arg
            p_reward[p, c], p_alive[p, c], p_nxt_c[p, c] = reward[p, c, arg], alive[p, c, arg], nxt_c[p, c, arg]
            for k in range(K):
                p_idx[p, c, k], p_wt[p, c, k] = idx[p, c, arg, k], wt[p, c, arg, k]


def _evaluation_sweeps(p_reward, p_alive, p_nxt_c, p_idx, p_wt, V, gamma, n_sweeps, order, before, before2):
    """n_sweeps Gauss-Seidel sweeps of one policy's evaluation in place on V (C, P), from its
    own step map (one action per state: 1/A of a Bellman sweep's reads); leaves in before and
    before2 the copies of V from before the last sweep and the one before it."""
    P, C = p_reward.shape
    K = p_idx.shape[2]
    for _ in range(n_sweeps):
        before2[:] = before
        before[:] = V
        for p in order:
            for c in range(C):
                q = p_reward[p, c]
                if p_alive[p, c]:
                    acc = 0.0
                    for k in range(K):
                        acc += p_wt[p, c, k] * V[p_nxt_c[p, c], p_idx[p, c, k]]
                    q += gamma * acc
                V[c, p] = q


def chain_value_iteration(reward, term, nxt_c, nxt_d, grid, gamma, tol=0.05, check=200, modified=True,
                          max_sweeps=100_000, log=None):
    """A chain's V (C, P) and greedy policy by modified policy iteration in compiled
    Gauss-Seidel sweeps (numba), in chunks of `check` sweeps: a Bellman sweep (every action,
    the greedy policy and its step map), then `check - 1` sweeps of that policy's evaluation
    alone (one action per state, from a compact copy), or with `modified=False` plain value
    iteration, every sweep a Bellman sweep. The Bellman sweep from V' to V is a
    gamma-contraction, so |V - V*| <= gamma / (1 - gamma) max |V - V'| everywhere (V* the
    fixed point), whatever came before. At the paper's discount the error decays slowly, one
    e-fold per ~10^3 sweeps, mostly as a shift common to every state that keeps swimming; so
    after each chunk V moves by that shift's estimated remainder, rho / (1 - rho) times the
    median of V - V' over the last sweep, rho the ratio of the last two sweeps' medians
    (Aitken's extrapolation; a constant added to V changes no greedy choice among those states
    and leaves the fixed point where it is). Stops at a chunk's Bellman sweep once the bound is
    below `tol` (in the reward's units); returns V, the greedy policy (C, P), the sweeps, the
    bound and at how many states the greedy action changed since the chunk before (near-ties:
    actions whose values differ by less than the bound)."""
    import numba

    bellman = numba.njit(cache=False)(_bellman_sweep)
    evaluate = numba.njit(cache=False)(_evaluation_sweeps)
    if check < 2:
        raise ValueError(f"check must be at least 2 sweeps, got {check}")
    eval_sweeps = check - 1 if modified else 0
    idx, wt = corners(nxt_d, grid)
    first = lambda x: np.ascontiguousarray(np.moveaxis(x, 2, 0))  # noqa: E731  (P, C, A, ...): one grid point's transitions together
    maps = first(reward), first(~term), first(nxt_c.astype(np.int32)), first(idx.astype(np.int32)), first(wt)
    C, A, P = reward.shape
    K = idx.shape[-1]
    own = (np.zeros((P, C)), np.zeros((P, C), bool), np.zeros((P, C), np.int32), np.zeros((P, C, K), np.int32), np.zeros((P, C, K)))
    V = np.zeros((C, P))
    pi = np.zeros((C, P), np.int64)
    before, before2 = V.copy(), V.copy()
    # The chain closes up: a step's successors mostly lie at smaller gaps, so sweeping the grid
    # from the smallest gaps up carries a value down the approach within one sweep.
    order = np.argsort(grid_points(grid, nxt_d.shape[-1] + 1).sum(axis=1), kind="stable")
    pi_prev, done = None, 0
    while done < max_sweeps:
        for j in range(check - eval_sweeps):
            before2[:] = before
            before[:] = V
            bellman(*maps, V, gamma, order, pi, *own)
        bound = gamma / (1 - gamma) * float(np.abs(V - before).max())
        changed = None if pi_prev is None else int((pi != pi_prev).sum())
        done += check - eval_sweeps
        if log:
            log(f"{'modified policy' if modified else 'value'} iteration, {done} sweeps: |V - V*| <= {bound:.3g}, greedy policy changed at {changed} states")
        if bound < tol and changed is not None:
            return V, pi, done, bound, changed
        pi_prev = pi.copy()
        if eval_sweeps:
            evaluate(*own, V, gamma, eval_sweeps, order, before, before2)
            done += eval_sweeps
        diff = V - before
        m1, m0 = float(np.median(diff)), float(np.median(before - before2))
        rho = m1 / m0 if m0 != 0 else 0.0
        if 0 < rho < 1:
            V += rho / (1 - rho) * m1
    raise RuntimeError(f"value iteration did not settle in {max_sweeps} sweeps (|V - V*| <= {bound:.3g})")


def nearest(grid: np.ndarray, gaps) -> np.ndarray:
    """Indices of the grid points nearest to the gaps (clipped to the grid)."""
    d = np.asarray(gaps, dtype=float)
    lo = np.clip(np.searchsorted(grid, d, side="right") - 1, 0, len(grid) - 2)
    return np.where(d - grid[lo] > grid[lo + 1] - d, lo + 1, lo)


def chain_grid(sc: SwimmerConfig, spacing: float, coarse_from: float) -> np.ndarray:
    """A chain's gap grid: `spacing` from d_lower up to `coarse_from`, then one radius apart up
    to d_upper, so that a swimmer left behind still reaches the far bound."""
    fine = np.arange(sc.d_lower + spacing, coarse_from, spacing)
    return np.concatenate([fine, np.arange(fine[-1] + 1.0, sc.d_upper, 1.0)])


def nearest_point_policy(policy: np.ndarray, grid: np.ndarray):
    """The greedy joint action of the grid point nearest to the gaps: choose(config, gaps)."""
    G = len(grid)

    def choose(c: int, gaps) -> int:
        return int(policy[c, np.ravel_multi_index(tuple(nearest(grid, gaps)), (G,) * len(gaps))])

    return choose


def lookahead_policy(sc: SwimmerConfig, V: np.ndarray, grid: np.ndarray, gamma: float):
    """Greedy by one step of lookahead from the state itself: the kernel steps every joint
    action from the configuration and the actual gaps, and V (C, P) is interpolated at where
    each lands. choose(config, gaps)."""
    n = sc.n_swimmers
    codes = joint.decode(np.arange(joint.n_joint_actions(n)), n)
    tb = sc.task_batch(len(codes), 0)
    base = tb.get_state()

    def choose(c: int, gaps) -> int:
        tb.set_state(start_state(sc, base, c, np.tile(np.asarray(gaps, dtype=float), (len(codes), 1))))
        res = tb.step(codes)
        nxt_c = arm_config(res.state[:, : 2 * n].reshape(-1, n, 2) > 0.5)
        idx, wt = corners(tb.gaps(), grid)
        return int(np.argmax(q_values(res.reward, res.terminated, nxt_c, idx, wt, V, gamma)))

    return choose


def local_conflicts(arms: np.ndarray, cells: np.ndarray, codes: np.ndarray) -> list[float]:
    """For each swimmer, the share of steps whose local view (own arms, its neighbours' arms,
    the grid cells of its adjacent gaps) recurs on the replay with a different own action.
    arms (T, N, 2), cells (T, N-1) grid indices, codes (T, N) the actions taken."""
    n = arms.shape[1]
    out = []
    for k in range(n):
        near = [j for j in (k - 1, k, k + 1) if 0 <= j < n]
        adj = [g for g in (k - 1, k) if 0 <= g < n - 1]
        views = [(tuple(arms[t, near].ravel()), tuple(cells[t, adj])) for t in range(len(codes))]
        seen: dict = {}
        for v, a in zip(views, codes[:, k]):
            seen.setdefault(v, set()).add(int(a))
        out.append(float(np.mean([len(seen[v]) > 1 for v in views])))
    return out


def replay(sc: SwimmerConfig, choose, grid, steps: int, gamma: float) -> dict:
    """The policy choose(config, gaps) -> joint action from the paper's start through the env,
    for `steps` steps or to the episode's end. Its discounted return is what the tabulated V
    at the start promises if the grid resolves the dynamics: the two apart say it does not."""
    from marl.env import JointActionEnv

    n = sc.n_swimmers
    env = JointActionEnv(**{k: getattr(sc, k) for k in sc.__dataclass_fields__})
    state, info = env.reset(seed=0, options=paper_start(n))
    gaps, arms, disp, taken = [info["swimmer_0"]["gaps"]], [state[: 2 * n].reshape(n, 2) > 0.5], [], []
    ret = 0.0
    for t in range(steps):
        taken.append(choose(int(arm_config(arms[-1])), gaps[-1]))
        state, r, te, tr, info = env.step(taken[-1])
        ret += gamma**t * float(r)
        disp.append(np.mean([info[a]["displacement"] for a in info]))
        gaps.append(info["swimmer_0"]["gaps"])
        arms.append(state[: 2 * n].reshape(n, 2) > 0.5)
        if te or tr:
            break
    gaps, arms = np.array(gaps, dtype=float).reshape(-1, n - 1), np.array(arms)
    v1 = single_swimmer_speed(**{k: getattr(sc, k) for k in ("radius", "arm_extended", "arm_contracted", "viscosity", "mobility", "integrator", "substeps")})
    q = slice(3 * len(gaps) // 4, len(gaps))
    out = {
        "steps": len(disp),
        "discounted_return": ret,
        "mean_displacement_per_step": float(np.sum(disp) / len(disp)),
        "ratio_to_single": float(np.sum(disp) / len(disp) / v1),
    }
    if n == 2:
        out.update(gap_min=float(gaps[q, 0].min()), gap_max=float(gaps[q, 0].max()), lag=lag_between(arms[q, 0], arms[q, 1]))
    else:
        out.update(gap_min=gaps[q].min(axis=0).tolist(), gap_max=gaps[q].max(axis=0).tolist(),
                   lags=[lag_between(arms[q, k], arms[q, k + 1]) for k in range(n - 1)])
        codes = joint.decode(np.array(taken), n)
        out["local_view_conflicts"] = local_conflicts(arms[: len(taken)], nearest(grid, gaps[: len(taken)]), codes)
        out["local_view_conflicts_held"] = local_conflicts(arms[q][:-1], nearest(grid, gaps[q][:-1]), codes[q.start:])
    out.update(detect_stages(arms, gaps))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--n-swimmers", type=int, default=2, help=f"2 (the pair) or a chain of up to {MAX_SWIMMERS}")
    ap.add_argument("--spacing", type=float, default=None, help="gap grid spacing (default 0.05 for a pair, 0.25 for a chain)")
    ap.add_argument("--coarse-from", type=float, default=None, help="a chain's grid steps by one radius beyond this gap (default: --spacing all the way to d_upper)")
    ap.add_argument("--gamma", type=float, default=0.9997, help="discount (default the paper's 0.9997)")
    ap.add_argument("--d-soft", type=float, default=None,
                    help="the task's soft bound (default the paper's 6); 5 (= d_lower) removes the band, as marl.train --d-soft 5")
    ap.add_argument("--steps", type=int, default=16384, help="steps of the greedy replay")
    ap.add_argument("--solver", choices=("modified", "value"), default="modified",
                    help="a chain's solver: modified policy iteration (default) or plain value iteration, to time one against the other")
    args = ap.parse_args(argv)
    n = args.n_swimmers
    if not 2 <= n <= MAX_SWIMMERS:
        ap.error(f"--n-swimmers must be 2 or 3, got {n}: a chain of four has 256 x 80 x G^3 transitions")
    spacing = args.spacing if args.spacing is not None else (0.05 if n == 2 else 0.25)
    if not 0 < spacing <= 1:
        ap.error(f"--spacing must lie in (0, 1], got {spacing}")
    if not 0 < args.gamma < 1:
        ap.error(f"--gamma must lie in (0, 1), got {args.gamma}")
    paper = SwimmerConfig(n_swimmers=n)
    d_soft = paper.d_soft if args.d_soft is None else args.d_soft
    if not paper.d_lower <= d_soft < 20.0:
        ap.error(f"--d-soft must lie in [d_lower {paper.d_lower:g}, the paper's start gap 20), got {d_soft}")
    sc = dataclasses.replace(paper, d_soft=d_soft)
    if n == 2:
        grid = np.arange(sc.d_lower + spacing, sc.d_upper, spacing)
    else:
        coarse_from = sc.d_upper if args.coarse_from is None else args.coarse_from
        if not 20.0 < coarse_from <= sc.d_upper:
            ap.error(f"--coarse-from must lie between the paper's start gap 20 and d_upper {sc.d_upper}, got {coarse_from}")
        grid = chain_grid(sc, spacing, coarse_from)
    maps = step_map(sc, grid)
    started = time.perf_counter()
    if n == 2:
        V, policy, iters = value_iteration(*maps, grid, args.gamma)
    else:
        V, policy, iters, bound, changed = chain_value_iteration(*maps, grid, args.gamma, modified=args.solver == "modified",
                                                                 log=lambda m: print(m, file=sys.stderr, flush=True))
    solve_seconds = time.perf_counter() - started
    shape = (n_configs(n),) + (len(grid),) * (n - 1)
    buf = io.BytesIO()
    np.savez(buf, grid=grid, V=V.reshape(shape), policy=policy.reshape(shape), gamma=args.gamma, n_swimmers=n, d_soft=d_soft)
    atomic_write_bytes(args.out / "exact_values.npz", buf.getvalue())
    result = {"n_swimmers": n, "d_soft": d_soft, "grid_points": len(grid), "spacing": spacing, "iterations": iters, "solve_seconds": solve_seconds}
    if n > 2:
        result.update(solver=args.solver, V_error_bound=bound, greedy_changes_last_chunk=changed)
    i20 = int(nearest(grid, 20.0))
    result["V_paper_start"] = float(V.reshape(shape)[(n_configs(n) - 1,) + (i20,) * (n - 1)])
    # A pair acts as the grid point nearest to it; a chain, whose grid is coarser, by lookahead.
    choose = nearest_point_policy(policy, grid) if n == 2 else lookahead_policy(sc, V, grid, args.gamma)
    result.update(replay(sc, choose, grid, args.steps, args.gamma))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
