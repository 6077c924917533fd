"""A training run's settings: `TrainConfig` (every field a flag of ``python -m marl.train``), the
presets, their validation, and the command line that builds them.

Each field's docstring says what it does; `SUMMARY` is its ``--help`` line, by group (`GROUPS`).
`swimmer_config` gives the environment a run trains on (the paper's task with the run's reset
range and sensing). Reading and checking
settings needs neither torch nor the trainer: a run folder's config.json is data.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import numbers
import time
from dataclasses import dataclass
from pathlib import Path

from marl import algorithms
from marl.cli import ArgumentParser
from marl.config import SwimmerConfig


@dataclass
class TrainConfig:
    """Everything a run depends on. Defaults are this project's preset ("default"); the
    paper's Table 1 is ``--preset paper``."""

    mode: str = "centralized"
    """centralized (joint actions, the paper), ctde (MAPPO) or ippo (`marl.algorithms`)."""
    preset: str = "default"
    """default, paper or chain: the base values that explicit flags then override. Left
    out, chain for --mode ctde at --n-swimmers 3 or more (`chain_preset`), default otherwise."""
    total_steps: int = 6_000_000
    """Environment steps (frames) of the run (the paper ran about 1e7 and kept its best
    snapshot, at 5.4e6)."""
    seed: int = 0
    """Seeds torch and the environments."""
    device: str = "cpu"
    """cpu or cuda (the networks; the physics runs on the CPU)."""
    n_swimmers: int = 2
    """Swimmers per system (with --train-lengths: the run's own length, at which
    `marl.policy.load` and `marl.evaluate` act by default)."""
    train_lengths: tuple = ()
    """Chain lengths trained on together, such as 2,3,4: one actor learns on chains of every
    length at once, each length its own n_envs systems and steps_per_update steps per update,
    their swimmers' samples pooled in the minibatches; evaluations replay every length, and
    best.pt is the policy of the best mean ratio over them, each counted for the share of
    the replay it lasted (a chain that loses a swimmer early counts that much less; or, with
    --best-by own, the best at n_swimmers alone). Needs an actor and a critic defined at any
    length (--mode ippo --share-actor true --swimmer-index false) and must hold n_swimmers;
    empty: n_swimmers alone."""
    best_by: str = "mean"
    """What picks best.pt in a run of several --train-lengths: mean (the mean over the
    lengths above, for a policy meant for any length) or own (the run's own length's
    deterministic return, as a run of that length alone picks it: for a run trained on
    several lengths for chains of --n-swimmers). A run of one length picks by its return
    either way."""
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
    train_episode_steps: int = 1024
    """Training episodes are truncated (bootstrapped, not terminated) after this many steps
    so that the random resets keep visiting every gap; the task and its evaluation keep the
    paper's 16,384. A truncation that bootstraps leaves the optimal policy unchanged."""
    train_gap_bound: float = 0.0
    """Training episodes also end, terminated with r_terminate as at d_upper, once a gap
    reaches this bound (`marl.torchrl_env.TrainingBound`), so that losing a swimmer costs its
    future within a training episode; 0 keeps the paper's d_upper alone. Must lie in
    (reset_gap_high, d_upper). Evaluation always keeps the paper's task."""
    reset_gap_low: float = SwimmerConfig.reset_gap_low
    """Random resets draw gaps from [reset_gap_low, reset_gap_high)."""
    reset_gap_high: float = SwimmerConfig.reset_gap_high
    """Upper end of the reset gaps."""
    reset_start_share: float = SwimmerConfig.reset_start_share
    """Share of the training resets that are the paper's evaluation start (every arm extended,
    every gap 20) instead of a draw from the reset range (`SwimmerConfig.reset_start_share`);
    in [0, 1], 0 off. There a decentralized policy's most likely actions can all wait, which its
    sampled actions leave within a few steps and its deterministic replay never does."""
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
    sense_chain_ends: bool = SwimmerConfig.sense_chain_ends
    """ctde / ippo: each swimmer also senses whether it has a neighbour behind and ahead
    (`SwimmerConfig.sense_chain_ends`): its place in the chain at any chain length."""
    share_actor: bool = False
    """ctde / ippo: one actor network for every swimmer, which also reads a one-hot swimmer
    index (MAPPO's parameter sharing); off: each swimmer its own network."""
    swimmer_index: bool = True
    """ctde / ippo with --share-actor true: the shared actor reads a one-hot swimmer index;
    false: only the swimmer's own observation, so that the policy acts in a chain of any
    length (`marl.policy.load` then runs it at another N; ippo's critic is shared alike)."""
    init_actor: str = ""
    """A run folder (its best.pt) or a checkpoint whose actor starts this run's: a curriculum,
    such as a pair's policy continued in a chain of three. "{seed}" in it is the run's seed,
    so that each of --seeds starts from its own (experiments/starts/anyn-pair-s{seed}). The
    actor must have this run's actor settings and act at any length (--share-actor true
    --swimmer-index false) or have been trained at this N; a ctde actor may start an ippo run
    and back (one network; the critic starts afresh)."""
    pair_candidates: int = 0
    """The chain curriculum (`marl.curriculum`; --preset chain: 4): before the run, train
    this many centralized pair agents (6e6 steps each, seeds derived from the run's), replay
    every chain of --n-swimmers that they make pairwise (the head from one agent, the other
    swimmers from another) from the paper's start, distil the best into the run's actor
    (`marl.distill`, on the run's training lengths) and start the run's PPO from it. In
    RUN/curriculum; --resume continues it. For ctde and ippo with the student's actor
    (--share-actor true --swimmer-index false --sense-chain-ends true --sense-neighbour-arms
    true) and no --init-actor. 0: off."""
    pair_steps: int = 6_000_000
    """Steps of each pair candidate of --pair-candidates (the centralized agent's default run;
    the candidates also take this run's --n-envs, --steps-per-update and --minibatch-size)."""
    critic_warmup_steps: int = 0
    """Steps at the run's start in which only the critic learns: the actor acts (its samples
    are the batches) but its loss terms are left out of every gradient step, so it stays
    exactly as it started; its Adam moments start afresh at the first update after. For a run
    that continues an actor (--init-actor) with a fresh critic, whose first advantages would
    otherwise be noise. 0: off; less than --total-steps."""
    critic_input: str = "state"
    """ctde's critic: state (the joint state, one value for the team) or neighbours (the
    swimmer's own observation and those of its --critic-reach neighbours on each side, one
    network shared by the swimmers: defined at any chain length, so that ctde trains with
    --train-lengths)."""
    critic_reach: int = 2
    """ctde with --critic-input neighbours: how many swimmers on each side of a swimmer its
    critic reads (`marl.torchrl_env.NeighbourObservations`)."""
    eval_every: int = 200_000
    """Environment steps between evaluations (the paper: 2e5)."""
    eval_steps: int = 4096
    """Steps of each evaluation replay from the paper's start."""
    eval_episodes: int = 8
    """Stochastic evaluation replays (run as one batch)."""
    threads: int = 1
    """CPU threads of torch and of the Rust kernel's pool (RAYON_NUM_THREADS, when set, wins
    for the kernel). Runs side by side should each get one (docs/RESULTS.md)."""
    compile: bool = True
    """Compile each gradient step (loss, backward, clipping, Adam) with torch.compile, after a
    warm-up of some seconds. Changes nothing that is learned beyond float rounding."""


PRESETS = {
    # Table 1 of the paper as far as it goes; one environment as in a plain PPO script.
    "paper": {"learning_rate": 1e-4, "lr_schedule": "constant", "total_steps": 10_000_000, "value_lambda": 0.95, "n_envs": 1, "obs_encoding": "raw", "reward_scale": 1.0, "train_episode_steps": 16384},
    "default": {},
    "chain": None,  # depends on the chain's length: chain_preset
}


def chain_preset(n_swimmers: int) -> dict:
    """ctde's defaults for a chain of `n_swimmers` >= 3 (``--preset chain``): the chain
    curriculum's start (`marl.curriculum`: four centralized pair candidates, the best chain
    they make, distilled) and PPO from it that keeps it, measured in docs/RESULTS.md ("The
    chain curriculum"). One actor for every swimmer, defined at any chain length, trained on
    chains of 2, 3 and 4 swimmers (those up to `n_swimmers`) and of `n_swimmers`, best.pt
    picked at `n_swimmers`; a critic on each swimmer's neighbourhood; a critic warm-up that
    leaves the start as it is for 3e5 steps, then two epochs per update (more drive a started
    actor into standing still); resets with gaps to 21 (a twentieth at the paper's start) and
    training episodes that end once a gap reaches 26; no soft band (d_soft 5, the paper's
    ablation: the band pays a stroke in place that a chain's optimum takes instead of
    swimming). Evaluations replay whole episodes."""
    return {
        "pair_candidates": 4, "train_lengths": tuple(sorted({m for m in (2, 3, 4) if m < n_swimmers} | {n_swimmers})),
        "best_by": "own", "share_actor": True, "swimmer_index": False, "sense_chain_ends": True, "sense_neighbour_arms": True,
        "critic_input": "neighbours", "critic_warmup_steps": 300_000, "epochs": 2, "reset_gap_high": 21.0,
        "train_gap_bound": 26.0, "reset_start_share": 0.05, "d_soft": 5.0, "total_steps": 1_000_000, "eval_every": 300_000,
        "eval_steps": 16384, "eval_episodes": 1,
    }


def preset_values(preset: str, mode: str, n_swimmers: int) -> dict:
    """The base values of `preset` for a run of `mode` at `n_swimmers` ("auto": chain for
    ctde at N >= 3, default otherwise); ValueError for chain at fewer than three."""
    if preset == "auto":
        preset = "chain" if algorithms.get(mode).chain_default and n_swimmers >= 3 else "default"
    if preset not in PRESETS:
        raise ValueError(f"--preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if preset != "chain":
        return {**PRESETS[preset], "preset": preset}
    if n_swimmers < 3:
        raise ValueError(f"--preset chain sets the defaults of chains of three or more swimmers, got --n-swimmers {n_swimmers}")
    return {**chain_preset(n_swimmers), "preset": preset}

# Settings that describe how much to run rather than what is learned: a resumed run may change them.
RESUMABLE = {"total_steps", "device", "compile", "threads"}


def changed_settings(saved: dict, now: dict, where: tuple = ("there", "here")) -> list[str]:
    """The settings outside RESUMABLE in which two runs' configs (`dataclasses.asdict` of
    TrainConfigs) differ, each as "key: <saved> where[0], <now> where[1]"."""
    return [f"{k}: {saved[k]!r} {where[0]}, {v!r} {where[1]}" for k, v in now.items() if k not in RESUMABLE and saved[k] != v]


ADDED_FIELDS = {"value_lambda": None, "sense_neighbour_arms": False, "d_soft": SwimmerConfig.d_soft, "sense_chain_ends": False,
                "swimmer_index": True, "init_actor": "", "train_gap_bound": 0.0, "train_lengths": (), "critic_reach": 2,
                "critic_warmup_steps": 0, "reset_start_share": 0.0, "best_by": "mean", "pair_candidates": 0, "pair_steps": 6_000_000}
"""Fields added after the first runs, with the value that runs saved before them had (None:
the run's gae_lambda)."""

REMOVED_AT = "a6b0d81"
"""The last commit whose trainer has the settings of `REMOVED` (levers measured and not kept,
docs/RESULTS.md "Levers tried"): a run that used one is continued there."""

REMOVED = {"own_credit": 0.0, "idle_cost": 0.0, "shaping_coef": 0.0, "obs_frames": 1, "value_norm": False, "kickstart": "",
           "kickstart_coef": 1.0, "kickstart_decay_steps": 0, "sense_behind": "all"}
"""Settings removed from TrainConfig, with their neutral value (the one that changed nothing).
A saved run's config may still name them; `config_from_dict` drops them."""

REMOVED_VALUES = {"critic_input": ("state+obs", "state")}
"""Values of kept settings that were removed (value, the neutral value a saved run loads with)."""

ACTOR_SETTINGS = {"obs_frames", "sense_behind"}
"""Removed settings that change what the actor reads: at another value its policy cannot be
replayed by this code (sense_behind only in chains: a pair senses the same with any)."""


def removed_settings(saved: dict) -> list[str]:
    """The removed settings (`REMOVED`, `REMOVED_VALUES`) that a saved config sets away from
    their neutral value, each as "--flag value"."""
    out = [f"{_flag(k)} {saved[k]!r}" for k, v in REMOVED.items() if k in saved and saved[k] != v]
    out += [f"{_flag(k)} {saved[k]!r}" for k, (v, _) in REMOVED_VALUES.items() if saved.get(k) == v]
    return out


def config_from_dict(saved, resume: bool = False) -> TrainConfig:
    """The TrainConfig of a saved run (config.json or a checkpoint's "config"), checked as
    input: a non-dict, an unknown key or a value of the wrong type is a ValueError naming it.
    Settings removed since (`REMOVED`) load at their neutral value for evaluating and
    replaying; a run that used one is refused for `resume`, and for anything where it changed
    what the actor reads, with a line naming it and the commit to use."""
    if not isinstance(saved, dict):
        raise ValueError(f"a run's config must be a dict of settings, got {type(saved).__name__}")
    saved = dict(saved)
    used = removed_settings(saved)
    actor = [f"{_flag(k)} {saved[k]!r}" for k in ACTOR_SETTINGS if k in saved and saved[k] != REMOVED[k]
             and not (k == "sense_behind" and saved.get("n_swimmers") == 2 and not saved.get("train_lengths") and saved[k] == "head")]
    if used and resume or actor:
        raise ValueError(f"the run was trained with {', '.join(used if resume else actor)}, a setting removed from the trainer "
                         f"after commit {REMOVED_AT} (docs/RESULTS.md, Levers tried): "
                         f"{'continue' if resume else 'replay'} it with the code at {REMOVED_AT}")
    for k in REMOVED:
        saved.pop(k, None)
    for k, (value, neutral) in REMOVED_VALUES.items():
        if saved.get(k) == value:
            saved[k] = neutral
    fields = _fields()
    unknown = sorted(set(saved) - set(fields))
    if unknown:
        raise ValueError(f"unknown setting(s) {unknown} in a run's config: expected some of {sorted(fields)}")
    for k, v in ADDED_FIELDS.items():
        saved.setdefault(k, saved.get("gae_lambda", TrainConfig.gae_lambda) if v is None else v)
    missing = sorted(set(fields) - set(saved))
    if missing:
        raise ValueError(f"a run's config lacks {missing}")
    return TrainConfig(**{k: _typed(k, v) for k, v in saved.items()})


def _typed(name: str, value):
    """A saved value checked against its field's type (ints where floats are expected are
    taken; bools never count as numbers)."""
    kind = type(_fields()[name].default)
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        str: isinstance(value, str),
        tuple: isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value),
    }[kind]
    if not ok:
        raise ValueError(f"setting {name} = {value!r} is not {'a list of integers' if kind is tuple else 'a ' + kind.__name__}")
    return tuple(value) if kind is tuple else float(value) if kind is float else value


def _fields():
    return {f.name: f for f in dataclasses.fields(TrainConfig)}


GROUPS = {
    "task": ("the swimmers and the training env (evaluation always replays the paper's task)",
             ("n_swimmers", "train_lengths", "reset_gap_low", "reset_gap_high", "reset_start_share", "d_soft", "train_episode_steps",
              "train_gap_bound", "reward_scale", "sense_neighbour_arms", "sense_chain_ends")),
    "algorithm": ("PPO and the networks of the mode",
                  ("mode", "learning_rate", "lr_schedule", "steps_per_update", "minibatch_size", "epochs", "gamma", "clip_coef",
                   "hidden", "gae_lambda", "value_lambda", "ent_coef", "vf_coef", "max_grad_norm", "obs_encoding", "share_actor",
                   "swimmer_index", "critic_input", "critic_reach")),
    "experiment": ("how long, how often evaluated, on what", ("preset", "total_steps", "seed", "n_envs", "eval_every", "eval_steps",
                                                             "eval_episodes", "best_by", "device", "threads", "compile")),
    "start": ("where the actor starts", ("init_actor", "critic_warmup_steps", "pair_candidates", "pair_steps")),
}
"""The settings by concern (BenchMARL's task / algorithm / experiment), as --help shows them."""


SUMMARY = {
    "mode": "centralized (the paper's agent), ctde (MAPPO) or ippo",
    "preset": "base values that flags override (left out: chain for ctde at N >= 3)",
    "total_steps": "environment steps of the run",
    "seed": "seeds torch and the environments",
    "device": "cpu or cuda[:N] for the networks (the physics runs on the CPU)",
    "n_swimmers": "swimmers per system (the run's own length)",
    "train_lengths": "chain lengths trained on together by one any-length actor, e.g. 2,3,4",
    "best_by": "with several lengths, what picks best.pt: mean over lengths, or own length",
    "learning_rate": "Adam step size (the start of the linear schedule)",
    "lr_schedule": "constant or linear (falling to 0 at total_steps)",
    "steps_per_update": "environment steps collected per PPO update",
    "minibatch_size": "samples per gradient step",
    "epochs": "passes over each batch",
    "gamma": "discount",
    "clip_coef": "PPO ratio clip",
    "hidden": "hidden layers of the actor and the critic, e.g. 128,128,64",
    "gae_lambda": "GAE lambda of the advantages",
    "value_lambda": "TD(lambda) of the critic's targets",
    "ent_coef": "entropy bonus weight",
    "vf_coef": "critic loss weight",
    "max_grad_norm": "gradient norm clip",
    "n_envs": "systems stepped in parallel",
    "obs_encoding": "raw, or rbf (radial-basis features of the gaps)",
    "reward_scale": "training rewards times this (evaluation keeps the paper's)",
    "train_episode_steps": "training episodes truncated (bootstrapped) after this many steps",
    "train_gap_bound": "training episodes end once a gap reaches this bound (0: off)",
    "reset_gap_low": "random resets draw gaps from [low, high)",
    "reset_gap_high": "upper end of the reset gaps",
    "reset_start_share": "share of training resets at the paper's start",
    "d_soft": "the task's soft bound (5 = d_lower removes it)",
    "sense_neighbour_arms": "ctde / ippo: each swimmer senses its neighbours' arms",
    "sense_chain_ends": "ctde / ippo: each swimmer senses whether it has a neighbour behind / ahead",
    "share_actor": "ctde / ippo: one actor network for every swimmer",
    "swimmer_index": "a shared actor also reads a one-hot swimmer index (false: any chain length)",
    "init_actor": "a run folder or checkpoint whose actor starts this run's ({seed}: each seed's own)",
    "pair_candidates": "the chain curriculum: K centralized pairs, the best chain they make, distilled",
    "pair_steps": "steps of each pair candidate",
    "critic_warmup_steps": "steps at the start in which only the critic learns",
    "critic_input": "ctde's critic: state (the joint state) or neighbours (any chain length)",
    "critic_reach": "with --critic-input neighbours: swimmers read on each side",
    "eval_every": "steps between evaluations from the paper's start",
    "eval_steps": "steps of each evaluation replay",
    "eval_episodes": "stochastic evaluation replays",
    "threads": "CPU threads of torch and of the kernel (one each for runs side by side)",
    "compile": "compile each gradient step with torch.compile",
}
"""Each setting's --help line (its docstring in `TrainConfig` says more)."""


def _help_line(name: str, default) -> str:
    """A flag's --help line: what it is, its default, and the presets that set it."""
    chain = chain_preset(3)
    by = [f"paper {PRESETS['paper'][name]!r}"] if name in PRESETS["paper"] else []
    by += [f"chain {chain[name]!r}"] if name in chain else []
    return f"{SUMMARY[name]} [{default!r}{'; ' + ', '.join(by) if by else ''}]"


DESCRIPTION = """\
Trains the swimmers with PPO: the paper's centralized agent (one policy over the joint state and
the joint actions), ctde (per-swimmer actors, a critic on the joint state: MAPPO) or ippo
(per-swimmer actors and critics), into a run folder that marl.evaluate, marl.policy and
marl.figures read and --resume continues.

  python -m marl.train --mode centralized|ctde|ippo [--n-swimmers N] [--seed S] [--out DIR]
  python -m marl.train --mode ctde --seeds 0-4 [--out DIR]   # five seeds at once, one folder each
  python -m marl.train --preset paper ...        # the paper's Table 1
  python -m marl.train --mode ctde --n-swimmers 3   # a chain: --preset chain (the chain curriculum, then PPO)
  python -m marl.train --mode ippo --share-actor true --swimmer-index false --train-lengths 2,3,4
  python -m marl.train --resume RUN_DIR [RUN_DIR ...] [--total-steps N]

Every setting below is a flag (--learning-rate 3e-4, --hidden 128,128,64, --compile false)."""


@dataclass
class Command:
    """What a `python -m marl.train` command line asks for."""

    configs: list
    """One TrainConfig per seed (the same settings but the seed), trained as replicas."""
    run_dirs: list
    """The run folder of each (given by --out or --resume, or the default names)."""
    resume: bool
    """Continue the runs in `run_dirs`."""
    accept_config_changes: bool = False
    """With `resume`: train on although config.json was edited since last.pt."""


def run_folder_name(cfg: TrainConfig) -> str:
    """The folder name of one seed of a replicated run (and of a study's run)."""
    return f"{cfg.mode}-n{cfg.n_swimmers}-s{cfg.seed}"


MAX_SEEDS = 64
"""Most seeds one command trains (as replicas) or one study cell holds."""


def parse_seeds(tokens: list[str], flag: str = "--seeds", limit: int = MAX_SEEDS) -> list[int]:
    """Seeds from ``0-4``, ``0,2,7`` or several such tokens, in order, without repeats; at most
    `limit` of them, counted before any list is built (ValueError naming the count)."""
    seeds: list[int] = []
    for tok in tokens:
        for part in str(tok).split(","):
            try:
                lo, _, hi = part.partition("-")
                rng = range(int(lo), int(hi) + 1) if hi else range(int(lo), int(lo) + 1)
            except ValueError:
                raise ValueError(f"{flag} expects integers or ranges like 0-4, got {part!r}") from None
            if hi and int(hi) < int(lo):
                raise ValueError(f"{flag} range {part!r} is empty")
            new = [s for s in rng if s not in seeds] if len(rng) <= limit else rng
            if len(seeds) + len(new) > limit:
                raise ValueError(f"{flag} must name 1 to {limit} seeds, got {len(seeds) + len(new)} (at {part!r})")
            seeds += new
    return seeds


def parse_args(argv: list[str] | None, prog: str = "python -m marl.train") -> Command:
    """The `Command` of a command line; errors exit with status 2 and one line naming the bad
    value, under `prog`'s name (marl.study passes its training flags through here). Imports
    neither torch nor TorchRL."""
    ap = ArgumentParser(prog=prog, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
                        usage=f"{prog} [--mode {{{','.join(algorithms.MODES)}}}] [--seed S | --seeds 0-4] [--out DIR] [--resume RUN ...] [--SETTING V ...]")
    ap.add_argument("--out", type=Path, default=None,
                    help="run folder (default runs/<mode>-<timestamp>); with --seeds the folder of the seeds' run folders")
    ap.add_argument("--resume", type=Path, nargs="+", default=None, help="continue the run(s) in these folders (several: as replicas)")
    ap.add_argument("--seeds", nargs="+", default=None, help="several seeds trained at once as replicas (0-4, 0,2,7): one run folder each")
    ap.add_argument("--accept-config-changes", action="store_true",
                    help="with --resume: continue although config.json was edited since last.pt (the edit wins)")
    groups = {title: ap.add_argument_group(title, about) for title, (about, _) in GROUPS.items()}
    for name, f in _fields().items():
        extra = {"choices": list(algorithms.MODES)} if name == "mode" else {"choices": sorted(PRESETS)} if name == "preset" else {}
        group = groups[next(t for t, (_, names) in GROUPS.items() if name in names)]
        group.add_argument(_flag(name), dest=name, default=None, metavar="V", help=_help_line(name, f.default).replace("%", "%%"), **extra)
    _refuse_removed(ap, argv)
    args = ap.parse_args(argv)
    given = {k: v for k, v in vars(args).items() if k in _fields() and v is not None}
    if args.accept_config_changes and args.resume is None:
        ap.error("--accept-config-changes goes with --resume")
    try:
        if args.resume is not None:
            if args.seeds is not None or args.out is not None:
                raise ValueError("a resumed run keeps its seeds and folders: --resume takes neither --seeds nor --out")
            configs = []
            for run_dir in args.resume:
                path = run_dir / "config.json"
                try:
                    saved = json.loads(path.read_text())
                except json.JSONDecodeError as e:
                    raise ValueError(f"{path} is not valid JSON ({e})") from None
                cfg = config_from_dict(saved, resume=True)
                bad = sorted(set(given) - RESUMABLE)
                if bad:
                    raise ValueError(f"a resumed run keeps its settings; only {sorted(RESUMABLE)} may change, got {bad}")
                configs.append(dataclasses.replace(cfg, **{k: _convert(k, v) for k, v in given.items()}))
            _check_replicas(configs, args.resume)
            run_dirs = list(args.resume)
        else:
            explicit = {k: _convert(k, v) for k, v in given.items()}
            base = preset_values(given.get("preset", "auto"), explicit.get("mode", TrainConfig.mode),
                                 explicit.get("n_swimmers", TrainConfig.n_swimmers))
            if explicit.get("init_actor") and "pair_candidates" not in explicit:
                base.pop("pair_candidates", None)  # the start is named: no curriculum to make one
            base.update(explicit)
            if args.seeds is not None:
                if "seed" in given:
                    raise ValueError("--seed and --seeds: give one of them")
                seeds = parse_seeds(args.seeds)
                configs = [TrainConfig(**{**base, "seed": s}) for s in seeds]
            else:
                configs = [TrainConfig(**base)]
            configs = [dataclasses.replace(c, init_actor=c.init_actor.replace("{seed}", str(c.seed))) for c in configs]
            run_dirs = None
        for cfg in configs:
            validate(cfg)
    except FileNotFoundError as e:
        ap.error(f"--resume: {e.strerror}: {e.filename}")
    except ValueError as e:
        ap.error(str(e))
    if run_dirs is None:
        if args.seeds is None:
            run_dirs = [args.out or Path("runs") / f"{configs[0].mode}-{time.strftime('%Y%m%d-%H%M%S')}"]
        else:
            parent = args.out or Path("runs") / f"{configs[0].mode}-{time.strftime('%Y%m%d-%H%M%S')}"
            run_dirs = [parent / run_folder_name(cfg) for cfg in configs]
    return Command(configs, run_dirs, args.resume is not None, args.accept_config_changes)


def _refuse_removed(ap: argparse.ArgumentParser, argv: list[str] | None) -> None:
    """A flag (or value) of a setting removed from the trainer (`REMOVED`, `REMOVED_VALUES`) is
    refused with one line that says so and where its code can be read, not as an unknown flag."""
    import sys

    tokens = list(sys.argv[1:] if argv is None else argv)
    for i, tok in enumerate(tokens):
        flag, _, value = str(tok).partition("=")
        name = flag[2:].replace("-", "_") if flag.startswith("--") else None
        if name in REMOVED:
            ap.error(f"{flag} was removed from the trainer after commit {REMOVED_AT}: measured and not kept "
                     "(docs/RESULTS.md, Levers tried); its code can be read and run there")
        if name in REMOVED_VALUES:
            value = value or (str(tokens[i + 1]) if i + 1 < len(tokens) else "")
            if value == REMOVED_VALUES[name][0]:
                ap.error(f"{flag} {value} was removed from the trainer after commit {REMOVED_AT}: measured and not kept "
                         "(docs/RESULTS.md, Levers tried); its code can be read and run there")


def _check_replicas(configs: list, run_dirs: list) -> None:
    """Replicas share every setting but the seed and the start (--init-actor "{seed}"), and their
    folders are distinct."""
    first = dataclasses.asdict(configs[0])
    for cfg, run_dir in zip(configs[1:], run_dirs[1:]):
        # init_actor may name each seed's own start ("{seed}").
        differ = sorted(k for k, v in dataclasses.asdict(cfg).items() if k not in ("seed", "init_actor") and v != first[k])
        if differ:
            raise ValueError(f"{run_dir} differs from {run_dirs[0]} in {differ}: only runs that differ in their seed (and start) resume together")
    seeds = [c.seed for c in configs]
    if len(set(seeds)) != len(seeds) or len({Path(d).resolve() for d in run_dirs}) != len(run_dirs):
        raise ValueError(f"the runs resumed together must be distinct folders of distinct seeds, got seeds {seeds}")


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
        if kind is tuple:  # hidden, train_lengths
            return tuple(int(v) for v in value.split(",")) if value.strip() else ()
        if kind is int:
            try:
                return int(value)  # exactly, however large (a derived seed)
            except ValueError:
                v = float(value)  # 6e6
            if not v.is_integer():
                raise ValueError
            return int(v)
        if kind is float:
            return float(value)
    except (ValueError, OverflowError):
        expected = {"hidden": "integers like 128,128,64", "train_lengths": "integers like 2,3,4"}.get(name) if kind is tuple else "true or false" if kind is bool else kind.__name__
        raise ValueError(f"--{name.replace('_', '-')} expects {expected}, got {value!r}") from None
    return value


COUNTS = {
    # name: (low, high): sizes whose cost is absurd are refused up front.
    "total_steps": (1, 10**12), "steps_per_update": (1, 2**24), "minibatch_size": (1, 2**24), "epochs": (1, 1000),
    "n_envs": (1, 2**16), "n_swimmers": (2, 64), "eval_every": (1, 10**12),
    "eval_steps": (1, 2**20), "eval_episodes": (1, 1024), "train_episode_steps": (1, 2**40), "threads": (1, 256),
    "critic_reach": (1, 63), "critic_warmup_steps": (0, 10**12),
    "pair_candidates": (0, 64), "pair_steps": (1, 10**12),
}
MAX_LAYER = 4096
"""Largest hidden layer (a 4096 x 4096 layer is 64 MiB of float32 weights)."""


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def validate(cfg: TrainConfig) -> None:
    """Raises ValueError naming the first bad setting (types too: a config may come from a
    file). Light: no torch, no kernel table."""
    for f in dataclasses.fields(TrainConfig):
        v = getattr(cfg, f.name)
        _typed(f.name, list(v) if isinstance(v, tuple) else v)
    algorithms.get(cfg.mode)  # the mode exists
    for name, (lo, hi) in COUNTS.items():
        v = getattr(cfg, name)
        if not lo <= v <= hi:
            raise ValueError(f"{_flag(name)} must be an integer in [{lo}, {hi}], got {v!r}")
    if not 0 <= cfg.seed < 2**63:
        raise ValueError(f"--seed must be an integer in [0, 2**63), got {cfg.seed!r}")
    if cfg.critic_warmup_steps >= cfg.total_steps and cfg.critic_warmup_steps:
        raise ValueError(f"--critic-warmup-steps ({cfg.critic_warmup_steps}) must be less than --total-steps ({cfg.total_steps}): "
                         "the actor would never learn")
    if cfg.steps_per_update % cfg.n_envs:
        raise ValueError(f"--steps-per-update ({cfg.steps_per_update}) must be a multiple of --n-envs ({cfg.n_envs})")
    if cfg.minibatch_size > cfg.steps_per_update:
        raise ValueError(f"--minibatch-size ({cfg.minibatch_size}) exceeds --steps-per-update ({cfg.steps_per_update})")
    for name, lo, hi in (("learning_rate", 0, 1.0), ("gamma", 0, 1), ("gae_lambda", 0, 1), ("value_lambda", 0, 1), ("clip_coef", 0, 10.0), ("max_grad_norm", 0, 1e6)):
        v = getattr(cfg, name)
        if not (lo < v <= hi) or not math.isfinite(v):
            raise ValueError(f"{_flag(name)} must lie in ({lo}, {hi}], got {v!r}")
    for name, hi in (("ent_coef", 1e3), ("vf_coef", 1e3)):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and 0 <= v <= hi):
            raise ValueError(f"{_flag(name)} must be a number in [0, {hi:g}], got {v!r}")
    if cfg.train_gap_bound and not (math.isfinite(cfg.train_gap_bound) and cfg.reset_gap_high < cfg.train_gap_bound < SwimmerConfig.d_upper):
        raise ValueError(f"--train-gap-bound must be 0 (off) or lie in (--reset-gap-high = {cfg.reset_gap_high:g}, "
                         f"d_upper = {SwimmerConfig.d_upper:g}), got {cfg.train_gap_bound!r}")
    if not (math.isfinite(cfg.reset_start_share) and 0 <= cfg.reset_start_share <= 1):
        raise ValueError(f"--reset-start-share must be a number in [0, 1], got {cfg.reset_start_share!r}")
    if cfg.train_gap_bound and cfg.reset_start_share and not cfg.train_gap_bound > SwimmerConfig.reset_start_gap:
        raise ValueError(f"--train-gap-bound {cfg.train_gap_bound:g} must lie above the evaluation start's gap "
                         f"{SwimmerConfig.reset_start_gap:g} that --reset-start-share resets to")
    if not (math.isfinite(cfg.reward_scale) and 1e-6 <= cfg.reward_scale <= 1e6):
        raise ValueError(f"--reward-scale must be a number in [1e-06, 1e+06], got {cfg.reward_scale!r}")
    if not cfg.hidden or len(cfg.hidden) > 8 or any(not 1 <= h <= MAX_LAYER for h in cfg.hidden):
        raise ValueError(f"--hidden must list 1 to 8 layer sizes in [1, {MAX_LAYER}], got {cfg.hidden!r}")
    if cfg.lr_schedule not in ("constant", "linear"):
        raise ValueError(f"--lr-schedule must be 'constant' or 'linear', got {cfg.lr_schedule!r}")
    if cfg.best_by not in ("mean", "own"):
        raise ValueError(f"--best-by must be 'mean' or 'own', got {cfg.best_by!r}")
    if cfg.obs_encoding not in ("raw", "rbf"):
        raise ValueError(f"--obs-encoding must be 'raw' or 'rbf', got {cfg.obs_encoding!r}")
    if cfg.preset not in PRESETS:
        raise ValueError(f"--preset must be one of {sorted(PRESETS)}, got {cfg.preset!r}")
    if not (cfg.device == "cpu" or cfg.device == "cuda" or (cfg.device.startswith("cuda:") and cfg.device[5:].isdigit())):
        raise ValueError(f"--device must be cpu or cuda[:N], got {cfg.device!r}")
    if cfg.train_lengths:
        lengths = cfg.train_lengths
        check_lengths(lengths, "--train-lengths", least=2)
        if cfg.n_swimmers not in lengths:
            raise ValueError(f"--train-lengths {','.join(map(str, lengths))} must hold the run's own length --n-swimmers {cfg.n_swimmers}")
        if not algorithms.get(cfg.mode).trains_at_any_length(cfg):
            raise ValueError(f"--train-lengths trains one actor and one critic on chains of several lengths: --mode {cfg.mode} with these "
                             "settings has a network whose input depends on the length; use --share-actor true --swimmer-index false with --mode ippo, "
                             "or with --mode ctde --critic-input neighbours")
    if cfg.critic_reach != TrainConfig.critic_reach and cfg.critic_input != "neighbours":
        raise ValueError(f"--critic-reach {cfg.critic_reach} sets the critic of --critic-input neighbours (ctde), not {cfg.critic_input!r}")
    if cfg.pair_candidates:
        check_curriculum(cfg)
    elif cfg.pair_steps != TrainConfig.pair_steps:
        raise ValueError(f"--pair-steps {cfg.pair_steps} sets the pair candidates of the chain curriculum: give --pair-candidates K too")
    algorithms.get(cfg.mode).check(cfg)
    from marl import _kernel

    for m in lengths_of(cfg):
        _kernel.check_settings(m, **swimmer_config(cfg, m).kernel_kwargs())


STUDENT_ACTOR = {"share_actor": True, "swimmer_index": False, "sense_chain_ends": True, "sense_neighbour_arms": True}
"""The actor settings of `marl.distill`'s student (the chain curriculum's start)."""


def check_curriculum(cfg: TrainConfig) -> None:
    """--pair-candidates: a decentralized run of a chain, with the student's actor and no other
    start; ValueError naming what does not fit."""
    if cfg.init_actor:
        raise ValueError(f"--pair-candidates {cfg.pair_candidates} makes the run's start; --init-actor {cfg.init_actor} names "
                         "another: give one of them (--pair-candidates 0 with --init-actor)")
    if not algorithms.get(cfg.mode).decentralized:
        raise ValueError(f"--pair-candidates {cfg.pair_candidates} starts the per-swimmer actors of ctde or ippo, not "
                         f"--mode {cfg.mode} (its actor reads the joint state)")
    if cfg.n_swimmers < 3:
        raise ValueError(f"--pair-candidates {cfg.pair_candidates} makes a start for chains of three or more, got --n-swimmers "
                         f"{cfg.n_swimmers} (a pair's own run is the start it would make)")
    differ = [f"{_flag(k)} {getattr(cfg, k)!r} (expected {v!r})" for k, v in STUDENT_ACTOR.items() if getattr(cfg, k) != v]
    if differ:
        raise ValueError(f"--pair-candidates {cfg.pair_candidates} starts the run from a distilled student, whose actor this "
                         f"run's must be: {'; '.join(differ)}")


def check_lengths(lengths, flag: str, least: int = 1) -> None:
    """Chain lengths given on a command line (`flag`): `least` or more different integers in
    COUNTS' range of n_swimmers; ValueError naming them otherwise."""
    lo, hi = COUNTS["n_swimmers"]
    if (len(lengths) < least or len(set(lengths)) != len(lengths)
            or any(isinstance(m, bool) or not isinstance(m, numbers.Integral) or not lo <= m <= hi for m in lengths)):
        what = "two or more different chain lengths" if least >= 2 else "different chain lengths, integers"
        raise ValueError(f"{flag} must list {what} in [{lo}, {hi}], got {','.join(map(str, lengths))}")


def lengths_of(cfg: TrainConfig) -> tuple:
    """The chain lengths a run trains on: --train-lengths, or --n-swimmers alone."""
    return tuple(cfg.train_lengths) or (cfg.n_swimmers,)


def swimmer_config(cfg: TrainConfig, n_swimmers: int | None = None) -> SwimmerConfig:
    """The environment of a run: the paper's task, with the run's resets, soft bound and
    sensing (at `n_swimmers`, default the run's)."""
    return SwimmerConfig(n_swimmers=cfg.n_swimmers if n_swimmers is None else n_swimmers, reset_gap_low=cfg.reset_gap_low,
                         reset_gap_high=cfg.reset_gap_high, reset_start_share=cfg.reset_start_share, d_soft=cfg.d_soft, sense_neighbour_arms=cfg.sense_neighbour_arms,
                         sense_chain_ends=cfg.sense_chain_ends)
