"""Gait analysis: the lag convention and the stage detection, on prescribed strokes."""

import itertools

import numpy as np
import pytest

from marl import _kernel
from marl.evaluate import detect_stages
from marl.strokes import lag_between, ng_action, ng_arms, single_swimmer_speed


def run(actions_of, steps, gap=12.0, arms=None):
    sw = _kernel.Swimmers(np.array([[gap]]), np.array([arms or [ng_arms(0), ng_arms(0)]]))
    gaps, states = [sw.gaps()[0, 0]], [sw.arms()[0]]
    for t in range(steps):
        sw.step(np.array([actions_of(t)], np.int64))
        gaps.append(sw.gaps()[0, 0])
        states.append(sw.arms()[0])
    return np.array(gaps), np.array(states)


@pytest.mark.parametrize("lag", [0, 1, 2, 3])
def test_lag_of_prescribed_strokes_is_recovered(lag):
    gaps, arms = run(lambda t: [ng_action(t), ng_action(t, lag)], 40, arms=[ng_arms(0), ng_arms(lag)])
    assert lag_between(arms[:, 0], arms[:, 1]) == lag
    stages = detect_stages(arms, gaps[:, None])
    assert stages["switch_step"] == 0 and stages["gait_period"] == 4


def test_non_stroke_motion_has_no_lag():
    gaps, arms = run(lambda t: [ng_action(t), 1], 20)  # the front swimmer flaps one arm
    assert lag_between(arms[:, 0], arms[:, 1]) is None


def test_approach_then_synchronization_is_detected_at_the_switch():
    # The back swimmer swims alone for 120 steps, then both stroke with the front one step ahead.
    switch = 120
    act = lambda t: [ng_action(t), 0] if t < switch else [ng_action(t), ng_action(t, 3)]
    # At the switch the front swimmer must hold the arms of phase 1: start it there.
    gaps, arms = run(act, 400, gap=14.0, arms=[ng_arms(0), ng_arms(3 - switch)])
    assert gaps[switch] < gaps[0] - 4, "the back swimmer caught up"
    stages = detect_stages(arms, gaps[:, None])
    assert stages["gait_period"] == 4
    assert switch - 4 <= stages["switch_step"] <= switch
    assert [s["name"] for s in stages["stages"]] == ["approach", "synchronization"]


def test_single_swimmer_speed_matches_the_stroke():
    v = single_swimmer_speed()
    assert 0.04 < v < 0.05
    assert single_swimmer_speed(arm_contracted=8.0) < v, "a smaller stroke swims slower"


@pytest.mark.parametrize("n", [3, 4])
def test_the_fastest_chains_mix_only_lags_0_and_3(n):
    """Why `best_prescribed` searches lags 0 and 3 only past five swimmers: among every lag in
    0..3, the fastest chain of 3 and of 4 uses only those two (40 steps: the gap pattern
    repeats every cycle)."""
    from marl.strokes import prescribed_chains

    every = prescribed_chains(n, steps=40)[1]
    subset = prescribed_chains(n, steps=40, lag_set=(0, 3))[1]
    assert set(every[0]) <= {0, 3}
    assert subset[0] == every[0] and subset[2] == pytest.approx(every[2], rel=1e-12)


@pytest.mark.parametrize("n", [1, 9, True, 3.0])
def test_best_prescribed_refuses_other_lengths(n):
    from marl.strokes import best_prescribed

    with pytest.raises(ValueError, match=f"got {n!r}"):
        best_prescribed(n)


def test_the_papers_reward_pays_a_reciprocal_stroke_that_dips_into_the_soft_band():
    """Eq. 4 pays r_soft in the band d_lower < d < d_soft *instead of* the displacement. So a
    reciprocal 2-cycle (every swimmer toggles one arm, then back) that closes a gap into the
    band on one half and opens it on the other earns: by the scallop theorem it comes back to
    where it started (no net displacement, the same gaps and arms: it repeats forever), yet
    the team is paid -0.3 for the half that goes backwards and the whole displacement of the
    half that goes forwards. In a chain of three from gap 1 = 6.005 (only the rear swimmer's
    rear arm extended; the swimmers toggle arms 1, 2, 2) that is more per step than the best
    prescribed chain swims for (3 x 1.244 lone swimmers); without the band (d_soft = d_lower,
    `marl.train --d-soft 5`) it earns nothing."""
    from marl.config import SwimmerConfig
    from marl.joint import config_arms
    from marl.strokes import best_prescribed

    v1 = single_swimmer_speed()
    _, chain = best_prescribed(3)
    earned = {}
    for d_soft in (6.0, 5.0):
        tb = SwimmerConfig(n_swimmers=3, d_soft=d_soft).task_batch(1, 0)
        tb.reset_one(0, gaps=[6.005, 20.0], extended=config_arms(1, 3))
        arms0 = tb.get_state()["extended"].copy()
        out = [tb.step(np.array([[1, 2, 2]])) for _ in range(2)]
        assert not any(o.terminated[0] for o in out)
        np.testing.assert_allclose(tb.gaps()[0], [6.005, 20.0], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(tb.get_state()["extended"], arms0)
        assert abs(sum(o.displacement[0].sum() for o in out)) < 1e-9  # the scallop theorem
        earned[d_soft] = sum(float(o.reward[0]) for o in out) / 2
    assert earned[6.0] > 3 * chain * v1 > 0.15, (earned, chain)  # 0.182 per step against 0.161
    assert abs(earned[5.0]) < 1e-9


def test_a_pair_on_one_stroke_holds_its_gaps_for_ever_and_a_chain_of_three_does_not():
    """`hold_chain`: the pair's gap pattern repeats every cycle (the same stroke, the same
    gaps), so from its 400-step start it lasts any number of steps at the 400-step ratio;
    the fastest chain of three (lags 0, 3) drifts until a gap reaches d_lower, and the step
    it stops at is the first at which `run_chain`'s smallest gap is at or below d_lower."""
    from marl.strokes import hold_chain, run_chain, single_swimmer_speed, start_gap_for_min

    g0 = start_gap_for_min(3, 6.0, 400)
    travelled, _ = run_chain((3,), g0, 400)
    pair = hold_chain((3,), g0, 4000)
    assert pair["ended"] is None and pair["steps"] == 4000 and pair["gap_min"] == pytest.approx(6.0, abs=1e-6)
    assert pair["ratio"] == pytest.approx(travelled[-1] / 400 / single_swimmer_speed(), rel=1e-9)

    g0 = start_gap_for_min((0, 3), 6.0, 400)
    chain = hold_chain((0, 3), g0, 4000, d_upper=1e3)
    travelled, smallest = run_chain((0, 3), g0, chain["steps"])
    first = int(np.flatnonzero(smallest <= 5.0)[0])  # smallest[t]: after step t
    assert chain["ended"] == "contact" and 400 < chain["steps"] == first < 4000
    assert chain["gap_min"] == pytest.approx(smallest.min()) and chain["gap_min"] <= 5.0
    assert chain["ratio"] == pytest.approx(travelled[-1] / chain["steps"] / single_swimmer_speed(), rel=1e-12)
    # The same chain with the task's d_upper: it ends no later, and where a gap is lost, above it.
    task = hold_chain((0, 3), g0, 4000)
    assert task["steps"] <= chain["steps"] and (task["ended"] == "contact" or task["gap_max"] >= 70.0)


@pytest.mark.parametrize("bad, match", [(dict(gap0=4.0), "gap0 4.0"), (dict(gap0=80.0), "gap0 80.0"),
                                        (dict(d_lower=1.5), "d_lower 1.5"), (dict(steps=0), "got 0")])
def test_hold_chain_refuses_starts_outside_its_bounds(bad, match):
    from marl.strokes import hold_chain

    kw = dict(lags=(3,), gap0=10.0, steps=100) | bad
    with pytest.raises(ValueError, match=match):
        hold_chain(**kw)


def test_the_prescribed_chain_that_goes_furthest_from_the_papers_start():
    """`best_prescribed_held`: of every chain of the lag set, run from every gap 20 within the
    task's bounds, the one that covers the most distance (ratio x steps lasted). From gap 20 a
    prescribed pair cannot close up, so it gains less than at its 400-step start (1.300 at lag
    3, smallest gap 6); far apart a chain swims at a lone swimmer's speed; a chain started near
    contact that ends early is beaten by one that lasts further."""
    from marl.strokes import best_prescribed, best_prescribed_held, hold_chain

    pair = best_prescribed_held(2, 20.0, 400)
    runs = {lag: hold_chain((lag,), 20.0, 400) for lag in range(4)}
    assert pair["chains"] == 4 and pair["ratio"] * pair["steps"] == max(h["ratio"] * h["steps"] for h in runs.values())
    assert 1.0 < pair["ratio"] < best_prescribed(2)[1] - 0.1
    assert best_prescribed_held(3, 60.0, 400)["ratio"] == pytest.approx(1.0, abs=0.01)
    near = best_prescribed_held(3, 8.0, 400)
    every = [hold_chain(lags, 8.0, 400) for lags in itertools.product(range(4), repeat=2)]
    fastest = max(every, key=lambda h: h["ratio"])
    assert near["chains"] == 16 and fastest["ended"] == "contact"  # from gap 8 the fastest chain collides within 400 steps
    assert near["ended"] is None and near["ratio"] < fastest["ratio"]
    assert near["ratio"] * near["steps"] == max(h["ratio"] * h["steps"] for h in every)
    with pytest.raises(ValueError, match="got 9"):
        best_prescribed_held(9)


def test_each_swimmers_ratio_of_a_prescribed_chain():
    """`swimmer_ratios`: their mean is the chain's ratio (`run_chain`'s mean centroid); the pair
    on one stroke holds its gap, so both swimmers go equally far and the gap ends as it began;
    the fastest chain of three does not hold its gaps, so its swimmers go different distances,
    and what the rear one gains on the middle one is what gap 1 closed."""
    from marl.strokes import run_chain, single_swimmer_speed, start_gap_for_min, swimmer_ratios

    g0 = start_gap_for_min(3, 6.0, 400)
    own, gaps = swimmer_ratios((3,), g0, 400)
    assert own[0] == pytest.approx(own[1], abs=1e-9) and gaps[0] == pytest.approx(g0, abs=1e-6)
    g0 = start_gap_for_min((0, 3), 6.0, 400)
    own, gaps = swimmer_ratios((0, 3), g0, 400)
    travelled, _ = run_chain((0, 3), g0, 400)
    assert own.mean() == pytest.approx(travelled[-1] / 400 / single_swimmer_speed(), rel=1e-9)
    assert own.max() - own.min() > 0.1
    # After a whole number of strokes the arms are as at the start, so the spacing of two
    # neighbours' centroids changes by their gap's change: gap 1 opens by what the swimmer
    # ahead of the rear one gains on it (here the rear one falls back: 7.22 -> 11.53).
    assert (own[1] - own[0]) * 400 * single_swimmer_speed() == pytest.approx(gaps[0] - g0, abs=1e-6)
    assert gaps[0] > g0 + 4

    for bad in (0, -4, 4.0, True):
        with pytest.raises(ValueError, match="steps must be a positive integer"):
            swimmer_ratios((3,), g0, bad)
