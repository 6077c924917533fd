"""Prescribed gaits: the Najafi-Golestanian stroke and phase-shifted pairs of it.

The N-G stroke from both arms extended toggles arm 1, arm 2, arm 1, arm 2. The phase
convention (this project's, used by every lag it reports): "the front swimmer lags the back
one by k steps" when
a_front(t) = a_back(t - k) for the same stroke (k mod 4), i.e. the front swimmer starts at
phase -k of the cycle, with the arm states the back swimmer had k steps before the cycle's end.
"""

from __future__ import annotations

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
