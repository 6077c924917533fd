"""Bad input and interrupted writes: clear errors naming the value, never a panic, a hang, an
abort or a half-changed batch; a run folder is data, never code."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
import torch

from marl import _kernel
from marl.io import atomic_write_text, remove_stale_temps
from marl.policy import load_policy
from marl.run_folder import load_checkpoint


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
