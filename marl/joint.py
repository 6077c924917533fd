"""The centralized view: joint actions of N swimmers as one discrete choice (the Rust core's
`swimmers::joint`, which this module wraps).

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

import numpy as np

from marl import _kernel


def n_joint_actions(n_swimmers: int) -> int:
    """Number of joint actions, 3^N - 1."""
    return 3**n_swimmers - 1


def decode(joint, n_swimmers: int) -> np.ndarray:
    """Per-swimmer codes of joint action(s): int array (..., N) int64."""
    j = np.asarray(joint)
    if not np.issubdtype(j.dtype, np.integer):
        raise ValueError(f"joint actions must be integers, got dtype {j.dtype}")
    return _kernel.decode_joint(np.asarray(j, dtype=np.int64), n_swimmers)


def encode(actions) -> np.ndarray:
    """Joint index of per-swimmer codes (..., N); "all idle" has no index and is an error."""
    a = np.asarray(actions)
    if not np.issubdtype(a.dtype, np.integer) or a.ndim == 0:
        raise ValueError(f"actions must be an integer array (..., N), got {a.dtype} of shape {a.shape}")
    if a.size and np.any(np.all(a == 0, axis=-1)):
        raise ValueError("the joint action 'all idle' is excluded from the centralized action set")
    return _kernel.encode_joint(np.asarray(a, dtype=np.int64))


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
