"""Every physical and task parameter, with the names and defaults of the Rust core (which
`marl._kernel.defaults()` reports; `tests/test_kernel.py` checks that they agree).

One dataclass feeds both environment views (PettingZoo and TorchRL), so they can only
differ in how they present the same task.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class SwimmerConfig:
    """Physics (`SwimmerParams`) and task (`TaskParams`) settings; lengths in sphere radii."""

    n_swimmers: int = 2
    """Swimmers on the axis; swimmer 0 is the back one."""
    radius: float = 1.0
    """Sphere radius R."""
    arm_extended: float = 10.0
    """Centre-to-centre length of an extended arm."""
    arm_contracted: float = 6.0
    """Centre-to-centre length of a contracted arm (< arm_extended, >= 2 R)."""
    viscosity: float = 1.0
    """Dynamic viscosity mu."""
    mobility: str = "oseen"
    """Pair mobility: "oseen" (the paper's) or "rpy" (Rotne-Prager-Yamakawa)."""
    integrator: str = "collocation"
    """How untabulated steps are integrated: "collocation" (6-point Gauss-Legendre over 1 - 4
    substeps picked from the smallest gap, RK4 near contact; the default) or "rk4"."""
    substeps: int = 256
    """RK4 substeps per step (the rk4 integrator, and collocation's fallback near contact):
    RK4's accuracy knob (<= 1e-9 per step at 256)."""
    tabulate: bool = True
    """Step a pair through its tabulated step map (exact to the integrator's accuracy)."""
    d_lower: float = 5.0
    """Gap at or below which an episode terminates."""
    d_soft: float = 6.0
    """Gap below which the reward is r_soft."""
    d_upper: float = 70.0
    """Gap at or above which an episode terminates."""
    r_soft: float = -0.3
    """Reward while d_lower < d < d_soft."""
    r_terminate: float = -1.0
    """Reward of a terminating step."""
    max_steps: int = 16384
    """Steps after which an episode is truncated."""
    reset_gap_low: float = 6.0
    """Random resets draw each gap uniformly from [reset_gap_low, reset_gap_high)."""
    reset_gap_high: float = 30.0
    """Upper end of the random reset gaps (covers the paper's evaluation start d = 20)."""
    sense_neighbour_arms: bool = False
    """Each swimmer also senses the arm states of its neighbours (behind, then ahead; 0, 0
    where there is none): observations of 8 instead of 4 (what a swimmer could sense of its
    neighbours' shape through the flow). Not a kernel setting: the envs add it."""

    @property
    def agent_obs_dim(self) -> int:
        """Length of one swimmer's observation."""
        return 8 if self.sense_neighbour_arms else 4

    @classmethod
    def from_kwargs(cls, **kwargs) -> "SwimmerConfig":
        """Builds a config from keyword arguments, naming any unknown one."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise ValueError(f"unknown setting(s) {unknown}: expected some of {sorted(names)}")
        return cls(**kwargs)

    def kernel_kwargs(self) -> dict:
        """Keyword arguments of `marl._kernel.TaskBatch` (everything but n_swimmers)."""
        kw = dataclasses.asdict(self)
        kw.pop("n_swimmers")
        kw.pop("sense_neighbour_arms")
        return kw

    def task_batch(self, batch: int, seed: int):
        """A `marl._kernel.TaskBatch` of `batch` systems for this config."""
        from marl import _kernel

        if not isinstance(self.n_swimmers, int) or self.n_swimmers < 1:
            raise ValueError(f"n_swimmers must be an integer >= 1, got {self.n_swimmers!r}")
        return _kernel.TaskBatch(batch, self.n_swimmers, int(seed), **self.kernel_kwargs())
