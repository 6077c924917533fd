"""`marl.study`: a tiny grid on a local Ray instance, its folder, resumption and failures."""

import csv
import dataclasses
import json

import pytest

TINY = ["--total-steps", "2048", "--steps-per-update", "1024", "--n-envs", "16", "--epochs", "1", "--eval-every", "1024",
        "--eval-steps", "64", "--eval-episodes", "1", "--compile", "false", "--final-eval-steps", "100"]


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_a_tiny_study_writes_its_folder_resumes_and_reports_failures(tmp_path, run_main):
    pytest.importorskip("ray")  # the study extra; .ci/run installs it
    out = tmp_path / "study"
    args = ["--modes", "centralized", "ctde", "--seeds", "0-1", "--cpus", "2", "--group-size", "2", "--out", out, *TINY]
    r = run_main("marl.study", *args)
    rows = _rows(out / "study.csv")
    assert [(x["mode"], x["seed"]) for x in rows] == [("centralized", "0"), ("centralized", "1"), ("ctde", "0"), ("ctde", "1")]
    for x in rows:
        assert x["status"] == "done" and x["frames"] == "2048", x
        # The study's ratios are marl.evaluate's replays of best.pt and last.pt.
        for ck, key in (("best.pt", "best_ratio"), ("last.pt", "final_ratio")):
            ev = json.loads(run_main("marl.evaluate", out / "runs" / x["run"], "--deterministic", "--steps", "100", "--checkpoint", ck).stdout)
            assert float(x[key]) == pytest.approx(ev["ratio_to_single"], rel=1e-9, abs=1e-12), (x["run"], ck)
            if ck == "best.pt":
                assert float(x["best_held"]) == pytest.approx(ev["ratio_last_quarter"], rel=1e-9, abs=1e-12), x["run"]
        assert 0 < int(x["best_steps"]) <= 100 and x["best_terminated"] in ("True", "False")  # --final-eval-steps 100
        assert int(x["best_steps"]) == 100 or x["best_terminated"] == "True"  # a replay ends early only by termination
        run = out / "runs" / x["run"]
        for f in ("config.json", "provenance.json", "metrics.csv", "eval.csv", "best.pt", "last.pt", "evaluation.json"):
            assert (run / f).is_file(), f
        cfg = json.loads((run / "config.json").read_text())
        assert (cfg["mode"], cfg["seed"], cfg["total_steps"]) == (x["mode"], int(x["seed"]), 2048)
        ev = json.loads((run / "evaluation.json").read_text())
        assert ev["best"]["checkpoint"] == "best.pt" and ev["final"]["checkpoint"] == "last.pt"
        assert float(x["best_ratio"]) == pytest.approx(ev["best"]["ratio_to_single"])
        assert x["commit"] == json.loads((run / "provenance.json").read_text())["stretches"][0]["commit"]
    summary = _rows(out / "summary.csv")
    assert [(s["mode"], s["runs"], s["done"]) for s in summary] == [("centralized", "2", "2"), ("ctde", "2", "2")]
    for s in summary:
        ratios = [float(x["best_ratio"]) for x in rows if x["mode"] == s["mode"]]
        assert float(s["ratio_min"]) == min(ratios) and float(s["ratio_max"]) == max(ratios)
        assert float(s["ratio_median"]) == pytest.approx(sum(ratios) / 2)
        held = [float(x["best_held"]) for x in rows if x["mode"] == s["mode"]]
        assert float(s["held_median"]) == pytest.approx(sum(held) / 2)
    assert "commit" in (out / "summary.md").read_text()
    assert (out / "ratio_n2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "centralized" in r.stdout

    # Again: finished runs are kept as they are; a run whose last.pt is damaged (its replay
    # fails) is retried once and reported, and the others stay done.
    kept = {x["run"]: (out / "runs" / x["run"] / "last.pt").stat().st_mtime_ns for x in rows}
    broken = out / "runs" / "ctde-n2-s1"
    (broken / "evaluation.json").unlink()
    (broken / "last.pt").write_bytes(b"not a checkpoint")
    r = run_main("marl.study", *args, check=False)
    assert r.returncode == 1
    again = {x["run"]: x for x in _rows(out / "study.csv")}
    assert again["ctde-n2-s1"]["status"] == "failed" and "last.pt is" in again["ctde-n2-s1"]["error"], again["ctde-n2-s1"]
    assert "3 runs already done, 1 to run in 1 groups" in r.stderr
    for name, mtime in kept.items():
        if name != "ctde-n2-s1":
            assert again[name]["status"] == "done"
            assert (out / "runs" / name / "last.pt").stat().st_mtime_ns == mtime, f"{name} was trained again"
    # --report: the tables of what is finished, nothing trained (the broken run stays broken).
    (out / "summary.csv").unlink()
    r = run_main("marl.study", *args, "--report")
    assert (broken / "last.pt").read_bytes() == b"not a checkpoint"
    report = {x["run"]: x for x in _rows(out / "study.csv")}
    assert report["ctde-n2-s1"]["status"] == "not finished" and report["ctde-n2-s0"]["status"] == "done"
    summary = {s["mode"]: s for s in _rows(out / "summary.csv")}
    assert [(s["runs"], s["done"]) for s in summary.values()] == [("2", "2"), ("2", "1")]
    assert float(summary["ctde"]["ratio_median"]) == pytest.approx(float(report["ctde-n2-s0"]["best_ratio"]))
    # --report --markdown: README's headline table, one row per (N, mode), every finished seed,
    # from study.csv's numbers (the table is printed, the summary is not).
    md = run_main("marl.study", *args, "--report", "--markdown").stdout.strip().splitlines()
    assert md[0].startswith("| N | mode | ratio, seed by seed | median |") and len(md) == 4, md
    cells = {line.split(" | ")[1]: line.split(" | ") for line in md[2:]}
    seed = lambda x: f"{float(x['best_ratio']):.3f}" + (f" (ends at {x['best_steps']})" if x["best_terminated"] == "True" else "")
    assert cells["centralized"][2] == " / ".join(seed(report[f"centralized-n2-s{s}"]) for s in (0, 1)), cells
    assert cells["ctde"][2] == seed(report["ctde-n2-s0"]), cells  # the finished seed only
    assert cells["ctde"][-1].strip(" |") == report["ctde-n2-s0"]["commit"][:7]
    bad = run_main("marl.study", *args, "--markdown", check=False)
    assert bad.returncode == 2 and "add --report" in bad.stderr
    # Damaged files of finished runs: --report names each run's damage in its row and goes on.
    from marl import study

    damage = {"centralized-n2-s0/evaluation.json": "{not json", "centralized-n2-s1/provenance.json": "[]",
              "ctde-n2-s0/metrics.csv": "frames,time_s\nmany,x\n"}
    kept = {name: (out / "runs" / name).read_bytes() for name in damage}
    for name, text in damage.items():
        (out / "runs" / name).write_text(text)
    r = run_main("marl.study", *args, "--report")
    assert "Traceback" not in r.stderr
    damaged = {x["run"]: x for x in _rows(out / "study.csv")}
    assert list(_rows(out / "study.csv")[0]) == list(study.ROW_KEYS)
    for name in ("centralized-n2-s0", "centralized-n2-s1", "ctde-n2-s0"):
        assert damaged[name]["status"] == "damaged" and str(out / "runs" / name) in damaged[name]["error"], damaged[name]
    for name, data in kept.items():  # repaired: the study goes on below
        (out / "runs" / name).write_bytes(data)
    r = run_main("marl.study", *args, "--report")
    assert "ctde" in r.stdout
    r = run_main("marl.study", "--modes", "ctde", "--out", tmp_path / "none", "--report", check=False)
    assert r.returncode == 2 and "no study" in r.stderr and not (tmp_path / "none").exists()
    # A larger budget continues every run from its last.pt (a finished Tune trial would not).
    r = run_main("marl.study", "--modes", "centralized", "--seeds", "0-1", "--cpus", "2", "--out", out, *TINY[:0],
                 "--total-steps", "3072", *TINY[2:])
    more = {x["run"]: x for x in _rows(out / "study.csv")}
    assert all(more[f"centralized-n2-s{s}"]["frames"] == "3072" for s in (0, 1))
    assert [s["from_frames"] for s in json.loads((out / "runs" / "centralized-n2-s0" / "provenance.json").read_text())["stretches"]] == [0, 2048]


def test_a_studys_seeds_are_shared_out_over_its_cpus_the_costliest_groups_first():
    """By default every group trains on one CPU and thread, each cell's seeds split into as
    many groups as there are CPUs, as evenly as they go; the groups run decentralized modes
    and more swimmers first, so that a cheap group, not a costly one, ends the study."""
    from marl.study import parse_study_args

    def layout(*argv):
        args, _, _, groups = parse_study_args(["--modes", "centralized", "ctde", "--seeds", "0-4", *argv])
        return args.cpus_per_group, [(g["mode"], g["n_swimmers"], g["seeds"]) for g in groups]

    assert layout("--cpus", "2") == (1, [("ctde", 2, [0, 1, 2]), ("ctde", 2, [3, 4]), ("centralized", 2, [0, 1, 2]), ("centralized", 2, [3, 4])])
    assert layout("--cpus", "8")[1] == [("ctde", 2, [s]) for s in range(5)] + [("centralized", 2, [s]) for s in range(5)]
    assert layout("--cpus", "2", "--cpus-per-group", "2")[1] == [("ctde", 2, [0, 1, 2, 3, 4]), ("centralized", 2, [0, 1, 2, 3, 4])]
    _, groups = layout("--cpus", "2", "--group-size", "5", "--n-swimmers", "2", "3")
    assert [(m, n) for m, n, _ in groups] == [("ctde", 3), ("centralized", 3), ("ctde", 2), ("centralized", 2)]


def test_study_arguments_are_checked_before_anything_runs(tmp_path, run_main):
    from marl.study import parse_seeds

    assert parse_seeds(["0-2", "5,1"]) == [0, 1, 2, 5]
    for bad, needle in ((["--seeds", "a-b"], "a-b"), (["--modes", "qmix"], "qmix"), (["--seed", "3"], "--seed"),
                        (["--learning-rate", "-1"], "-1"), (["--seeds", "4-2"], "4-2"), (["--group-size", "0"], "--group-size")):
        r = run_main("marl.study", "--out", tmp_path / "s", *bad, check=False)
        assert r.returncode == 2 and needle in r.stderr, (bad, r.stderr)
        assert r.stderr.startswith("python -m marl.study: error:"), "errors name the study's command"
    assert not (tmp_path / "s").exists()


def test_a_run_row_gives_the_replays_length_and_the_steps_and_wall_time_of_the_first_evaluation_at_each_level(tmp_path):
    from marl.io import write_csv
    from marl.study import run_row
    from marl.train_config import TrainConfig

    evals = [(200, 1.01), (400, 1.07), (600, 1.04), (800, 1.21)]
    write_csv(tmp_path / "eval.csv", [{"frames": f, "det_ratio_to_single": r} for f, r in evals])
    write_csv(tmp_path / "metrics.csv", [{"frames": 200 * k, "time_s": 10.0 * k + 1} for k in range(1, 6)])
    replay = {"ratio_to_single": 1.09, "ratio_last_quarter": 1.12, "lag": [3, 3], "gap_min": 8.3, "gap_max": 70.0, "steps": 6885, "terminated": True}
    (tmp_path / "evaluation.json").write_text(json.dumps({"best": replay, "final": {**replay, "steps": 16384, "terminated": False}}))
    row = run_row("ctde-n2-s0", TrainConfig(mode="ctde"), tmp_path, "done")
    assert (row["best_ratio"], row["best_lag"], row["best_steps"], row["best_terminated"]) == (1.09, "3;3", 6885, True)
    assert row["best_held"] == 1.12
    assert (row["final_steps"], row["final_terminated"]) == (16384, False)
    assert (row["first_1.05"], row["wall_to_1.05_s"]) == (400, 21.0)
    assert (row["first_1.2"], row["wall_to_1.2_s"]) == (800, 41.0)
    assert (row["frames"], row["wall_time_s"]) == (1000, 51.0)
    write_csv(tmp_path / "eval.csv", [{"frames": f, "det_ratio_to_single": 1.0} for f, _ in evals])
    row = run_row("ctde-n2-s0", TrainConfig(mode="ctde"), tmp_path, "done")
    assert row["first_1.05"] is None and row["wall_to_1.05_s"] is None  # never got there


def test_each_run_of_a_study_trains_to_its_own_budget_and_a_run_stopped_in_its_curriculum_resumes(tmp_path):
    """The cells of one study differ in total_steps where a preset sets it (ctde's chain
    curriculum at N >= 3: 1e6 PPO steps; the pair's defaults: 6e6): a stopped run resumes to
    its own config's budget, not to another cell's; a chain run stopped before its PPO (no
    last.pt, a curriculum folder) resumes rather than starting afresh, which marl.train refuses."""
    from marl import curriculum
    from marl.io import write_csv
    from marl.run_folder import save_checkpoint
    from marl.study import parse_study_args, train_commands

    _, flags, grid, _ = parse_study_args(["--modes", "centralized", "ctde", "--seeds", "0-2", "--n-swimmers", "2", "3"])
    cfgs = dict(grid)
    assert (cfgs["centralized-n2-s0"].total_steps, cfgs["ctde-n3-s0"].total_steps) == (6_000_000, 1_000_000)
    runs = tmp_path / "runs"

    def stopped(name, frames, saved=None):
        """A run stopped at `frames` steps by metrics.csv, at `saved` by last.pt."""
        d = runs / name
        d.mkdir(parents=True)
        write_csv(d / "metrics.csv", [{"frames": frames, "time_s": 1.0}])
        save_checkpoint(d / "last.pt", {"config": dataclasses.asdict(cfgs[name]), "actor": {}, "frames": frames if saved is None else saved})
        return d

    group = {"mode": "ctde", "n_swimmers": 3, "seeds": [0, 1, 2]}
    names = [f"ctde-n3-s{s}" for s in group["seeds"]]
    dirs = [stopped(names[0], 524_288), runs / names[1], stopped(names[2], 1_015_808)]
    curriculum.folder(dirs[1]).mkdir(parents=True)  # stopped while training its pairs
    commands = train_commands(group, [cfgs[n] for n in names], dirs, flags, runs)
    assert commands == [["--resume", str(dirs[0]), "--total-steps", "1000000"], ["--resume", str(dirs[1]), "--total-steps", "1000000"]]

    group = {"mode": "centralized", "n_swimmers": 2, "seeds": [0, 1, 2]}
    names = [f"centralized-n2-s{s}" for s in group["seeds"]]
    dirs = [stopped(names[0], 524_288), stopped(names[1], 524_288), runs / names[2]]
    commands = train_commands(group, [cfgs[n] for n in names], dirs, flags, runs)
    assert commands == [["--resume", str(dirs[0]), str(dirs[1]), "--total-steps", "6000000"],
                        [*flags, "--mode", "centralized", "--n-swimmers", "2", "--seeds", "2", "--out", str(runs)]]

    # Killed between two writes, metrics.csv stands an update ahead of last.pt: the run
    # resumes from last.pt's step, apart from one whose last.pt is at the new update.
    group = {"mode": "ctde", "n_swimmers": 2, "seeds": [0, 1, 2]}
    names = [f"ctde-n2-s{s}" for s in group["seeds"]]
    dirs = [stopped(names[0], 524_288), stopped(names[1], 524_288, saved=507_904), stopped(names[2], 507_904)]
    commands = train_commands(group, [cfgs[n] for n in names], dirs, flags, runs)
    assert commands == [["--resume", str(dirs[0]), "--total-steps", "6000000"], ["--resume", str(dirs[1]), str(dirs[2]), "--total-steps", "6000000"]]


def test_the_plot_by_n_puts_both_prescribed_yardsticks_beside_the_modes(tmp_path):
    """ratio_by_n.png: the modes' ratios against N beside the best prescribed chain of each N
    over 400 steps and the prescribed chain that goes furthest from the paper's start in a
    replay as long as the study's, both kept in prescribed.json (recomputed for another
    replay length)."""
    from marl.strokes import best_prescribed, best_prescribed_held
    from marl.study import plot_by_n

    rows = [{"mode": m, "n_swimmers": n, "best_ratio": 1.0 + 0.01 * s, "status": "done"} for m in ("centralized", "ctde") for n in (2, 3) for s in range(3)]
    unfinished = {"mode": "ctde", "n_swimmers": 4, "best_ratio": 1.1, "status": "not finished"}  # a study in progress: left out
    assert plot_by_n(tmp_path, [*rows, unfinished], 200).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    kept = json.loads((tmp_path / "prescribed.json").read_text())
    assert sorted(kept) == ["2", "3"]
    for n in (2, 3):
        lags, ratio = best_prescribed(n)
        h = best_prescribed_held(n, 20.0, 200)
        assert (kept[str(n)]["lags"], kept[str(n)]["ratio"]) == (list(lags), pytest.approx(ratio))
        assert kept[str(n)]["from_start"] == {"lags": list(h["lags"]), "ratio": pytest.approx(h["ratio"]), "steps": h["steps"],
                                              "ended": h["ended"], "of_steps": 200}
    plot_by_n(tmp_path, rows, 100)
    assert json.loads((tmp_path / "prescribed.json").read_text())["3"]["from_start"]["of_steps"] == 100
    assert plot_by_n(tmp_path, [r for r in rows if r["n_swimmers"] == 2]) is None  # one N: no plot
