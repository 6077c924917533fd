"""Every physical and task parameter: `SwimmerConfig`, whose names and defaults are the Rust
core's (`marl._kernel.defaults()`, read here; `tests/test_kernel.py` checks that the fields
are exactly the core's settings).

One dataclass feeds both environment views (PettingZoo and TorchRL), so they can only
differ in how they present the same task.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from marl import _kernel
from marl.layout import ObservationLayout, observation_layout

_CORE = _kernel.defaults()
"""The core's defaults by setting name: the one place they are written is Rust."""


@dataclass(frozen=True)
class SwimmerConfig:
    """Physics (`SwimmerParams`) and task (`TaskParams`) settings; lengths in sphere radii."""

    n_swimmers: int = 2
    """Swimmers on the axis; swimmer 0 is the back one (at most `marl._kernel.MAX_SWIMMERS`)."""
    radius: float = _CORE["radius"]
    """Sphere radius R. Every step is computed in units of R (and the viscosity drops out of
    the motion), so any length scale costs the same."""
    arm_extended: float = _CORE["arm_extended"]
    """Centre-to-centre length of an extended arm."""
    arm_contracted: float = _CORE["arm_contracted"]
    """Centre-to-centre length of a contracted arm (< arm_extended, >= 2 R)."""
    viscosity: float = _CORE["viscosity"]
    """Dynamic viscosity mu (scales the forces only)."""
    mobility: str = _CORE["mobility"]
    """Pair mobility: "oseen" (the paper's) or "rpy" (Rotne-Prager-Yamakawa)."""
    integrator: str = _CORE["integrator"]
    """How untabulated steps are integrated: "collocation" (6-point Gauss-Legendre over 1 - 4
    substeps picked from the smallest gap, RK4 near contact and for chains of more than
    `marl._kernel.MAX_COLLOCATED_SWIMMERS`) or "rk4"."""
    substeps: int = _CORE["substeps"]
    """RK4 substeps per step (the rk4 integrator, and collocation's fallback near contact):
    RK4's accuracy knob (<= 1e-9 per step at 256; at most 4096)."""
    tabulate: bool = _CORE["tabulate"]
    """Step a pair through its tabulated step map (exact to the integrator's accuracy)."""
    d_lower: float = _CORE["d_lower"]
    """Gap at or below which an episode terminates."""
    d_soft: float = _CORE["d_soft"]
    """Gap below which the reward is r_soft."""
    d_upper: float = _CORE["d_upper"]
    """Gap at or above which an episode terminates."""
    r_soft: float = _CORE["r_soft"]
    """Reward while d_lower < d < d_soft."""
    r_terminate: float = _CORE["r_terminate"]
    """Reward of a terminating step."""
    max_steps: int = _CORE["max_steps"]
    """Steps after which an episode is truncated."""
    reset_gap_low: float = _CORE["reset_gap_low"]
    """Random resets draw each gap uniformly from [reset_gap_low, reset_gap_high)."""
    reset_gap_high: float = _CORE["reset_gap_high"]
    """Upper end of the random reset gaps (covers the paper's evaluation start d = 20)."""
    reset_start_share: float = _CORE["reset_start_share"]
    """Share of random resets that are the evaluation start instead of a draw (every arm
    extended, every gap reset_start_gap); in [0, 1], 0: every reset drawn."""
    reset_start_gap: float = _CORE["reset_start_gap"]
    """The gap of the evaluation start those resets take (the paper's 20; checked and used only
    with a share above 0)."""
    sense_neighbour_arms: bool = _CORE["sense_neighbour_arms"]
    """Each swimmer also senses the arm states of its neighbours (behind, then ahead; 0, 0
    where there is none): what a swimmer could sense of its neighbours' shape through the
    flow (`marl.layout`)."""
    sense_chain_ends: bool = _CORE["sense_chain_ends"]
    """Each swimmer also senses whether it has a neighbour behind and ahead (1 / 0): its place
    in the chain, a code that exists at every chain length."""
    sense_behind: str = _CORE["sense_behind"]
    """Which swimmers sense their neighbour behind: "all"; "head" (only the chain's head, which
    has no neighbour ahead: every follower senses its leader only, as a pair's rear swimmer
    does, and the head its follower, as a pair's front one does; a pair senses as with "all",
    so a pair's policy meets in a chain of any length only inputs it was trained on); or
    "none" (the head senses its own arms only). The others read the fields of the one behind
    as where there is none (`marl.layout`'s absent values)."""

    @property
    def layout(self) -> ObservationLayout:
        """The fields of one swimmer's observation."""
        return observation_layout(self.sense_neighbour_arms, self.sense_chain_ends)

    @property
    def agent_obs_dim(self) -> int:
        """Length of one swimmer's observation."""
        return self.layout.dim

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
        return kw

    def task_batch(self, batch: int, seed):
        """A `marl._kernel.TaskBatch` of `batch` systems for this config; `seed` is one
        integer or one per group of systems (`TaskBatch`)."""
        return _kernel.TaskBatch(batch, self.n_swimmers, seed, **self.kernel_kwargs())
