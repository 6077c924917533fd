"""Training-only changes to the task: potential-based shaping toward small gaps (Ng, Harada
and Russell 1999), a tighter upper bound on the gaps, a share of credit of each swimmer's
own and a cost for the step on which every swimmer idles.

F(s, s') = gamma * Phi(s') - Phi(s), with Phi(s) = coef * sum_k (d_upper - d_k) / (d_upper - d_lower)
in the paper's reward units and Phi = 0 at a terminal state, so the optimal policy of the
shaped task is the paper's. Closing a gap earns coef / (d_upper - d_lower) per unit of gap at
once instead of only through the long-run gain of the cooperative gait; a collision loses the
whole potential.

`TrainingBound` ends a training episode, terminated with the paper's r_terminate as at
d_upper, once a gap reaches a bound below d_upper: in a chain, a swimmer left behind then
costs the team its future within a 1,024-step training episode instead of ~4,000 steps later.
It changes the training task (an episode the paper's task would continue ends), toward a
policy that keeps the chain together; what it is worth is measured in docs/RESULTS.md.

`OwnCredit` gives each swimmer a share of credit of its own: its reward gets
w * (N * d_i - sum_j d_j) added, d_i its centroid displacement in the step. The added terms sum
to zero over the chain, so the team's total (and the root reward the centralized agent and
the learning curve read) stays the paper's; on a step that pays the displacements (Eq. 4's
usual case) swimmer i earns (1 - w) * sum_j d_j + w * N * d_i. A swimmer that falls behind
then sees its own loss instead of a third of the team's.

`IdleCost` charges the team c for a step on which every swimmer idles, the joint action the
paper's centralized agent has no index for. Such a step leaves the chain exactly as it was
(idle swimmers move only in the others' flow) and loses a step, so no optimal policy takes it
where the task's value is positive; but decentralized swimmers that each wait for the other
to stroke first can take it at every step, and a deterministic replay of such a policy then
stands still for good (the mutual wait at the paper's start, docs/RESULTS.md). The paper's
reward charges such a step only the step it loses, and a stochastic policy leaves the state
within a few steps; the cost makes the wait cost something in training.

Only training uses these: evaluation always scores the paper's task and reward.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import Transform

from marl.layout import state_gap_columns
from marl.torchrl_env import GROUP


def _add_to_team(next_tensordict: TensorDictBase, term: torch.Tensor) -> None:
    """Adds a team term ([B, 1]) to the root reward and to every swimmer's ([B, N, 1])."""
    next_tensordict.set("reward", next_tensordict.get("reward") + term)
    group_r = next_tensordict.get((GROUP, "reward"))
    next_tensordict.set((GROUP, "reward"), group_r + term.unsqueeze(-2).expand_as(group_r))


class PotentialShaping(Transform):
    """Adds F to the root and per-swimmer rewards; writes F to ``"shaping"``."""

    def __init__(self, coef: float, gamma: float, n_swimmers: int):
        super().__init__(in_keys=[], out_keys=[])
        self.coef, self.gamma, self.n = float(coef), float(gamma), n_swimmers

    def _potential(self, state: torch.Tensor) -> torch.Tensor:
        # The gaps, scaled to [0, 1] over [d_lower, d_upper].
        gaps = state[..., state_gap_columns(self.n)]
        return self.coef * (1.0 - gaps).sum(-1, keepdim=True)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        phi = self._potential(tensordict.get("state"))
        phi_next = self._potential(next_tensordict.get("state"))
        alive = (~next_tensordict.get("terminated")).to(phi.dtype)
        f = self.gamma * alive * phi_next - phi
        _add_to_team(next_tensordict, f)
        next_tensordict.set("shaping", f)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        state = tensordict_reset.get("state")
        tensordict_reset.set("shaping", torch.zeros(*state.shape[:-1], 1, dtype=state.dtype, device=state.device))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        observation_spec["shaping"] = Unbounded(shape=(*observation_spec.shape, 1), dtype=torch.float32, device=observation_spec.device)
        return observation_spec


class TrainingBound(Transform):
    """Terminates a step whose largest gap reaches `bound` (in the paper's lengths): sets the
    root and per-swimmer ``terminated`` and ``done`` and replaces that step's reward by
    `r_terminate`, as the core does at d_upper. Place it before any reward scaling."""

    def __init__(self, bound: float, n_swimmers: int, d_lower: float, d_upper: float, r_terminate: float):
        super().__init__(in_keys=[], out_keys=[])
        if not d_lower < bound < d_upper:
            raise ValueError(f"the training bound must lie in (d_lower = {d_lower:g}, d_upper = {d_upper:g}), got {bound!r}")
        self.n, self.r_terminate = n_swimmers, float(r_terminate)
        self._columns = state_gap_columns(n_swimmers)
        self._scaled = (bound - d_lower) / (d_upper - d_lower)  # the state's gaps are scaled so

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        hit = (next_tensordict.get("state")[..., self._columns] >= self._scaled).any(-1, keepdim=True)
        hit &= ~next_tensordict.get("terminated")
        if not hit.any():
            return next_tensordict
        # The root's entries are [B, 1], the swimmers' [B, N, 1]: every swimmer shares the end.
        for prefix, mask in (((), hit), ((GROUP,), hit.unsqueeze(-2).expand(*hit.shape[:-1], self.n, 1))):
            reward = (*prefix, "reward")
            next_tensordict.set(reward, next_tensordict.get(reward).masked_fill(mask, self.r_terminate))
            for flag in ((*prefix, "terminated"), (*prefix, "done")):
                next_tensordict.set(flag, next_tensordict.get(flag) | mask)
        return next_tensordict


class OwnCredit(Transform):
    """Adds ``w * (N * d_i - sum_j d_j)`` (the root ``"displacement"``, [B, N]) to each
    swimmer's reward; the root reward is left as it is. Place it before any reward scaling."""

    def __init__(self, share: float, n_swimmers: int):
        super().__init__(in_keys=[], out_keys=[])
        if not 0 < share <= 1:
            raise ValueError(f"the own-credit share must lie in (0, 1], got {share!r}")
        self.share, self.n = float(share), n_swimmers

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        d = next_tensordict.get("displacement")
        credit = self.share * (self.n * d - d.sum(-1, keepdim=True))
        group_r = next_tensordict.get((GROUP, "reward"))
        next_tensordict.set((GROUP, "reward"), group_r + credit.unsqueeze(-1).to(group_r.dtype))
        return next_tensordict


class IdleCost(Transform):
    """Subtracts `cost` from the root and every swimmer's reward on a step whose per-swimmer
    actions (``("swimmer", "action")``, [B, N]) are all 0 (idle). Decentralized modes only
    (the centralized agent's joint actions exclude all idle). Place it before any reward
    scaling."""

    def __init__(self, cost: float):
        super().__init__(in_keys=[], out_keys=[])
        if not (math.isfinite(cost) and cost > 0):
            raise ValueError(f"the idle cost must be a positive number, got {cost!r}")
        self.cost = float(cost)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        idle = (tensordict.get((GROUP, "action")) == 0).all(-1, keepdim=True)  # [B, 1]
        _add_to_team(next_tensordict, -self.cost * idle.to(next_tensordict.get("reward").dtype))
        return next_tensordict
