"""Potential-based shaping telescopes: over an episode the discounted sum of F is
gamma^T Phi(s_T) - Phi(s_0), with Phi = 0 at a terminal state, so it cannot change which
policy is optimal; and the task's own reward is untouched underneath."""

import torch
from torchrl.envs import TransformedEnv

from marl.shaping import PotentialShaping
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
