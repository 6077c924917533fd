"""A comparison study in one command: training modes x swimmer counts x seeds, run in parallel
on Ray, summarized with the spread across seeds.

    python -m marl.study --modes centralized ctde ippo --seeds 0-4 [--n-swimmers 2 3]
        [--total-steps N] [--out DIR] [--address ADDR] [--cpus K] [any marl.train flag]

Each (mode, N, seed) is one ``python -m marl.train`` run in its own process, one CPU and one
thread each, as a Ray task: by default on a local Ray instance with as many runs at once as
this machine has cores (``--cpus``), or on the running cluster at ``--address`` (whose nodes
need this package installed at the same commit). A run that fails or whose process dies is
retried once (``--retries``), resuming from its last.pt; what still fails is reported. Run the
same command again to resume a study: finished runs are kept, interrupted ones resume.

The study folder (``--out``, default ``studies/<timestamp>``):

- ``study.json``: the command, the grid and the training flags;
- ``runs/<mode>-n<N>-s<seed>/``: each run folder as `marl.train` writes it (config.json and
  provenance.json give its full config and commit), plus ``evaluation.json``: the
  deterministic whole-episode replay from the paper's start (`marl.evaluate`) of best.pt
  (``best``) and of last.pt (``final``), and ``train.log`` (marl.train's output, as it runs);
- ``study.csv``: a row per run: status, best and final ratio to a lone swimmer, lag, gaps, the
  steps the replay lasted and whether it ended early (terminated),
  steps to the first 4096-step evaluation with ratio >= 1.05 and >= 1.2 and the training wall
  time when it came, steps, wall time, commit;
- ``summary.csv`` / ``summary.md``: per (mode, N) the median and range across seeds, and a
  warning when the runs do not all come from one unmodified commit;
- ``ratio_n<N>.png``: each mode's evaluation ratio against environment steps, the median
  across seeds with the band from the lowest to the highest seed.
"""

from __future__ import annotations

import argparse
import ctypes
import io
import json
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
from marl.io import atomic_write_bytes, atomic_write_text, read_csv, write_csv

if TYPE_CHECKING:
    from marl.train_config import TrainConfig

# Light at import: a Ray worker imports this module to run `run_one`, at Ray's niceness 15,
# before `run_one` can restore the study's; torch and the training modules come in later.

ROOT = Path(__file__).resolve().parents[1]
OWN_FLAGS = ("--out", "--resume", "--mode", "--seed", "--n-swimmers")


def parse_seeds(tokens: list[str]) -> list[int]:
    """Seeds from ``0-4``, ``0,2,7`` or several such tokens, in order, without repeats."""
    seeds: list[int] = []
    for tok in tokens:
        for part in tok.split(","):
            try:
                lo, _, hi = part.partition("-")
                rng = range(int(lo), int(hi) + 1) if hi else [int(lo)]
            except ValueError:
                raise ValueError(f"--seeds expects integers or ranges like 0-4, got {part!r}") from None
            if hi and int(hi) < int(lo):
                raise ValueError(f"--seeds range {part!r} is empty")
            seeds += [s for s in rng if s not in seeds]
    return seeds


def parse_study_args(argv: list[str] | None):
    ap = ArgumentParser(prog="python -m marl.study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                        allow_abbrev=False)
    ap.add_argument("--modes", nargs="+", default=["centralized", "ctde"], help="training modes (default centralized ctde)")
    ap.add_argument("--seeds", nargs="+", default=["0-4"], help="seeds: 0-4, 0,2,7 (default 0-4)")
    ap.add_argument("--n-swimmers", nargs="+", type=int, default=[2], help="swimmer counts (default 2)")
    ap.add_argument("--out", type=Path, default=None, help="study folder (default studies/<timestamp>)")
    ap.add_argument("--address", default=None, help="a running Ray cluster (default: a local instance)")
    ap.add_argument("--cpus", type=int, default=os.cpu_count(), help="runs at once on the local instance (default: the cores)")
    ap.add_argument("--retries", type=int, default=1, help="retries of a failed run (default 1)")
    ap.add_argument("--final-eval-steps", type=int, default=16384, help="steps of the final replays (default a whole episode)")
    args, train_flags = ap.parse_known_args(argv)
    own = [f for f in train_flags if f.split("=")[0] in OWN_FLAGS]
    if own:
        ap.error(f"{own[0]} is set by the study (use --modes, --seeds, --n-swimmers, --out)")
    try:
        args.seeds = parse_seeds(args.seeds)
        if args.cpus < 1 or args.retries < 0 or args.final_eval_steps < 8:
            raise ValueError(f"--cpus must be >= 1, --retries >= 0, --final-eval-steps >= 8; got {args.cpus}, {args.retries}, {args.final_eval_steps}")
    except ValueError as e:
        ap.error(str(e))
    grid = []
    for mode in args.modes:
        for n in args.n_swimmers:
            for seed in args.seeds:
                point = ["--mode", mode, "--n-swimmers", str(n), "--seed", str(seed)]
                from marl.train_config import parse_args

                cfg = parse_args([*train_flags, *point]).configs[0]  # every flag checked here, errors first
                grid.append((f"{mode}-n{n}-s{seed}", cfg, [*train_flags, *point]))
    return args, train_flags, grid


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


def _train(args: list[str], log: Path) -> tuple[int, str]:
    """``python -m marl.train args`` with one thread, its output streamed into `log` (the
    progress bar shows how far a run is); returns the exit status and its first error line (or its
    last line)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RAYON_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    with open(log, "a") as f:
        f.write(f"$ python -m marl.train {' '.join(args)}\n")
        f.flush()
        start = f.tell()
        code = subprocess.run([sys.executable, "-m", "marl.train", *args], cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT,
                              preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None).returncode
    with open(log, "rb") as f:
        f.seek(start)
        lines = [x for x in f.read()[-20000:].decode("utf-8", "replace").replace("\r", "\n").splitlines() if x.strip()]
    errors = [x for x in lines if x.startswith("error:") or ": error: " in x]
    return code, (errors[:1] or lines[-1:] or ["(no output)"])[0]


def run_one(run_dir: str, train_flags: list[str], total_steps: int, eval_steps: int) -> dict:
    """One run of the study (in a Ray worker): trains, or resumes from last.pt, then replays
    best.pt and last.pt from the paper's start. Raises on failure (Ray then retries)."""
    _restore_niceness()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = run_dir / "train.log"
    if (run_dir / "last.pt").exists():
        cmd = ["--resume", str(run_dir), "--total-steps", str(total_steps)]
    else:
        cmd = [*train_flags, "--out", str(run_dir)]
    code, last = _train(cmd, log)
    if code != 0:
        raise RuntimeError(f"marl.train exited with status {code}: {last[:300]}")
    from marl.cli import use_threads

    use_threads(1)
    from marl.evaluate import rollout
    from marl.evaluate import summarize as summarize_replay
    from marl.policy import load_policy

    result = {}
    for name, ck in (("best", "best.pt"), ("final", "last.pt")):
        # As `python -m marl.evaluate RUN_DIR --deterministic --checkpoint CK` (in this worker).
        actor, cfg, config = load_policy(run_dir / ck)
        trace = rollout(actor, cfg.mode, config, eval_steps, deterministic=True)
        result[name] = {"run": str(run_dir), "checkpoint": ck, "mode": cfg.mode, "deterministic": True, **summarize_replay(trace, config)}
    atomic_write_text(run_dir / "evaluation.json", json.dumps(result, indent=2) + "\n")
    return result


def time_to(evals: list[dict], metrics: list[dict], level: float, steps_key: str = "frames",
            wall_key: str = "time_s") -> dict | None:
    """The first evaluation with ratio >= `level`: its steps and the training wall time when the
    run had made them (from `metrics`; None there if it logged none after), or None if none
    got there. The keys default to marl.train's eval.csv / metrics.csv."""
    for e in evals:
        if float(e["det_ratio_to_single"]) >= level:
            steps = int(e[steps_key])
            return {"steps": steps, "wall_s": next((float(m[wall_key]) for m in metrics if int(m[steps_key]) >= steps), None)}
    return None


def _lag(v):
    return ";".join(map(str, v)) if isinstance(v, list) else v


def run_row(name: str, cfg: TrainConfig, run_dir: Path, status: str, error: str = "") -> dict:
    """The study.csv row of one run, from what its folder holds."""
    ev = json.loads((run_dir / "evaluation.json").read_text()) if (run_dir / "evaluation.json").is_file() else {}
    evals, metrics = read_csv(run_dir / "eval.csv"), read_csv(run_dir / "metrics.csv")
    prov = json.loads((run_dir / "provenance.json").read_text())["stretches"] if (run_dir / "provenance.json").is_file() else []
    best, final = ev.get("best", {}), ev.get("final", {})
    firsts = {lv: time_to(evals, metrics, float(lv)) for lv in ("1.05", "1.2")}
    return {
        "run": name, "mode": cfg.mode, "n_swimmers": cfg.n_swimmers, "seed": cfg.seed, "status": status, "error": error,
        "best_ratio": best.get("ratio_to_single"), "best_lag": _lag(best.get("lag")), "best_gap_min": best.get("gap_min"),
        "best_gap_max": best.get("gap_max"), "best_switch_step": best.get("switch_step"),
        # A replay that ended early (a collision, a gap at the bounds): its ratio is over these steps.
        "best_steps": best.get("steps"), "best_terminated": best.get("terminated"),
        "final_ratio": final.get("ratio_to_single"), "final_lag": _lag(final.get("lag")),
        "final_steps": final.get("steps"), "final_terminated": final.get("terminated"),
        **{f"first_{lv}": (hit or {}).get("steps") for lv, hit in firsts.items()},
        **{f"wall_to_{lv}_s": (hit or {}).get("wall_s") for lv, hit in firsts.items()},
        "frames": int(metrics[-1]["frames"]) if metrics else 0, "wall_time_s": float(metrics[-1]["time_s"]) if metrics else None,
        "commit": ";".join(dict.fromkeys(p["commit"] for p in prov)), "dirty": any(bool(p["dirty"]) for p in prov),
    }


def summarize(rows: list[dict]) -> list[dict]:
    """Per (mode, N): runs, finished, median / min / max of the best ratio, seeds >= 1.2, lags."""
    out = []
    for key in dict.fromkeys((r["mode"], r["n_swimmers"]) for r in rows):
        group = [r for r in rows if (r["mode"], r["n_swimmers"]) == key]
        ratios = [r["best_ratio"] for r in group if r["best_ratio"] is not None]
        firsts = [r["first_1.05"] for r in group if r["first_1.05"] is not None]
        out.append({
            "mode": key[0], "n_swimmers": key[1], "runs": len(group), "done": sum(r["status"] == "done" for r in group),
            "ratio_median": statistics.median(ratios) if ratios else None, "ratio_min": min(ratios, default=None),
            "ratio_max": max(ratios, default=None), "seeds_at_1.2": sum(x >= 1.2 for x in ratios),
            "lags": " ".join(f"{lag}:{n}" for lag, n in sorted(Counter(r["best_lag"] for r in group).items(), key=str)),
            "first_1.05_median": statistics.median(firsts) if firsts else None,
        })
    return out


def provenance_note(rows: list[dict]) -> str:
    commits = sorted({c for r in rows for c in str(r["commit"]).split(";") if c})
    dirty = [r["run"] for r in rows if r["dirty"]]
    if len(commits) > 1 or dirty:
        return (f"WARNING: the runs mix code versions: commits {commits}"
                + (f"; modified checkouts in {dirty}" if dirty else "") + ".")
    return f"All runs from commit {commits[0] if commits else 'unknown'}, unmodified."


def write_summary(folder: Path, rows: list[dict]) -> None:
    summary = summarize(rows)
    write_csv(folder / "summary.csv", summary)
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) and v < 100 else ("-" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v))
    keys = list(summary[0]) if summary else []
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(s[k]) for k in keys) + " |" for s in summary]
    atomic_write_text(folder / "summary.md", "\n".join(lines) + "\n\n" + provenance_note(rows) + "\n")


def plot_bands(folder: Path, names: list[tuple[str, TrainConfig]]) -> list[Path]:
    """ratio_n<N>.png per swimmer count: each mode's evaluation ratio over steps, the median
    across seeds and the band from the lowest to the highest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    paths = []
    for n in sorted({cfg.n_swimmers for _, cfg in names}):
        fig, ax = plt.subplots(figsize=(7, 4))
        for mode in dict.fromkeys(cfg.mode for _, cfg in names if cfg.n_swimmers == n):
            curves = []
            for name, cfg in names:
                if (cfg.mode, cfg.n_swimmers) == (mode, n):
                    ev = read_csv(folder / "runs" / name / "eval.csv")
                    if ev:
                        curves.append({int(e["frames"]): float(e["det_ratio_to_single"]) for e in ev})
            frames = sorted(set.intersection(*(set(c) for c in curves))) if curves else []
            if not frames:
                continue
            y = np.array([[c[f] for f in frames] for c in curves])
            x = np.array(frames, float)
            (line,) = ax.plot(x, np.median(y, 0), label=f"{mode} ({len(curves)} seeds)")
            ax.fill_between(x, y.min(0), y.max(0), color=line.get_color(), alpha=0.2, linewidth=0)
        ax.axhline(1.0, color="grey", linewidth=0.8, linestyle=":")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("ratio to a lone swimmer (deterministic evaluation)")
        ax.set_title(f"N = {n}: median across seeds, band lowest to highest")
        ax.legend(loc="lower right")
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths.append(folder / f"ratio_n{n}.png")
        atomic_write_bytes(paths[-1], buf.getvalue())
    return paths


def _check_existing(run_dir: Path, cfg: TrainConfig) -> None:
    """A run folder of an earlier invocation must hold the same settings (total_steps and the
    other resumable ones may differ)."""
    import dataclasses

    from marl.train_config import RESUMABLE, config_from_dict

    path = run_dir / "config.json"
    if not path.is_file():
        return
    # Read as marl.train reads it (fields added since the run get their old values).
    saved = dataclasses.asdict(config_from_dict(json.loads(path.read_text())))
    wanted = dataclasses.asdict(cfg)
    bad = sorted(k for k in wanted if k not in RESUMABLE and saved.get(k) != wanted[k])
    if bad:
        raise ValueError(f"{run_dir} holds a run with other settings ({', '.join(f'{k}: {saved.get(k)!r} here, {wanted[k]!r} asked' for k in bad)}); use another --out")


def main(argv: list[str] | None = None) -> int:
    import ray

    args, train_flags, grid = parse_study_args(argv)
    folder = args.out or Path("studies") / time.strftime("%Y%m%d-%H%M%S")
    for name, cfg, _ in grid:
        try:
            _check_existing(folder / "runs" / name, cfg)
        except ValueError as e:
            print(f"python -m marl.study: error: {e}", file=sys.stderr)
            return 2
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "study.json", json.dumps({"argv": sys.argv[1:] if argv is None else argv, "modes": args.modes,
                                                        "n_swimmers": args.n_swimmers, "seeds": args.seeds, "train_flags": train_flags}, indent=2) + "\n")
    print(f"study folder: {folder} ({len(grid)} runs)", file=sys.stderr)
    # SIGTERM (kill, a scheduler; background jobs of a script ignore SIGINT) stops the study
    # as Ctrl-C does: the runs stop after their last complete update, resumable.
    previous = signal.signal(signal.SIGTERM, _stop)
    # The runs get the study's niceness back (see _die_with_parent).
    runtime_env = {"env_vars": {"MARL_STUDY_NICENESS": str(os.getpriority(os.PRIO_PROCESS, 0))}}
    if args.address:
        ray.init(address=args.address, log_to_driver=False, runtime_env=runtime_env)
    else:
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False, runtime_env=runtime_env)
    task = ray.remote(num_cpus=1, max_retries=args.retries, retry_exceptions=True)(run_one)
    rows: dict[str, dict] = {}
    pending = {}
    try:
        for name, cfg, flags in grid:
            run_dir = folder / "runs" / name
            if (run_dir / "evaluation.json").is_file() and _complete(run_dir, cfg):
                rows[name] = run_row(name, cfg, run_dir, "done")
                continue
            pending[task.remote(str(run_dir), flags, cfg.total_steps, args.final_eval_steps)] = (name, cfg, run_dir)
        print(f"{len(rows)} runs already done, {len(pending)} to run", file=sys.stderr)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            name, cfg, run_dir = pending.pop(ready[0])
            try:
                ray.get(ready[0])
                rows[name] = run_row(name, cfg, run_dir, "done")
                print(f"done   {name}: ratio {rows[name]['best_ratio']:.3f}, lag {rows[name]['best_lag']}", file=sys.stderr)
            except Exception as e:  # the run failed after its retries, or its worker died
                msg = str(getattr(e, "cause", None) or e).strip().splitlines()
                rows[name] = run_row(name, cfg, run_dir, "failed", (msg[-1] if msg else type(e).__name__)[:300])
                print(f"FAILED {name}: {rows[name]['error']}", file=sys.stderr)
            write_csv(folder / "study.csv", [rows[n] for n, _, _ in grid if n in rows])
    except KeyboardInterrupt:
        print(f"\nstopped: run the same command again to resume the study in {folder}", file=sys.stderr)
        return 130
    finally:
        ray.shutdown()
        signal.signal(signal.SIGTERM, previous)
    ordered = [rows[n] for n, _, _ in grid]
    write_csv(folder / "study.csv", ordered)
    write_summary(folder, ordered)
    plot_bands(folder, [(n, c) for n, c, _ in grid])
    print((folder / "summary.md").read_text())
    return 0 if all(r["status"] == "done" for r in ordered) else 1


def _stop(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


def _complete(run_dir: Path, cfg: TrainConfig) -> bool:
    metrics = read_csv(run_dir / "metrics.csv")
    return bool(metrics) and int(metrics[-1]["frames"]) >= cfg.total_steps


if __name__ == "__main__":
    raise SystemExit(main())
