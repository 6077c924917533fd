"""Potential-based shaping telescopes: over an episode the discounted sum of F is
gamma^T Phi(s_T) - Phi(s_0), with Phi = 0 at a terminal state, so it cannot change which
policy is optimal; and the task's own reward is untouched underneath."""

import pytest
import torch
from torchrl.envs import TransformedEnv

from marl.shaping import IdleCost, OwnCredit, PotentialShaping, TrainingBound
from marl.torchrl_env import SwimmerEnv

START = dict(gaps=[9.0], extended=[[True, True], [True, True]])


def test_shaping_telescopes_over_an_episode():
    gamma, coef = 0.99, 3.0
    plain = SwimmerEnv(batch_size=1, seed=2, joint_action=True)
    shaped = TransformedEnv(SwimmerEnv(batch_size=1, seed=2, joint_action=True), PotentialShaping(coef, gamma, 2))
    tp, ts = plain.reset_to(**START), shaped.reset_to(**START)
    phi0 = coef * (1.0 - ts["state"][0, 4].item())
    total, disc = 0.0, 1.0
    for t in range(3000):
        # Swimmer 0 swims the N-G stroke (joint 0 = (1, 0), 1 = (2, 0)); swimmer 1 idles.
        action = torch.tensor([t % 2])
        tp["action"], ts["action"] = action, action
        op, os_ = plain.step(tp)["next"], shaped.step(ts)["next"]
        f = os_["shaping"][0, 0].item()
        assert abs((os_["reward"][0, 0].item() - f) - op["reward"][0, 0].item()) < 1e-5
        total += disc * f
        disc *= gamma
        if os_["terminated"].item():
            break
        tp, ts = op, os_
    else:
        raise AssertionError("the back swimmer should have run into the idle front one")
    assert op["reward"][0, 0].item() == -1.0, "the episode ended in a collision"
    assert abs(total - (0.0 - phi0)) < 1e-4 * coef, (total, -phi0)


def _front_swims(t: int) -> torch.Tensor:
    # Per-swimmer actions: the back swimmer (0) idles, the front one (1) swims the N-G stroke,
    # so gap 1 opens step by step.
    return torch.tensor([[0, 1 + t % 2]])


def test_training_bound_ends_an_episode_where_the_paper_goes_on():
    """Up to the bound the rewards are the task's; the step that takes the gap to the bound is
    terminated with r_terminate (root and every swimmer), the task's own env is not."""
    from marl.config import SwimmerConfig

    sc, bound = SwimmerConfig(), 14.0  # gap 1 swings over ~4 radii in a stroke, from 9
    plain = SwimmerEnv(batch_size=1, seed=2)
    bounded = TransformedEnv(SwimmerEnv(batch_size=1, seed=2), TrainingBound(bound, 2, sc.d_lower, sc.d_upper, sc.r_terminate))
    tp, tb = plain.reset_to(**START), bounded.reset_to(**START)
    for t in range(2000):
        tp[("swimmer", "action")], tb[("swimmer", "action")] = _front_swims(t), _front_swims(t)
        op, ob = plain.step(tp)["next"], bounded.step(tb)["next"]
        gap = sc.d_lower + op["state"][0, 4].item() * (sc.d_upper - sc.d_lower)
        assert not op["terminated"].any(), "the paper's task goes on at these gaps"
        if gap >= bound:
            break
        assert not ob["done"].any() and not ob[("swimmer", "done")].any()
        assert ob["reward"].item() == op["reward"].item()
        tp, tb = op, ob
    else:
        raise AssertionError("gap 1 should have opened past the bound")
    assert t > 5, "the start is below the bound"
    for key in ("terminated", "done"):
        assert ob[key].all() and ob[("swimmer", key)].all(), key
    assert not ob["truncated"].any()
    assert ob["reward"].item() == sc.r_terminate and (ob[("swimmer", "reward")] == sc.r_terminate).all()


def test_training_bound_episodes_restart_from_a_reset():
    """A rollout that goes on through the bound's termination resets the system there (the
    collectors' step_and_maybe_reset), into the reset range."""
    from marl.config import SwimmerConfig

    sc = SwimmerConfig()
    env = TransformedEnv(SwimmerEnv(batch_size=1, seed=2), TrainingBound(31.0, 2, sc.d_lower, sc.d_upper, sc.r_terminate))
    steps = iter(range(10**6))
    policy = lambda td: td.set(("swimmer", "action"), _front_swims(next(steps)))
    roll = env.rollout(400, policy, auto_reset=False, break_when_any_done=False, tensordict=env.reset_to(gaps=[30.9], extended=[[True, True], [True, True]]))
    ends = roll[("next", "terminated")].reshape(-1).nonzero().reshape(-1)
    assert len(ends) >= 1
    first = ends[0].item()
    gap_after = sc.d_lower + roll["state"][0, first + 1, 4].item() * (sc.d_upper - sc.d_lower)
    assert sc.reset_gap_low <= gap_after < sc.reset_gap_high, gap_after


def test_own_credit_pays_each_swimmer_its_own_displacement_and_keeps_the_teams_sum():
    """A chain of three from gaps 9 and 12: the front swimmer swims the N-G stroke, the others
    idle (they drift in its flow). Each swimmer's reward is the team's plus w (N d_i - sum d):
    the added terms sum to zero, the root reward is the task's, and on a displacement step
    swimmer i earns (1 - w) R + w N d_i, the front swimmer more than an idle one."""
    w, n = 0.5, 3
    plain = SwimmerEnv(batch_size=1, seed=2, n_swimmers=n)
    credited = TransformedEnv(SwimmerEnv(batch_size=1, seed=2, n_swimmers=n), OwnCredit(w, n))
    start = dict(gaps=[9.0, 12.0], extended=[[True, True]] * n)
    tp, tc = plain.reset_to(**start), credited.reset_to(**start)
    earned = torch.zeros(n, dtype=torch.float64)
    for t in range(200):
        action = torch.tensor([[0, 0, 1 + t % 2]])
        tp[("swimmer", "action")], tc[("swimmer", "action")] = action, action
        op, oc = plain.step(tp)["next"], credited.step(tc)["next"]
        d = op["displacement"][0].double()
        team = op["reward"][0, 0].double()
        own = oc[("swimmer", "reward")][0, :, 0].double()
        assert oc["reward"].item() == op["reward"].item(), "the root (team) reward is the task's"
        assert abs(own.sum() - n * team) < 1e-5, "the credits sum to zero over the chain"
        expected = (1 - w) * team + w * n * d  # a displacement step: R = sum d
        assert abs(team - d.sum()) < 1e-5
        assert torch.allclose(own, expected, atol=1e-5), (own, expected)
        earned += own
        tp, tc = op, oc
    assert earned[2] > earned[1] > 0 and earned[2] > earned[0], f"the swimming front swimmer earns most: {earned.tolist()}"


def test_idle_cost_charges_a_step_on_which_every_swimmer_idles_and_nothing_else():
    """A chain of three from the paper's start: on the steps where all three idle nothing
    moves (the state is the one before, the task pays 0) and the team and every swimmer are
    charged the cost; on the steps where one swimmer strokes and the others idle, and where
    all stroke, the rewards are the task's, in each of two systems stepped side by side."""
    c, n = 0.25, 3
    plain = SwimmerEnv(batch_size=2, seed=4, n_swimmers=n)
    costed = TransformedEnv(SwimmerEnv(batch_size=2, seed=4, n_swimmers=n), IdleCost(c))
    start = dict(gaps=[20.0, 20.0], extended=[[True, True]] * n)
    tp, tc = plain.reset_to(**start), costed.reset_to(**start)
    charged = 0
    for t in range(40):
        # System 0 idles on even steps and its rear swimmer strokes on odd ones; system 1
        # idles on every third step and otherwise every swimmer strokes.
        a0 = [0, 0, 0] if t % 2 == 0 else [1 + (t // 2) % 2, 0, 0]
        a1 = [0, 0, 0] if t % 3 == 0 else [1 + t % 2] * 3
        action = torch.tensor([a0, a1])
        tp[("swimmer", "action")], tc[("swimmer", "action")] = action, action
        op, oc = plain.step(tp)["next"], costed.step(tc)["next"]
        idle = (action == 0).all(-1)
        for b in range(2):
            want = op["reward"][b, 0].item() - (c if idle[b] else 0.0)
            assert abs(oc["reward"][b, 0].item() - want) < 1e-6
            assert torch.allclose(oc[("swimmer", "reward")][b, :, 0], torch.full((n,), want), atol=1e-6)
            if idle[b]:
                assert op["reward"][b, 0].item() == 0.0 and torch.equal(op["state"][b], tp["state"][b]), "all idle: nothing moves"
        charged += int(idle.sum())
        tp, tc = op, oc
    assert charged == 20 + 14
    with pytest.raises(ValueError, match="positive number, got 0"):
        IdleCost(0)
