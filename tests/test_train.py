"""Training and evaluation on tiny budgets: one real CLI run per mode, the rest in-process
through the same `main` functions (what needs a signal runs in its own process)."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--steps-per-update", "1024", "--n-envs", "16", "--minibatch-size", "256", "--epochs", "2",
        "--eval-every", "2048", "--eval-steps", "64", "--eval-episodes", "2", "--compile", "false"]


def cli(*args, check=True):
    r = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True)
    if check and r.returncode != 0:
        raise AssertionError(f"{args} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return r


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["centralized", "ctde", "ippo"])
def test_smoke_run_writes_a_complete_run_folder(tmp_path, mode, run_main):
    out = tmp_path / mode
    r = cli("marl.train", "--mode", mode, "--total-steps", "2048", "--out", str(out), *TINY)
    last = json.loads(r.stdout.strip().splitlines()[-1])
    assert last["frames"] == 2048 and last["updates"] == 2
    for name in ("config.json", "provenance.json", "metrics.csv", "eval.csv", "last.pt", "best.pt"):
        assert (out / name).is_file(), name
    assert any((out / "tb").iterdir()), "TensorBoard events"
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    for key in ("charts/episodic_reward_ma100", "losses/approx_kl", "losses/clip_fraction",
                "losses/explained_variance", "losses/entropy", "perf/env_steps_per_s"):
        assert key in header, key
    assert json.loads((out / "config.json").read_text())["mode"] == mode
    from marl.run_folder import code_version

    stretch = json.loads((out / "provenance.json").read_text())["stretches"]
    assert len(stretch) == 1 and stretch[0]["from_frames"] == 0 and stretch[0]["commit"] == code_version()["commit"]
    ev = json.loads(run_main("marl.evaluate", str(out), "--deterministic", "--steps", "200").stdout)
    for key in ("mean_displacement_per_step", "ratio_to_single", "gap_min", "gap_max", "stages", "switch_step", "lag"):
        assert key in ev, key
    assert ev["mode"] == mode and ev["steps"] <= 200
    assert ev["ratio_to_single"] == pytest.approx(ev["mean_displacement_per_step"] / ev["single_displacement_per_step"])


def test_the_training_transforms_make_one_transformed_env(tmp_path, run_main):
    """The training bound, the reward scaling and the neighbourhood critic's observations are one TransformedEnv over the kernel's env,
    their transforms in turn (TorchRL warns about, and unwraps, a TransformedEnv nested in one)."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_main("marl.train", "--total-steps", "1024", "--out", str(tmp_path / "r"), *TINY,
                 "--mode", "ctde", "--reward-scale", "0.05", "--train-gap-bound", "40", "--critic-input", "neighbours")
    nested = [str(w.message) for w in caught if "Nested TransformedEnvs" in str(w.message)]
    assert not nested, nested
    assert (tmp_path / "r" / "last.pt").is_file()


@pytest.mark.parametrize("extra", [[], ["--mode", "ctde", "--share-actor", "true"],
                                   ["--mode", "ippo", "--share-actor", "true", "--swimmer-index", "false", "--train-lengths", "2,3"],
                                   ["--mode", "ctde", "--share-actor", "true", "--swimmer-index", "false", "--train-lengths", "2,3",
                                    "--critic-input", "neighbours", "--critic-reach", "1"]])
def test_resume_gives_the_same_parameters_as_a_straight_run(tmp_path, run_main, extra):
    """Also with MAPPO's shared actor and over several chain lengths (each length's systems and
    episodes resume)."""
    straight, split = tmp_path / "straight", tmp_path / "split"
    const = ["--lr-schedule", "constant", *extra]  # a changed --total-steps would move the linear one
    run_main("marl.train", "--total-steps", "4096", "--seed", "3", "--out", str(straight), *TINY, *const)
    run_main("marl.train", "--total-steps", "2048", "--seed", "3", "--out", str(split), *TINY, *const)
    half = torch.load(split / "last.pt", weights_only=False)
    run_main("marl.train", "--resume", str(split), "--total-steps", "4096")
    a = torch.load(straight / "last.pt", weights_only=False)
    b = torch.load(split / "last.pt", weights_only=False)
    assert a["frames"] == b["frames"] == 4096
    assert any(not torch.equal(half["actor"][k], b["actor"][k]) for k in b["actor"]), "the resumed half trained"
    assert [x["from_frames"] for x in json.loads((split / "provenance.json").read_text())["stretches"]] == [0, 2048]
    for part in ("actor", "critic"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), f"{part}.{k}"
    assert [e["det_return"] for e in a["evals"]] == [e["det_return"] for e in b["evals"]]


def test_a_run_resumes_across_compiled_and_eager_steps(tmp_path, run_main):
    """--compile may change on resume: Adam's state (moments, step counts) carries over into
    the other kind of update, eager to compiled and back."""
    out = tmp_path / "run"
    tiny = [a for a in TINY if a not in ("--compile", "false")]
    run_main("marl.train", "--total-steps", "1024", "--out", str(out), *tiny, "--compile", "false")
    steps = 2 * 1024 // 256  # gradient steps per update
    for total, compiled in ((2048, "true"), (3072, "false")):
        before = torch.load(out / "last.pt", weights_only=False)
        r = run_main("marl.train", "--resume", str(out), "--total-steps", str(total), "--compile", compiled)
        # torch.compile's note on TorchRL's profiler marks no longer lands in the progress bar.
        assert "will be ignored" not in r.stderr
        after = torch.load(out / "last.pt", weights_only=False)
        assert after["frames"] == total
        state = after["optim"]["state"]
        assert {float(v["step"]) for v in state.values()} == {total // 1024 * steps}
        group = after["optim"]["param_groups"][0]
        assert group["capturable"] == (compiled == "true") and bool(group["fused"]) == (compiled == "false")
        assert any(not torch.equal(before["actor"][k], after["actor"][k]) for k in after["actor"])


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_an_interrupted_run_resumes_exactly(tmp_path, sig, run_main):
    """Ctrl-C (SIGINT) or SIGTERM in the middle of a run with the linear schedule, then
    --resume: the same parameters and learning rates as a run that was never stopped."""
    import signal
    import time

    straight, cut = tmp_path / "straight", tmp_path / "cut"
    args = ["--total-steps", "8192", "--seed", "4", *TINY, "--lr-schedule", "linear"]
    run_main("marl.train", *args, "--out", str(straight))
    # The run gets SIGINT's default disposition whoever started the tests: a background job
    # of a shell inherits SIGINT ignored, and Python then installs no KeyboardInterrupt.
    p = subprocess.Popen([sys.executable, "-m", "marl.train", *args, "--out", str(cut)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not (cut / "last.pt").exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.02)
    p.send_signal(getattr(signal, sig))
    _, err = p.communicate(timeout=120)
    half = torch.load(cut / "last.pt", weights_only=False)
    assert half["frames"] < 8192, "the run was not interrupted"
    assert "--resume" in err
    assert p.returncode == 128 + getattr(signal, sig), "a stopped run exits as stopped by its signal"
    run_main("marl.train", "--resume", str(cut))
    a = torch.load(straight / "last.pt", weights_only=False)
    b = torch.load(cut / "last.pt", weights_only=False)
    assert b["frames"] == 8192
    assert [m["charts/learning_rate"] for m in a["metrics"]] == [m["charts/learning_rate"] for m in b["metrics"]]
    assert a["metrics"][0]["charts/learning_rate"] > a["metrics"][-1]["charts/learning_rate"] > 0
    for part in ("actor", "critic"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), f"{part}.{k}"
    # TensorBoard keeps every update once, the one saved just before the stop included.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(cut / "tb"))
    events.Reload()
    steps = [e.step for e in events.Scalars("charts/learning_rate")]
    assert steps == [m["frames"] for m in b["metrics"]], steps


@pytest.mark.slow
def test_a_run_stopped_before_its_first_update_says_there_is_nothing_to_resume(tmp_path):
    import signal
    import time

    out = tmp_path / "run"
    args = ["--total-steps", "65536", *TINY, "--steps-per-update", "16384", "--out", str(out)]
    p = subprocess.Popen([sys.executable, "-m", "marl.train", *args], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "config.json").exists() and time.time() < deadline and p.poll() is None:
        time.sleep(0.02)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert not (out / "last.pt").exists(), "the first update finished before the signal"
    assert p.returncode == 143 and "nothing was saved to resume" in err and "--resume" not in err, err


def test_evaluation_before_the_first_evaluation_uses_last_pt_and_a_finished_run_says_so(tmp_path, run_main):
    out = tmp_path / "run"
    r = run_main("marl.train", "--total-steps", "1500", *TINY, "--eval-every", str(10**9), "--out", str(out))
    assert "stops at 2048 steps, not 1500" in r.stderr
    # A finished run has evaluated at its end; one stopped before its first evaluation has
    # only last.pt, as this folder now does.
    (out / "best.pt").unlink()
    r = run_main("marl.evaluate", str(out), "--steps", "16")
    assert json.loads(r.stdout)["checkpoint"] == "last.pt" and "last.pt" in r.stderr
    r = run_main("marl.train", "--resume", str(out))
    assert "complete at 2048 steps" in r.stderr


def test_compiled_gradient_steps_match_eager_ones():
    """torch.compile of the gradient step (the default) computes the same losses and the
    same parameter updates as eager PyTorch, up to float rounding, for two replicas."""
    from torchrl.collectors import Collector

    from marl import algorithms, ppo
    from marl.replicas import Replicas, replica_policy
    from marl.torchrl_env import SwimmerEnv
    from marl.train_config import TrainConfig, swimmer_config

    cfgs = [TrainConfig(seed=s) for s in (0, 1)]
    sc = swimmer_config(cfgs[0])
    runs = []
    for compiled in (False, True):
        replicas = Replicas([algorithms.make(c, sc) for c in cfgs], torch.device("cpu"))
        if not runs:
            env = SwimmerEnv(batch_size=32, seed=[1, 2], joint_action=True)
            policy = replica_policy(replicas, replicas.algorithm.collection_policy(replicas.actor))
            data = next(iter(Collector(env, policy, frames_per_batch=2048, total_frames=-1, auto_register_policy_transforms=False)))
        batch = data.clone()
        with torch.no_grad():
            replicas.values(batch)
            ppo.make_estimator(replicas.base, cfgs[0])(batch)
        optim = ppo.make_optimizer(replicas.trainable, cfgs[0].learning_rate, compiled)
        step = ppo.make_gradient_step(replicas, optim, cfgs[0].max_grad_norm, compiled)
        flat = batch.reshape(2, -1)
        outs = [step(flat[:, i * 256 : (i + 1) * 256]) for i in range(4)]
        runs.append((outs, [p.detach().clone() for p in replicas.trainable], [p.detach().clone() for p in Replicas([algorithms.make(c, sc) for c in cfgs], torch.device("cpu")).trainable]))
    (eager, p_eager, start), (comp, p_comp, _) = runs
    for a, b in zip(eager, comp):
        torch.testing.assert_close(b["loss_critic"], a["loss_critic"], rtol=1e-4, atol=1e-7)
        torch.testing.assert_close(b["loss_objective"], a["loss_objective"], rtol=1e-3, atol=1e-5)
        torch.testing.assert_close(b["explained_variance"], a["explained_variance"], rtol=1e-3, atol=1e-4)
    moved = max(float((p - q).abs().max()) for p, q in zip(p_eager, start))
    differ = max(float((p - q).abs().max()) for p, q in zip(p_eager, p_comp))
    assert moved > 1e-4 and differ < 0.05 * moved, (moved, differ)


def test_the_paper_preset_is_table_1():
    """--preset paper resolves to the paper's Table 1 (Liu et al. 2023), written out here: step
    size 1e-4 held constant, 16,384 steps per update, minibatches of 256, 10 epochs, discount
    0.9997, clip 0.2, hidden layers 128-128-64, no entropy bonus; and one plain
    environment (raw observations, unscaled rewards, whole 16,384-step episodes)."""
    from marl.train_config import parse_args

    cfg = parse_args(["--preset", "paper"]).configs[0]
    table1 = dict(learning_rate=1e-4, lr_schedule="constant", steps_per_update=16384, minibatch_size=256, epochs=10,
                  gamma=0.9997, clip_coef=0.2, hidden=(128, 128, 64), ent_coef=0.0)
    assert {k: getattr(cfg, k) for k in table1} == table1
    assert (cfg.n_envs, cfg.obs_encoding, cfg.reward_scale, cfg.train_episode_steps) == (1, "raw", 1.0, 16384)
    assert cfg.value_lambda == cfg.gae_lambda  # one GAE, as a plain PPO
    explicit = parse_args(["--preset", "paper", "--learning-rate", "2e-4"]).configs[0]
    assert explicit.learning_rate == 2e-4 and explicit.lr_schedule == "constant"


def test_value_targets_and_advantages_can_use_their_own_lambdas():
    """With --value-lambda the critic's targets are TorchRL's GAE value targets at that lambda
    while the advantages stay those at --gae-lambda; the run's vectorized GAE gives what
    TorchRL's step-by-step recursion (its default here) gives."""
    import dataclasses

    from marl import algorithms, ppo
    from marl.train_config import TrainConfig, swimmer_config
    from marl.torchrl_env import SwimmerEnv
    from torchrl.collectors import Collector
    from torchrl.objectives.value import GAE

    torch.manual_seed(0)
    cfg = dataclasses.replace(TrainConfig(), gae_lambda=0.9, value_lambda=0.99)
    algorithm = algorithms.make(cfg, swimmer_config(cfg))
    actor, critic = algorithm.networks()
    env = SwimmerEnv(batch_size=8, seed=2, joint_action=True)
    data = next(iter(Collector(env, actor, frames_per_batch=512, total_frames=-1, auto_register_policy_transforms=False)))
    loss = algorithm.loss(actor, critic)
    with torch.no_grad():
        both = ppo.make_estimator(loss, cfg)(data.clone())
        ref = {lam: GAE(gamma=cfg.gamma, lmbda=lam, value_network=critic)(data.clone()) for lam in (0.9, 0.99)}
    torch.testing.assert_close(both["advantage"], ref[0.9]["advantage"])
    torch.testing.assert_close(both["value_target"], ref[0.99]["value_target"])
    assert not torch.allclose(ref[0.9]["value_target"], ref[0.99]["value_target"])
    assert not torch.allclose(ref[0.9]["advantage"], ref[0.99]["advantage"])


@pytest.mark.parametrize("mode", ["ctde", "ippo"])
def test_the_multi_agent_estimates_are_torchrl_s_recursion(mode):
    """The decentralized modes' advantages and value targets (TorchRL's vectorized
    MultiAgentGAE, per swimmer) are those of TorchRL's step-by-step recursion, over episodes
    that end by truncation and by termination within the batch."""
    import dataclasses

    from marl import algorithms, ppo
    from marl.train_config import TrainConfig, swimmer_config
    from marl.torchrl_env import SwimmerEnv
    from torchrl.collectors import Collector
    from torchrl.objectives import ValueEstimators

    torch.manual_seed(0)
    cfg = dataclasses.replace(TrainConfig(), mode=mode, gae_lambda=0.9, value_lambda=0.99, sense_neighbour_arms=False)
    algorithm = algorithms.make(cfg, swimmer_config(cfg))
    actor, critic = algorithm.networks()
    env = SwimmerEnv(batch_size=4, seed=2, joint_action=False, max_steps=150)
    data = next(iter(Collector(env, actor, frames_per_batch=2048, total_frames=-1, auto_register_policy_transforms=False)))
    assert data["next", "truncated"].any() and data["next", "terminated"].any()
    with torch.no_grad():
        got = ppo.make_estimator(algorithm.loss(actor, critic), cfg)(data.clone())
        for lam, key in ((0.9, "advantage"), (0.99, "value_target")):
            ref = algorithm.loss(actor, critic)
            ref.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=lam, vectorized=False)
            torch.testing.assert_close(got[key], ref.value_estimator(data.clone())[key])


ANY_LENGTH_IPPO = ["--mode", "ippo", "--share-actor", "true", "--swimmer-index", "false", "--sense-chain-ends", "true"]
ANY_LENGTH_CTDE = ["--mode", "ctde", "--share-actor", "true", "--swimmer-index", "false", "--sense-chain-ends", "true",
                   "--critic-input", "neighbours"]


@pytest.mark.parametrize("settings", [dict(mode="ippo"), dict(mode="ctde", critic_input="neighbours")], ids=["ippo", "ctde-neighbours"])
def test_pooling_swimmers_leaves_the_loss_as_it_is_and_refuses_the_joint_state(settings):
    """A batch of a chain folded into one sample per swimmer (`fold_swimmers`, what a run
    over several chain lengths trains on) gives IPPO's loss with a shared actor and critic,
    and MAPPO's with a critic on each swimmer's neighbourhood, the terms of the unfolded
    batch; batches of two lengths pool into one. A batch holding the joint state (the input
    of ctde's other critics) is refused, naming it."""
    import dataclasses

    from marl import algorithms, ppo
    from marl.train_config import TrainConfig, swimmer_config
    from marl.torchrl_env import SwimmerEnv, fold_swimmers, with_transforms
    from torchrl.collectors import Collector

    torch.manual_seed(0)
    cfg = dataclasses.replace(TrainConfig(), share_actor=True, swimmer_index=False, sense_chain_ends=True, **settings)
    batches = {}
    for n in (2, 3):
        algorithm = algorithms.make(dataclasses.replace(cfg, n_swimmers=n), swimmer_config(cfg, n))
        if n == 2:
            actor, critic = algorithm.networks()
            loss = algorithm.loss(actor, critic)
            loss.reduction = "none"  # as `marl.replicas` reduces it
            estimate = ppo.make_estimator(loss, cfg)
        env = SwimmerEnv(batch_size=4, seed=n, joint_action=False, **{**dataclasses.asdict(swimmer_config(cfg, n)), "max_steps": 150})
        env = with_transforms(env, algorithm.env_transforms())
        data = next(iter(Collector(env, actor, frames_per_batch=256, total_frames=-1, auto_register_policy_transforms=False)))
        with torch.no_grad():
            estimate(data)
        keys = [k for k in loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
        batches[n] = data.reshape(-1).select(*keys, loss.tensor_keys.advantage, loss.tensor_keys.value_target, strict=False)
    with torch.no_grad():
        for n, batch in batches.items():
            folded = fold_swimmers(batch)
            assert folded.batch_size == (256 * n,)
            a, b = loss(batch), loss(folded)
            for k in ("loss_objective", "loss_critic"):  # reduced as the training step reduces them
                torch.testing.assert_close(b[k].mean(), a[k].mean(), rtol=1e-5, atol=1e-7)
        pooled = torch.cat([fold_swimmers(b) for b in batches.values()])
        assert pooled.batch_size == (256 * 5,) and bool(torch.isfinite(loss(pooled)["loss_objective"]).all())
    with pytest.raises(ValueError, match="'state'"):
        fold_swimmers(batches[2].update({"state": torch.zeros(256, 20)}))


@pytest.mark.parametrize("mode, best_by", [(ANY_LENGTH_IPPO, "mean"), (ANY_LENGTH_CTDE, "own")], ids=["ippo", "ctde-neighbours-own"])
def test_one_run_trains_an_actor_on_several_chain_lengths(tmp_path, run_main, mode, best_by):
    """--train-lengths 2,3: each update collects steps_per_update steps at each length and
    takes as many gradient steps as that many steps take in a single length's run, its
    minibatches pooling the swimmers of both; every evaluation replays both lengths, best.pt
    holds the best mean ratio over them (with --best-by own: the best return at the run's own
    length), and the run's policy acts at another length."""
    import csv

    from marl import policy

    out = tmp_path / "r"
    run_main("marl.train", *mode, "--train-lengths", "2,3", "--best-by", best_by, "--total-steps", "4096", "--out", str(out), *TINY)
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["frames"] == 4096 and ck["updates"] == 2
    assert {float(v["step"]) for v in ck["optim"]["state"].values()} == {2 * 2 * (2 * 1024 // 256)}
    assert set(ck["env_lengths"]) == {"3"} and ck["env_lengths"]["3"]["rear"].shape == (16, 3)  # its 16 systems of three swimmers
    evals = list(csv.DictReader(open(out / "eval.csv")))
    assert len(evals) == 2
    for e in evals:
        mean = (float(e["det_ratio_n2"]) + float(e["det_ratio_n3"])) / 2
        assert float(e["det_ratio_lengths_mean"]) == pytest.approx(mean)
        lasted = [float(e[f"det_ratio_n{m}"]) * int(e[f"det_steps_n{m}"]) / ck["config"]["eval_steps"] for m in (2, 3)]
        assert float(e["det_reach_lengths_mean"]) == pytest.approx(sum(lasted) / 2)
        assert float(e["det_ratio_n2"]) == pytest.approx(float(e["det_ratio_to_single"]))
    best = torch.load(out / "best.pt", weights_only=False)
    key = {"mean": "det_reach_lengths_mean", "own": "det_return_n2"}[best_by]
    assert best["eval"][key] == pytest.approx(max(float(e[key]) for e in evals))
    assert "charts/episodic_reward_ma100_n3" in open(out / "metrics.csv").readline()
    assert policy.load(out, n_swimmers=5).n_swimmers == 5
    from marl.evaluate import closing_summary as _closing

    # The closing summary picks the same evaluation as best.pt: the mean ratio, not the own length's return.
    evs = [{"frames": 1, "det_return": 5.0, "det_ratio_to_single": 1.1, "det_ratio_lengths_mean": 1.0},
           {"frames": 2, "det_return": 4.0, "det_ratio_to_single": 1.0, "det_ratio_lengths_mean": 1.2}]
    assert _closing([], evs)["best_frames"] == 2
    # ... each length's ratio counted for the share of the replay it lasted: a faster snapshot
    # whose chain of three lost a swimmer a quarter of the way in is not the best.
    lost = {"frames": 3, "det_return": 1.0, "det_ratio_to_single": 1.24, "det_ratio_lengths_mean": 1.19, "det_reach_lengths_mean": (1.24 + 1.14 / 4) / 2}
    held = {"frames": 4, "det_return": 4.0, "det_ratio_to_single": 1.02, "det_ratio_lengths_mean": 1.08, "det_reach_lengths_mean": 1.08}
    assert _closing([], [lost, held])["best_frames"] == 4
    # --best-by own: the run's own length's return alone, whatever the other lengths did.
    assert _closing([], [lost, held], best_by="own")["best_frames"] == 4
    assert _closing([], evs, best_by="own")["best_frames"] == 1


def test_an_actor_of_another_run_starts_a_run_where_it_fits(tmp_path, run_main):
    """--init-actor: a pair's any-length ctde actor starts an ippo run over chains of two and
    three (after one update at a negligible step size
    the actor is still the pair's, not a fresh one); an actor of the centralized agent, of
    other layers, of other sensing, or one that acts at two swimmers only is refused before
    anything is written, naming why."""
    pair, fixed, central = tmp_path / "pair", tmp_path / "fixed", tmp_path / "central"
    any_length = ["--share-actor", "true", "--swimmer-index", "false", "--sense-chain-ends", "true"]
    run_main("marl.train", "--mode", "ctde", *any_length, "--total-steps", "1024", "--out", str(pair), *TINY)
    start = torch.load(pair / "best.pt", weights_only=False)["actor"]
    chain = ["--mode", "ippo", *any_length, "--train-lengths", "2,3", "--total-steps", "2048", "--learning-rate", "1e-9", *TINY]
    run_main("marl.train", *chain, "--init-actor", str(pair), "--out", str(tmp_path / "a"))
    run_main("marl.train", *chain, "--out", str(tmp_path / "b"))
    a, b = (torch.load(tmp_path / d / "last.pt", weights_only=False)["actor"] for d in "ab")
    assert set(a) == set(start)
    for k in start:
        torch.testing.assert_close(a[k], start[k], rtol=0, atol=1e-6)
    assert any(not torch.allclose(b[k], start[k], atol=1e-3) for k in start), "a fresh actor is not the pair's"
    # The start is evaluated before the first update (at frames 0), a fresh actor is not; no
    # later snapshot of a negligible step size scores above it, so best.pt is the start itself.
    frames_a, frames_b = ([int(row["frames"]) for row in csv.DictReader(open(tmp_path / d / "eval.csv"))] for d in "ab")
    assert frames_a[0] == 0 and frames_a[1:] == frames_b and 0 not in frames_b, (frames_a, frames_b)
    best_a = torch.load(tmp_path / "a" / "best.pt", weights_only=False)
    assert best_a["frames"] == 0 and all(torch.equal(best_a["actor"][k], start[k]) for k in start)
    run_main("marl.train", "--mode", "ctde", "--total-steps", "1024", "--out", str(fixed), *TINY)
    run_main("marl.train", "--mode", "centralized", "--total-steps", "1024", "--out", str(central), *TINY)
    for source, args, needle in (
        (central, ["--mode", "ctde"], "mode: 'centralized' there, 'ctde' here"),
        (pair, ["--mode", "ctde", *any_length, "--hidden", "64,64"], "hidden: (128, 128, 64) there, (64, 64) here"),
        (pair, ["--mode", "ctde", "--share-actor", "true", "--swimmer-index", "false"], "sense_chain_ends: True there, False here"),
        (fixed, ["--mode", "ctde", "--n-swimmers", "3", "--preset", "default"], "trained with 2 swimmers"),
    ):
        r = run_main("marl.train", *args, "--init-actor", str(source), "--out", str(tmp_path / "x"), *TINY, check=False)
        assert r.returncode == 2 and needle in r.stderr, r.stderr
        assert not (tmp_path / "x" / "config.json").exists()


def test_each_replica_starts_from_its_own_seeds_actor(tmp_path, run_main):
    """--init-actor with "{seed}": each of --seeds starts from the run its seed names (after an
    update at a negligible step size each replica's actor is still its own start, and the two
    starts differ), the replicas resume together, and a seed whose start is missing is refused
    before anything is written, naming the path."""
    any_length = ["--mode", "ctde", "--share-actor", "true", "--swimmer-index", "false", "--sense-chain-ends", "true"]
    pairs = tmp_path / "pairs"
    run_main("marl.train", *any_length, "--seeds", "0,1", "--total-steps", "1024", "--out", str(pairs), *TINY)
    starts = {s: torch.load(pairs / f"ctde-n2-s{s}" / "best.pt", weights_only=False)["actor"] for s in (0, 1)}
    assert any(not torch.allclose(starts[0][k], starts[1][k], atol=1e-3) for k in starts[0]), "the two starts differ"
    chain = [*any_length, "--n-swimmers", "3", "--preset", "default", "--learning-rate", "1e-9", "--init-actor", str(pairs / "ctde-n2-s{seed}"), *TINY]
    run_main("marl.train", *chain, "--seeds", "1,0", "--total-steps", "1024", "--out", str(tmp_path / "chain"))
    for s in (0, 1):
        run = tmp_path / "chain" / f"ctde-n3-s{s}"
        assert json.loads((run / "config.json").read_text())["init_actor"] == str(pairs / f"ctde-n2-s{s}")
        actor = torch.load(run / "last.pt", weights_only=False)["actor"]
        for k in starts[s]:
            torch.testing.assert_close(actor[k], starts[s][k], rtol=0, atol=1e-6)
    runs = [str(tmp_path / "chain" / f"ctde-n3-s{s}") for s in (1, 0)]
    run_main("marl.train", "--resume", *runs, "--total-steps", "2048")
    assert all(torch.load(Path(r) / "last.pt", weights_only=False)["frames"] == 2048 for r in runs)
    r = run_main("marl.train", *chain, "--seeds", "0,5", "--total-steps", "1024", "--out", str(tmp_path / "x"), check=False)
    assert r.returncode == 2 and "ctde-n2-s5" in r.stderr, r.stderr
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").rglob("config.json"))


@pytest.mark.parametrize("compiled", ["false", "true"])
def test_a_critic_warmup_leaves_the_started_actor_exactly_as_it_was(tmp_path, run_main, compiled):
    """--critic-warmup-steps: while it lasts the critic learns and the actor, started from a
    pair's, stays bit for bit the pair's (compiled too: the step reads the actor's weight at
    each call); after it the actor learns with Adam's step counts started afresh (the
    critic's run on), and a run resumed across the switch is the straight run."""
    pair = tmp_path / "pair"
    any_length = ["--mode", "ctde", "--share-actor", "true", "--swimmer-index", "false", "--sense-chain-ends", "true"]
    run_main("marl.train", *any_length, "--total-steps", "1024", "--out", str(pair), *TINY)
    start = torch.load(pair / "best.pt", weights_only=False)["actor"]
    tiny = [a for a in TINY if a not in ("--compile", "false")] + ["--compile", compiled]
    chain = [*any_length, "--n-swimmers", "3", "--preset", "default", "--init-actor", str(pair), "--critic-warmup-steps", "1536",
             "--lr-schedule", "constant", "--seed", "5", *tiny]
    split, straight = tmp_path / "split", tmp_path / "straight"
    run_main("marl.train", *chain, "--total-steps", "2048", "--out", str(split))  # two updates, both warming up
    warm = torch.load(split / "last.pt", weights_only=False)
    for k in start:
        assert torch.equal(warm["actor"][k], start[k]), k
    # The same run's first update alone (its warm-up 1000 steps): the second update moved the critic.
    one = [*chain[: chain.index("1536")], "1000", *chain[chain.index("1536") + 1 :]]
    run_main("marl.train", *one, "--total-steps", "1024", "--out", str(tmp_path / "one"))
    first = torch.load(tmp_path / "one" / "last.pt", weights_only=False)["critic"]
    assert any(not torch.equal(warm["critic"][k], first[k]) for k in first), "the critic learned"
    # The policy of its samples (up to the float rounding of two ways of computing it).
    assert all(e["losses/approx_kl"] < 1e-7 and e["losses/clip_fraction"] == 0 for e in warm["metrics"])
    per_update = 2 * 1024 // 256
    assert {float(v["step"]) for v in warm["optim"]["state"].values()} == {0.0, 2 * per_update}  # the actor's restarted
    if compiled == "true":
        return
    run_main("marl.train", "--resume", str(split), "--total-steps", "3072")
    run_main("marl.train", *chain, "--total-steps", "3072", "--out", str(straight))
    a, b = (torch.load(d / "last.pt", weights_only=False) for d in (straight, split))
    assert any(not torch.equal(a["actor"][k], start[k]) for k in start), "the actor learns after the warm-up"
    assert {float(v["step"]) for v in a["optim"]["state"].values()} == {per_update, 3 * per_update}
    for part in ("actor", "critic"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), f"{part}.{k}"


def test_the_episode_tracker_counts_returns_as_a_step_by_step_loop_does():
    """Episode returns (in the paper's units: reward / scale), their
    order, the carried partial returns and the termination count, against a plain loop over
    steps and systems; batches with several ends per system, none at all, episodes spanning
    batches and more than 100 episodes (the moving average's window)."""
    from tensordict import TensorDict

    from marl.ppo import EpisodeTracker

    rng = np.random.default_rng(3)
    B, scale = 5, 0.25
    tracker = EpisodeTracker(B, scale)
    running, ended, terminations = [0.0] * B, [], 0
    for T, p_end in ((40, 0.0), (300, 0.05), (7, 0.5), (200, 0.2)):
        reward = rng.normal(size=(B, T, 1)).astype(np.float32)
        done = rng.random((B, T, 1)) < p_end
        terminated = done & (rng.random((B, T, 1)) < 0.5)
        for t in range(T):
            for b in range(B):
                running[b] += float(reward[b, t, 0]) / scale
            for b in range(B):
                if done[b, t, 0]:
                    ended.append(running[b])
                    running[b] = 0.0
                    terminations += int(terminated[b, t, 0])
        nxt = {"reward": reward, "done": done, "terminated": terminated}
        data = TensorDict({"next": TensorDict({k: torch.from_numpy(v) for k, v in nxt.items()}, [B, T])}, [B, T])
        tracker.update(data)
        assert tracker.count == len(ended) and tracker.terminations == terminations
        np.testing.assert_allclose(list(tracker.last), ended[-100:], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(tracker.running.numpy(), running, rtol=1e-9, atol=1e-9)
    assert len(ended) > 100 and tracker.moving_average() == pytest.approx(np.mean(ended[-100:]))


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
        (["--reset-gap-low", "3"], "d_lower = 5 must be smaller than reset_gap_low = 3"),
        (["--compile", "maybe"], "maybe"),
        (["--lr-schedule", "cosine"], "cosine"),
        (["--value-lambda", "0"], "value-lambda"),
        (["--obs-frames", "2"], "--obs-frames was removed from the trainer after commit a6b0d81"),
        (["--kickstart", "RUN"], "--kickstart was removed from the trainer after commit a6b0d81"),
        (["--mode", "ctde", "--critic-input", "state+obs"], "--critic-input state+obs was removed from the trainer after commit a6b0d81"),
        (["--mode", "ctde", "--critic-input", "obs"], "'obs'"),
        (["--mode", "ippo", "--critic-input", "neighbours"], "--mode ippo"),
        (["--share-actor", "true"], "--mode centralized"),
        (["--train-gap-bound", "25"], "--train-gap-bound must be 0 (off) or lie in (--reset-gap-high = 30"),
        (["--train-gap-bound", "70"], "got 70.0"),
        (["--train-gap-bound", "nan"], "got nan"),
        (["--best-by", "last"], "--best-by must be 'mean' or 'own', got 'last'"),
        ([*ANY_LENGTH_IPPO, "--train-lengths", "2,x"], "--train-lengths expects integers like 2,3,4, got '2,x'"),
        ([*ANY_LENGTH_IPPO, "--train-lengths", "2,2"], "two or more different chain lengths in [2, 64], got 2,2"),
        ([*ANY_LENGTH_IPPO, "--train-lengths", "2,65"], "got 2,65"),
        ([*ANY_LENGTH_IPPO, "--train-lengths", "3,4"], "must hold the run's own length --n-swimmers 2"),
        (["--mode", "ctde", "--share-actor", "true", "--swimmer-index", "false", "--train-lengths", "2,3"], "--mode ctde with these settings"),
        (["--mode", "ctde", "--critic-input", "neighbours", "--share-actor", "true", "--train-lengths", "2,3"], "--mode ctde with these settings"),
        (["--mode", "ctde", "--critic-reach", "3"], "--critic-reach 3 sets the critic of --critic-input neighbours (ctde), not 'state'"),
        (["--mode", "ctde", "--critic-input", "neighbours", "--critic-reach", "0"], "--critic-reach must be an integer in [1, 63], got 0"),
        (["--mode", "ippo", "--share-actor", "true", "--train-lengths", "2,3"], "a network whose input depends on the length"),
        (["--critic-warmup-steps", "6000000"], "--critic-warmup-steps (6000000) must be less than --total-steps (6000000)"),
        (["--critic-warmup-steps", "-1"], "--critic-warmup-steps must be an integer in [0, 1000000000000], got -1"),
        (["--reset-start-share", "1.5"], "--reset-start-share must be a number in [0, 1], got 1.5"),
        (["--reset-start-share", "0.2", "--reset-gap-high", "15", "--train-gap-bound", "18"],
         "--train-gap-bound 18 must lie above the evaluation start's gap 20"),
    ],
)
def test_bad_arguments_are_refused_clearly(tmp_path, args, needle, run_main):
    r = run_main("marl.train", "--out", str(tmp_path / "x"), *args, check=False)
    assert r.returncode == 2 and needle in r.stderr, r.stderr
    assert not (tmp_path / "x").exists()


def test_evaluate_and_resume_refuse_missing_runs(tmp_path, run_main):
    r = run_main("marl.evaluate", str(tmp_path), check=False)
    assert r.returncode == 2 and "no checkpoint" in r.stderr and "nor last.pt" in r.stderr
    r = run_main("marl.train", "--resume", str(tmp_path), check=False)
    assert r.returncode == 2 and "config.json" in r.stderr


def test_help_lists_every_setting(capsys):
    """--help prints each TrainConfig field, by group, in a line or two (texts may hold a '%')."""
    import dataclasses

    from marl.train_config import TrainConfig, parse_args

    with pytest.raises(SystemExit) as e:
        parse_args(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for f in dataclasses.fields(TrainConfig):
        assert "--" + f.name.replace("_", "-") in out, f.name
    assert "--mode {centralized,ctde,ippo}" in out.split("\n\n")[0], "the usage line names the modes"
    assert out.split("\n\n")[1].startswith("Trains the swimmers with PPO"), "--help opens with what the command does"
    assert "one each for runs side by side" in " ".join(out.split())  # wrapped to the terminal's width
    for group in ("task:", "algorithm:", "experiment:", "start:"):
        assert f"\n{group}\n" in out, group
    assert len(out.splitlines()) < 150, "one line or two a setting"


def test_only_the_algorithms_name_the_modes():
    """The training loop, the evaluation, the policies and the figures ask the run's
    `marl.algorithms` class what they need; none compares the mode's name (defaults aside)."""
    import re

    from marl import algorithms

    allowed = {"study.py": 2, "train_config.py": 1}  # the study's default modes, TrainConfig's default mode
    for path in (ROOT / "marl").glob("*.py"):
        hits = len(re.findall(r'"(centralized|ctde|ippo)"', path.read_text()))
        assert hits == allowed.get(path.name, 0), f"{path.name} names a mode {hits} times"
    for mode in algorithms.MODES:
        cls = algorithms.get(mode)
        assert cls.name == mode and issubclass(cls, algorithms.Algorithm)


@pytest.mark.slow
def test_reading_settings_and_run_folders_needs_neither_torch_nor_torchrl():
    code = ("import sys\nimport marl.train_config, marl.run_folder, marl.algorithms, marl.train, marl.evaluate, marl.study\n"
            "from marl.train_config import parse_args\nparse_args(['--mode', 'ctde'])\n"
            "heavy = sorted(m for m in ('torch', 'torchrl', 'tensordict', 'ray') if m in sys.modules)\nprint(heavy)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr[-2000:])


def test_the_last_quarters_ratio_is_the_held_gait_without_the_approach():
    """A pair from the paper's start idles for the first 300 of 400 steps (idle swimmers do not
    move: zero displacement), then both swim the N-G stroke: the last quarter's ratio is the
    stroke's own (> 1 beside a neighbour), the whole replay's a quarter of it; a replay of 200
    steps, all idle, scores 0 on both."""
    from marl.config import SwimmerConfig
    from marl.evaluate import rollout, summarize

    sc = SwimmerConfig()
    steps = iter(range(10**6))
    stroke = lambda t: torch.tensor([[0, 0]]) if t < 300 else torch.tensor([[1 + t % 2, 1 + t % 2]])
    policy = lambda td: td.set(("swimmer", "action"), stroke(next(steps)))
    out = summarize(rollout(policy, "ctde", sc, 400, deterministic=True), sc)
    assert out["steps"] == 400
    assert out["ratio_last_quarter"] > 1.0
    assert out["ratio_to_single"] == pytest.approx(out["ratio_last_quarter"] / 4, rel=1e-6)  # float32 displacements
    steps = iter(range(10**6))
    short = summarize(rollout(policy, "ctde", sc, 200, deterministic=True), sc)
    assert short["ratio_last_quarter"] == 0.0 and short["ratio_to_single"] == 0.0


def test_a_run_of_a_removed_setting_replays_at_its_neutral_value_and_is_not_resumed(tmp_path, run_main):
    """Settings removed from the trainer (levers measured and not kept) still load from an old
    run folder: at their neutral value they change nothing and the run resumes; a run that used
    one replays where it left the actor as it is (a reward term), is refused for --resume with a
    line naming the setting and the commit that has its code, and one that changed what the actor
    reads (--obs-frames 3) is refused for replays too. The command line names a removed flag so."""
    from marl.policy import load
    from marl.run_folder import load_checkpoint, save_checkpoint
    from marl.train_config import REMOVED_AT, config_from_dict

    run = tmp_path / "run"
    run_main("marl.train", "--mode", "ctde", "--total-steps", "1024", "--out", run, *TINY)

    def saved_with(**removed):
        for name in ("config.json",):
            cfg = json.loads((run / name).read_text())
            (run / name).write_text(json.dumps({**cfg, **removed}))
        for name in ("last.pt", "best.pt"):
            ck = load_checkpoint(run / name)
            save_checkpoint(run / name, {**ck, "config": {**ck["config"], **removed}})

    neutral = dict(own_credit=0.0, idle_cost=0.0, shaping_coef=0.0, obs_frames=1, value_norm=False, kickstart="", kickstart_coef=1.0,
                   kickstart_decay_steps=0, sense_behind="all")
    saved_with(**neutral)
    assert config_from_dict(json.loads((run / "config.json").read_text()), resume=True).mode == "ctde"
    run_main("marl.train", "--resume", run, "--total-steps", "2048")  # neutral: resumed as it was
    saved_with(own_credit=0.5)
    assert load(run).act({a: np.full(8, 0.5, np.float32) for a in ("swimmer_0", "swimmer_1")}).keys() == {"swimmer_0", "swimmer_1"}
    ev = json.loads(run_main("marl.evaluate", run, "--deterministic", "--steps", "64").stdout)
    assert ev["mode"] == "ctde" and ev["steps"] == 64
    r = run_main("marl.train", "--resume", run, "--total-steps", "4096", check=False)
    assert r.returncode == 2 and f"trained with --own-credit 0.5, a setting removed from the trainer after commit {REMOVED_AT}" in r.stderr, r.stderr
    saved_with(own_credit=0.0, obs_frames=3)
    with pytest.raises(ValueError, match=f"--obs-frames 3, a setting removed from the trainer after commit {REMOVED_AT}.*replay it with"):
        load(run)
    for flags, needle in ((["--own-credit", "0.5"], "--own-credit was removed"), (["--mode", "ctde", "--critic-input=state+obs"], "--critic-input state+obs was removed")):
        r = run_main("marl.train", *flags, "--out", tmp_path / "x", check=False)
        assert r.returncode == 2 and needle in r.stderr and REMOVED_AT in r.stderr, r.stderr
