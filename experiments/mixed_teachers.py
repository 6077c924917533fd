"""Which swimmer's rule breaks a chain: centralized pair agents as a chain's controllers, the
head from one agent and every other swimmer from another.

    python experiments/mixed_teachers.py --body RUN_A --head RUN_B [--n-swimmers 3] [--steps 16384]
    python experiments/mixed_teachers.py --body DIR/exact_values.npz --head DIR/exact_values.npz
    python experiments/mixed_teachers.py --rank RUN [RUN ...] [--n-swimmers 3] [--mixed]

A centralized pair agent drives a chain pairwise as `marl.distill.Teacher` labels it: every
swimmer with a neighbour behind takes the agent's action for the front of the pair it forms
with that neighbour, the rear swimmer the action for the rear of the last pair. Here the head
(the swimmer with nobody ahead) takes `--head`'s action for the front of the pair it forms
with the swimmer behind, and every other swimmer `--body`'s: so the rear pair is the body
agent's own pair, and the head is a pair agent's front swimmer facing a follower that is not
its own partner. With --head and --body the same run it is that agent's chain. Swapping two
agents' heads tells whether a chain that collides fails at its head or in its body.

`--rank` replays each agent's own chain (head and body the same agent) and prints them best
first, scored as `marl.train` scores a chain that ends early: the ratio times the share of the
replay it lasted. It picks, among several pair agents, the teacher whose pairwise chain swims
(docs/RESULTS.md, "How often a centralized pair makes a chain"): which agent that is cannot be
told from its pair's speed. With `--mixed` it replays every chain the agents make, the head
from one and the body from another (`marl.curriculum.rank`, the chain curriculum's ranking:
K x K chains, side by side in one replay), best first.

Either role also takes the exact solution of the pair's task (`experiments/exact_solution.py`'s
exact_values.npz) in place of a run: its greedy joint action at each pair's arm configuration
and the grid's nearest gap, labelled pairwise as a pair agent's. Its chain is the chain the best
pair there is makes pairwise: a bound on what any pair teacher gives this way. A diagnostic; it
trains nothing.

Deterministic replay from the extension of the paper's start (every arm extended, gaps 20),
`marl.evaluate.rollout`; prints one JSON line: the ratio over the steps the episode lasted,
the steps, whether it ended at a bound or in contact, the smallest and largest gap, the ratio
over its last quarter (with --rank one line per agent, each with its score).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def mixed_controller(body, head, n: int):
    """A TensorDict module reading the joint state of `n` swimmers and writing every swimmer's
    action: the head's from `head`, the others' from `body` (`marl.distill.ChainTeacher` of
    two centralized pairs' `marl.distill.Teacher` or `ExactPair`)."""
    from marl.curriculum import teacher_controller
    from marl.distill import ChainTeacher

    return teacher_controller(ChainTeacher(body, head), n)


class ExactPair:
    """The exact solution's greedy pair policy (exact_values.npz) in a centralized pair agent's
    role: `act` labels a chain pairwise as `marl.distill.Teacher` labels a pair agent's, each
    pair's action the greedy joint action at its arm configuration and the grid's nearest gap;
    `cfg` is the task it was solved for (the pair's defaults)."""

    def __init__(self, npz: Path):
        import numpy as np

        from marl.train_config import TrainConfig, swimmer_config

        ex = np.load(npz)
        n = int(ex["n_swimmers"]) if "n_swimmers" in ex else 2
        if n != 2:
            raise ValueError(f"{npz} is the exact solution of a chain of {n}: a pair agent's role takes the pair's (exact_solution.py --n-swimmers 2)")
        self.grid, self.policy = ex["grid"], ex["policy"]
        self.path, self.joint, self.n_swimmers = Path(npz), True, 2  # a pair agent's role (`marl.distill.ChainTeacher`)
        self.cfg = TrainConfig()
        self.sc = swimmer_config(self.cfg)

    def logits(self, pairs):
        """One-hot logits (..., 8) of the greedy joint action for pair joint states (..., 5):
        four arms, then the gap scaled to [0, 1] as the joint state holds it."""
        import numpy as np
        import torch

        from marl.joint import arm_config, n_joint_actions

        p, sc, grid = pairs.numpy().astype(np.float64), self.sc, self.grid
        c = arm_config((p[..., :4] > 0.5).reshape(*p.shape[:-1], 2, 2))
        d = sc.d_lower + p[..., 4] * (sc.d_upper - sc.d_lower)
        i = np.clip(np.rint((d - grid[0]) / (grid[1] - grid[0])).astype(int), 0, len(grid) - 1)
        out = np.zeros(p.shape[:-1] + (n_joint_actions(2),), np.float32)
        np.put_along_axis(out, self.policy[c, i][..., None], 1.0, -1)
        return torch.from_numpy(out)

    def act(self, td):
        """(B, N) int64 codes: the greedy pair policy's actions, pairwise, on the batch's states."""
        from marl.distill import pairwise_actions

        return pairwise_actions(self.logits, td["state"])


def pair_agent(path: Path):
    """The `marl.distill.Teacher` of a centralized pair run, or of the exact solution
    (an .npz); ValueError naming the run otherwise."""
    from marl import algorithms
    from marl.distill import Teacher

    if path.suffix == ".npz":
        if not path.is_file():
            raise FileNotFoundError(f"no exact solution at {path}")
        return ExactPair(path)
    teacher = Teacher(path)
    if not (algorithms.get(teacher.cfg.mode).joint_action and teacher.n_swimmers == 2):
        raise ValueError(f"{path}: a centralized pair agent is needed, got --mode {teacher.cfg.mode} with {teacher.n_swimmers} swimmers")
    return teacher


def chain_replay(body, head, n: int, steps: int) -> dict:
    """Deterministic replay of the chain of `n` whose head acts as `head` and every other
    swimmer as `body` (pair agents), from the paper's start (`marl.curriculum.chain_replay`):
    how it swam, and its score."""
    from marl.curriculum import chain_replay as replay
    from marl.distill import ChainTeacher

    return replay(ChainTeacher(body, head), n, steps)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="experiments/mixed_teachers.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--body", type=Path, help="the centralized pair run (or exact_values.npz) that drives every swimmer but the head")
    ap.add_argument("--head", type=Path, help="the centralized pair run (or exact_values.npz) that drives the head")
    ap.add_argument("--rank", type=Path, nargs="+", metavar="RUN",
                    help="instead of --body and --head: each of these agents' own chain, best first")
    ap.add_argument("--mixed", action="store_true", help="with --rank: every (body, head) chain of the agents, not only each one's own")
    ap.add_argument("--n-swimmers", type=int, default=3, help="chain length (default 3)")
    ap.add_argument("--steps", type=int, default=16384, help="steps of the replay (default one episode, 16384)")
    args = ap.parse_args(argv)
    if args.rank is not None and (args.body is not None or args.head is not None):
        ap.error("--rank replays each agent's own chain: give it without --body and --head")
    if args.mixed and args.rank is None:
        ap.error("--mixed ranks the chains of the agents of --rank RUN [RUN ...]: give those")
    if args.rank is None and (args.body is None or args.head is None):
        ap.error("give --body and --head (a mixed chain), or --rank RUN [RUN ...] (each agent's own chain)")
    if not 3 <= args.n_swimmers <= 64:
        ap.error(f"--n-swimmers must be an integer in [3, 64] (a chain with a body behind its head's pair), got {args.n_swimmers}")
    if not 1 <= args.steps <= 2**20:
        ap.error(f"--steps must be an integer in [1, {2**20}], got {args.steps}")
    try:
        agents = {p: pair_agent(p) for p in (args.rank or [args.body, args.head])}
    except (ValueError, FileNotFoundError) as e:
        ap.error(str(e))
    import torch

    torch.set_num_threads(1)
    if args.rank is None:
        ev = chain_replay(agents[args.body], agents[args.head], args.n_swimmers, args.steps)
        ev.pop("score")
        print(json.dumps({"body": str(args.body), "head": str(args.head), "n_swimmers": args.n_swimmers, **ev}))
        return 0
    if args.mixed:
        from marl.curriculum import rank

        if any(p.suffix == ".npz" for p in args.rank):
            ap.error("--mixed ranks centralized pair runs; an exact solution goes with --body / --head")
        for row in rank(args.rank, args.n_swimmers, args.steps):
            print(json.dumps({**row, "body": str(args.rank[row["body"]]), "head": str(args.rank[row["head"]]), "n_swimmers": args.n_swimmers}))
        return 0
    rows = []
    for path in args.rank:
        ev = chain_replay(agents[path], agents[path], args.n_swimmers, args.steps)
        rows.append({"agent": str(path), "n_swimmers": args.n_swimmers, "score": ev.pop("score"), **ev})
    for row in sorted(rows, key=lambda r: -r["score"]):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
