"""Seeds as a batch dimension (`marl.replicas`): a replica trains as the single run of its
seed does, replicas do not leak into each other, and their run folders are run folders."""

import dataclasses
import json

import pytest
import torch

from marl.train import train_replicas
from marl.train_config import TrainConfig

TINY = dict(total_steps=1024, steps_per_update=1024, n_envs=16, minibatch_size=256, epochs=1, eval_every=1024, eval_steps=64,
            eval_episodes=1, compile=False)


def _last(run_dir):
    return torch.load(run_dir / "last.pt", weights_only=True)


def _max_difference(a: dict, b: dict) -> float:
    assert set(a) == set(b)
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def _replicas(cfgs):
    from marl import algorithms
    from marl.replicas import Replicas
    from marl.train_config import swimmer_config

    return Replicas([algorithms.make(c, swimmer_config(c)) for c in cfgs], torch.device("cpu"))


def _minibatches(replicas, cfgs, systems_per_replica: int = 16):
    """A first minibatch of 256 per replica (K, 256): one collected batch of 512 steps each,
    with the critic's values and GAE written in, as a training update has them."""
    from torchrl.collectors import Collector

    from marl import ppo
    from marl.replicas import replica_policy
    from marl.torchrl_env import SwimmerEnv
    from marl.train_config import swimmer_config

    K = len(cfgs)
    env = SwimmerEnv(batch_size=K * systems_per_replica, seed=[c.seed for c in cfgs], joint_action=replicas.algorithm.joint_action,
                     **dataclasses.asdict(swimmer_config(cfgs[0])))
    data = next(iter(Collector(env, replica_policy(replicas, replicas.algorithm.collection_policy(replicas.actor)),
                               frames_per_batch=K * 512, total_frames=-1, auto_register_policy_transforms=False)))
    with torch.no_grad():
        replicas.values(data)
        ppo.make_estimator(replicas.base, cfgs[0])(data)
    return data.reshape(K, -1)[:, :256]


@pytest.mark.parametrize("settings", [dict(mode="centralized"), dict(mode="ctde"),
                                      dict(mode="ippo", share_actor=True, swimmer_index=False, train_lengths=(2, 3))],
                         ids=["centralized", "ctde", "ippo-lengths-2-3"])
def test_a_replicas_first_update_is_the_single_run_of_its_seed(tmp_path, settings):
    """Three seeds as replicas against seed 4 alone: the same losses, the same parameters after
    the update (to float32 rounding), the same evaluation; the other seeds' differ. Also for
    a run over chains of two and three swimmers."""
    cfgs = [TrainConfig(seed=s, **settings, **TINY) for s in (3, 4, 5)]
    train_replicas(cfgs, [tmp_path / f"k{s}" for s in (3, 4, 5)], progress=False)
    train_replicas([TrainConfig(seed=4, **settings, **TINY)], [tmp_path / "single"], progress=False)
    rep, one = _last(tmp_path / "k4"), _last(tmp_path / "single")
    for key in ("losses/policy", "losses/value", "losses/approx_kl", "losses/entropy"):
        assert rep["metrics"][0][key] == pytest.approx(one["metrics"][0][key], rel=1e-4, abs=1e-7), key
    for part in ("actor", "critic"):
        assert _max_difference(rep[part], one[part]) < 1e-5, part
    assert _max_difference(rep["optim"]["state"][0], one["optim"]["state"][0]) < 1e-5
    for key in ("det_return", *(("det_return_n3",) if "train_lengths" in settings else ())):
        assert rep["evals"][0][key] == pytest.approx(one["evals"][0][key], rel=1e-6, abs=1e-9), key
    assert _max_difference(_last(tmp_path / "k3")["actor"], rep["actor"]) > 1e-2, "another seed, another network"


def test_a_replica_trains_as_the_single_run_of_its_seed_over_many_updates(tmp_path):
    """Eight updates of three epochs, the learning rate falling, evaluations between them:
    seed 4 beside seeds 3 and 5 ends where seed 4 alone does (float32 rounding only), with
    Adam's step count, the schedule and the evaluations alike. Runs of 6e6 steps still part
    (rounding differences grow over hundreds of updates), as two machines' runs do."""
    tiny = {**TINY, "total_steps": 8192, "epochs": 3, "eval_every": 2048}
    train_replicas([TrainConfig(seed=s, **tiny) for s in (3, 4, 5)], [tmp_path / f"k{s}" for s in (3, 4, 5)], progress=False)
    train_replicas([TrainConfig(seed=4, **tiny)], [tmp_path / "single"], progress=False)
    rep, one = _last(tmp_path / "k4"), _last(tmp_path / "single")
    assert len(rep["metrics"]) == len(one["metrics"]) == 8
    for part in ("actor", "critic"):
        assert _max_difference(rep[part], one[part]) < 1e-5, part
    assert [m["charts/learning_rate"] for m in rep["metrics"]] == [m["charts/learning_rate"] for m in one["metrics"]]
    assert _max_difference(rep["optim"]["state"][0], one["optim"]["state"][0]) < 1e-5
    assert [e["det_return"] for e in rep["evals"]] == pytest.approx([e["det_return"] for e in one["evals"]], rel=1e-5, abs=1e-7)


def test_the_gradients_of_replicas_are_each_replicas_own():
    """The summed loss's gradient with respect to replica r's parameters is replica r's loss's
    gradient alone: doubling one replica's advantages changes its gradient only."""
    cfgs = [TrainConfig(mode="ctde", seed=s) for s in (0, 1, 2)]
    replicas = _replicas(cfgs)
    mb = _minibatches(replicas, cfgs)

    def grads(minibatches):
        for p in replicas.trainable:
            p.grad = None
        total, _ = replicas.losses(minibatches)
        total.backward()
        return [p.grad.clone() for p in replicas.trainable]

    before = grads(mb)
    changed = mb.clone()
    key = replicas.base.tensor_keys.advantage
    changed.get(key)[1] *= -1.0
    after = grads(changed)
    for g0, g1 in zip(before, after):
        torch.testing.assert_close(g1[0], g0[0])
        torch.testing.assert_close(g1[2], g0[2])
    assert any(not torch.allclose(g1[1], g0[1]) for g0, g1 in zip(before, after)), "replica 1's gradient moves"


def test_a_replicated_group_resumes_together_and_its_folders_alone(tmp_path, run_main):
    """Each seed's folder is a run folder: --resume continues the group, or one seed alone;
    marl.evaluate and marl.policy read it. Replicas seeds 3 and 9 trained together end where
    seed 3 trained in another group ends (no leak)."""
    common = ["--mode", "ctde", "--steps-per-update", "1024", "--n-envs", "16", "--epochs", "1", "--eval-every", "1024",
              "--eval-steps", "32", "--eval-episodes", "1", "--compile", "false", "--lr-schedule", "constant"]
    run_main("marl.train", "--seeds", "3,9", "--total-steps", "1024", "--out", tmp_path / "g", *common)
    run_main("marl.train", "--seeds", "3,4", "--total-steps", "1024", "--out", tmp_path / "h", *common)
    a, b = tmp_path / "g" / "ctde-n2-s3", tmp_path / "h" / "ctde-n2-s3"
    assert _max_difference(_last(a)["actor"], _last(b)["actor"]) == 0.0, "seed 3 trained the same beside seed 9 and seed 4"
    run_main("marl.train", "--resume", a, tmp_path / "g" / "ctde-n2-s9", "--total-steps", "2048")
    run_main("marl.train", "--resume", b, "--total-steps", "2048")
    assert _last(a)["frames"] == _last(b)["frames"] == 2048
    assert _max_difference(_last(a)["actor"], _last(b)["actor"]) < 1e-5, "resumed alone or in a group: the same run"
    ev = json.loads(run_main("marl.evaluate", a, "--deterministic", "--steps", "32").stdout)
    assert ev["mode"] == "ctde" and ev["steps"] <= 32
    from marl.policy import load

    assert load(a).train_config.seed == 3
    r = run_main("marl.train", "--resume", a, tmp_path / "h" / "ctde-n2-s4", "--total-steps", "4096", check=False)
    assert r.returncode == 2 and "stand at different steps" in r.stderr, r.stderr


def test_a_stop_while_a_group_saves_leaves_every_replica_at_one_update(tmp_path, run_main, monkeypatch):
    """SIGTERM arriving after the first replica's last.pt of an update is written (a
    scheduler's preemption between two saves) waits for the others: the group stops at one
    update, metrics.csv at last.pt's, and resumes together."""
    import os
    import signal

    from marl import run_folder

    real, sent = run_folder.save_checkpoint, []

    def save_then_stop(path, obj):
        real(path, obj)
        if path.name == "last.pt" and obj["updates"] == 2 and not sent:
            sent.append(path.parent.name)
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(run_folder, "save_checkpoint", save_then_stop)
    common = ["--mode", "ctde", "--steps-per-update", "1024", "--n-envs", "16", "--epochs", "1", "--eval-every", "1024",
              "--eval-steps", "32", "--eval-episodes", "1", "--compile", "false"]
    r = run_main("marl.train", "--seeds", "3,4,5", "--total-steps", "4096", "--out", tmp_path, *common, check=False)
    assert sent == ["ctde-n2-s3"] and r.returncode == 143, r.stderr
    dirs = [tmp_path / f"ctde-n2-s{s}" for s in (3, 4, 5)]
    from marl.io import read_csv

    assert [_last(d)["frames"] for d in dirs] == [2048] * 3
    assert [int(read_csv(d / "metrics.csv")[-1]["frames"]) for d in dirs] == [2048] * 3
    monkeypatch.setattr(run_folder, "save_checkpoint", real)
    run_main("marl.train", "--resume", *dirs)
    assert [_last(d)["frames"] for d in dirs] == [4096] * 3


def test_the_device_option_runs_the_networks_on_a_gpu_where_there_is_one(tmp_path, run_main):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device on this machine: --device cuda is refused here (test_bad_arguments_are_refused_clearly)")
    run_main("marl.train", "--seeds", "0-1", "--device", "cuda", "--total-steps", "1024", "--steps-per-update", "1024",
             "--n-envs", "16", "--epochs", "1", "--eval-every", "1024", "--eval-steps", "32", "--eval-episodes", "1",
             "--out", tmp_path / "gpu")
    assert _last(tmp_path / "gpu" / "centralized-n2-s0")["frames"] == 1024


@pytest.mark.parametrize("mode", ["centralized", "ctde"])
def test_the_replicas_batched_evaluation_is_each_replicas_own(mode):
    """`evaluate_replicas` (one batched replay of every replica) gives each replica what
    `evaluate_policy` gives its actor alone: the deterministic replay and, from the same seed,
    the stochastic draws."""
    from marl import algorithms
    from marl.evaluate import evaluate_policy, evaluate_replicas
    from marl.replicas import Replicas
    from marl.train_config import swimmer_config

    cfgs = [TrainConfig(mode=mode, seed=s, eval_steps=300, eval_episodes=3) for s in (2, 7)]
    sc = swimmer_config(cfgs[0])
    algos = [algorithms.make(c, sc) for c in cfgs]
    replicas = Replicas(algos, torch.device("cpu"))
    got = evaluate_replicas(replicas, 4)
    for r, algo in enumerate(algos):
        with replicas.replica(r):
            alone = evaluate_policy(algo, replicas.actor, 4)
        for key in ("det_return", "det_ratio_to_single", "det_steps", "stoch_return_mean", "stoch_ratio_mean"):
            assert got[r][key] == pytest.approx(alone[key], rel=1e-6, abs=1e-9), (r, key)
    assert got[0]["stoch_return_mean"] != got[1]["stoch_return_mean"]


def test_the_compiled_gradient_step_follows_the_learning_rate_and_the_critics_weight():
    """The compiled step keeps guards on tensors only (`marl.ppo.make_gradient_step`): what
    changes between its calls must reach it as a tensor. Two replicas stepped compiled and
    eager from the same start, the schedule's learning rate and the critic's weight changed
    between steps (as the schedule and the value normalization change them): the same
    parameters after every step. A value frozen into the compiled step would part them by
    about the learning rate per step (1e-2 here) against float32 rounding (< 1e-4)."""
    from marl import ppo

    cfgs = [TrainConfig(seed=s, learning_rate=1e-2, lr_schedule="linear", steps_per_update=512, total_steps=8 * 512) for s in (0, 1)]

    def stepper(max_grad_norm: float, compiled: bool):
        replicas = _replicas(cfgs)
        optim = ppo.make_optimizer(replicas.trainable, cfgs[0].learning_rate, compiled)
        return replicas, optim, ppo.make_schedule(optim, cfgs[0], 0), ppo.make_gradient_step(replicas, optim, max_grad_norm, compiled)

    runs = [stepper(0.5, compiled) for compiled in (True, False)]
    mb = _minibatches(runs[0][0], cfgs)
    for step, weight in enumerate((0.5, 4.0, 0.0, 2.0, 1.0, 8.0)):
        for reps, _, schedule, gradient_step in runs:
            for r in range(2):  # each replica's own weight, as the value normalization sets it
                with reps.replica(r):
                    reps.base.critic_coeff.fill_(weight * (r + 1))
            gradient_step(mb.clone())
            schedule.step()
        (a, *_), (b, *_) = runs
        assert float(runs[0][1].param_groups[0]["lr"]) == pytest.approx(1e-2 * (1 - (step + 1) / 8))
        assert max(float((x - y).abs().max()) for x, y in zip(a.trainable, b.trainable)) < 1e-4, f"after step {step}"
    # A second run in this process, another clipping norm (a number, no tensor): its compiled
    # step is its own, not the first run's.
    steps = []
    for compiled in (True, False):
        replicas, _, _, gradient_step = stepper(1e-6, compiled)
        gradient_step(mb.clone())
        steps.append(replicas.trainable)
    assert max(float((x - y).abs().max()) for x, y in zip(*steps)) < 1e-6
