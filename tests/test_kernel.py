"""The binding `marl._kernel`: shapes, dtypes, errors, determinism, batch = loop."""

import numpy as np
import pytest

from marl import _kernel


def random_starts(rng, b):
    gaps = rng.uniform(7.0, 40.0, (b, 1))
    ext = rng.integers(0, 2, (b, 2, 2)).astype(bool)
    return gaps, ext


def test_shapes_and_dtypes():
    rng = np.random.default_rng(0)
    gaps, ext = random_starts(rng, 5)
    sw = _kernel.Swimmers(gaps, ext)
    assert (sw.batch, sw.n_swimmers) == (5, 2)
    disp = sw.step(rng.integers(0, 3, (5, 2)))
    assert disp.shape == (5, 2) and disp.dtype == np.float64
    pos = sw.positions()
    assert pos.shape == (5, 2, 3, 3) and pos.dtype == np.float64
    assert np.all(pos[..., 1:] == 0.0), "the swimmers lie on the x axis"
    assert np.all(np.diff(pos[..., 0].reshape(5, -1), axis=1) > 0), "spheres ordered rear to front"
    np.testing.assert_allclose(sw.gaps()[:, 0], pos[:, 1, 0, 0] - pos[:, 0, 2, 0])
    assert sw.arms().dtype == np.bool_ and sw.arms().shape == (5, 2, 2)
    t = _kernel.TaskBatch(3, 4, seed=1)
    obs, state = t.observe()
    assert obs.shape == (3, 4, 4) and obs.dtype == np.float32
    assert state.shape == (3, 11) and state.dtype == np.float32
    res = t.step(np.zeros((3, 4), np.int64))
    assert res.reward.dtype == np.float64 and res.reward.shape == (3,)
    assert res.terminated.dtype == res.truncated.dtype == res.collided.dtype == np.bool_
    assert res.observation.shape == (3, 4, 4) and res.observation.dtype == np.float32
    assert res.state.shape == (3, 11) and res.displacement.shape == (3, 4)
    np.testing.assert_array_equal(res.observation, t.observe()[0])
    assert t.positions().shape == (3, 4, 3, 3)


def test_step_moves_by_the_reported_displacement():
    sw = _kernel.Swimmers(np.array([[12.0]]), np.ones((1, 2, 2), bool))
    before = sw.centroids()
    disp = sw.step(np.array([[1, 2]]))
    np.testing.assert_allclose(sw.centroids() - before, disp, atol=1e-12)
    assert np.all(np.abs(disp) > 1e-3)


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"radius": -1.0}, "-1"),
        ({"arm_extended": 0.0}, "arm_extended"),
        ({"arm_contracted": 10.0}, "arm_contracted (10)"),
        ({"arm_contracted": 12.0}, "12"),
        ({"arm_contracted": 1.5}, "1.5"),
        ({"mobility": "stokeslet"}, "stokeslet"),
        ({"substeps": 0}, "substeps"),
        ({"viscosity": float("nan")}, "NaN"),
    ],
)
def test_bad_parameters_raise_value_error_naming_the_value(kwargs, needle):
    with pytest.raises(ValueError, match=None) as e:
        _kernel.Swimmers(np.array([[10.0]]), np.ones((1, 2, 2), bool), **kwargs)
    assert needle in str(e.value)


def test_bad_inputs_raise_value_error():
    ext = np.ones((1, 2, 2), bool)
    with pytest.raises(ValueError, match="1.2"):
        _kernel.Swimmers(np.array([[1.2]]), ext)
    with pytest.raises(ValueError, match="NaN"):
        _kernel.Swimmers(np.array([[np.nan]]), ext)
    with pytest.raises(ValueError, match="shape"):
        _kernel.Swimmers(np.array([[10.0, 10.0]]), ext)
    sw = _kernel.Swimmers(np.array([[10.0]]), ext)
    with pytest.raises(ValueError, match="action 3 for swimmer 1"):
        sw.step(np.array([[0, 3]]))
    with pytest.raises(ValueError, match="-1"):
        sw.step(np.array([[-1, 0]]))
    with pytest.raises(ValueError, match="int64"):
        sw.step(np.array([[0.0, 1.0]]))
    with pytest.raises(ValueError, match=r"shape \(1, 2\)"):
        sw.step(np.array([[0, 1, 2]]))
    with pytest.raises(ValueError):
        sw.step([[0, 1]])
    assert sw.gaps()[0, 0] == 10.0, "nothing moved"
    with pytest.raises(ValueError, match="d_lower = 6.5 must be at most d_soft = 6"):
        _kernel.TaskBatch(1, d_lower=6.5, reset_gap_low=7.0)
    with pytest.raises(ValueError, match="batch"):
        _kernel.TaskBatch(0)
    with pytest.raises(ValueError, match="n_swimmers"):
        _kernel.TaskBatch(1, 0)


def test_contact_is_a_value_error_for_raw_swimmers():
    sw = _kernel.Swimmers(np.array([[5.5]]), np.array([[[True, False], [False, True]]]))
    with pytest.raises(ValueError, match="touched"):
        sw.step(np.array([[2, 1]]))


def test_stepping_a_finished_episode_is_an_error():
    t = _kernel.TaskBatch(1, 2, seed=0)
    t.reset_one(0, gaps=[5.2], extended=[[True, False], [True, True]])
    assert t.step(np.array([[2, 0]])).terminated[0]
    with pytest.raises(RuntimeError, match="reset"):
        t.step(np.array([[0, 0]]))
    t.reset()
    t.step(np.array([[0, 0]]))


def test_task_batches_are_deterministic_and_seeds_matter():
    def run(seed):
        t = _kernel.TaskBatch(8, 2, seed=seed)
        rng = np.random.default_rng(1)
        out = []
        for _ in range(300):
            res = t.step(rng.integers(0, 3, (8, 2)))
            out.append(res.reward)
            t.reset(res.terminated | res.truncated)
        return np.array(out), t.gaps()

    a, b, c = run(5), run(5), run(6)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_batch_equals_a_loop_over_single_systems():
    rng = np.random.default_rng(3)
    b = 96  # large enough to be spread over the pool
    gaps, ext = random_starts(rng, b)
    batch = _kernel.Swimmers(gaps, ext)
    singles = [_kernel.Swimmers(gaps[i : i + 1], ext[i : i + 1]) for i in range(b)]
    for _ in range(30):
        acts = rng.integers(0, 3, (b, 2))
        disp = batch.step(acts)
        for i, s in enumerate(singles):
            np.testing.assert_array_equal(s.step(acts[i : i + 1])[0], disp[i])
    np.testing.assert_array_equal(batch.positions(), np.concatenate([s.positions() for s in singles]))
    # System 0 of a task batch replays a batch of one with the same seed.
    big, one = _kernel.TaskBatch(64, 2, seed=9), _kernel.TaskBatch(1, 2, seed=9)
    np.testing.assert_array_equal(big.observe()[1][:1], one.observe()[1])


def test_rpy_and_direct_integration_options():
    start = (np.array([[7.0]]), np.array([[[True, False], [True, True]]]))
    act = np.array([[2, 1]])
    oseen = _kernel.Swimmers(*start).step(act)
    direct = _kernel.Swimmers(*start, tabulate=False).step(act)
    rpy = _kernel.Swimmers(*start, mobility="rpy").step(act)
    np.testing.assert_allclose(direct, oseen, atol=1e-9)
    assert np.max(np.abs(rpy - oseen)) > 1e-4, "RPY differs from Oseen at a gap of 7"
    three = _kernel.Swimmers(np.array([[8.0, 9.0]]), np.ones((1, 3, 2), bool), substeps=32)
    assert three.step(np.array([[1, 0, 2]])).shape == (1, 3)


def test_python_config_and_kernel_defaults_agree():
    import dataclasses

    from marl.config import SwimmerConfig

    kernel = _kernel.defaults()
    python = SwimmerConfig().kernel_kwargs()
    assert python == kernel and list(python) == list(kernel), "the config's fields are the core's settings, in its order"
    assert [f.name for f in dataclasses.fields(SwimmerConfig)] == ["n_swimmers", *kernel]
    assert [_kernel.state_dim(n) for n in (1, 2, 3)] == [2, 5, 8]


def test_unknown_or_mistyped_kernel_settings_name_themselves():
    with pytest.raises(ValueError, match='unknown setting "radiu"'):
        _kernel.TaskBatch(1, 2, radiu=1.0)
    with pytest.raises(ValueError, match='unknown setting "d_lower"'):
        _kernel.Swimmers(np.array([[10.0]]), np.ones((1, 2, 2), bool), d_lower=5.0)
    with pytest.raises(ValueError, match="radius must be a number, got 'abc'"):
        _kernel.TaskBatch(1, 2, radius="abc")


def test_the_type_stub_names_what_the_binding_has():
    import ast
    from pathlib import Path

    stub = ast.parse((Path(_kernel.__file__).parent / "_kernel.pyi").read_text())
    for node in stub.body:
        if isinstance(node, ast.ClassDef):
            cls = getattr(_kernel, node.name)
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name != "__init__":
                    assert hasattr(cls, item.name), f"{node.name}.{item.name}"
                elif isinstance(item, ast.AnnAssign):
                    assert hasattr(cls, item.target.id), f"{node.name}.{item.target.id}"
        elif isinstance(node, ast.FunctionDef):
            assert callable(getattr(_kernel, node.name)), node.name
        elif isinstance(node, ast.AnnAssign):
            assert hasattr(_kernel, node.target.id), node.target.id
