"""One swimmer policy in chains of every length: the ratio at M = 2, 3, 4, 6, 8 of

(a) runs trained at that M (``--trained RUN ...``, each at its own swimmer count),
(b) one policy that acts at any chain length (``--policy RUN``: ctde or ippo with
    ``--share-actor true --swimmer-index false``), run unchanged at every M; with several
    (``--policy RUN RUN ...``, the seeds of one recipe) each is replayed, and the figure
    gives their median and range,
(c) the fastest prescribed chain of N-G strokes at that M (`marl.strokes.best_prescribed`:
    400 steps, smallest gap 6; lags 0 - 3 up to 5 swimmers, 0 and 3 beyond). A yardstick of
    a stroke pattern, not a gait the task can hold: run on from its start within the task's
    bounds the fastest chain of 3, 4, 6 or 8 ends in contact within 512 - 1,632 steps
    (`experiments/phase_mismatch.py --hold`), where (a) and (b) are whole episodes; and
(c') the prescribed chain scored as (a) and (b) are (`marl.strokes.best_prescribed_held`):
    of the same lag combinations, each started from every gap 20 and run for ``--steps``
    within the task's bounds, the one that goes furthest (its ratio over the steps it
    lasted). A stroke on a fixed schedule cannot close up from gap 20, which a learned
    chain does first.

    python experiments/chain_transfer.py --policy RUN [RUN ...] [--trained RUN ...] [--counts 2 3 4 6 8]
        [--checkpoint best.pt|last.pt] --out DIR

Every learned ratio is `marl.evaluate`'s: the deterministic replay of best.pt from the
extension of the paper's start (every arm extended, every gap 20), a whole episode
(``--steps``, default 16,384); of an episode that ends early (a swimmer lost at d_upper, or
a collision) the ratio is over the steps it lasted, and ``steps`` and ``terminated`` say so.
Prints the table and writes DIR/transfer.csv
(source: trained at M, one policy, prescribed, prescribed from the start; run, n_swimmers, ratio, last_quarter: the ratio over the last quarter of the steps
it lasted, the gait held without the approach from gap 20; steps, terminated, gap_min, gap_max,
lag, swimmer_ratios: each swimmer's own, rear first) and DIR/transfer.png (ratio against M for (a), (b) and (c), and
the gait (b) holds; with several runs of (a) or (b), the median across them and the range).

Variants of (b), the policy run unchanged:

- ``--sense-behind all|head|none``: its swimmers sense their neighbour behind as this says
  (`marl.config.SwimmerConfig.sense_behind`), not as in its training;
- ``--compose-pair-views``: a pair's policy in a chain, each swimmer with neighbours on both
  sides acting on the product of the policy's two distributions for what a pair's swimmers
  see of its neighbours: its rear view (the leader only, the fields behind read as absent)
  and its front view (the follower only); a chain's ends, and a pair, act on their own
  observation as they are. Needs ``sense_chain_ends`` (whether a neighbour is there).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from marl.cli import use_threads  # noqa: E402
from marl.io import save_figure, write_csv  # noqa: E402

def pair_views_policy(actor, layout):
    """The deterministic policy of `--compose-pair-views` for an actor shared by the swimmers
    (a TensorDict module with the collection sampler's keys): a swimmer with neighbours on
    both sides takes the most likely action of log pi(rear view) + log pi(front view)."""
    import torch
    from tensordict.nn import TensorDictModule
    from torch import nn

    from marl import models

    sampler = models.sampler(actor, deterministic=True)
    fields = {f.name: f for f in layout.fields}
    if "has_behind" not in fields:
        raise ValueError("--compose-pair-views needs a policy trained with --sense-chain-ends true (whether a neighbour is there)")
    side = lambda where: [(f.column, f.absent) for f in layout.fields if f.absent is not None and where in f.name]

    class PairViews(nn.Module):
        def __init__(self, draw):
            super().__init__()
            self.draw, self.behind, self.ahead = draw, side("behind"), side("ahead")
            self.has_behind, self.has_ahead = fields["has_behind"].column, fields["has_ahead"].column

        def view(self, x, absent):
            v = x.clone()
            for column, value in absent:
                v[..., column] = value
            return v

        def logits(self, x):
            rear = torch.log_softmax(self.draw.logits(self.view(x, self.behind)), -1)  # senses its leader only
            front = torch.log_softmax(self.draw.logits(self.view(x, self.ahead)), -1)  # senses its follower only
            ahead, behind = x[..., self.has_ahead, None], x[..., self.has_behind, None]
            return ahead * rear + behind * front

        def forward(self, x):
            logits = self.logits(x)
            action = logits.argmax(-1)
            return logits, action, torch.log_softmax(logits, -1).gather(-1, action.unsqueeze(-1)).squeeze(-1)

    return TensorDictModule(PairViews(sampler.module), in_keys=list(sampler.in_keys), out_keys=list(sampler.out_keys))


def replay(run: Path, n_swimmers: int | None, steps: int, checkpoint: str | None = None, sense_behind: str | None = None,
           pair_views: bool = False) -> dict:
    """`marl.evaluate`'s deterministic whole-episode replay of the run's `checkpoint`
    (default best.pt, last.pt before its first evaluation) in a chain of `n_swimmers`
    (default its own), its swimmers sensing as `sense_behind` says (default as in training),
    with `pair_views` each acting on its two pair views (`pair_views_policy`)."""
    from marl.evaluate import rollout, summarize
    from marl.policy import load_policy
    from marl.run_folder import find_checkpoint

    actor, cfg, config = load_policy(find_checkpoint(run, checkpoint), n_swimmers, sense_behind)
    policy = pair_views_policy(actor, config.layout) if pair_views else actor
    s = summarize(rollout(policy, cfg.mode, config, steps, deterministic=True), config)
    lag = s["lag"]
    return {"run": str(run), "n_swimmers": config.n_swimmers, "ratio": s["ratio_to_single"],
            "last_quarter": s["ratio_last_quarter"], "steps": s["steps"], "terminated": s["terminated"], "gap_min": s["gap_min"], "gap_max": s["gap_max"],
            "lag": ";".join("-" if x is None else str(x) for x in lag) if isinstance(lag, list) else ("-" if lag is None else str(lag)),
            "swimmer_ratios": ";".join(f"{r:.3f}" for r in s["swimmer_ratios"])}


def table(policies: list[Path], trained: list[Path], counts: list[int], steps: int, checkpoint: str | None = None,
          sense_behind: str | None = None, pair_views: bool = False) -> list[dict]:
    from marl.evaluate import PAPER_GAP
    from marl.strokes import best_prescribed, best_prescribed_held

    rows = []
    for m in counts:
        lags, ratio = best_prescribed(m)
        rows.append({"source": "prescribed", "run": "", "n_swimmers": m, "ratio": ratio, "last_quarter": None, "steps": 400, "terminated": False,
                     "gap_min": 6.0, "gap_max": None, "lag": ";".join(map(str, lags)), "swimmer_ratios": ""})
        h = best_prescribed_held(m, PAPER_GAP, steps)
        rows.append({"source": "prescribed from the start", "run": "", "n_swimmers": m, "ratio": h["ratio"], "last_quarter": None,
                     "steps": h["steps"], "terminated": h["ended"] is not None, "gap_min": h["gap_min"], "gap_max": h["gap_max"],
                     "lag": ";".join(map(str, h["lags"])), "swimmer_ratios": ""})
        for policy in policies:
            try:
                rows.append({"source": "one policy", **replay(policy, m, steps, checkpoint, sense_behind, pair_views)})
            except (ValueError, FileNotFoundError) as e:
                raise ValueError(f"--policy {policy}: {e}") from None
    for run in trained:
        try:
            rows.append({"source": "trained at M", **replay(run, None, steps, checkpoint)})
        except (ValueError, FileNotFoundError) as e:
            raise ValueError(f"--trained {run}: {e}") from None
    return rows


def _by_m(rows: list[dict], source: str, key: str) -> dict[int, list[float]]:
    by_m: dict[int, list[float]] = {}
    for r in rows:
        if r["source"] == source:
            by_m.setdefault(r["n_swimmers"], []).append(r[key])
    return by_m


def plot(rows: list[dict], path: Path, floor: float = 0.9) -> Path:
    """Ratio against M: the median of each source's runs, (a)'s range as error bars, each run
    of (b) as a faint line, (b)'s held gait; the axis starts at `floor`, and a replay below it
    (a chain that collided early) is marked at the floor with its ratio written beside it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    styles = {"trained at M": dict(marker="o", linestyle="none"), "one policy": dict(marker="^", linestyle="-"),
              "prescribed": dict(marker="s", linestyle="--"), "prescribed from the start": dict(marker="s", markerfacecolor="none", linestyle=":")}
    labels = {"trained at M": "(a) trained at M", "one policy": "(b) one policy, run unchanged", "prescribed": "(c) best prescribed chain (400 steps)",
              "prescribed from the start": "(c') prescribed, from gap 20 in the task"}
    colors = {"trained at M": "C0", "one policy": "C1", "prescribed": "k", "prescribed from the start": "grey"}
    low = []
    for source, style in styles.items():
        by_m = _by_m(rows, source, "ratio")
        if not by_m:
            continue
        ms = sorted(by_m)
        # A median below the axis (most runs collided) sits at the floor, as the replays do.
        med = [max(float(np.median(by_m[m])), floor) for m in ms]
        several = max(len(v) for v in by_m.values()) > 1
        ax.plot(ms, med, label=labels[source] + (" (median)" if several else ""), color=colors[source], zorder=3, **style)
        if several and source == "trained at M":
            lo, hi = [max(min(by_m[m]), floor) for m in ms], [max(max(by_m[m]), floor) for m in ms]
            ax.errorbar(ms, med, yerr=[np.subtract(med, lo), np.subtract(hi, med)], fmt="none", color=colors[source], capsize=3, zorder=3)
        low += [(m, r, colors[source]) for m in ms for r in by_m[m] if r < floor]
    runs = sorted({r["run"] for r in rows if r["source"] == "one policy"})
    if len(runs) > 1:
        for run in runs:
            pts = sorted((r["n_swimmers"], max(r["ratio"], floor)) for r in rows if r["source"] == "one policy" and r["run"] == run)
            ax.plot(*zip(*pts), color="C1", alpha=0.3, linewidth=0.8, zorder=2)
    # The gait (b) holds after its approach: the last quarter of replays that lasted.
    held = _by_m([r for r in rows if not r["terminated"]], "one policy", "last_quarter")
    if held:
        ms = sorted(held)
        ax.plot(ms, [max(float(np.median(held[m])), floor) for m in ms], marker="^", markerfacecolor="none", linestyle=":", color="C1",
                label="(b) held: the last quarter" + (" (median)" if max(len(v) for v in held.values()) > 1 else ""))
    for m in sorted({m for m, _, _ in low}):
        below = sorted((r, color) for x, r, color in low if x == m)
        ax.plot([m], [floor], marker="v", color=below[0][1], zorder=4, linestyle="none")
        ax.annotate(", ".join(f"{r:.2f}" for r, _ in below), (m, floor), xytext=(5, 3), textcoords="offset points", fontsize=7, color=below[0][1])
    ax.axhline(1.0, color="grey", linewidth=0.8, linestyle=":")
    ax.set_ylim(bottom=floor - 0.01)
    ax.set_xticks(sorted({r["n_swimmers"] for r in rows}))
    ax.set_xlabel("swimmers in the chain M")
    ax.set_ylabel("ratio to a lone swimmer")
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, nargs="+", type=Path,
                    help="run folders of policies that act at any chain length (several: the seeds of one recipe)")
    ap.add_argument("--trained", nargs="*", type=Path, default=[], help="run folders trained at the chain lengths compared")
    ap.add_argument("--counts", nargs="+", type=int, default=[2, 3, 4, 6, 8], help="chain lengths M (2 to 8), default 2 3 4 6 8")
    ap.add_argument("--steps", type=int, default=16384, help="steps of each replay (default one episode, 16384)")
    ap.add_argument("--checkpoint", choices=["best.pt", "last.pt"], default=None,
                    help="the checkpoint every run is replayed from (default best.pt, as marl.evaluate)")
    ap.add_argument("--sense-behind", choices=["all", "head", "none"], default=None,
                    help="the one policy's swimmers sense their neighbour behind as this says (default as in its training)")
    ap.add_argument("--compose-pair-views", action="store_true",
                    help="the one policy's swimmers with two neighbours act on the product of their two pair views")
    ap.add_argument("--out", required=True, type=Path, help="folder for transfer.csv and transfer.png")
    args = ap.parse_args(argv)
    bad = [m for m in args.counts if not 2 <= m <= 8]
    if bad:
        ap.error(f"--counts must be chain lengths in 2..8, got {bad}")
    if not 8 <= args.steps <= 2**24:
        ap.error(f"--steps must be an integer in [8, 16777216], got {args.steps}")
    for run in [*args.policy, *args.trained]:
        if not (run / "config.json").is_file():
            ap.error(f"{run} is not a run folder (no config.json)")
    use_threads(1)
    from marl.policy import check_length
    from marl.run_folder import read_config

    for policy in args.policy:
        try:
            for m in args.counts:
                check_length(read_config(policy), m)
        except ValueError as e:
            ap.error(f"--policy {policy}: {e}")
    for run in args.trained:
        try:
            read_config(run)
        except ValueError as e:
            ap.error(f"--trained {run}: {e}")
    try:
        # A policy that --compose-pair-views cannot compose is refused by its first replay.
        rows = table(args.policy, args.trained, sorted(set(args.counts)), args.steps, args.checkpoint, args.sense_behind, args.compose_pair_views)
    except ValueError as e:
        ap.error(str(e))  # names the --policy or --trained run it came from
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "transfer.csv", rows)
    print(f"{'source':>25} {'M':>3} {'ratio':>7} {'held':>6} {'steps':>6} {'ended':>6} {'gaps (last quarter)':>20}  {'lags':>8}  swimmers, rear first; run")
    for r in sorted(rows, key=lambda r: (r["n_swimmers"], r["source"])):
        gaps = f"{r['gap_min']:.2f} - {r['gap_max']:.2f}" if r["gap_max"] is not None else "(smallest 6)"
        held = "-" if r["last_quarter"] is None else f"{r['last_quarter']:.3f}"  # the last quarter's ratio
        print(f"{r['source']:>25} {r['n_swimmers']:>3} {r['ratio']:>7.3f} {held:>6} {r['steps']:>6} {'yes' if r['terminated'] else 'no':>6} {gaps:>20}  "
              f"{r['lag']:>8}  {r['swimmer_ratios'].replace(';', ' ')}; {Path(r['run']).name if r['run'] else '-'}")
    plot(rows, args.out / "transfer.png")
    print(f"wrote {args.out / 'transfer.csv'} and {args.out / 'transfer.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
