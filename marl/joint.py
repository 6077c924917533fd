"""The centralized view: joint actions of N swimmers as one discrete choice.

Joint action index j in 0 .. 3^N - 2 encodes the per-swimmer codes (a_0, ..., a_{N-1}), each
0 idle, 1 toggle arm 1, 2 toggle arm 2, as

    j = (a_0 + 3 a_1 + 9 a_2 + ...) - 1,

so "all idle" (code 0) is excluded and j = 0 is (1, 0, ...): swimmer 0 toggles arm 1. For two
swimmers the 8 joint actions are, in order,
(1,0) (2,0) (0,1) (1,1) (2,1) (0,2) (1,2) (2,2).

The arm configuration of N swimmers is numbered the same way as the kernel's step table:
bit 2k + j is arm j + 1 of swimmer k, 1 when extended (a pair has 16 configurations).
"""

from __future__ import annotations

import functools

import numpy as np


def n_joint_actions(n_swimmers: int) -> int:
    """Number of joint actions, 3^N - 1."""
    return 3**n_swimmers - 1


def decode(joint, n_swimmers: int) -> np.ndarray:
    """Per-swimmer codes of joint action(s): int array (..., N) int64."""
    j = np.asarray(joint)
    if not np.issubdtype(j.dtype, np.integer):
        raise ValueError(f"joint actions must be integers, got dtype {j.dtype}")
    n = n_joint_actions(n_swimmers)
    if j.size and (j.min() < 0 or j.max() >= n):
        bad = j[(j < 0) | (j >= n)].flat[0]
        raise ValueError(f"joint action {bad} is out of range: expected 0 <= a < {n}")
    if n_swimmers <= _TABLED:
        return _codes(n_swimmers)[j]
    return _digits(j, n_swimmers)


_TABLED = 8
"""Up to this many swimmers `decode` looks the codes up in a table of every joint action
(3^8 - 1 rows): a lookup is a third of the digit arithmetic's cost for one env's step."""


@functools.cache
def _codes(n_swimmers: int) -> np.ndarray:
    table = _digits(np.arange(n_joint_actions(n_swimmers)), n_swimmers)
    table.flags.writeable = False
    return table


def _digits(j: np.ndarray, n_swimmers: int) -> np.ndarray:
    # numpy's row-major digits put swimmer 0 last: reverse them.
    digits = np.unravel_index(j.astype(np.int64) + 1, (3,) * n_swimmers)
    return np.stack(digits[::-1], axis=-1).astype(np.int64)


def encode(actions) -> np.ndarray:
    """Joint index of per-swimmer codes (..., N); "all idle" has no index and is an error."""
    a = np.asarray(actions)
    if not np.issubdtype(a.dtype, np.integer) or a.ndim == 0:
        raise ValueError(f"actions must be an integer array (..., N), got {a.dtype} of shape {a.shape}")
    if a.size and (a.min() < 0 or a.max() > 2):
        raise ValueError(f"action codes must be 0, 1 or 2, got {a[(a < 0) | (a > 2)].flat[0]}")
    n = a.shape[-1]
    code = np.ravel_multi_index(tuple(a[..., k] for k in reversed(range(n))), (3,) * n)
    if np.any(code == 0):
        raise ValueError("the joint action 'all idle' is excluded from the centralized action set")
    return code - 1


def arm_config(arms) -> np.ndarray:
    """Configuration index of arm states (..., N, 2) (True = extended): (...,) int64."""
    a = np.asarray(arms).astype(bool)
    if a.ndim < 2 or a.shape[-1] != 2:
        raise ValueError(f"arm states must have shape (..., N, 2), got {a.shape}")
    flat = a.reshape(*a.shape[:-2], -1).astype(np.int64)
    return (flat << np.arange(flat.shape[-1])).sum(-1)


def config_arms(config: int, n_swimmers: int) -> list[list[bool]]:
    """Arm states [[arm 1, arm 2], ...] of configuration index `config`."""
    if not 0 <= int(config) < 4**n_swimmers:
        raise ValueError(f"arm configuration {config} is out of range: expected 0 <= c < {4**n_swimmers}")
    return [[bool(int(config) >> (2 * k) & 1), bool(int(config) >> (2 * k + 1) & 1)] for k in range(n_swimmers)]
