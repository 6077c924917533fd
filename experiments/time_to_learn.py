"""Time to learn, side by side: the environment steps and the training wall time at which each
run's deterministic evaluation from the paper's start (the same `marl.evaluate` replay for
every method, 4096 steps by default) first reached a ratio of 1.05 and of 1.2, with the run's
budget and its final whole-episode ratio, for marl.train runs and the peers' runs.

    python experiments/time_to_learn.py --study STUDY_DIR [--run RUN_DIR ...]
        [--sb3 DIR ...] [--benchmarl DIR ...] [--at STEPS] [--csv FILE]

- ``--study``: a `marl.study` folder (every row of its study.csv: "marl.train <mode>");
- ``--run``: `marl.train` run folders (eval.csv, metrics.csv, evaluation.json if
  `marl.study` or `marl.evaluate` left one);
- ``--sb3``: folders of experiments/sb3_swimmers.py, ``--benchmarl``: of
  experiments/benchmarl_swimmers.py (their result.json; a run still going: its state.json /
  metrics.csv so far).

A run that never got there within its budget says "never within B steps". ``--at STEPS`` adds
each run's ratio at the same number of steps: its last evaluation at or before STEPS (runs
with different budgets compared at one budget). Wall times are training time: marl.train's
leave out its evaluations; the SB3 and BenchMARL runners count theirs (one 4096-step replay
per evaluation, ~1 % of a run, and BenchMARL's own evaluations).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl.io import read_csv, write_csv  # noqa: E402
from marl.study import time_to as first_at  # noqa: E402

LEVELS = ("1.05", "1.2")


def ratio_at(evals: list[dict], at: int | None, steps_key: str = "frames") -> float | None:
    """The ratio of the last evaluation at or before `at` steps (None if none was, or no `at`)."""
    before = [e for e in evals if at is not None and int(e[steps_key]) <= at]
    return float(before[-1]["det_ratio_to_single"]) if before else None


def _row(method: str, seed, budget: int, time_to: dict, ratio, lag, path: Path, at: int | None = None,
         at_ratio: float | None = None) -> dict:
    row = {"method": method, "seed": seed, "budget_steps": budget}
    if at is not None:
        row.update(at_steps=at, ratio_at=at_ratio)
    for level in LEVELS:
        hit = time_to.get(level)
        row[f"steps_to_{level}"] = None if hit is None else int(hit["steps"])
        row[f"wall_to_{level}_s"] = None if hit is None else float(hit["wall_s"])
    return {**row, "final_ratio": ratio, "final_lag": lag, "folder": str(path)}


def from_study(folder: Path, at: int | None = None) -> list[dict]:
    rows = read_csv(folder / "study.csv")
    if not rows:
        raise ValueError(f"{folder} has no study.csv: expected a marl.study folder")
    return [from_run(folder / "runs" / r["run"], at) for r in rows]


def from_run(folder: Path, at: int | None = None) -> dict:
    config = folder / "config.json"
    if not config.is_file():
        raise ValueError(f"{folder} is not a marl.train run folder (no config.json)")
    cfg = json.loads(config.read_text())
    evals, metrics = read_csv(folder / "eval.csv"), read_csv(folder / "metrics.csv")
    time_to = {level: first_at(evals, metrics, float(level)) for level in LEVELS}
    ev = folder / "evaluation.json"
    best = json.loads(ev.read_text())["best"] if ev.is_file() else {}
    preset = "" if cfg.get("preset", "default") == "default" else f" --preset {cfg['preset']}"
    n = "" if cfg.get("n_swimmers", 2) == 2 else f" --n-swimmers {cfg['n_swimmers']}"
    # A run stopped before its --total-steps was searched only as far as it trained.
    trained = int(metrics[-1]["frames"]) if metrics else 0
    return _row(f"marl.train {cfg['mode']}{preset}{n}", cfg["seed"], min(int(cfg["total_steps"]), trained), time_to,
                best.get("ratio_to_single"), best.get("lag"), folder, at, ratio_at(evals, at))


def from_peer(folder: Path, kind: str, at: int | None = None) -> dict:
    """A run folder of sb3_swimmers.py (`kind` "sb3") or benchmarl_swimmers.py ("benchmarl"),
    finished (result.json) or still going (metrics.csv so far)."""
    result = folder / "result.json"
    metrics = read_csv(folder / "metrics.csv") if (folder / "metrics.csv").is_file() else []
    scored = dict(at=at, at_ratio=ratio_at(metrics, at, "steps"))
    if kind == "sb3":
        method = "SB3 PPO (Table 1)"
    else:
        algo = json.loads(result.read_text())["algorithm"] if result.is_file() else next(
            (d.name.split("_")[0] for d in sorted(folder.glob("*_pair_*")) if d.is_dir()), "?")
        method = f"BenchMARL {algo.upper()}"
    if result.is_file():
        r = json.loads(result.read_text())
        if "time_to" not in r:
            raise ValueError(f"{result} has no time_to (written by an older runner): rerun it to resume and rescore")
        if kind == "sb3":
            return _row(method, r["settings"]["seed"], int(r["settings"]["total_steps"]), r["time_to"],
                        r["best"]["ratio_to_single"], r["best"].get("lag"), folder, **scored)
        return _row(method, r["seed"], int(r["frames"]), r["time_to"], r["ratio_to_single"], r.get("lag"), folder, **scored)
    if not metrics:
        raise ValueError(f"{folder} has neither result.json nor metrics.csv: expected a run folder of {method}")
    time_to = {level: first_at(metrics, metrics, float(level), "steps", "wall_s") for level in LEVELS}
    state = json.loads((folder / "state.json").read_text()) if (folder / "state.json").is_file() else {}
    return _row(f"{method} (running)", state.get("settings", {}).get("seed"), int(metrics[-1]["steps"]), time_to, None, None,
                folder, **scored)


def _fmt_hit(row: dict, level: str) -> str:
    steps, wall = row[f"steps_to_{level}"], row[f"wall_to_{level}_s"]
    if steps is None:
        return f"never within {row['budget_steps']:,} steps"
    return f"{steps:,} steps, {wall / 60:.1f} min" if wall is not None else f"{steps:,} steps"


def table(rows: list[dict], at: int | None = None) -> str:
    fmt = lambda v: "-" if v is None else f"{v:.3f}"
    head = "| method | seed | to 1.05 | to 1.2 | best.pt whole-episode ratio |"
    if at is not None:
        head += f" evaluation at <= {at:,} steps |"
    lines = [head, "|" + "---|" * head.count(" |")]
    for r in rows:
        line = f"| {r['method']} | {r['seed']} | {_fmt_hit(r, '1.05')} | {_fmt_hit(r, '1.2')} | {fmt(r['final_ratio'])} |"
        lines.append(line + (f" {fmt(r['ratio_at'])} |" if at is not None else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study", type=Path, action="append", default=[])
    ap.add_argument("--run", type=Path, nargs="+", default=[])
    ap.add_argument("--sb3", type=Path, nargs="+", default=[])
    ap.add_argument("--benchmarl", type=Path, nargs="+", default=[])
    ap.add_argument("--at", type=int, default=None, help="also each run's ratio at this many steps")
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args(argv)
    if not (args.study or args.run or args.sb3 or args.benchmarl):
        ap.error("give at least one of --study, --run, --sb3, --benchmarl")
    if args.at is not None and args.at < 1:
        ap.error(f"--at must be a number of steps >= 1, got {args.at}")
    at = args.at
    try:
        rows = [r for s in args.study for r in from_study(s, at)] + [from_run(r, at) for r in args.run]
        rows += [from_peer(f, "sb3", at) for f in args.sb3] + [from_peer(f, "benchmarl", at) for f in args.benchmarl]
    except (ValueError, OSError) as e:
        ap.error(str(e))
    print(table(rows, at))
    if args.csv is not None:
        write_csv(args.csv, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
