"""PPO for the swimmer task: the paper's centralized agent, CTDE (MAPPO) and IPPO.

    python -m marl.train --mode centralized            # the paper's agent (joint actions)
    python -m marl.train --mode ctde                   # per-swimmer actors, critic on the joint state
    python -m marl.train --mode ippo                   # per-swimmer actors and critics
    python -m marl.train --preset paper ...            # exactly Table 1 of the paper
    python -m marl.train --resume RUN_DIR [--total-steps N]

Every `TrainConfig` field is a flag (``--learning-rate 3e-4``, ``--hidden 128,128,64``, ...).
A run folder (``--out``, default ``runs/<mode>-<timestamp>``) holds config.json, metrics.csv,
eval.csv, TensorBoard events under tb/, last.pt (everything needed to resume) and best.pt (the
best evaluated policy), each written atomically. The loop is TorchRL's: a `Collector` over
the batched Rust env, GAE under no_grad, epochs x minibatches of `ClipPPOLoss` (centralized)
or `MAPPOLoss` / `IPPOLoss`, a clipped Adam step; the loss and the update are compiled with
torch.compile unless ``--compile false``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import logging
import math
import os
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.envs import RewardScaling, TransformedEnv
from torchrl.objectives import ClipPPOLoss, ValueEstimators
from torchrl.objectives.multiagent import IPPOLoss, MAPPOLoss

from marl import models
from marl.cli import ArgumentParser
from marl.config import SwimmerConfig
from marl.evaluate import rollout, summarize
from marl.io import atomic_write_bytes, atomic_write_text, remove_stale_temps
from marl.shaping import PotentialShaping
from marl.torchrl_env import GROUP, SwimmerEnv


class _NoProfilerNotes(logging.Filter):
    """TorchRL's losses mark their forward with torch.profiler.record_function, which
    torch.compile ignores with a one-time note that lands in the middle of the progress bar."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "will be ignored" not in record.getMessage()


logging.getLogger("torch._dynamo.variables.ctx_manager").addFilter(_NoProfilerNotes())


@dataclass
class TrainConfig:
    """Everything a run depends on. Defaults are this project's preset ("default"); the
    paper's Table 1 is ``--preset paper``."""

    mode: str = "centralized"
    """centralized (joint actions, the paper), ctde (MAPPO) or ippo."""
    preset: str = "default"
    """default or paper: the base values that explicit flags then override."""
    total_steps: int = 6_000_000
    """Environment steps (frames) of the run (the paper ran about 1e7 and kept its best
    snapshot, at 5.4e6)."""
    seed: int = 0
    """Seeds torch and the environments."""
    device: str = "cpu"
    """cpu or cuda (the networks; the physics runs on the CPU)."""
    n_swimmers: int = 2
    """Swimmers per system."""
    learning_rate: float = 3e-4
    """Adam step size (Table 1: 1e-4); the start value under --lr-schedule linear."""
    lr_schedule: str = "linear"
    """constant (Table 1) or linear: the step size falls linearly from learning_rate to 0 at
    total_steps (set at each update; a resumed run with a new total_steps follows the new line)."""
    steps_per_update: int = 16384
    """Environment steps collected per PPO update (Table 1)."""
    minibatch_size: int = 256
    """Samples per gradient step (Table 1)."""
    epochs: int = 10
    """Passes over each batch (Table 1)."""
    gamma: float = 0.9997
    """Discount (Table 1)."""
    clip_coef: float = 0.2
    """PPO ratio clip (Table 1)."""
    hidden: tuple = (128, 128, 64)
    """Hidden layers of the actor and of the critic (Table 1)."""
    gae_lambda: float = 0.95
    """GAE lambda of the advantages (not in Table 1; Stable-Baselines3's default)."""
    value_lambda: float = 0.99
    """Lambda of the critic's targets (TD(lambda) returns, TorchRL's GAE value target); when it
    differs from gae_lambda a second GAE pass computes them. A larger one propagates the value
    of the far future to the critic faster."""
    ent_coef: float = 0.0
    """Entropy bonus weight (not in Table 1; SB3's default)."""
    vf_coef: float = 0.5
    """Critic loss weight (SB3's default)."""
    max_grad_norm: float = 0.5
    """Gradient norm clip (SB3's default)."""
    n_envs: int = 64
    """Systems stepped in parallel; steps_per_update / n_envs steps each per update."""
    obs_encoding: str = "rbf"
    """raw (the env's observation) or rbf (plus radial-basis features of the gaps)."""
    reward_scale: float = 0.05
    """Training rewards are multiplied by this (TorchRL's RewardScaling); returns of ~300 in
    the paper's units otherwise swamp the critic. Evaluation always uses the paper's reward."""
    shaping_coef: float = 0.0
    """Potential-based shaping toward small gaps (`marl.shaping`), in the paper's reward units
    per unit of scaled gap; 0 turns it off. Leaves the optimal policy unchanged."""
    train_episode_steps: int = 1024
    """Training episodes are truncated (bootstrapped, not terminated) after this many steps
    so that the random resets keep visiting every gap; the task and its evaluation keep the
    paper's 16,384. A truncation that bootstraps leaves the optimal policy unchanged."""
    reset_gap_low: float = 6.0
    """Random resets draw gaps from [reset_gap_low, reset_gap_high)."""
    reset_gap_high: float = 30.0
    """Upper end of the reset gaps."""
    sense_neighbour_arms: bool = False
    """ctde / ippo: each swimmer's actor (and ippo critic) also senses its neighbours' arm
    states (`SwimmerConfig.sense_neighbour_arms`)."""
    eval_every: int = 200_000
    """Environment steps between evaluations (the paper: 2e5)."""
    eval_steps: int = 4096
    """Steps of each evaluation replay from the paper's start."""
    eval_episodes: int = 8
    """Stochastic evaluation replays (run as one batch)."""
    threads: int = 1
    """CPU threads of torch and of the Rust kernel's pool (RAYON_NUM_THREADS, when set, wins
    for the kernel). One is within 3 % of two on a quiet 2-core machine and does not collapse
    when other runs share it; all threads did (159 - 760 against 9.3 k env steps/s)."""
    compile: bool = True
    """Compile each gradient step (loss, backward, clipping, Adam) with torch.compile: about
    a third faster on a CPU, after a warm-up of some seconds. Changes nothing that is learned
    beyond float rounding."""


PRESETS = {
    # Table 1 of the paper as far as it goes; one environment as in a plain PPO script.
    "paper": {"learning_rate": 1e-4, "lr_schedule": "constant", "total_steps": 10_000_000, "value_lambda": 0.95, "n_envs": 1, "obs_encoding": "raw", "reward_scale": 1.0, "train_episode_steps": 16384},
    "default": {},
}

# Settings that describe how much to run rather than what is learned: a resumed run may change them.
RESUMABLE = {"total_steps", "device", "compile", "threads"}


def config_from_dict(saved: dict) -> TrainConfig:
    """The TrainConfig of a saved run (config.json or a checkpoint's "config")."""
    saved = dict(saved)
    saved.setdefault("value_lambda", saved.get("gae_lambda", TrainConfig.gae_lambda))  # runs from before the field
    return TrainConfig(**{k: (tuple(v) if k == "hidden" else v) for k, v in saved.items()})


def _fields():
    return {f.name: f for f in dataclasses.fields(TrainConfig)}


def parse_args(argv: list[str] | None) -> tuple[TrainConfig, Path | None, Path | None]:
    ap = ArgumentParser(prog="python -m marl.train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=None, help="run folder (default runs/<mode>-<timestamp>)")
    ap.add_argument("--resume", type=Path, default=None, help="continue the run in this folder")
    docs = _docs()
    for name, f in _fields().items():
        flag = "--" + name.replace("_", "-")
        ap.add_argument(flag, dest=name, default=None, help=f"{docs.get(name, '')} (default {f.default!r})")
    args = ap.parse_args(argv)
    given = {k: v for k, v in vars(args).items() if k in _fields() and v is not None}
    try:
        if args.resume is not None:
            cfg = config_from_dict(json.loads((args.resume / "config.json").read_text()))
            bad = sorted(set(given) - RESUMABLE)
            if bad:
                raise ValueError(f"a resumed run keeps its settings; only {sorted(RESUMABLE)} may change, got {bad}")
            cfg = dataclasses.replace(cfg, **{k: _convert(k, v) for k, v in given.items()})
        else:
            preset = given.get("preset", "default")
            if preset not in PRESETS:
                raise ValueError(f"--preset must be one of {sorted(PRESETS)}, got {preset!r}")
            base = {k: v for k, v in PRESETS[preset].items()}
            base.update({k: _convert(k, v) for k, v in given.items()})
            cfg = TrainConfig(**base)
        validate(cfg)
    except FileNotFoundError as e:
        ap.error(f"--resume {args.resume}: {e.strerror}: {e.filename}")
    except ValueError as e:
        ap.error(str(e))
    return cfg, args.out, args.resume


def _docs() -> dict:
    """Field docstrings (the string literal under each field) for --help."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(TrainConfig))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = b.value.value
    return docs


def _convert(name: str, value):
    f = _fields()[name]
    kind = type(f.default)
    if not isinstance(value, str):
        return value
    try:
        if kind is bool:
            low = value.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if name == "hidden":
            return tuple(int(v) for v in value.split(","))
        if kind is int:
            v = float(value)
            if not v.is_integer():
                raise ValueError
            return int(v)
        if kind is float:
            return float(value)
    except ValueError:
        expected = "integers like 128,128,64" if name == "hidden" else "true or false" if kind is bool else kind.__name__
        raise ValueError(f"--{name.replace('_', '-')} expects {expected}, got {value!r}") from None
    return value


def validate(cfg: TrainConfig) -> None:
    """Raises ValueError naming the first bad setting."""
    if cfg.mode not in models.MODES:
        raise ValueError(f"--mode must be one of {list(models.MODES)}, got {cfg.mode!r}")
    for name in ("total_steps", "steps_per_update", "minibatch_size", "epochs", "n_envs", "n_swimmers", "eval_every", "eval_steps", "eval_episodes", "train_episode_steps", "threads"):
        v = getattr(cfg, name)
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be a positive integer, got {v!r}")
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or not 0 <= cfg.seed < 2**63:
        raise ValueError(f"--seed must be an integer in [0, 2**63), got {cfg.seed!r}")
    if cfg.n_swimmers < 2:
        raise ValueError(f"--n-swimmers must be >= 2 for a cooperative task, got {cfg.n_swimmers}")
    if cfg.steps_per_update % cfg.n_envs:
        raise ValueError(f"--steps-per-update ({cfg.steps_per_update}) must be a multiple of --n-envs ({cfg.n_envs})")
    if cfg.minibatch_size > cfg.steps_per_update:
        raise ValueError(f"--minibatch-size ({cfg.minibatch_size}) exceeds --steps-per-update ({cfg.steps_per_update})")
    for name, lo, hi in (("learning_rate", 0, math.inf), ("gamma", 0, 1), ("gae_lambda", 0, 1), ("value_lambda", 0, 1), ("clip_coef", 0, math.inf), ("max_grad_norm", 0, math.inf)):
        v = getattr(cfg, name)
        if not (lo < v <= hi) or not math.isfinite(v):
            raise ValueError(f"--{name.replace('_', '-')} must lie in ({lo}, {hi}], got {v!r}")
    if not (math.isfinite(cfg.shaping_coef) and cfg.shaping_coef >= 0):
        raise ValueError(f"--shaping-coef must be a finite number >= 0, got {cfg.shaping_coef!r}")
    if not (math.isfinite(cfg.reward_scale) and cfg.reward_scale > 0):
        raise ValueError(f"--reward-scale must be a positive number, got {cfg.reward_scale!r}")
    for name in ("ent_coef", "vf_coef"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v!r}")
    if not cfg.hidden or any(h < 1 for h in cfg.hidden):
        raise ValueError(f"--hidden must list positive layer sizes, got {cfg.hidden!r}")
    if cfg.lr_schedule not in ("constant", "linear"):
        raise ValueError(f"--lr-schedule must be 'constant' or 'linear', got {cfg.lr_schedule!r}")
    if not isinstance(cfg.compile, bool):
        raise ValueError(f"--compile must be true or false, got {cfg.compile!r}")
    if cfg.obs_encoding not in ("raw", "rbf"):
        raise ValueError(f"--obs-encoding must be 'raw' or 'rbf', got {cfg.obs_encoding!r}")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {cfg.device}: no CUDA device is available here")
    if not (cfg.device == "cpu" or cfg.device.startswith("cuda")):
        raise ValueError(f"--device must be cpu or cuda[:N], got {cfg.device!r}")
    swimmer_config(cfg)  # the env settings are checked by the core


def swimmer_config(cfg: TrainConfig) -> SwimmerConfig:
    """The environment of a run: the paper's task, with the run's reset range."""
    sc = SwimmerConfig(n_swimmers=cfg.n_swimmers, reset_gap_low=cfg.reset_gap_low, reset_gap_high=cfg.reset_gap_high,
                       sense_neighbour_arms=cfg.sense_neighbour_arms)
    sc.task_batch(1, 0)  # raises ValueError on inconsistent settings
    return sc


def build_loss(cfg: TrainConfig, actor, critic):
    # functional=False: the networks are used as they are (no parameter swapping), which
    # halves the cost of a minibatch of these small networks.
    common = dict(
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
    if cfg.mode == "centralized":
        loss = ClipPPOLoss(actor, critic, **common)
    else:
        cls = MAPPOLoss if cfg.mode == "ctde" else IPPOLoss
        loss = cls(actor, critic, **common)
        loss.set_keys(
            action=(GROUP, "action"),
            sample_log_prob=(GROUP, "action_log_prob"),
            value=(GROUP, "state_value"),
            reward=(GROUP, "reward"),
            done=(GROUP, "done"),
            terminated=(GROUP, "terminated"),
        )
    return loss


def make_estimator(loss, cfg: TrainConfig):
    """The loss's GAE (advantages with gae_lambda) and, when value_lambda differs, a second
    TorchRL GAE on the same keys whose value targets replace the first's. Returns a function
    that writes advantages and value targets into a batch (call it under no_grad)."""
    if cfg.value_lambda != cfg.gae_lambda:
        # Called second: the critic's values are already in the batch (skip_existing).
        loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.value_lambda, skip_existing=True)
        targets = loss.value_estimator
    else:
        targets = None
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda)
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


def learning_rate(cfg: TrainConfig, frames: int) -> float:
    """Adam's step size for the update that starts after `frames` environment steps."""
    if cfg.lr_schedule == "constant":
        return cfg.learning_rate
    return cfg.learning_rate * max(0.0, 1.0 - frames / cfg.total_steps)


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


def make_update(optim: torch.optim.Optimizer, max_grad_norm: float, compile: bool):
    """The update after a backward pass: global gradient-norm clipping and the optimizer's
    step, fused into one kernel by torch.compile when `compile`."""
    params = [p for g in optim.param_groups for p in g["params"]]

    def update():
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm, foreach=True)
        optim.step()

    return torch.compile(update) if compile else update


def make_gradient_step(loss, optim: torch.optim.Optimizer, max_grad_norm: float, compile: bool):
    """One PPO gradient step on a minibatch: the loss's terms summed, backward, global
    gradient-norm clipping, Adam. Returns the loss's outputs (detached). With `compile`, two
    functions go through torch.compile: the loss (its forward and, through AOTAutograd, its
    backward) and the update (clipping and Adam, fused). ``backward()`` and ``zero_grad``
    stay outside, where Dynamo would otherwise split the step into more graphs, each with
    guards to check at every call."""

    def losses(mb):
        out = loss(mb)
        total = out["loss_objective"] + out["loss_critic"]
        if "loss_entropy" in out.keys():
            total = total + out["loss_entropy"]
        return total, out.detach()

    if compile:
        losses = torch.compile(losses)
    update = make_update(optim, max_grad_norm, compile)

    def gradient_step(mb):
        optim.zero_grad(set_to_none=True)
        total, out = losses(mb)
        total.backward()
        update()
        return out

    return gradient_step


@torch.no_grad()
def policy_entropy(actor, data) -> float:
    """Mean entropy (nats) of the policy's action distribution over a batch (per swimmer in
    the decentralized modes)."""
    return float(actor.get_dist(data).entropy().mean())


class EpisodeTracker:
    """Returns (in the paper's units) of finished training episodes; the moving average of
    the last 100 is the paper's learning curve (Fig. S1). Also counts terminations (episodes
    ended at a gap bound or in contact)."""

    def __init__(self, n_envs: int, reward_scale: float):
        self.scale = reward_scale
        self.running = torch.zeros(n_envs, dtype=torch.float64)
        self.last = deque(maxlen=100)
        self.count = 0
        self.terminations = 0

    def update(self, data, mode: str) -> None:
        reward = data["next", "reward"][..., 0].double() / self.scale  # [B, T], the paper's units
        shaping = data.get(("next", "shaping"), None)
        if shaping is not None:
            reward = reward - shaping[..., 0].double()
        done = data["next", "done"][..., 0]
        terminated = data["next", "terminated"][..., 0]
        for t in range(reward.shape[1]):
            self.running += reward[:, t]
            ended = done[:, t]
            if ended.any():
                for i in torch.nonzero(ended).flatten().tolist():
                    self.last.append(float(self.running[i]))
                    self.count += 1
                self.terminations += int(terminated[:, t].sum())
                self.running[ended] = 0.0

    def state_dict(self) -> dict:
        return {"running": self.running.clone(), "last": list(self.last), "count": self.count, "terminations": self.terminations}

    def load_state_dict(self, s: dict) -> None:
        self.running = s["running"].clone()
        self.last = deque(s["last"], maxlen=100)
        self.count, self.terminations = s["count"], s["terminations"]

    def moving_average(self) -> float:
        return float(np.mean(self.last)) if self.last else float("nan")


def evaluate_policy(actor, cfg: TrainConfig, sc: SwimmerConfig, index: int) -> dict:
    """Deterministic and stochastic replays from the paper's start, on their own RNG so that
    evaluating does not change the training run."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed * 100_003 + index)
        det = summarize(rollout(actor, cfg.mode, sc, cfg.eval_steps, True), sc)
        sto = rollout(actor, cfg.mode, sc, cfg.eval_steps, False, batch=cfg.eval_episodes)
    returns = sto["reward"].sum(0)
    ratios = sto["displacement"].mean(-1).sum(0) / np.maximum(sto["alive"].sum(0), 1) / det["single_displacement_per_step"]
    return {
        "det_return": det["return"],
        "det_ratio_to_single": det["ratio_to_single"],
        "det_gap_min": det["gap_min"],
        "det_gap_max": det["gap_max"],
        "det_lag": det.get("lag"),
        "det_switch_step": det["switch_step"],
        "det_steps": det["steps"],
        "stoch_return_mean": float(returns.mean()),
        "stoch_ratio_mean": float(ratios.mean()),
    }


def _plain(obj):
    """`obj` with numpy arrays as tensors and numpy scalars as Python numbers: what
    ``torch.load(weights_only=True)`` reads back without running any pickled code."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return tuple(_plain(v) for v in obj)
    if isinstance(obj, (list, deque)):
        return [_plain(v) for v in obj]
    return obj


def _save(path: Path, obj) -> None:
    buf = io.BytesIO()
    torch.save(_plain(obj), buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    """A best.pt or last.pt, read with ``weights_only=True``: a run folder is data, and a
    checkpoint that would run code when unpickled is refused (ValueError)."""
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as e:  # torch raises UnpicklingError (or others) for what it refuses
        raise ValueError(
            f"{path} is not a checkpoint this version reads safely (tensors, numbers, strings, lists "
            f"and dicts only; checkpoints from before this rule held pickled numpy arrays): {e}"
        ) from None
    if "env" in ck:
        ck["env"] = {k: v.numpy() for k, v in ck["env"].items()}
    return ck


def _write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    keys = list(rows[0])
    for r in rows[1:]:
        keys += [k for k in r if k not in keys]
    out = io.StringIO()
    w = csv.DictWriter(out, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, out.getvalue())


def load_policy(path: Path):
    """(actor, mode, SwimmerConfig) from a best.pt or last.pt of a run."""
    ck = load_checkpoint(path)
    cfg = config_from_dict(ck["config"])
    sc = swimmer_config(cfg)
    actor, _ = models.build(cfg.mode, cfg.n_swimmers, cfg.hidden, cfg.obs_encoding, sc.d_lower, sc.d_upper, sc.agent_obs_dim)
    actor.load_state_dict(ck["actor"])
    actor.eval()
    return actor, cfg.mode, sc


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: bool = True) -> dict:
    """Runs (or continues) one training run in `run_dir`; returns the last metrics row."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    run_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(run_dir)  # left by a run killed (kill -9) during a write
    # Before the kernel's pool starts (the first env builds the step table on it).
    os.environ.setdefault("RAYON_NUM_THREADS", str(cfg.threads))
    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    sc = swimmer_config(cfg)
    torch.manual_seed(cfg.seed)
    env_kwargs = {**dataclasses.asdict(sc), "max_steps": cfg.train_episode_steps}
    base_env = SwimmerEnv(batch_size=cfg.n_envs, seed=cfg.seed, joint_action=(cfg.mode == "centralized"), **env_kwargs)
    env = base_env
    if cfg.shaping_coef:
        env = TransformedEnv(env, PotentialShaping(cfg.shaping_coef, cfg.gamma, cfg.n_swimmers))
    if cfg.reward_scale != 1.0:
        env = TransformedEnv(env, RewardScaling(0.0, cfg.reward_scale, in_keys=list(base_env.reward_keys)))
    actor, critic = models.build(cfg.mode, cfg.n_swimmers, cfg.hidden, cfg.obs_encoding, sc.d_lower, sc.d_upper, sc.agent_obs_dim)
    actor, critic = actor.to(device), critic.to(device)
    loss = build_loss(cfg, actor, critic).to(device)
    estimate = make_estimator(loss, cfg)
    params = list(loss.parameters())
    # The loss reads these from a minibatch once advantages are in (no "next" entries).
    ks = loss.tensor_keys
    minibatch_keys = [k for k in loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
    minibatch_keys += [ks.advantage, ks.value_target, ks.value]
    optim = make_optimizer(params, cfg.learning_rate, cfg.compile)
    gradient_step = make_gradient_step(loss, optim, cfg.max_grad_norm, cfg.compile)
    tracker = EpisodeTracker(cfg.n_envs, cfg.reward_scale)
    metrics, evals = [], []
    frames, updates, best, elapsed = 0, 0, -math.inf, 0.0
    ck = None
    if resume:
        ck = load_checkpoint(run_dir / "last.pt", map_location=device)
        actor.load_state_dict(ck["actor"])
        critic.load_state_dict(ck["critic"])
        load_optimizer_state(optim, ck["optim"], cfg.compile)
        tracker.load_state_dict(ck["tracker"])
        frames, updates, best, elapsed = ck["frames"], ck["updates"], ck["best"], ck["elapsed"]
        metrics, evals = ck["metrics"], ck["evals"]
        base_env.restore_on_next_reset(ck["env"])
    else:
        atomic_write_text(run_dir / "config.json", json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
    remaining = cfg.total_steps - frames
    if remaining <= 0:
        print(f"{run_dir} is complete at {frames} steps (--total-steps {cfg.total_steps}); "
              f"resume with a larger --total-steps to continue", file=sys.stderr)
        return metrics[-1] if metrics else {}
    if remaining % cfg.steps_per_update:
        end = frames + math.ceil(remaining / cfg.steps_per_update) * cfg.steps_per_update
        print(f"note: updates are whole ({cfg.steps_per_update} steps): the run stops at {end} steps, "
              f"not {cfg.total_steps}", file=sys.stderr)
    collector = Collector(
        env, actor, frames_per_batch=cfg.steps_per_update, total_frames=-1, device=device, auto_register_policy_transforms=False
    )
    if ck is not None:
        torch.set_rng_state(ck["torch_rng"])
    # A resumed run drops the events logged after its checkpoint (step `frames` itself was
    # saved with it and stays).
    writer = SummaryWriter(str(run_dir / "tb"), purge_step=frames + 1 if resume else None)
    bar = tqdm(total=cfg.total_steps, initial=frames, unit="step", disable=not progress, dynamic_ncols=True)
    n_updates = math.ceil(cfg.total_steps / cfg.steps_per_update)
    last_row: dict = metrics[-1] if metrics else {}
    try:
        t_batch = time.perf_counter()
        for data in collector:
            t_collect = time.perf_counter() - t_batch
            t0 = time.perf_counter()
            tracker.update(data, cfg.mode)
            lr = learning_rate(cfg, frames)
            for group in optim.param_groups:
                group["lr"].fill_(lr)
            with torch.no_grad():
                estimate(data)
            # Only what the loss reads travels into the minibatches.
            flat = data.reshape(-1).select(*minibatch_keys, strict=False)
            stats = []
            for _ in range(cfg.epochs):
                # One gather per epoch; the minibatches are slices (views) of it.
                shuffled = flat[torch.randperm(flat.shape[0], device=device)]
                for start in range(0, flat.shape[0] - cfg.minibatch_size + 1, cfg.minibatch_size):
                    stats.append(gradient_step(shuffled[start : start + cfg.minibatch_size]))
            frames += flat.shape[0]
            updates += 1
            t_train = time.perf_counter() - t0
            elapsed += t_collect + t_train
            s = torch.stack(stats)
            mean = lambda k: float(s[k].float().mean()) if k in s.keys() else float("nan")
            row = {
                "frames": frames,
                "updates": updates,
                "time_s": round(elapsed, 3),
                "perf/env_steps_per_s": flat.shape[0] / (t_collect + t_train),
                "perf/collect_steps_per_s": flat.shape[0] / max(t_collect, 1e-9),
                "charts/episodic_reward_ma100": tracker.moving_average(),
                "charts/learning_rate": lr,
                "charts/episodes": tracker.count,
                "charts/terminations": tracker.terminations,
                "losses/policy": mean("loss_objective"),
                "losses/value": mean("loss_critic"),
                "losses/entropy": policy_entropy(actor, flat),
                "losses/approx_kl": mean("kl_approx"),
                "losses/clip_fraction": mean("clip_fraction"),
                "losses/explained_variance": mean("explained_variance"),
            }
            prev_evals = (frames - flat.shape[0]) // cfg.eval_every
            if frames // cfg.eval_every > prev_evals or frames >= cfg.total_steps:
                ev = evaluate_policy(actor, cfg, sc, len(evals))
                ev = {"frames": frames, **ev}
                evals.append(ev)
                score = ev["det_return"]
                if score > best:
                    best = score
                    _save(run_dir / "best.pt", {"config": dataclasses.asdict(cfg), "actor": actor.state_dict(), "frames": frames, "eval": ev})
                for k, v in ev.items():
                    if k != "frames" and isinstance(v, (int, float)) and v is not None:
                        writer.add_scalar(f"eval/{k}", v, frames)
                bar.set_postfix(ratio=f"{ev['det_ratio_to_single']:.3f}", lag=ev["det_lag"], refresh=False)
                _write_csv(run_dir / "eval.csv", evals)
            for k, v in row.items():
                if "/" in k:
                    writer.add_scalar(k, v, frames)
            metrics.append(row)
            last_row = row
            _write_csv(run_dir / "metrics.csv", metrics)
            _save(
                run_dir / "last.pt",
                {
                    "config": dataclasses.asdict(cfg),
                    "actor": actor.state_dict(),
                    "critic": critic.state_dict(),
                    "optim": optim.state_dict(),
                    "tracker": tracker.state_dict(),
                    "env": base_env.kernel_state(),
                    "torch_rng": torch.get_rng_state(),
                    "frames": frames,
                    "updates": updates,
                    "best": best,
                    "elapsed": elapsed,
                    "metrics": metrics,
                    "evals": evals,
                },
            )
            writer.flush()
            bar.update(flat.shape[0])
            bar.set_description(f"{cfg.mode} {updates}/{n_updates} {row['perf/env_steps_per_s']:.0f} steps/s")
            if frames >= cfg.total_steps:
                break
            t_batch = time.perf_counter()
    finally:
        bar.close()
        writer.close()
        collector.shutdown()
    return last_row


class Stopped(KeyboardInterrupt):
    """A run stopped by a signal other than SIGINT (SIGTERM): handled like Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _interrupt(signum, frame):
    raise Stopped(signum)


def main(argv: list[str] | None = None) -> int:
    cfg, out, resume = parse_args(argv)
    if resume is not None:
        run_dir = resume
        if not (run_dir / "last.pt").is_file():
            print(f"error: {run_dir} has no last.pt to resume from", file=sys.stderr)
            return 2
    else:
        run_dir = out or Path("runs") / f"{cfg.mode}-{time.strftime('%Y%m%d-%H%M%S')}"
        if (run_dir / "last.pt").exists():
            print(f"error: {run_dir} already holds a run; use --resume {run_dir} or another --out", file=sys.stderr)
            return 2
    print(f"run folder: {run_dir}", file=sys.stderr)
    # SIGTERM (a scheduler's preemption, `kill`) stops a run like Ctrl-C: after the last
    # complete update, resumable. (Background jobs of a script ignore SIGINT, so this is
    # also the way to stop those.)
    # The binding loads numpy's C API on its first array; a KeyboardInterrupt raised inside
    # that import would reach Rust as a failed import. Load it before a signal can arrive.
    from marl import _kernel

    _kernel.Swimmers(np.full((1, 1), 12.0), np.ones((1, 2, 2), bool), tabulate=False).gaps()
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        row = train(cfg, run_dir, resume=resume is not None)
    except KeyboardInterrupt as e:
        if (run_dir / "last.pt").exists():
            print(f"\ninterrupted; continue with: python -m marl.train --resume {run_dir}", file=sys.stderr)
        else:
            print("\ninterrupted before the first update: nothing was saved to resume, start the run again", file=sys.stderr)
        # The shell's convention for a process ended by a signal: 128 + its number (130, 143).
        return 128 + getattr(e, "signum", signal.SIGINT)
    print(json.dumps({"run_dir": str(run_dir), **row}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
