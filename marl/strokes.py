"""Prescribed gaits: the Najafi-Golestanian stroke, phase-shifted pairs and chains of it, and
the table of every chain's speed that learned gaits are measured against.

The N-G stroke from both arms extended toggles arm 1, arm 2, arm 1, arm 2. The phase
convention (this project's, used by every lag it reports): "the front swimmer lags the back
one by k steps" when
a_front(t) = a_back(t - k) for the same stroke (k mod 4), i.e. the front swimmer starts at
phase -k of the cycle, with the arm states the back swimmer had k steps before the cycle's end.
"""

from __future__ import annotations

import itertools

import numpy as np

NG_STROKE = (1, 2, 1, 2)
"""Actions of one N-G cycle from both arms extended."""


def ng_action(t: int, lag: int = 0) -> int:
    """The action at step t of a swimmer that lags the stroke by `lag` steps."""
    return NG_STROKE[(t - lag) % 4]


def ng_arms(lag: int) -> list[bool]:
    """Arm states [arm 1, arm 2] at t = 0 of a swimmer lagging the stroke by `lag` steps."""
    arms = [True, True]
    for t in range((4 - lag % 4) % 4):
        arms[NG_STROKE[t] - 1] = not arms[NG_STROKE[t] - 1]
    return arms


def single_swimmer_travel(steps: int, **params) -> np.ndarray:
    """Centroid travel of a lone swimmer on the N-G stroke after each of `steps` steps;
    `params` are `marl._kernel.Swimmers` keywords (arm lengths, mobility, ...)."""
    from marl import _kernel

    sw = _kernel.Swimmers(np.zeros((1, 0)), np.array([[ng_arms(0)]]), **params)
    start = sw.centroids()[0, 0]
    travelled = np.empty(steps)
    for t in range(steps):
        sw.step(np.array([[ng_action(t)]], np.int64))
        travelled[t] = sw.centroids()[0, 0] - start
    return travelled


def single_swimmer_speed(**params) -> float:
    """Mean centroid displacement per step of a lone swimmer on the N-G stroke (exact over
    whole cycles: the stroke is periodic)."""
    return float(single_swimmer_travel(4, **params)[-1] / 4)


def lag_between(back_arms: np.ndarray, front_arms: np.ndarray) -> int | None:
    """The k in 0..3 with front(t) = back(t - k), from arm-state sequences (T, 2) of both
    swimmers (the actions alone cannot tell k from k + 2: the stroke 1, 2, 1, 2 repeats every
    two steps). None unless both run the N-G stroke (one arm toggled per step, the state cycle
    of period 4 in the stroke's direction) and one shift matches over the whole sequence."""
    back, front = np.asarray(back_arms, bool), np.asarray(front_arms, bool)
    if len(back) < 8 or back.shape != front.shape:
        return None
    cycle = [tuple(ng_arms(-p)) for p in range(4)]  # states at phases 0, 1, 2, 3
    def phases(arms):
        idx = [cycle.index(tuple(a)) for a in arms]
        ok = all((b - a) % 4 == 1 for a, b in zip(idx, idx[1:]))
        return idx if ok else None
    pb, pf = phases(back), phases(front)
    if pb is None or pf is None:
        return None
    return (pb[0] - pf[0]) % 4


def _prescribed_chain(lags: tuple[int, ...], gap0: float):
    """The kernel's chain of `run_chain` at t = 0 (swimmer k + 1 lagging swimmer k by
    ``lags[k]``, every gap `gap0`) and its actions, (4, 1, N) by t mod 4 (the stroke's period)."""
    from marl import _kernel

    behind = np.concatenate([[0], np.cumsum(lags)]).astype(int)  # each swimmer's lag behind swimmer 0
    sw = _kernel.Swimmers(np.full((1, len(lags)), gap0), np.array([[ng_arms(k) for k in behind]]))
    return sw, np.array([[[ng_action(t, k) for k in behind]] for t in range(4)], np.int64)


def run_chain(lags: tuple[int, ...], gap0: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean centroid displacement of a chain after each step (steps,) and its smallest gap at
    the step boundaries (steps + 1,). Swimmer k + 1 lags swimmer k by ``lags[k]`` steps, every
    gap starts at `gap0`."""
    sw, actions = _prescribed_chain(lags, gap0)
    start = sw.centroids()[0].mean()
    travelled, gaps = np.empty(steps), np.empty(steps + 1)
    gaps[0] = gap0
    for t in range(steps):
        sw.step(actions[t % 4])
        travelled[t] = sw.centroids()[0].mean() - start
        gaps[t + 1] = sw.gaps()[0].min()
    return travelled, gaps


def _check_steps(steps) -> None:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")


def swimmer_ratios(lags: tuple[int, ...], gap0: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Each swimmer's own mean displacement per step over `steps` steps of `run_chain`'s chain,
    to a lone swimmer's, rear first (N,), and the gaps at the end (N - 1,), the rearmost first.
    Their mean is the chain's ratio (`prescribed_chains`' over a whole number of strokes,
    `steps` a multiple of 4: the lone swimmer's speed here is its mean over a stroke); where
    they differ the chain is not holding its gaps."""
    _check_steps(steps)
    sw, actions = _prescribed_chain(lags, gap0)
    start = sw.centroids()[0].copy()
    for t in range(steps):
        sw.step(actions[t % 4])
    return (sw.centroids()[0] - start) / steps / single_swimmer_speed(), sw.gaps()[0].copy()


def hold_chain(lags: tuple[int, ...], gap0: float, steps: int, d_lower: float | None = None,
               d_upper: float | None = None) -> dict:
    """How long a prescribed chain (`run_chain`'s, every gap starting at `gap0`) stays within
    the task's bounds: it runs for at most `steps` steps and stops at the first step after
    which a gap is at or below `d_lower` (contact, as an episode terminates) or at or above
    `d_upper` (a swimmer lost); the bounds default to the task's (`marl.config.SwimmerConfig`:
    5 and 70). Returns ``steps`` (the steps it lasted), ``ended`` (None, "contact" or "lost"),
    ``gap`` (which gap ended it, 1 the rearmost; None), ``ratio`` (the mean centroid
    displacement per step over the steps it lasted, to a lone swimmer's) and ``gap_min`` /
    ``gap_max`` (over every gap and step boundary it lasted)."""
    from marl.config import SwimmerConfig

    sc = SwimmerConfig(n_swimmers=len(lags) + 1)
    d_lower = sc.d_lower if d_lower is None else float(d_lower)
    d_upper = sc.d_upper if d_upper is None else float(d_upper)
    if not 2.0 < d_lower < gap0 < d_upper:
        raise ValueError(f"hold_chain needs 2 < d_lower < gap0 < d_upper, got d_lower {d_lower}, gap0 {gap0}, d_upper {d_upper}")
    _check_steps(steps)
    sw, actions = _prescribed_chain(lags, gap0)
    start = sw.centroids()[0].mean()
    lo = hi = gap0
    ended = gap = None
    for t in range(steps):
        sw.step(actions[t % 4])
        g = sw.gaps()[0]
        lo, hi = min(lo, float(g.min())), max(hi, float(g.max()))
        if g.min() <= d_lower:
            ended, gap = "contact", int(g.argmin()) + 1
        elif g.max() >= d_upper:
            ended, gap = "lost", int(g.argmax()) + 1
        if ended:
            break
    lasted = t + 1
    ratio = (sw.centroids()[0].mean() - start) / lasted / single_swimmer_speed()
    return {"steps": lasted, "ended": ended, "gap": gap, "ratio": float(ratio), "gap_min": lo, "gap_max": hi}


def run_pair(lag: int, gap0: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """`run_chain` of two swimmers, the front one lagging by `lag`."""
    return run_chain((lag,), gap0, steps)


def start_gap_for_min(lags, gap_min: float, steps: int, tol: float = 1e-9) -> float:
    """Start gap whose smallest step-boundary gap over the run equals `gap_min`.
    `lags`: the front swimmer's lag of a pair, or a chain's lags (`run_chain`). A secant search
    from `gap_min`; where that meets a start too close to survive (a chain whose swimmers
    close in until they touch), bisection between a start that touches and one that does not."""
    lags = (lags,) if np.isscalar(lags) else tuple(lags)

    def f(g):
        try:
            return run_chain(lags, g, steps)[1].min() - gap_min
        except ValueError:  # the spheres touched: too close a start
            return None

    a, b = gap_min, gap_min + 1.0
    fa, fb = f(a), f(b)
    for _ in range(50):
        if fa is None or fb is None:
            break
        if abs(fb) < tol:
            return b
        a, b, fa = b, b - fb * (b - a) / (fb - fa), fb
        fb = f(b)
    else:
        raise RuntimeError(f"start gap search for lags {lags} did not converge (residual {fb})")
    # Bisection: lo touches or ends below gap_min, hi stays above it.
    lo, hi = gap_min, gap_min + 1.0
    while (fh := f(hi)) is None or fh < 0:
        lo, hi = hi, hi * 2
        if hi > 1e4:
            raise RuntimeError(f"no start gap keeps lags {lags} above {gap_min}")
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        fm = f(mid)
        if fm is None or fm < 0:
            lo = mid
        else:
            hi = mid
            if fm < tol:
                break
    return hi


def prescribed_chains(n: int, steps: int = 400, gap_min: float = 6.0, curves: bool = False, lag_set=(0, 1, 2, 3)):
    """Every chain of `n` swimmers on the N-G stroke with lags from `lag_set` (0..3) between neighbours, each
    started at the gap that makes its smallest gap over `steps` steps `gap_min`: rows (lags,
    mean displacement per step, ratio to a lone swimmer, smallest gap, largest gap, start gap),
    the lone swimmer first (lags -1, no gaps), then fastest first. With `curves`, also each chain's mean
    displacement after every step, by lags."""
    single = single_swimmer_travel(steps)
    v_single = single[-1] / steps
    rows, travel = [], {(-1,) * (n - 1): single}
    for lags in itertools.product(sorted(set(lag_set)), repeat=n - 1):
        g0 = start_gap_for_min(lags, gap_min, steps)
        travelled, gaps = run_chain(lags, g0, steps)
        v = travelled[-1] / steps
        rows.append((lags, v, v / v_single, gaps.min(), gaps.max(), g0))
        travel[lags] = travelled
    rows.sort(key=lambda r: -r[2])
    rows = [((-1,) * (n - 1), v_single, 1.0, float("nan"), float("nan"), float("nan"))] + rows
    return (rows, travel) if curves else rows


ALL_LAGS_UP_TO = 5
"""`best_prescribed` combines every lag in 0..3 up to this many swimmers, only lags 0 and 3
beyond (4^(N-1) chains grow past a thousand at N = 7; the fastest chains of 3 to 5 swimmers
mix only those two lags)."""


def _lag_set(n: int) -> tuple:
    """The lags the best prescribed chains of `n` swimmers combine (ALL_LAGS_UP_TO); `n` checked."""
    if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= 8:
        raise ValueError(f"n must be an integer in [2, 8], got {n!r}")
    return (0, 1, 2, 3) if n <= ALL_LAGS_UP_TO else (0, 3)


def best_prescribed(n: int, steps: int = 400, gap_min: float = 6.0) -> tuple[tuple, float]:
    """The fastest prescribed chain of `n` swimmers (`prescribed_chains`): (lags, ratio to a
    lone swimmer), over lags 0..3 for n <= ALL_LAGS_UP_TO, over lags 0 and 3 beyond."""
    lags, _, ratio, *_ = prescribed_chains(n, steps, gap_min, lag_set=_lag_set(n))[1]
    return tuple(lags), float(ratio)


def best_prescribed_held(n: int, start_gap: float = 20.0, steps: int = 16384) -> dict:
    """The prescribed chain of `n` swimmers that goes furthest in the task from every gap
    `start_gap` (20: the paper's start, where a learned chain's replay begins) within
    `steps` steps: each chain of `best_prescribed`'s lag set run by `hold_chain` (it stops at
    contact or a lost swimmer), ranked by the distance it covers, its ratio times the share of
    the steps it lasted (a chain that ends early goes no further). Returns `hold_chain`'s
    dict of the furthest (``steps`` it lasted, ``ended``, ``ratio`` over those steps, gaps)
    with ``lags`` and ``chains``, how many were run. A yardstick scored as a learned replay
    is, where `best_prescribed`'s is a 400-step window at the chain's own start."""
    best, chains = None, 0
    for lags in itertools.product(_lag_set(n), repeat=n - 1):
        h = {"lags": tuple(lags), **hold_chain(lags, start_gap, steps)}
        chains += 1
        if best is None or h["ratio"] * h["steps"] > best["ratio"] * best["steps"]:
            best = h
    return {**best, "chains": chains}

