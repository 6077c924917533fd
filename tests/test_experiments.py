"""The experiment scripts, run as a user runs them, on small budgets."""

import csv
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from marl.run_folder import code_version

ROOT = Path(__file__).resolve().parents[1]


def run(*args, check=True):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, check=check)


@pytest.mark.slow
def test_phase_mismatch_writes_table_and_figure(tmp_path):
    out = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40")
    assert "lag" in out.stdout
    with open(tmp_path / "phase_mismatch.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["lag_steps", "mean_displacement_per_step", "ratio_to_single", "gap_min", "gap_max"]
    assert [int(r["lag_steps"]) for r in rows] == [-1, 0, 1, 2, 3]
    assert float(rows[0]["ratio_to_single"]) == 1.0 and float(rows[0]["mean_displacement_per_step"]) > 0
    for r in rows[1:]:
        assert float(r["gap_min"]) == pytest.approx(6.0, abs=1e-6)
        assert float(r["gap_max"]) > 6.0
        ratio = float(r["ratio_to_single"])
        assert ratio == pytest.approx(float(r["mean_displacement_per_step"]) / float(rows[0]["mean_displacement_per_step"]))
    assert (tmp_path / "phase_mismatch.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_phase_mismatch_rejects_bad_arguments(tmp_path):
    bad = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "41", check=False)
    assert bad.returncode != 0 and "41" in bad.stderr
    bad = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--n-swimmers", "1", check=False)
    assert bad.returncode != 0 and "--n-swimmers" in bad.stderr and "got 1" in bad.stderr
    for lags in ("0,4", "x", ""):
        bad = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--n-swimmers", "3", "--lags", lags, check=False)
        assert bad.returncode != 0 and f"got {lags!r}" in bad.stderr
    bad = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--n-swimmers", "7", check=False)
    assert bad.returncode != 0 and "1024" in bad.stderr and "got 7 with 4 lags" in bad.stderr


@pytest.mark.slow
def test_phase_mismatch_for_a_chain_of_three(tmp_path):
    """Chains of three on prescribed N-G strokes: all 16 lag combinations at the requested
    smallest gap, sorted by ratio, the lone swimmer first; far apart (smallest gap 400) every
    chain moves as a lone swimmer (the coupling falls off with distance); in contact range the
    lags matter (the spread of ratios is wide)."""
    def table(gap_min):
        run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40", "--n-swimmers", "3", "--gap-min", str(gap_min))
        with open(tmp_path / "phase_mismatch_n3.csv") as f:
            return list(csv.DictReader(f))

    rows = table(6)
    assert list(rows[0])[:2] == ["lag_1", "lag_2"]
    assert (rows[0]["lag_1"], rows[0]["lag_2"]) == ("-1", "-1") and float(rows[0]["ratio_to_single"]) == 1.0
    lags = {(int(r["lag_1"]), int(r["lag_2"])) for r in rows[1:]}
    assert lags == {(a, b) for a in range(4) for b in range(4)}
    ratios = [float(r["ratio_to_single"]) for r in rows[1:]]
    assert ratios == sorted(ratios, reverse=True) and ratios[0] - ratios[-1] > 0.2
    for r in rows[1:]:
        assert float(r["gap_min"]) == pytest.approx(6.0, abs=1e-6)
    assert (tmp_path / "phase_mismatch_n3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    far = [float(r["ratio_to_single"]) for r in table(400)[1:]]
    assert max(abs(x - 1.0) for x in far) < 1e-3

    run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40", "--n-swimmers", "3", "--lags", "3,0")
    with open(tmp_path / "phase_mismatch_n3.csv") as f:
        subset = list(csv.DictReader(f))
    assert {(int(r["lag_1"]), int(r["lag_2"])) for r in subset[1:]} == {(a, b) for a in (0, 3) for b in (0, 3)}
    full = {(r["lag_1"], r["lag_2"]): float(r["ratio_to_single"]) for r in rows[1:]}
    for r in subset[1:]:
        assert float(r["ratio_to_single"]) == pytest.approx(full[r["lag_1"], r["lag_2"]], rel=1e-9)


@pytest.mark.slow
def test_phase_mismatch_holds_each_chain_within_the_tasks_bounds(tmp_path):
    """--hold runs each chain on from its start gap within d_lower 5 and d_upper 70: the
    pair on one stroke lasts every step at the ratio of its table row (its gaps repeat every
    cycle), the chains of three, started closed up, end in contact (their gaps drift) after
    more steps than the table's run, and the lone swimmer's row has no hold."""
    run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40", "--hold", "2000")
    with open(tmp_path / "phase_mismatch.csv") as f:
        pair = list(csv.DictReader(f))
    assert list(pair[0])[-4:] == ["start_gap", "held_steps", "held_end", "held_ratio"] and pair[0]["held_steps"] == ""
    for r in pair[1:]:
        assert (r["held_end"], r["held_steps"]) == ("whole", "2000") and float(r["start_gap"]) >= 6.0
        assert float(r["held_ratio"]) == pytest.approx(float(r["ratio_to_single"]), rel=1e-7)
    run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40", "--n-swimmers", "3", "--lags", "0,3", "--hold", "4000")
    with open(tmp_path / "phase_mismatch_n3.csv") as f:
        chains = list(csv.DictReader(f))[1:]
    assert len(chains) == 4
    for r in chains:
        assert r["held_end"] == "contact" and 40 < int(r["held_steps"]) < 4000
    bad = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--hold", "-1", check=False)
    assert bad.returncode != 0 and "got -1" in bad.stderr
    bad = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--hold", "100", "--gap-min", "400", check=False)
    assert bad.returncode != 0 and "got 400" in bad.stderr

    # --hold-from G starts every held run at gap G: from the paper's start (20) the pair's lag 3
    # gains less than closed up (1.300 at gap 6), and far apart a chain swims at a lone
    # swimmer's speed (the coupling falls off with distance).
    run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40", "--hold", "400", "--hold-from", "20")
    with open(tmp_path / "phase_mismatch.csv") as f:
        lag3 = {r["lag_steps"]: r for r in csv.DictReader(f)}["3"]
    assert float(lag3["start_gap"]) == 20.0 and lag3["held_end"] == "whole"
    assert 1.0 < float(lag3["held_ratio"]) < float(lag3["ratio_to_single"]) - 0.1
    run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40", "--n-swimmers", "3", "--lags", "0,3", "--hold", "400",
        "--hold-from", "60")
    with open(tmp_path / "phase_mismatch_n3.csv") as f:
        far = list(csv.DictReader(f))[1:]
    for r in far:
        assert float(r["start_gap"]) == 60.0 and r["held_end"] == "whole" and float(r["held_ratio"]) == pytest.approx(1.0, abs=0.01), r
    for bad_args, needle in ((["--hold-from", "20"], "--hold-from needs --hold"), (["--hold", "100", "--hold-from", "80"], "got 80")):
        bad = run("experiments/phase_mismatch.py", "--out", str(tmp_path), *bad_args, check=False)
        assert bad.returncode != 0 and needle in bad.stderr, bad.stderr


@pytest.mark.slow
def test_compare_exact_looks_ahead_consistently_and_judges_a_run(tmp_path, run_main):
    """The one-step lookahead of compare_exact.py reproduces the exact solution's own fixed
    point (max_a Q*(s, a) = V*(s) on the grid), and the CLI judges a trained run with it."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import compare_exact
    from marl.config import SwimmerConfig

    gamma = 0.9  # a short horizon: value iteration converges in a few hundred sweeps
    run("experiments/exact_solution.py", "--out", str(tmp_path / "exact"), "--spacing", "0.5", "--gamma", str(gamma), "--steps", "64")
    npz = tmp_path / "exact" / "exact_values.npz"
    ex = np.load(npz)
    grid, V = ex["grid"], ex["V"]
    assert float(ex["gamma"]) == gamma
    idx = np.arange(0, len(grid), 7)
    configs = np.repeat(np.arange(16), len(idx))
    gaps = np.tile(grid[idx], 16)
    Q = compare_exact.lookahead(SwimmerConfig(), V, grid, gamma, configs, gaps, compare_exact.action_codes("ctde"))
    assert Q.shape == (len(configs), 9)  # the 8 joint actions of the exact solution, then both idle
    np.testing.assert_allclose(Q[:, :8].max(axis=1), V[configs, np.tile(idx, 16)], rtol=0, atol=1e-7)

    out = tmp_path / "run"
    tiny = ["--steps-per-update", "1024", "--n-envs", "16", "--epochs", "1", "--eval-every", "2048",
            "--eval-steps", "64", "--eval-episodes", "2", "--compile", "false"]
    run_main("marl.train", "--total-steps", "1024", "--gamma", gamma, "--out", out, *tiny)
    res = json.loads(run("experiments/compare_exact.py", str(out), "--exact", str(npz), "--steps", "200").stdout)
    assert 0 < res["steps"] <= 200
    stages = [s for s in (res["approach"], res["synchronization"]) if s]
    assert sum(s["steps"] for s in stages) == res["steps"]
    for s in stages:
        assert 0 <= s["greedy_fraction"] <= 1 and s["mean_regret_per_step"] >= 0
    assert res["return_over_V_star"] < 1.02  # nothing beats the optimum (up to the grid's interpolation)
    assert {"start", "relative_error_vs_own_return", "relative_error_vs_V_star"} <= set(res["critic"])
    assert [p["gap"] for p in res["profile_all_extended"]] == list(compare_exact.PROFILE_GAPS)

    ctde = tmp_path / "ctde"
    run_main("marl.train", "--mode", "ctde", "--total-steps", "1024", "--gamma", gamma, "--out", ctde, *tiny)
    res = json.loads(run("experiments/compare_exact.py", str(ctde), "--exact", str(npz), "--steps", "200").stdout)
    assert res["mode"] == "ctde" and 0 < res["steps"] <= 200 and res["return_over_V_star"] < 1.02
    assert {"start", "relative_error_vs_own_return", "relative_error_vs_V_star"} <= set(res["critic"])

    np.savez(tmp_path / "other.npz", grid=grid, V=V, policy=ex["policy"], gamma=0.5)
    bad = run("experiments/compare_exact.py", str(out), "--exact", str(tmp_path / "other.npz"), check=False)
    assert bad.returncode != 0 and "0.5" in bad.stderr and "0.9" in bad.stderr


def test_pair_views_act_on_the_product_of_a_pair_swimmers_two_distributions():
    """--compose-pair-views: a middle swimmer's log-probabilities are those of its rear view
    (the leader only) plus its front view's (the follower only), up to normalization; a
    chain's ends act on their own observations as the plain policy does."""
    import importlib.util

    import torch

    from marl import algorithms, models
    from marl.train_config import TrainConfig, swimmer_config

    spec = importlib.util.spec_from_file_location("chain_transfer", ROOT / "experiments" / "chain_transfer.py")
    ct = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ct)
    cfg = TrainConfig(mode="ctde", n_swimmers=3, share_actor=True, swimmer_index=False, sense_chain_ends=True)
    sc = swimmer_config(cfg)
    torch.manual_seed(0)
    actor, _ = algorithms.get("ctde")(cfg, sc).networks()
    layout = sc.layout
    composed = ct.pair_views_policy(actor, layout).module
    plain = models.sampler(actor).module.logits
    x = torch.rand(5, 3, layout.dim)
    x[..., layout.column("has_behind")] = torch.tensor([0.0, 1.0, 1.0])
    x[..., layout.column("has_ahead")] = torch.tensor([1.0, 1.0, 0.0])
    for f in layout.fields:  # nobody behind the rear end, nobody ahead of the head
        if f.absent is not None:
            x[..., 0 if "behind" in f.name else 2, f.column] = f.absent
    rear, front = x.clone(), x.clone()
    for f in layout.fields:
        if f.absent is not None:
            (rear if "behind" in f.name else front)[..., f.column] = f.absent
    logits, action, _ = composed(x)
    log_p = torch.log_softmax(plain(x), -1)
    expected_middle = torch.log_softmax(plain(rear), -1) + torch.log_softmax(plain(front), -1)
    torch.testing.assert_close(logits[:, 1], expected_middle[:, 1])
    torch.testing.assert_close(logits[:, 0], log_p[:, 0])  # the rear end: only a leader
    torch.testing.assert_close(logits[:, 2], log_p[:, 2])  # the head: only a follower
    assert torch.equal(action, logits.argmax(-1))


def test_the_transfer_figure_keeps_runs_that_collided_on_its_axis(tmp_path):
    """Where most of the runs at one M collided, the median of (a) lies under the axis: it is
    drawn at the floor with the replays, its range never negative (matplotlib refuses that)."""
    import importlib.util

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = importlib.util.spec_from_file_location("chain_transfer", ROOT / "experiments" / "chain_transfer.py")
    ct = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ct)
    row = lambda source, m, ratio, run: {"source": source, "n_swimmers": m, "ratio": ratio, "run": run, "terminated": ratio < 1.0,
                                         "last_quarter": ratio}
    rows = [row("trained at M", 8, r, f"a{i}") for i, r in enumerate((0.4, 0.6, 1.2))]
    rows += [row("trained at M", 6, r, f"a{i}") for i, r in enumerate((1.1, 1.2, 1.25))]
    rows += [row("one policy", m, r, f"b{i}") for m in (6, 8) for i, r in enumerate((0.3, 0.5, 1.1))]
    drawn = []
    real_plot = matplotlib.axes.Axes.plot
    matplotlib.axes.Axes.plot = lambda ax, *a, **k: drawn.append((k.get("label"), list(a[1]) if len(a) > 1 else None)) or real_plot(ax, *a, **k)
    try:
        path = ct.plot(rows, tmp_path / "transfer.png", floor=0.9)
    finally:
        matplotlib.axes.Axes.plot = real_plot
        plt.close("all")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    medians = dict((label, ys) for label, ys in drawn if label and "median" in label)
    assert medians["(a) trained at M (median)"] == [pytest.approx(1.2), pytest.approx(0.9)]
    assert medians["(b) one policy, run unchanged (median)"] == [pytest.approx(0.9), pytest.approx(0.9)]


@pytest.mark.slow
def test_chain_transfer_replays_one_policy_at_every_length(tmp_path, run_main):
    """chain_transfer.py's learned ratios are marl.evaluate's (deterministic, from the
    extension of the paper's start) at every chain length, its prescribed rows
    `best_prescribed`'s; a policy tied to its own length is refused by name."""
    from marl.strokes import best_prescribed, best_prescribed_held

    tiny = ["--steps-per-update", "1024", "--n-envs", "16", "--epochs", "1", "--eval-every", "2048",
            "--eval-steps", "64", "--eval-episodes", "2", "--compile", "false", "--total-steps", "1024"]
    anyn, joint = tmp_path / "anyn", tmp_path / "joint"
    run_main("marl.train", "--mode", "ctde", "--share-actor", "true", "--swimmer-index", "false", "--sense-chain-ends", "true",
             "--out", anyn, *tiny)
    run_main("marl.train", "--n-swimmers", "3", "--out", joint, *tiny)
    out = tmp_path / "transfer"
    run("experiments/chain_transfer.py", "--policy", str(anyn), "--trained", str(joint), "--counts", "3", "2",
        "--steps", "64", "--out", str(out))
    with open(out / "transfer.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted((r["source"], int(r["n_swimmers"])) for r in rows) == [
        ("one policy", 2), ("one policy", 3), ("prescribed", 2), ("prescribed", 3), ("prescribed from the start", 2),
        ("prescribed from the start", 3), ("trained at M", 3)]
    for r in rows:
        m = int(r["n_swimmers"])
        if r["source"] == "prescribed":
            lags, ratio = best_prescribed(m)
            assert float(r["ratio"]) == pytest.approx(ratio, rel=1e-9) and r["lag"] == ";".join(map(str, lags))
            continue
        if r["source"] == "prescribed from the start":  # from gap 20, over the replays' steps
            h = best_prescribed_held(m, 20.0, 64)
            assert (float(r["ratio"]), int(r["steps"]), r["lag"]) == (pytest.approx(h["ratio"], rel=1e-9), h["steps"], ";".join(map(str, h["lags"])))
            continue
        run_dir = anyn if r["source"] == "one policy" else joint
        ev = json.loads(run_main("marl.evaluate", str(run_dir), "--deterministic", "--steps", "64", "--n-swimmers", str(m)).stdout)
        assert float(r["ratio"]) == pytest.approx(ev["ratio_to_single"], rel=1e-6) and int(r["steps"]) == ev["steps"]
        assert float(r["last_quarter"]) == pytest.approx(ev["ratio_last_quarter"], rel=1e-6)
    assert (out / "transfer.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    run("experiments/chain_transfer.py", "--policy", str(anyn), "--counts", "2", "--steps", "64", "--checkpoint", "last.pt",
        "--out", str(out / "last"))
    with open(out / "last" / "transfer.csv") as f:
        (one,) = [r for r in csv.DictReader(f) if r["source"] == "one policy"]
    ev = json.loads(run_main("marl.evaluate", str(anyn), "--deterministic", "--steps", "64", "--checkpoint", "last.pt").stdout)
    assert float(one["ratio"]) == pytest.approx(ev["ratio_to_single"], rel=1e-6)

    # Each swimmer's own ratio, rear first: their mean is the chain's.
    for r in rows:
        if not r["source"].startswith("prescribed"):
            own = [float(x) for x in r["swimmer_ratios"].split(";")]
            assert len(own) == int(r["n_swimmers"]) and np.mean(own) == pytest.approx(float(r["ratio"]), abs=2e-3)

    # Replays with other sensing: a pair senses alike with "head" and, each of its swimmers
    # having one neighbour, acts on its pair views as it is; a chain of three with "head" is
    # marl.evaluate's replay with that sensing.
    def one_policy(*extra):
        run("experiments/chain_transfer.py", "--policy", str(anyn), "--counts", "2", "3", "--steps", "64", *extra, "--out", str(out / "v"))
        with open(out / "v" / "transfer.csv") as f:
            return {int(r["n_swimmers"]): r for r in csv.DictReader(f) if r["source"] == "one policy"}

    plain, head, views = one_policy(), one_policy("--sense-behind", "head"), one_policy("--compose-pair-views")
    for variant in (head, views):
        assert {k: variant[2][k] for k in ("ratio", "steps", "swimmer_ratios")} == {k: plain[2][k] for k in ("ratio", "steps", "swimmer_ratios")}
    ev = json.loads(run_main("marl.evaluate", str(anyn), "--deterministic", "--steps", "64", "--n-swimmers", "3", "--sense-behind", "head").stdout)
    assert ev["sense_behind"] == "head" and float(head[3]["ratio"]) == pytest.approx(ev["ratio_to_single"], rel=1e-6)

    bad = run("experiments/chain_transfer.py", "--policy", str(joint), "--counts", "2", "--out", str(out), check=False)
    assert bad.returncode != 0 and "--policy" in bad.stderr and "trained with 3 swimmers" in bad.stderr

    # Several policies (the seeds of one recipe): each replayed as marl.evaluate replays it;
    # one among them that cannot act at a length is refused by its folder.
    other = tmp_path / "anyn-s1"
    run_main("marl.train", "--mode", "ctde", "--share-actor", "true", "--swimmer-index", "false", "--sense-chain-ends", "true",
             "--seed", "1", "--out", other, *tiny)
    run("experiments/chain_transfer.py", "--policy", str(anyn), str(other), "--counts", "2", "3", "--steps", "64", "--out", str(out / "two"))
    with open(out / "two" / "transfer.csv") as f:
        two = [r for r in csv.DictReader(f) if r["source"] == "one policy"]
    assert sorted((r["run"], int(r["n_swimmers"])) for r in two) == sorted((str(d), m) for d in (anyn, other) for m in (2, 3))
    for r in two:
        if r["run"] == str(other):
            ev = json.loads(run_main("marl.evaluate", str(other), "--deterministic", "--steps", "64", "--n-swimmers", r["n_swimmers"]).stdout)
            assert float(r["ratio"]) == pytest.approx(ev["ratio_to_single"], rel=1e-6)
        else:
            assert float(r["ratio"]) == pytest.approx(float(plain[int(r["n_swimmers"])]["ratio"]), rel=1e-9)
    assert (out / "two" / "transfer.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = run("experiments/chain_transfer.py", "--policy", str(anyn), str(joint), "--counts", "2", "--out", str(out), check=False)
    assert bad.returncode != 0 and f"--policy {joint}:" in bad.stderr and "trained with 3 swimmers" in bad.stderr
    bad = run("experiments/chain_transfer.py", "--policy", str(joint), "--counts", "3", "--compose-pair-views", "--out", str(out), check=False)
    assert bad.returncode != 0 and "--sense-chain-ends true" in bad.stderr
    bad = run("experiments/chain_transfer.py", "--policy", str(anyn), "--counts", "9", "--out", str(out), check=False)
    assert bad.returncode != 0 and "[9]" in bad.stderr


# The Fig. 4 numbers that docs/RESULTS.md quotes (400 steps, smallest gap 6): a documentation
# pin, on top of the physics tests. The gap pattern repeats every 4-step cycle, so 40 steps
# give the same ratios. Tolerances: half a unit of the last quoted digit.
QUOTED_LONE_SPEED, LONE_SPEED_TOL = 0.04302, 0.5e-5
QUOTED_RATIOS, RATIO_TOL = {0: 1.144, 1: 0.852, 2: 0.861, 3: 1.300}, 0.5e-3


@pytest.mark.slow
def test_the_quoted_fig4_numbers_still_hold(tmp_path):
    run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40")
    with open(tmp_path / "phase_mismatch.csv") as f:
        rows = {int(r["lag_steps"]): r for r in csv.DictReader(f)}
    assert float(rows[-1]["mean_displacement_per_step"]) == pytest.approx(QUOTED_LONE_SPEED, abs=LONE_SPEED_TOL)
    for lag, ratio in QUOTED_RATIOS.items():
        assert float(rows[lag]["ratio_to_single"]) == pytest.approx(ratio, abs=RATIO_TOL), lag


def test_sb3_run_logs_checkpoints_resumes_and_refuses_other_settings(tmp_path, monkeypatch):
    """SB3 PPO on the project's env with marl.train's evaluation: a short run (Table 1 with a
    shorter rollout so that it takes seconds) logs one row per evaluation and writes best/last
    checkpoints (data only) and result.json; run again with more steps it resumes from last.pt; a
    different seed in the same folder is refused with the settings named."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import sb3_swimmers

    monkeypatch.setattr(sb3_swimmers, "TABLE1", {**sb3_swimmers.TABLE1, "n_steps": 256, "batch_size": 64, "n_epochs": 2})
    out = tmp_path / "sb3"
    res = sb3_swimmers.train("rust", 0, 512, out, eval_every=256, eval_steps=64, final_eval_steps=64)
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [int(r["steps"]) for r in rows] == [256, 512]
    assert {"best.pt", "last.pt", "state.json", "result.json"} <= {p.name for p in out.iterdir()}
    assert res["steps"] == 512 and res["best"]["steps"] == 64
    # The best checkpoint is the best evaluation's: its replay scores that evaluation's ratio.
    best = max(float(r["det_ratio_to_single"]) for r in rows)
    assert res["best"]["ratio_to_single"] == pytest.approx(best, abs=1e-12)
    res = sb3_swimmers.train("rust", 0, 768, out, eval_every=256, eval_steps=64, final_eval_steps=64)
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [int(r["steps"]) for r in rows] == [256, 512, 768] and res["steps"] == 768
    assert float(rows[2]["wall_s"]) >= float(rows[1]["wall_s"])
    # Each stretch names the code it ran (this checkout's commit).
    assert [c["from_steps"] for c in res["code"]] == [0, 512]
    assert all(c["commit"] == code_version()["commit"] for c in res["code"])
    with pytest.raises(ValueError, match="'seed': 0"):
        sb3_swimmers.train("rust", 1, 768, out, eval_every=256, eval_steps=64, final_eval_steps=64)
    # A resume reads data only: a crafted last.pt whose unpickling would run code is refused
    # and runs nothing.
    import os

    import torch

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"policy": Payload()}, out / "last.pt")
    with pytest.raises(ValueError, match="not a checkpoint of plain data"):
        sb3_swimmers.train("rust", 0, 1024, out, eval_every=256, eval_steps=64, final_eval_steps=64)
    assert not marker.exists()


@pytest.mark.slow
def test_time_to_learn_reads_marl_sb3_and_benchmarl_folders_alike(tmp_path):
    from marl.io import write_csv

    ours = tmp_path / "ours"
    ours.mkdir()
    (ours / "config.json").write_text(json.dumps({"mode": "ctde", "seed": 3, "total_steps": 1000, "preset": "default", "n_swimmers": 2}))
    write_csv(ours / "eval.csv", [{"frames": f, "det_ratio_to_single": r} for f, r in [(200, 1.0), (400, 1.06), (600, 1.02), (800, 1.21)]])
    write_csv(ours / "metrics.csv", [{"frames": 200 * k, "time_s": 60.0 * k} for k in range(1, 6)])
    (ours / "evaluation.json").write_text(json.dumps({"best": {"ratio_to_single": 1.23, "lag": 3}}))
    sb3 = tmp_path / "sb3"
    sb3.mkdir()
    (sb3 / "result.json").write_text(json.dumps({"settings": {"seed": 0, "total_steps": 2000}, "time_to": {
        "1.05": {"steps": 1500, "wall_s": 600.0}, "1.2": None}, "best": {"ratio_to_single": 1.1, "lag": 3}}))
    running = tmp_path / "bm"
    (running / "mappo_pair_mlp__abc").mkdir(parents=True)
    write_csv(running / "metrics.csv", [{"steps": 6000, "wall_s": 12.0, "det_ratio_to_single": 1.07}])
    out = tmp_path / "t.csv"
    r = run("experiments/time_to_learn.py", "--run", str(ours), "--sb3", str(sb3), "--benchmarl", str(running), "--csv", str(out))
    rows = list(csv.DictReader(out.open()))
    assert [x["method"] for x in rows] == ["marl.train ctde", "SB3 PPO (Table 1)", "BenchMARL MAPPO (running)"]
    assert (rows[0]["steps_to_1.05"], rows[0]["wall_to_1.05_s"], rows[0]["steps_to_1.2"], rows[0]["wall_to_1.2_s"]) == ("400", "120.0", "800", "240.0")
    assert (rows[1]["steps_to_1.05"], rows[1]["steps_to_1.2"], rows[1]["final_ratio"]) == ("1500", "", "1.1")
    assert (rows[2]["steps_to_1.05"], rows[2]["wall_to_1.05_s"], rows[2]["budget_steps"]) == ("6000", "12.0", "6000")
    assert "never within 2,000 steps" in r.stdout and "| marl.train ctde | 3 | 400 steps, 2.0 min | 800 steps, 4.0 min | 1.230 |" in r.stdout
    # --at: each run's last evaluation at or before that many steps ("-" where it had none).
    write_csv(sb3 / "metrics.csv", [{"steps": 400, "wall_s": 30.0, "det_ratio_to_single": 1.01}, {"steps": 1500, "wall_s": 600.0, "det_ratio_to_single": 1.06}])
    r = run("experiments/time_to_learn.py", "--run", str(ours), "--sb3", str(sb3), "--benchmarl", str(running), "--at", "500", "--csv", str(out))
    rows = list(csv.DictReader(out.open()))
    assert [(x["at_steps"], x["ratio_at"]) for x in rows] == [("500", "1.06"), ("500", "1.01"), ("500", "")]
    assert "evaluation at <= 500 steps |" in r.stdout and "| 1.230 | 1.060 |" in r.stdout and "| - | - |" in r.stdout
    bad = run("experiments/time_to_learn.py", "--run", str(ours), "--at", "0", check=False)
    assert bad.returncode == 2 and "--at must be a number of steps >= 1, got 0" in bad.stderr
    # A run stopped (SIGTERM) before its --total-steps was searched only as far as it trained.
    stopped = tmp_path / "stopped"
    stopped.mkdir()
    (stopped / "config.json").write_text(json.dumps({"mode": "centralized", "seed": 0, "total_steps": 6000}))
    write_csv(stopped / "eval.csv", [{"frames": 200, "det_ratio_to_single": 1.0}, {"frames": 400, "det_ratio_to_single": 1.07}])
    write_csv(stopped / "metrics.csv", [{"frames": 200 * k, "time_s": 60.0 * k} for k in range(1, 3)])
    r = run("experiments/time_to_learn.py", "--run", str(stopped), "--csv", str(out))
    (row,) = csv.DictReader(out.open())
    assert (row["budget_steps"], row["steps_to_1.05"], row["steps_to_1.2"]) == ("400", "400", "")
    assert "never within 400 steps" in r.stdout
    bad = run("experiments/time_to_learn.py", "--sb3", str(tmp_path / "nothing"), check=False)
    assert bad.returncode == 2 and "nothing" in bad.stderr


STARTS = sorted((ROOT / "experiments" / "starts").glob("anyn-pair-s*"))
STUDENTS = sorted((ROOT / "experiments" / "starts").glob("distilled-pair-s*"))  # marl.distill's
CHAIN_STUDENTS = sorted((ROOT / "experiments" / "starts").glob("pairwise-chain-s*"))  # marl.distill --lengths 2,3,4
TEACHERS = sorted((ROOT / "experiments" / "starts").glob("centralized-pair-s*"))  # the students' teachers
TRIO_STUDENTS = sorted((ROOT / "experiments" / "starts").glob("trio-chain-s*"))  # marl.distill of centralized agents at N = 3
CURRICULUM = sorted((ROOT / "experiments" / "starts").glob("chain-curriculum-s*"))  # ctde's defaults at N = 4 (best.pt)


def test_the_committed_teachers_replay_their_evaluation_and_swim_lag_3():
    """experiments/starts/centralized-pair-sS (the paper's agent on a pair, the students'
    teachers): each replays its best.pt's own deterministic evaluation (4,096 steps) from the
    paper's start and swims the lag-3 gait there, and labels a chain of three pairwise."""
    from marl.distill import Teacher
    from marl.evaluate import rollout, summarize
    from marl.policy import load_policy
    from marl.run_folder import load_checkpoint

    assert [p.name[-1] for p in TEACHERS] == list("01234"), TEACHERS
    for start in TEACHERS:
        saved = load_checkpoint(start / "best.pt")["eval"]
        actor, cfg, sc = load_policy(start / "best.pt")
        assert (cfg.mode, cfg.n_swimmers) == ("centralized", 2)
        ev = summarize(rollout(actor, cfg.mode, sc, saved["det_steps"], True), sc)
        assert ev["ratio_to_single"] == pytest.approx(saved["det_ratio_to_single"], rel=1e-6)
        assert ev["lag"] == 3 and ev["ratio_to_single"] > 1.14
        Teacher(start).check_length(3)


def test_the_committed_pair_starts_replay_their_evaluation_and_start_a_chain():
    """experiments/starts holds the pair runs that the chain screens continue (retraining them
    at another commit gives other actors): each replays its best.pt's deterministic evaluation
    from the paper's start at M = 2, acts for every swimmer of a chain of three, and is taken by
    --init-actor for the chain recipe of docs/RESULTS.md."""
    import torch

    from marl.env import parallel_env
    from marl.evaluate import rollout, summarize
    from marl.policy import load, load_policy
    from marl.run_folder import load_checkpoint
    from marl.train import initial_actor
    from marl.train_config import parse_args

    assert len(STARTS) == 5, STARTS
    for start in STARTS:
        saved = load_checkpoint(start / "best.pt")
        actor, cfg, sc = load_policy(start / "best.pt", 2)
        trace = rollout(actor, cfg.mode, sc, cfg.eval_steps, True)
        assert summarize(trace, sc)["ratio_to_single"] == pytest.approx(saved["eval"]["det_ratio_to_single"], rel=1e-6)
        chain = load(start, n_swimmers=3)
        env = parallel_env(**chain.env_config())
        obs, _ = env.reset(seed=0)
        assert set(chain.act(obs)) == set(env.agents) and len(env.agents) == 3
        flags = ["--mode", "ctde", "--n-swimmers", "3", "--train-lengths", "2,3", "--share-actor", "true", "--swimmer-index", "false",
                 "--sense-chain-ends", "true", "--critic-input", "neighbours", "--init-actor", str(start)]
        state = initial_actor(parse_args(flags).configs[0])
        assert all(torch.equal(state[k], v) for k, v in saved["actor"].items())


def test_the_committed_students_swim_their_teachers_lag_3_pair_from_the_paper_start():
    """experiments/starts/distilled-pair-sS (`marl.distill` of five centralized pairs): each
    replays its best round's whole-episode evaluation at M = 2 and swims the lag-3 gait there,
    as its teacher did; they start chain runs as the other starts do (checked above for those:
    the same actor settings)."""
    from marl.evaluate import rollout, summarize
    from marl.policy import load_policy
    from marl.run_folder import load_checkpoint

    assert len(STUDENTS) == 5, STUDENTS
    for start in STUDENTS:
        saved = load_checkpoint(start / "best.pt")
        actor, cfg, sc = load_policy(start / "best.pt")
        assert cfg.share_actor and not cfg.swimmer_index and cfg.sense_chain_ends and cfg.sense_neighbour_arms
        ev = summarize(rollout(actor, cfg.mode, sc, 16384, True), sc)
        assert ev["ratio_to_single"] == pytest.approx(saved["eval"]["det_ratio_to_single"], rel=1e-6)
        assert ev["lag"] == 3 and ev["steps"] == 16384 and ev["ratio_to_single"] > 1.18


def test_the_committed_chain_students_replay_their_chains_of_four():
    """experiments/starts/pairwise-chain-sS (`marl.distill --lengths 2,3,4` of the same five
    centralized pairs, labelled pairwise): each was distilled on chains of 2, 3 and 4, its config
    is the chain of four, and three of them swim it for the whole episode (docs/RESULTS.md). The
    fastest (0) replays its best round's whole episode there (ratio, smallest gap, no contact:
    every gap above d_lower), and the two that collide (1, 4) do so at their recorded step (the
    other two whole episodes cost ~10 s each and are left to that table)."""
    from marl.config import SwimmerConfig
    from marl.evaluate import rollout, summarize
    from marl.policy import load_policy
    from marl.run_folder import load_checkpoint

    assert [p.name[-1] for p in CHAIN_STUDENTS] == list("01234"), CHAIN_STUDENTS
    for start in CHAIN_STUDENTS:
        saved = load_checkpoint(start / "best.pt")["eval"]
        actor, cfg, sc = load_policy(start / "best.pt")
        assert sc.n_swimmers == 4 == int(saved["length"]) and cfg.share_actor and not cfg.swimmer_index
        whole = int(saved["det_steps"]) == 16384
        assert whole == (start.name[-1] in "023"), (start, saved["det_steps"])
        if start.name[-1] not in "014":
            continue
        ev = summarize(rollout(actor, cfg.mode, sc, 16384, True), sc)
        assert ev["ratio_to_single"] == pytest.approx(saved["det_ratio_to_single"], rel=1e-6)
        assert ev["steps"] == int(saved["det_steps"]) and ev["gap_min"] == pytest.approx(saved["det_gap_min"], rel=1e-6)
        assert (ev["gap_min"] > SwimmerConfig.d_lower) == whole


def test_the_committed_trio_students_replay_their_chains_of_three():
    """experiments/starts/trio-chain-sS (`marl.distill` of five centralized agents at N = 3:
    ctde's any-length actor, distilled on chains of three): student 1 swims the chain whole
    (16,384 steps, every gap above d_lower) and replays its best round there, student 4 collides
    at its recorded step (docs/RESULTS.md; the other whole episodes cost ~10 s each and are left
    to that table)."""
    from marl.config import SwimmerConfig
    from marl.evaluate import rollout, summarize
    from marl.policy import load_policy
    from marl.run_folder import load_checkpoint

    assert [p.name[-1] for p in TRIO_STUDENTS] == list("01234"), TRIO_STUDENTS
    for student, whole in ((TRIO_STUDENTS[1], True), (TRIO_STUDENTS[4], False)):
        saved = load_checkpoint(student / "best.pt")["eval"]
        actor, cfg, sc = load_policy(student / "best.pt")
        assert cfg.mode == "ctde" and sc.n_swimmers == 3 and cfg.share_actor and not cfg.swimmer_index
        got = summarize(rollout(actor, cfg.mode, sc, 16384, True), sc)
        assert got["ratio_to_single"] == pytest.approx(saved["det_ratio_to_single"], rel=1e-6)
        assert got["steps"] == int(saved["det_steps"]) and (got["steps"] == 16384) == whole
        assert (got["gap_min"] > SwimmerConfig.d_lower) == whole and (got["ratio_to_single"] > 1.2 or not whole)


def test_a_learned_pair_holds_its_own_gap_from_any_start_at_the_prescribed_gaits_speed_there(capsys):
    """`marl.evaluate --start-gap`: the committed pair start 4, replayed from every arm extended at
    gaps 6, 10 and 20, begins at that gap and settles at the same gaps each time (it holds them
    itself), and over the last quarter it moves at the speed of the prescribed lag-3 N-G pair
    whose smallest gap is the one it holds (`marl.strokes`): a cross-check of the replay's
    held ratio and gap range against the prescribed strokes. A start gap outside (d_lower,
    d_upper) is refused, naming it."""
    from marl.evaluate import main as evaluate_main
    from marl.evaluate import rollout, summarize
    from marl.policy import load_policy
    from marl.strokes import run_pair, single_swimmer_speed, start_gap_for_min

    actor, cfg, sc = load_policy(STARTS[4] / "best.pt", 2)
    held = {}
    for g0 in (6.0, 10.0, 20.0):
        trace = rollout(actor, cfg.mode, sc, 2048, True, start_gap=g0)
        assert trace["gaps"][0, 0, 0] == pytest.approx(g0)
        held[g0] = summarize(trace, sc)
        assert held[g0]["lag"] == 3 and held[g0]["steps"] == 2048
    mins = [h["gap_min"] for h in held.values()]
    assert max(mins) - min(mins) < 0.2, mins  # the same gaps from 6, 10 and 20
    assert min(mins) > 6.5, mins  # and not the yardstick's 6: from gap 6 it opens up
    h = held[20.0]
    travelled, _ = run_pair(3, start_gap_for_min(3, h["gap_min"], 400), 400)
    assert h["ratio_last_quarter"] == pytest.approx(travelled[-1] / 400 / single_swimmer_speed(), abs=2e-3)
    for bad in ("5", "70", "nan"):
        with pytest.raises(SystemExit) as e:
            evaluate_main([str(STARTS[4]), "--start-gap", bad, "--steps", "64"])
        err = capsys.readouterr().err
        assert e.value.code == 2 and "--start-gap must lie in (5, 70)" in err and f"got {float(bad)}" in err, err


@pytest.fixture(scope="module")
def exact_pair(tmp_path_factory):
    """The pair's exact solution on a coarse grid at a discount short enough to solve in
    seconds and long enough that its greedy policy approaches first (so its actions depend on
    the gap a reader decodes): exact_solution.py's JSON (a 1,000-step replay) and its npz."""
    out = tmp_path_factory.mktemp("exact")
    solved = json.loads(run("experiments/exact_solution.py", "--out", str(out), "--spacing", "0.5", "--gamma", "0.999", "--steps", "1000").stdout)
    assert solved["switch_step"] is not None and solved["switch_step"] > 50, "the greedy policy approaches first"
    return solved, out / "exact_values.npz"


def test_mixed_teachers_take_the_exact_solution_as_a_pair_agent(tmp_path, exact_pair):
    """experiments/mixed_teachers.py with exact_values.npz in a role: at M = 2 its controller
    is the exact solution's greedy policy itself, so its replay from the paper's start is
    exact_solution.py's own (the same approach, gaps and ratio; a discount short enough to
    solve in seconds on a coarse grid, long enough that the policy approaches, so its actions
    depend on the gap the controller decodes); the CLI drives a chain of three with it, and a
    missing file is refused naming it."""
    import importlib.util

    import torch

    from marl.evaluate import rollout, summarize
    from marl.train_config import swimmer_config

    solved, npz = exact_pair
    spec = importlib.util.spec_from_file_location("mixed_teachers", ROOT / "experiments" / "mixed_teachers.py")
    mixed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mixed)
    ex = mixed.pair_agent(npz)
    cfg = dataclasses.replace(ex.cfg, mode="ctde")
    sc = swimmer_config(cfg)
    with torch.no_grad():
        ev = summarize(rollout(mixed.mixed_controller(ex, ex, 2), cfg.mode, sc, 1000, True), sc)
    assert ev["steps"] == 1000 and ev["switch_step"] == solved["switch_step"]
    for k in ("ratio_to_single", "gap_min", "gap_max"):
        assert ev[k] == pytest.approx(solved[k], rel=1e-6), k
    chain = json.loads(run("experiments/mixed_teachers.py", "--body", str(npz), "--head", str(npz), "--steps", "300").stdout.strip().splitlines()[-1])
    assert chain["n_swimmers"] == 3 and 0 < chain["steps"] <= 300
    bad = run("experiments/mixed_teachers.py", "--body", str(tmp_path / "none.npz"), "--head", str(npz), check=False)
    assert bad.returncode == 2 and f"no exact solution at {tmp_path / 'none.npz'}" in bad.stderr, bad.stderr


def test_mixed_teachers_drive_the_head_from_one_agent_and_the_body_from_another():
    """experiments/mixed_teachers.py: the chain controller takes every swimmer's action from the
    body agent's pairwise labels but the head's, which is the head agent's (on random chain
    states of four); teacher 1 alone collides at its recorded step (539, a gap below d_lower),
    and with teacher 0's head the same body swims on past it; `--rank` puts teacher 0's own
    chain before teacher 1's, which it scores by the share of the replay it lasted; a run that
    is not a centralized pair, a chain too short to have a body, or --rank beside --body, is
    refused naming the bad value."""
    import importlib.util

    from marl.distill import Teacher
    from marl.torchrl_env import GROUP, SwimmerEnv
    from marl.train_config import swimmer_config

    spec = importlib.util.spec_from_file_location("mixed_teachers", ROOT / "experiments" / "mixed_teachers.py")
    mixed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mixed)
    body, head = Teacher(TEACHERS[1]), Teacher(TEACHERS[0])
    sc = swimmer_config(dataclasses.replace(body.cfg, n_swimmers=4, mode="ctde"))
    td = SwimmerEnv(batch_size=256, seed=3, joint_action=False, **dataclasses.asdict(sc)).reset()
    out = mixed.mixed_controller(body, head, 4)(td.select("state"))
    actions, own, other = out[GROUP, "action"].numpy(), body.act(td), head.act(td)
    assert np.array_equal(actions[:, :3], own[:, :3]) and np.array_equal(actions[:, 3], other[:, 3])
    assert (own[:, 3] != other[:, 3]).mean() > 0.1, "the two heads act differently"

    def replay(b, h):
        r = run("experiments/mixed_teachers.py", "--body", str(b), "--head", str(h), "--steps", "1000")
        return json.loads(r.stdout.strip().splitlines()[-1])

    alone = replay(TEACHERS[1], TEACHERS[1])
    assert alone["terminated"] and alone["steps"] == 539 and alone["gap_min"] < 5.0
    fixed = replay(TEACHERS[1], TEACHERS[0])
    assert not fixed["terminated"] and fixed["steps"] == 1000 and fixed["gap_min"] > 5.0
    # --rank: each agent's own chain, best first, a chain that ends early scored by the share it lasted.
    ranked = [json.loads(line) for line in run("experiments/mixed_teachers.py", "--rank", str(TEACHERS[1]), str(TEACHERS[0]),
                                                 "--steps", "1000").stdout.strip().splitlines()[-2:]]
    assert [r["agent"] for r in ranked] == [str(TEACHERS[0]), str(TEACHERS[1])]
    assert ranked[0]["steps"] == 1000 and ranked[0]["score"] == ranked[0]["ratio_to_single"]
    same = [k for k in alone if k not in ("body", "head")]
    assert {k: ranked[1][k] for k in same} == {k: alone[k] for k in same} and ranked[1]["score"] == pytest.approx(alone["ratio_to_single"] * 539 / 1000)
    # --mixed: every (body, head) chain, each row that chain's replay.
    mixed_rows = [json.loads(line) for line in run("experiments/mixed_teachers.py", "--rank", str(TEACHERS[1]), str(TEACHERS[0]), "--mixed",
                                                     "--steps", "1000").stdout.strip().splitlines()[-4:]]
    assert sorted((r["body"], r["head"]) for r in mixed_rows) == sorted((str(b), str(h)) for b in TEACHERS[:2] for h in TEACHERS[:2])
    by = {(r["body"], r["head"]): r for r in mixed_rows}
    assert {k: by[str(TEACHERS[1]), str(TEACHERS[0])][k] for k in same} == {k: fixed[k] for k in same}
    assert by[str(TEACHERS[1]), str(TEACHERS[1])]["steps"] == 539 and mixed_rows[-1]["score"] == min(r["score"] for r in mixed_rows)
    for args, needle in ((["--body", str(CHAIN_STUDENTS[0]), "--head", str(TEACHERS[0])], "a centralized pair agent is needed, got --mode ctde"),
                         (["--body", str(TEACHERS[0]), "--head", str(TEACHERS[0]), "--mixed"], "give those"),
                         (["--rank", str(TEACHERS[0]), str(CHAIN_STUDENTS[0])], "a centralized pair agent is needed, got --mode ctde"),
                         (["--rank", str(TEACHERS[0]), "--body", str(TEACHERS[0])], "give it without --body and --head"),
                         (["--body", str(TEACHERS[0])], "give --body and --head (a mixed chain), or --rank"),
                         (["--body", str(TEACHERS[0]), "--head", str(TEACHERS[0]), "--n-swimmers", "2"], "--n-swimmers must be an integer in [3, 64]")):
        bad = run("experiments/mixed_teachers.py", *args, check=False)
        assert bad.returncode == 2 and needle in bad.stderr, bad.stderr


def _exact_solution_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("exact_solution", ROOT / "experiments" / "exact_solution.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_exact_solution_of_a_chain_of_three_on_a_small_grid():
    """experiments/exact_solution.py for a chain of three, on a small non-uniform grid of both
    gaps: the step map (states set directly) is the env's own step from reset_one with the same
    gaps and arms; the bilinear interpolation is exact on an affine function of the gaps;
    at a short discount the compiled sweeps' V (modified policy iteration) is the Bellman fixed
    point (max_a Q = V, its greedy policy attaining it), the numpy sweeps' (the pair's solver)
    and plain value iteration's; lookahead from a grid
    point chooses the tabulated greedy action there; both replays run, and the middle swimmer,
    whose local view is the whole state, never meets a view that asks for two actions."""
    from marl import joint
    from marl.config import SwimmerConfig
    from marl.joint import arm_config, config_arms

    ex = _exact_solution_module()
    sc = SwimmerConfig(n_swimmers=3)
    grid = np.array([6.0, 7.5, 9.0, 12.0, 16.0, 21.0])
    reward, term, nxt_c, nxt_d = maps = ex.step_map(sc, grid)
    C, A, P = reward.shape
    assert (C, A, P) == (64, 26, 36) and nxt_d.shape == (C, A, P, 2)
    pts = ex.grid_points(grid, 3)
    rng = np.random.default_rng(0)
    picks = [(int(rng.integers(C)), int(rng.integers(A)), int(rng.integers(P))) for _ in range(40)]
    tb = sc.task_batch(len(picks), 0)
    for j, (c, a, p) in enumerate(picks):
        tb.reset_one(j, gaps=[float(g) for g in pts[p]], extended=config_arms(c, 3))
    res = tb.step(joint.decode(np.array([a for _, a, _ in picks]), 3))
    sel = tuple(np.array(picks).T)
    np.testing.assert_allclose(reward[sel], res.reward, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(term[sel], res.terminated)
    np.testing.assert_array_equal(nxt_c[sel], arm_config(res.state[:, :6].reshape(-1, 3, 2) > 0.5))
    np.testing.assert_allclose(nxt_d[sel], tb.gaps(), rtol=0, atol=1e-12)
    assert term.any() and not term.all(), "contact at the smallest gaps ends some steps, not all"

    idx, wt = ex.corners(nxt_d, grid)
    f = lambda g: 2.0 * g[..., 0] - 3.0 * g[..., 1] + 1.0  # noqa: E731
    np.testing.assert_allclose((wt * f(pts)[idx]).sum(-1), f(np.clip(nxt_d, grid[0], grid[-1])), rtol=0, atol=1e-9)
    np.testing.assert_allclose(wt.sum(-1), 1.0, rtol=0, atol=1e-12)

    gamma = 0.95
    V, pi, sweeps, bound, changed = ex.chain_value_iteration(*maps, grid, gamma, tol=1e-9, check=50)
    assert sweeps >= 100 and bound < 1e-9 and changed == 0
    Q = ex.q_values(reward, term, nxt_c, idx, wt, V, gamma)
    np.testing.assert_allclose(Q.max(axis=1), V, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.take_along_axis(Q, pi[:, None], 1)[:, 0], V, rtol=0, atol=1e-8)
    V_np, pi_np, _ = ex.value_iteration(*maps, grid, gamma)  # the pair's numpy sweeps, run to their own tolerance
    np.testing.assert_allclose(V, V_np, rtol=0, atol=1e-8)
    V_vi, *_ = ex.chain_value_iteration(*maps, grid, gamma, tol=1e-9, check=50, modified=False)
    np.testing.assert_allclose(V_vi, V, rtol=0, atol=1e-8)  # plain value iteration, every sweep a Bellman sweep
    with pytest.raises(ValueError, match="check must be at least 2 sweeps, got 1"):
        ex.chain_value_iteration(*maps, grid, gamma, check=1)

    # Lookahead from a grid point is the tabulated greedy choice there (up to near-ties).
    choose = ex.lookahead_policy(sc, V, grid, gamma)
    top2 = np.sort(Q, axis=1)[:, -2:]
    for c, _, p in picks:
        if top2[c, 1, p] - top2[c, 0, p] > 1e-9:
            assert choose(c, pts[p]) == pi[c, p], (c, p)
    for act in (choose, ex.nearest_point_policy(pi, grid)):
        out = ex.replay(sc, act, grid, 200, gamma)
        assert 0 < out["steps"] <= 200 and len(out["gap_min"]) == 2 and len(out["lags"]) == 2
        front, middle, rear = out["local_view_conflicts"][::-1]
        assert middle == 0.0 and 0.0 <= front <= 1.0 and 0.0 <= rear <= 1.0


def test_exact_solution_of_the_pair_keeps_its_promise(tmp_path):
    """The pair's greedy policy, replayed through the env from the paper's start, earns the
    discounted return that V promises there (grid 0.5, discount 0.999: 8,192 steps leave
    0.999^8192 < 3e-4 of it out), approaching first."""
    fine = json.loads(run("experiments/exact_solution.py", "--out", str(tmp_path), "--spacing", "0.5",
                          "--gamma", "0.999", "--steps", "8192").stdout)
    assert fine["discounted_return"] == pytest.approx(fine["V_paper_start"], rel=5e-3)
    assert fine["switch_step"] is not None and fine["ratio_to_single"] > 1.2


def test_local_view_conflicts_count_views_that_ask_for_two_actions():
    """The decentralization check of the chain's exact solution: swimmer 0 (the rear) sees its
    own and swimmer 1's arms and gap 1 only, so two steps that differ in gap 2 alone are one
    view to it; where it acts differently on them, both steps conflict (and the front's
    likewise with gap 2)."""
    ex = _exact_solution_module()
    arms = np.zeros((4, 3, 2), bool)
    cells = np.array([[1, 2], [1, 5], [3, 2], [3, 5]])  # gap cells; steps 0, 1 differ in gap 2 only
    codes = np.array([[1, 0, 0], [2, 0, 0], [1, 0, 1], [1, 0, 2]])
    rear, middle, front = ex.local_conflicts(arms, cells, codes)
    assert rear == 0.5  # steps 0 and 1: one view, actions 1 and 2
    assert middle == 0.0  # it sees both gaps: four views
    assert front == 1.0  # it sees gap 2 only: steps 0, 2 (cell 2) and 1, 3 (cell 5) each act twice


def test_exact_solution_refuses_what_it_cannot_solve_and_a_chains_solution_is_no_pair_agent(tmp_path):
    """exact_solution.py refuses a chain of four, a coarse grid that starts below the paper's
    gap and a soft bound below d_lower, naming the value; a chain's exact_values.npz is refused
    by mixed_teachers.py and compare_exact.py, which take the pair's, and one solved without
    the paper's soft band by compare_exact.py, which judges runs on the paper's reward."""
    four = run("experiments/exact_solution.py", "--out", str(tmp_path), "--n-swimmers", "4", check=False)
    assert four.returncode == 2 and "--n-swimmers must be 2 or 3, got 4" in four.stderr, four.stderr
    low = run("experiments/exact_solution.py", "--out", str(tmp_path), "--n-swimmers", "3", "--coarse-from", "15", check=False)
    assert low.returncode == 2 and "--coarse-from must lie between" in low.stderr and "got 15.0" in low.stderr, low.stderr
    soft = run("experiments/exact_solution.py", "--out", str(tmp_path), "--d-soft", "4", check=False)
    assert soft.returncode == 2 and "--d-soft must lie in [d_lower 5" in soft.stderr and "got 4.0" in soft.stderr, soft.stderr
    npz = tmp_path / "chain.npz"
    grid = np.arange(5.5, 8.0, 0.5)
    np.savez(npz, grid=grid, V=np.zeros((64, 5, 5)), policy=np.zeros((64, 5, 5), int), gamma=0.9997, n_swimmers=3)
    mixed = run("experiments/mixed_teachers.py", "--body", str(npz), "--head", str(npz), "--steps", "10", check=False)
    assert mixed.returncode == 2 and f"{npz} is the exact solution of a chain of 3" in mixed.stderr, mixed.stderr
    judged = run("experiments/compare_exact.py", str(ROOT / "experiments" / "starts" / "centralized-pair-s0"), "--checkpoint", "best.pt", "--exact", str(npz), check=False)
    assert judged.returncode == 2 and f"{npz} is the exact solution of a chain of 3" in judged.stderr, judged.stderr
    banded = tmp_path / "no-band.npz"
    np.savez(banded, grid=grid, V=np.zeros((16, 5)), policy=np.zeros((16, 5), int), gamma=0.9997, n_swimmers=2, d_soft=5.0)
    judged = run("experiments/compare_exact.py", str(ROOT / "experiments" / "starts" / "centralized-pair-s0"), "--checkpoint", "best.pt", "--exact", str(banded), check=False)
    assert judged.returncode == 2 and "solves a task with d_soft 5: runs are judged on the paper's reward (d_soft 6)" in judged.stderr, judged.stderr


def _exact_students_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("exact_students", ROOT / "experiments" / "exact_students.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_exact_students_label_each_swimmer_from_the_solutions_table_at_the_env_state():
    """experiments/exact_students.py's teacher reads the chain's arm configuration and each
    gap's nearest grid point off the env's own joint state: chains of three set to known arms
    and gaps (on a non-uniform grid, a third of the way from one point to the next or past the
    last) get, swimmer by swimmer, the codes `marl.joint` gives the table's entry there (a table
    of random joint actions, so any misread index or swapped gap shows); it labels its own
    length only, and a task of another discount is refused naming both."""
    import torch  # noqa: F401 (the env's tensordicts)

    from marl import joint
    from marl.joint import config_arms
    from marl.torchrl_env import SwimmerEnv
    from marl.train_config import TrainConfig, swimmer_config

    mod = _exact_students_module()
    grid = np.array([6.0, 8.0, 10.0, 14.0, 20.0, 30.0, 50.0])
    gen = np.random.default_rng(4)
    policy = gen.integers(0, joint.n_joint_actions(3), size=(64, len(grid), len(grid)))
    import io as _io
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        npz = Path(d) / "exact_values.npz"
        buf = _io.BytesIO()
        np.savez(buf, grid=grid, V=np.zeros(policy.shape), policy=policy, gamma=0.9997, n_swimmers=3, d_soft=6.0)
        npz.write_bytes(buf.getvalue())
        teacher = mod.ExactTeacher(npz)
        with pytest.raises(ValueError, match="the task's gamma is 0.999 but .* solves gamma 0.9997"):
            mod.ExactTeacher(npz, TrainConfig(gamma=0.999))
    assert teacher.n_swimmers == 3 and teacher.cfg.n_swimmers == 3
    with pytest.raises(ValueError, match="--lengths holds 4: the exact solution at .* is of 3 swimmers"):
        teacher.check_length(4)
    sc = swimmer_config(teacher.cfg)
    env = SwimmerEnv(batch_size=1, seed=0, joint_action=False, **dataclasses.asdict(sc))
    steps = np.diff(np.append(grid, 80.0))
    for _ in range(40):
        c = int(gen.integers(64))
        i, j = gen.integers(len(grid), size=2)
        gaps = [grid[i] + steps[i] / 3 if i < len(grid) - 1 else 60.0, grid[j] + steps[j] / 3 if j < len(grid) - 1 else 60.0]
        td = env.reset_to(gaps=gaps, extended=[list(a) for a in config_arms(c, 3)])
        assert np.array_equal(teacher.act(td), joint.decode(policy[c, i, j], 3)[None]), (c, i, j)


def test_exact_students_replay_the_solution_and_distil_it_into_an_any_length_actor(tmp_path, exact_pair):
    """The exact solution of a pair as experiments/exact_students.py's teacher: driving the
    pair itself it replays exact_solution.py's greedy policy from the paper's start (the same
    approach, gaps and ratio), and the CLI distils it into ctde's any-length actor (a run
    folder that names its teacher, senses every neighbour behind and acts in a chain of
    three); a decentralized run's task is taken; a missing solution and a task of another
    discount are refused naming them."""
    from marl.policy import load
    from marl.run_folder import read_config

    solved, npz = exact_pair
    mod = _exact_students_module()
    teacher = mod.ExactTeacher(npz)
    assert teacher.cfg.gamma == 0.999 and teacher.n_swimmers == 2
    ev = mod.replay(teacher, 1000)
    assert ev["steps"] == 1000 and ev["switch_step"] == solved["switch_step"]
    for k in ("ratio_to_single", "gap_min", "gap_max"):
        assert ev[k] == pytest.approx(solved[k], rel=1e-6), k

    out = tmp_path / "student"
    printed = json.loads(run("experiments/exact_students.py", str(npz), "--out", str(out), "--rounds", "2", "--steps", "32", "--n-envs", "8",
                             "--eval-steps", "200").stdout.strip().splitlines()[-1])
    assert printed["teacher"]["steps"] == 200 and printed["student_best_round"]["round"] in (0, 1)
    assert (out / "teacher_gait.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    trio = read_config(ROOT / "experiments" / "starts" / "trio-chain-s0")  # a ctde run's task (a shared actor, neighbours' critic)
    taught = _exact_students_module().ExactTeacher(npz, dataclasses.replace(trio, gamma=0.999, d_soft=6.0))
    assert (taught.cfg.reset_gap_high, taught.cfg.train_gap_bound, taught.cfg.n_swimmers) == (trio.reset_gap_high, trio.train_gap_bound, 2)
    assert json.loads((out / "teacher.json").read_text())["teacher"] == str(npz)
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["mode"], cfg["share_actor"], cfg["swimmer_index"], cfg["gamma"]) == ("ctde", True, False, 0.999)
    with open(out / "distill.csv") as f:
        assert [int(r["round"]) for r in csv.DictReader(f)] == [0, 1]
    from marl.env import parallel_env

    chain = load(out, n_swimmers=3)
    env = parallel_env(**chain.env_config())
    obs, _ = env.reset(seed=0)
    assert env.num_agents == 3 and set(chain.act(obs)) == set(env.agents)
    for args, needle in (([str(tmp_path / "none.npz")], f"no exact solution at {tmp_path / 'none.npz'}"),
                         ([str(npz), "--task", str(ROOT / "experiments" / "starts" / "trio-chain-s0")],
                          "the task's gamma is 0.9997 but")):
        bad = run("experiments/exact_students.py", *args, "--out", str(tmp_path / "x"), check=False)
        assert bad.returncode == 2 and needle in bad.stderr, bad.stderr


def test_the_students_of_the_chains_optimum_pass_the_catch_up_and_hold_a_gait_past_the_prescribed_chains():
    """The committed students of the chain of three's exact optimum (experiments/starts/
    exact-chain-sS, experiments/exact_students.py): ctde's any-length actor, replayed from the
    paper's start past the catch-up of the front swimmer (~3,200 steps, where DAgger's early
    rounds collided) without contact, the front swimmer going ahead as the optimum's does (to
    gap 40) but no further than 45, and over the last quarter faster than the best prescribed chain of
    three (lags 0, 3: `marl.strokes.best_prescribed`) by 0.02."""
    from marl.config import SwimmerConfig
    from marl.evaluate import rollout, summarize
    from marl.policy import load_policy
    from marl.strokes import best_prescribed

    students = sorted((ROOT / "experiments" / "starts").glob("exact-chain-s*"))
    assert [p.name[-1] for p in students] == list("01234"), students
    _, prescribed = best_prescribed(3)
    actor, cfg, sc = load_policy(students[1] / "best.pt")
    assert (cfg.mode, sc.n_swimmers, cfg.share_actor, cfg.swimmer_index, cfg.d_soft) == ("ctde", 3, True, False, 5.0)
    trace = rollout(actor, cfg.mode, sc, 5000, True)
    got, gaps = summarize(trace, sc), trace["gaps"][:, 0]  # every step's gaps, (T + 1, N - 1)
    assert got["steps"] == 5000 and gaps.min() > SwimmerConfig.d_lower and 30.0 < gaps[:, 1].max() < 45.0
    assert got["ratio_last_quarter"] > prescribed + 0.02, (got["ratio_last_quarter"], prescribed)


def test_the_committed_curriculum_chains_are_one_policy_for_any_length():
    """experiments/starts/chain-curriculum-sS (ctde's defaults at N = 4, the chain curriculum,
    best.pt): each is the shared any-length actor trained on chains of 2, 3 and 4 from the
    best chain its four pairs make (ranking.json); `marl.policy.load` acts with it for every
    swimmer of a chain of 8, and seed 0 replays its whole-episode evaluation at N = 4 (every
    gap above d_lower; the other lengths and seeds are docs/RESULTS.md's table)."""
    from marl.config import SwimmerConfig
    from marl.env import parallel_env
    from marl.evaluate import rollout, summarize
    from marl.policy import load, load_policy
    from marl.run_folder import load_checkpoint
    from marl.train_config import lengths_of

    assert [p.name[-1] for p in CURRICULUM] == list("01234"), CURRICULUM
    for start in CURRICULUM:
        _, cfg, sc = load_policy(start / "best.pt")
        assert (cfg.mode, sc.n_swimmers, cfg.pair_candidates, lengths_of(cfg)) == ("ctde", 4, 4, (2, 3, 4))
        assert cfg.share_actor and not cfg.swimmer_index
        ranking = json.loads((start / "ranking.json").read_text())
        assert ranking["n_swimmers"] == 4 and len(ranking["chains"]) == 16
        scores = [r["score"] for r in ranking["chains"]]
        assert scores == sorted(scores, reverse=True)
        chain = load(start, n_swimmers=8)
        env = parallel_env(**chain.env_config())
        obs, _ = env.reset(seed=0)
        assert set(chain.act(obs)) == set(env.agents) and len(env.agents) == 8
    saved = load_checkpoint(CURRICULUM[0] / "best.pt")["eval"]
    actor, cfg, sc = load_policy(CURRICULUM[0] / "best.pt")
    ev = summarize(rollout(actor, cfg.mode, sc, 16384, True), sc)
    assert ev["ratio_to_single"] == pytest.approx(saved["det_ratio_n4"], rel=1e-6) and ev["steps"] == 16384 == int(saved["det_steps_n4"])
    assert ev["gap_min"] > SwimmerConfig.d_lower and ev["ratio_to_single"] > 1.2



@pytest.mark.slow
def test_chain_transfer_names_the_run_whose_replay_fails(tmp_path):
    """A --trained run whose best.pt is damaged is named as --trained (not blamed on --policy),
    in one line, without a traceback; so is a --trained folder whose config is not a config."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(ROOT / "experiments" / "starts" / "centralized-pair-s0", bad)
    (bad / "best.pt").write_bytes(b"not a checkpoint")
    args = ["experiments/chain_transfer.py", "--policy", str(ROOT / "experiments" / "starts" / "anyn-pair-s0"), "--counts", "2",
            "--steps", "8", "--out", str(tmp_path / "out")]
    r = run(*args, "--trained", str(bad), check=False)
    error = [line for line in r.stderr.splitlines() if ": error: " in line]
    assert r.returncode == 2 and len(error) == 1 and error[0].startswith(f"chain_transfer.py: error: --trained {bad}: "), r.stderr
    assert "Traceback" not in r.stderr
    (bad / "config.json").write_text("{}")
    r = run(*args, "--trained", str(bad), check=False)
    assert r.returncode == 2 and f"--trained {bad}: " in r.stderr and "Traceback" not in r.stderr, r.stderr
