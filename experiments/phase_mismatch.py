"""The paper's Fig. 4: two swimmers on prescribed N-G strokes with a phase lag, and a lone one.

The front swimmer lags the back one by k = 0, 1, 2, 3 steps (the lag convention of `marl.strokes`:
a_front(t) = a_back(t - k)). Each pair starts at the gap for which its smallest gap at step
boundaries over the run is `--gap-min` (default 6), found by a secant search on the start gap.

    python experiments/phase_mismatch.py --out DIR [--steps 400]

prints the table and writes DIR/phase_mismatch.csv
(lag_steps,mean_displacement_per_step,ratio_to_single,gap_min,gap_max; lag_steps = -1 is the
lone swimmer) and DIR/phase_mismatch.png (mean displacement against steps).

With ``--n-swimmers 3`` (or more), a chain on prescribed N-G strokes: swimmer k + 1 lags
swimmer k by lag_k + 1 steps, every combination of lags in 0 - 3; every gap starts at the
same value, chosen so that the smallest gap of the chain over the run is ``--gap-min``. It
writes DIR/phase_mismatch_n<N>.csv (lag_1, ..., lag_<N-1>, then the same columns; -1 lags
for the lone swimmer), sorted by the ratio, and DIR/phase_mismatch_n<N>.png (the lone
swimmer and the four fastest chains). These are the prescribed gaits a learned gait of N
swimmers is measured against.
"""

from __future__ import annotations

import argparse
import io
import itertools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl import _kernel  # noqa: E402
from marl.io import atomic_write_bytes, atomic_write_text  # noqa: E402
from marl.strokes import ng_action, ng_arms, single_swimmer_travel  # noqa: E402


def run_chain(lags: tuple[int, ...], gap0: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean centroid displacement of a chain after each step (steps,) and its smallest gap at
    the step boundaries (steps + 1,). Swimmer k + 1 lags swimmer k by ``lags[k]`` steps, every
    gap starts at `gap0`."""
    behind = np.concatenate([[0], np.cumsum(lags)]).astype(int)  # each swimmer's lag behind swimmer 0
    sw = _kernel.Swimmers(np.full((1, len(lags)), gap0), np.array([[ng_arms(k) for k in behind]]))
    start = sw.centroids()[0].mean()
    travelled, gaps = np.empty(steps), np.empty(steps + 1)
    gaps[0] = gap0
    for t in range(steps):
        sw.step(np.array([[ng_action(t, k) for k in behind]], np.int64))
        travelled[t] = sw.centroids()[0].mean() - start
        gaps[t + 1] = sw.gaps()[0].min()
    return travelled, gaps


def run_pair(lag: int, gap0: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """`run_chain` of two swimmers, the front one lagging by `lag`."""
    return run_chain((lag,), gap0, steps)


def start_gap_for_min(lags, gap_min: float, steps: int, tol: float = 1e-9) -> float:
    """Start gap whose smallest step-boundary gap over the run equals `gap_min`.
    `lags`: the front swimmer's lag of a pair, or a chain's lags (`run_chain`). A secant search
    from `gap_min`; where that meets a start too close to survive (a chain whose swimmers
    close in until they touch), bisection between a start that touches and one that does not."""
    lags = (lags,) if np.isscalar(lags) else tuple(lags)

    def f(g):
        try:
            return run_chain(lags, g, steps)[1].min() - gap_min
        except ValueError:  # the spheres touched: too close a start
            return None

    a, b = gap_min, gap_min + 1.0
    fa, fb = f(a), f(b)
    for _ in range(50):
        if fa is None or fb is None:
            break
        if abs(fb) < tol:
            return b
        a, b, fa = b, b - fb * (b - a) / (fb - fa), fb
        fb = f(b)
    else:
        raise RuntimeError(f"start gap search for lags {lags} did not converge (residual {fb})")
    # Bisection: lo touches or ends below gap_min, hi stays above it.
    lo, hi = gap_min, gap_min + 1.0
    while (fh := f(hi)) is None or fh < 0:
        lo, hi = hi, hi * 2
        if hi > 1e4:
            raise RuntimeError(f"no start gap keeps lags {lags} above {gap_min}")
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        fm = f(mid)
        if fm is None or fm < 0:
            lo = mid
        else:
            hi = mid
            if fm < tol:
                break
    return hi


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
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    atomic_write_bytes(path, buf.getvalue())


def chain_table(n: int, steps: int, gap_min: float, out: Path) -> list[tuple]:
    """The table and figure of chains of `n` swimmers (the ``--n-swimmers`` >= 3 output)."""
    single = single_swimmer_travel(steps)
    v_single = single[-1] / steps
    rows, curves = [], {}
    for lags in itertools.product(range(4), repeat=n - 1):
        travelled, gaps = run_chain(lags, start_gap_for_min(lags, gap_min, steps), steps)
        v = travelled[-1] / steps
        rows.append((lags, v, v / v_single, gaps.min(), gaps.max()))
        curves[lags] = travelled
    rows.sort(key=lambda r: -r[2])
    rows = [((-1,) * (n - 1), v_single, 1.0, float("nan"), float("nan"))] + rows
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
    ap.add_argument("--n-swimmers", type=int, default=2, help="2 (Fig. 4, the default) or a chain of 3 or more")
    args = ap.parse_args(argv)
    if args.steps < 4 or args.steps % 4:
        ap.error(f"--steps must be a positive multiple of 4, got {args.steps}")
    if not args.gap_min > 2.0:
        ap.error(f"--gap-min must exceed 2 (sphere contact), got {args.gap_min}")
    if not 2 <= args.n_swimmers <= 5:
        ap.error(f"--n-swimmers must be 2 to 5 (4^(N-1) lag combinations), got {args.n_swimmers}")
    if args.n_swimmers > 2:
        chain_table(args.n_swimmers, args.steps, args.gap_min, args.out)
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
