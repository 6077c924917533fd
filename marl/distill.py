"""A swimmer policy for any chain length distilled from a trained teacher (DAgger).

    python -m marl.distill TEACHER_RUN --out DIR [--seed S] [--lengths 2,3,4] [--rounds 8] [--steps 512] [--n-envs 64]

The student is ctde's actor that acts at any chain length (``--share-actor true
--swimmer-index false --sense-chain-ends true``, each swimmer sensing its neighbours' arms):
one network reading a swimmer's own observation. The teacher is any trained run at the same
length; the centralized agent (the paper's, whose pairs swim the closest, docs/RESULTS.md) is
the usual one: a centralized teacher, decentralized students. For a pair nothing is lost:
a swimmer's observation (its arms, its neighbour's arms, the gap, which end it is) holds the
whole joint state, so the student can represent the teacher's deterministic policy exactly.

A centralized *pair* teacher labels chains of any length (``--lengths``) pairwise: every
swimmer that has a neighbour behind takes the action the teacher gives the front swimmer of
the pair it forms with that neighbour (the teacher reading the two swimmers' arms and their
gap as a pair's joint state), and the rear swimmer takes the action the teacher gives the rear
of the last pair. Each swimmer leads the one behind it as the pair's front does, so a chain is
a row of the pair's gait; a student reads all of that in its own observation (its arms, the
arms of the one behind, the gap behind, which end it is), so it can represent this teacher
exactly too. At two swimmers it is the teacher's own joint action. (The other assignment,
every swimmer following the one ahead as the pair's rear does, loses the rear swimmer:
docs/RESULTS.md.) A decentralized teacher labels the lengths its actor acts at.

DAgger (Ross, Gordon and Bagnell 2011): round 0 follows the teacher; in round r each
system's swimmers follow the teacher with probability 0.5^r at each step and the student's
own samples otherwise, and every swimmer-step visited is labelled with the teacher's most
likely action on that state. The student is fitted to all labels so far by cross-entropy
(Adam), so it learns to act on the states its own mistakes lead to, not only the teacher's.
Episodes are the training task's: random resets (gaps in [reset_gap_low, reset_gap_high),
arms at random) and the paper's start, restarted every ``--episode-steps``.

After each round the student replays a whole episode deterministically from the paper's
start (`marl.evaluate.rollout`, as ``marl.evaluate --deterministic``). DIR is a run folder
like `marl.train`'s: config.json (the student's `TrainConfig`, mode ctde, at the longest of
``--lengths``), best.pt (the round whose replays' mean ratio over the lengths was the highest,
or with ``--best-by own`` whose replay at the longest length scored highest, its ratio times the
share of the replay it lasted; its ``eval`` that round's row at the longest length), distill.csv (a row per round and length:
agreement with the teacher on the round's states, loss, replay ratio, gaps, lag) and
provenance.json, each written atomically. It is what ``marl.train --init-actor DIR``,
`marl.policy.load` and `marl.evaluate` read. A distillation takes minutes and is not resumed:
an interrupted one is run again (the folder's files are whole at every moment).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from marl.cli import ArgumentParser, check_threads, nonnegative_int, use_threads


def student_config(teacher, seed: int, n_swimmers: int | None = None):
    """The student's `TrainConfig`: the teacher's task and networks' sizes, ctde's actor for any
    chain length (shared, no swimmer index, sensing its neighbours' arms and the chain's ends),
    at `n_swimmers` (default the teacher's)."""
    from marl.algorithms.mappo import Mappo  # ctde: per-swimmer actors, a centralized critic
    from marl.train_config import STUDENT_ACTOR, validate

    cfg = dataclasses.replace(teacher, mode=Mappo.name, seed=seed, n_swimmers=teacher.n_swimmers if n_swimmers is None else n_swimmers,
                              **STUDENT_ACTOR, init_actor="", critic_warmup_steps=0, critic_input="state", train_lengths=[],
                              pair_candidates=0)
    validate(cfg)
    return cfg


class Teacher:
    """A trained run's most likely action for each swimmer of a batch, from the joint state
    (a centralized run) or each swimmer's own observation (a decentralized run that senses as
    the student does)."""

    def __init__(self, path: Path):
        from marl import algorithms, models
        from marl.policy import load_policy
        from marl.run_folder import find_checkpoint

        path = Path(path)  # a run folder (its best.pt) or a checkpoint
        actor, cfg, _ = load_policy(path if path.is_file() else find_checkpoint(path))
        self.cfg = cfg
        self.path, self.joint = path, algorithms.get(cfg.mode).joint_action
        self.logits = models.sampler(actor).module.logits

    def check_student(self, student) -> None:
        """A decentralized teacher acts on the observations the student reads: ValueError
        naming what it senses otherwise."""
        if self.joint:
            return
        senses = ("sense_neighbour_arms", "sense_chain_ends")
        differ = [f"{k}: {getattr(self.cfg, k)!r}, the student's {getattr(student, k)!r}" for k in senses
                  if getattr(self.cfg, k) != getattr(student, k)]
        if differ:
            raise ValueError(f"teacher {self.path} senses otherwise than the student ({'; '.join(differ)}): "
                             "a decentralized teacher must read the student's observations (or use a centralized one)")

    @property
    def n_swimmers(self) -> int:
        return self.cfg.n_swimmers

    def check_length(self, m: int, flag: str = "--lengths") -> None:
        """The teacher labels chains of `m` swimmers: ValueError naming `m` (and the `flag`
        that asked for it) where it cannot."""
        from marl import algorithms

        if m == self.n_swimmers or (self.joint and self.n_swimmers == 2):
            return
        if not self.joint and algorithms.get(self.cfg.mode).any_length(self.cfg):
            return
        kind = (f"a centralized teacher of {self.n_swimmers} swimmers labels chains of {self.n_swimmers} only (a centralized pair "
                "labels any length)") if self.joint else f"teacher {self.path}'s actor acts at {self.n_swimmers} swimmers only"
        raise ValueError(f"{flag} holds {m}: {kind}")

    def act(self, td) -> "np.ndarray":
        """(B, N) int64 codes: the teacher's most likely actions on the batch's states (a
        centralized pair's pairwise in a longer chain: the module's docstring)."""
        import torch

        from marl import joint
        from marl.torchrl_env import GROUP

        with torch.no_grad():
            if not self.joint:
                return self.logits(td[(GROUP, "observation")]).argmax(-1).numpy()
            state = td["state"]
            if self.n_swimmers != 2:
                return joint.decode(self.logits(state).argmax(-1).numpy(), self.n_swimmers)
            return pairwise_actions(self.logits, state)


class ChainTeacher:
    """A chain's teacher assembled from two centralized pair agents (`Teacher`s): the head
    (the swimmer with nobody ahead) takes `head`'s action for the front of the pair it forms
    with the swimmer behind, every other swimmer `body`'s pairwise action (the module's
    docstring). The rear pair is the body agent's own pair, the head a pair agent's front
    facing a follower that is not its own partner; with head and body the same agent it is
    that agent's pairwise chain. What `distill` reads of a teacher: ``cfg`` (the body's),
    ``path``, ``n_swimmers``, ``check_length``, ``check_student``, ``act``."""

    def __init__(self, body, head):
        for role, t in (("body", body), ("head", head)):
            if not (t.joint and t.n_swimmers == 2):
                raise ValueError(f"the chain's {role} {t.path}: a centralized pair agent is needed, got --mode {t.cfg.mode} "
                                 f"with {t.n_swimmers} swimmers")
        self.body, self.head = body, head
        self.cfg, self.path, self.joint = body.cfg, body.path, True
        self.head_path = head.path

    n_swimmers = 2  # a pair's agents: they label chains of any length

    def check_length(self, m: int, flag: str = "--lengths") -> None:
        self.body.check_length(m, flag)

    def check_student(self, student) -> None:
        """Centralized pairs read the joint state: any student fits."""

    def act(self, td) -> "np.ndarray":
        """(B, N) int64 codes: the body's pairwise actions, the head's (the last swimmer) from
        the head agent."""
        actions = self.body.act(td)
        if self.head is not self.body:
            actions[..., -1] = self.head.act(td)[..., -1]
        return actions


def pairwise_actions(pair_logits, state) -> "np.ndarray":
    """(B, n) int64 codes: a pair policy's most likely actions in a chain of n, pairwise (the
    module's docstring). `pair_logits` maps pair joint states (..., 5) to the 8 joint actions'
    logits; `state` holds chains' joint states (B, 3n - 1)."""
    import torch

    from marl import joint
    from marl.layout import state_arm_columns, state_gap_columns

    n = (state.shape[-1] + 1) // 3  # the joint state of n swimmers has 3n - 1 entries
    arms, gaps = state[..., state_arm_columns(n)], state[..., state_gap_columns(n)]
    # Pair k (swimmers k behind, k + 1 ahead): their four arms, then their gap.
    pairs = torch.stack([torch.cat([arms[..., 2 * k:2 * k + 4], gaps[..., k:k + 1]], -1) for k in range(n - 1)], -2)
    codes = joint.decode(pair_logits(pairs).argmax(-1).numpy(), 2)  # (B, n - 1, 2): (rear, front)
    return np.concatenate([codes[..., :1, 0], codes[..., :, 1]], -1)


def distill(teacher_dir, out: Path, seed: int = 0, rounds: int = 8, steps: int = 512, n_envs: int = 64,
            episode_steps: int = 1024, start_share: float = 0.125, epochs: int = 4, learning_rate: float = 1e-3,
            minibatch: int = 512, eval_steps: int = 16384, progress: bool = True, lengths: tuple | None = None,
            best_by: str = "mean") -> list[dict]:
    """Distills the teacher's policy into a fresh student (see the module's docstring) on
    chains of each of `lengths` (default the teacher's length; `n_envs` systems each) and
    writes the run folder `out`; best.pt is the round of the best mean ratio over the lengths
    (`best_by` "mean") or of the best replay at the longest length ("own": a chain's student
    whose shorter chains the teacher does not swim, as a head and body of two pair agents
    make). `teacher_dir` is a run folder or checkpoint, or a teacher
    already built (what `Teacher` offers: ``cfg``, ``path``, ``n_swimmers``, ``check_length``,
    ``check_student``, ``act``; experiments/exact_students.py's exact solution). Returns the
    rows of distill.csv."""
    import torch

    from marl import algorithms
    from marl.evaluate import rollout, summarize
    from marl.io import atomic_write_text, write_csv
    from marl.run_folder import RunLock, held, module_state, record_provenance, save_checkpoint
    from marl.torchrl_env import SwimmerEnv
    from marl.train_config import swimmer_config

    _check_arguments(dict(rounds=rounds, steps=steps, n_envs=n_envs, episode_steps=episode_steps, epochs=epochs, minibatch=minibatch,
                          eval_steps=eval_steps), start_share, learning_rate, lengths, best_by)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder: choose a folder for the student")
    there = held(out)
    if there:
        raise ValueError(f"--out {out} already holds a run ({', '.join(there)}): choose another folder, nothing in it is overwritten")
    torch.manual_seed(seed)
    teacher = teacher_dir if hasattr(teacher_dir, "act") else Teacher(Path(teacher_dir))
    lengths = tuple(int(m) for m in lengths) if lengths is not None else (teacher.n_swimmers,)
    for m in lengths:
        teacher.check_length(m)
    cfg = student_config(teacher.cfg, seed, max(lengths))
    teacher.check_student(cfg)
    actor, _ = algorithms.get(cfg.mode)(cfg, swimmer_config(cfg)).networks()
    net = actor.module[0].module  # one MLP over each swimmer's row, at any length
    opt = torch.optim.Adam(net.parameters(), lr=learning_rate)
    scs = {m: swimmer_config(cfg, m) for m in lengths}
    envs = {m: SwimmerEnv(batch_size=n_envs, seed=seed + k, joint_action=False, **dataclasses.asdict(scs[m])) for k, m in enumerate(lengths)}
    gen = np.random.default_rng(seed)
    starts = np.arange(n_envs) < round(start_share * n_envs)  # these systems restart at the paper's start
    xs, ys, rows, best = [], [], [], None
    with RunLock(out):
        atomic_write_text(out / "config.json", json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
        head = {"head": str(teacher.head_path)} if getattr(teacher, "head_path", None) is not None else {}
        atomic_write_text(out / "teacher.json", json.dumps({"teacher": str(teacher.path), "teacher_mode": teacher.cfg.mode,
                                                            "teacher_seed": teacher.cfg.seed, **head, "lengths": list(lengths)}, indent=2) + "\n")
        record_provenance(out, 0)
        collect = _Collection(teacher, net, envs, starts, gen, episode_steps)
        for r in range(rounds):
            beta = 0.5**r
            obs_r, lab_r = collect.round(steps, beta)
            xs.append(torch.cat(obs_r))
            ys.append(torch.cat(lab_r))
            with torch.no_grad():
                agree = float((net(xs[-1]).argmax(-1) == ys[-1]).float().mean())  # before fitting: the student as it acted
            loss = _fit(net, opt, torch.cat(xs), torch.cat(ys), epochs, minibatch)
            samples = int(sum(len(y) for y in ys))
            round_rows = []
            for m in lengths:
                ev = summarize(rollout(actor, cfg.mode, scs[m], eval_steps, True), scs[m])
                round_rows.append({"round": r, "length": m, "beta": beta, "samples": samples,
                                   "agreement_before_fit": agree, "loss": loss, "det_ratio_to_single": ev["ratio_to_single"],
                                   "det_steps": ev["steps"], "det_gap_min": ev["gap_min"], "det_gap_max": ev["gap_max"],
                                   "det_lag": ev.get("lag"), "det_ratio_last_quarter": ev["ratio_last_quarter"]})
                if progress:
                    print(json.dumps(round_rows[-1]), file=sys.stderr)
            rows += round_rows
            write_csv(out / "distill.csv", rows)
            mean = float(np.mean([row["det_ratio_to_single"] for row in round_rows]))
            eval_row = next(row for row in round_rows if row["length"] == cfg.n_swimmers)
            score = mean if best_by == "mean" else eval_row["det_ratio_to_single"] * eval_row["det_steps"] / eval_steps
            if best is None or score > best:
                best = score
                save_checkpoint(out / "best.pt", {"config": dataclasses.asdict(cfg), "actor": module_state(actor), "frames": 0,
                                                  "eval": {**eval_row, "mean_ratio_over_lengths": mean}})
    return rows


def _check_arguments(counts: dict, start_share: float, learning_rate: float, lengths, best_by: str) -> None:
    """`distill`'s arguments: ValueError naming the first bad one as its flag."""
    from marl.train_config import check_lengths

    for name, value in counts.items():
        lo = 8 if name == "eval_steps" else 1
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
            raise ValueError(f"--{name.replace('_', '-')} must be an integer >= {lo}, got {value!r}")
    if not 0.0 <= start_share <= 1.0:  # NaN fails too
        raise ValueError(f"--start-share must lie in [0, 1], got {start_share}")
    if not 0.0 < learning_rate < 1.0:
        raise ValueError(f"--learning-rate must lie in (0, 1), got {learning_rate}")
    if lengths is not None:
        check_lengths(lengths, "--lengths")
    if best_by not in ("mean", "own"):
        raise ValueError(f"--best-by must be 'mean' or 'own', got {best_by!r}")


class _Collection:
    """DAgger's collection: each step every length's systems act as the teacher labels them
    (with probability beta, per system) or as the student draws, and every swimmer's
    observation is kept with the teacher's label; a system restarts where it ended and every
    `episode_steps` steps."""

    def __init__(self, teacher, net, envs: dict, starts: np.ndarray, gen: np.random.Generator, episode_steps: int):
        self.teacher, self.net, self.envs, self.starts, self.gen, self.episode_steps = teacher, net, envs, starts, gen, episode_steps
        self.t_step = 0
        self.tds = {m: _restart(env, starts, m) for m, env in envs.items()}

    def round(self, steps: int, beta: float) -> tuple[list, list]:
        """One round's (observations, labels): `steps` steps of every length."""
        import torch

        from marl.torchrl_env import GROUP

        obs_r, lab_r = [], []
        for _ in range(steps):
            self.t_step += 1
            for m, env in self.envs.items():
                td = self.tds[m]
                obs = td[(GROUP, "observation")]
                label = self.teacher.act(td)
                follow = self.gen.random(len(self.starts)) < beta
                act = label
                if not follow.all():  # round 0 follows the teacher alone
                    with torch.no_grad():
                        own = torch.distributions.Categorical(logits=self.net(obs)).sample().numpy()
                    act = np.where(follow[:, None], label, own)
                obs_r.append(obs.reshape(-1, obs.shape[-1]).clone())
                lab_r.append(torch.from_numpy(label.reshape(-1)))
                td["swimmer", "action"] = torch.from_numpy(act)
                nxt = env.step(td)["next"]
                done = nxt["done"][:, 0].numpy()
                if self.t_step % self.episode_steps == 0:
                    self.tds[m] = _restart(env, self.starts, m)
                elif done.any():
                    self.tds[m] = _restart(env, self.starts, m, np.flatnonzero(done))
                else:
                    self.tds[m] = nxt
        return obs_r, lab_r


def _restart(env, starts: np.ndarray, n: int, idx=None):
    """Restarts systems `idx` (default all): the `starts` ones at the paper's start, the
    others drawn from the task's reset range. Returns the tensordict of every system."""
    import torch
    from tensordict import TensorDict

    from marl.evaluate import paper_start

    B = env.batch_size[0]
    idx = np.arange(B) if idx is None else np.asarray(idx)
    mask = np.zeros(B, bool)
    mask[idx] = True
    out = env.reset(TensorDict({"_reset": torch.from_numpy(mask[:, None])}, batch_size=[B]))
    fixed = idx[starts[idx]]
    if fixed.size:
        out = env.reset_to(**paper_start(n), indices=fixed)
    return out


def _fit(net, opt, x, y, epochs: int, minibatch: int) -> float:
    """Cross-entropy of the student's logits against the teacher's actions, `epochs` passes
    over (x, y) in shuffled minibatches; the mean loss of the last pass."""
    import torch

    losses = []
    for _ in range(epochs):
        losses = []
        for part in torch.randperm(len(y)).split(minibatch):
            loss = torch.nn.functional.cross_entropy(net(x[part]), y[part])
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    return float(np.mean(losses))


def _lengths(text: str) -> tuple:
    try:
        return tuple(int(m) for m in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected chain lengths like 2,3,4, got {text!r}") from None


def add_dagger_arguments(ap) -> None:
    """The distillation's options (`distill`'s keywords) and ``--threads``, on parser `ap`."""
    ap.add_argument("--seed", type=nonnegative_int, default=0, help="the student's initialization, resets and draws")
    ap.add_argument("--rounds", type=int, default=8, help="DAgger rounds (default 8)")
    ap.add_argument("--steps", type=int, default=512, help="steps of every system per round (default 512)")
    ap.add_argument("--n-envs", type=int, default=64, help="systems stepped side by side (default 64)")
    ap.add_argument("--episode-steps", type=int, default=1024, help="steps before every system restarts (default 1024)")
    ap.add_argument("--start-share", type=float, default=0.125, help="share of the systems that restart at the paper's start (default 0.125)")
    ap.add_argument("--epochs", type=int, default=4, help="passes over all labels after each round (default 4)")
    ap.add_argument("--learning-rate", type=float, default=1e-3, help="Adam's step size (default 1e-3)")
    ap.add_argument("--eval-steps", type=int, default=16384, help="steps of each round's replay from the paper's start (default 16384)")
    ap.add_argument("--threads", type=int, default=1, help="torch and kernel threads (default 1)")


def dagger_kwargs(args) -> dict:
    """`distill`'s keywords (seed and the DAgger settings) from the options `add_dagger_arguments` added."""
    keys = ("seed", "rounds", "steps", "n_envs", "episode_steps", "start_share", "epochs", "learning_rate", "eval_steps")
    return {k: getattr(args, k) for k in keys}


def main(argv: list[str] | None = None) -> int:
    ap = ArgumentParser(prog="python -m marl.distill", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("teacher", type=Path, help="the teacher's run folder (its best.pt)")
    ap.add_argument("--out", type=Path, required=True, help="the student's run folder (new)")
    ap.add_argument("--lengths", type=_lengths, default=None,
                    help="chain lengths to distil on, like 2,3,4 (default the teacher's; a centralized pair's labels any length)")
    ap.add_argument("--best-by", choices=("mean", "own"), default="mean",
                    help="best.pt: the round of the best mean ratio over the lengths, or of the best replay at the longest (own)")
    add_dagger_arguments(ap)
    args = ap.parse_args(argv)
    check_threads(ap, args.threads)
    use_threads(args.threads)
    try:
        distill(args.teacher, args.out, lengths=args.lengths, best_by=args.best_by, **dagger_kwargs(args))
    except (ValueError, FileNotFoundError) as e:
        ap.error(str(e))
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
