"""The paper's figures from a trained run, and an animation of its gait.

    python -m marl.figures RUN_DIR --out DIR [--steps 2000] [--episodes 8] [--gif-steps 120]

From the run's best.pt (last.pt before its first evaluation), replayed from the paper's start
(every arm extended, gap 20), and from its metrics.csv / eval.csv, writes to DIR:

- ``fig2_gait.png`` (the paper's Fig. 2): the gap and each swimmer's displacement per step
  (back D_B, front D_F, averaged over each 4-step stroke) against steps of the deterministic policy, the stages (approach,
  synchronized gait) of `marl.evaluate`'s stage detection shaded, and a gait diagram of both
  swimmers' arm states over 12 steps of each stage;
- ``fig3_det_vs_stoch.png`` (Fig. 3): the running mean displacement per step of the
  deterministic policy and of `--episodes` stochastic replays (median and range), against a
  lone swimmer's;
- ``figS1_training.png`` (Fig. S1): the moving average of the last 100 training episodes'
  return against environment steps;
- ``figS2_evaluation.png`` (Fig. S2): the evaluation return (deterministic, and the mean of the
  stochastic replays) and the deterministic ratio to a lone swimmer against steps;
- ``gait.gif``: the swimmers (rendered by the env, in a frame that follows them) over
  `--gif-steps` steps around the switch from approach to the synchronized gait.

Lengths are in sphere radii, time in learning steps. Prints the files written as JSON.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np

from marl.cli import ArgumentParser, check_threads, nonnegative_int, use_threads
from marl.evaluate import paper_start, rollout, summarize
from marl.io import atomic_write_bytes, read_csv, save_figure
from marl.run_folder import find_checkpoint

STAGE_COLOURS = {"approach": "#fde2c8", "synchronization": "#d4ecd4", "no net motion": "#e4e4e4"}


def _save(fig, path: Path) -> Path:
    return save_figure(fig, path, dpi=110)


def _shade(ax, stages, label=True):
    for st in stages:
        ax.axvspan(st["start"], st["end"], color=STAGE_COLOURS.get(st["name"], "#eeeeee"), zorder=0, label=st["name"] if label else None)


def _stroke_mean(x: np.ndarray) -> np.ndarray:
    """The mean over each 4-step stroke (centred), (T,) -> (T - 3,)."""
    return np.convolve(x, np.ones(4) / 4, "valid")


def _stroke_range(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest and largest value within each 4-step stroke window."""
    w = np.lib.stride_tricks.sliding_window_view(x, 4)
    return w.min(-1), w.max(-1)


def _swimmer_name(k: int, n: int) -> str:
    return f"swimmer {k} (back)" if k == 0 else f"swimmer {k} (front)" if k == n - 1 else f"swimmer {k}"


def fig2(trace: dict, summary: dict, out: Path, name: str = "fig2_gait.png") -> Path:
    """The paper's Fig. 2 for one replay (`marl.evaluate.rollout`'s trace and its summary):
    the gaps and each swimmer's displacement over time, the stages shaded, and the arm states
    in each stage; written to out/name."""
    import matplotlib.pyplot as plt

    steps = int(trace["alive"][:, 0].sum())
    gaps, disp, arms = trace["gaps"][: steps + 1, 0], trace["displacement"][:steps, 0], trace["arms"][: steps + 1, 0]
    n = arms.shape[1]
    stages = summary["stages"]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig = plt.figure(figsize=(10, 7.5))
    grid = fig.add_gridspec(3, len(stages), height_ratios=[1.2, 1.2, 1])
    ax = fig.add_subplot(grid[0, :])
    _shade(ax, stages)
    # A gap breathes within every stroke: its stroke mean as the line, the stroke's range as a
    # light band (a 2000-step trace of the raw gap is a solid band).
    for k in range(n - 1):
        c = colours[k % len(colours)]
        t = np.arange(2, 2 + len(gaps) - 3) if len(gaps) >= 4 else np.arange(len(gaps))
        if len(gaps) >= 4:
            lo, hi = _stroke_range(gaps[:, k])
            ax.fill_between(t, lo, hi, color=c, alpha=0.2, linewidth=0)
            ax.plot(t, _stroke_mean(gaps[:, k]), color=c, linewidth=1.0, label=f"gap {k}: swimmers {k} - {k + 1}" if n > 2 else "gap d")
        else:
            ax.plot(t, gaps[:, k], color=c, marker="o", label=f"gap {k}")
    ax.set_ylabel("gap (radii): stroke mean,\nband: within the stroke")
    ax.legend(loc="upper right", fontsize=8)
    lag = summary.get("lag")
    lags = lag if isinstance(lag, (list, tuple)) else [lag]  # a chain: one lag per neighbouring pair
    lag_text = "; ".join("none" if x is None else str(x) for x in lags)
    ax.set_title(f"deterministic policy from the paper's start: ratio {summary['ratio_to_single']:.3f}, lag{'s' if len(lags) > 1 else ''} {lag_text}")
    ax2 = fig.add_subplot(grid[1, :], sharex=ax)
    _shade(ax2, stages, label=False)
    t = np.arange(2, 2 + len(disp) - 3)
    for k in range(n):
        ax2.plot(t, _stroke_mean(disp[:, k]), linewidth=1.0, color=colours[k % len(colours)], label=_swimmer_name(k, n))
    ax2.set_ylabel("displacement per step (radii),\nmean over each 4-step stroke")
    ax2.set_xlabel("step")
    ax2.legend(loc="upper right", fontsize=8)
    for i, st in enumerate(stages):
        a = fig.add_subplot(grid[2, i])
        lo = st["start"] if st["name"] == "approach" else max(st["start"], st["end"] - 12)
        window = arms[lo : lo + 12].reshape(-1, 2 * n).T.astype(float)  # rows: swimmer 0 arm 1, arm 2, swimmer 1 ...
        a.imshow(window, aspect="auto", cmap="Greys", vmin=0, vmax=1, interpolation="nearest",
                 extent=(lo - 0.5, lo + len(window[0]) - 0.5, 2 * n - 0.5, -0.5))
        a.set_yticks(range(2 * n), [f"S{k} arm {j + 1}" for k in range(n) for j in range(2)], fontsize=7)
        a.set_xlabel("step")
        a.set_title(f"{st['name']}: arm states (black = extended; S0 = back)", fontsize=9)
    fig.tight_layout()
    return _save(fig, out / name)


def fig3(det: dict, sto: dict, v_single: float, out: Path) -> Path:
    import matplotlib.pyplot as plt

    def running(disp, alive):
        d = disp.mean(-1) * alive  # (T, B): the pair's mean displacement
        return np.cumsum(d, 0) / np.maximum(np.cumsum(alive, 0), 1)

    r_det = running(det["displacement"], det["alive"])[:, 0]
    r_sto = running(sto["displacement"], sto["alive"])
    fig, ax = plt.subplots(figsize=(8, 4))
    t = np.arange(1, len(r_det) + 1)
    ax.plot(t, r_det, label="deterministic")
    ts = np.arange(1, len(r_sto) + 1)
    ax.plot(ts, np.median(r_sto, 1), label=f"stochastic, median of {r_sto.shape[1]}")
    ax.fill_between(ts, r_sto.min(1), r_sto.max(1), alpha=0.25, linewidth=0)
    ax.axhline(v_single, color="grey", linestyle=":", label="lone swimmer")
    ax.set_xlabel("step")
    ax.set_ylabel("mean displacement per step so far (radii)")
    ax.legend()
    return _save(fig, out / "fig3_det_vs_stoch.png")


def fig_s1(run_dir: Path, out: Path) -> Path:
    import matplotlib.pyplot as plt

    rows = [r for r in read_csv(run_dir / "metrics.csv") if r["charts/episodic_reward_ma100"] not in ("", "nan")]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot([int(r["frames"]) for r in rows], [float(r["charts/episodic_reward_ma100"]) for r in rows], marker="o" if len(rows) < 20 else None)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return, mean of the last 100\n(training episodes, the paper's reward)")
    return _save(fig, out / "figS1_training.png")


def fig_s2(run_dir: Path, out: Path) -> Path:
    import matplotlib.pyplot as plt

    rows = read_csv(run_dir / "eval.csv")
    f = [int(r["frames"]) for r in rows]
    marker = "o" if len(rows) < 20 else "."
    fig, ax = plt.subplots(figsize=(8, 4.5))
    a = ax.plot(f, [float(r["det_return"]) for r in rows], marker=marker, label="deterministic return")
    b = ax.plot(f, [float(r["stoch_return_mean"]) for r in rows], marker=marker, label="stochastic return (mean)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return from the paper's start")
    right = ax.twinx()
    c = right.plot(f, [float(r["det_ratio_to_single"]) for r in rows], color="k", linewidth=0.8, linestyle="--", marker=marker,
                   label="ratio to a lone swimmer (deterministic)")
    right.set_ylabel("ratio to a lone swimmer (dashed)")
    # One legend for both axes, below the plot: it covers no line.
    lines = a + b + c
    ax.legend(lines, [x.get_label() for x in lines], loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=3, fontsize=8)
    return _save(fig, out / "figS2_evaluation.png")


def gait_gif(actor, cfg, config, switch: int | None, steps: int, out: Path) -> Path:
    """The swimmers through the PettingZoo env, `steps` steps centred on the switch."""
    from PIL import Image, ImageDraw

    from marl.env import parallel_env
    from marl.policy import Policy

    policy = Policy(actor, cfg, config, deterministic=True)
    env = parallel_env(**policy.env_config(), render_mode="rgb_array")
    obs, infos = env.reset(options=paper_start(policy.n_swimmers))
    first = max(0, (switch or 0) - steps // 2)
    frames = []
    for t in range(first + steps):
        if not env.agents:
            break
        if t >= first:
            img = Image.fromarray(env.render())
            ImageDraw.Draw(img).text((4, 2), f"step {t}  gap {infos[policy.agents[0]]['gaps'][0]:.2f}", fill=(0, 0, 0))
            frames.append(img.convert("P", palette=Image.ADAPTIVE, colors=16))
        obs, _, _, _, infos = env.step(policy.act(obs, state=env.state()))
    if not frames:
        raise ValueError(f"the episode ended before step {first}, where the animation would start")
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=80, loop=0, optimize=True)
    atomic_write_bytes(out / "gait.gif", buf.getvalue())
    return out / "gait.gif"


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    ap = ArgumentParser(prog="python -m marl.figures", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="folder for the figures")
    ap.add_argument("--steps", type=int, default=2000, help="steps of the replays (default 2000)")
    ap.add_argument("--episodes", type=int, default=8, help="stochastic replays (default 8)")
    ap.add_argument("--gif-steps", type=int, default=120, help="frames of the animation (default 120)")
    ap.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the stochastic replays")
    ap.add_argument("--threads", type=int, default=1, help="torch and kernel threads (default 1)")
    args = ap.parse_args(argv)
    if not (16 <= args.steps <= 2**20 and 1 <= args.episodes <= 1024 and 2 <= args.gif_steps <= 10_000):
        ap.error(f"--steps must be in [16, 1048576], --episodes in [1, 1024], --gif-steps in [2, 10000]; got {args.steps}, {args.episodes}, {args.gif_steps}")
    check_threads(ap, args.threads)
    use_threads(args.threads)
    try:
        from marl.policy import load_policy

        actor, cfg, config = load_policy(find_checkpoint(args.run_dir))
    except (FileNotFoundError, ValueError) as e:
        ap.error(str(e))
    args.out.mkdir(parents=True, exist_ok=True)
    import torch

    torch.manual_seed(args.seed)
    det = rollout(actor, cfg.mode, config, args.steps, True)
    sto = rollout(actor, cfg.mode, config, args.steps, False, batch=args.episodes, seed=args.seed)
    summary = summarize(det, config)
    files = [
        fig2(det, summary, args.out),
        fig3(det, sto, summary["single_displacement_per_step"], args.out),
        fig_s1(args.run_dir, args.out),
        fig_s2(args.run_dir, args.out),
        gait_gif(actor, cfg, config, summary["switch_step"], args.gif_steps, args.out),
    ]
    json.dump({"run": str(args.run_dir), "files": [str(p) for p in files]}, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
