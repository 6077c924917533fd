"""What the decentralized modes (ctde, ippo) share: per-swimmer actors on each swimmer's own
observation, with their own parameters or one network for
every swimmer, and the multi-agent keys of their losses."""

from __future__ import annotations

from marl.algorithms.base import Algorithm


class Decentralized(Algorithm):
    """A per-swimmer actor with 3 logits per swimmer. ``share_actor``: one network for every
    swimmer, which with ``swimmer_index`` also reads a one-hot swimmer index (MAPPO's
    parameter sharing) and without it reads only the swimmer's own observation, so that the
    same policy acts in a chain of any length."""

    joint_action = False
    decentralized = True

    @classmethod
    def check(cls, cfg) -> None:
        if not cfg.share_actor and not cfg.swimmer_index:
            raise ValueError("--swimmer-index false applies to a shared actor: add --share-actor true")

    @classmethod
    def any_length(cls, cfg) -> bool:
        return cfg.share_actor and not cfg.swimmer_index

    def observation_size(self) -> tuple[int, list[int]]:
        """Length of an actor's input (a swimmer's observation) and where its gaps are."""
        layout = self.sc.layout
        return layout.dim, list(layout.gap_columns)

    def networks(self):
        import torch
        from tensordict.nn import TensorDictModule
        from torchrl.modules import ProbabilisticActor

        from marl import models
        from marl.torchrl_env import GROUP

        cfg, sc = self.cfg, self.sc
        dim, gaps = self.observation_size()
        enc, extra = self.observation_encoder()
        n = sc.n_swimmers
        if self.any_length(cfg):
            net = models.joint_mlp(enc, dim + extra, 3, cfg.hidden)  # one MLP, applied to each swimmer's row
        else:
            net = models.per_swimmer(enc, dim + extra, 3, n, cfg.hidden, share=cfg.share_actor)
        actor = ProbabilisticActor(
            TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "logits")]),
            in_keys={"logits": (GROUP, "logits")},
            out_keys=[(GROUP, "action")],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
            log_prob_key=(GROUP, "action_log_prob"),
        )
        return actor, self.critic(dim + extra)

    def observation_encoder(self):
        """(encoder, features it adds) of a swimmer's observation; a new module at each call
        (they hold constant buffers only): modules shared between the actor and the critic
        would be swapped twice in a replicated run."""
        from marl import models

        _, gaps = self.observation_size()
        return models.encoder(self.cfg.obs_encoding, gaps, self.sc.d_lower, self.sc.d_upper)

    def critic(self, obs_size: int):
        """The value network, given the size of the actor's encoded input."""
        raise NotImplementedError

    def multi_agent_loss(self, cls, actor, critic):
        """A TorchRL multi-agent PPO loss with the keys of the swimmer group."""
        from marl.ppo import loss_settings
        from marl.torchrl_env import GROUP

        loss = cls(actor, critic, **loss_settings(self.cfg))
        loss.set_keys(
            action=(GROUP, "action"),
            sample_log_prob=(GROUP, "action_log_prob"),
            value=(GROUP, "state_value"),
            reward=(GROUP, "reward"),
            done=(GROUP, "done"),
            terminated=(GROUP, "terminated"),
        )
        return loss
