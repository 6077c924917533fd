"""The building blocks of the training modes' networks (`marl.algorithms` assembles them),
from TorchRL modules, and the collection sampler.

- `encoder`: the observation as it is (``raw``) or with radial-basis features of its gaps
  (``rbf``, `GapFeatures`);
- `joint_mlp`: an encoder and an MLP (on the joint state, or applied to each swimmer's row
  alike); `per_swimmer`: an encoder and TorchRL's decentralized `MultiAgentMLP` (one parameter
  set per swimmer, or one shared reading a one-hot `SwimmerIndex`);
- `SharedValue` (a joint-state value handed to every swimmer), `NeighbourhoodValue` (a
  swimmer's own and its neighbours' observations);
- `sampler`: the actor as the collector's policy, its network unrolled.

Hidden layers are the paper's 128, 128, 64 with tanh unless the config says otherwise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, MultiAgentMLP, ProbabilisticActor

from marl import torchrl_private

class GapFeatures(nn.Module):
    """Appends radial-basis features of the gaps to an observation.

    The raw gap is scaled over [d_lower, d_upper], so the band of about 6 to 9 where the
    cooperative gait lives spans a twentieth of the input. Gaussians of width `width` (in
    radii) centred every `width` radii from d_lower let the networks resolve it.
    """

    CUTOFF = 9.0
    """Features further than this many widths from their centre are exactly 0 (a Gaussian
    there is below 3e-18). Left alone they decay into float32's subnormal range beyond 13.2
    widths, and every matrix product that touches a subnormal runs many times slower on x86."""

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


class SwimmerIndex(nn.Module):
    """Appends a one-hot swimmer index to per-swimmer inputs: (..., N, D) -> (..., N, D + N),
    so that one shared network can still act differently for the front and the rear swimmer."""

    def __init__(self, n_agents: int):
        super().__init__()
        self.register_buffer("eye", torch.eye(n_agents))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, self.eye.expand(*x.shape[:-1], self.eye.shape[0])], dim=-1)


class NeighbourhoodValue(nn.Module):
    """A per-swimmer value of the swimmer's own observation and its neighbours' (as
    `marl.torchrl_env.NeighbourObservations` writes them: 2R rows of D entries and an
    "exists" flag), each row encoded as the actor encodes its own: (obs (..., N, D),
    neighbours (..., N, 2R (D + 1))) -> (..., N, 1), one network shared by the swimmers and
    defined at any chain length."""

    def __init__(self, obs_enc: nn.Module, row_enc: nn.Module, net: nn.Module, obs_dim: int):
        super().__init__()
        self.obs_enc, self.row_enc, self.net, self.obs_dim = obs_enc, row_enc, net, obs_dim

    def forward(self, obs: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        rows = neighbours.unflatten(-1, (-1, self.obs_dim + 1))  # (..., N, 2R, D + 1)
        rows = torch.cat([self.row_enc(rows[..., : self.obs_dim]), rows[..., self.obs_dim :]], -1)
        return self.net(torch.cat([self.obs_enc(obs), rows.flatten(-2)], -1))


class SharedValue(nn.Module):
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


def encoder(kind: str, gap_columns: list[int], d_lower: float, d_upper: float) -> tuple[nn.Module, int]:
    """The input encoder of `kind` ("raw" or "rbf") and how many features it adds."""
    if kind == "raw":
        return nn.Identity(), 0
    if kind == "rbf":
        f = GapFeatures(gap_columns, d_lower, d_upper)
        return f, f.n_out
    raise ValueError(f"obs_encoding must be 'raw' or 'rbf', got {kind!r}")


def agents_mlp(n_in: int, n_out: int, n: int, cells, share: bool) -> MultiAgentMLP:
    """TorchRL's decentralized `MultiAgentMLP` of tanh layers `cells` over `n` swimmers."""
    return MultiAgentMLP(
        n_agent_inputs=n_in,
        n_agent_outputs=n_out,
        n_agents=n,
        centralized=False,
        share_params=share,
        num_cells=list(cells),
        activation_class=nn.Tanh,
    )


def per_swimmer(encoder: nn.Module, obs_dim: int, n_out: int, n: int, cells, share: bool = False) -> nn.Module:
    """An encoder and a decentralized MultiAgentMLP: one set of parameters per swimmer, or
    one set for all (`share`) reading the swimmer's one-hot index besides its observation."""
    if share:
        return nn.Sequential(encoder, SwimmerIndex(n), agents_mlp(obs_dim + n, n_out, n, cells, True))
    return nn.Sequential(encoder, agents_mlp(obs_dim, n_out, n, cells, False))


def joint_mlp(encoder: nn.Module, n_in: int, n_out: int, cells) -> nn.Module:
    """An encoder and an MLP on the last dimension: on the joint state, or on each swimmer's
    row alike (one network for every swimmer, at any chain length)."""
    return nn.Sequential(encoder, MLP(in_features=n_in, out_features=n_out, num_cells=list(cells), activation_class=nn.Tanh))


class _Draw(nn.Module):
    """The logits network and a draw of Categorical(logits) with its log-probability, the
    arithmetic of `torch.distributions.Categorical` (softmax, one `torch.multinomial` draw
    of it, the log-softmax gathered), without building the distribution.

    The network runs unrolled (`_unrolled`): its `nn.Linear` and `nn.Tanh` layers as their
    ``F.linear`` / ``torch.tanh`` calls on the same parameters, without a module call per
    layer (for one system's step, Table 1's one env, the module calls are much of the cost)."""

    def __init__(self, net: nn.Module, deterministic: bool = False):
        super().__init__()
        self.net, self.deterministic = net, deterministic
        self._layers = _unrolled(net)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self._layers:
            if isinstance(layer, nn.Linear):
                x = F.linear(x, layer.weight, layer.bias)
            elif isinstance(layer, nn.Tanh):
                x = torch.tanh(x)
            else:
                x = layer(x)
        return x

    def forward(self, x: torch.Tensor):
        logits = self.logits(x)
        probs = torch.softmax(logits, -1)
        if self.deterministic:  # Categorical's mode
            action = probs.argmax(-1)
        else:
            action = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1, True).reshape(probs.shape[:-1])
        return logits, action, torch.log_softmax(logits, -1).gather(-1, action.unsqueeze(-1)).squeeze(-1)


def _unrolled(net: nn.Module) -> list[nn.Module]:
    """The modules that a chain of nested `nn.Sequential` applies in order, without its
    `nn.Identity`, a decentralized `MultiAgentMLP` of Linear and Tanh layers as its
    `_AgentLayers`; any other network is one module."""
    if isinstance(net, MultiAgentMLP) and not net.centralized and net.agent_dim == -2:
        layers = _unrolled(torchrl_private.agent_network(net))
        if all(isinstance(m, nn.Tanh) or (isinstance(m, nn.Linear) and m.bias is not None) for m in layers):
            return [_AgentLayers(net, layers)]
    if not isinstance(net, nn.Sequential):
        return [net]
    return [m for sub in net for m in _unrolled(sub) if not isinstance(m, nn.Identity)]


class _AgentLayers:
    """A decentralized `MultiAgentMLP` (inputs (..., N, in)) as batched matrix products on its
    own parameters: each swimmer's layer is its slice of the stacked weights (one
    ``torch.baddbmm`` per layer, swimmers first), or the one shared layer (`share_params`).
    TorchRL runs it under torch.vmap, whose overhead dominates a one-env ctde step."""

    def __init__(self, net: MultiAgentMLP, layers: list[nn.Module]):
        self.net, self.n, self.shared = net, net.n_agents, net.share_params
        names = {id(m): name for name, m in torchrl_private.agent_network(net).named_modules()}
        # The keys of each Linear layer's weight and bias, None for a Tanh. The parameters are
        # read at each call: a replicated run swaps each replica's in (`tensordict.to_module`).
        self.keys = [tuple(names[id(m)].split(".")) if isinstance(m, nn.Linear) else None for m in layers]

    @property
    def layers(self) -> list:
        params = torchrl_private.agent_parameters(self.net)
        return [None if k is None else (params[(*k, "weight")], params[(*k, "bias")]) for k in self.keys]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-2]
        layers = self.layers
        if self.shared:
            for layer in layers:
                x = torch.tanh(x) if layer is None else F.linear(x, *layer)
            return x
        x = x.reshape(-1, self.n, x.shape[-1]).transpose(0, 1)  # (N, batch, in)
        for layer in layers:
            if layer is None:
                x = torch.tanh(x)
            else:
                w, b = layer  # (N, out, in), (N, out)
                x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        return x.transpose(0, 1).reshape(*lead, self.n, x.shape[-1])


def sampler(actor: ProbabilisticActor, deterministic: bool = False) -> TensorDictModule:
    """The actor as the collector's policy: the same network (shared parameters), the same
    keys written (logits, action, action log-probability) and, from the same torch generator
    state, the same draws as the `ProbabilisticActor` in its random mode (tested), in one
    TensorDict module; with `deterministic`, the actor's action in its deterministic mode
    (the most likely one), without the actor's nested modules and distribution object; the
    training run's evaluations and its logged entropy use it too, the loss the actor itself."""
    logits_module = actor.module[0]
    keys = list(actor.out_keys)
    logits_key = logits_module.out_keys[0]
    key = lambda name: next(k for k in keys if (k[-1] if isinstance(k, tuple) else k) == name)
    out_keys = [logits_key, key("action"), key("action_log_prob")]
    policy = TensorDictModule(_Draw(logits_module.module, deterministic), in_keys=list(logits_module.in_keys), out_keys=out_keys)
    return policy
