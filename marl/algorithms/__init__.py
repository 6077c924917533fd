"""The training modes, one `Algorithm` class each, registered by name (as BenchMARL's
algorithm classes are): `marl.train` asks the run's algorithm for its networks, its loss and
its policies and never tests which mode it runs.

| mode | class | what learns |
|---|---|---|
| ``centralized`` | `Centralized` | the paper's agent: one actor on the joint state choosing one of the 3^N - 1 joint actions, a critic on the joint state |
| ``ctde`` | `Mappo` | per-swimmer actors on their own observations, a centralized critic (MAPPO) |
| ``ippo`` | `Ippo` | per-swimmer actors and per-swimmer critics on their own observations (IPPO) |

A new mode is one new module with its `Algorithm` subclass and one entry in `REGISTRY`.
Importing this package (for the names, and `check` of the options) needs neither torch nor
TorchRL; the classes import them when they build.
"""

from __future__ import annotations

import importlib

from marl.algorithms.base import Algorithm

REGISTRY: dict[str, str] = {
    "centralized": "marl.algorithms.centralized:Centralized",
    "ctde": "marl.algorithms.mappo:Mappo",
    "ippo": "marl.algorithms.ippo:Ippo",
}
"""Mode name -> ``module:class`` of its `Algorithm` (imported on first use)."""

MODES = tuple(REGISTRY)


def get(mode: str) -> type[Algorithm]:
    """The `Algorithm` class of a mode; ValueError naming the modes there are."""
    if mode not in REGISTRY:
        raise ValueError(f"--mode must be one of {list(MODES)}, got {mode!r}")
    module, name = REGISTRY[mode].split(":")
    return getattr(importlib.import_module(module), name)


def make(cfg, sc) -> Algorithm:
    """The algorithm of a run (`marl.train_config.TrainConfig` `cfg`) on its task `sc`."""
    return get(cfg.mode)(cfg, sc)
