"""CTDE: centralized training, decentralized execution (MAPPO, Yu et al. 2022): per-swimmer
actors on their own observations, a critic on the joint state (or on a swimmer's
neighbourhood, at any chain length), TorchRL's `MAPPOLoss`."""

from __future__ import annotations

from marl.algorithms.decentralized import Decentralized

CRITIC_INPUTS = ("state", "neighbours")


class Mappo(Decentralized):
    """The critic reads the joint state (``critic_input="state"``: one value for the team, the
    centralized agent's critic) or the swimmer's neighbourhood (``"neighbours"``: its own observation and
    those of ``critic_reach`` swimmers on each side, with a flag for each that exists; one
    network shared by the swimmers, defined at any chain length). Within the reach the critic
    sees what no actor does, and a reach of N - 1 sees the whole chain of N."""

    name = "ctde"
    chain_default = True

    @classmethod
    def check(cls, cfg) -> None:
        super().check(cfg)
        if cfg.critic_input not in CRITIC_INPUTS:
            raise ValueError(f"--critic-input must be one of {list(CRITIC_INPUTS)}, got {cfg.critic_input!r}")

    @classmethod
    def trains_at_any_length(cls, cfg) -> bool:
        return cls.any_length(cfg) and cfg.critic_input == "neighbours"

    def env_transforms(self) -> list:
        from marl.torchrl_env import NeighbourObservations

        return [NeighbourObservations(self.cfg.critic_reach)] if self.cfg.critic_input == "neighbours" else []

    def critic(self, obs_size: int):
        from tensordict.nn import TensorDictModule
        from torch import nn

        from marl import models
        from marl.layout import state_dim, state_gap_columns
        from marl.torchrl_env import GROUP

        cfg, sc = self.cfg, self.sc
        if cfg.critic_input == "neighbours":  # defined at any length: no joint state
            R = cfg.critic_reach
            mlp = models.joint_mlp(nn.Identity(), (2 * R + 1) * obs_size + 2 * R, 1, cfg.hidden)
            net = models.NeighbourhoodValue(self.observation_encoder()[0], self.observation_encoder()[0], mlp, self.observation_size()[0])
            return TensorDictModule(net, in_keys=[(GROUP, "observation"), (GROUP, "neighbours")],
                                    out_keys=[(GROUP, "state_value")])
        n = sc.n_swimmers
        enc, extra = models.encoder(cfg.obs_encoding, state_gap_columns(n), sc.d_lower, sc.d_upper)
        n_state = state_dim(n) + extra
        net = models.SharedValue(models.joint_mlp(enc, n_state, 1, cfg.hidden), n)
        return TensorDictModule(net, in_keys=["state"], out_keys=[(GROUP, "state_value")])

    def loss(self, actor, critic):
        from torchrl.objectives.multiagent import MAPPOLoss

        return self.multi_agent_loss(MAPPOLoss, actor, critic)
