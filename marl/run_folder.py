"""Run folders: what `marl.train` writes and how it is read back, as data.

A run folder holds config.json (the `TrainConfig`), metrics.csv (a row per update), eval.csv
(a row per evaluation), TensorBoard events under tb/, last.pt and best.pt, each written
atomically (`marl.io`); provenance.json records the code of each stretch of the run
(`record_provenance`); .lock is held by the process writing the folder (`RunLock`). A
checkpoint is a dict of plain data read with ``torch.load(weights_only=True)``: ``config``
(the TrainConfig as a dict), ``actor`` (its state_dict), ``frames``; best.pt adds ``eval`` (the
evaluation that made it best); last.pt adds ``critic``, ``optim``, ``tracker``, ``env`` (the
kernel's state: arrays), ``torch_rng``, ``updates``, ``best``, ``elapsed``, ``metrics`` and
``evals``: everything a resumed run needs.

Reading a run's settings needs neither torch nor the trainer; reading a checkpoint needs
torch (its tensors) and checks what it reads: a file that is not a whole checkpoint, a config
that is not a valid one, or weights that are not finite are ValueErrors of one line.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import subprocess
import time
from collections import deque
from pathlib import Path

from marl.io import atomic_write_bytes, atomic_write_text, write_csv  # noqa: F401 (write_csv: part of the run-folder API)
from marl.torchrl_private import load_module_state, module_state  # noqa: F401 (part of the run-folder API)


def to_plain(obj):
    """`obj` with numpy arrays as tensors and numpy scalars as Python numbers: what
    ``torch.load(weights_only=True)`` reads back without running any pickled code."""
    import numpy as np
    import torch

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
    import torch

    buf = io.BytesIO()
    torch.save(to_plain(obj), buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    """A best.pt or last.pt, read with ``weights_only=True`` and checked: a run folder is data,
    and a checkpoint that would run code when unpickled, an empty or truncated file, a config
    that is not a valid `TrainConfig` or non-finite weights are refused (ValueError)."""
    import torch

    from marl.train_config import config_from_dict, validate

    path = Path(path)
    size = path.stat().st_size  # FileNotFoundError for a missing file, as before
    if size == 0:
        raise ValueError(f"{path} is empty (0 bytes): not a checkpoint (a run killed while its first checkpoint was written?)")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError ... for what it refuses
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        kind = "truncated or not a checkpoint" if not isinstance(e, __import__("pickle").UnpicklingError) else (
            "not a checkpoint this version reads safely (tensors, numbers, strings, lists and dicts only; "
            "checkpoints from before this rule held pickled numpy arrays)")
        raise ValueError(f"{path} is {kind}: {first}") from None
    if not isinstance(ck, dict) or not isinstance(ck.get("config"), dict) or not isinstance(ck.get("actor"), dict):
        raise ValueError(f"{path} is not a marl checkpoint: expected a dict with 'config' and 'actor'")
    try:
        validate(config_from_dict(ck["config"]))
    except ValueError as e:
        raise ValueError(f"{path} holds an invalid config: {e}") from None
    for part in ("actor", "critic"):
        for name, t in ck.get(part, {}).items():
            if not isinstance(t, torch.Tensor):
                raise ValueError(f"{path}: {part}.{name} is not a tensor")
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise ValueError(f"{path}: {part}.{name} holds non-finite weights (NaN or inf): the run diverged or the file was altered")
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


def read_config(run_dir: Path):
    """The `TrainConfig` of a run folder's config.json, checked (ValueError naming what is
    wrong; FileNotFoundError where there is none). Needs neither torch nor the trainer."""
    from marl.train_config import config_from_dict, validate

    path = Path(run_dir) / "config.json"
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from None
    try:
        cfg = config_from_dict(saved)
        validate(cfg)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return cfg


class RunLock:
    """The one writer of a run folder: an exclusive lock (``flock``) on ``<folder>/.lock``,
    which the system releases when its process ends however it ends (a crashed or killed run
    leaves nothing stuck). A second writer is refused with the holder's pid. Within one
    process the lock is re-entrant (the command line holds a folder's lock while the trainer
    it calls takes it again): the file is locked once and released with its last holder."""

    _held: dict = {}  # resolved path -> [descriptor, holders, whether it made the folder] of this process

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / ".lock"
        self._key: str | None = None

    def acquire(self) -> "RunLock":
        import fcntl

        created = not self.path.parent.exists()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        key = str(self.path.resolve())
        if key in RunLock._held:
            RunLock._held[key][1] += 1
            self._key = key
            return self
        check_plain(self.path, "file")
        try:  # nothing is followed: a link put in the lock's place is refused, not written through
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as e:
            if e.errno == errno.ELOOP:
                raise ValueError(f"{self.path} is a symbolic link, not a run folder's lock: remove it") from None
            raise
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunFolderBusy(f"{self.path.parent} is being written by another process ({holder}): "
                                "wait for it to finish, stop it, or use another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}, since {time.strftime('%Y-%m-%dT%H:%M:%S%z')}".encode())
        RunLock._held[key] = [fd, 1, created]
        self._key = key
        return self

    def release(self) -> None:
        if self._key is None:
            return
        held = RunLock._held[self._key]
        held[1] -= 1
        if held[1] == 0:
            folder = self.path.parent
            if held[2] and [p.name for p in folder.iterdir()] == [".lock"]:  # a start refused before it wrote anything
                with contextlib.suppress(OSError):  # another process's lock in the meantime keeps the folder
                    self.path.unlink()
                    folder.rmdir()
            os.close(held[0])  # closing the descriptor releases the flock
            del RunLock._held[self._key]
        self._key = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def check_plain(path: Path, kind: str) -> None:
    """`path`, where it exists, is a plain `kind` ("file" or "folder") and not a symbolic link
    (nor a link's target: nothing a run writes is followed elsewhere); ValueError naming it."""
    path = Path(path)
    if path.is_symlink():
        raise ValueError(f"{path} is a symbolic link, not a {kind} of a run: nothing is written through it (remove it, or use another folder)")
    if path.exists() and not (path.is_dir() if kind == "folder" else path.is_file()):
        raise ValueError(f"{path} exists and is not a {kind}: expected a run's {kind} there")


class RunFolderBusy(ValueError):
    """Another process holds the run folder's lock."""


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


def read_provenance(path: Path) -> dict:
    """A run's provenance.json, checked: {"stretches": [{"commit": ..., ...}, ...]}; ValueError
    naming the file where it is anything else (restore it, or remove it to start a new record)."""
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is not a readable provenance record ({type(e).__name__}: {str(e)[:120]}): "
                         "restore it, or remove it to start a new record") from None
    if not (isinstance(record, dict) and isinstance(record.get("stretches"), list)
            and all(isinstance(x, dict) and isinstance(x.get("commit"), str) for x in record["stretches"])):
        raise ValueError(f'{path} is not a provenance record (expected {{"stretches": [{{"commit": ...}}, ...]}}): '
                         "restore it, or remove it to start a new record")
    return record


def record_provenance(run_dir: Path, frames: int) -> dict:
    """Appends this process's stretch of a run to run_dir/provenance.json: the commit, whether
    the checkout was modified, torch's and TorchRL's versions, the step it starts from and the
    time. A run resumed under other code has two stretches with different commits."""
    import torch
    import torchrl

    path = Path(run_dir) / "provenance.json"
    record = read_provenance(path) if path.exists() else {"stretches": []}
    record["stretches"].append({**code_version(), "torch": torch.__version__, "torchrl": torchrl.__version__,
                                "from_frames": int(frames), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    atomic_write_text(path, json.dumps(record, indent=2) + "\n")
    return record


CURRICULUM = "curriculum"
"""The folder inside a run folder where the chain curriculum (`marl.curriculum`) keeps its stages."""


def held(run_dir: Path) -> list[str]:
    """What of a run the folder holds (last.pt, best.pt, the curriculum, config.json): a new run
    or distillation writes into none that holds any."""
    return [f for f in ("last.pt", "best.pt", CURRICULUM, "config.json") if (Path(run_dir) / f).exists()]


def resumable(cfg, run_dir: Path) -> bool:
    """--resume has something to continue in `run_dir`: last.pt, or the run's chain curriculum
    (``cfg.pair_candidates``)."""
    run_dir = Path(run_dir)
    return (run_dir / "last.pt").is_file() or bool(cfg.pair_candidates and (run_dir / CURRICULUM).is_dir())


def save_best(run_dir: Path, config: dict, actor: dict, ev: dict) -> None:
    """best.pt: the run's `config`, the `actor` state of the evaluation `ev` that scored best,
    and its step (``frames``)."""
    save_checkpoint(Path(run_dir) / "best.pt", {"config": config, "actor": actor, "frames": ev["frames"], "eval": ev})


LAST_KEYS = ("config", "actor", "critic", "optim", "tracker", "env", "torch_rng", "frames", "updates", "best", "elapsed", "metrics", "evals")
"""What last.pt holds (the module docstring says what each is); a run trained on several chain
lengths adds ``env_lengths`` and ``tracker_lengths``, the other lengths' states by length."""


def save_last(run_dir: Path, state: dict) -> None:
    """last.pt: everything a resumed run needs (`LAST_KEYS`), checked to be all there."""
    missing = [k for k in LAST_KEYS if k not in state]
    unknown = sorted(set(state) - set(LAST_KEYS) - {"env_lengths", "tracker_lengths"})
    if missing or unknown:
        raise ValueError(f"last.pt: missing {missing}, unknown {unknown}")
    save_checkpoint(Path(run_dir) / "last.pt", state)


def length_state(ck: dict, key: str, m: int) -> dict:
    """A last.pt's `key` ("env" or "tracker") state at chain length `m`: the run's own
    length's under `key`, another training length's under ``key + "_lengths"``."""
    own = ck["config"]["n_swimmers"]
    return ck[key] if m == own else ck[f"{key}_lengths"][str(m)]


class Stopped(KeyboardInterrupt):
    """A run stopped by a signal other than SIGINT (SIGTERM): handled like Ctrl-C."""

    def __init__(self, signum: int):
        import signal

        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def stop_on_sigterm(signum, frame):
    """A SIGTERM handler: raises `Stopped`, so that a scheduler's preemption stops a run as Ctrl-C does."""
    raise Stopped(signum)


@contextlib.contextmanager
def signals_deferred():
    """SIGINT and SIGTERM wait while the block runs: one that arrives meanwhile is raised again
    once it is done, to the handlers there were before (in the main thread, where Python
    handles signals; elsewhere the block runs as it is). An update's outputs are written
    inside it, so that a Ctrl-C or a scheduler's SIGTERM never leaves one replica of a group
    at the new update and another at the last."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = []
    previous = {s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        if pending:
            signal.raise_signal(pending[0])
