"""Can one swimmer policy hold the chain's optimum? The exact solution as the any-length
actor's teacher.

    python experiments/exact_students.py DIR/exact_values.npz --out STUDENT [--task RUN] [--seed S]
        [marl.distill's options: --rounds 8 --steps 512 --n-envs 64 --episode-steps 1024 ...] [--threads 1]

`experiments/exact_solution.py` solves the task of a pair or a chain of three exactly; its
greedy joint action at every arm configuration and grid point of the gaps (exact_values.npz)
is here the teacher of `marl.distill`: every swimmer-step is labelled with that swimmer's part
of the greedy joint action at the configuration and the grid point nearest to the gaps (the
`nearest` replay of exact_solution.py, which for the chain of three without the soft band,
grid 0.25, swims a whole episode at 1.264: docs/RESULTS.md). The student is ctde's actor for
any chain length (shared, no swimmer index, sensing its neighbours' arms, every neighbour
behind and the chain's ends), fitted by DAgger on chains of the solution's length; its run
folder is `marl.distill`'s, which `marl.evaluate`, `experiments/chain_transfer.py` and
`marl.train --init-actor` read. Prints one JSON line: the teacher's own deterministic replay
from the paper's start (``--eval-steps``) and the student's best round (distill.csv's row);
writes the teacher's replay as the paper's Fig. 2 (`marl.figures.fig2`) to STUDENT/teacher_gait.png
(``python -m marl.figures STUDENT --out DIR`` draws the student's).

A swimmer sees its own arms, its neighbours' arms and its adjacent gaps, not the whole chain:
where the optimum's action depends on more than that, no student reproduces it, and the
agreement in distill.csv (before each round's fit) says how far it falls short. So the
student's ratio is what the optimum is worth to a decentralized swimmer that copies it, and
its replays at other lengths what that swimmer does in chains it was not shown. A diagnostic
of what the decentralized actor can represent; nothing here is a training recipe.

The students' task (the resets a round restarts from, the discount, the soft bound) is
``--task RUN``'s config.json with the solution's swimmer count, whose discount and d_soft
must be the solution's, or the teacher would answer a task the student is not set (default:
the training defaults with the solution's discount and d_soft)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


class ExactTeacher:
    """exact_values.npz's greedy policy in a centralized teacher's role for `marl.distill`
    (the interface of `marl.distill.Teacher`): `act` gives every swimmer its part of the greedy
    joint action at the batch's arm configurations and the grid points nearest to their gaps;
    `cfg` is the task, with the solution's swimmer count, discount and d_soft."""

    def __init__(self, npz: Path, task=None):
        from marl import algorithms
        from marl.train_config import TrainConfig, swimmer_config, validate

        npz = Path(npz)
        if not npz.is_file():
            raise FileNotFoundError(f"no exact solution at {npz}")
        ex = np.load(npz)
        missing = [k for k in ("grid", "policy", "gamma") if k not in ex]
        if missing:
            raise ValueError(f"{npz} is not exact_solution.py's exact_values.npz: it lacks {', '.join(missing)}")
        self.n = int(ex["n_swimmers"]) if "n_swimmers" in ex else 2
        self.grid, self.policy = np.asarray(ex["grid"], float), np.asarray(ex["policy"])
        d_soft = float(ex["d_soft"]) if "d_soft" in ex else swimmer_config(TrainConfig()).d_soft
        gamma = float(ex["gamma"])
        task = TrainConfig(gamma=gamma, d_soft=d_soft) if task is None else task
        for name, ours, theirs in (("gamma", task.gamma, gamma), ("d_soft", task.d_soft, d_soft)):
            if not np.isclose(ours, theirs):
                raise ValueError(f"the task's {name} is {ours:g} but {npz} solves {name} {theirs:g}: "
                                 f"give --task a run of {name} {theirs:g}")
        joint_mode = next(m for m in algorithms.MODES if algorithms.get(m).joint_action)
        # The task, as a centralized run's (what only ctde's and ippo's actors and critics take, reset).
        self.cfg = dataclasses.replace(task, mode=joint_mode, n_swimmers=self.n, share_actor=False, critic_input="state",
                                       train_lengths=[], init_actor="", critic_warmup_steps=0)
        validate(self.cfg)
        self.sc = swimmer_config(self.cfg)
        self.path = npz

    @property
    def n_swimmers(self) -> int:
        return self.n

    def check_student(self, student) -> None:
        """A centralized teacher reads the joint state, whatever the student senses."""

    def check_length(self, m: int, flag: str = "--lengths") -> None:
        """The solution labels chains of its own length only: ValueError naming `m` otherwise."""
        if m != self.n:
            raise ValueError(f"{flag} holds {m}: the exact solution at {self.path} is of {self.n} swimmers and labels those only")

    def joint_actions(self, state: np.ndarray) -> np.ndarray:
        """(B,) greedy joint action indices (`marl.joint`'s) at joint states (B, 3n - 1): the
        arm configuration's and the nearest grid point's."""
        from marl.joint import arm_config
        from marl.layout import state_arm_columns, state_gap_columns

        n, sc, grid = self.n, self.sc, self.grid
        state = np.asarray(state, float)
        c = arm_config(state[:, state_arm_columns(n)].reshape(-1, n, 2) > 0.5)
        d = sc.d_lower + state[:, state_gap_columns(n)] * (sc.d_upper - sc.d_lower)
        lo = np.clip(np.searchsorted(grid, d, side="right") - 1, 0, len(grid) - 2)
        i = np.where(d - grid[lo] > grid[lo + 1] - d, lo + 1, lo)  # nearest grid point, clipped to the grid
        return self.policy[(c,) + tuple(i[:, k] for k in range(n - 1))]

    def act(self, td) -> np.ndarray:
        """(B, N) int64 codes: each swimmer's part of the greedy joint action."""
        from marl import joint

        return joint.decode(self.joint_actions(td["state"].numpy()), self.n)


def controller(teacher):
    """A TensorDict module reading joint states and writing every swimmer's action, the
    teacher's (`marl.evaluate.rollout` replays it as it replays a run's actor)."""
    import torch
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    from marl.torchrl_env import GROUP

    class Exact(torch.nn.Module):
        def forward(self, state):
            return torch.from_numpy(teacher.act(TensorDict({"state": state}, batch_size=state.shape[:-1])))

    return TensorDictModule(Exact(), in_keys=["state"], out_keys=[(GROUP, "action")])


def replay(teacher, steps: int, figure: Path | None = None) -> dict:
    """The teacher's deterministic replay from the paper's start (`marl.evaluate.summarize`),
    and its Fig. 2 (`marl.figures.fig2`: gaps, displacements, arm states) at `figure`."""
    import torch

    from marl.algorithms.mappo import Mappo  # a decentralized mode: every swimmer's own action
    from marl.evaluate import rollout, summarize
    from marl.train_config import swimmer_config

    sc = swimmer_config(teacher.cfg)
    with torch.no_grad():
        trace = rollout(controller(teacher), Mappo.name, sc, steps, True)
    summary = summarize(trace, sc)
    if figure is not None:
        from marl.figures import fig2

        fig2(trace, summary, figure.parent, figure.name)
    return summary


def main(argv: list[str] | None = None) -> int:
    from marl.cli import ArgumentParser, check_threads, use_threads
    from marl.distill import add_dagger_arguments, dagger_kwargs, distill

    ap = ArgumentParser(prog="experiments/exact_students.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("exact", type=Path, help="exact_solution.py's exact_values.npz")
    ap.add_argument("--out", type=Path, required=True, help="the student's run folder (new)")
    ap.add_argument("--task", type=Path, default=None, help="a run folder whose config.json sets the students' task (default the training defaults)")
    add_dagger_arguments(ap)
    args = ap.parse_args(argv)
    check_threads(ap, args.threads)
    use_threads(args.threads)
    from marl.run_folder import read_config

    try:
        task = read_config(args.task) if args.task is not None else None
        teacher = ExactTeacher(args.exact, task)
        rows = distill(teacher, args.out, **dagger_kwargs(args))
    except (ValueError, FileNotFoundError) as e:
        ap.error(str(e))
    keys = ("ratio_to_single", "steps", "terminated", "gap_min", "gap_max", "ratio_last_quarter")
    own = replay(teacher, args.eval_steps, args.out / "teacher_gait.png")
    best = max(rows, key=lambda r: r["det_ratio_to_single"])
    print(json.dumps({"out": str(args.out), "teacher": {k: own.get(k) for k in keys},
                      "student_best_round": {k: best[k] for k in ("round", "agreement_before_fit", "det_ratio_to_single", "det_steps",
                                                                   "det_ratio_last_quarter")}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
