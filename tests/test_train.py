"""Training and evaluation through the real CLI, on tiny budgets."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--steps-per-update", "1024", "--n-envs", "16", "--minibatch-size", "256", "--epochs", "2",
        "--eval-every", "2048", "--eval-steps", "64", "--eval-episodes", "2"]


def cli(*args, check=True):
    r = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True)
    if check and r.returncode != 0:
        raise AssertionError(f"{args} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return r


@pytest.mark.parametrize("mode", ["centralized", "ctde", "ippo"])
def test_smoke_run_writes_a_complete_run_folder(tmp_path, mode):
    out = tmp_path / mode
    r = cli("marl.train", "--mode", mode, "--total-steps", "2048", "--out", str(out), *TINY)
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last["frames"] == 2048 and last["updates"] == 2
    for name in ("config.json", "metrics.csv", "eval.csv", "last.pt", "best.pt"):
        assert (out / name).is_file(), name
    assert any((out / "tb").iterdir()), "TensorBoard events"
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    for key in ("charts/episodic_reward_ma100", "losses/approx_kl", "losses/clip_fraction",
                "losses/explained_variance", "losses/entropy", "perf/env_steps_per_s"):
        assert key in header, key
    assert json.loads((out / "config.json").read_text())["mode"] == mode
    ev = json.loads(cli("marl.evaluate", str(out), "--deterministic", "--steps", "200").stdout)
    for key in ("mean_displacement_per_step", "ratio_to_single", "gap_min", "gap_max", "stages", "switch_step", "lag"):
        assert key in ev, key
    assert ev["mode"] == mode and ev["steps"] <= 200
    assert ev["ratio_to_single"] == pytest.approx(ev["mean_displacement_per_step"] / ev["single_displacement_per_step"])


def test_resume_gives_the_same_parameters_as_a_straight_run(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    cli("marl.train", "--total-steps", "4096", "--seed", "3", "--out", str(straight), *TINY)
    cli("marl.train", "--total-steps", "2048", "--seed", "3", "--out", str(split), *TINY)
    half = torch.load(split / "last.pt", weights_only=False)
    cli("marl.train", "--resume", str(split), "--total-steps", "4096")
    a = torch.load(straight / "last.pt", weights_only=False)
    b = torch.load(split / "last.pt", weights_only=False)
    assert a["frames"] == b["frames"] == 4096
    assert any(not torch.equal(half["actor"][k], b["actor"][k]) for k in b["actor"]), "the resumed half trained"
    for part in ("actor", "critic"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), f"{part}.{k}"
    assert [e["det_return"] for e in a["evals"]] == [e["det_return"] for e in b["evals"]]


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--mode", "qmix"], "qmix"),
        (["--learning-rate", "-1"], "-1"),
        (["--steps-per-update", "1000", "--n-envs", "64"], "multiple"),
        (["--total-steps", "abc"], "abc"),
        (["--hidden", "128,x"], "128,x"),
        (["--gamma", "1.5"], "1.5"),
        (["--preset", "fast"], "fast"),
        (["--device", "cuda:7"] if not torch.cuda.is_available() else ["--device", "tpu"], "device"),
        (["--reset-gap-low", "3"], "reset gap range"),
    ],
)
def test_bad_arguments_are_refused_clearly(tmp_path, args, needle):
    r = cli("marl.train", "--out", str(tmp_path / "x"), *args, check=False)
    assert r.returncode == 2 and needle in r.stderr, r.stderr
    assert not (tmp_path / "x").exists()


def test_evaluate_and_resume_refuse_missing_runs(tmp_path):
    r = cli("marl.evaluate", str(tmp_path), check=False)
    assert r.returncode == 2 and "no checkpoint" in r.stderr
    r = cli("marl.train", "--resume", str(tmp_path), check=False)
    assert r.returncode == 2 and "config.json" in r.stderr
