"""The Rust kernel against an independent implementation of the same physics in plain numpy
(experiments/numpy_swimmers.py: the Oseen mobility, the force-free tension solve, RK4 with
fixed substeps; nothing shared with the kernel)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from marl import _kernel

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from numpy_swimmers import NumpySwimmers  # noqa: E402

TOL = 1e-9  # displacement per step, radii: the kernel's accuracy target


@pytest.mark.parametrize("n", [2, 3])
def test_the_kernel_and_numpy_agree_over_random_action_sequences(n):
    """Same displacements and gaps to 1e-9 over random strokes, from far apart and from close
    (gaps down to 4 radii, where the kernel's integrators work hardest), for the tabulated
    pair and the integrated chain alike."""
    rng = np.random.default_rng(n)
    B = 12
    gaps = np.concatenate([rng.uniform(12, 30, (B // 2, n - 1)), rng.uniform(4, 8, (B // 2, n - 1))])
    ext = rng.random((B, n, 2)) < 0.5
    ref = NumpySwimmers(gaps, ext, substeps=256)
    kernels = [_kernel.Swimmers(gaps, ext)] + ([_kernel.Swimmers(gaps, ext, tabulate=False)] if n == 2 else [])
    worst = 0.0
    for _ in range(12):
        # Idle where a gap is small, so that no system is driven into contact.
        act = rng.integers(0, 3, (B, n))
        act[(ref.gaps() < 6.5).any(axis=1)] = 0
        d = ref.step(act)
        for k in kernels:
            dk = k.step(act)
            worst = max(worst, float(np.abs(dk - d).max()))
            np.testing.assert_allclose(dk, d, rtol=0, atol=TOL)
            np.testing.assert_allclose(k.gaps(), ref.gaps(), rtol=0, atol=10 * TOL)
    assert worst > 0, "two implementations agreeing to the last bit would mean they are one"
    assert np.any(np.abs(d) > 1e-3), "the strokes should move the swimmers"


def test_numpy_physics_reproduces_the_lone_swimmers_nG_stroke_symmetry():
    """A fact of the model, checked on the numpy side alone: the N-G stroke's steps 1 and 4
    move a lone swimmer equally, as do steps 2 and 3 (mirror / time-reversal symmetry), and
    the cycle moves it in +x."""
    sw = NumpySwimmers(np.zeros((1, 0)), np.ones((1, 1, 2), bool), substeps=128)
    d = [float(sw.step(np.array([[a]]))[0, 0]) for a in (1, 2, 1, 2)]
    assert d[0] == pytest.approx(d[3], abs=1e-12) and d[1] == pytest.approx(d[2], abs=1e-12)
    assert sum(d) > 0


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="gaps must have shape"):
        NumpySwimmers(np.zeros((2, 2)), np.ones((2, 2, 2), bool))
    sw = NumpySwimmers(np.full((1, 1), 20.0), np.ones((1, 2, 2), bool))
    with pytest.raises(ValueError, match="actions must be integers"):
        sw.step(np.array([[3, 0]]))


def test_the_numpy_task_env_passes_sb3s_checker_and_replays_the_kernels_task():
    """The plain numpy Gymnasium env passes Stable-Baselines3's `check_env` (as does the
    project's `JointActionEnv`), and from the paper's start with the same joint actions it
    gives the project's rewards and states."""
    from stable_baselines3.common.env_checker import check_env

    from marl.env import JointActionEnv
    from numpy_swimmers import NumpyJointEnv

    env, ours = NumpyJointEnv(substeps=64), JointActionEnv()
    check_env(env, warn=False)
    check_env(ours, warn=False)
    start = {"gaps": [20.0], "extended": [[True, True], [True, True]]}
    env = NumpyJointEnv(substeps=256)
    a, _ = env.reset(options=start)
    b, _ = ours.reset(seed=0, options=start)
    np.testing.assert_allclose(a, b, atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(12):
        j = int(rng.integers(0, 8))
        a, ra, ta, _, _ = env.step(j)
        b, rb, tb, _, _ = ours.step(j)
        np.testing.assert_allclose(a, b, atol=1e-6)
        assert ra == pytest.approx(rb, abs=TOL) and ta == tb
