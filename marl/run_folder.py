"""Run folders: what `marl.train` writes and how it is read back.

A run folder holds config.json (the `TrainConfig`), metrics.csv (a row per update), eval.csv
(a row per evaluation), TensorBoard events under tb/, last.pt and best.pt, each written
atomically (`marl.io`). provenance.json records the code of each stretch of the run (`record_provenance`). A
checkpoint is a dict of plain data read with
``torch.load(weights_only=True)``: ``config`` (the TrainConfig as a dict), ``actor`` (its
state_dict), ``frames``; best.pt adds ``eval`` (the evaluation that made it best); last.pt adds
``critic``, ``optim``, ``tracker``, ``env`` (the kernel's state: arrays), ``torch_rng``,
``updates``, ``best``, ``elapsed``, ``metrics`` and ``evals`` -- everything a resumed run needs.
"""

from __future__ import annotations

import io
import json
import subprocess
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from marl import models
from marl.io import atomic_write_bytes, atomic_write_text, write_csv  # noqa: F401 (write_csv: part of the run-folder API)
from marl.train_config import config_from_dict, swimmer_config


def to_plain(obj):
    """`obj` with numpy arrays as tensors and numpy scalars as Python numbers: what
    ``torch.load(weights_only=True)`` reads back without running any pickled code."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(to_plain(v) for v in obj)
    if isinstance(obj, (list, deque)):
        return [to_plain(v) for v in obj]
    return obj


def save_checkpoint(path: Path, obj: dict) -> None:
    """Writes a checkpoint atomically, as plain data (`to_plain`)."""
    buf = io.BytesIO()
    torch.save(to_plain(obj), buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    """A best.pt or last.pt, read with ``weights_only=True``: a run folder is data, and a
    checkpoint that would run code when unpickled is refused (ValueError)."""
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # torch raises UnpicklingError (or others) for what it refuses
        raise ValueError(
            f"{path} is not a checkpoint this version reads safely (tensors, numbers, strings, lists "
            f"and dicts only; checkpoints from before this rule held pickled numpy arrays): {str(e).strip().splitlines()[0]}"
        ) from None
    if "env" in ck:
        ck["env"] = {k: v.numpy() for k, v in ck["env"].items()}
    return ck


def find_checkpoint(run_dir: Path, name: str | None = None) -> Path:
    """The checkpoint of a run folder: `name` if given, else best.pt, else last.pt (a run not
    evaluated yet). FileNotFoundError naming what is missing."""
    run_dir = Path(run_dir)
    names = [name] if name else ["best.pt", "last.pt"]
    for n in names:
        if (run_dir / n).is_file():
            return run_dir / n
    missing = f"no checkpoint at {run_dir / names[0]}" + ("" if name else " (nor last.pt)")
    raise FileNotFoundError(missing)


_PLACEHOLDER = "._empty_net."
"""TorchRL's MultiAgentMLP with shared parameters keeps them in ``params`` and runs them through
a parameterless copy of its network, ``_empty_net``; a torch.compile'd call leaves them
attached to that copy, so its state_dict grows a second set of the same tensors."""


def module_state(module: torch.nn.Module) -> dict:
    """The module's state_dict without those duplicates (what a checkpoint saves)."""
    return {k: v for k, v in module.state_dict().items() if _PLACEHOLDER not in k}


def load_module_state(module: torch.nn.Module, state: dict) -> None:
    """Loads a saved state strictly, leaving out the duplicates that checkpoints written before
    `module_state` may hold."""
    module.load_state_dict({k: v for k, v in state.items() if _PLACEHOLDER not in k})


def load_policy(path: Path):
    """(actor, mode, SwimmerConfig) from a best.pt or last.pt of a run."""
    ck = load_checkpoint(path)
    cfg = config_from_dict(ck["config"])
    sc = swimmer_config(cfg)
    actor, _ = models.build_for(cfg, sc)
    load_module_state(actor, ck["actor"])
    actor.eval()
    return actor, cfg.mode, sc


def code_version() -> dict:
    """The commit of the code that runs (``git rev-parse HEAD`` of this package's checkout)
    and whether tracked files differ from it; "unknown" outside a git checkout."""
    root = Path(__file__).resolve().parents[1]

    def git(*args):
        r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30)
        return r.stdout.strip() if r.returncode == 0 else None

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no")) if commit else None
    except (OSError, subprocess.TimeoutExpired):
        commit, dirty = None, None
    return {"commit": commit or "unknown", "dirty": dirty}


def record_provenance(run_dir: Path, frames: int) -> dict:
    """Appends this process's stretch of a run to run_dir/provenance.json: the commit, whether
    the checkout was modified, torch's and TorchRL's versions, the step it starts from and the
    time. A run resumed under other code has two stretches with different commits."""
    import torchrl

    path = Path(run_dir) / "provenance.json"
    record = json.loads(path.read_text()) if path.is_file() else {"stretches": []}
    record["stretches"].append({**code_version(), "torch": torch.__version__, "torchrl": torchrl.__version__,
                                "from_frames": int(frames), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    atomic_write_text(path, json.dumps(record, indent=2) + "\n")
    return record
