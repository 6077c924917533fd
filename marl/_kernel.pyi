"""Type stub of the Rust binding `marl._kernel` (rust/py/src/lib.rs).

Every physics and task keyword (``**params``) is a field of `marl.config.SwimmerConfig`, with
the name and default given by `defaults()`; an unknown one is a ValueError.
"""

from typing import Any, Optional

import numpy as np
import numpy.typing as npt

AGENT_OBS_DIM: int
"""Length of one swimmer's observation: [arm 1, arm 2, gap behind, gap ahead]."""

def defaults() -> dict[str, Any]:
    """The core's default of every physics and task parameter, by keyword name."""

def state_dim(n: int) -> int:
    """Length of the joint state of n swimmers: 2n arm states, then n - 1 gaps."""

class StepResult:
    reward: npt.NDArray[np.float64]  # (B,)
    terminated: npt.NDArray[np.bool_]  # (B,)
    truncated: npt.NDArray[np.bool_]  # (B,)
    collided: npt.NDArray[np.bool_]  # (B,)
    observation: npt.NDArray[np.float32]  # (B, N, AGENT_OBS_DIM)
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
    """B independent episodes of the task (Eq. 4); system i draws resets from stream i."""

    def __init__(self, batch: int, n_swimmers: int = 2, seed: int = 0, **params: Any) -> None: ...
    @property
    def batch(self) -> int: ...
    @property
    def n_swimmers(self) -> int: ...
    def reset(self, mask: Optional[npt.NDArray[np.bool_]] = None, seed: Optional[int] = None) -> None: ...
    def reset_one(
        self,
        index: int,
        seed: Optional[int] = None,
        gaps: Optional[list[float]] = None,
        extended: Optional[list[tuple[bool, bool]]] = None,
    ) -> None: ...
    def step(self, actions: npt.NDArray[np.int64]) -> StepResult: ...
    def observe(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]: ...
    def displacement(self) -> npt.NDArray[np.float64]: ...
    def centroids(self) -> npt.NDArray[np.float64]: ...
    def gaps(self) -> npt.NDArray[np.float64]: ...
    def positions(self) -> npt.NDArray[np.float64]: ...
    def get_state(self) -> dict[str, npt.NDArray[Any]]: ...
    def set_state(self, state: dict[str, npt.NDArray[Any]]) -> None: ...
    def steps(self) -> npt.NDArray[np.uint64]: ...
