"""``python -m marl.train``: the command line of training (`marl.train_config.parse_args`).

Checks every run folder before anything is written (a run to resume has something to resume,
a new run's folder holds none, a start fits), takes each folder's lock, and trains: a chain
run that makes its start goes through the chain curriculum (`marl.curriculum.run`, which then
trains from it), any other run straight to `marl.train.train_replicas`. SIGINT and SIGTERM stop
a run after its last complete update, resumable; the exit status is then 128 + the signal's
number. Prints each run's closing summary (JSON) at the end.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
from pathlib import Path

import numpy as np

from marl import curriculum
from marl.run_folder import RunFolderBusy, RunLock, held, resumable, stop_on_sigterm
from marl.train import initial_actor, train_replicas
from marl.train_config import TrainConfig, parse_args


def check_folders(configs: list[TrainConfig], run_dirs: list[Path], resume: bool) -> str | None:
    """What is wrong with the folders of a command line, in one line (None: nothing). A new run
    never writes into a folder that holds a run or a trained policy (last.pt, best.pt, the
    curriculum, or another run's config.json: a distilled student, a committed start, a chain
    run stopped in its curriculum); a run stopped before its first update, whose folder holds
    only its own config.json, starts again there."""
    for c, run_dir in zip(configs, run_dirs):
        if run_dir.exists() and not run_dir.is_dir():
            return f"--out {run_dir} is a file, not a run folder"
        if resume and not resumable(c, run_dir):
            return f"{run_dir} has no last.pt to resume from"
        if resume:
            continue
        there = [f for f in held(run_dir) if f != "config.json"]
        if not there and (run_dir / "config.json").exists() and not _own_config(run_dir, c):
            there = ["config.json of another run"]  # a start stopped before its first update starts again over its own
        if there:
            return (f"{run_dir} already holds a run ({', '.join(there)}); use --resume {run_dir} to continue it or another --out: "
                    "nothing in it is overwritten")
    return None


def _own_config(run_dir: Path, cfg: TrainConfig) -> bool:
    """The folder's config.json is `cfg` itself (a start stopped before its first update)."""
    try:
        return json.loads((run_dir / "config.json").read_text()) == json.loads(json.dumps(dataclasses.asdict(cfg)))
    except (OSError, ValueError):
        return False


def check_resume(run_dir: Path, cfg: TrainConfig, accept_changes: bool) -> None:
    """A resumed run continues last.pt: its settings must be config.json's (less what may
    change on resume), unless the user accepts the edit."""
    from marl.run_folder import load_checkpoint
    from marl.train_config import changed_settings, config_from_dict

    saved = dataclasses.asdict(config_from_dict(load_checkpoint(run_dir / "last.pt")["config"], resume=True))
    differ = changed_settings(saved, dataclasses.asdict(cfg), ("in last.pt", "in config.json"))
    if differ and not accept_changes:
        raise ValueError(f"config.json was edited since last.pt was written ({'; '.join(differ)}); "
                         "resume with --accept-config-changes to train on with the edit, or restore config.json")


def main(argv: list[str] | None = None) -> int:
    command = parse_args(argv)
    configs, run_dirs, resume = command.configs, command.run_dirs, command.resume
    cfg = configs[0]
    if cfg.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            print(f"python -m marl.train: error: --device {cfg.device}: no CUDA device is available here", file=sys.stderr)
            return 2
    problem = check_folders(configs, run_dirs, resume)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    locks = []

    def release():
        for lock in locks:
            lock.release()

    try:
        for run_dir in run_dirs:
            locks.append(RunLock(run_dir).acquire())
        if resume:
            for c, run_dir in zip(configs, run_dirs):
                if not curriculum.in_curriculum(c, run_dir):
                    check_resume(run_dir, c, command.accept_config_changes)
        elif cfg.init_actor:  # a start that does not fit is refused before anything is written
            for c in configs:
                initial_actor(c)
    except RunFolderBusy as e:
        release()
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        release()
        print(f"error: cannot write into {e.filename or run_dirs[0]}: {e.strerror}", file=sys.stderr)
        return 2
    except ValueError as e:
        release()
        print(f"error: cannot {'resume' if resume else 'start'} {', '.join(map(str, run_dirs))}: {e}", file=sys.stderr)
        return 2
    print(f"run folder{'s' if len(run_dirs) > 1 else ''}: {', '.join(map(str, run_dirs))}", file=sys.stderr)
    # The binding loads numpy's C API on its first array; a KeyboardInterrupt raised inside
    # that import would reach Rust as a failed import. Load it before a signal can arrive.
    from marl import _kernel

    _kernel.Swimmers(np.full((1, 1), 12.0), np.ones((1, 2, 2), bool), tabulate=False).gaps()
    # SIGTERM (a scheduler's preemption, `kill`) stops a run like Ctrl-C: after the last
    # complete update, resumable. (Background jobs of a script ignore SIGINT, so this is
    # also the way to stop those.)
    previous = signal.signal(signal.SIGTERM, stop_on_sigterm)
    try:
        if cfg.pair_candidates:
            rows = curriculum.run(configs, run_dirs, resume, True)
        else:
            rows = train_replicas(configs, run_dirs, resume, True)
    except KeyboardInterrupt as e:
        if all(resumable(c, d) for c, d in zip(configs, run_dirs)):
            print(f"\ninterrupted; continue with: python -m marl.train --resume {' '.join(map(str, run_dirs))}", file=sys.stderr)
        else:
            print("\ninterrupted before the first update: nothing was saved to resume, start the run again", file=sys.stderr)
        # The shell's convention for a process ended by a signal: 128 + its number (130, 143).
        return 128 + getattr(e, "signum", signal.SIGINT)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: cannot write into {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)  # main may run inside a longer-lived process
        release()
    for run_dir, row in zip(run_dirs, rows):
        print(json.dumps({"run_dir": str(run_dir), **row}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
