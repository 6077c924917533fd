"""The layout of what the swimmers sense: one swimmer's observation and the joint state, as
the Rust core publishes them (`marl._kernel.observation_fields`), read by the env views, the
networks and the training transforms by name instead of by column number.

A swimmer's observation, in column order (every entry in [0, 1]):

| field | kind | where the swimmer has no neighbour on that side |
|---|---|---|
| ``arm_1``, ``arm_2`` | its own arm states (1 extended) | |
| ``gap_behind``, ``gap_ahead`` | the gaps to its neighbours, ``(d - d_lower) / (d_upper - d_lower)`` | 1 (as if at ``d_upper``) |
| ``behind_arm_1``, ``behind_arm_2``, ``ahead_arm_1``, ``ahead_arm_2`` | with ``sense_neighbour_arms``: its neighbours' arms | 0 |
| ``has_behind``, ``has_ahead`` | with ``sense_chain_ends``: whether it has a neighbour there (1 / 0) | 0 |

The joint state of N swimmers (the centralized agent's input): every arm state (swimmer 0
arm 1, arm 2, swimmer 1 ...), then every gap, scaled as above: ``3N - 1`` entries.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from marl import _kernel


@dataclass(frozen=True)
class Field:
    """One column of a swimmer's observation."""

    name: str
    column: int
    kind: str
    """"arm", "gap" or "flag"."""
    absent: float | None
    """Its value where the swimmer has no neighbour on that side (None: the swimmer's own)."""


@dataclass(frozen=True)
class ObservationLayout:
    """The fields of one swimmer's observation for a sensing variant."""

    fields: tuple[Field, ...]

    @property
    def dim(self) -> int:
        """Length of one observation."""
        return len(self.fields)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    def column(self, name: str) -> int:
        """The column of field `name` (ValueError naming the fields there are)."""
        for f in self.fields:
            if f.name == name:
                return f.column
        raise ValueError(f"the observation has no field {name!r}: its fields are {self.names}")

    def columns(self, kind: str) -> list[int]:
        """The columns of every field of a kind ("arm", "gap" or "flag"), in order."""
        return [f.column for f in self.fields if f.kind == kind]

    @property
    def gap_columns(self) -> list[int]:
        """Where an observation holds the swimmer's gaps (behind, then ahead)."""
        return self.columns("gap")


@functools.cache
def observation_layout(sense_neighbour_arms: bool = False, sense_chain_ends: bool = False) -> ObservationLayout:
    """The observation layout of a sensing variant, from the core."""
    fields = _kernel.observation_fields(sense_neighbour_arms, sense_chain_ends)
    return ObservationLayout(tuple(Field(f["name"], f["column"], f["kind"], f["absent"]) for f in fields))


def state_dim(n: int) -> int:
    """Length of the joint state of `n` swimmers: 2n arm states, then n - 1 gaps."""
    return _kernel.state_dim(n)


def state_arm_columns(n: int) -> list[int]:
    """Where the joint state holds the arm states (swimmer 0 arm 1, arm 2, swimmer 1 ...)."""
    return list(range(2 * n))


def state_gap_columns(n: int) -> list[int]:
    """Where the joint state holds the gaps (gap 0, between swimmers 0 and 1, first)."""
    return list(range(2 * n, state_dim(n)))


def state_arms(state, n: int):
    """The arm states (..., n, 2) held by joint states (..., state_dim(n))."""
    return state[..., : 2 * n].reshape(*state.shape[:-1], n, 2)
