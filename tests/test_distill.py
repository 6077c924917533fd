"""`marl.distill`: a decentralized any-length student fitted to a trained teacher by DAgger."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
START = ROOT / "experiments" / "starts" / "anyn-pair-s4"  # a learned lag-3 pair (ctde, any-length actor)


def test_a_student_swims_its_teachers_gait_and_starts_a_chain(tmp_path, run_main):
    """Distilled from a committed lag-3 pair, the student swims the same gait from the paper's
    start (lag 3, the teacher's ratio to 0.02 over 4096 steps), agrees with the teacher on the
    states it visits itself, and its folder is a run that `marl.policy`, `marl.evaluate` and
    --init-actor read as they read a trained one (at any chain length)."""
    from marl.evaluate import rollout, summarize
    from marl.io import read_csv
    from marl.policy import load, load_policy
    from marl.run_folder import load_checkpoint
    from marl.train import initial_actor
    from marl.train_config import parse_args

    out = tmp_path / "student"
    run_main("marl.distill", START, "--out", out, "--rounds", "4", "--steps", "256", "--n-envs", "32", "--eval-steps", "4096")
    rows = read_csv(out / "distill.csv")
    assert [int(r["round"]) for r in rows] == [0, 1, 2, 3]
    assert float(rows[0]["agreement_before_fit"]) < 0.8  # a fresh network: no teacher yet
    assert float(rows[-1]["agreement_before_fit"]) > 0.95  # on the states the student itself (mostly) chose

    teacher, tcfg, tsc = load_policy(START / "best.pt")
    t = summarize(rollout(teacher, tcfg.mode, tsc, 4096, True), tsc)
    actor, cfg, sc = load_policy(out / "best.pt")
    s = summarize(rollout(actor, cfg.mode, sc, 4096, True), sc)
    assert (cfg.mode, cfg.share_actor, cfg.swimmer_index, cfg.sense_chain_ends) == ("ctde", True, False, True)
    assert s["lag"] == 3 == t["lag"] and s["steps"] == 4096
    assert s["ratio_to_single"] == pytest.approx(t["ratio_to_single"], abs=0.02)
    assert load_checkpoint(out / "best.pt")["eval"]["det_ratio_to_single"] == pytest.approx(s["ratio_to_single"], rel=1e-6)

    chain = load(out, n_swimmers=3)
    assert len(chain.act({f"swimmer_{k}": np.zeros(10, np.float32) for k in range(3)})) == 3
    flags = ["--mode", "ctde", "--n-swimmers", "3", "--train-lengths", "2,3", "--share-actor", "true", "--swimmer-index", "false",
             "--sense-chain-ends", "true", "--critic-input", "neighbours", "--init-actor", str(out)]
    state = initial_actor(parse_args(flags).configs[0])
    saved = load_checkpoint(out / "best.pt")["actor"]
    assert all(torch.equal(state[k], v) for k, v in saved.items())
    assert json.loads((out / "teacher.json").read_text())["teacher"] == str(START)


def test_a_centralized_teachers_labels_are_its_actions_and_bad_input_is_refused(tmp_path, run_main):
    """With the paper's agent as the teacher, each swimmer's label is its part of the joint
    action the run's own policy (`marl.policy`) takes on that state, and in a longer chain its
    part of the pair policy's action on the pair it leads; a student distilled on two lengths
    has a row per round and length and keeps the round of the best mean (with --best-by own,
    of the best replay at the longest length). A folder that already
    holds a run, a decentralized teacher that senses otherwise, a teacher asked for a length it
    cannot label and bad numbers are refused."""
    from marl.distill import Teacher, student_config
    from marl.io import read_csv
    from marl.policy import load
    from marl.run_folder import load_checkpoint
    from marl.torchrl_env import SwimmerEnv
    from marl.train_config import swimmer_config

    run = tmp_path / "central"
    tiny = ["--steps-per-update", "1024", "--n-envs", "16", "--epochs", "1", "--eval-every", "2048",
            "--eval-steps", "64", "--eval-episodes", "2", "--compile", "false"]
    run_main("marl.train", "--mode", "centralized", "--total-steps", "2048", "--out", run, *tiny)
    teacher = Teacher(run)
    cfg = student_config(teacher.cfg, seed=3)
    teacher.check_student(cfg)
    env = SwimmerEnv(batch_size=48, seed=1, joint_action=False, **dataclasses.asdict(swimmer_config(cfg)))
    td = env.reset()
    labels = teacher.act(td)
    policy = load(run)
    own = np.array([list(policy.act({f"swimmer_{k}": o for k, o in enumerate(obs)}, state=st).values())
                    for obs, st in zip(td["swimmer", "observation"].numpy(), td["state"].numpy())])
    assert labels.shape == (48, 2) and np.array_equal(labels, own)
    assert not np.any(np.all(labels == 0, axis=1))  # a centralized agent has no joint "all idle"

    # In a chain of four every swimmer with a neighbour behind takes the pair policy's action for
    # the front of the pair it forms with that one; the rear swimmer the rear's of the last pair.
    any_obs = {f"swimmer_{k}": o for k, o in enumerate(td["swimmer", "observation"][0].numpy())}  # a pair's, which the joint policy does not read
    chain = SwimmerEnv(batch_size=32, seed=2, joint_action=False, **dataclasses.asdict(swimmer_config(cfg, 4)))
    td = chain.reset()
    labels = teacher.act(td)
    st = td["state"].numpy()
    pair = [np.array([list(policy.act(any_obs, state=np.r_[s[2 * k:2 * k + 4], s[8 + k]]).values()) for s in st]) for k in range(3)]
    assert labels.shape == (32, 4)
    assert np.array_equal(labels, np.column_stack([pair[0][:, 0], pair[0][:, 1], pair[1][:, 1], pair[2][:, 1]]))

    out = tmp_path / "student"
    run_main("marl.distill", run, "--out", out, "--rounds", "2", "--steps", "16", "--n-envs", "8", "--eval-steps", "64", "--lengths", "2,3")
    rows = read_csv(out / "distill.csv")
    assert [(int(r["round"]), int(r["length"])) for r in rows] == [(0, 2), (0, 3), (1, 2), (1, 3)]
    saved = load_checkpoint(out / "best.pt")
    assert saved["config"]["n_swimmers"] == 3 and int(saved["eval"]["length"]) == 3
    ratios = {r: np.mean([float(x["det_ratio_to_single"]) for x in rows if int(x["round"]) == r]) for r in (0, 1)}
    assert saved["eval"]["mean_ratio_over_lengths"] == pytest.approx(max(ratios.values()))
    # --best-by own: the round whose replay at the longest length scored best (ratio times the
    # share of the replay it lasted; the first such round on ties), whatever the shorter ones did.
    own_out = tmp_path / "student-own"
    run_main("marl.distill", run, "--out", own_out, "--rounds", "3", "--steps", "16", "--n-envs", "8", "--eval-steps", "64",
             "--lengths", "2,3", "--best-by", "own")
    at3 = [float(x["det_ratio_to_single"]) * int(x["det_steps"]) / 64 for x in read_csv(own_out / "distill.csv") if int(x["length"]) == 3]
    saved = load_checkpoint(own_out / "best.pt")
    assert int(saved["eval"]["round"]) == int(np.argmax(at3)) and int(saved["eval"]["length"]) == 3
    from marl.distill import distill

    with pytest.raises(ValueError, match="--best-by must be 'mean' or 'own', got 'last'"):
        distill(run, tmp_path / "v", best_by="last")
    again = run_main("marl.distill", run, "--out", out, "--rounds", "1", check=False)
    assert again.returncode == 2 and f"--out {out} already holds a run" in again.stderr
    other = dataclasses.replace(cfg, sense_chain_ends=False)
    with pytest.raises(ValueError, match="sense_chain_ends: True, the student's False"):
        Teacher(START).check_student(other)
    for flag, bad, say in (("--rounds", "0", "--rounds must be an integer >= 1, got 0"), ("--eval-steps", "4", "--eval-steps must be an integer >= 8, got 4"),
                           ("--start-share", "nan", "--start-share must lie in [0, 1], got nan"),
                           ("--learning-rate", "-1", "--learning-rate must lie in (0, 1), got -1.0")):
        r = run_main("marl.distill", run, "--out", tmp_path / "x", flag, bad, check=False)
        assert r.returncode == 2 and say in r.stderr, r.stderr
    for bad, say in (("2,2", "--lengths must list different chain lengths, integers in [2, 64], got 2,2"),
                     ("1,3", "got 1,3"), ("2,x", "expected chain lengths like 2,3,4, got '2,x'")):
        r = run_main("marl.distill", run, "--out", tmp_path / "x", "--lengths", bad, check=False)
        assert r.returncode == 2 and say in r.stderr, r.stderr
    trio = tmp_path / "central3"
    run_main("marl.train", "--mode", "centralized", "--n-swimmers", "3", "--total-steps", "1024", "--out", trio, *tiny)
    r = run_main("marl.distill", trio, "--out", tmp_path / "z", "--lengths", "3,4", check=False)
    assert r.returncode == 2 and "--lengths holds 4: a centralized teacher of 3 swimmers labels chains of 3 only" in r.stderr, r.stderr
    per_swimmer = tmp_path / "ctde-pair"
    run_main("marl.train", "--mode", "ctde", "--total-steps", "1024", "--out", per_swimmer, *tiny)
    r = run_main("marl.distill", per_swimmer, "--out", tmp_path / "w", "--lengths", "2,3", check=False)
    assert r.returncode == 2 and "--lengths holds 3: teacher" in r.stderr and "acts at 2 swimmers only" in r.stderr, r.stderr
    missing = run_main("marl.distill", tmp_path / "nothing", "--out", tmp_path / "y", check=False)
    assert missing.returncode == 2 and "no checkpoint at" in missing.stderr
