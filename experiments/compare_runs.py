"""Two run folders compared bit for bit: what a change to the trainer must leave as it was.

    python experiments/compare_runs.py RUN_A RUN_B [RUN_A2 RUN_B2 ...]

For each pair (a run folder, or a chain curriculum's stage: ``RUN/curriculum/pair-k``,
``RUN/curriculum`` for ranking.json, ``RUN/curriculum/student``): last.pt and best.pt tensor by
tensor (networks, Adam's moments, random states, the env's state) and value by value (frames,
logs, the config as this code reads it); metrics.csv, eval.csv, distill.csv and ranking.json
value by value; less what measures the machine rather than the run (wall times and steps per
second). Prints one line per file: "identical", or the entries that differ with the largest
relative difference; exits 1 when anything differs. Both folders are read only.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import torch

TIMING = ("time_s", "perf/", "elapsed", "started")
"""Entries that time the run (never equal between two runs)."""


def _timing(key: str) -> bool:
    return any(t in key for t in TIMING)


def flatten(obj, prefix: str = "") -> dict:
    """Nested dicts and lists as {path: leaf}."""
    if isinstance(obj, dict):
        return {k: v for key, value in obj.items() for k, v in flatten(value, f"{prefix}{key}.").items()}
    if isinstance(obj, (list, tuple)):
        return {k: v for i, value in enumerate(obj) for k, v in flatten(value, f"{prefix}{i}.").items()}
    return {prefix[:-1]: obj}


def difference(a, b) -> float | None:
    """0 where equal (bit for bit), the largest relative difference where both are numbers or
    tensors of one shape, None where they cannot be compared (another type or shape)."""
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        if a.shape != b.shape or a.dtype != b.dtype:
            return None
        if torch.equal(a, b):
            return 0.0
        if not a.is_floating_point():
            return math.inf
        d = (a.double() - b.double()).abs().max().item()
        return d / max(a.double().abs().max().item(), 1e-300)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if a == b or (a != a and b != b):
            return 0.0
        return abs(a - b) / max(abs(a), abs(b), 1e-300)
    return 0.0 if a == b else None


def compare_entries(a: dict, b: dict) -> list[str]:
    """The entries of two flattened files that differ, each "key (how)"."""
    out = [f"{k} (only in one)" for k in sorted(set(a) ^ set(b)) if not _timing(k)]
    for k in sorted(set(a) & set(b)):
        if _timing(k):
            continue
        d = difference(a[k], b[k])
        if d is None:
            out.append(f"{k} ({a[k]!r} / {b[k]!r})")
        elif d:
            out.append(f"{k} (relative {d:.2g})")
    return out


def read_csv(path: Path) -> dict:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    parse = lambda v: float(v) if v not in ("", None) and v.lstrip("-").replace(".", "", 1).replace("e-", "").replace("e+", "").isdigit() else v
    return flatten([{k: parse(v) for k, v in r.items()} for r in rows])


def _normalized(ck: dict) -> dict:
    """A checkpoint with its config as this code reads it (`config_from_dict`: settings removed
    since at their neutral value drop out), so that runs of two commits compare by what they ran."""
    import dataclasses

    from marl.train_config import config_from_dict

    return {**ck, "config": dataclasses.asdict(config_from_dict(ck["config"]))} if isinstance(ck.get("config"), dict) else ck


def compare(a: Path, b: Path) -> dict[str, list[str]]:
    """{file: its differences} of two run folders (the files either holds)."""
    out = {}
    for name in ("last.pt", "best.pt", "metrics.csv", "eval.csv", "distill.csv", "ranking.json"):
        pa, pb = a / name, b / name
        if not pa.is_file() and not pb.is_file():
            continue
        if not (pa.is_file() and pb.is_file()):
            out[name] = ["in one folder only"]
            continue
        if name.endswith(".pt"):
            fa, fb = (flatten(_normalized(torch.load(p, map_location="cpu", weights_only=True))) for p in (pa, pb))
        elif name.endswith(".json"):  # the ranking's pair folders name where each run was
            fa, fb = ({k: v for k, v in flatten(json.loads(p.read_text())).items() if not k.startswith("pairs.")} for p in (pa, pb))
        else:
            fa, fb = read_csv(pa), read_csv(pb)
        out[name] = compare_entries(fa, fb)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python experiments/compare_runs.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, nargs="+", help="pairs of run folders: A B [A2 B2 ...]")
    args = ap.parse_args(argv)
    if len(args.runs) % 2:
        ap.error(f"expected pairs of run folders, got {len(args.runs)} folders")
    differ = False
    for a, b in zip(args.runs[::2], args.runs[1::2]):
        for d in (a, b):
            if not d.is_dir():
                ap.error(f"{d} is not a run folder")
        for name, diffs in compare(a, b).items():
            differ |= bool(diffs)
            n = len(flatten(torch.load(a / name, weights_only=True))) if name.endswith(".pt") else None
            what = "identical" if not diffs else f"{len(diffs)} entries differ: " + "; ".join(diffs[:6]) + (" ..." if len(diffs) > 6 else "")
            print(f"{a} vs {b}: {name}: {what}" + (f" ({n} entries)" if n and not diffs else ""))
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
