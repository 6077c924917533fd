"""What every training mode answers for `marl.train`, `marl.evaluate` and `marl.policy`."""

from __future__ import annotations

from typing import ClassVar


class Algorithm:
    """One training mode: its networks, its loss, its policies for collection and evaluation,
    and what it logs. Built from the run's `TrainConfig` and its task's `SwimmerConfig`.

    Subclasses set the class attributes and implement `networks` and `loss`; `check` refuses
    the options the mode has no use for. The networks follow TorchRL's keys: the joint state
    at ``"state"``, each swimmer's observation at ``("swimmer", "observation")``, and the
    actor writes its logits, its action and the action's log-probability."""

    name: ClassVar[str]
    joint_action: ClassVar[bool] = False
    """The env's action is one joint action of all swimmers (else one action per swimmer)."""
    decentralized: ClassVar[bool] = True
    """Each swimmer's action comes from its own observation only (the execution is
    decentralized); otherwise the actor reads the joint state."""
    centralized_critic: ClassVar[bool] = True
    """The critic reads the joint state (BenchMARL's `has_centralized_critic`)."""
    chain_default: ClassVar[bool] = False
    """Left out, --preset is chain for this mode at three or more swimmers (the chain curriculum)."""

    def __init__(self, cfg, sc):
        """`cfg`: the run's `marl.train_config.TrainConfig`; `sc`: its task's `marl.config.SwimmerConfig`."""
        self.cfg, self.sc = cfg, sc

    @classmethod
    def check(cls, cfg) -> None:
        """Raises ValueError, naming the command-line flag, for settings this mode cannot
        train with. Light: no torch."""

    @classmethod
    def any_length(cls, cfg) -> bool:
        """Whether a trained actor acts in a chain of any length (its input and parameters do
        not depend on the number of swimmers), so that it can run at another N."""
        return False

    @classmethod
    def trains_at_any_length(cls, cfg) -> bool:
        """Whether the actor and the critic are both defined at any length, so that one run
        can train them on chains of several lengths at once (``--train-lengths``) and pool
        the swimmers' samples: each sample is then one swimmer's step, whose loss reads that
        swimmer's own entries only."""
        return False

    def env_transforms(self) -> list:
        """TorchRL transforms the training env appends for this mode's networks, after its
        own (the reward's): entries its critic reads that the
        env does not write."""
        return []

    def networks(self):
        """(actor, critic): a TorchRL `ProbabilisticActor` and a value `TensorDictModule`,
        freshly initialized from torch's generator."""
        raise NotImplementedError

    def loss(self, actor, critic):
        """The TorchRL loss module that trains them, its keys set for this mode's batches."""
        raise NotImplementedError

    def collection_policy(self, actor):
        """The policy the collector runs: the actor's draws at a fraction of its cost
        (`marl.models.sampler`)."""
        from marl import models

        return models.sampler(actor)

    def evaluation_policy(self, actor):
        """The deterministic policy the evaluations replay (the actor's most likely action)."""
        from marl import models

        return models.sampler(actor, deterministic=True)

    def logs(self, policy, batch) -> dict:
        """What an update logs beside the loss's terms, on its batch (flat, with the loss's
        inputs): the policy's mean entropy per decision (per swimmer in the decentralized
        modes), in nats."""
        from marl.ppo import policy_entropy

        return {"losses/entropy": policy_entropy(policy, batch)}
