"""A training run's settings: `TrainConfig` (every field a flag of ``python -m marl.train``), the
presets, their validation, and the command line that builds them.

Each field's docstring is its ``--help`` text. The command line is argparse over the
dataclass rather than tyro: tyro's error panels run to a dozen lines, where a mistake here
prints one line naming it (`marl.cli`), and its flags would change the documented syntax
(``--hidden 128,128,64``, ``--compile false``). `swimmer_config` gives the environment a run
trains on (the paper's task with the run's reset range).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from marl import models
from marl.cli import ArgumentParser
from marl.config import SwimmerConfig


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
    d_soft: float = SwimmerConfig.d_soft
    """The task's soft bound (`SwimmerConfig.d_soft`): below this gap the reward is r_soft
    instead of the displacement. --d-soft 5 (= d_lower) removes it, the paper's ablation."""
    sense_neighbour_arms: bool = True
    """ctde / ippo: each swimmer's actor (and ippo critic) also senses its neighbours' arm
    states (`SwimmerConfig.sense_neighbour_arms`; the env's own default is off). On by
    default: with it ctde reaches the centralized agent's lag-3 gait (ratio >= 1.2 in 4 of 5
    seeds), without it ctde stays on the plateau or swims in phase (docs/RESULTS.md). The
    centralized agent reads the joint state, which holds every arm anyway: it learns the same
    either way."""
    obs_frames: int = 1
    """ctde / ippo: each swimmer's actor (and ippo critic) reads its last k observations,
    stacked by TorchRL's CatFrames (padded at an episode's start with its first one); 1 is
    memoryless. A resumed run restarts the histories at the resume."""
    share_actor: bool = False
    """ctde / ippo: one actor network for every swimmer, which also reads a one-hot swimmer
    index (MAPPO's parameter sharing); off: each swimmer its own network."""
    critic_input: str = "state"
    """ctde's critic: state (the joint state, one value for the team) or state+obs (MAPPO's
    agent-specific global state: the joint state, the swimmer's own observation and index,
    one network shared by the swimmers)."""
    value_norm: bool = False
    """The critic predicts returns normalized by their running mean and standard deviation
    (MAPPO's ValueNorm, `marl.models.ValueNorm`)."""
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
    saved.setdefault("sense_neighbour_arms", False)  # runs from before the field: the paper's observation
    saved.setdefault("d_soft", SwimmerConfig.d_soft)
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
        ap.add_argument(flag, dest=name, default=None, help=f"{docs.get(name, '')} (default {f.default!r})".replace("%", "%%"))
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
    for name in ("total_steps", "steps_per_update", "minibatch_size", "epochs", "n_envs", "n_swimmers", "obs_frames", "eval_every", "eval_steps", "eval_episodes", "train_episode_steps", "threads"):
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
    models.check_options(cfg.mode, cfg.obs_frames, cfg.share_actor, cfg.critic_input)
    for name in ("share_actor", "value_norm", "sense_neighbour_arms"):
        if not isinstance(getattr(cfg, name), bool):
            raise ValueError(f"--{name.replace('_', '-')} must be true or false, got {getattr(cfg, name)!r}")
    if cfg.obs_encoding not in ("raw", "rbf"):
        raise ValueError(f"--obs-encoding must be 'raw' or 'rbf', got {cfg.obs_encoding!r}")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {cfg.device}: no CUDA device is available here")
    if not (cfg.device == "cpu" or cfg.device.startswith("cuda")):
        raise ValueError(f"--device must be cpu or cuda[:N], got {cfg.device!r}")
    swimmer_config(cfg)  # the env settings are checked by the core


def swimmer_config(cfg: TrainConfig) -> SwimmerConfig:
    """The environment of a run: the paper's task, with the run's reset range, soft bound and
    sensing."""
    sc = SwimmerConfig(n_swimmers=cfg.n_swimmers, reset_gap_low=cfg.reset_gap_low, reset_gap_high=cfg.reset_gap_high,
                       d_soft=cfg.d_soft, sense_neighbour_arms=cfg.sense_neighbour_arms)
    sc.task_batch(1, 0)  # raises ValueError on inconsistent settings
    return sc
