"""Actor and critic networks of the three training modes, built from TorchRL modules.

- ``centralized`` (the paper): one actor MLP on the joint ``"state"`` with 3^N - 1 logits
  (the joint actions of `marl.joint`), one critic MLP on ``"state"``.
- ``ctde``: per-swimmer actors (`MultiAgentMLP`, decentralized, own parameters) on
  ``("swimmer", "observation")`` with 3 logits each; a centralized critic on ``"state"``
  whose value every swimmer shares.
- ``ippo``: per-swimmer actors as in ctde and per-swimmer critics on their own observation.

Hidden layers are the paper's 128, 128, 64 with tanh unless the config says otherwise.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, MultiAgentMLP, ProbabilisticActor, ValueOperator

from marl import joint
from marl.env import AGENT_OBS_DIM, OBS_GAP_COLUMNS, state_dim, state_gap_columns
from marl.torchrl_env import GROUP

MODES = ("centralized", "ctde", "ippo")


class GapFeatures(nn.Module):
    """Appends radial-basis features of the gaps to an observation.

    The raw gap is scaled over [d_lower, d_upper], so the band of about 6 to 9 where the
    cooperative gait lives spans a twentieth of the input. Gaussians of width `width` (in
    radii) centred every `width` radii from d_lower let the networks resolve it.
    """

    CUTOFF = 9.0
    """Features further than this many widths from their centre are exactly 0 (a Gaussian
    there is below 3e-18). Left alone they decay into float32's subnormal range beyond 13.2
    widths, and every matrix product that touches a subnormal runs many times slower on x86
    (the first layer's weight gradient took 20x longer than the rest of its layer)."""

    def __init__(self, gap_columns: list[int], d_lower: float, d_upper: float, centres: int = 12, width: float = 1.0):
        super().__init__()
        self.register_buffer("cols", torch.tensor(gap_columns, dtype=torch.long))
        self.register_buffer("centres", d_lower + width * (0.5 + torch.arange(centres, dtype=torch.float32)))
        self.d_lower, self.span, self.width = d_lower, d_upper - d_lower, width
        self.n_out = len(gap_columns) * centres

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = self.d_lower + self.span * x[..., self.cols]
        z = (d.unsqueeze(-1) - self.centres) / self.width
        rbf = torch.where(z.abs() < self.CUTOFF, torch.exp(-0.5 * z * z), 0.0)
        return torch.cat([x, rbf.flatten(-2)], dim=-1)


class _SharedValue(nn.Module):
    """A value of the joint state handed to every swimmer: (..., S) -> (..., N, 1).

    Not `MultiAgentMLP(centralized=True)`: that critic reads the swimmers' observations
    concatenated (each gap twice, 4N or 8N inputs), this one the env's joint state (3N - 1,
    the centralized agent's input), so that ctde's critic is the centralized agent's."""

    def __init__(self, net: nn.Module, n_agents: int):
        super().__init__()
        self.net, self.n_agents = net, n_agents

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        v = self.net(state)
        return v.unsqueeze(-2).expand(*v.shape[:-1], self.n_agents, 1)


def _encoder(kind: str, gap_columns: list[int], d_lower: float, d_upper: float) -> tuple[nn.Module, int]:
    if kind == "raw":
        return nn.Identity(), 0
    if kind == "rbf":
        f = GapFeatures(gap_columns, d_lower, d_upper)
        return f, f.n_out
    raise ValueError(f"obs_encoding must be 'raw' or 'rbf', got {kind!r}")


def _per_swimmer(encoder: nn.Module, obs_dim: int, n_out: int, n: int, cells: list[int]) -> nn.Module:
    """An encoder and a decentralized MultiAgentMLP with one set of parameters per swimmer."""
    mlp = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=n_out,
        n_agents=n,
        centralized=False,
        share_params=False,
        num_cells=cells,
        activation_class=nn.Tanh,
    )
    return nn.Sequential(encoder, mlp)


def _joint(encoder: nn.Module, n_in: int, n_out: int, cells: list[int]) -> nn.Module:
    """An encoder and an MLP on the joint state."""
    return nn.Sequential(encoder, MLP(in_features=n_in, out_features=n_out, num_cells=cells, activation_class=nn.Tanh))


def build(mode: str, n_swimmers: int, hidden: tuple[int, ...], obs_encoding: str, d_lower: float, d_upper: float, agent_obs_dim: int = AGENT_OBS_DIM):
    """Returns (actor, critic): a `ProbabilisticActor` and a value `TensorDictModule`.
    `agent_obs_dim` is the length of a swimmer's observation (its gaps are columns 2, 3)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    n = n_swimmers
    n_state = state_dim(n)
    cells = list(hidden)
    state_gaps = state_gap_columns(n)
    obs_gaps = OBS_GAP_COLUMNS
    # The agent observations of the actors (and ippo critics).
    agent_enc, agent_extra = _encoder(obs_encoding, obs_gaps, d_lower, d_upper)
    state_enc, state_extra = _encoder(obs_encoding, state_gaps, d_lower, d_upper)
    if mode == "centralized":
        net = _joint(state_enc, n_state + state_extra, joint.n_joint_actions(n), cells)
        actor_module = TensorDictModule(net, in_keys=["state"], out_keys=["logits"])
        actor = ProbabilisticActor(
            actor_module,
            in_keys=["logits"],
            out_keys=["action"],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
        )
    else:
        net = _per_swimmer(agent_enc, agent_obs_dim + agent_extra, 3, n, cells)
        actor_module = TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "logits")])
        actor = ProbabilisticActor(
            actor_module,
            in_keys={"logits": (GROUP, "logits")},
            out_keys=[(GROUP, "action")],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
            log_prob_key=(GROUP, "action_log_prob"),
        )
    if mode == "centralized":
        critic = ValueOperator(_joint(state_enc, n_state + state_extra, 1, cells), in_keys=["state"])
    elif mode == "ctde":
        net = _SharedValue(_joint(state_enc, n_state + state_extra, 1, cells), n)
        critic = TensorDictModule(net, in_keys=["state"], out_keys=[(GROUP, "state_value")])
    else:
        net = _per_swimmer(agent_enc, agent_obs_dim + agent_extra, 1, n, cells)
        critic = TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "state_value")])
    return actor, critic
