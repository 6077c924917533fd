"""experiments/numpy_plane.py, the independent reference for swimmers in a plane, against facts:
the line it must reduce to, a lone swimmer's speed at any heading, the small-stroke limit of
Golestanian and Ajdari (PRE 77, 036308, 2008), the scallop theorem, the plane's symmetries, and
force and torque balance with a dissipation that is never negative."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

from numpy_plane import Contact, NumpyPlane  # noqa: E402
from numpy_swimmers import NumpySwimmers  # noqa: E402

NG = (1, 2, 1, 2)  # the N-G stroke from both arms extended


def _rotation(alpha: float) -> np.ndarray:
    return np.array([[np.cos(alpha), -np.sin(alpha)], [np.sin(alpha), np.cos(alpha)]])


def test_swimmers_on_the_x_axis_move_as_the_line_does():
    """Every swimmer on the x axis and aligned: the plane's centroid displacements are the line's
    (experiments/numpy_swimmers.py, tensions on a colinear Oseen mobility: another formulation)
    to 1e-10 over random strokes, for N = 2, 3, 4, with no sideways drift and no turn."""
    rng = np.random.default_rng(0)
    for n in (2, 3, 4):
        gaps, ext = rng.uniform(8, 20, (2, n - 1)), rng.random((2, n, 2)) < 0.5
        line = NumpySwimmers(gaps, ext, substeps=48)
        c = np.zeros((2, n, 2))
        c[..., 0] = line.x1 + np.where(ext, 10.0, 6.0)[..., 0]
        plane = NumpyPlane(c, np.zeros((2, n)), ext, substeps=48)
        for _ in range(5):
            a = rng.integers(0, 3, (2, n))
            d_line, d_plane = line.step(a), plane.step(a)
            np.testing.assert_allclose(d_plane[..., 0], d_line, rtol=0, atol=1e-10)
            assert np.abs(d_plane[..., 1]).max() == 0.0 and np.abs(plane.theta).max() == 0.0


def test_rpy_reduces_to_oseen_at_large_distances_and_stays_positive_definite_near_contact():
    """The RPY pair tensor differs from Oseen's by O(a^2 / r^2): at r = 1000 radii the two agree
    to 1e-6 relative; near contact (r = 2.05) RPY's mobility matrix is positive definite."""
    x_far = np.array([[[0.0, 0.0], [600.0, 800.0]]])
    sw_o = NumpyPlane(np.zeros((1, 1, 2)), np.zeros((1, 1)), np.ones((1, 1, 2), bool))
    sw_r = NumpyPlane(np.zeros((1, 1, 2)), np.zeros((1, 1)), np.ones((1, 1, 2), bool), mobility="rpy")
    Mo, Mr = sw_o.mobility_matrix(x_far), sw_r.mobility_matrix(x_far)
    assert np.abs(Mo - Mr).max() < 1e-6 * np.abs(Mo[0, :2, 2:]).max()
    near = np.array([[[0.0, 0.0], [2.05, 0.0], [1.0, 1.8]]])
    assert np.linalg.eigvalsh(sw_r.mobility_matrix(near)[0]).min() > 0


@pytest.mark.parametrize("heading", [0.0, 0.7, 2.5, -1.9])
def test_a_lone_swimmer_swims_the_lone_speed_along_its_heading_and_never_turns(heading):
    """A lone swimmer on the N-G stroke at any heading and place moves along its axis at the
    lone speed (the Rust kernel's, `marl.strokes.single_swimmer_speed`, to 1e-9) and keeps its
    heading to round-off: no sideways drift, no turn."""
    from marl.strokes import single_swimmer_speed

    sw = NumpyPlane(np.array([[[3.0, -2.0]]]), np.array([[heading]]), np.ones((1, 1, 2), bool), substeps=64)
    total = np.zeros(2)
    for a in NG * 2:
        total += sw.step(np.array([[a]]))[0, 0]
    e = np.array([np.cos(heading), np.sin(heading)])
    assert total @ e / 8 == pytest.approx(single_swimmer_speed(), rel=1e-9, abs=0)
    assert abs(total @ np.array([-e[1], e[0]])) < 1e-12 and abs(sw.theta[0, 0] - heading) < 1e-12


@pytest.mark.parametrize("phi", [np.pi / 2, np.pi / 3, -2.0])
def test_a_small_sinusoidal_stroke_swims_at_golestanian_and_ajdaris_speed(phi):
    """Arms L_k(t) = L + u cos(omega t + phi_k) at a / L = 0.01 and u / L = 0.01: the speed over a
    cycle is (a/6)(1/L1^2 + 1/L2^2 - 1/(L1+L2)^2) u1 u2 omega sin(phi_1 - phi_2) to 1 %."""
    L0, u, T = 100.0, 1.0, 40.0
    w = 2 * np.pi / T

    def stroke(t):
        return (np.array([[[L0 + u * np.cos(w * t), L0 + u * np.cos(w * t + phi)]]]),
                np.array([[[-u * w * np.sin(w * t), -u * w * np.sin(w * t + phi)]]]))

    sw = NumpyPlane(np.zeros((1, 1, 2)), np.zeros((1, 1)), np.ones((1, 1, 2), bool))
    sw.advance(stroke, 0.0, T, substeps=400)
    speed = sw.c[0, 0, 0] / T  # the middle sphere is where it started in the cycle's shape
    expected = (1.0 / 6) * (2 / L0**2 - 1 / (2 * L0) ** 2) * u * u * w * np.sin(0.0 - phi)
    assert speed == pytest.approx(expected, rel=0.01)
    assert abs(sw.c[0, 0, 1]) < 1e-15 and abs(sw.theta[0, 0]) < 1e-15


def test_a_reciprocal_stroke_neither_moves_nor_turns_a_swimmer_over_its_cycle():
    """The scallop theorem, off the axis: both arms in phase (a reciprocal stroke, sinusoidal or
    one arm toggled back and forth) bring every swimmer back where it was, heading included, over
    a cycle, also beside other swimmers stroking the same way (to 1e-9)."""
    c = np.array([[[0.0, 0.0], [25.0, 9.0], [-7.0, 30.0]]])
    th = np.array([[0.3, -1.1, 2.0]])
    sw = NumpyPlane(c, th, np.ones((1, 3, 2), bool), substeps=48)
    for a in (1, 1, 1, 1):  # arm 1 of every swimmer out, in, out, in
        sw.step(np.full((1, 3), a))
    np.testing.assert_allclose(sw.c, c, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sw.theta, th, rtol=0, atol=1e-9)
    T, w = 8.0, 2 * np.pi / 8.0
    lone = NumpyPlane(c[:, :1], th[:, :1], np.ones((1, 1, 2), bool))
    lone.advance(lambda t: (np.full((1, 1, 2), 8.0 + np.cos(w * t)), np.full((1, 1, 2), -w * np.sin(w * t))), 0.0, T, substeps=200)
    np.testing.assert_allclose(lone.c, c[:, :1], rtol=0, atol=1e-9)


def test_the_plane_is_invariant_under_a_rotation_and_a_translation_and_mirrors_in_y():
    """Three swimmers placed anywhere: a rotation and translation of the whole plane rotates
    their displacements and keeps their turns; the mirror y -> -y mirrors the displacements and
    reverses the turns. Side by side and in phase, two swimmers drift sideways and turn by equal
    and opposite amounts."""
    rng = np.random.default_rng(3)
    c = np.array([[[0.0, 0.0], [22.0, 6.0], [-5.0, 26.0]]])
    th = np.array([[0.2, -0.9, 1.7]])
    ext = rng.random((1, 3, 2)) < 0.5
    actions = [rng.integers(0, 3, (1, 3)) for _ in range(4)]
    Q, shift = _rotation(1.234), np.array([40.0, -17.0])

    def run(c, th, ext):
        sw = NumpyPlane(c, th, ext, substeps=32)
        d = sum(sw.step(a) for a in actions)
        return d, sw.theta - th

    d0, turn0 = run(c, th, ext)
    d1, turn1 = run(c @ Q.T + shift, th + 1.234, ext)
    np.testing.assert_allclose(d1, d0 @ Q.T, rtol=0, atol=1e-10)
    np.testing.assert_allclose(turn1, turn0, rtol=0, atol=1e-12)
    mirror = np.array([1.0, -1.0])
    d2, turn2 = run(c * mirror, -th, ext)
    np.testing.assert_allclose(d2, d0 * mirror, rtol=0, atol=1e-10)
    np.testing.assert_allclose(turn2, -turn0, rtol=0, atol=1e-12)
    pair = NumpyPlane(np.array([[[0.0, -6.0], [0.0, 6.0]]]), np.zeros((1, 2)), np.ones((1, 2, 2), bool), substeps=32)
    d = sum(pair.step(np.array([[a, a]])) for a in NG)
    assert abs(d[0, 0, 1] + d[0, 1, 1]) < 1e-12 and abs(d[0, 0, 1]) > 1e-6, d
    assert abs(pair.theta[0, 0] + pair.theta[0, 1]) < 1e-12 and abs(pair.theta[0, 0]) > 1e-7, pair.theta


def test_every_swimmer_is_force_and_torque_free_and_the_flow_dissipates():
    """At random placements, headings, arm lengths and rates: each swimmer's forces sum to zero
    and their torques about its middle sphere too (to round-off), and the power the spheres put
    into the fluid, F . u, is positive."""
    rng = np.random.default_rng(5)
    sw = NumpyPlane(np.array([[[0.0, 0.0], [30.0, 5.0], [4.0, 28.0]]]), np.array([[0.1, 2.0, -1.2]]), np.ones((1, 3, 2), bool))
    for _ in range(5):
        L, rates = rng.uniform(6, 10, (1, 3, 2)), rng.uniform(-4, 4, (1, 3, 2))
        V, W, F = sw.velocities(sw.c, sw.theta, L, rates)
        x = sw.spheres(sw.c, sw.theta, L)
        lever = x - sw.c[:, :, None]
        scale = np.abs(F).max()
        assert np.abs(F.sum(-2)).max() < 1e-12 * scale
        assert np.abs((lever[..., 0] * F[..., 1] - lever[..., 1] * F[..., 0]).sum(-1)).max() < 1e-10 * scale
        u = (sw.mobility_matrix(x.reshape(1, 9, 2))[0] @ F.reshape(18)).reshape(3, 3, 2)
        assert float((F[0] * u).sum()) > 0


def test_the_integrator_is_fourth_order_under_step_halving():
    """RK4 over a step of two swimmers off the axis: halving the substeps cuts the error against
    a fine reference by about 16."""
    c, th, ext = np.array([[[0.0, 0.0], [18.0, 7.0]]]), np.array([[0.2, 0.8]]), np.ones((1, 2, 2), bool)

    def final(n):
        sw = NumpyPlane(c, th, ext, substeps=n)
        sw.step(np.array([[1, 2]]))
        return np.concatenate([sw.c.reshape(-1), sw.theta.reshape(-1)])

    ref = final(256)
    e4, e8 = np.abs(final(4) - ref).max(), np.abs(final(8) - ref).max()
    assert 10 < e4 / e8 < 22, (e4, e8)


def test_contact_is_refused_and_nothing_moves():
    """A step that brings two swimmers' spheres within 2 radii is refused: `Contact`, every
    swimmer where it was; a start in contact is a ValueError."""
    sw = NumpyPlane(np.array([[[0.0, 0.0], [17.0, 0.0]]]), np.zeros((1, 2)), np.array([[[False, False], [False, False]]]), substeps=16)
    before = sw.c.copy()
    with pytest.raises(Contact):
        sw.step(np.array([[2, 1]]))  # front arm of the rear swimmer and rear arm of the front one extend into each other
    np.testing.assert_array_equal(sw.c, before)
    with pytest.raises(ValueError, match="within 2 radii"):
        NumpyPlane(np.array([[[0.0, 0.0], [0.0, 1.5]]]), np.zeros((1, 2)), np.ones((1, 2, 2), bool))


def _side_by_side(d: float, lag: int, cycles: int = 3) -> tuple:
    """Two swimmers side by side (heading +x, at y = 0 and y = d) on the N-G stroke, the upper
    one `lag` steps behind (idle until it starts): (the centroids' displacements (2, 2), the
    turns (2,)) over `cycles` cycles of the lower one."""
    sw = NumpyPlane(np.array([[[0.0, 0.0], [0.0, d]]]), np.zeros((1, 2)), np.ones((1, 2, 2), bool), substeps=32)
    c0 = sw.centroids()
    for t in range(4 * cycles):
        sw.step(np.array([[NG[t % 4], NG[(t - lag) % 4] if t >= lag else 0]]))
    return (sw.centroids() - c0)[0], sw.theta[0]


def test_side_by_side_in_phase_two_swimmers_turn_towards_each_other_and_the_spin_decays_as_d_to_the_fourth():
    """The far field of two swimmers side by side (Pooley, Alexander and Yeomans, PRL 99, 228103,
    2007): in phase they drift and turn towards each other by equal and opposite amounts, in
    antiphase they turn away; the in-phase turn per cycle falls as d^-4 (from d = 80 to 160 by
    16, to 20 %)."""
    (d_low, d_high), turn = _side_by_side(40.0, 0)
    assert d_low[1] > 0 > d_high[1] and turn[0] > 0 > turn[1], (d_low, d_high, turn)
    assert turn[0] == pytest.approx(-turn[1], rel=1e-9)
    _, anti = _side_by_side(40.0, 2)
    assert anti[0] < 0 < anti[1], anti  # the lower one turns down, away from the upper
    ratio = _side_by_side(80.0, 0)[1][0] / _side_by_side(160.0, 0)[1][0]
    assert 16 / 1.2 < ratio < 16 * 1.2, ratio
