"""The paper's Fig. 4: two swimmers on prescribed N-G strokes with a phase lag, and a lone one.

The front swimmer lags the back one by k = 0, 1, 2, 3 steps (the lag convention of `marl.strokes`:
a_front(t) = a_back(t - k)). Each pair starts at the gap for which its smallest gap at step
boundaries over the run is `--gap-min` (default 6), found by a secant search on the start gap.

    python experiments/phase_mismatch.py --out DIR [--steps 400]

prints the table and writes DIR/phase_mismatch.csv
(lag_steps,mean_displacement_per_step,ratio_to_single,gap_min,gap_max; lag_steps = -1 is the
lone swimmer) and DIR/phase_mismatch.png (mean displacement against steps).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl import _kernel  # noqa: E402
from marl.io import atomic_write_bytes, atomic_write_text  # noqa: E402
from marl.strokes import ng_action, ng_arms, single_swimmer_travel  # noqa: E402


def run_pair(lag: int, gap0: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean centroid displacement of the pair after each step (steps,) and the gaps at the
    step boundaries (steps + 1,)."""
    sw = _kernel.Swimmers(np.array([[gap0]]), np.array([[ng_arms(0), ng_arms(lag)]]))
    start = sw.centroids()[0].mean()
    travelled, gaps = np.empty(steps), np.empty(steps + 1)
    gaps[0] = gap0
    for t in range(steps):
        sw.step(np.array([[ng_action(t), ng_action(t, lag)]], np.int64))
        travelled[t] = sw.centroids()[0].mean() - start
        gaps[t + 1] = sw.gaps()[0, 0]
    return travelled, gaps


def start_gap_for_min(lag: int, gap_min: float, steps: int, tol: float = 1e-9) -> float:
    """Start gap whose smallest step-boundary gap over the run equals `gap_min` (secant)."""
    f = lambda g: run_pair(lag, g, steps)[1].min() - gap_min
    a, b = gap_min, gap_min + 1.0
    fa, fb = f(a), f(b)
    for _ in range(50):
        if abs(fb) < tol:
            return b
        a, b, fa = b, b - fb * (b - a) / (fb - fa), fb
        fb = f(b)
    raise RuntimeError(f"start gap search for lag {lag} did not converge (residual {fb})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path, help="folder for the CSV and the figure")
    ap.add_argument("--steps", type=int, default=400, help="steps per run (multiple of 4), default 400")
    ap.add_argument("--gap-min", type=float, default=6.0, help="smallest gap over each run, default 6")
    args = ap.parse_args(argv)
    if args.steps < 4 or args.steps % 4:
        ap.error(f"--steps must be a positive multiple of 4, got {args.steps}")
    if not args.gap_min > 2.0:
        ap.error(f"--gap-min must exceed 2 (sphere contact), got {args.gap_min}")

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

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    t = np.arange(1, args.steps + 1)
    for label, y in curves.items():
        ax.plot(t, y, label=label, lw=1.5, ls="--" if label == "single swimmer" else "-")
    ax.set_xlabel("steps")
    ax.set_ylabel("mean centroid displacement")
    ax.set_title(f"N-G strokes with a phase lag (smallest gap {args.gap_min:g})")
    ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    atomic_write_bytes(args.out / "phase_mismatch.png", buf.getvalue())
    print(f"wrote {args.out / 'phase_mismatch.csv'} and {args.out / 'phase_mismatch.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
