"""CTDE: centralized training, decentralized execution (MAPPO, Yu et al. 2022): per-swimmer
actors on their own observations, a critic on the joint state (or on a swimmer's
neighbourhood, at any chain length), TorchRL's `MAPPOLoss`."""

from __future__ import annotations

from marl.algorithms.decentralized import Decentralized

CRITIC_INPUTS = ("state", "state+obs", "neighbours")


class Mappo(Decentralized):
    """The critic reads the joint state (``critic_input="state"``: one value for the team, the
    centralized agent's critic), MAPPO's agent-specific global state (``"state+obs"``: the
    joint state, the swimmer's own observation and its one-hot index, one network shared by
    the swimmers) or the swimmer's neighbourhood (``"neighbours"``: its own observation and
    those of ``critic_reach`` swimmers on each side, with a flag for each that exists; one
    network shared by the swimmers, defined at any chain length). Within the reach the critic
    sees what no actor does, and a reach of N - 1 sees the whole chain of N."""

    name = "ctde"

    @classmethod
    def check(cls, cfg) -> None:
        super().check(cfg)
        if cfg.critic_input not in CRITIC_INPUTS:
            raise ValueError(f"--critic-input must be one of {list(CRITIC_INPUTS)}, got {cfg.critic_input!r}")
        if cfg.own_credit and cfg.critic_input == "state":
            raise ValueError(f"--own-credit {cfg.own_credit:g} gives each swimmer a return of its own, which the team's "
                             "one value cannot learn: add --critic-input state+obs or neighbours")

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
            return TensorDictModule(models.normalized(net, cfg.value_norm), in_keys=[(GROUP, "observation"), (GROUP, "neighbours")],
                                    out_keys=[(GROUP, "state_value")])
        n = sc.n_swimmers
        enc, extra = models.encoder(cfg.obs_encoding, state_gap_columns(n), sc.d_lower, sc.d_upper)
        n_state = state_dim(n) + extra
        if cfg.critic_input == "state+obs":
            mlp = models.agents_mlp(n_state + obs_size + n, 1, n, cfg.hidden, share=True)
            net = models.normalized(models.AgentSpecificState(enc, self.observation_encoder()[0], mlp, n), cfg.value_norm)
            return TensorDictModule(net, in_keys=["state", (GROUP, "observation")], out_keys=[(GROUP, "state_value")])
        net = models.SharedValue(models.normalized(models.joint_mlp(enc, n_state, 1, cfg.hidden), cfg.value_norm), n)
        return TensorDictModule(net, in_keys=["state"], out_keys=[(GROUP, "state_value")])

    def loss(self, actor, critic):
        from torchrl.objectives.multiagent import MAPPOLoss

        return self.multi_agent_loss(MAPPOLoss, actor, critic)
