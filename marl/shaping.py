"""Potential-based reward shaping toward small gaps (Ng, Harada and Russell 1999).

F(s, s') = gamma * Phi(s') - Phi(s), with Phi(s) = coef * sum_k (d_upper - d_k) / (d_upper - d_lower)
in the paper's reward units and Phi = 0 at a terminal state, so the optimal policy of the
shaped task is the paper's. Closing a gap earns coef / (d_upper - d_lower) per unit of gap at
once instead of only through the long-run gain of the cooperative gait; a collision loses the
whole potential. Only training uses it: evaluation always scores the paper's reward.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import Transform

from marl.layout import state_gap_columns
from marl.torchrl_env import GROUP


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
        next_tensordict.set("reward", next_tensordict.get("reward") + f)
        group_r = next_tensordict.get((GROUP, "reward"))
        next_tensordict.set((GROUP, "reward"), group_r + f.unsqueeze(-2).expand_as(group_r))
        next_tensordict.set("shaping", f)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        state = tensordict_reset.get("state")
        tensordict_reset.set("shaping", torch.zeros(*state.shape[:-1], 1, dtype=state.dtype, device=state.device))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        observation_spec["shaping"] = Unbounded(shape=(*observation_spec.shape, 1), dtype=torch.float32, device=observation_spec.device)
        return observation_spec
