"""A trained run's policy for a plain PettingZoo loop: decentralized execution in the env itself.

    from marl.env import parallel_env
    from marl.evaluate import paper_start
    from marl.policy import load

    policy = load("runs/ctde-...", deterministic=True)
    env = parallel_env(**policy.env_config())
    observations, infos = env.reset(options=paper_start(policy.n_swimmers))
    policy.reset()                                   # at each episode start
    while env.agents:
        actions = policy.act(observations)           # centralized runs: act(observations, state=env.state())
        observations, rewards, terminations, truncations, infos = env.step(actions)

In the decentralized modes (ctde, ippo) swimmer k's action is computed from swimmer k's own
observation only (its actor has its own parameters and sees nothing else); the centralized
mode (the paper's agent) needs the joint state and picks a joint action, which `act` splits
into the swimmers' codes. ``reset()`` clears whatever the policy remembers of the episode
(an actor trained with ``--obs-frames k`` reads each swimmer's last k observations, which
the policy keeps per swimmer; at an episode's start they are its first observation repeated,
as TorchRL's `CatFrames` pads them in training).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from marl import joint
from marl.config import SwimmerConfig
from marl.run_folder import find_checkpoint, load_policy


class Policy:
    """The actor of a run, acting on the PettingZoo env's observation dicts."""

    def __init__(self, actor, mode: str, config: SwimmerConfig, deterministic: bool = True):
        self.actor, self.mode, self.config = actor, mode, config
        self.deterministic = bool(deterministic)
        self.n_swimmers = config.n_swimmers
        # The network that gives the logits (the actor's first module, without its
        # TensorDict wrapping: a step of a plain loop costs a tenth of the wrapped one's).
        self._logits = actor.module[0].module
        self.agents = [f"swimmer_{k}" for k in range(self.n_swimmers)]
        self.frames = int(getattr(actor, "obs_frames", 1))
        self._history: np.ndarray | None = None  # (N, frames, obs), the newest last

    def env_config(self) -> dict:
        """Keyword arguments of `marl.env.parallel_env` for the task the run trained on."""
        return dataclasses.asdict(self.config)

    def reset(self) -> None:
        """Starts a new episode: forgets what the policy remembers of the last one."""
        self._history = None

    def act(self, observations: dict, state=None) -> dict:
        """Each swimmer's action code (0 idle, 1 / 2 toggle arm 1 / 2) from the env's
        observation dict; the centralized mode also needs ``state=env.state()``."""
        if self.mode == "centralized":
            if state is None:
                raise ValueError("a centralized policy acts on the joint state: call act(observations, state=env.state())")
            self._get(observations, self.agents[0])
            j = self._choose(_vector(state, (3 * self.n_swimmers - 1,), "state"))
            codes = joint.decode(np.int64(j), self.n_swimmers)
        else:
            # (N, obs): row k goes through swimmer k's own network only.
            obs = np.stack([_vector(self._get(observations, a), (self.config.agent_obs_dim,), a) for a in self.agents])
            codes = self._choose(self._remember(obs))
        return {a: int(codes[k]) for k, a in enumerate(self.agents)}

    def _remember(self, obs: np.ndarray) -> np.ndarray:
        """(N, obs) -> (N, frames x obs): each swimmer's own last observations, oldest first."""
        if self.frames == 1:
            return obs
        if self._history is None:
            self._history = np.repeat(obs[:, None], self.frames, axis=1)
        else:
            self._history = np.concatenate([self._history[:, 1:], obs[:, None]], axis=1)
        return self._history.reshape(len(obs), -1)

    @torch.no_grad()
    def _choose(self, x: np.ndarray) -> np.ndarray:
        """The actor's choice for one input: the most likely action, or a sample of the
        actor's own distribution (Categorical over the logits)."""
        logits = self._logits(torch.from_numpy(x))
        if self.deterministic:
            return logits.argmax(-1).numpy()
        return torch.distributions.Categorical(logits=logits).sample().numpy()

    def _get(self, observations: dict, agent: str):
        if not isinstance(observations, dict):
            raise ValueError(f"observations must be the env's dict of agent -> observation, got {type(observations).__name__}")
        if agent not in observations:
            raise ValueError(f"observations lack {agent!r}: expected the keys {self.agents}, got {sorted(observations)}")
        return observations[agent]


def _vector(value, shape: tuple, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float32)
    if v.shape != shape or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected {shape[0]} finite numbers, got shape {v.shape}" + ("" if v.shape != shape else " with a non-finite entry"))
    return v


def load(run_dir, deterministic: bool = True, checkpoint: str | None = None) -> Policy:
    """The policy of the run in `run_dir` (best.pt, or last.pt before its first evaluation;
    `checkpoint` names another file). `deterministic` takes each swimmer's most likely
    action (as ``marl.evaluate --deterministic``); otherwise actions are sampled with torch's
    global generator (seed it with ``torch.manual_seed``)."""
    actor, mode, config = load_policy(find_checkpoint(Path(run_dir), checkpoint))
    return Policy(actor, mode, config, deterministic)
