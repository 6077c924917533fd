"""IPPO: per-swimmer actors and per-swimmer critics, each on its swimmer's own observation
(de Witt et al. 2020), TorchRL's `IPPOLoss`."""

from __future__ import annotations

from marl.algorithms.decentralized import Decentralized


class Ippo(Decentralized):
    """Each swimmer's critic reads what its actor reads; the team reward is every swimmer's."""

    name = "ippo"
    centralized_critic = False

    @classmethod
    def check(cls, cfg) -> None:
        super().check(cfg)
        if cfg.critic_input != "state":
            raise ValueError(f"--critic-input {cfg.critic_input} sets ctde's critic; --mode ippo has its own")

    @classmethod
    def trains_at_any_length(cls, cfg) -> bool:
        return cls.any_length(cfg)  # the critic is then shared and reads what the actor reads

    def critic(self, obs_size: int):
        from tensordict.nn import TensorDictModule

        from marl import models
        from marl.torchrl_env import GROUP

        cfg, n = self.cfg, self.sc.n_swimmers
        enc = self.observation_encoder()[0]
        if self.any_length(cfg):  # one critic for every swimmer, defined at any length as the actor
            net = models.joint_mlp(enc, obs_size, 1, cfg.hidden)
        else:
            net = models.per_swimmer(enc, obs_size, 1, n, cfg.hidden)
        return TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "state_value")])

    def loss(self, actor, critic):
        from torchrl.objectives.multiagent import IPPOLoss

        return self.multi_agent_loss(IPPOLoss, actor, critic)
