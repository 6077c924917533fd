"""The command lines' argument parser: a mistake prints one line naming it, not the usage."""

from __future__ import annotations

import argparse


class ArgumentParser(argparse.ArgumentParser):
    """`argparse.ArgumentParser` whose errors come first and alone: ``prog: error: ...``
    and a pointer to ``--help`` (the full usage of marl.train is two dozen lines that would
    push the error out of sight). Exits with status 2, as argparse does."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n({self.prog} --help lists every option)\n")
