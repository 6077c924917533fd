"""Learning happens: a short real training run of each kind of glue (the joint action and the
per-swimmer group keys) learns to swim forward from a policy that does not move. A sign or a
scaling bug in the rewards, the advantages, the done flags or the keys would fail it."""

import json

import pytest

# A short-horizon variant of the task that PPO solves in seconds: a lone N-G stroke per
# swimmer earns its reward every step, so discount 0.95 and unscaled rewards suffice.
FAST = ["--total-steps", "40960", "--steps-per-update", "2048", "--n-envs", "16", "--minibatch-size", "256", "--epochs", "4",
        "--hidden", "32,32", "--lr-schedule", "constant", "--learning-rate", "3e-3", "--gamma", "0.95", "--reward-scale", "1",
        "--obs-encoding", "raw", "--eval-every", "2048", "--eval-steps", "256", "--eval-episodes", "1", "--compile", "false"]


@pytest.mark.parametrize("mode", ["centralized", "ctde"])
def test_a_short_run_learns_to_swim_forward(tmp_path, run_main, mode):
    from marl.io import read_csv

    r = run_main("marl.train", "--mode", mode, "--seed", "0", "--out", tmp_path / "run", *FAST)
    evals = [float(e["det_ratio_to_single"]) for e in read_csv(tmp_path / "run" / "eval.csv")]
    assert abs(evals[0]) < 0.1, f"the first policy should not swim yet: {evals[:3]}"
    # Measured: 0.80 - 1.02 over seeds 0 - 2 of both modes at 40,960 steps.
    assert evals[-1] >= 0.6, evals
    assert json.loads(r.stdout.strip().splitlines()[-1])["best_ratio_to_single"] == max(evals)
