"""A comparison study in one command: training modes x swimmer counts x seeds, each cell's
seeds trained together as replicas (``marl.train --seeds``), the cells run as trials of Ray
Tune, summarized with the spread across seeds.

    python -m marl.study --modes centralized ctde ippo --seeds 0-4 [--n-swimmers 2 3]
        [--total-steps N] [--out DIR] [--address ADDR] [--cpus K] [--cpus-per-group C]
        [--group-size G] [any marl.train flag]

Each (mode, N) cell's seeds are split into groups of ``--group-size``; each group is one Tune
trial that runs ``python -m marl.train --seeds ...`` in its own process on
``--cpus-per-group`` CPUs and threads, then replays each seed's best.pt and last.pt from the
paper's start. By default a group has one CPU and thread (one process of K replicas per
core measured faster than one process on every core: docs/RESULTS.md, "Replicated
training"), each cell's seeds are shared out over as many groups as the study has CPUs (5
seeds on 2 CPUs: groups of 3 and 2, so that no core waits idle at the end), and the costliest
groups start first (more swimmers, then the decentralized modes, then larger groups).
ctde's chain runs (N >= 3) of one seed share their four pair candidates: a run not begun
takes the pairs of the study's run of its seed at another N (they depend on the seed, not on
N) where those are finished when its group starts (the costliest groups start first, so on
two CPUs the N = 4 runs train them and the N = 3 runs take them; groups that start side by
side each train their own). Trials run on a local Ray instance
with ``--cpus`` CPUs (default: the machine's), or on the cluster at ``--address`` (whose nodes
need this package installed at the same commit); Tune's dashboard and progress table show
them. A trial that fails or whose process dies is retried (``--retries``, Tune's
FailureConfig), resuming its runs from their last.pt. Run the same command again to resume a
study: finished runs are kept, the groups with a run left to finish run again and resume it.
(Tune's own ``Tuner.restore`` re-runs only the trials it did not finish, not a finished one
whose runs are to go on: a larger ``--total-steps``, a run repaired by hand.) The same
command with ``--report`` writes the tables and figures below from the runs finished so far
and trains nothing (while the study runs, or after it was stopped).

The study folder (``--out``, default ``studies/<timestamp>``):

- ``study.json``: the command, the grid and the training flags; ``tune/``: Tune's experiments;
- ``runs/<mode>-n<N>-s<seed>/``: each run folder as `marl.train` writes it (config.json and
  provenance.json give its full config and commit), plus ``evaluation.json``: the
  deterministic whole-episode replay from the paper's start (`marl.evaluate`) of best.pt
  (``best``) and of last.pt (``final``), and ``train.log`` (its group's marl.train output);
- ``study.csv``: a row per run: status, best and final ratio to a lone swimmer, best.pt's held
  gait (the last quarter's ratio, without the approach from gap 20), lag, gaps, the
  steps the replay lasted and whether it ended early (terminated), steps to the first
  4096-step evaluation with ratio >= 1.05 and >= 1.2 and the training wall time when it came,
  steps, wall time, commit;
- ``summary.csv`` / ``summary.md``: per (mode, N) the median and range across seeds (and the
  held gait's median), and a
  warning when the runs do not all come from one unmodified commit;
- ``ratio_n<N>.png``: each mode's evaluation ratio against environment steps, the median
  across seeds with the band from the lowest to the highest seed;
- ``ratio_by_n.png`` (with several swimmer counts): each mode's best ratio against N, the
  median and range across seeds, beside two prescribed chains of N-G strokes (N <= 8,
  ``prescribed.json``): the fastest over 400 steps at its own start, smallest gap 6
  (`marl.strokes.best_prescribed`), and the one that goes furthest from the paper's start
  over a replay of the study's length (`marl.strokes.best_prescribed_held`).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

from marl.cli import ArgumentParser
from marl.io import atomic_write_text, read_csv, save_figure, write_csv
from marl.train_config import parse_seeds

if TYPE_CHECKING:
    from marl.train_config import TrainConfig

# Light at import: a Ray worker imports this module to run `run_group`, at Ray's niceness 15,
# before it can restore the study's; torch and the training modules come in later.

ROOT = Path(__file__).resolve().parents[1]
OWN_FLAGS = ("--out", "--resume", "--mode", "--seed", "--seeds", "--n-swimmers", "--threads")
PROG = "python -m marl.study"


def parse_study_args(argv: list[str] | None):
    ap = ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, allow_abbrev=False)
    ap.add_argument("--modes", nargs="+", default=["centralized", "ctde"], help="training modes (default centralized ctde)")
    ap.add_argument("--seeds", nargs="+", default=["0-4"], help="seeds: 0-4, 0,2,7 (default 0-4)")
    ap.add_argument("--n-swimmers", nargs="+", type=int, default=[2], help="swimmer counts (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="study folder (default studies/<timestamp>)")
    ap.add_argument("--address", default=None, help="a running Ray cluster (default: a local instance)")
    ap.add_argument("--cpus", type=int, default=os.cpu_count(), help="CPUs of the local instance (default: the cores)")
    ap.add_argument("--cpus-per-group", type=int, default=1, help="CPUs and threads of each group of seeds (default 1)")
    ap.add_argument("--group-size", type=int, default=None,
                    help="seeds trained together as replicas (default: a cell's seeds shared out over --cpus groups)")
    ap.add_argument("--retries", type=int, default=1, help="retries of a failed group (default 1)")
    ap.add_argument("--final-eval-steps", type=int, default=16384, help="steps of the final replays (default a whole episode)")
    ap.add_argument("--report", action="store_true",
                    help="write study.csv, summary.md and the figures of the runs finished so far and exit, training nothing "
                         "(a study still running or stopped; the same arguments as the study's)")
    ap.add_argument("--markdown", action="store_true",
                    help="with --report: print the headline table (one row per N and mode, every seed; README's) instead of the summary")
    args, train_flags = ap.parse_known_args(argv)
    if args.markdown and not args.report:
        ap.error("--markdown prints the report's headline table: add --report")
    own = [f for f in train_flags if f.split("=")[0] in OWN_FLAGS]
    if own:
        ap.error(f"{own[0]} is set by the study (use --modes, --seeds, --n-swimmers, --out, --cpus-per-group)")
    try:
        args.seeds = parse_seeds(args.seeds)
        if args.group_size is None:
            args.group_size = math.ceil(len(args.seeds) / max(1, args.cpus // max(1, args.cpus_per_group)))
        if not (args.cpus >= 1 and 1 <= args.cpus_per_group <= 256 and args.group_size >= 1 and args.retries >= 0
                and 8 <= args.final_eval_steps <= 2**24):
            raise ValueError("--cpus and --cpus-per-group must be >= 1, --group-size >= 1, --retries >= 0, --final-eval-steps "
                             f"in [8, 16777216]; got {args.cpus}, {args.cpus_per_group}, {args.group_size}, {args.retries}, {args.final_eval_steps}")
    except ValueError as e:
        ap.error(str(e))
    from marl.train_config import parse_args, run_folder_name

    grid, groups = [], []
    for mode in args.modes:
        for n in args.n_swimmers:
            cell = []
            for seed in args.seeds:
                point = ["--mode", mode, "--n-swimmers", str(n), "--seed", str(seed)]
                cfg = parse_args([*train_flags, *point], prog=PROG).configs[0]  # every flag checked here, errors first
                grid.append((run_folder_name(cfg), cfg))
                cell.append(seed)
            for i in range(0, len(cell), args.group_size):
                groups.append({"mode": mode, "n_swimmers": n, "seeds": cell[i : i + args.group_size]})
    groups.sort(key=_cost, reverse=True)  # Tune starts its trials in this order
    return args, train_flags, grid, groups


def _cost(group: dict) -> tuple:
    """The order of a group's training cost: swimmers, then a decentralized mode (1.5 - 1.6x
    the centralized agent's time per step), then seeds."""
    from marl import algorithms

    return (group["n_swimmers"], algorithms.get(group["mode"]).decentralized, len(group["seeds"]))


def _die_with_parent():
    """Run in the child before exec: SIGTERM when the Ray worker that started it dies, so
    that a killed study leaves no training behind (marl.train saves and stops on SIGTERM)."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _restore_niceness() -> None:
    """Gives this worker (and so its runs) the study's niceness back: Ray runs its workers at
    15, which starves a study beside any other work. Where lowering it is not allowed (not
    root), the runs stay at 15."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, int(os.environ.get("MARL_STUDY_NICENESS", os.getpriority(os.PRIO_PROCESS, 0))))
    except (PermissionError, ValueError):
        pass


def _train(args: list[str], log: Path, threads: int, report=None) -> tuple[int, str]:
    """``python -m marl.train args`` on `threads` threads, its output streamed into `log`;
    calls ``report()`` every few seconds while it runs. Returns the exit status and its first
    error line (or its last line)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "RAYON_NUM_THREADS": str(threads),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"$ python -m marl.train {' '.join(args)}\n")
        f.flush()
        start = f.tell()
        proc = subprocess.Popen([sys.executable, "-m", "marl.train", *args, "--threads", str(threads)], cwd=ROOT, env=env, stdout=f,
                                stderr=subprocess.STDOUT, preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        while proc.poll() is None:
            time.sleep(5.0)
            if report is not None:
                report()
        code = proc.returncode
    with open(log, "rb") as f:
        f.seek(start)
        lines = [x for x in f.read()[-20000:].decode("utf-8", "replace").replace("\r", "\n").splitlines() if x.strip()]
    errors = [x for x in lines if x.startswith("error:") or ": error: " in x]
    return code, (errors[:1] or lines[-1:] or ["(no output)"])[0]


def _frames(run_dir: Path) -> int:
    """The steps of metrics.csv's last row (0 where there is none, or where it is damaged)."""
    try:
        metrics = read_csv(run_dir / "metrics.csv")
        return int(metrics[-1]["frames"]) if metrics else 0
    except DAMAGE:
        return 0


def _saved_frames(run_dir: Path) -> int:
    """The steps a run resumes from: its last.pt's (metrics.csv's last row where there is no
    last.pt yet, a chain run inside its curriculum). metrics.csv alone can run one update
    ahead of last.pt in a run killed (SIGKILL) between the two writes."""
    from marl.run_folder import load_checkpoint

    last = run_dir / "last.pt"
    return int(load_checkpoint(last)["frames"]) if last.is_file() else _frames(run_dir)


def train_commands(group: dict, cfgs: list, dirs: list[Path], train_flags: list[str], runs: Path) -> list[list[str]]:
    """The marl.train command lines that finish a group's runs: each run trains to its own
    config's total_steps (the cells of a study differ in it where a preset sets it: ctde's
    chain curriculum runs 1e6 PPO steps, the pair's defaults 6e6); the runs that stopped at
    one step (last.pt's) and budget resume together (a chain run stopped in its curriculum,
    before last.pt, too), the ones not begun start as replicas."""
    from marl.run_folder import resumable

    saved = [_saved_frames(d) for d in dirs]
    todo = [(c, d, f) for c, d, f in zip(cfgs, dirs, saved) if f < c.total_steps]
    by_stop: dict[tuple[int, int], list] = {}
    for c, d, f in todo:
        if resumable(c, d):
            by_stop.setdefault((f, c.total_steps), []).append(d)
    commands = [["--resume", *map(str, ds), "--total-steps", str(total)] for (_, total), ds in by_stop.items()]
    fresh = [c for c, d, _ in todo if not resumable(c, d)]
    if fresh:
        commands.append([*train_flags, "--mode", group["mode"], "--n-swimmers", str(group["n_swimmers"]),
                         "--seeds", ",".join(str(c.seed) for c in fresh), "--out", str(runs)])
    return commands


def adopt_sibling_pairs(cfgs: list, dirs: list[Path], runs: Path, log: Path | None = None) -> dict[Path, Path]:
    """The study's chain runs that have not begun take the finished pair candidates of its run
    of the same mode and seed at another swimmer count (`marl.curriculum.adopt_pairs`: the
    chain curriculum's pairs depend on the seed, not on N, so ctde at N = 3 and 4 would train
    the same four), where that run's pairs are finished already. Returns {run: the run whose
    pairs it took}; a line in `log` for each."""
    from marl import curriculum

    taken = {}
    for c, d in zip(cfgs, dirs):
        if not c.pair_candidates:
            continue
        siblings = sorted(p for p in runs.glob(f"{c.mode}-n*-s{c.seed}") if p.is_dir() and p.name != d.name)
        src = curriculum.adopt_pairs(c, d, siblings)
        if src is not None:
            taken[d] = src
            if log is not None:
                with open(log, "a") as f:
                    f.write(f"{d.name}: the pair candidates of {src.name}, trained already\n")
    return taken


def run_group(config: dict, folder: str, train_flags: list[str], eval_steps: int, threads: int) -> dict:
    """One group of a study (a Tune trial): trains its seeds as replicas, or resumes them from
    their last.pt, then replays each one's best.pt and last.pt from the paper's start. Raises
    on failure (Tune then retries)."""
    from marl.train_config import parse_args, run_folder_name

    _restore_niceness()
    group = config["group"]
    runs = Path(folder) / "runs"
    cfgs = [parse_args([*train_flags, "--mode", group["mode"], "--n-swimmers", str(group["n_swimmers"]), "--seed", str(s)], prog=PROG).configs[0]
            for s in group["seeds"]]
    dirs = [runs / run_folder_name(c) for c in cfgs]
    log = runs / f"{group['mode']}-n{group['n_swimmers']}-s{','.join(map(str, group['seeds']))}.log"

    def report():
        from ray import tune

        frames = [_frames(d) for d in dirs]
        ratios = [_latest_ratio(d) for d in dirs]
        tune.report({"frames": min(frames), "ratio_median": statistics.median(ratios) if ratios else 0.0, "done": 0})

    adopt_sibling_pairs(cfgs, dirs, runs, log)
    for cmd in train_commands(group, cfgs, dirs, train_flags, runs):
        code, last = _train(cmd, log, threads, report)
        if code != 0:
            raise RuntimeError(f"marl.train exited with status {code}: {last[:300]}")
    from marl.cli import use_threads

    use_threads(1)  # a one-system replay is fastest on one thread
    results = {}
    for d in dirs:
        results[d.name] = evaluate_run(d, eval_steps)["best"]["ratio_to_single"]
    from ray import tune

    tune.report({"frames": min(_frames(d) for d in dirs), "ratio_median": statistics.median(results.values()), "done": 1})
    return results


def _latest_ratio(run_dir: Path) -> float:
    evals = read_csv(run_dir / "eval.csv")
    return float(evals[-1]["det_ratio_to_single"]) if evals else 0.0


def evaluate_run(run_dir: Path, eval_steps: int) -> dict:
    """evaluation.json of a finished run: the deterministic replays of best.pt and last.pt
    from the paper's start, as ``python -m marl.evaluate RUN_DIR --deterministic`` (kept
    when it is there already)."""
    path = run_dir / "evaluation.json"
    if path.is_file():
        return json.loads(path.read_text())
    from marl.evaluate import rollout
    from marl.evaluate import summarize as summarize_replay
    from marl.policy import load_policy

    result = {}
    for name, ck in (("best", "best.pt"), ("final", "last.pt")):
        actor, cfg, config = load_policy(run_dir / ck)
        trace = rollout(actor, cfg.mode, config, eval_steps, deterministic=True)
        result[name] = {"run": str(run_dir), "checkpoint": ck, "mode": cfg.mode, "deterministic": True, **summarize_replay(trace, config)}
    atomic_write_text(path, json.dumps(result, indent=2) + "\n")
    return result


def time_to(evals: list[dict], metrics: list[dict], level: float, steps_key: str = "frames", wall_key: str = "time_s") -> dict | None:
    """The first evaluation with ratio >= `level`: its steps and the training wall time when the
    run had made them (from `metrics`; None there if it logged none after), or None if none
    got there. The keys default to marl.train's eval.csv / metrics.csv."""
    for e in evals:
        if float(e["det_ratio_to_single"]) >= level:
            steps = int(e[steps_key])
            return {"steps": steps, "wall_s": next((float(m[wall_key]) for m in metrics if int(m[steps_key]) >= steps), None)}
    return None


def _lag(v):
    if v is None:
        return "none"
    return ";".join("none" if x is None else str(x) for x in v) if isinstance(v, list) else v


ROW_KEYS = ("run", "mode", "n_swimmers", "seed", "status", "error", "best_ratio", "best_held", "best_lag", "best_gap_min", "best_gap_max",
            "best_switch_step", "best_steps", "best_terminated", "final_ratio", "final_lag", "final_steps", "final_terminated",
            "first_1.05", "first_1.2", "wall_to_1.05_s", "wall_to_1.2_s", "frames", "wall_time_s", "commit", "dirty")
"""study.csv's columns (`run_row`'s keys, in order)."""

DAMAGE = (ValueError, KeyError, TypeError, IndexError, AttributeError, OSError, UnicodeDecodeError)
"""What reading a damaged file of a run folder raises (bad JSON, a missing key, a wrong type)."""


def run_row(name: str, cfg: TrainConfig, run_dir: Path, status: str, error: str = "") -> dict:
    """The study.csv row of one run, from what its folder holds; a run whose evaluation.json,
    provenance.json, eval.csv or metrics.csv is damaged is a row of status "damaged" whose
    error names the file, and the report goes on."""
    try:
        return _run_row(name, cfg, run_dir, status, error)
    except DAMAGE as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        row = dict.fromkeys(ROW_KEYS)
        row.update(run=name, mode=cfg.mode, n_swimmers=cfg.n_swimmers, seed=cfg.seed, status="damaged",
                   error=f"{run_dir}: a damaged file ({type(e).__name__}: {first}): remove it to train or evaluate the run again")
        return row


def _run_row(name: str, cfg: TrainConfig, run_dir: Path, status: str, error: str = "") -> dict:
    ev = json.loads((run_dir / "evaluation.json").read_text()) if (run_dir / "evaluation.json").is_file() else {}
    evals, metrics = read_csv(run_dir / "eval.csv"), read_csv(run_dir / "metrics.csv")
    prov = json.loads((run_dir / "provenance.json").read_text())["stretches"] if (run_dir / "provenance.json").is_file() else []
    best, final = ev.get("best", {}), ev.get("final", {})
    firsts = {lv: time_to(evals, metrics, float(lv)) for lv in ("1.05", "1.2")}
    return {
        "run": name, "mode": cfg.mode, "n_swimmers": cfg.n_swimmers, "seed": cfg.seed, "status": status, "error": error,
        "best_ratio": best.get("ratio_to_single"),
        # The gait held after the approach (the last quarter's ratio; absent in older replays).
        "best_held": best.get("ratio_last_quarter"), "best_lag": _lag(best.get("lag")) if best else None, "best_gap_min": best.get("gap_min"),
        "best_gap_max": best.get("gap_max"), "best_switch_step": best.get("switch_step"),
        # A replay that ended early (a collision, a gap at the bounds): its ratio is over these steps.
        "best_steps": best.get("steps"), "best_terminated": best.get("terminated"),
        "final_ratio": final.get("ratio_to_single"), "final_lag": _lag(final.get("lag")) if final else None,
        "final_steps": final.get("steps"), "final_terminated": final.get("terminated"),
        **{f"first_{lv}": (hit or {}).get("steps") for lv, hit in firsts.items()},
        **{f"wall_to_{lv}_s": (hit or {}).get("wall_s") for lv, hit in firsts.items()},
        "frames": int(metrics[-1]["frames"]) if metrics else 0, "wall_time_s": float(metrics[-1]["time_s"]) if metrics else None,
        "commit": ";".join(dict.fromkeys(p["commit"] for p in prov)), "dirty": any(bool(p["dirty"]) for p in prov),
    }


def summarize(rows: list[dict]) -> list[dict]:
    """Per (mode, N): runs, finished, and over the finished runs the median / min / max of the
    best ratio, seeds >= 1.2, the median of the gait held after the approach, lags, replays
    that ended early."""
    out = []
    for key in dict.fromkeys((r["mode"], r["n_swimmers"]) for r in rows):
        group = [r for r in rows if (r["mode"], r["n_swimmers"]) == key]
        done = [r for r in group if r["status"] == "done"]
        ratios = [r["best_ratio"] for r in done if r["best_ratio"] is not None]
        held = [r["best_held"] for r in done if r.get("best_held") is not None]
        firsts = [r["first_1.05"] for r in done if r["first_1.05"] is not None]
        out.append({
            "mode": key[0], "n_swimmers": key[1], "runs": len(group), "done": sum(r["status"] == "done" for r in group),
            "ratio_median": statistics.median(ratios) if ratios else None, "ratio_min": min(ratios, default=None),
            "ratio_max": max(ratios, default=None), "seeds_at_1.2": sum(x >= 1.2 for x in ratios),
            "held_median": statistics.median(held) if held else None,
            "ended_early": sum(bool(r["best_terminated"]) for r in done if r["best_terminated"] is not None),
            "lags": " ".join(f"{lag}:{n}" for lag, n in sorted(Counter(str(r["best_lag"]) for r in done).items())),
            "first_1.05_median": statistics.median(firsts) if firsts else None,
        })
    return out


def provenance_note(rows: list[dict]) -> str:
    commits = sorted({c for r in rows for c in str(r["commit"] or "").split(";") if c})
    dirty = [r["run"] for r in rows if r["dirty"]]
    if len(commits) > 1 or dirty:
        return (f"WARNING: the runs mix code versions: commits {commits}"
                + (f"; modified checkouts in {dirty}" if dirty else "") + ".")
    return f"All runs from commit {commits[0] if commits else 'unknown'}, unmodified."


def fmt(v) -> str:
    """A table cell: ratios to 3 decimals (no -0.000), counts and steps as they are, '-' for none."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) >= 100 else f"{v + 0.0:.3f}".replace("-0.000", "0.000")
    return str(v)


def write_summary(folder: Path, rows: list[dict]) -> None:
    summary = summarize(rows)
    write_csv(folder / "summary.csv", summary)
    keys = list(summary[0]) if summary else []
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(s[k]) for k in keys) + " |" for s in summary]
    atomic_write_text(folder / "summary.md", "\n".join(lines) + "\n\n" + provenance_note(rows) + "\n")


def headline_markdown(rows: list[dict]) -> str:
    """The headline table of a study (README's): one row per (N, mode) of its finished runs,
    N first: every seed's ratio (with the step a replay ended at, where it ended early), the
    median, the lags, the median of the gait held after the approach, and the commit(s) the
    runs were trained at."""
    lines = ["| N | mode | ratio, seed by seed | median | lag | held (median) | commit |", "|---|---|---|---|---|---|---|"]
    cells = sorted(dict.fromkeys((r["n_swimmers"], r["mode"]) for r in rows), key=lambda k: (int(k[0]), str(k[1])))
    for n, mode in cells:
        done = sorted((r for r in rows if (r["n_swimmers"], r["mode"]) == (n, mode) and r["status"] == "done"), key=lambda r: int(r["seed"]))
        if not done:
            continue
        ratios = [r["best_ratio"] for r in done if r["best_ratio"] is not None]
        held = [r["best_held"] for r in done if r.get("best_held") is not None]
        seeds = " / ".join(fmt(r["best_ratio"]) + (f" (ends at {r['best_steps']})" if r.get("best_terminated") else "") for r in done)
        lags = ", ".join(f"{lag} ({k})" if len(set(str(r["best_lag"]) for r in done)) > 1 else str(lag)
                         for lag, k in sorted(Counter(str(r["best_lag"]) for r in done).items()))
        commits = ", ".join(dict.fromkeys(c[:7] for r in done for c in str(r["commit"]).split(";") if c))
        lines.append(f"| {n} | {mode} | {seeds} | {fmt(statistics.median(ratios)) if ratios else '-'} | {lags} | "
                     f"{fmt(statistics.median(held)) if held else '-'} | {commits} |")
    return "\n".join(lines) + "\n"


def plot_bands(folder: Path, names: list[tuple[str, TrainConfig]]) -> list[Path]:
    """ratio_n<N>.png per swimmer count: each mode's evaluation ratio over steps, the median
    across seeds and the band from the lowest to the highest (markers where there are few
    evaluations)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    paths = []
    for n in sorted({cfg.n_swimmers for _, cfg in names}):
        by_mode = {}
        for mode in dict.fromkeys(cfg.mode for _, cfg in names if cfg.n_swimmers == n):
            curves = []
            for name, cfg in names:
                if (cfg.mode, cfg.n_swimmers) == (mode, n):
                    try:
                        ev = read_csv(folder / "runs" / name / "eval.csv")
                        curve = {int(e["frames"]): float(e["det_ratio_to_single"]) for e in ev}
                    except DAMAGE:
                        curve = {}  # a damaged eval.csv: the run's row says so, its curve is left out
                    if curve:
                        curves.append(curve)
            frames = sorted(set.intersection(*(set(c) for c in curves))) if curves else []
            if frames:
                by_mode[mode] = (curves, frames)
        if not by_mode:
            continue  # no run of this N has evaluated yet (a study in progress)
        fig, ax = plt.subplots(figsize=(7, 4))
        for mode, (curves, frames) in by_mode.items():
            y = np.array([[c[f] for f in frames] for c in curves])
            x = np.array(frames, float)
            (line,) = ax.plot(x, np.median(y, 0), marker="o" if len(x) < 20 else None, label=f"{mode} ({len(curves)} seeds)")
            ax.fill_between(x, y.min(0), y.max(0), color=line.get_color(), alpha=0.2, linewidth=0)
        ax.axhline(1.0, color="grey", linewidth=0.8, linestyle=":")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("ratio to a lone swimmer (deterministic evaluation)")
        ax.set_title(f"N = {n}: median across seeds, band lowest to highest")
        ax.legend(loc="lower right")
        paths.append(save_figure(fig, folder / f"ratio_n{n}.png"))
    return paths


def prescribed_best(folder: Path, counts: list[int], steps: int = 16384) -> dict[int, dict]:
    """The prescribed chains of each swimmer count <= 8 beside which the study's replays are
    plotted, kept in the study folder (prescribed.json): the fastest over 400 steps at its own
    start, smallest gap 6 (`marl.strokes.best_prescribed`: ``lags``, ``ratio``), and the one
    that goes furthest from the paper's start in a replay of `steps` steps
    (`marl.strokes.best_prescribed_held`: ``from_start``, scored as the study's replays are)."""
    path = folder / "prescribed.json"
    known = {int(k): v for k, v in json.loads(path.read_text()).items()} if path.is_file() else {}
    from marl.evaluate import PAPER_GAP
    from marl.strokes import best_prescribed, best_prescribed_held

    for n in counts:
        if n > 8:
            continue
        if n not in known:
            lags, ratio = best_prescribed(n)
            known[n] = {"lags": list(lags), "ratio": ratio}
        if known[n].get("from_start", {}).get("of_steps") != steps:
            h = best_prescribed_held(n, PAPER_GAP, steps)
            known[n]["from_start"] = {"lags": list(h["lags"]), "ratio": h["ratio"], "steps": h["steps"], "ended": h["ended"], "of_steps": steps}
    atomic_write_text(path, json.dumps({str(k): v for k, v in sorted(known.items())}, indent=2) + "\n")
    return known


def plot_by_n(folder: Path, rows: list[dict], steps: int = 16384) -> Path | None:
    """ratio_by_n.png: each mode's best ratio against N (median, range across seeds) beside the
    prescribed chains of each N (`prescribed_best`: the 400-step figure, and the one that goes
    furthest from the paper's start in a replay of `steps`)."""
    rows = [r for r in rows if r["status"] == "done"]
    counts = sorted({r["n_swimmers"] for r in rows})
    if len(counts) < 2:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for mode in dict.fromkeys(r["mode"] for r in rows):
        xs, med, lo, hi = [], [], [], []
        for n in counts:
            ratios = [r["best_ratio"] for r in rows if (r["mode"], r["n_swimmers"]) == (mode, n) and r["best_ratio"] is not None]
            if ratios:
                xs.append(n)
                med.append(statistics.median(ratios))
                lo.append(statistics.median(ratios) - min(ratios))
                hi.append(max(ratios) - statistics.median(ratios))
        ax.errorbar(xs, med, yerr=[lo, hi], marker="o", capsize=3, label=mode)
    best = prescribed_best(folder, counts, steps)
    pts = [(n, best[n]["ratio"]) for n in counts if n in best]
    if pts:
        ax.plot(*zip(*pts), "k--", marker="s", label="best prescribed chain (400 steps, smallest gap 6)")
        ax.plot(*zip(*[(n, best[n]["from_start"]["ratio"]) for n in counts if n in best]), color="grey", linestyle=":", marker="s",
                markerfacecolor="none", label="prescribed, from the paper's start")
    ax.axhline(1.0, color="grey", linewidth=0.8, linestyle=":")
    ax.set_xticks(counts)
    ax.set_xlabel("swimmers N")
    ax.set_ylabel("ratio to a lone swimmer\n(best.pt, whole episode from the paper's start)")
    ax.set_title("median across seeds, bars lowest to highest")
    ax.legend()
    return save_figure(fig, folder / "ratio_by_n.png")


def _check_existing(run_dir: Path, cfg: TrainConfig) -> None:
    """A run folder of an earlier invocation must hold the same settings (total_steps and the
    other resumable ones may differ)."""
    import dataclasses

    from marl.run_folder import read_config
    from marl.train_config import changed_settings

    if not (run_dir / "config.json").is_file():
        return
    bad = changed_settings(dataclasses.asdict(read_config(run_dir)), dataclasses.asdict(cfg), ("here", "asked"))
    if bad:
        raise ValueError(f"{run_dir} holds a run with other settings ({', '.join(bad)}); use another --out")


def main(argv: list[str] | None = None) -> int:
    args, train_flags, grid, groups = parse_study_args(argv)
    folder = (args.out or Path("studies") / time.strftime("%Y%m%d-%H%M%S")).resolve()
    for name, cfg in grid:
        try:
            _check_existing(folder / "runs" / name, cfg)
        except ValueError as e:
            print(f"{PROG}: error: {e}", file=sys.stderr)
            return 2
    complete = lambda name, cfg: (folder / "runs" / name / "evaluation.json").is_file() and _frames(folder / "runs" / name) >= cfg.total_steps
    if args.report:
        if not (folder / "runs").is_dir():
            print(f"{PROG}: error: {folder} holds no study (no runs folder) to report on", file=sys.stderr)
            return 2
        rows = [run_row(name, cfg, folder / "runs" / name, "done" if complete(name, cfg) else "not finished") for name, cfg in grid]
        report(folder, grid, rows, args.final_eval_steps, quiet=args.markdown)
        if args.markdown:
            print(headline_markdown(rows), end="")
        return 0
    import ray
    from ray import tune

    folder.mkdir(parents=True, exist_ok=True)
    study = {"argv": sys.argv[1:] if argv is None else [str(a) for a in argv], "modes": args.modes, "n_swimmers": args.n_swimmers,
             "seeds": args.seeds, "groups": groups, "train_flags": train_flags}
    atomic_write_text(folder / "study.json", json.dumps(study, indent=2) + "\n")
    print(f"study folder: {folder} ({len(grid)} runs in {len(groups)} groups of seeds)", file=sys.stderr)
    # SIGTERM (kill, a scheduler; background jobs of a script ignore SIGINT) stops the study
    # as Ctrl-C does: the runs stop after their last complete update, resumable.
    previous = signal.signal(signal.SIGTERM, _stop)
    # The runs get the study's niceness back (see _restore_niceness).
    runtime_env = {"env_vars": {"MARL_STUDY_NICENESS": str(os.getpriority(os.PRIO_PROCESS, 0))}}
    if args.address:
        ray.init(address=args.address, log_to_driver=False, runtime_env=runtime_env)
    else:
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False, runtime_env=runtime_env)
    trainable = tune.with_resources(
        tune.with_parameters(run_group, folder=str(folder), train_flags=train_flags,
                             eval_steps=args.final_eval_steps, threads=args.cpus_per_group),
        {"cpu": args.cpus_per_group},
    )
    done = {(cfg.mode, cfg.n_swimmers, cfg.seed) for name, cfg in grid if complete(name, cfg)}
    todo = [g for g in groups if any((g["mode"], g["n_swimmers"], s) not in done for s in g["seeds"])]
    print(f"{len(done)} runs already done, {len(grid) - len(done)} to run in {len(todo)} groups", file=sys.stderr)
    results = []
    try:
        if todo:
            tuner = tune.Tuner(
                trainable,
                param_space={"group": tune.grid_search(todo)},
                run_config=tune.RunConfig(name=f"tune-{time.strftime('%Y%m%d-%H%M%S')}", storage_path=str(folder / "tune"), verbose=1,
                                          failure_config=tune.FailureConfig(max_failures=args.retries)),
            )
            results = list(tuner.fit())
    except KeyboardInterrupt:
        print(f"\nstopped: run the same command again to resume the study in {folder}", file=sys.stderr)
        return 130
    finally:
        ray.shutdown()
        signal.signal(signal.SIGTERM, previous)
    failed = {}
    for res in results:
        if res.error is not None:
            msg = str(getattr(res.error, "cause", None) or res.error).strip().splitlines()
            for seed in res.config["group"]["seeds"]:
                failed[(res.config["group"]["mode"], res.config["group"]["n_swimmers"], seed)] = (msg[-1] if msg else "failed")[:300]
    rows = []
    for name, cfg in grid:
        run_dir = folder / "runs" / name
        # A run is done when it is trained and evaluated, whatever became of its group.
        done = complete(name, cfg)
        error = "" if done else failed.get((cfg.mode, cfg.n_swimmers, cfg.seed), "not finished")
        rows.append(run_row(name, cfg, run_dir, "done" if done else "failed", error))
        r = rows[-1]
        print(f"{r['status']:6} {name}: ratio {fmt(r['best_ratio'])}, lag {r['best_lag']}" + (f" ({r['error']})" if r["error"] else ""),
              file=sys.stderr)
    report(folder, grid, rows, args.final_eval_steps)
    return 0 if all(r["status"] == "done" for r in rows) else 1


def report(folder: Path, grid: list, rows: list[dict], eval_steps: int, quiet: bool = False) -> None:
    """study.csv (every run's row), summary.md / summary.csv (the finished runs of each cell),
    the band plots and ratio_by_n.png; prints the summary (unless `quiet`)."""
    write_csv(folder / "study.csv", rows)
    write_summary(folder, rows)
    plot_bands(folder, grid)
    plot_by_n(folder, rows, eval_steps)
    if not quiet:
        print((folder / "summary.md").read_text())


def _stop(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


if __name__ == "__main__":
    raise SystemExit(main())
