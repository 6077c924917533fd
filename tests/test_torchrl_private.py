"""The private TorchRL and tensordict names `marl.torchrl_private` relies on, each checked for
what the package assumes of it: a failure here names what a new TorchRL or tensordict changed."""

import inspect

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import EnvBase
from torchrl.modules import MultiAgentMLP

from marl import torchrl_private


def _mlp(share: bool) -> MultiAgentMLP:
    return MultiAgentMLP(n_agent_inputs=3, n_agent_outputs=2, n_agents=4, centralized=False, share_params=share,
                         num_cells=[5], activation_class=nn.Tanh)


@pytest.mark.parametrize("share", [False, True])
def test_multi_agent_mlp_keeps_a_parameterless_network_and_stacked_parameters(share):
    net = _mlp(share)
    empty = torchrl_private.agent_network(net)
    assert isinstance(empty, nn.Module), "MultiAgentMLP._empty_net is gone: the collection sampler unrolls it"
    assert [n for n, m in empty.named_modules() if isinstance(m, nn.Linear)] == ["0", "2"], (
        "MultiAgentMLP._empty_net no longer holds the network's Linear layers at 0 and 2")
    params = torchrl_private.agent_parameters(net)
    lead = () if share else (4,)  # one set for every agent, or the agents' sets stacked
    assert params["0", "weight"].shape == (*lead, 5, 3) and params["2", "bias"].shape == (*lead, 2), (
        "MultiAgentMLP.params no longer stacks the agents' parameters as (agents, out, in)")
    # The sampler's layers (built on both) reproduce the network.
    from marl.models import _AgentLayers, _unrolled

    (layers,) = [m for m in _unrolled(nn.Sequential(net)) if isinstance(m, _AgentLayers)]
    x = torch.randn(7, 4, 3)
    torch.testing.assert_close(layers(x), net(x))


def test_a_compiled_shared_network_grows_duplicates_that_module_state_leaves_out():
    seq = nn.Sequential(nn.Identity(), _mlp(True))
    before = set(seq.state_dict())
    torch.compile(lambda x: seq(x))(torch.randn(2, 4, 3))
    grown = set(seq.state_dict())
    assert grown - before and all(torchrl_private.PLACEHOLDER in k for k in grown - before), (
        "a compiled shared MultiAgentMLP no longer leaves duplicates under ._empty_net.: module_state's filter "
        "may go (or TorchRL names them otherwise now)")
    assert set(torchrl_private.module_state(seq)) == before


def test_tensordict_builds_an_unchecked_tensordict():
    assert hasattr(TensorDict, "_new_unsafe"), "TensorDict._new_unsafe is gone: the env's outputs use it"
    td = torchrl_private.unchecked_tensordict({"a": torch.zeros(3, 2)}, torch.Size([3]), None)
    assert isinstance(td, TensorDict) and td.batch_size == torch.Size([3]) and td["a"].shape == (3, 2)


def test_env_base_completes_done_keys_through_an_overridable_classmethod():
    hook = inspect.getattr_static(EnvBase, "_complete_done", None)
    assert isinstance(hook, classmethod), "EnvBase._complete_done is no longer a classmethod the env can override"
    assert list(inspect.signature(EnvBase._complete_done).parameters) == ["done_spec", "data"], (
        "EnvBase._complete_done changed its signature")
    from marl.torchrl_env import SwimmerEnv

    env = SwimmerEnv(batch_size=2)
    calls = []
    original = SwimmerEnv._complete_done
    SwimmerEnv._complete_done = classmethod(lambda cls, spec, data: calls.append(1) or data)
    try:
        env.rand_step(env.reset())
    finally:
        SwimmerEnv._complete_done = original
    assert calls, "TorchRL no longer calls _complete_done on a step: the override does nothing"
