"""The paper's Fig. 4: two swimmers on prescribed N-G strokes with a phase lag, and a lone one.

The front swimmer lags the back one by k = 0, 1, 2, 3 steps (the lag convention of `marl.strokes`:
a_front(t) = a_back(t - k)). Each pair starts at the gap for which its smallest gap at step
boundaries over the run is `--gap-min` (default 6), found by a secant search on the start gap.

    python experiments/phase_mismatch.py --out DIR [--steps 400]

prints the table and writes DIR/phase_mismatch.csv
(lag_steps,mean_displacement_per_step,ratio_to_single,gap_min,gap_max; lag_steps = -1 is the
lone swimmer) and DIR/phase_mismatch.png (mean displacement against steps).

With ``--n-swimmers 3`` (or more), a chain on prescribed N-G strokes: swimmer k + 1 lags
swimmer k by lag_k + 1 steps, every combination of lags in 0 - 3 (``--lags 0,3``: of those
only); every gap starts at the same value, chosen so that the smallest gap of the chain over
the run is ``--gap-min``. It
writes DIR/phase_mismatch_n<N>.csv (lag_1, ..., lag_<N-1>, then the same columns; -1 lags
for the lone swimmer), sorted by the ratio, and DIR/phase_mismatch_n<N>.png (the lone
swimmer and the four fastest chains). These are the prescribed gaits a learned gait of N
swimmers is measured against.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl.io import atomic_write_text, save_figure  # noqa: E402
from marl.strokes import prescribed_chains, run_chain, run_pair, single_swimmer_travel, start_gap_for_min  # noqa: E402


def _plot(curves: dict, steps: int, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    t = np.arange(1, steps + 1)
    for label, y in curves.items():
        ax.plot(t, y, label=label, lw=1.5, ls="--" if label == "single swimmer" else "-")
    ax.set_xlabel("steps")
    ax.set_ylabel("mean centroid displacement")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


def chain_table(n: int, steps: int, gap_min: float, out: Path, lag_set=(0, 1, 2, 3)) -> list[tuple]:
    """The table and figure of chains of `n` swimmers (the ``--n-swimmers`` >= 3 output)."""
    rows, curves = prescribed_chains(n, steps, gap_min, curves=True, lag_set=lag_set)
    single = curves[(-1,) * (n - 1)]
    header = ",".join(f"lag_{k + 1}" for k in range(n - 1)) + ",mean_displacement_per_step,ratio_to_single,gap_min,gap_max"
    lines = [header] + [",".join(map(str, lags)) + f",{v:.10g},{r:.10g},{lo:.10g},{hi:.10g}" for lags, v, r, lo, hi in rows]
    atomic_write_text(out / f"phase_mismatch_n{n}.csv", "\n".join(lines) + "\n")
    print(f"{'lags':>10} {'disp/step':>12} {'ratio':>8} {'gap_min':>8} {'gap_max':>8}")
    for lags, v, r, lo, hi in rows:
        print(f"{','.join(map(str, lags)):>10} {v:12.6f} {r:8.4f} {lo:8.3f} {hi:8.3f}")
    best = {f"lags {','.join(map(str, lags))}": curves[lags] for lags, *_ in rows[1:5]}
    _plot({"single swimmer": single, **best}, steps, f"chains of {n} on N-G strokes (smallest gap {gap_min:g})",
          out / f"phase_mismatch_n{n}.png")
    print(f"wrote {out / f'phase_mismatch_n{n}.csv'} and {out / f'phase_mismatch_n{n}.png'}")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path, help="folder for the CSV and the figure")
    ap.add_argument("--steps", type=int, default=400, help="steps per run (multiple of 4), default 400")
    ap.add_argument("--gap-min", type=float, default=6.0, help="smallest gap over each run, default 6")
    ap.add_argument("--n-swimmers", type=int, default=2, help="2 (Fig. 4, the default) or a chain of 3 to 8")
    ap.add_argument("--lags", default="0,1,2,3", help="the lags between neighbours to combine (default all: 4^(N-1) chains; "
                    "0,3 for long chains: the fastest chains of 3 to 5 use only those)")
    args = ap.parse_args(argv)
    try:
        lag_set = sorted({int(x) for x in args.lags.split(",")})
    except ValueError:
        ap.error(f"--lags expects lags in 0..3 like 0,3, got {args.lags!r}")
    if not lag_set or not set(lag_set) <= {0, 1, 2, 3}:
        ap.error(f"--lags expects lags in 0..3 like 0,3, got {args.lags!r}")
    if args.steps < 4 or args.steps % 4:
        ap.error(f"--steps must be a positive multiple of 4, got {args.steps}")
    if not args.gap_min > 2.0:
        ap.error(f"--gap-min must exceed 2 (sphere contact), got {args.gap_min}")
    if not 2 <= args.n_swimmers <= 8 or len(lag_set) ** (args.n_swimmers - 1) > 1024:
        ap.error(f"--n-swimmers must be 2 to 8 with at most 1024 lag combinations (--lags 0,3 past 6), got {args.n_swimmers} "
                 f"with {len(lag_set)} lags")
    if args.n_swimmers > 2:
        chain_table(args.n_swimmers, args.steps, args.gap_min, args.out, lag_set)
        return 0

    single = single_swimmer_travel(args.steps)
    v_single = single[-1] / args.steps
    rows = [(-1, v_single, 1.0, float("nan"), float("nan"))]
    curves = {"single swimmer": single}
    for lag in range(4):
        g0 = start_gap_for_min(lag, args.gap_min, args.steps)
        travelled, gaps = run_pair(lag, g0, args.steps)
        v = travelled[-1] / args.steps
        rows.append((lag, v, v / v_single, gaps.min(), gaps.max()))
        curves[f"front lags by {lag}"] = travelled

    header = "lag_steps,mean_displacement_per_step,ratio_to_single,gap_min,gap_max"
    lines = [header] + [f"{k},{v:.10g},{r:.10g},{lo:.10g},{hi:.10g}" for k, v, r, lo, hi in rows]
    atomic_write_text(args.out / "phase_mismatch.csv", "\n".join(lines) + "\n")

    print(f"{'lag':>4} {'disp/step':>12} {'ratio':>8} {'gap_min':>8} {'gap_max':>8}")
    for k, v, r, lo, hi in rows:
        print(f"{k:>4} {v:12.6f} {r:8.4f} {lo:8.3f} {hi:8.3f}")
    _plot(curves, args.steps, f"N-G strokes with a phase lag (smallest gap {args.gap_min:g})", args.out / "phase_mismatch.png")
    print(f"wrote {args.out / 'phase_mismatch.csv'} and {args.out / 'phase_mismatch.png'}")
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
