"""Type stub of the Rust binding `marl._kernel` (rust/py/src/lib.rs).

Every physics and task keyword (``**params``) is a field of `marl.config.SwimmerConfig`, with
the name and default given by `defaults()`; an unknown one, or a value of the wrong kind (a
bool for a number, a string for a count), is a ValueError naming it.
"""

from typing import Any, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

MAX_SWIMMERS: int
"""Most swimmers in one chain (64)."""
MAX_COLLOCATED_SWIMMERS: int
"""Most swimmers a collocation step serves (16); longer chains step with RK4 (a warning says so)."""
MAX_JOINT_SWIMMERS: int
"""Most swimmers whose joint actions fit 64 bits (39)."""

def defaults() -> dict[str, Any]:
    """The core's default of every physics and task parameter, by keyword name, in its order."""

def check_settings(n_swimmers: int, **params: Any) -> None:
    """ValueError naming the first bad setting of a task of n_swimmers; builds nothing."""

def state_dim(n: int) -> int:
    """Length of the joint state of n swimmers: 2n arm states, then n - 1 gaps."""

def observation_fields(sense_neighbour_arms: Optional[bool] = None, sense_chain_ends: Optional[bool] = None) -> list[dict[str, Any]]:
    """The fields of one swimmer's observation in column order: name, column, kind, low, high, absent."""

def decode_joint(actions: npt.NDArray[np.int64], n_swimmers: int) -> npt.NDArray[np.int64]:
    """Per-swimmer codes (..., N) of joint actions (...)."""

def encode_joint(actions: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Joint actions (...) of per-swimmer codes (..., N)."""

class StepResult:
    reward: npt.NDArray[np.float64]  # (B,)
    terminated: npt.NDArray[np.bool_]  # (B,)
    truncated: npt.NDArray[np.bool_]  # (B,)
    collided: npt.NDArray[np.bool_]  # (B,)
    observation: npt.NDArray[np.float32]  # (B, N, obs_dim)
    state: npt.NDArray[np.float32]  # (B, state_dim(N))
    displacement: npt.NDArray[np.float64]  # (B, N)

class Swimmers:
    """B independent chains of N swimmers: the physics alone (no task)."""

    def __init__(self, gaps: npt.NDArray[np.float64], extended: npt.NDArray[np.bool_], **params: Any) -> None:
        """gaps (B, N - 1), extended (B, N, 2); physics keywords only."""
    @property
    def batch(self) -> int: ...
    @property
    def n_swimmers(self) -> int: ...
    def step(self, actions: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        """actions (B, N) in {0, 1, 2}; centroid displacements (B, N). All or nothing."""
    def positions(self) -> npt.NDArray[np.float64]:
        """(B, N, 3, 3): system, swimmer, sphere (rear to front), xyz."""
    def gaps(self) -> npt.NDArray[np.float64]: ...
    def centroids(self) -> npt.NDArray[np.float64]: ...
    def arms(self) -> npt.NDArray[np.bool_]: ...

class TaskBatch:
    """B independent episodes of the task (Eq. 4); `seed` one integer (system i on stream i)
    or one per group of systems (system j of group g on stream j of seed g)."""

    def __init__(self, batch: int, n_swimmers: int = 2, seed: Union[int, Sequence[int]] = 0, **params: Any) -> None: ...
    @property
    def batch(self) -> int: ...
    @property
    def n_swimmers(self) -> int: ...
    @property
    def obs_dim(self) -> int: ...
    def reset(self, mask: Optional[npt.NDArray[np.bool_]] = None, seed: Union[None, int, Sequence[int]] = None) -> None: ...
    def reset_one(
        self,
        index: int,
        seed: Optional[int] = None,
        gaps: Optional[list[float]] = None,
        extended: Optional[list[tuple[bool, bool]]] = None,
    ) -> None: ...
    def step(self, actions: npt.NDArray[np.int64]) -> StepResult: ...
    def step_joint(self, actions: npt.NDArray[np.int64]) -> StepResult: ...
    def observe(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]: ...
    def displacement(self) -> npt.NDArray[np.float64]: ...
    def centroids(self) -> npt.NDArray[np.float64]: ...
    def gaps(self) -> npt.NDArray[np.float64]: ...
    def positions(self) -> npt.NDArray[np.float64]: ...
    def get_state(self) -> dict[str, npt.NDArray[Any]]: ...
    def set_state(self, state: dict[str, npt.NDArray[Any]]) -> None: ...
    def steps(self) -> npt.NDArray[np.uint64]: ...
