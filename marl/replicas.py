"""Seeds as a batch dimension: K replicas of one run's networks and loss, trained in one process.

`Replicas` builds each replica's networks and loss as a single run of its seed builds them
(its own initialization, from ``torch.manual_seed(seed)``), then holds every replica's
parameters and buffers stacked in one TensorDict (``params``, leading dimension K) over a
single module structure (``base``, the first replica's loss). Every computation runs the base
module under ``torch.vmap`` with each replica's parameters swapped in
(`tensordict.TensorDict.to_module`): the networks of all replicas become batched matrix
products, and what a replica computes depends only on its own parameters and data. Each
replica keeps its own random stream (a `torch.Generator` for its action draws and minibatch
permutations), its gradient clipping and its Adam state (one Adam over the stacked tensors is
K Adams: its arithmetic is elementwise). A single run is the one-replica case.

The data of replica r are the systems ``r*E .. (r+1)*E - 1`` of the batched env (E per
replica), which draw their resets from replica r's seed (`marl.torchrl_env.SwimmerEnv` with
one seed per group).
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

# TorchRL's Categorical validates its input with a data-dependent check that vmap cannot
# batch; the logits come from the networks, finite by construction.
torch.distributions.Distribution.set_default_validate_args(False)


def replica_generator(seed: int) -> torch.Generator:
    """The random stream of the replica of `seed` (actions, minibatches): its own, and not the
    stream torch's global generator gave the networks' initialization from the same seed."""
    state = int(np.random.SeedSequence([int(seed), 0x5EED]).generate_state(1, np.uint64)[0] >> 1)
    return torch.Generator().manual_seed(state)


class Replicas:
    """K replicas of an algorithm's actor, critic and loss. `algorithms` are the replicas'
    `marl.algorithms.Algorithm` objects (the same settings but the seed)."""

    def __init__(self, algorithms: list, device: torch.device):
        self.K = len(algorithms)
        self.algorithm = algorithms[0]
        self.algorithms = list(algorithms)
        losses = []
        for algorithm in algorithms:
            torch.manual_seed(algorithm.cfg.seed)  # as a single run of this seed initializes
            actor, critic = algorithm.networks()
            loss = algorithm.loss(actor, critic)
            # Reduced here, per replica: ClipPPOLoss's own mean reduction squeezes a 0-d tensor,
            # which vmap refuses.
            loss.reduction = "none"
            losses.append(loss.to(device))
        self.base = losses[0]
        self.actor, self.critic = self.base.actor_network, self.base.critic_network
        leaves = list(TensorDict.from_module(self.base).values(include_nested=True, leaves_only=True))
        if len({id(t) for t in leaves}) != len(leaves):
            raise ValueError("the networks share a module (its tensors appear twice): a replicated run would swap it twice; "
                             "give the actor and the critic their own")
        self.params = torch.stack([TensorDict.from_module(loss) for loss in losses]).detach().clone()
        # The leaves Adam trains, in the order of the loss's parameters (a single run's).
        self.trainable = [self.params.get(tuple(name.split("."))) for name, _ in self.base.named_parameters()]
        for t in self.trainable:
            t.requires_grad_(True)
        self.generators = [replica_generator(a.cfg.seed) for a in algorithms]
        # The weight of the actor's loss terms in a gradient step: 0 while only the critic
        # learns (--critic-warmup-steps). A tensor, set in place: a compiled step reads it.
        self.actor_weight = torch.ones((), device=device)
        self.actor_leaves = [t for (name, _), t in zip(self.base.named_parameters(), self.trainable) if name.startswith("actor_network.")]

    # -- running the base module with each replica's parameters ------------------------------
    def vmap(self, fn, *batched):
        """``fn(*args)`` for each replica under vmap: the base module holds replica r's
        parameters while ``fn`` sees replica r's slice of each argument (leading dimension K)."""
        base = self.base

        def one(params, *args):
            with _swapped(params, base):
                return fn(*args)

        if self.K == 1:
            # The same computation without vmap's batching (a single run's step costs a fifth
            # more under it): replica 0's slices, and its results with the replica dimension.
            out = one(self.params[0], *(b[0] for b in batched))
            return torch.utils._pytree.tree_map(lambda t: t.unsqueeze(0), out) if not isinstance(out, TensorDictBase) else out.unsqueeze(0)
        return torch.vmap(one, (0,) * (1 + len(batched)), randomness="error")(self.params, *batched)

    def replica(self, r: int):
        """A context in which the base module holds replica r's parameters (for the per-replica
        work outside vmap: evaluations, the logs)."""
        return _swapped(self.params[r], self.base)

    # -- the pieces of a training step --------------------------------------------------------
    def values(self, data: TensorDictBase) -> None:
        """Writes the critic's values of `data` (K*E, T) and of its "next" entries, for GAE."""
        critic = self.critic
        shape = data.batch_size
        K = self.K

        def value_of(td):
            return critic(td)

        for part in (data, data.get("next")):
            inputs = part.select(*critic.in_keys).reshape(K, -1)
            out = self.vmap(value_of, inputs)
            for key in critic.out_keys:
                part.set(key, out.get(key).reshape(*shape, *out.get(key).shape[2:]))

    def losses(self, minibatches: TensorDictBase) -> tuple[torch.Tensor, TensorDictBase]:
        """The summed loss of every replica on its minibatch (`minibatches` (K, M)) and each
        replica's loss terms and diagnostics (a TensorDict (K,), detached). The gradient of the
        sum is each replica's own: the replicas share no parameter."""
        loss = self.base
        w = self.actor_weight

        def one(mb):
            out = loss(mb)
            actor = out["loss_objective"].mean()
            if "loss_entropy" in out.keys():
                actor = actor + out["loss_entropy"].mean()
            terms = {k: (out[k].mean() if k.startswith("loss_") else out[k].float().mean()) for k in out.keys() if not isinstance(out[k], TensorDictBase)}
            total = w * actor + out["loss_critic"].mean()
            return total, TensorDict(terms, []).detach()

        total, terms = self.vmap(one, minibatches)
        return total.sum(), terms

    def clip_gradients(self, max_norm: float) -> None:
        """Each replica's gradients scaled to a global norm of at most `max_norm` (as
        `torch.nn.utils.clip_grad_norm_` scales a single run's)."""
        grads = [p.grad for p in self.trainable if p.grad is not None]
        K = self.K
        norm = torch.stack([g.reshape(K, -1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
        coef = (max_norm / (norm + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(coef.reshape(K, *([1] * (g.dim() - 1))))

    def freeze_actor(self, frozen: bool) -> None:
        """Leaves the actor's terms out of the gradient steps (frozen) or puts them back. Its
        gradients are then exactly zero, so Adam, whose moments of the actor stay zero, moves
        it by exactly nothing; `restart_actor_moments` when it learns again."""
        self.actor_weight.fill_(0.0 if frozen else 1.0)

    def restart_actor_moments(self, optim: torch.optim.Optimizer) -> None:
        """The actor's Adam state as at a run's first step: moments zero (they are, after
        steps with zero gradients) and step counts 0, so that its first updates get Adam's
        bias correction rather than a step several times the learning rate."""
        for t in self.actor_leaves:
            for k, v in optim.state.get(t, {}).items():
                if torch.is_tensor(v):
                    v.zero_()

    def permutations(self, n: int, device) -> torch.Tensor:
        """A random permutation of `n` samples per replica, from its own stream: (K, n)."""
        return torch.stack([torch.randperm(n, generator=g).to(device) for g in self.generators])

    # -- checkpoints -------------------------------------------------------------------------
    def module_states(self, r: int) -> tuple[dict, dict]:
        """Replica r's actor and critic state dicts (copies), as a single run saves them.

        Read from the stacked parameters by name, not through ``state_dict()`` under
        `replica`: a MultiAgentMLP's ``state_dict`` reads its own parameters, not the ones
        `to_module` swapped in."""
        return self._state(r, "actor_network"), self._state(r, "critic_network")

    def _state(self, r: int, part: str) -> dict:
        return {".".join(key[1:]): self.params.get(key)[r].detach().clone()
                for key in self.params.keys(include_nested=True, leaves_only=True) if key[0] == part}

    def load_module_states(self, r: int, actor_state: dict, critic_state: dict | None) -> None:
        """Loads a single run's actor (and critic) state into replica r; the names must be
        exactly the replica's (a state of another network is refused, naming what differs)."""
        from marl.torchrl_private import PLACEHOLDER

        for part, state in (("actor_network", actor_state), ("critic_network", critic_state)):
            if state is None:
                continue
            state = {k: v for k, v in state.items() if PLACEHOLDER not in k}
            mine = self._state(r, part)
            if set(state) != set(mine) or any(state[k].shape != mine[k].shape for k in mine):
                missing, unknown = sorted(set(mine) - set(state)), sorted(set(state) - set(mine))
                shapes = [k for k in set(mine) & set(state) if state[k].shape != mine[k].shape]
                raise ValueError(f"the saved {part.split('_')[0]} is not this run's network: missing {missing[:4]}, "
                                 f"unknown {unknown[:4]}, other shapes {shapes[:4]}")
            with torch.no_grad():
                for k, v in state.items():
                    self.params.get((part, *k.split(".")))[r].copy_(v)

    def optimizer_state(self, optim: torch.optim.Optimizer, r: int) -> dict:
        """Replica r's Adam state in a single run's format (one entry per parameter)."""
        full = optim.state_dict()
        state = {}
        for i, s in full["state"].items():
            state[i] = {k: (v[r].clone() if torch.is_tensor(v) and v.dim() > 0 and k != "step" else v) for k, v in s.items()}
        return {"state": state, "param_groups": full["param_groups"]}

    def load_optimizer_states(self, optim: torch.optim.Optimizer, states: list[dict], compile: bool) -> None:
        """Adam's state of every replica from single runs' optimizer states (at the same step)."""
        from marl.ppo import load_optimizer_state

        first = states[0]
        # Per parameter (the actor's count restarts after --critic-warmup-steps; the critic's runs on).
        for i in first["state"]:
            steps = {float(s["state"][i]["step"]) for s in states}
            if len(steps) > 1:
                raise ValueError(f"the runs' optimizers stand at different steps ({sorted(steps)}): resume them separately")
        merged = {"param_groups": first["param_groups"], "state": {}}
        for i, s in first["state"].items():
            merged["state"][i] = {k: (torch.stack([st["state"][i][k] for st in states]) if torch.is_tensor(v) and v.dim() > 0 and k != "step" else v)
                                  for k, v in s.items()}
        load_optimizer_state(optim, merged, compile)


@contextlib.contextmanager
def _swapped(params: TensorDictBase, module: nn.Module):
    """`module` holding `params` (``TensorDict.to_module``), its own put back on the way out.
    Not tensordict's own context manager: its exit turns an exception raised inside it (a
    KeyboardInterrupt, say) into a RuntimeError of its own."""
    own = params.to_module(module, return_swap=True)
    try:
        yield
    finally:
        own.to_module(module)


class ReplicaSampler(nn.Module):
    """The collector's policy for K replicas: the actor's logits of each replica's systems
    under vmap, and each replica's draws from its own generator (the arithmetic of
    `marl.models.sampler`: softmax, one multinomial draw, the log-softmax gathered)."""

    def __init__(self, replicas: Replicas, sampler: TensorDictModule, generators: list | None = None):
        super().__init__()
        self.replicas = replicas
        self.draw = sampler.module  # marl.models._Draw over the base actor's network
        self.deterministic = self.draw.deterministic
        self.generators = replicas.generators if generators is None else generators

    def forward(self, x: torch.Tensor):
        K = self.replicas.K
        lead = x.shape[:1]
        logits = self.replicas.vmap(self.draw.logits, x.reshape(K, -1, *x.shape[1:])).reshape(*lead, *x.shape[1:-1], -1)
        probs = torch.softmax(logits, -1)
        if self.deterministic:
            action = probs.argmax(-1)
        else:
            per = probs.reshape(K, -1, probs.shape[-1])
            action = torch.stack([torch.multinomial(p, 1, True, generator=g) for p, g in zip(per, self.generators)])
            action = action.reshape(probs.shape[:-1])
        return logits, action, torch.log_softmax(logits, -1).gather(-1, action.unsqueeze(-1)).squeeze(-1)


def replica_policy(replicas: Replicas, sampler: TensorDictModule, generators: list | None = None) -> TensorDictModule:
    """`ReplicaSampler` as a TensorDict module with the sampler's keys (drawing from
    `generators`, one per replica; default the replicas' own streams)."""
    return TensorDictModule(ReplicaSampler(replicas, sampler, generators), in_keys=list(sampler.in_keys), out_keys=list(sampler.out_keys))
