"""Bad input and interrupted writes: clear errors naming the value, never a panic, a hang, an
abort or a half-changed batch; a run folder is data, never code."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
import torch

from marl import _kernel
from marl.io import atomic_write_text, remove_stale_temps
from marl.policy import load_policy
from marl.run_folder import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]


class _Payload:
    """Unpickling this runs a command (what a hostile best.pt would carry)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "best.pt"
    torch.save({"config": {"mode": "centralized"}, "actor": _Payload(marker)}, path)
    for load in (load_policy, load_checkpoint):
        with pytest.raises(ValueError, match="not a checkpoint this version reads safely"):
            load(path)
    assert not marker.exists(), "unpickling ran the payload"


def test_atomic_writes_follow_the_umask_and_stale_temps_are_removed(tmp_path):
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "config.json", "{}\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "config.json").stat().st_mode) == 0o644
    # What a kill -9 during a write leaves: a hidden temp file beside the real one.
    stale = tmp_path / ".last.pt.k2j3h4.tmp"
    stale.write_bytes(b"partial")
    assert remove_stale_temps(tmp_path) == [stale]
    assert not stale.exists() and (tmp_path / "config.json").exists()


@pytest.mark.parametrize("n", [65, 100_000, 2**62, 2**70])
def test_chains_longer_than_the_kernel_serves_are_refused_naming_the_bound(n):
    with pytest.raises(ValueError, match=rf"n_swimmers must be an integer in \[1, 64\], got {n}"):
        _kernel.TaskBatch(1, n)



def test_huge_batches_are_refused_with_the_memory_they_would_need():
    from marl.torchrl_env import SwimmerEnv

    with pytest.raises(ValueError, match="10000000000 systems.*GiB"):
        _kernel.TaskBatch(10**10, 2)
    with pytest.raises(ValueError, match="GiB"):
        SwimmerEnv(batch_size=10**8)


@pytest.mark.parametrize("kw", [{"arm_extended": 1e7}, {"radius": 1e-7}])
def test_arms_of_millions_of_radii_are_refused_not_a_hang(kw):
    with pytest.raises(ValueError, match="radii"):
        _kernel.TaskBatch(1, 2, 0, **kw)


def test_reset_gaps_below_two_radii_are_refused_at_construction():
    with pytest.raises(ValueError, match="reset_gap_low = 1.5"):
        _kernel.TaskBatch(1, 2, 0, d_lower=1.0, reset_gap_low=1.5)


@pytest.mark.parametrize("key", ["steps", "over", "rng_stream", "displacement"])
def test_set_state_of_the_wrong_length_is_a_value_error_and_changes_nothing(key):
    tb = _kernel.TaskBatch(4, 2, 0)
    good = tb.get_state()
    tb.step(np.ones((4, 2), np.int64))
    before = {k: v.copy() for k, v in tb.get_state().items()}
    bad = dict(good)
    bad[key] = good[key][:2]
    with pytest.raises(ValueError, match=key):
        tb.set_state(bad)
    after = tb.get_state()
    for k in before:
        np.testing.assert_array_equal(after[k], before[k])


def test_a_batch_step_with_one_contact_moves_no_system():
    gaps = np.array([[12.0], [5.5]])
    arms = np.array([[[True, True], [True, True]], [[True, False], [False, True]]])
    s = _kernel.Swimmers(gaps, arms)
    before = s.positions().copy()
    with pytest.raises(ValueError, match="system 1.*no system moved"):
        s.step(np.array([[1, 0], [2, 1]], np.int64))
    np.testing.assert_array_equal(s.positions(), before)


def test_pettingzoo_spaces_do_not_keep_envs_alive():
    import gc
    import weakref

    from marl.env import parallel_env

    env = parallel_env()
    assert env.observation_space("swimmer_0") is env.observation_space("swimmer_0")
    assert env.action_space("swimmer_1") is env.action_space("swimmer_1")
    ref = weakref.ref(env)
    del env
    gc.collect()
    assert ref() is None, "something still holds the env"


def test_lenient_inputs_are_refused():
    from tensordict import TensorDict

    from marl.env import JointActionEnv
    from marl.torchrl_env import SwimmerEnv

    j = JointActionEnv()
    j.reset(seed=0)
    with pytest.raises(ValueError, match="one integer joint action"):
        j.step(np.array([0, 7]))
    with pytest.raises(ValueError, match="seed must be an integer"):
        SwimmerEnv(seed="0")
    with pytest.raises(ValueError, match="joint_action must be True or False"):
        SwimmerEnv(joint_action="no")
    env = SwimmerEnv(batch_size=4, seed=1)
    env.reset()
    with pytest.raises(ValueError, match="no action at"):
        env.step(TensorDict({}, batch_size=[4]))
    with pytest.raises(ValueError, match=r"indices must be integers in \[0, 4\)"):
        env.reset_to(gaps=[20.0], indices=[4])


def test_reset_to_takes_a_bool_mask_as_a_mask():
    from marl.torchrl_env import SwimmerEnv

    env = SwimmerEnv(batch_size=4, seed=1)
    env.reset()
    before = env.gaps()[:, 0].copy()
    env.reset_to(gaps=[20.0], indices=np.array([True, False, False, True]))
    after = env.gaps()[:, 0]
    assert after[0] == after[3] == 20.0
    np.testing.assert_array_equal(after[1:3], before[1:3])


@pytest.mark.parametrize("args, needle", [(["--seed", "-1"], "--seed"), (["--threads", "0"], "--threads")])
def test_bad_training_arguments_print_the_error_first(tmp_path, capsys, args, needle):
    from marl.train_config import parse_args

    with pytest.raises(SystemExit) as e:
        parse_args(["--out", str(tmp_path / "x"), *args])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("python -m marl.train: error: ") and needle in err.splitlines()[0], err
    assert len(err.splitlines()) <= 2, "the error is not buried under the usage block"
    assert not (tmp_path / "x").exists()


# -- Physics settings at their edges: a ValueError or a valid step, never a panic, a hang or an abort.

SCALES = [1e-250, 1e-3, 1e250]


@pytest.mark.parametrize("scale", SCALES)
def test_a_geometry_equal_up_to_a_length_scale_swims_the_same_scaled(scale):
    """Every length x scale: the same motion scaled, the same observations and rewards per unit
    length (the step is computed in radius units, so it also builds no table of its own)."""
    from marl.env import parallel_env

    lengths = dict(radius=1.0, arm_extended=10.0, arm_contracted=6.0, d_lower=5.0, d_soft=6.0, d_upper=70.0,
                   reset_gap_low=6.0, reset_gap_high=30.0)
    runs = []
    for s in (1.0, scale):
        e = parallel_env(**{k: v * s for k, v in lengths.items()})
        obs, _ = e.reset(seed=0, options={"gaps": [20.0 * s], "extended": [[True, True]] * 2})
        trace = []
        for t in range(12):
            obs, rew, *_ = e.step({"swimmer_0": [1, 2][t % 2], "swimmer_1": [2, 1][t % 2]})
            trace.append((rew["swimmer_0"] / s, obs["swimmer_0"].copy()))
        runs.append(trace)
    for (r1, o1), (r2, o2) in zip(*runs):
        assert r2 == pytest.approx(r1, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(o2, o1, atol=1e-6)


@pytest.mark.parametrize("viscosity", [1e308, 5e-324, 2.424462017082182e307])
def test_extreme_viscosities_give_the_motion_of_any_other(viscosity):
    """The viscosity drops out of the kinematics (it scales the forces only): no panic, no
    NaN, the same steps as at viscosity 1, tabulated or integrated; a batch step either
    happens for every system or for none (before, a refused step left steps() at [1, 0])."""
    acts = np.array([[1, 2, 0], [2, 0, 1]], np.int64)
    for tabulate in (True, False):
        got = _kernel.TaskBatch(2, 3, 1, viscosity=viscosity, tabulate=tabulate)
        ref = _kernel.TaskBatch(2, 3, 1, tabulate=tabulate)
        a, b = got.step(acts), ref.step(acts)
        np.testing.assert_array_equal(got.steps(), [1, 1])
        np.testing.assert_allclose(a.displacement, b.displacement, rtol=1e-12, atol=1e-15)
        assert np.all(np.isfinite(got.displacement()))
    from marl.env import parallel_env

    e = parallel_env(viscosity=viscosity)
    e.reset(seed=0)
    _, rew, *_ = e.step({"swimmer_0": 1, "swimmer_1": 2})
    assert np.isfinite(rew["swimmer_0"])


@pytest.mark.parametrize("kw, needle", [
    ({"substeps": 65536}, "substeps = 65536 is out of range"),
    ({"r_soft": -1e39}, "r_soft = "),
    ({"r_terminate": 4e38}, "r_terminate = "),
    ({"radius": 1e-300, "arm_extended": 1e-299, "arm_contracted": 6e-300}, "radius = "),
    ({"d_upper": 2e7, "reset_gap_high": 30.0}, "d_upper = 20000000 is out of range"),
    ({"max_steps": 2**70}, "max_steps must be an integer"),
    ({"substeps": True}, "substeps must be an integer"),
    ({"radius": True}, "radius must be a number, got True"),
    ({"max_steps": True}, "max_steps must be an integer"),
    ({"sense_neighbour_arms": "yes"}, "sense_neighbour_arms must be True or False, got 'yes'"),
    ({"sense_neighbour_arms": None}, "sense_neighbour_arms must be True or False, got None"),
    ({"sense_neighbour_arms": 1.0}, "sense_neighbour_arms must be True or False, got 1.0"),
    ({"tabulate": 1}, "tabulate must be True or False, got 1"),
])
def test_settings_out_of_what_the_kernel_serves_are_value_errors_naming_them(kw, needle):
    from marl.env import parallel_env

    with pytest.raises(ValueError, match=None) as e:
        parallel_env(**kw)
    assert needle in str(e.value), e.value


@pytest.mark.parametrize("args, needle", [((2**70,), "batch must be an integer"), ((True,), "batch must be an integer"),
                                          ((1, 2**70), "n_swimmers must be an integer"), ((1, 2, -1), "seed must be an integer"),
                                          ((1, 2, 2**64), "seed must be an integer"), ((4, 2, [1, 2, 3]), "3 seeds for a batch of 4")])
def test_sizes_and_seeds_beyond_their_range_are_value_errors_not_overflow_errors(args, needle):
    with pytest.raises(ValueError, match=needle):
        _kernel.TaskBatch(*args)


def test_float32_views_refuse_rewards_they_cannot_hold():
    from marl.torchrl_env import SwimmerEnv

    with pytest.raises(ValueError, match="beyond float32"):
        SwimmerEnv(radius=1e40, arm_extended=1e41, arm_contracted=6e40, d_lower=5e40, d_soft=6e40, d_upper=7e41,
                   reset_gap_low=6e40, reset_gap_high=3e41)
    with pytest.raises(ValueError, match="smaller than float32 resolves"):
        SwimmerEnv(radius=1e-40, arm_extended=1e-39, arm_contracted=6e-40, d_lower=5e-40, d_soft=6e-40, d_upper=7e-39,
                   reset_gap_low=6e-40, reset_gap_high=3e-39)


def test_an_allocation_the_machine_cannot_give_is_an_error_not_an_abort(tmp_path):
    """Under a 2 GiB address-space limit, a batch that passes the size check but cannot be
    allocated is a ValueError (the process used to abort with exit 134)."""
    import subprocess
    import sys

    code = (
        "import resource; resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))\n"
        "from marl import _kernel\n"
        "try:\n    _kernel.TaskBatch(20000, 64)\nexcept ValueError as e:\n    print('refused:', e)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "refused: could not allocate" in r.stdout, (r.returncode, r.stdout, r.stderr[-2000:])


@pytest.mark.parametrize("key, value, needle", [
    ("displacement", np.nan, "displacement must be a finite number"),
    ("displacement", np.inf, "displacement must be a finite number"),
    ("steps", 2**64 - 1, "steps = 18446744073709551615 is out of range"),
    ("rear", 1e17, "rear position = "),
])
def test_set_state_refuses_states_a_task_cannot_reach_and_changes_nothing(key, value, needle):
    tb = _kernel.TaskBatch(3, 2, 0)
    tb.step(np.ones((3, 2), np.int64))
    good = tb.get_state()
    bad = {k: v.copy() for k, v in good.items()}
    if key == "rear":
        bad["rear"][1] += value
    else:
        bad[key][1] = value
    with pytest.raises(ValueError, match=needle):
        tb.set_state(bad)
    for k, v in tb.get_state().items():
        np.testing.assert_array_equal(v, good[k])


def test_reset_seeds_and_gaps_are_strict():
    from marl.env import JointActionEnv, parallel_env

    e = parallel_env()
    with pytest.raises(ValueError, match="gaps must be 1 numbers, got '20'"):
        e.reset(options={"gaps": "20"})
    with pytest.raises(ValueError, match="gaps must be 1 numbers"):
        e.reset(options={"gaps": [True]})
    j = JointActionEnv()
    s, _ = j.reset(seed=np.int64(7))  # as parallel_env takes it
    s2, _ = parallel_env().reset(seed=7)
    with pytest.raises(ValueError, match="seed must be an integer"):
        j.reset(seed=-1)


def test_fuzzed_settings_and_steps_give_a_value_error_or_a_valid_step():
    """Seeded and bounded in time: settings drawn from the edges (scales, viscosities, bounds,
    penalties, counts, wrong kinds) and random steps. Every outcome is a ValueError at
    construction or steps whose rewards and observations are finite and in range."""
    import time

    from marl.env import parallel_env

    rng = np.random.default_rng(12345)
    # (values the kernel serves, values it must refuse): a key takes a refused one 1 time in 8.
    edges = {
        "radius": ([1e-280, 1e-30, 0.01, 1.0, 3.7, 1e30, 1e280], [0.0, -1.0, np.nan, np.inf, True, "1", 1e-300]),
        "viscosity": ([5e-324, 1e-300, 1.0, 1e300, 1e308], [0.0, np.inf, -2.0]),
        "arm_ratio": ([2.5, 10.0, 100.0, 1000.0], [1001.0]),
        "contracted": ([0.2, 0.6, 0.9], [1.0, 1.1]),
        "substeps": ([1, 2, 256, 4096], [4097, 0, 2**70, True]),
        "max_steps": ([1, 3, 16384, 2**63], [0, 2**70]),
        "r_soft": ([-0.3, 0.0, 1e38, -3.4e38], [3.5e38, np.nan]),
        "n": ([1, 2, 3, 5, 17, 64], [65, 0]),
        "integrator": (["collocation", "rk4"], ["euler"]),
        "tabulate": ([True, False], [1, None]),
    }

    def pick(k):
        good, bad = edges[k]
        values = bad if rng.random() < 1 / 8 else good
        return values[rng.integers(len(values))]

    deadline, cases, valid = time.monotonic() + 25.0, 0, 0
    while time.monotonic() < deadline and cases < 400:
        cases += 1
        radius = pick("radius")
        scale = radius if isinstance(radius, float) and np.isfinite(radius) and radius > 0 else 1.0
        ratio, n = pick("arm_ratio"), pick("n")
        kw = dict(n_swimmers=n, radius=radius, viscosity=pick("viscosity"), arm_extended=ratio * scale,
                  arm_contracted=pick("contracted") * ratio * scale, substeps=pick("substeps"), max_steps=pick("max_steps"),
                  r_soft=pick("r_soft"), integrator=pick("integrator"), tabulate=pick("tabulate"),
                  d_lower=5 * scale * ratio / 10, d_soft=6 * scale * ratio / 10, d_upper=70 * scale * ratio / 10,
                  reset_gap_low=6 * scale * ratio / 10, reset_gap_high=30 * scale * ratio / 10)
        # Keep the test bounded: step tables (a second each) only for the default geometry, whose
        # table is shared by every scale and viscosity; no RK4 steps of long chains.
        if (ratio, kw["arm_contracted"] / (ratio * scale)) != (10.0, 0.6) and kw["tabulate"] is True:
            kw["tabulate"] = False
        if n > 8 and kw["integrator"] == "rk4":
            kw["integrator"] = "collocation"
        try:
            with __import__("warnings").catch_warnings():
                __import__("warnings").simplefilter("ignore", RuntimeWarning)
                e = parallel_env(**kw)
            e.reset(seed=int(rng.integers(2**32)))
        except ValueError:
            continue
        valid += 1
        for _ in range(int(rng.integers(1, 8))):
            if not e.agents:
                e.reset()
            obs, rew, term, trunc, infos = e.step({a: int(rng.integers(3)) for a in e.agents})
            assert all(np.isfinite(r) for r in rew.values()), kw
            assert all(np.all((o >= 0) & (o <= 1)) for o in obs.values()), kw
    assert cases >= 40 and valid >= 15, (cases, valid)


# -- Run folders: one writer, and everything read back checked as input.

TINY = ["--steps-per-update", "1024", "--n-envs", "16", "--minibatch-size", "256", "--epochs", "1",
        "--eval-every", "1024", "--eval-steps", "32", "--eval-episodes", "1", "--compile", "false"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A two-update run, trained once for the tests that damage copies of it."""
    from conftest import _run_main

    out = tmp_path_factory.mktemp("runs") / "run"
    _run_main("marl.train", "--total-steps", "2048", "--out", out, *TINY)
    return out


def _copy(run, tmp_path):
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(run, dst)
    return dst


@pytest.mark.slow
def test_a_second_writer_of_a_run_folder_is_refused_and_a_killed_one_leaves_no_stale_lock(tmp_path, run_main):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    args = [sys.executable, "-m", "marl.train", "--total-steps", "10000000", *TINY, "--out", str(out)]
    first = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not (out / "last.pt").exists() and time.time() < deadline and first.poll() is None:
            time.sleep(0.05)
        assert (out / "last.pt").exists(), "the first writer did not get going"
        r = run_main("marl.train", "--total-steps", "4096", *TINY, "--out", out, check=False)
        assert r.returncode == 2 and "already holds a run" in r.stderr
        # --resume of the live folder: refused by the lock, and nothing of it deleted.
        temps = list(out.glob(".*.tmp"))
        r = run_main("marl.train", "--resume", out, check=False)
        assert r.returncode == 2 and "is being written by another process (pid" in r.stderr, r.stderr
        assert all(t.exists() for t in temps)
        assert first.poll() is None, "the writer was disturbed"
    finally:
        first.send_signal(signal.SIGKILL)
        first.communicate(timeout=60)
    # kill -9 releases the lock with the process: the run resumes.
    r = run_main("marl.train", "--resume", out, "--total-steps", str(torch.load(out / "last.pt", weights_only=True)["frames"] + 1024))
    assert r.returncode == 0


def test_an_empty_or_truncated_checkpoint_is_one_clear_line(finished_run, tmp_path, run_main):
    run = _copy(finished_run, tmp_path)
    (run / "best.pt").write_bytes(b"")
    r = run_main("marl.evaluate", run, "--steps", "16", check=False)
    assert r.returncode == 2 and "is empty (0 bytes): not a checkpoint" in r.stderr and "Traceback" not in r.stderr
    data = (finished_run / "best.pt").read_bytes()
    (run / "best.pt").write_bytes(data[: len(data) // 2])
    r = run_main("marl.evaluate", run, "--steps", "16", check=False)
    assert r.returncode == 2 and "is truncated or not a checkpoint" in r.stderr and len(r.stderr.strip().splitlines()) <= 3


@pytest.mark.parametrize("edit, needle", [
    (lambda c: {**c, "colour": "red"}, "unknown setting(s) ['colour']"),
    (lambda c: [1, 2, 3], "must be a dict of settings, got list"),
    (lambda c: {**c, "hidden": "abc"}, "setting hidden = 'abc' is not a list of integers"),
    (lambda c: {**c, "learning_rate": "fast"}, "setting learning_rate = 'fast' is not a float"),
    (lambda c: {**c, "hidden": [10**7, 10**7]}, "--hidden must list 1 to 8 layer sizes in [1, 4096]"),
    (lambda c: {**c, "obs_frames": 3}, "trained with --obs-frames 3, a setting removed from the trainer after commit a6b0d81"),
    (lambda c: {**c, "threads": 10**6}, "--threads must be an integer in [1, 256]"),
    (lambda c: {**c, "n_envs": True}, "setting n_envs = True is not a int"),
])
def test_a_config_json_that_is_not_a_valid_config_is_refused_naming_what(finished_run, tmp_path, run_main, edit, needle):
    import json

    run = _copy(finished_run, tmp_path)
    (run / "config.json").write_text(json.dumps(edit(json.loads((run / "config.json").read_text()))))
    r = run_main("marl.train", "--resume", run, check=False)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    from marl.run_folder import read_config

    with pytest.raises(ValueError, match=None) as e:
        read_config(run)
    assert needle in str(e.value)


def test_an_edited_config_is_refused_on_resume_unless_accepted(finished_run, tmp_path, run_main):
    import json

    run = _copy(finished_run, tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "learning_rate": 0.5}))
    r = run_main("marl.train", "--resume", run, "--total-steps", "3072", check=False)
    assert r.returncode == 2 and "learning_rate: 0.0003 in last.pt, 0.5 in config.json" in r.stderr, r.stderr
    r = run_main("marl.train", "--resume", run, "--total-steps", "3072", "--accept-config-changes")
    assert torch.load(run / "last.pt", weights_only=True)["config"]["learning_rate"] == 0.5


def test_a_checkpoint_with_non_finite_weights_or_an_invalid_config_is_refused(finished_run, tmp_path):
    from marl.run_folder import save_checkpoint

    ck = load_checkpoint(finished_run / "best.pt")
    name = next(iter(ck["actor"]))
    save_checkpoint(tmp_path / "nan.pt", {**ck, "actor": {**ck["actor"], name: ck["actor"][name] * float("nan")}})
    with pytest.raises(ValueError, match=f"actor.{name} holds non-finite weights"):
        load_policy(tmp_path / "nan.pt")
    save_checkpoint(tmp_path / "cfg.pt", {**ck, "config": {**ck["config"], "hidden": [0]}})
    with pytest.raises(ValueError, match="holds an invalid config: --hidden"):
        load_policy(tmp_path / "cfg.pt")


def test_an_unwritable_run_folder_is_one_clear_line(tmp_path, run_main):
    (tmp_path / "file").write_text("not a folder")
    r = run_main("marl.train", "--total-steps", "1024", *TINY, "--out", tmp_path / "file" / "run", check=False)
    assert r.returncode == 2 and "cannot write into" in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("module", ["marl.evaluate", "marl.figures"])
def test_a_seed_outside_64_bits_is_an_argument_error(finished_run, tmp_path, run_main, module):
    extra = ["--out", str(tmp_path / "f")] if module == "marl.figures" else []
    for seed in ("-1", str(2**64)):
        r = run_main(module, finished_run, "--seed", seed, *extra, check=False)
        assert r.returncode == 2 and f"expected an integer in [0, 2**63), got '{seed}'" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_study_refuses_a_run_folder_whose_config_is_not_a_config(tmp_path, run_main):
    run = tmp_path / "study" / "runs" / "centralized-n2-s0"
    run.mkdir(parents=True)
    import dataclasses

    from marl.train_config import TrainConfig

    (run / "config.json").write_text(json.dumps({**dataclasses.asdict(TrainConfig()), "hidden": "abc"}))
    r = run_main("marl.study", "--modes", "centralized", "--seeds", "0", "--out", tmp_path / "study", check=False)
    assert r.returncode == 2 and "hidden = 'abc' is not a list of integers" in r.stderr and "Traceback" not in r.stderr, r.stderr


def _snapshot(folder: Path) -> dict:
    """Every file under `folder` with its bytes (links as their targets' names)."""
    return {str(p.relative_to(folder)): (os.readlink(p) if p.is_symlink() else p.read_bytes()) for p in sorted(folder.rglob("*"))
            if p.is_file() or p.is_symlink()}


def test_nothing_a_user_saved_is_written_through_a_link_or_over_a_trained_policy(finished_run, tmp_path, run_main):
    """A symbolic link in a lock's place is refused and its target left as it was (a dangling
    one created nowhere); a new run refuses a folder that holds a trained policy or another
    run's config.json (a committed start, a distilled student), and so does marl.distill,
    byte for byte; --seeds counts a range before it builds it; a policy's chain length must
    be an integer."""
    import shutil

    from marl.policy import load

    victim = tmp_path / "victim.txt"
    victim.write_text("the user's file\n")
    run = _copy(finished_run, tmp_path)
    (run / ".lock").unlink(missing_ok=True)
    (run / ".lock").symlink_to(victim)
    r = run_main("marl.train", "--resume", run, "--total-steps", "4096", check=False)
    assert r.returncode == 2 and f"{run / '.lock'} is a symbolic link" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert victim.read_text() == "the user's file\n"
    (run / ".lock").unlink()
    (run / ".lock").symlink_to(tmp_path / "nowhere")
    assert run_main("marl.train", "--resume", run, "--total-steps", "4096", check=False).returncode == 2
    assert not (tmp_path / "nowhere").exists()

    start = tmp_path / "start"
    shutil.copytree(ROOT / "experiments" / "starts" / "centralized-pair-s0", start)
    before = _snapshot(start)
    r = run_main("marl.train", "--total-steps", "1024", *TINY, "--out", start, check=False)
    assert r.returncode == 2 and "already holds a run (best.pt)" in r.stderr, r.stderr
    (start / "best.pt").unlink()  # a folder with another run's config.json only
    r = run_main("marl.train", "--mode", "ctde", "--total-steps", "1024", *TINY, "--out", start, check=False)
    assert r.returncode == 2 and "config.json of another run" in r.stderr, r.stderr
    r = run_main("marl.distill", ROOT / "experiments" / "starts" / "centralized-pair-s0", "--out", start, "--rounds", "1", check=False)
    assert r.returncode == 2 and "already holds a run (config.json)" in r.stderr, r.stderr
    assert _snapshot(start) == {k: v for k, v in before.items() if k != "best.pt"}
    r = run_main("marl.distill", ROOT / "experiments" / "starts" / "centralized-pair-s0", "--out", victim, "--rounds", "1", check=False)
    assert r.returncode == 2 and "is a file, not a folder" in r.stderr and "Traceback" not in r.stderr, r.stderr

    r = run_main("marl.train", "--seeds", "0-1000000000000", check=False)
    assert r.returncode == 2 and "--seeds must name 1 to 64 seeds, got 1000000000001" in r.stderr, r.stderr
    r = run_main("marl.study", "--modes", "ctde", "--seeds", "0-100000", "--out", tmp_path / "s", "--report", check=False)
    assert r.returncode == 2 and "--seeds must name 1 to 64 seeds, got 100001" in r.stderr and not (tmp_path / "s").exists(), r.stderr
    r = run_main("marl.evaluate", ROOT / "experiments" / "starts" / "centralized-pair-s0", "--sense-behind", "none", check=False)
    assert r.returncode == 2 and "reads the joint state" in r.stderr and "Traceback" not in r.stderr, r.stderr
    for bad in (2.0, 3.0, True):
        with pytest.raises(ValueError, match="n_swimmers must be an integer in \\[2, 64\\]"):
            load(finished_run, n_swimmers=bad)


def test_a_start_refused_after_taking_the_lock_leaves_no_folder_behind(tmp_path, run_main):
    """--init-actor naming nothing is refused once the folder's lock is taken: the folder the
    lock made is gone again (no stray .lock), and a folder that was there stays."""
    out = tmp_path / "new"
    r = run_main("marl.train", "--mode", "ctde", "--init-actor", tmp_path / "none", *TINY, "--out", out, check=False)
    assert r.returncode == 2 and "--init-actor" in r.stderr, r.stderr
    assert not out.exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    r = run_main("marl.train", "--mode", "ctde", "--init-actor", tmp_path / "none", *TINY, "--out", kept, check=False)
    assert r.returncode == 2 and kept.is_dir()


FILES = ("config.json", "last.pt", "best.pt", "eval.csv", "metrics.csv", "provenance.json")
DAMAGES = ("truncate", "wrong-json", "delete", "symlink", "foreign", "empty")


def _damage(run: Path, name: str, how: str, rng, victim: Path) -> None:
    """One damage to one file of a run folder."""
    import shutil

    path = run / name
    if how == "truncate" and path.is_file():
        data = path.read_bytes()
        path.write_bytes(data[: int(rng.integers(0, max(1, len(data))))])
    elif how == "wrong-json":
        path.write_text(json.dumps([None, {"mode": 3}, "x", 1.5, {"stretches": 7}][int(rng.integers(5))]))
    elif how == "delete":
        path.unlink(missing_ok=True)
    elif how == "symlink":
        path.unlink(missing_ok=True)
        path.symlink_to(victim)
    elif how == "foreign":  # another task's agent (a centralized pair) or its config
        src = ROOT / "experiments" / "starts" / "chain-curriculum-s0" / (name if name in ("config.json", "best.pt") else "config.json")
        path.unlink(missing_ok=True)
        shutil.copyfile(src, path)
    elif how == "empty":
        path.write_bytes(b"")


@pytest.mark.slow
def test_fuzzed_damage_to_a_run_folder_is_a_clear_error_or_a_correct_result(finished_run, tmp_path, run_main, capsys):
    """Random damage (truncation, wrong JSON types, a missing file, a link out of the folder, a
    foreign checkpoint or config, an empty file) to one or two files of a small run folder, then
    evaluate, resume or a policy load: each ends in a result or in a one-line error, never a
    traceback, and no byte outside the folder changes (a link's target included)."""
    import shutil

    rng = np.random.default_rng(58)
    victim = tmp_path / "victim.json"
    victim.write_text('{"the user": "file"}\n')
    outside = _snapshot(finished_run)
    counts = {"inputs": 0, "clean errors": 0, "results": 0}
    for trial in range(36):
        run = tmp_path / f"t{trial}"
        shutil.copytree(finished_run, run)
        damaged = []
        for _ in range(int(rng.integers(1, 3))):
            name, how = FILES[int(rng.integers(len(FILES)))], DAMAGES[int(rng.integers(len(DAMAGES)))]
            _damage(run, name, how, rng, victim)
            damaged.append(f"{how} {name}")
        action = ["evaluate", "resume", "policy"][trial % 3]
        counts["inputs"] += 1
        if action == "policy":
            from marl.policy import load

            try:
                load(run)
                counts["results"] += 1
            except (ValueError, FileNotFoundError) as e:
                assert "\n" not in str(e).strip() and "Traceback" not in str(e), (damaged, e)
                counts["clean errors"] += 1
        else:
            args = (["marl.evaluate", run, "--deterministic", "--steps", "32"] if action == "evaluate"
                    else ["marl.train", "--resume", run, "--total-steps", "3072"])
            r = run_main(*args, check=False)
            assert r.returncode in (0, 2), (damaged, action, r.returncode, r.stderr[-2000:])
            assert "Traceback" not in r.stderr, (damaged, action, r.stderr[-2000:])
            if r.returncode == 2:
                first = [line for line in r.stderr.splitlines() if "error" in line][0]
                assert str(run) in first or "--resume" in first or "checkpoint" in first, (damaged, action, r.stderr)
                counts["clean errors"] += 1
            else:
                counts["results"] += 1
        assert victim.read_text() == '{"the user": "file"}\n', (damaged, action)
        assert _snapshot(finished_run) == outside
    with capsys.disabled():
        print(f"\nrun-folder fuzz: {counts['inputs']} inputs, {counts['clean errors']} clean errors, {counts['results']} results, "
              "0 anything else")
    assert counts["clean errors"] + counts["results"] == counts["inputs"] and counts["clean errors"] > 0
