"""The chain curriculum (`marl.curriculum`, ``--pair-candidates``): ctde's default start at N >= 3."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
STARTS = ROOT / "experiments" / "starts"
TINY = ["--steps-per-update", "1024", "--n-envs", "16", "--minibatch-size", "256", "--eval-every", "1024", "--eval-steps", "64",
        "--eval-episodes", "1", "--compile", "false"]


def test_ctdes_defaults_for_chains_are_the_curriculum_and_a_pairs_stay_as_they_were():
    """Left out, --preset is chain for ctde at N >= 3 (four pair candidates, trained on chains
    of 2 to 4 and of N), default for a pair, for ippo and for the centralized agent; a named
    start replaces the curriculum's."""
    from marl.train_config import TrainConfig, parse_args

    def cfg(*args):
        return parse_args(list(args)).configs[0]

    three = cfg("--mode", "ctde", "--n-swimmers", "3")
    assert (three.preset, three.pair_candidates, three.train_lengths, three.best_by) == ("chain", 4, (2, 3), "own")
    assert (three.share_actor, three.swimmer_index, three.critic_input, three.init_actor) == (True, False, "neighbours", "")
    assert cfg("--mode", "ctde", "--n-swimmers", "6").train_lengths == (2, 3, 4, 6)
    pair = cfg("--mode", "ctde")
    assert pair == TrainConfig(mode="ctde"), "the pair's defaults are unchanged"
    for args in (("--mode", "ippo", "--n-swimmers", "3"), ("--mode", "centralized", "--n-swimmers", "3"),
                 ("--mode", "ctde", "--n-swimmers", "3", "--preset", "default")):
        c = cfg(*args)
        assert (c.preset, c.pair_candidates, c.train_lengths) == ("default", 0, ()), args
    named = cfg("--mode", "ctde", "--n-swimmers", "3", "--init-actor", "somewhere")
    assert (named.preset, named.pair_candidates, named.init_actor, named.train_lengths) == ("chain", 0, "somewhere", (2, 3))


def test_a_chain_teacher_takes_its_head_from_one_agent_and_the_rest_from_another():
    """`ChainTeacher`: the head (the last swimmer) acts as the head agent's front of the pair
    it leads, every other swimmer as the body agent's pairwise chain; with one agent it is
    that agent's pairwise chain; a teacher that is not a centralized pair is refused."""
    from tensordict import TensorDict

    from marl.distill import ChainTeacher, Teacher

    body, head = Teacher(STARTS / "centralized-pair-s1"), Teacher(STARTS / "centralized-pair-s3")
    g = torch.Generator().manual_seed(0)
    n = 4
    state = torch.cat([(torch.rand(256, 2 * n, generator=g) > 0.5).float(), torch.rand(256, n - 1, generator=g) * 0.4], -1)
    td = TensorDict({"state": state}, batch_size=[256])
    mixed, own_body, own_head = ChainTeacher(body, head).act(td), body.act(td), head.act(td)
    assert np.array_equal(mixed[:, :-1], own_body[:, :-1]) and np.array_equal(mixed[:, -1], own_head[:, -1])
    assert (own_body[:, -1] != own_head[:, -1]).any(), "the two agents' heads differ somewhere: the test tells them apart"
    assert np.array_equal(ChainTeacher(body, body).act(td), own_body)
    with pytest.raises(ValueError, match="centralized pair agent is needed"):
        ChainTeacher(body, Teacher(STARTS / "pairwise-chain-s0"))


@pytest.fixture
def small_stages(monkeypatch):
    """The curriculum's ranking replays and distillation on a test's budget."""
    from marl import curriculum

    monkeypatch.setattr(curriculum, "RANK_STEPS", 64)
    monkeypatch.setattr(curriculum, "DISTILL", {"rounds": 2, "steps": 32, "n_envs": 8, "eval_steps": 64})


def test_the_curriculum_trains_pairs_ranks_their_chains_distils_the_best_and_starts_the_run(tmp_path, run_main, small_stages):
    """``--mode ctde --n-swimmers 3 --pair-candidates 2``: two centralized pairs of their derived
    seeds, every (body, head) chain of three they make ranked best first by the ratio times the
    share of the replay it lasted (each row the replay of its chain), the top chain's student
    in RUN/curriculum/student (its round picked by the replay at N), and the run's PPO started from it (after an update at a
    negligible step size the run's actor is the student's). A second start into the folder is
    refused; a run stopped after its ranking resumes with the distillation and its PPO."""
    from marl import curriculum
    from marl.distill import ChainTeacher, Teacher
    from marl.io import read_csv

    run = tmp_path / "run"
    args = ["--mode", "ctde", "--n-swimmers", "3", "--pair-candidates", "2", "--pair-steps", "1024", "--critic-warmup-steps", "0",
            "--total-steps", "1024", "--learning-rate", "1e-9", "--epochs", "1", *TINY]
    run_main("marl.train", *args, "--out", run)
    pairs = [run / "curriculum" / f"pair-{k}" for k in (0, 1)]
    for k, p in enumerate(pairs):
        saved = json.loads((p / "config.json").read_text())
        assert (saved["mode"], saved["n_swimmers"], saved["seed"], saved["total_steps"]) == ("centralized", 2, curriculum.pair_seed(0, k), 1024)
        assert torch.load(p / "last.pt", weights_only=False)["frames"] == 1024
    assert curriculum.pair_seed(0, 0) != curriculum.pair_seed(0, 1) != curriculum.pair_seed(1, 1)
    ranking = json.loads((run / "curriculum" / "ranking.json").read_text())
    chains = ranking["chains"]
    assert sorted((c["body"], c["head"]) for c in chains) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    scores = [c["score"] for c in chains]
    assert scores == sorted(scores, reverse=True)
    agents = [Teacher(p) for p in pairs]
    for c in chains:
        again = curriculum.chain_replay(ChainTeacher(agents[c["body"]], agents[c["head"]]), 3, 64)
        assert again["score"] == pytest.approx(c["score"]) and again["steps"] == c["steps"]
        assert c["score"] == pytest.approx(c["ratio_to_single"] * c["steps"] / 64)
    top = chains[0]
    student = run / "curriculum" / "student"
    taught = json.loads((student / "teacher.json").read_text())
    assert (taught["teacher"], taught["head"], taught["lengths"]) == (str(pairs[top["body"]]), str(pairs[top["head"]]), [2, 3])
    at3 = [float(x["det_ratio_to_single"]) * int(x["det_steps"]) / 64 for x in read_csv(student / "distill.csv") if int(x["length"]) == 3]
    assert int(torch.load(student / "best.pt", weights_only=False)["eval"]["round"]) == int(np.argmax(at3))  # picked at N
    start = torch.load(student / "best.pt", weights_only=False)["actor"]
    last = torch.load(run / "last.pt", weights_only=False)
    actor = last["actor"]
    for k in start:
        torch.testing.assert_close(actor[k], start[k], rtol=0, atol=1e-6)
    config = json.loads((run / "config.json").read_text())
    assert (config["pair_candidates"], config["init_actor"], config["train_lengths"]) == (2, "", [2, 3])

    r = run_main("marl.train", *args, "--out", run, check=False)
    assert r.returncode == 2 and f"--resume {run}" in r.stderr, r.stderr
    for f in ("last.pt", "best.pt"):
        (run / f).unlink()
    import shutil

    shutil.rmtree(student)
    (run / "curriculum" / "student.partial").mkdir()  # a distillation that was stopped
    run_main("marl.train", "--resume", run)
    assert json.loads((run / "curriculum" / "ranking.json").read_text()) == ranking, "the ranking is read, not redone"
    assert (student / "best.pt").is_file() and not (run / "curriculum" / "student.partial").exists()
    assert torch.load(run / "last.pt", weights_only=False)["frames"] == last["frames"] > 0

    # An incomplete stage (a student folder without its policy) is named and rebuilt in its own
    # place; a link in a stage's place is refused and its target left as it was.
    for f in ("last.pt", "best.pt"):
        (run / f).unlink()
    (student / "best.pt").unlink()
    r = run_main("marl.train", "--resume", run)
    assert "holds no best.pt (an incomplete stage)" in r.stderr and (student / "best.pt").is_file(), r.stderr
    for f in ("last.pt", "best.pt"):
        (run / f).unlink()
    shutil.rmtree(student)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "config.json").write_text("another run's\n")
    (run / "curriculum" / "student.partial").symlink_to(elsewhere)
    r = run_main("marl.train", "--resume", run, check=False)
    assert r.returncode == 2 and "student.partial is a symbolic link" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert [p.name for p in elsewhere.iterdir()] == ["config.json"] and (elsewhere / "config.json").read_text() == "another run's\n"


def test_a_group_with_runs_on_both_sides_of_the_curriculum_is_refused(tmp_path):
    """`--resume A B` with A still in its curriculum and B in its PPO: refused, naming both, before
    anything is written (B's progress is never restarted from step 0)."""
    from marl import curriculum
    from marl.train_config import parse_args

    cfgs = parse_args(["--mode", "ctde", "--n-swimmers", "3", "--seeds", "0,1"]).configs
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (b / "last.pt").write_bytes(b"B's progress")
    with pytest.raises(ValueError, match=f"{a} still in the chain curriculum, {b} past it"):
        curriculum.run(cfgs, [a, b], resume=True, progress=False)
    assert not any(a.iterdir()) and (b / "last.pt").read_bytes() == b"B's progress" and len(list(b.iterdir())) == 1


def test_pair_candidates_resume_where_they_stopped_and_a_folder_of_other_settings_is_refused(tmp_path, run_main):
    """Pairs that stopped short of --pair-steps are one group to resume (at their frames), those
    without a run one group to start; a candidate's folder holding a pair of other settings is
    refused, naming the setting."""
    from marl import curriculum
    from marl.train_config import parse_args

    base = ["--mode", "ctde", "--n-swimmers", "3", "--pair-candidates", "2", *TINY]
    cfg = parse_args([*base, "--pair-steps", "2048"]).configs[0]
    run = tmp_path / "run"
    first = curriculum.pair_configs(cfg)[0]
    run_main("marl.train", "--mode", "centralized", "--seed", first.seed, "--total-steps", "1024", *TINY[:6], "--compile", "false",
             "--out", run / "curriculum" / "pair-0")
    groups = curriculum._pending_pairs([cfg], [run])
    assert [(len(cs), [d.name for d in ds], resume) for cs, ds, resume in groups] == [(1, ["pair-0"], True), (1, ["pair-1"], False)]
    other = parse_args([*base, "--pair-steps", "2048", "--hidden", "64,64"]).configs[0]
    with pytest.raises(ValueError, match=r"pair-0 holds a pair of other settings .*hidden"):
        curriculum._pending_pairs([other], [run])
    # A pair's config.json damaged or missing is named with its file (not a write failure).
    pair = run / "curriculum" / "pair-0"
    saved = (pair / "config.json").read_text()
    (pair / "config.json").write_text('{"mode": 3}')
    with pytest.raises(ValueError, match=f"{pair / 'config.json'}: "):
        curriculum._pending_pairs([cfg], [run])
    (pair / "config.json").unlink()
    with pytest.raises(ValueError, match=f"{pair} holds last.pt but no config.json"):
        curriculum._pending_pairs([cfg], [run])
    (pair / "config.json").write_text(saved)
    (run / "curriculum" / "pair-1").symlink_to(tmp_path)
    with pytest.raises(ValueError, match="pair-1 is a symbolic link"):
        curriculum._pending_pairs([cfg], [run])


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--mode", "ctde", "--n-swimmers", "3", "--pair-candidates", "2", "--init-actor", "x"], "give one of them"),
        (["--mode", "centralized", "--n-swimmers", "3", "--pair-candidates", "2"], "not --mode centralized"),
        (["--mode", "ctde", "--n-swimmers", "3", "--sense-chain-ends", "false"], "--sense-chain-ends False (expected True)"),
        (["--mode", "ctde", "--pair-candidates", "2", "--share-actor", "true", "--swimmer-index", "false", "--sense-chain-ends", "true"],
         "chains of three or more, got --n-swimmers 2"),
        (["--mode", "ctde", "--preset", "chain"], "--preset chain sets the defaults of chains of three or more"),
        (["--mode", "ctde", "--pair-steps", "1000"], "give --pair-candidates K too"),
        (["--mode", "ctde", "--n-swimmers", "3", "--pair-candidates", "65"], "--pair-candidates must be an integer in [0, 64], got 65"),
    ],
)
def test_a_curriculum_that_cannot_make_the_runs_start_is_refused(tmp_path, args, needle, run_main):
    r = run_main("marl.train", *args, "--out", tmp_path / "x", check=False)
    assert r.returncode == 2 and needle in r.stderr, r.stderr
    assert not (tmp_path / "x").exists()


def test_a_derived_seed_is_read_exactly_and_evaluates():
    """The candidates' seeds are 63-bit: --seed reads one to the last digit (not through a
    float), and its evaluations' seed stays within torch's 64-bit range."""
    from marl.evaluate import evaluation_seed
    from marl.train_config import parse_args

    seed = (1 << 63) - 1
    assert parse_args(["--seed", str(seed)]).configs[0].seed == seed
    assert parse_args(["--total-steps", "6e6"]).configs[0].total_steps == 6_000_000
    assert evaluation_seed(3, 7) == 3 * 100_003 + 7  # a small seed's evaluations are as they were
    torch.Generator().manual_seed(evaluation_seed(seed, 30))


def test_a_studys_chain_runs_of_one_seed_train_their_pairs_once(tmp_path, run_main, small_stages):
    """The chain curriculum's pairs depend on the seed and the update sizes, not on N: a study's
    ctde run at N = 4 that has not begun takes the finished pairs of its run at N = 3 (copied,
    byte for byte, with its config.json written), resumes into the ranking at its own length
    without training them again; pairs of other settings, or a run already begun, are left."""
    from marl.study import adopt_sibling_pairs, train_commands
    from marl.train_config import parse_args

    runs = tmp_path / "runs"
    flags = ["--mode", "ctde", "--pair-candidates", "1", "--pair-steps", "1024", "--critic-warmup-steps", "0", "--total-steps", "1024",
             "--epochs", "1", *TINY]
    run_main("marl.train", *flags, "--n-swimmers", "3", "--out", runs / "ctde-n3-s0")
    pair = runs / "ctde-n3-s0" / "curriculum" / "pair-0"
    before = {f.name: f.read_bytes() for f in pair.iterdir() if f.is_file()}

    other = parse_args([*flags, "--pair-steps", "2048", "--n-swimmers", "5"]).configs[0]  # its pairs train for 2048 steps
    assert adopt_sibling_pairs([other], [runs / "ctde-n5-s0"], runs) == {} and not (runs / "ctde-n5-s0").exists()
    shorter = parse_args([*flags, "--pair-steps", "512", "--n-swimmers", "5"]).configs[0]  # the pairs there went past its budget
    assert adopt_sibling_pairs([shorter], [runs / "ctde-n5-s0"], runs) == {} and not (runs / "ctde-n5-s0").exists()
    wider = parse_args([*flags, "--hidden", "32", "--n-swimmers", "5"]).configs[0]  # the same budget, other networks
    assert adopt_sibling_pairs([wider], [runs / "ctde-n5-s0"], runs) == {} and not (runs / "ctde-n5-s0").exists()
    from marl.curriculum import adopt_pairs

    with pytest.raises(ValueError, match="pair_candidates = 0"):
        adopt_pairs(dataclasses.replace(other, pair_candidates=0), runs / "ctde-n5-s0", [runs / "ctde-n3-s0"])

    four = parse_args([*flags, "--n-swimmers", "4"]).configs[0]
    d4 = runs / "ctde-n4-s0"
    log = runs / "group.log"
    assert adopt_sibling_pairs([four], [d4], runs, log) == {d4: runs / "ctde-n3-s0"}
    assert "pair candidates of ctde-n3-s0" in log.read_text()
    copied = d4 / "curriculum" / "pair-0"
    assert {f.name: f.read_bytes() for f in copied.iterdir() if f.is_file()} == before
    assert json.loads((d4 / "config.json").read_text())["n_swimmers"] == 4
    assert train_commands({"mode": "ctde", "n_swimmers": 4, "seeds": [0]}, [four], [d4], flags, runs) == [
        ["--resume", str(d4), "--total-steps", "1024"]]
    (runs / "ctde-n4-s0.adopting" / "curriculum").mkdir(parents=True)  # a copy cut short
    assert adopt_sibling_pairs([four], [d4], runs) == {}, "a run begun keeps what it has"
    assert not (runs / "ctde-n4-s0.adopting").exists()
    run_main("marl.train", "--resume", d4)
    assert (copied / "last.pt").read_bytes() == before["last.pt"], "the pair was not trained again"
    assert json.loads((d4 / "curriculum" / "ranking.json").read_text())["n_swimmers"] == 4
    assert torch.load(d4 / "last.pt", weights_only=False)["frames"] >= 1024


@pytest.mark.parametrize("ranking, needle", [
    ("not json", "is not valid JSON"),
    ({}, "expected a dict with a non-empty list of chains"),
    ({"n_swimmers": 3, "chains": []}, "expected a dict with a non-empty list of chains"),
    ({"n_swimmers": 4, "chains": [{"body": 0, "head": 1, "score": 1.2, "ratio_to_single": 1.2, "steps": 16384}]}, "chains of 4 swimmers, the run's are of 3"),
    ({"n_swimmers": 3, "chains": [{"body": -1, "head": 1, "score": 1.2, "ratio_to_single": 1.2, "steps": 16384}]}, "chain 0 is not a ranked chain"),
    ({"n_swimmers": 3, "chains": [{"body": 0, "head": 4, "score": 1.2, "ratio_to_single": 1.2, "steps": 16384}]}, "body and head in [0, 4)"),
    ({"n_swimmers": 3, "chains": [{"body": 0, "head": 1, "score": "1.2", "ratio_to_single": 1.2, "steps": 16384}]}, "chain 0 is not"),
])
def test_a_damaged_ranking_is_named_not_used(tmp_path, ranking, needle):
    """ranking.json is read back checked against the run: damaged, for another chain length or
    naming pairs the run does not have, it is a ValueError naming the file, never a traceback
    or a silently wrong teacher."""
    from marl import curriculum
    from marl.train_config import parse_args

    cfg = parse_args(["--mode", "ctde", "--n-swimmers", "3"]).configs[0]
    path = tmp_path / "ranking.json"
    path.write_text(ranking if isinstance(ranking, str) else json.dumps(ranking))
    with pytest.raises(ValueError) as e:
        curriculum.read_ranking(path, cfg)
    assert str(e.value).startswith(str(path)) and needle in str(e.value) and "remove it and resume" in str(e.value), e.value
    good = {"n_swimmers": 3, "chains": [{"body": 2, "head": 0, "score": 1.2, "ratio_to_single": 1.2, "steps": 16384}]}
    path.write_text(json.dumps(good))
    assert curriculum.read_ranking(path, cfg) == good


@pytest.mark.slow
def test_fuzzed_damage_to_a_curriculums_stages_is_a_clear_error_or_a_correct_result(tmp_path, run_main, small_stages, capsys):
    """A chain run stopped in its curriculum (the pairs trained and ranked, the student made),
    then random damage to one of its stages' files (truncated, wrong JSON, missing, a link out of
    the folder, empty) and --resume: a resumed run, or a one-line error naming what is wrong,
    never a traceback; nothing outside the run's folder changes (a link's target included)."""
    import shutil

    run = tmp_path / "run"
    args = ["--mode", "ctde", "--n-swimmers", "3", "--pair-candidates", "2", "--pair-steps", "1024", "--critic-warmup-steps", "0",
            "--total-steps", "1024", "--learning-rate", "1e-9", "--epochs", "1", *TINY]
    run_main("marl.train", *args, "--out", run)
    for f in ("last.pt", "best.pt", "metrics.csv", "eval.csv"):
        (run / f).unlink()  # stopped before its PPO: --resume goes through the stages
    pristine = tmp_path / "pristine"
    shutil.copytree(run, pristine)
    victim = tmp_path / "victim.json"
    victim.write_text('{"the user": "file"}\n')
    files = ["curriculum/ranking.json", "curriculum/pair-0/config.json", "curriculum/pair-1/last.pt", "curriculum/pair-0/best.pt",
             "curriculum/student/best.pt", "curriculum/student/config.json", "config.json"]
    rng = np.random.default_rng(58)
    counts = {"inputs": 0, "clean errors": 0, "results": 0}
    for trial in range(14):
        case = tmp_path / f"t{trial}"
        shutil.copytree(pristine, case, symlinks=True)
        name, how = files[trial % len(files)], ["truncate", "wrong-json", "delete", "symlink", "empty"][int(rng.integers(5))]
        path = case / name
        if how == "truncate":
            path.write_bytes(path.read_bytes()[: int(rng.integers(0, max(1, path.stat().st_size)))])
        elif how == "wrong-json":
            path.write_text(json.dumps([None, {"chains": 3}, "x", [1, 2], {"n_swimmers": 3, "chains": [{"body": 9}]}][int(rng.integers(5))]))
        elif how == "delete":
            path.unlink()
        elif how == "symlink":
            path.unlink()
            path.symlink_to(victim)
        else:
            path.write_bytes(b"")
        counts["inputs"] += 1
        r = run_main("marl.train", "--resume", case, check=False)
        assert r.returncode in (0, 2) and "Traceback" not in r.stderr, (name, how, r.returncode, r.stderr[-2500:])
        if r.returncode == 2:
            errors = [line for line in r.stderr.splitlines() if "error" in line]
            assert errors and ("/" in errors[0] or "--" in errors[0]), (name, how, r.stderr[-2500:])
            counts["clean errors"] += 1
        else:
            assert (case / "last.pt").is_file() and (case / "curriculum" / "student" / "best.pt").is_file(), (name, how)
            counts["results"] += 1
        assert victim.read_text() == '{"the user": "file"}\n', (name, how)
    with capsys.disabled():
        print(f"\ncurriculum fuzz: {counts['inputs']} inputs, {counts['clean errors']} clean errors, {counts['results']} results, "
              "0 anything else")
    assert counts["clean errors"] > 0 and counts["results"] > 0
