"""The chain curriculum: the start `marl.train` gives a decentralized chain (``--pair-candidates K``,
the default of ``--mode ctde`` at N >= 3, ``--preset chain``).

From scratch a decentralized chain of three stays on the plateau, and a chain started from a
pair's policy keeps its start: PPO in the chain mends a collision now and then, and it has not
made a chain faster than the one it started from (docs/RESULTS.md, "Chains of three and more").
What decides a chain is the pair it starts from, and which pair makes a chain cannot be told
from the pair: a centralized pair agent drives a chain pairwise (every swimmer with a neighbour
behind as the front of the pair it forms with it, the rear swimmer as the rear of the last pair,
`marl.distill`), and about one pair agent in four swims that chain whole at >= 1.20; the others
collide within some hundred steps, where the head, a pair's front facing a follower that is not
its partner, waits for it. So the curriculum trains several pairs and keeps the chain that swims:

1. `K` centralized pair agents, the paper's agent with this project's defaults (6e6 steps),
   each its own seed derived from the run's (`pair_seed`), trained as replicas in one process:
   ``RUN/curriculum/pair-k``.
2. Each chain a pair of them makes at the run's length, the head from one agent and every other
   swimmer from another (`marl.distill.ChainTeacher`; K x K chains, each agent's own among them),
   replayed deterministically from the paper's start (side by side, one batch) and scored as
   `marl.train` scores a chain that ends early: the ratio times the share of the replay it lasted. ``RUN/curriculum/ranking.json``,
   best first.
3. The best chain distilled (`marl.distill`, DAgger) into ctde's any-length actor on the run's
   training lengths: ``RUN/curriculum/student``, a run folder; its best.pt the round whose
   replay at N scored best (``best_by="own"``: the ranked chain is the chain of N, and where
   head and body come from two agents their pair, the chain of two, may not swim at all).
4. The run itself: `marl.train.train_replicas` from that student (`run` below calls it).

Every stage is resumable: ``python -m marl.train --resume RUN`` continues the pairs where they
stopped, and redoes a ranking or a distillation that did not finish (minutes each). The stages'
folders are `marl.train` and `marl.distill` run folders, read by `marl.evaluate` and
`marl.policy` as any other.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from marl.io import atomic_write_text
from marl.run_folder import CURRICULUM as FOLDER
from marl.run_folder import check_plain

RANK_STEPS = 16384
"""Steps of each chain's replay in the ranking (a whole episode)."""

DISTILL = {}
"""`marl.distill.distill`'s settings for the student beyond its teacher, seed and lengths
(empty: its defaults, 8 DAgger rounds of 512 steps on 64 systems per length)."""


def pair_seed(seed: int, k: int) -> int:
    """The seed of a run's `k`-th pair candidate: a stream of its own derived from the run's
    seed (numpy's SeedSequence, as `marl.train` derives the streams of other chain lengths)."""
    return int(np.random.SeedSequence([seed, 2, k]).generate_state(1, np.uint64)[0] >> 1)


def folder(run_dir: Path) -> Path:
    return Path(run_dir) / FOLDER


def student_dir(run_dir: Path) -> Path:
    """Where the curriculum's student (the run's start) lies."""
    return folder(run_dir) / "student"


def pair_configs(cfg) -> list:
    """The `TrainConfig`s of a run's pair candidates: the centralized agent's defaults at two
    swimmers for --pair-steps, the run's seed derived (`pair_seed`), its networks' sizes and
    observation encoding (which the student inherits and the run's actor must share), its
    systems and update sizes, threads, device and compilation."""
    from marl.algorithms.centralized import Centralized
    from marl.train_config import TrainConfig

    return [TrainConfig(mode=Centralized.name, seed=pair_seed(cfg.seed, k), total_steps=cfg.pair_steps, hidden=cfg.hidden,
                        obs_encoding=cfg.obs_encoding, n_envs=cfg.n_envs, steps_per_update=cfg.steps_per_update,
                        minibatch_size=cfg.minibatch_size, threads=cfg.threads, device=cfg.device, compile=cfg.compile)
            for k in range(cfg.pair_candidates)]


def teacher_controller(teacher, n: int):
    """A TensorDict module that writes every swimmer's action as `teacher` (a
    `marl.distill.Teacher` or `ChainTeacher`) labels the joint state of `n` swimmers."""
    import torch
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from marl.torchrl_env import GROUP

    class Controller(torch.nn.Module):
        def forward(self, state):
            td = TensorDict({"state": state}, batch_size=state.shape[:-1])
            return torch.from_numpy(np.ascontiguousarray(teacher.act(td)))

    return TensorDictModule(Controller(), in_keys=["state"], out_keys=[(GROUP, "action")])


def chain_replay(teacher, n: int, steps: int = 16384) -> dict:
    """Deterministic replay of the chain of `n` swimmers that `teacher` drives (a centralized
    pair's `marl.distill.Teacher` or a `ChainTeacher`), from the paper's start, in the body
    agent's task: `marl.evaluate.summarize`'s keys that tell how it swam, and its ``score``,
    the ratio times the share of the `steps` it lasted."""
    import torch

    from marl.algorithms.mappo import Mappo
    from marl.evaluate import rollout, summarize
    from marl.train_config import swimmer_config

    cfg = dataclasses.replace(teacher.cfg, n_swimmers=n, mode=Mappo.name)
    sc = swimmer_config(cfg)
    with torch.no_grad():
        ev = summarize(rollout(teacher_controller(teacher, n), cfg.mode, sc, steps, True), sc)
    return _chain_row(ev, steps)


def _chain_row(ev: dict, steps: int) -> dict:
    """A chain's replay (`marl.evaluate.summarize` of `steps` steps) as the ranking keeps it:
    how it swam, and its ``score``, the ratio times the share of the steps it lasted."""
    row = {k: ev.get(k) for k in ("ratio_to_single", "steps", "terminated", "gap_min", "gap_max", "ratio_last_quarter")}
    return {"score": row["ratio_to_single"] * row["steps"] / steps, **row}


def rank(paths: list, n: int, steps: int = 16384, progress: bool = False) -> list[dict]:
    """Every chain of `n` that the centralized pair agents in `paths` (run folders) make, the
    head from one and the body from another (each one's own chain among them), best first by
    ``score``; an agent's own chain first where two score alike. One row each: ``body``,
    ``head`` (indices into `paths`), and `chain_replay`'s keys. The K x K chains are replayed
    side by side, systems of one env (each chain's replay is `chain_replay`'s)."""
    import torch
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from marl.algorithms.mappo import Mappo
    from marl.distill import Teacher
    from marl.evaluate import rollout, summarize
    from marl.torchrl_env import GROUP
    from marl.train_config import swimmer_config

    agents = [Teacher(Path(p)) for p in paths]
    combos = [(b, h) for b in range(len(agents)) for h in range(len(agents))]
    body, head = (torch.tensor([c[i] for c in combos]) for i in (0, 1))
    rows_of = torch.arange(len(combos))

    class Chains(torch.nn.Module):
        def forward(self, state):
            td = TensorDict({"state": state}, batch_size=state.shape[:-1])
            codes = torch.stack([torch.from_numpy(a.act(td)) for a in agents])  # (K, K x K systems, n)
            out = codes[body, rows_of].clone()
            out[:, -1] = codes[head, rows_of, -1]
            return out

    cfg = dataclasses.replace(agents[0].cfg, n_swimmers=n, mode=Mappo.name)  # the pairs' task (the paper's)
    sc = swimmer_config(cfg)
    controller = TensorDictModule(Chains(), in_keys=["state"], out_keys=[(GROUP, "action")])
    with torch.no_grad():
        trace = rollout(controller, cfg.mode, sc, steps, True, batch=len(combos), progress=progress)
    rows = []
    for j, (b, h) in enumerate(combos):
        one = {k: v[j : j + 1] if k in ("ended", "terminated") else v[:, j : j + 1] for k, v in trace.items()}
        rows.append({"body": b, "head": h, **_chain_row(summarize(one, sc), steps)})
    return sorted(rows, key=lambda r: (-r["score"], r["body"] != r["head"]))


def _held_pair(d: Path, pc) -> tuple[list[str], int, int] | None:
    """What the pair folder `d` holds against the candidate settings `pc`: None where it has
    no last.pt, else (the settings in which its run differs, `changed_settings`, which leaves
    out the budget; the frames its last.pt reached; the budget it was trained to)."""
    from marl.run_folder import load_checkpoint, read_config
    from marl.train_config import changed_settings

    if not (d / "last.pt").is_file():
        return None
    try:
        saved = dataclasses.asdict(read_config(d))  # a bad or missing config.json named with its file
    except FileNotFoundError:
        raise ValueError(f"{d} holds last.pt but no config.json: not a whole pair run (remove the folder to train it again)") from None
    return changed_settings(saved, dataclasses.asdict(pc)), load_checkpoint(d / "last.pt")["frames"], saved["total_steps"]


def _pending_pairs(configs: list, run_dirs: list) -> list[tuple[list, list, bool]]:
    """The pair candidates still to train, as groups `marl.train.train_replicas` runs together:
    (configs, folders, resume). A folder that holds a run of other settings is a ValueError."""
    fresh, resumed = ([], []), {}
    for cfg, run_dir in zip(configs, run_dirs):
        for k, pc in enumerate(pair_configs(cfg)):
            d = folder(run_dir) / f"pair-{k}"
            check_plain(d, "folder")
            held = _held_pair(d, pc)
            if held is None:
                fresh[0].append(pc)
                fresh[1].append(d)
                continue
            differ, frames, _ = held
            if differ:
                raise ValueError(f"{d} holds a pair of other settings than this run's candidate {k} ({'; '.join(differ)})")
            if frames < pc.total_steps:
                resumed.setdefault(frames, ([], []))
                resumed[frames][0].append(pc)
                resumed[frames][1].append(d)
    groups = [(cs, ds, True) for cs, ds in resumed.values()]
    return groups + ([(fresh[0], fresh[1], False)] if fresh[0] else [])


def adopt_pairs(cfg, run_dir: Path, sources: list) -> Path | None:
    """Gives a chain run that has not begun the finished pair candidates of another run
    folder, where one of `sources` holds all of this run's candidates, each trained to its
    budget with this run's candidate settings (a run's pairs depend on its seed and update
    sizes, not on N: the chain runs of one seed at N = 3 and N = 4 train the same four):
    writes the run's config.json and copies the pairs into its curriculum folder, so that
    ``marl.train --resume`` goes on to the ranking. Returns the source used, or None (nothing
    copied) where no source holds them all."""
    if not cfg.pair_candidates:
        raise ValueError(f"adopt_pairs: the run trains no pair candidates (pair_candidates = {cfg.pair_candidates!r}; "
                         "expected a chain curriculum's run, pair_candidates >= 1)")
    run_dir = Path(run_dir)
    staging = run_dir.with_name(run_dir.name + ".adopting")
    shutil.rmtree(staging, ignore_errors=True)  # what a copy cut short left
    if run_dir.exists() and any(run_dir.iterdir()):
        return None  # begun: its own pairs (or `_pending_pairs`' check of them) decide
    wanted = pair_configs(cfg)

    def holds(src: Path) -> bool:
        for k, pc in enumerate(wanted):
            held = _held_pair(folder(src) / f"pair-{k}", pc)
            # The same settings, trained to this run's budget exactly (not past it).
            if held is None or held[0] or held[2] != pc.total_steps or held[1] < pc.total_steps:
                return False
        return True

    for src in sources:
        src = Path(src)
        if src.resolve() == run_dir.resolve() or not holds(src):
            continue
        for k in range(len(wanted)):
            shutil.copytree(folder(src) / f"pair-{k}", folder(staging) / f"pair-{k}")
        atomic_write_text(staging / "config.json", json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        if run_dir.exists():
            run_dir.rmdir()  # empty
        staging.rename(run_dir)  # whole, or not there
        return src
    return None


def read_ranking(path: Path, cfg) -> dict:
    """A run's ranking.json, checked against the run (`cfg`): a dict for its chain length whose
    ``chains`` are rows with a body and a head among its pair candidates and a number for the
    ratio and the steps, best first. ValueError naming the file and what is wrong (remove it,
    and --resume ranks the chains again)."""
    try:
        ranking = json.loads(Path(path).read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON ({e}): remove it and resume to rank the chains again") from None
    problem = None
    if not isinstance(ranking, dict) or not isinstance(ranking.get("chains"), list) or not ranking["chains"]:
        problem = "expected a dict with a non-empty list of chains"
    elif ranking.get("n_swimmers") != cfg.n_swimmers:
        problem = f"a ranking of chains of {ranking.get('n_swimmers')!r} swimmers, the run's are of {cfg.n_swimmers}"
    else:
        index = lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 <= v < cfg.pair_candidates
        number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
        for i, row in enumerate(ranking["chains"]):
            if not (isinstance(row, dict) and index(row.get("body")) and index(row.get("head")) and number(row.get("ratio_to_single"))
                    and number(row.get("steps")) and number(row.get("score"))):
                problem = (f"chain {i} is not a ranked chain of the run's {cfg.pair_candidates} pair candidates (body and head in "
                           f"[0, {cfg.pair_candidates}), numbers for score, ratio_to_single and steps), got {row!r}"[:300])
                break
    if problem:
        raise ValueError(f"{path}: {problem}: remove it and resume to rank the chains again")
    return ranking


def in_curriculum(cfg, run_dir: Path) -> bool:
    """The run makes its start (--pair-candidates) and has not begun its own PPO (no last.pt)."""
    return bool(cfg.pair_candidates) and not (Path(run_dir) / "last.pt").is_file()


def run(configs: list, run_dirs: list, resume: bool, progress: bool = True) -> list[dict]:
    """The runs of `configs` (replicas, one folder each) through the chain curriculum: where
    they have not begun their PPO, config.json first (so that --resume finds the run), the
    stages not done yet (`prepare`), then `marl.train.train_replicas` from each run's student;
    runs past the curriculum are resumed where they stand. A group with runs on both sides is
    refused, naming them (resume them separately)."""
    from marl.train import train_replicas

    pending = [in_curriculum(c, d) for c, d in zip(configs, run_dirs)]
    if not any(pending):
        return train_replicas(configs, run_dirs, resume, progress)
    if not all(pending):
        inside = [str(d) for d, p in zip(run_dirs, pending) if p]
        past = [str(d) for d, p in zip(run_dirs, pending) if not p]
        raise ValueError(f"{', '.join(inside)} still in the chain curriculum, {', '.join(past)} past it (in PPO): "
                         "a group resumes together only where its runs stand at one stage; resume them separately")
    for c, run_dir in zip(configs, run_dirs):
        atomic_write_text(Path(run_dir) / "config.json", json.dumps(dataclasses.asdict(c), indent=2) + "\n")
    prepare(configs, run_dirs, progress)
    return train_replicas(configs, run_dirs, False, progress, starts=[student_dir(d) for d in run_dirs])


def prepare(configs: list, run_dirs: list, progress: bool = True) -> None:
    """Stages 1 - 3 for the runs of `configs` (replicas: the same settings but the seed), one
    run folder each, where they are not done yet: the pair candidates of every run trained
    together as replicas, each run's chains ranked and its best distilled. Afterwards each
    run's start is `student_dir(run_dir)`."""
    from marl.distill import ChainTeacher, Teacher, distill
    from marl.run_folder import find_checkpoint
    from marl.train import train_replicas
    from marl.train_config import lengths_of

    for cs, ds, resume in _pending_pairs(configs, run_dirs):
        print(f"curriculum: {'continuing' if resume else 'training'} {len(ds)} centralized pair candidate(s): "
              f"{', '.join(map(str, ds))}", file=sys.stderr)
        train_replicas(cs, ds, resume, progress)
    for cfg, run_dir in zip(configs, run_dirs):
        student = student_dir(run_dir)
        for stage, kind in ((folder(run_dir), "folder"), (folder(run_dir) / "ranking.json", "file"), (student, "folder"),
                            (folder(run_dir) / "student.partial", "folder")):
            check_plain(stage, kind)  # a link in a stage's place is refused, never followed
        if student.joinpath("best.pt").is_file():
            continue
        if student.exists():  # a student folder without its policy: not a stage that finished
            print(f"curriculum: {student} holds no best.pt (an incomplete stage): distilling it again", file=sys.stderr)
            shutil.rmtree(student)
        pairs = [folder(run_dir) / f"pair-{k}" for k in range(cfg.pair_candidates)]
        ranking_file = folder(run_dir) / "ranking.json"
        if ranking_file.is_file():
            ranking = read_ranking(ranking_file, cfg)
        else:
            for p in pairs:
                find_checkpoint(p)  # FileNotFoundError naming a pair that has no policy
            print(f"curriculum: ranking the {len(pairs) ** 2} chains of {cfg.n_swimmers} that {run_dir}'s pairs make", file=sys.stderr)
            rows = rank(pairs, cfg.n_swimmers, RANK_STEPS, progress=progress)
            ranking = {"n_swimmers": cfg.n_swimmers, "pairs": [str(p) for p in pairs], "chains": rows}
            atomic_write_text(ranking_file, json.dumps(ranking, indent=1) + "\n")
        top = ranking["chains"][0]
        print(f"curriculum: {run_dir}: the chain of body pair-{top['body']} and head pair-{top['head']}, ratio "
              f"{top['ratio_to_single']:.3f} over {top['steps']} steps; distilling it on lengths "
              f"{','.join(map(str, lengths_of(cfg)))}", file=sys.stderr)
        teacher = ChainTeacher(Teacher(pairs[top["body"]]), Teacher(pairs[top["head"]]))
        partial = folder(run_dir) / "student.partial"
        if partial.exists():
            shutil.rmtree(partial)  # an interrupted distillation is run again
        distill(teacher, partial, seed=cfg.seed, lengths=lengths_of(cfg), best_by="own", progress=progress, **DISTILL)
        partial.rename(student)  # whole, or not there
