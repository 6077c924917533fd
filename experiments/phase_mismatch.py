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

``--hold STEPS``: each chain (or pair) is also run on from its start gap for up to STEPS steps
within the task's bounds (`marl.strokes.hold_chain`: it stops where a gap reaches d_lower 5,
contact, or d_upper 70, a swimmer lost), as a learned gait is replayed for a whole episode
(16384): the CSV gets the columns start_gap, held_steps (the steps it lasted), held_end
(contact, lost or whole) and held_ratio (the ratio over them). A chain on fixed strokes does
not hold its gaps, so a yardstick measured over 400 steps need not last an episode.
``--hold-from G``: the held run starts with every gap G (20: the paper's start, as a learned
chain's replay does) instead of at the chain's own start gap.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl.io import atomic_write_text, save_figure  # noqa: E402
from marl.strokes import hold_chain, prescribed_chains, run_pair, single_swimmer_travel, start_gap_for_min, swimmer_ratios  # noqa: E402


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


HOLD_COLUMNS = ",start_gap,held_steps,held_end,held_ratio"


def held(lags: tuple, g0: float, hold: int, hold_from: float | None = None) -> tuple[str, str]:
    """The ``--hold`` columns of one chain (CSV, printed); empty for the lone swimmer. The
    held run starts at `hold_from` where given, at the chain's own start gap `g0` otherwise."""
    if not hold:
        return "", ""
    if lags[0] < 0:
        return ",,,,", ""
    g0 = g0 if hold_from is None else hold_from
    h = hold_chain(lags, g0, hold)
    end = h["ended"] or "whole"
    return f",{g0:.10g},{h['steps']},{end},{h['ratio']:.10g}", f" {g0:8.3f} {h['steps']:>6} {end:>8} {h['ratio']:8.4f}"


def chain_table(n: int, steps: int, gap_min: float, out: Path, lag_set=(0, 1, 2, 3), hold: int = 0,
                hold_from: float | None = None) -> list[tuple]:
    """The table and figure of chains of `n` swimmers (the ``--n-swimmers`` >= 3 output)."""
    rows, curves = prescribed_chains(n, steps, gap_min, curves=True, lag_set=lag_set)
    single = curves[(-1,) * (n - 1)]
    header = ",".join(f"lag_{k + 1}" for k in range(n - 1)) + ",mean_displacement_per_step,ratio_to_single,gap_min,gap_max"
    lines = [header + (HOLD_COLUMNS if hold else "")]
    print(f"{'lags':>10} {'disp/step':>12} {'ratio':>8} {'gap_min':>8} {'gap_max':>8}"
          + (f" {'start':>8} {'held':>6} {'end':>8} {'ratio':>8}" if hold else ""))
    for lags, v, r, lo, hi, g0 in rows:
        csv_cols, printed = held(lags, g0, hold, hold_from)
        lines.append(",".join(map(str, lags)) + f",{v:.10g},{r:.10g},{lo:.10g},{hi:.10g}" + csv_cols)
        print(f"{','.join(map(str, lags)):>10} {v:12.6f} {r:8.4f} {lo:8.3f} {hi:8.3f}" + printed, flush=True)
    atomic_write_text(out / f"phase_mismatch_n{n}.csv", "\n".join(lines) + "\n")
    print("the four fastest, each swimmer's own ratio over the run (rear first) and the gaps at its end (rearmost first):")
    for lags, _, r, _, _, g0 in rows[1:5]:
        own, end = swimmer_ratios(lags, g0, steps)
        print(f"{','.join(map(str, lags)):>10} {r:8.4f}: {' '.join(f'{x:.3f}' for x in own)}; gaps {g0:.2f} -> {' '.join(f'{x:.2f}' for x in end)}")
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
    ap.add_argument("--hold", type=int, default=0, metavar="STEPS",
                    help="also run each chain on from its start gap for up to STEPS steps within the task's bounds "
                         "(d_lower 5, d_upper 70): how long it lasts and its ratio over that (default 0: not)")
    ap.add_argument("--hold-from", type=float, default=None, metavar="GAP",
                    help="with --hold, start the held run with every gap GAP (20: the paper's start) "
                         "instead of at the chain's own start gap")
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
    if not 0 <= args.hold <= 2**24:
        ap.error(f"--hold must be a number of steps in [0, 16777216] (0: not), got {args.hold}")
    from marl.config import SwimmerConfig

    sc = SwimmerConfig()  # the task's bounds
    if args.hold and not sc.d_lower < args.gap_min < sc.d_upper:
        ap.error(f"--hold runs chains within the task's bounds: --gap-min must be in ({sc.d_lower:g}, {sc.d_upper:g}), got {args.gap_min:g}")
    if args.hold_from is not None:
        if not args.hold:
            ap.error("--hold-from needs --hold STEPS (how long the held run lasts)")
        if not sc.d_lower < args.hold_from < sc.d_upper:
            ap.error(f"--hold-from must be a gap within the task's bounds ({sc.d_lower:g}, {sc.d_upper:g}), got {args.hold_from:g}")
    if args.n_swimmers > 2:
        chain_table(args.n_swimmers, args.steps, args.gap_min, args.out, lag_set, args.hold, args.hold_from)
        return 0

    single = single_swimmer_travel(args.steps)
    v_single = single[-1] / args.steps
    rows = [(-1, v_single, 1.0, float("nan"), float("nan"), float("nan"))]
    curves = {"single swimmer": single}
    for lag in range(4):
        g0 = start_gap_for_min(lag, args.gap_min, args.steps)
        travelled, gaps = run_pair(lag, g0, args.steps)
        v = travelled[-1] / args.steps
        rows.append((lag, v, v / v_single, gaps.min(), gaps.max(), g0))
        curves[f"front lags by {lag}"] = travelled

    header = "lag_steps,mean_displacement_per_step,ratio_to_single,gap_min,gap_max" + (HOLD_COLUMNS if args.hold else "")
    lines = [header]
    print(f"{'lag':>4} {'disp/step':>12} {'ratio':>8} {'gap_min':>8} {'gap_max':>8}"
          + (f" {'start':>8} {'held':>6} {'end':>8} {'ratio':>8}" if args.hold else ""))
    for k, v, r, lo, hi, g0 in rows:
        csv_cols, printed = held((k,), g0, args.hold, args.hold_from)
        lines.append(f"{k},{v:.10g},{r:.10g},{lo:.10g},{hi:.10g}" + csv_cols)
        print(f"{k:>4} {v:12.6f} {r:8.4f} {lo:8.3f} {hi:8.3f}" + printed)
    atomic_write_text(args.out / "phase_mismatch.csv", "\n".join(lines) + "\n")
    _plot(curves, args.steps, f"N-G strokes with a phase lag (smallest gap {args.gap_min:g})", args.out / "phase_mismatch.png")
    print(f"wrote {args.out / 'phase_mismatch.csv'} and {args.out / 'phase_mismatch.png'}")
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
