"""Every use of a private TorchRL or tensordict name, in one place.

The package relies on these for speed or for checkpoints that load anywhere; each is pinned
by `tests/test_torchrl_private.py`, whose failure names what a new TorchRL or tensordict
changed. The versions the code is tested with are pinned in pyproject.toml.

- `MultiAgentMLP._empty_net` and `.params`: a decentralized MultiAgentMLP keeps its swimmers'
  parameters stacked in ``params`` and runs them through a parameterless copy of its network
  under torch.vmap; the collection sampler reads both to run the layers as batched matrix
  products (`marl.models`).
- The ``._empty_net.`` entries of a state_dict: a torch.compile'd call of a MultiAgentMLP with
  shared parameters leaves them attached to that copy, so its state_dict grows a second set of
  the same tensors (`module_state` leaves them out, `load_module_state` drops them).
- `TensorDict._new_unsafe`: builds a tensordict without checking its entries (the env's own
  tensors, already of the right shape, dtype and device: a fifth of a step at B = 1024).
- `EnvBase._complete_done`: TorchRL fills in missing done keys after each step; an env that
  emits all of them skips it (as TorchRL's own TransformedEnv does).
"""

from __future__ import annotations

PLACEHOLDER = "._empty_net."
"""The state_dict key part of the duplicates a compiled shared MultiAgentMLP leaves."""


def agent_network(net):
    """The parameterless network a MultiAgentMLP runs each swimmer's parameters through."""
    return net._empty_net


def agent_parameters(net):
    """A MultiAgentMLP's parameters, stacked over swimmers (a TensorDict keyed like the
    network's modules)."""
    return net.params


def module_state(module) -> dict:
    """The module's state_dict without the duplicates of shared MultiAgentMLP parameters."""
    return {k: v for k, v in module.state_dict().items() if PLACEHOLDER not in k}


def load_module_state(module, state: dict) -> None:
    """Loads a saved state strictly, leaving out the duplicates that checkpoints written before
    `module_state` may hold."""
    module.load_state_dict({k: v for k, v in state.items() if PLACEHOLDER not in k})


def unchecked_tensordict(source: dict, batch_size, device):
    """A TensorDict of entries the caller guarantees to be of the batch's shape and the
    device (no checks, no copies)."""
    from tensordict import TensorDict

    return TensorDict._new_unsafe(source, batch_size=batch_size, device=device)


def no_done_completion(cls, done_spec, data):
    """An env's `_complete_done` for an env that emits every done key of its spec itself."""
    return data

