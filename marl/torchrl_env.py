"""The swimmer task as a batched TorchRL environment over the Rust core.

``SwimmerEnv(batch_size=B)`` steps B independent systems in one Rust call per step (GIL
released, spread over the cores). It is the same task as `marl.env.SwimmerParallelEnv`,
system for system: system i draws its resets from the core's ChaCha8 stream i of the seed, so
system 0 replays the PettingZoo env reset with the same seed. ``seed`` may also be a list of G
seeds for G equal groups of systems (system j of group g on stream j of seed g): each group
then replays a batch of its own, as the replicas of a replicated training run do.

Keys (TorchRL's multi-agent convention, group ``"swimmer"`` of N agents):

| key | shape | |
|---|---|---|
| ``("swimmer", "observation")`` | [B, N, D] float32 | per-swimmer observation (`marl.layout`: D = 4, + 4 with ``sense_neighbour_arms``, + 2 with ``sense_chain_ends``) |
| ``("swimmer", "action")`` | [B, N] int64 | per-swimmer action 0/1/2 (``joint_action=False``) |
| ``"action"`` | [B] int64 | joint action index, `marl.joint` order (``joint_action=True``) |
| ``("swimmer", "reward")`` | [B, N, 1] float32 | the team reward, for every swimmer |
| ``"reward"`` | [B, 1] float32 | the team reward |
| ``"state"`` | [B, 3N - 1] float32 | the joint state |
| ``"done"``, ``"terminated"``, ``"truncated"`` | [B, 1] bool | also under ``"swimmer"`` as [B, N, 1] |
| ``"displacement"`` | [B, N] float32 | each centroid's motion over the step |
| ``("swimmer", "neighbours")`` | [B, N, 2R (D + 1)] float32 | with `NeighbourObservations(R)` only: the observations of each swimmer's R neighbours on either side |

Resets are the TorchRL way: the env is reset where ``"_reset"`` (or ``("swimmer",
"_reset")``) is true; ``reset(TensorDict({"gaps": ..., "extended": ...}))`` is not offered,
use ``SwimmerEnv.reset_to(gaps, extended)`` for explicit starts of every system.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv

from marl import joint, torchrl_private
from marl.config import SwimmerConfig
from marl.env import check_seed, parse_reset_options
from marl.layout import state_dim, state_gap_columns

GROUP = "swimmer"


class SwimmerEnv(EnvBase):
    """B systems of N swimmers; keyword arguments are `SwimmerConfig` fields."""

    batch_locked = True

    def __init__(
        self,
        batch_size: int = 1,
        seed: int = 0,
        joint_action: bool = False,
        device: str | torch.device = "cpu",
        **config,
    ):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        seed = [check_seed(s) for s in seed] if isinstance(seed, (list, tuple)) else check_seed(seed)
        if not isinstance(joint_action, (bool, np.bool_)):
            raise ValueError(f"joint_action must be True or False, got {joint_action!r}")
        self.config = SwimmerConfig.from_kwargs(**config)
        _check_float32(self.config)
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.joint_action = bool(joint_action)
        self.n_swimmers = n = self.config.n_swimmers
        self._kernel = self.config.task_batch(batch_size, seed)
        self._pending_seed = seed
        self._pending_restore: dict | None = None
        B = batch_size
        dev = self.device
        self.observation_spec = Composite(
            {
                GROUP: Composite(
                    observation=Bounded(0.0, 1.0, shape=(B, n, self.config.agent_obs_dim), dtype=torch.float32, device=dev),
                    shape=(B, n),
                ),
                "state": Bounded(0.0, 1.0, shape=(B, state_dim(n)), dtype=torch.float32, device=dev),
                "displacement": Unbounded(shape=(B, n), dtype=torch.float32, device=dev),
            },
            shape=(B,),
        )
        if self.joint_action:
            self.action_spec = Composite(
                action=Categorical(joint.n_joint_actions(n), shape=(B,), dtype=torch.int64, device=dev), shape=(B,)
            )
        else:
            self.action_spec = Composite(
                {GROUP: Composite(action=Categorical(3, shape=(B, n), dtype=torch.int64, device=dev), shape=(B, n))},
                shape=(B,),
            )
        self.reward_spec = Composite(
            {
                GROUP: Composite(reward=Unbounded(shape=(B, n, 1), dtype=torch.float32, device=dev), shape=(B, n)),
                "reward": Unbounded(shape=(B, 1), dtype=torch.float32, device=dev),
            },
            shape=(B,),
        )
        flag = lambda shape: Categorical(2, shape=shape, dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            {
                GROUP: Composite(
                    done=flag((B, n, 1)), terminated=flag((B, n, 1)), truncated=flag((B, n, 1)), shape=(B, n)
                ),
                "done": flag((B, 1)),
                "terminated": flag((B, 1)),
                "truncated": flag((B, 1)),
            },
            shape=(B,),
        )

    # -- conversions --------------------------------------------------------------------
    def _output(self, terminated, truncated, obs, state, reward=None, displacement=None) -> TensorDict:
        """The tensordict of a reset (no reward) or a step, from the kernel's arrays."""
        B, n = self.batch_size[0], self.n_swimmers
        te = torch.from_numpy(terminated).unsqueeze(-1)
        tr = torch.from_numpy(truncated).unsqueeze(-1)
        done = te | tr
        per = (B, n, 1)  # the team's flags and reward, seen by every swimmer
        group = {
            "observation": torch.from_numpy(obs),
            "done": done.unsqueeze(-2).expand(per),
            "terminated": te.unsqueeze(-2).expand(per),
            "truncated": tr.unsqueeze(-2).expand(per),
        }
        root = {"state": torch.from_numpy(state), "done": done, "terminated": te, "truncated": tr}
        if displacement is None:
            root["displacement"] = torch.zeros(B, n)
        else:
            root["displacement"] = torch.from_numpy(displacement.astype(np.float32))
        if reward is not None:
            r = torch.from_numpy(reward.astype(np.float32)).unsqueeze(-1)
            root["reward"] = r
            group["reward"] = r.unsqueeze(-2).expand(per)
        dev = self.device
        if dev is not None and dev.type != "cpu":
            group = {k: v.to(dev) for k, v in group.items()}
            root = {k: v.to(dev) for k, v in root.items()}
        # Every entry above has its spec's shape, dtype and device: the unchecked constructor
        # is safe. The tensordicts carry the env's device (without one they would be moved to
        # it at every step).
        root[GROUP] = torchrl_private.unchecked_tensordict(group, torch.Size((B, n)), dev)
        return torchrl_private.unchecked_tensordict(root, self.batch_size, dev)

    # `_step` and `_reset` emit every done key of the spec in its final shape, so TorchRL's
    # pass that fills in missing ones has nothing to do.
    _complete_done = classmethod(torchrl_private.no_done_completion)

    def _reset_output(self) -> TensorDict:
        zeros = np.zeros(self.batch_size[0], bool)
        return self._output(zeros, zeros, *self._kernel.observe())

    # -- EnvBase ------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        mask = None
        if tensordict is not None:
            root = tensordict.get("_reset", None)
            group = tensordict.get((GROUP, "_reset"), None)
            if root is not None:
                mask = root.reshape(B, -1).any(-1)
            if group is not None:
                g = group.reshape(B, -1).any(-1)
                mask = g if mask is None else (mask | g)
        seed, self._pending_seed = self._pending_seed, None
        if self._pending_restore is not None and mask is None:
            # A full reset right after `restore_on_next_reset` continues a saved run.
            self._kernel.set_state(self._pending_restore)
            self._pending_restore = None
        else:
            self._kernel.reset(None if mask is None else mask.cpu().numpy().astype(bool), seed)
        return self._reset_output()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = "action" if self.joint_action else (GROUP, "action")
        a = tensordict.get(key, None)
        if a is None:
            raise ValueError(f"the tensordict has no action at {key!r} (joint_action={self.joint_action})")
        if a.dtype.is_floating_point or a.dtype == torch.bool:
            raise ValueError(f"actions must be an integer tensor, got dtype {a.dtype}")
        codes = np.ascontiguousarray(a.cpu().numpy().astype(np.int64, copy=False))
        # A joint action is decoded by the core (`marl.joint` order).
        res = self._kernel.step_joint(codes) if self.joint_action else self._kernel.step(codes)
        return self._output(res.terminated, res.truncated, res.observation, res.state, res.reward, res.displacement)

    def _set_seed(self, seed: int | None) -> None:
        # The next reset re-seeds every system (stream = index); later resets continue.
        if seed is not None:
            self._pending_seed = check_seed(seed)

    # -- extras -------------------------------------------------------------------------
    def reset_to(self, gaps=None, extended=None, seed: int | None = None, indices=None) -> TensorDictBase:
        """Resets the systems `indices` (default all) to explicit initial conditions (as
        `marl.env` reset options; what is not given is drawn) and returns the tensordict of
        every system, as after a reset (done flags false)."""
        ic = parse_reset_options({"gaps": gaps, "extended": extended}, self.n_swimmers)
        if seed is not None:
            seed = check_seed(seed)
        for i in self._indices(indices):
            self._kernel.reset_one(int(i), seed=seed, **ic)
        return self._reset_output()

    def _indices(self, indices) -> np.ndarray:
        """System indices from None (all), a bool mask (B,) or integers in [0, B)."""
        B = self.batch_size[0]
        if indices is None:
            return np.arange(B)
        idx = indices.cpu().numpy() if isinstance(indices, torch.Tensor) else np.asarray(indices)
        if idx.dtype == bool:
            if idx.shape != (B,):
                raise ValueError(f"a mask of indices must have shape ({B},), got {idx.shape}")
            return np.flatnonzero(idx)
        idx = idx.reshape(-1)
        if not np.issubdtype(idx.dtype, np.integer) or (idx.size and (idx.min() < 0 or idx.max() >= B)):
            raise ValueError(f"indices must be integers in [0, {B}) or a bool mask of shape ({B},), got {indices!r}")
        return idx

    def kernel_state(self) -> dict:
        """Everything that decides the systems' future (positions, arms, step counts and the
        generators), as numpy arrays: what a checkpoint saves."""
        return self._kernel.get_state()

    def restore_on_next_reset(self, state: dict) -> None:
        """Makes the next full reset restore `state` (from `kernel_state`) instead of drawing
        new episodes, so that a collector built on this env continues a saved run exactly."""
        self._pending_restore = dict(state)
        self._pending_seed = None

    def gaps(self) -> np.ndarray:
        """Current gaps (B, N-1) float64."""
        return self._kernel.gaps()

    def positions(self) -> np.ndarray:
        """Current sphere positions (B, N, 3, 3) float64."""
        return self._kernel.positions()


class TrainingBound(Transform):
    """Terminates a step whose largest gap reaches `bound` (in the paper's lengths): sets the
    root and per-swimmer ``terminated`` and ``done`` and replaces that step's reward by
    `r_terminate`, as the core does at d_upper. Place it before any reward scaling."""

    def __init__(self, bound: float, n_swimmers: int, d_lower: float, d_upper: float, r_terminate: float):
        super().__init__(in_keys=[], out_keys=[])
        if not d_lower < bound < d_upper:
            raise ValueError(f"the training bound must lie in (d_lower = {d_lower:g}, d_upper = {d_upper:g}), got {bound!r}")
        self.n, self.r_terminate = n_swimmers, float(r_terminate)
        self._columns = state_gap_columns(n_swimmers)
        self._scaled = (bound - d_lower) / (d_upper - d_lower)  # the state's gaps are scaled so

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        hit = (next_tensordict.get("state")[..., self._columns] >= self._scaled).any(-1, keepdim=True)
        hit &= ~next_tensordict.get("terminated")
        if not hit.any():
            return next_tensordict
        # The root's entries are [B, 1], the swimmers' [B, N, 1]: every swimmer shares the end.
        for prefix, mask in (((), hit), ((GROUP,), hit.unsqueeze(-2).expand(*hit.shape[:-1], self.n, 1))):
            reward = (*prefix, "reward")
            next_tensordict.set(reward, next_tensordict.get(reward).masked_fill(mask, self.r_terminate))
            for flag in ((*prefix, "terminated"), (*prefix, "done")):
                next_tensordict.set(flag, next_tensordict.get(flag) | mask)
        return next_tensordict


class NeighbourObservations(Transform):
    """Writes ``("swimmer", "neighbours")`` [B, N, 2R (D + 1)]: for swimmer k, the observations
    of swimmers k - R .. k - 1 and k + 1 .. k + R (each row's D entries, zeros past the chain's
    ends) and after each a flag, 1 where that neighbour exists. What a critic reads of a
    swimmer's neighbourhood (ctde's ``--critic-input neighbours``): its size depends on the
    reach R, not on the chain's length."""

    def __init__(self, reach: int):
        if isinstance(reach, bool) or not isinstance(reach, int) or reach < 1:
            raise ValueError(f"reach must be an integer >= 1, got {reach!r}")
        super().__init__(in_keys=[], out_keys=[])
        self.reach = reach

    def neighbours(self, obs: torch.Tensor) -> torch.Tensor:
        """(..., N, D) -> (..., N, 2R (D + 1))."""
        R, n = self.reach, obs.shape[-2]
        rows = torch.cat([obs, torch.ones_like(obs[..., :1])], -1)  # each row with its "exists" flag
        pad = rows.new_zeros(*rows.shape[:-2], R, rows.shape[-1])
        padded = torch.cat([pad, rows, pad], -2)
        return torch.cat([padded[..., R + o : R + o + n, :] for o in (*range(-R, 0), *range(1, R + 1))], -1)

    def _set(self, td: TensorDictBase) -> TensorDictBase:
        td.set((GROUP, "neighbours"), self.neighbours(td.get((GROUP, "observation"))))
        return td

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._set(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._set(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        obs = observation_spec[(GROUP, "observation")]
        shape = (*obs.shape[:-1], 2 * self.reach * (obs.shape[-1] + 1))
        observation_spec[(GROUP, "neighbours")] = Bounded(0.0, 1.0, shape=shape, dtype=torch.float32, device=obs.device)
        return observation_spec


def with_transforms(env: EnvBase, transforms: list) -> EnvBase:
    """The env with `transforms` appended, in turn (one TransformedEnv); `env` itself if none."""
    if not transforms:
        return env
    if isinstance(env, TransformedEnv):
        for t in transforms:
            env.append_transform(t)
        return env
    return TransformedEnv(env, Compose(*transforms))


_FLOAT32_MAX = float(np.finfo(np.float32).max)
_FLOAT32_TINY = float(np.finfo(np.float32).tiny)


def _check_float32(config: SwimmerConfig) -> None:
    """This env holds rewards and displacements as float32: refuse settings whose rewards
    would overflow to inf (penalties, or steps of lengths beyond 1e38) or whose displacements
    would vanish below float32's normal range (lengths below ~1e-30), which the float64
    PettingZoo env serves."""
    biggest = max(abs(config.r_soft), abs(config.r_terminate), config.n_swimmers * config.arm_extended)
    if not biggest <= _FLOAT32_MAX:
        raise ValueError(f"the rewards of these settings reach {biggest:.3g}, beyond float32 ({_FLOAT32_MAX:.3g}), "
                         "which the TorchRL env holds them in: smaller penalties or lengths (marl.env keeps float64)")
    smallest = 1e-6 * config.radius  # a displacement of a millionth of a radius must stay a normal float32
    if not smallest >= _FLOAT32_TINY:
        raise ValueError(f"radius = {config.radius:.3g} makes displacements smaller than float32 resolves "
                         f"(expected radius >= {_FLOAT32_TINY * 1e6:.3g}; marl.env keeps float64)")


def fold_swimmers(batch: TensorDictBase) -> TensorDictBase:
    """A batch (..., S) of a chain of N swimmers, whose every entry is per swimmer (the
    swimmer group's (..., S, N), and entries such as the advantage of shape (..., S, N, ...)),
    as one of (..., S * N) samples, each of one swimmer: every swimmer's step its own sample,
    a chain of one. Batches of chains of different lengths then pool into one (`torch.cat`),
    as a loss whose networks and terms read each swimmer's own entries (IPPO with a shared
    actor and critic) sees them: the same terms, the same mean. ValueError naming an entry
    that is not per swimmer (the joint state)."""
    group = batch.get(GROUP)
    lead, n = tuple(group.batch_size[:-1]), group.batch_size[-1]
    d = len(lead)
    folded = {}
    for key, value in batch.items():
        if key == GROUP:
            continue
        if value.shape[d : d + 1] != (n,):
            raise ValueError(f"only per-swimmer entries can be pooled over chain lengths; {key!r} has shape {tuple(value.shape)} "
                             f"(a batch of {lead}, {n} swimmers)")
        folded[key] = value.reshape(*lead[:-1], lead[-1] * n, 1, *value.shape[d + 1 :])
    folded[GROUP] = group.reshape(*lead[:-1], lead[-1] * n).unsqueeze(-1)
    return TensorDict(folded, batch_size=(*lead[:-1], lead[-1] * n), device=batch.device)


def training_env(configs: list, m: int, algorithm) -> tuple:
    """(the kernel's env, the transformed env a collector steps) of the replicas of `configs`
    (`marl.train_config.TrainConfig`s, the same settings but the seed) in chains of `m`
    swimmers, with the training task's transforms (`TrainingBound` at ``train_gap_bound``,
    TorchRL's `RewardScaling` at ``reward_scale``) and those of the networks of `algorithm`
    (its `env_transforms`): replica r steps systems r*E .. (r+1)*E - 1, drawing its resets
    from its own seed (at another length than the run's own, a stream of its own derived from
    that seed). Training episodes last ``train_episode_steps``; evaluation keeps the paper's."""
    from torchrl.envs import RewardScaling

    from marl.train_config import swimmer_config

    cfg = configs[0]
    sc = swimmer_config(cfg, m)
    seeds = [c.seed if m == cfg.n_swimmers else int(np.random.SeedSequence([c.seed, m]).generate_state(1, np.uint64)[0] >> 1) for c in configs]
    env_kwargs = {**dataclasses.asdict(sc), "max_steps": cfg.train_episode_steps}
    base_env = SwimmerEnv(batch_size=len(configs) * cfg.n_envs, seed=seeds, joint_action=algorithm.joint_action, **env_kwargs)
    transforms = []  # one TransformedEnv over the base, its transforms in turn
    if cfg.train_gap_bound:  # before the scaling: the bound's reward is the paper's r_terminate
        transforms.append(TrainingBound(cfg.train_gap_bound, m, sc.d_lower, sc.d_upper, sc.r_terminate))
    if cfg.reward_scale != 1.0:
        transforms.append(RewardScaling(0.0, cfg.reward_scale, in_keys=list(base_env.reward_keys)))
    return base_env, with_transforms(with_transforms(base_env, transforms), algorithm.env_transforms())
