"""The paper's agent: one actor on the joint state choosing one of the 3^N - 1 joint actions
(`marl.joint`'s order), one critic on the joint state, TorchRL's `ClipPPOLoss`."""

from __future__ import annotations

from marl.algorithms.base import Algorithm


class Centralized(Algorithm):
    """One policy over the joint state and the joint actions (Liu et al. 2023)."""

    name = "centralized"
    joint_action = True
    decentralized = False

    @classmethod
    def check(cls, cfg) -> None:
        if cfg.critic_input != "state":
            raise ValueError(f"--critic-input {cfg.critic_input} sets ctde's critic; --mode centralized has its own")
        if cfg.share_actor:
            raise ValueError("--share-actor applies to the per-swimmer actors of ctde and ippo; --mode centralized reads the joint state")

    def networks(self):
        import torch
        from tensordict.nn import TensorDictModule
        from torchrl.modules import ProbabilisticActor, ValueOperator

        from marl import joint, models
        from marl.layout import state_dim, state_gap_columns

        cfg, sc = self.cfg, self.sc
        n = sc.n_swimmers
        # An encoder each (they hold constant buffers only): modules shared between the actor
        # and the critic would be swapped twice in a replicated run.
        encoder = lambda: models.encoder(cfg.obs_encoding, state_gap_columns(n), sc.d_lower, sc.d_upper)
        enc, extra = encoder()
        n_in = state_dim(n) + extra
        net = models.joint_mlp(enc, n_in, joint.n_joint_actions(n), cfg.hidden)
        actor = ProbabilisticActor(
            TensorDictModule(net, in_keys=["state"], out_keys=["logits"]),
            in_keys=["logits"],
            out_keys=["action"],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
        )
        critic = ValueOperator(models.joint_mlp(encoder()[0], n_in, 1, cfg.hidden), in_keys=["state"])
        return actor, critic

    def loss(self, actor, critic):
        from torchrl.objectives import ClipPPOLoss

        from marl.ppo import loss_settings

        return ClipPPOLoss(actor, critic, **loss_settings(self.cfg))
