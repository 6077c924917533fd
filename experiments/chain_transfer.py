"""One swimmer policy in chains of every length: the ratio at M = 2, 3, 4, 6, 8 of

(a) runs trained at that M (``--trained RUN ...``, each at its own swimmer count),
(b) one policy that acts at any chain length (``--policy RUN``: ctde or ippo with
    ``--share-actor true --swimmer-index false``), run unchanged at every M,
(c) the fastest prescribed chain of N-G strokes at that M (`marl.strokes.best_prescribed`:
    400 steps, smallest gap 6; lags 0 - 3 up to 5 swimmers, 0 and 3 beyond).

    python experiments/chain_transfer.py --policy RUN [--trained RUN ...] [--counts 2 3 4 6 8]
        [--checkpoint best.pt|last.pt] --out DIR

Every learned ratio is `marl.evaluate`'s: the deterministic replay of best.pt from the
extension of the paper's start (every arm extended, every gap 20), a whole episode
(``--steps``, default 16,384); of an episode that ends early (a swimmer lost at d_upper, or
a collision) the ratio is over the steps it lasted, and ``steps`` and ``terminated`` say so.
Prints the table and writes DIR/transfer.csv
(source, run, n_swimmers, ratio, steps, terminated, gap_min, gap_max, lag) and
DIR/transfer.png (ratio against M for (a), (b) and (c)).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from marl.cli import use_threads  # noqa: E402
from marl.io import save_figure, write_csv  # noqa: E402

def replay(run: Path, n_swimmers: int | None, steps: int, checkpoint: str | None = None) -> dict:
    """`marl.evaluate`'s deterministic whole-episode replay of the run's `checkpoint`
    (default best.pt, last.pt before its first evaluation) in a chain of `n_swimmers`
    (default its own)."""
    from marl.evaluate import rollout, summarize
    from marl.policy import load_policy
    from marl.run_folder import find_checkpoint

    actor, cfg, config = load_policy(find_checkpoint(run, checkpoint), n_swimmers)
    s = summarize(rollout(actor, cfg.mode, config, steps, deterministic=True), config)
    lag = s["lag"]
    return {"run": str(run), "n_swimmers": config.n_swimmers, "ratio": s["ratio_to_single"], "steps": s["steps"],
            "terminated": s["terminated"], "gap_min": s["gap_min"], "gap_max": s["gap_max"],
            "lag": ";".join("-" if x is None else str(x) for x in lag) if isinstance(lag, list) else ("-" if lag is None else str(lag))}


def table(policy: Path, trained: list[Path], counts: list[int], steps: int, checkpoint: str | None = None) -> list[dict]:
    from marl.strokes import best_prescribed

    rows = []
    for m in counts:
        lags, ratio = best_prescribed(m)
        rows.append({"source": "prescribed", "run": "", "n_swimmers": m, "ratio": ratio, "steps": 400, "terminated": False,
                     "gap_min": 6.0, "gap_max": None, "lag": ";".join(map(str, lags))})
        rows.append({"source": "one policy", **replay(policy, m, steps, checkpoint)})
    for run in trained:
        rows.append({"source": "trained at M", **replay(run, None, steps, checkpoint)})
    return rows


def plot(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    styles = {"trained at M": dict(marker="o", linestyle="none"), "one policy": dict(marker="^", linestyle="-"),
              "prescribed": dict(marker="s", linestyle="--", color="k")}
    for source, style in styles.items():
        pts = sorted((r["n_swimmers"], r["ratio"]) for r in rows if r["source"] == source)
        if pts:
            ax.plot(*zip(*pts), label={"trained at M": "(a) trained at M", "one policy": "(b) one policy, run unchanged",
                                       "prescribed": "(c) best prescribed chain"}[source], **style)
    ax.axhline(1.0, color="grey", linewidth=0.8, linestyle=":")
    ax.set_xticks(sorted({r["n_swimmers"] for r in rows}))
    ax.set_xlabel("swimmers in the chain M")
    ax.set_ylabel("ratio to a lone swimmer")
    ax.legend()
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, type=Path, help="run folder of a policy that acts at any chain length")
    ap.add_argument("--trained", nargs="*", type=Path, default=[], help="run folders trained at the chain lengths compared")
    ap.add_argument("--counts", nargs="+", type=int, default=[2, 3, 4, 6, 8], help="chain lengths M (2 to 8), default 2 3 4 6 8")
    ap.add_argument("--steps", type=int, default=16384, help="steps of each replay (default one episode, 16384)")
    ap.add_argument("--checkpoint", choices=["best.pt", "last.pt"], default=None,
                    help="the checkpoint every run is replayed from (default best.pt, as marl.evaluate)")
    ap.add_argument("--out", required=True, type=Path, help="folder for transfer.csv and transfer.png")
    args = ap.parse_args(argv)
    bad = [m for m in args.counts if not 2 <= m <= 8]
    if bad:
        ap.error(f"--counts must be chain lengths in 2..8, got {bad}")
    if not 8 <= args.steps <= 2**24:
        ap.error(f"--steps must be an integer in [8, 16777216], got {args.steps}")
    for run in [args.policy, *args.trained]:
        if not (run / "config.json").is_file():
            ap.error(f"{run} is not a run folder (no config.json)")
    use_threads(1)
    from marl.policy import check_length
    from marl.run_folder import read_config

    try:
        for m in args.counts:
            check_length(read_config(args.policy), m)
    except ValueError as e:
        ap.error(f"--policy {args.policy}: {e}")
    rows = table(args.policy, args.trained, sorted(set(args.counts)), args.steps, args.checkpoint)
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "transfer.csv", rows)
    print(f"{'source':>14} {'M':>3} {'ratio':>7} {'steps':>6} {'ended':>6} {'gaps (last quarter)':>20}  lags")
    for r in sorted(rows, key=lambda r: (r["n_swimmers"], r["source"])):
        gaps = f"{r['gap_min']:.2f} - {r['gap_max']:.2f}" if r["gap_max"] is not None else "(smallest 6)"
        print(f"{r['source']:>14} {r['n_swimmers']:>3} {r['ratio']:>7.3f} {r['steps']:>6} {'yes' if r['terminated'] else 'no':>6} {gaps:>20}  {r['lag']}")
    plot(rows, args.out / "transfer.png")
    print(f"wrote {args.out / 'transfer.csv'} and {args.out / 'transfer.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
