"""The PPO pieces of `marl.train` that every mode shares: the settings of TorchRL's losses,
the GAE estimates, Adam and its schedule, the (compiled) gradient step, and the tracker of
training episodes. Each mode's loss itself is its `marl.algorithms` class's."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
from torch.optim.lr_scheduler import LambdaLR
from torchrl.objectives import ValueEstimators


def loss_settings(cfg) -> dict:
    """Keyword arguments of TorchRL's PPO losses (ClipPPOLoss and its multi-agent
    subclasses) for a run's settings (`cfg`: a `marl.train_config.TrainConfig`)."""
    # functional=False: the networks are used as they are (no parameter swapping), which
    # halves the cost of a minibatch of these small networks.
    return dict(
        clip_epsilon=cfg.clip_coef,
        # Without a bonus the loss leaves the entropy out: compiled, TorchRL would otherwise
        # also draw a Monte Carlo estimate of it at every step. The update logs the policy's
        # entropy on its batch instead (`policy_entropy`).
        entropy_bonus=cfg.ent_coef > 0,
        entropy_coeff=cfg.ent_coef,
        critic_coeff=cfg.vf_coef,
        loss_critic_type="l2",
        normalize_advantage=True,
        functional=False,
    )


def make_estimator(loss, cfg):
    """The loss's GAE (advantages with gae_lambda) and, when value_lambda differs, a second
    TorchRL GAE on the same keys whose value targets replace the first's. Returns a function
    that writes advantages and value targets into a batch that already holds the critic's
    values of its steps and of their next states (`marl.replicas.Replicas.values`; call it
    under no_grad).

    Both are TorchRL's vectorized GAE (a filter over each trajectory), not its default here,
    a Python loop over the batch's steps: 16,384 of them in a one-env update (Table 1)."""
    if cfg.value_lambda != cfg.gae_lambda:
        loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.value_lambda, skip_existing=True, vectorized=True)
        targets = loss.value_estimator
    else:
        targets = None
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda, skip_existing=True, vectorized=True)
    advantages = loss.value_estimator
    key = loss.tensor_keys.advantage

    def estimate(data):
        advantages(data)
        if targets is not None:
            adv = data.get(key).clone()
            targets(data)  # writes its own advantages too: put the first ones back
            data.set(key, adv)
        return data

    return estimate


def make_schedule(optim: torch.optim.Optimizer, cfg, frames: int, update_frames: int | None = None) -> LambdaLR:
    """Adam's step size over the run as torch's `LambdaLR`, stepped once after each update:
    `cfg.learning_rate` held (constant) or falling linearly to 0 at `cfg.total_steps`
    (linear), the update after `f` environment steps using ``learning_rate * (1 - f /
    total_steps)``. `frames` is where the run stands (a resumed run with a new total_steps
    follows the new line from there); an update adds `update_frames` (default
    steps_per_update; more when the run trains at several lengths). Build it after restoring
    the optimizer's state."""
    step = cfg.steps_per_update if update_frames is None else update_frames
    for group in optim.param_groups:
        group["initial_lr"] = cfg.learning_rate
    if cfg.lr_schedule == "constant":
        return LambdaLR(optim, lambda k: 1.0)
    return LambdaLR(optim, lambda k: max(0.0, 1.0 - (frames + k * step) / cfg.total_steps))


def _adam_flags(compile: bool) -> dict:
    # Compiled: capturable (step counts held in tensors) so that torch.compile fuses the
    # whole update, clipping included; eager: the fused kernel (capturable needs a GPU there).
    return {"foreach": True, "capturable": True, "fused": None} if compile else {"foreach": None, "capturable": False, "fused": True}


def make_optimizer(params, learning_rate: float, compile: bool) -> torch.optim.Adam:
    """Adam with its step size held in a tensor (the schedule changes it in place, so a
    compiled update is not recompiled), built for a compiled or an eager gradient step."""
    return torch.optim.Adam(params, lr=torch.tensor(learning_rate), **_adam_flags(compile))


def load_optimizer_state(optim: torch.optim.Adam, state: dict, compile: bool) -> None:
    """Restores a saved Adam state into an optimizer for a compiled or an eager step (a
    resumed run may change --compile; the saved groups carry the old kernel's flags)."""
    optim.load_state_dict(state)
    for group in optim.param_groups:
        group.update(_adam_flags(compile))


def make_gradient_step(replicas, optim: torch.optim.Optimizer, max_grad_norm: float, compile: bool):
    """One PPO gradient step of every replica (`marl.replicas.Replicas`) on its minibatch
    (a TensorDict (K, M)): the loss's terms summed, backward, each replica's gradients clipped
    to a global norm of `max_grad_norm`, Adam. Returns each replica's loss terms (K,),
    detached. With `compile`, two functions go through torch.compile: the losses (their
    forward and, through AOTAutograd, their backward) and the update (clipping and Adam,
    fused). ``backward()`` and ``zero_grad`` stay outside, where Dynamo would otherwise split
    the step into more graphs, each with guards to check at every call."""
    losses = replicas.losses

    def update():
        replicas.clip_gradients(max_norm=max_grad_norm)
        optim.step()

    if compile:
        # Guards on tensors only: the step's other inputs (the modules, the loss's settings,
        # the number of replicas) never change within a run, and checking them cost ~0.2 ms a
        # call, four calls a step (a tenth of a step). What changes between steps is a tensor
        # (the learning rate, the critic's weight). Each run's compiled code is its own
        # (isolate_recompiles), so a second run in the process cannot pick up the first's.
        compiled = dict(options={"guard_filter_fn": torch.compiler.keep_tensor_guards_unsafe}, isolate_recompiles=True)
        losses, update = torch.compile(losses, **compiled), torch.compile(update, **compiled)

    def gradient_step(minibatches):
        optim.zero_grad(set_to_none=True)
        total, terms = losses(minibatches)
        total.backward()
        update()
        return terms

    return gradient_step


@torch.no_grad()
def policy_entropy(policy, data) -> float:
    """Mean entropy (nats) of the policy's action distribution over a batch (per swimmer in
    the decentralized modes); `policy` is the run's `marl.models.sampler` (its network
    unrolled: the actor's logits at a fraction of the cost of a vmapped actor)."""
    (key,) = policy.in_keys
    logits = policy.module.logits(data.get(key))
    return float(torch.distributions.Categorical(logits=logits).entropy().mean())


class EpisodeTracker:
    """Returns (in the paper's units) of finished training episodes; the moving average of
    the last 100 is the paper's learning curve (Fig. S1). Also counts terminations (episodes
    ended at a gap bound or in contact).

    Hand-written rather than TorchRL's `RewardSum` transform: RewardSum keeps its running
    sums in the collector's carried TensorDict, which a resumed run cannot restore, so the
    episodes in flight at a stop would be counted from the resume on; these sums are saved in
    last.pt and a resumed run's curve is the straight run's."""

    def __init__(self, n_envs: int, reward_scale: float):
        self.scale = reward_scale
        self.running = torch.zeros(n_envs, dtype=torch.float64)
        self.last = deque(maxlen=100)
        self.count = 0
        self.terminations = 0

    def update(self, data) -> None:
        reward = data["next", "reward"][..., 0].double() / self.scale  # [B, T], the paper's units
        done = data["next", "done"][..., 0].cpu().numpy()
        # Each system's running return at every step: what it carried in plus the rewards so far.
        total = self.running.cpu().numpy()[:, None] + np.cumsum(reward.cpu().numpy(), axis=1)
        b, t = np.nonzero(done)  # the episode ends, system by system, in time order
        ends = total[b, t]
        first = np.ones(len(b), bool)
        first[1:] = b[1:] != b[:-1]
        returns = ends - np.where(first, 0.0, np.roll(ends, 1))
        # Appended in the order the episodes ended (by step, then system), as a step loop would.
        self.last.extend(returns[np.lexsort((b, t))].tolist())
        self.count += len(returns)
        self.terminations += int(data["next", "terminated"][..., 0].sum())
        carried = np.zeros(len(total))
        last_of_system = np.ones(len(b), bool)
        last_of_system[:-1] = b[:-1] != b[1:]
        carried[b[last_of_system]] = ends[last_of_system]
        self.running = torch.from_numpy(total[:, -1] - carried)

    def state_dict(self) -> dict:
        return {"running": self.running.clone(), "last": list(self.last), "count": self.count, "terminations": self.terminations}

    def load_state_dict(self, s: dict) -> None:
        self.running = s["running"].clone()
        self.last = deque(s["last"], maxlen=100)
        self.count, self.terminations = s["count"], s["terminations"]

    def moving_average(self) -> float:
        return float(np.mean(self.last)) if self.last else float("nan")
