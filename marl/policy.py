"""A trained run's policy for a plain PettingZoo loop: decentralized execution in the env itself.

    from marl.env import parallel_env
    from marl.evaluate import paper_start
    from marl.policy import load

    policy = load("runs/ctde-...", deterministic=True)
    env = parallel_env(**policy.env_config())
    observations, infos = env.reset(options=paper_start(policy.n_swimmers))
    while env.agents:
        actions = policy.act(observations, state=env.state())   # the state: centralized runs only
        observations, rewards, terminations, truncations, infos = env.step(actions)

In the decentralized modes (ctde, ippo) swimmer k's action is computed from swimmer k's own
observation only; the centralized mode (the paper's agent) needs the joint state and picks a
joint action, which `act` splits into the swimmers' codes. The policies are memoryless: each
action is a function of the current observation (or state) alone.

Chains of another length: a run whose actor acts at any length (``--share-actor true
--swimmer-index false``: one network reading only the swimmer's own observation) acts in a
chain of M swimmers, ``load(run, n_swimmers=M)``; any other run refuses, naming why.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from marl import _kernel, algorithms, joint, models
from marl.config import SwimmerConfig
from marl.layout import state_dim
from marl.run_folder import find_checkpoint, load_checkpoint, load_module_state
from marl.train_config import TrainConfig, config_from_dict, swimmer_config


def load_policy(path: Path, n_swimmers: int | None = None, sense_behind: str | None = None) -> tuple:
    """(actor, TrainConfig, SwimmerConfig) of a best.pt or last.pt, the actor built for a
    chain of `n_swimmers` (default the run's own) and the task config at that length, its
    swimmers sensing their neighbour behind as `sense_behind` says (default the run's own).
    A run whose actor is tied to its own length refuses another (ValueError saying why)."""
    ck = load_checkpoint(path)
    cfg = config_from_dict(ck["config"])
    algorithm = algorithms.get(cfg.mode)
    m = cfg.n_swimmers if n_swimmers is None else n_swimmers
    if n_swimmers is not None:
        check_length(cfg, m)  # an integer (not 3.0, not True) at which the actor acts
    cfg_m = dataclasses.replace(cfg, n_swimmers=m)
    sc = swimmer_config(cfg_m)
    if sense_behind is not None:
        if not algorithm.decentralized:
            raise ValueError(f"sense_behind {sense_behind!r} sets what each swimmer's own actor senses; a {cfg.mode} run's actor "
                             "reads the joint state, which holds every swimmer whatever the option")
        sc = dataclasses.replace(sc, sense_behind=sense_behind)
        _kernel.check_settings(m, **sc.kernel_kwargs())  # a bad name: ValueError naming it
    actor, _ = algorithm(cfg_m, sc).networks()
    load_module_state(actor, ck["actor"])
    actor.eval()
    return actor, cfg, sc


def check_length(cfg: TrainConfig, m: int) -> None:
    """Raises ValueError unless the run's actor acts in a chain of `m` swimmers."""
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 2 <= m <= 64:
        raise ValueError(f"n_swimmers must be an integer in [2, 64], got {m!r}")
    if m == cfg.n_swimmers or algorithms.get(cfg.mode).any_length(cfg):
        return
    why = ("its actor reads the joint state and picks joint actions of that many swimmers" if algorithms.get(cfg.mode).joint_action
           else "its actor reads a one-hot swimmer index" if cfg.share_actor
           else "each swimmer has its own actor network")
    raise ValueError(f"this run's policy was trained with {cfg.n_swimmers} swimmers and acts with that many only ({why}); "
                     f"a policy for any chain length is trained with --mode ctde|ippo --share-actor true --swimmer-index false")


class Policy:
    """The actor of a run, acting on the PettingZoo env's observation dicts."""

    def __init__(self, actor, cfg: TrainConfig, config: SwimmerConfig, deterministic: bool = True):
        self.actor, self.train_config, self.config = actor, cfg, config
        self.mode = cfg.mode
        self.algorithm = algorithms.get(cfg.mode)
        self.deterministic = bool(deterministic)
        self.n_swimmers = config.n_swimmers
        # The actor's network unrolled (`marl.models.sampler`): a step of a plain loop costs a
        # tenth of the TensorDict-wrapped actor's, and a network shared by the swimmers reads
        # any number of rows.
        self._logits = models.sampler(actor).module.logits

    @property
    def agents(self) -> list[str]:
        return [f"swimmer_{k}" for k in range(self.n_swimmers)]

    def env_config(self) -> dict:
        """Keyword arguments of `marl.env.parallel_env` for the task the policy acts in (the
        run's, at the policy's chain length)."""
        return dataclasses.asdict(self.config)

    def act(self, observations: dict, state=None) -> dict:
        """Each swimmer's action code (0 idle, 1 / 2 toggle arm 1 / 2) from the env's
        observation dict (every swimmer of the chain, ``swimmer_0`` ...); the centralized mode
        also needs ``state=env.state()`` (the others ignore it)."""
        if not isinstance(observations, dict):
            raise ValueError(f"observations must be the env's dict of agent -> observation, got {type(observations).__name__}")
        agents = self._agents_of(observations)
        n = len(agents)
        if self.algorithm.joint_action:
            if state is None:
                raise ValueError("a centralized policy acts on the joint state: call act(observations, state=env.state())")
            codes = joint.decode(np.int64(self._choose(_vector(state, (state_dim(n),), "state"))), n)
        else:
            # (N, obs): row k goes through swimmer k's own network (or the shared one) only.
            obs = np.stack([_vector(observations[a], (self.config.agent_obs_dim,), a) for a in agents])
            codes = self._choose(obs)
        return {a: int(codes[k]) for k, a in enumerate(agents)}

    def _agents_of(self, observations: dict) -> list[str]:
        """The swimmers of the observation dict, in order; a chain of another length than the
        policy's only where its actor acts at any length."""
        given = sorted(observations, key=str)
        if set(given) == set(self.agents):
            return self.agents
        n = len(given)
        chain = [f"swimmer_{k}" for k in range(n)]
        if set(given) != set(chain) or n < 2:
            missing = [a for a in self.agents if a not in observations]
            raise ValueError(f"observations lack {missing}: expected the keys {self.agents}, got {given}" if missing
                             else f"observations must name swimmer_0 ... swimmer_{{N-1}} of one chain, got {given}")
        check_length(self.train_config, n)  # a chain of another length: only an actor for any length acts in it
        return chain

    @torch.no_grad()
    def _choose(self, x: np.ndarray) -> np.ndarray:
        """The actor's choice for one input: the most likely action, or a sample of the
        actor's own distribution (Categorical over the logits)."""
        logits = self._logits(torch.from_numpy(x))
        if self.deterministic:
            return logits.argmax(-1).numpy()
        return torch.distributions.Categorical(logits=logits).sample().numpy()


def _vector(value, shape: tuple, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float32)
    if v.shape != shape or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected {shape[0]} finite numbers, got shape {v.shape}" + ("" if v.shape != shape else " with a non-finite entry"))
    return v


def load(run_dir, deterministic: bool = True, checkpoint: str | None = None, n_swimmers: int | None = None,
         threads: int | None = 1, sense_behind: str | None = None) -> Policy:
    """The policy of the run in `run_dir` (best.pt, or last.pt before its first evaluation;
    `checkpoint` names another file), for a chain of `n_swimmers` (default the run's; another
    length needs an actor that acts at any length). `deterministic` takes each swimmer's most
    likely action (as ``marl.evaluate --deterministic``); otherwise actions are sampled with
    torch's global generator (seed it with ``torch.manual_seed``). `threads` sets torch's
    threads (one-observation forwards are several times faster on one than on many; None
    leaves them as they are). `sense_behind` (all, head or none) replays the policy with other
    swimmers sensing their neighbour behind than it was trained with (`env_config` then says so)."""
    if threads is not None:
        torch.set_num_threads(threads)
    actor, cfg, config = load_policy(find_checkpoint(Path(run_dir), checkpoint), n_swimmers, sense_behind)
    return Policy(actor, cfg, config, deterministic)
