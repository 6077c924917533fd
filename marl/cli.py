"""What the command lines share: an argument parser whose errors come first and alone, the
argument types they check, and the threads they run on."""

from __future__ import annotations

import argparse
import os


class ArgumentParser(argparse.ArgumentParser):
    """`argparse.ArgumentParser` whose errors come first and alone: ``prog: error: ...``
    and a pointer to ``--help`` (the full usage of marl.train is two dozen lines that would
    push the error out of sight). Exits with status 2, as argparse does."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n({self.prog} --help lists every option)\n")


MAX_SEED = 2**63 - 1
"""Largest seed (torch's and the kernel's generators take 64-bit seeds; TrainConfig's bound)."""


def nonnegative_int(text: str) -> int:
    """An argparse type: an integer in [0, 2**63) (a seed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 2**63), got {text!r}") from None
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 2**63), got {text!r}")
    return value


MAX_THREADS = 256


def check_threads(ap: argparse.ArgumentParser, threads: int) -> None:
    """Refuses a thread count outside [1, MAX_THREADS] (libgomp aborts on absurd ones)."""
    if not 1 <= threads <= MAX_THREADS:
        ap.error(f"--threads must be an integer in [1, {MAX_THREADS}], got {threads}")


def use_threads(threads: int) -> None:
    """Runs torch and the Rust kernel's pool on `threads` threads (RAYON_NUM_THREADS, when
    set, wins for the kernel; call it before the kernel's first batch step). Replays and
    one-system loops are several times slower on more threads than they have work for, and
    runs side by side oversubscribe the cores."""
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))
    import torch

    torch.set_num_threads(threads)
