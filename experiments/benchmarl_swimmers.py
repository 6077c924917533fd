"""The swimmer task in BenchMARL, and BenchMARL's MAPPO / IPPO on it with BenchMARL's own
default configs, scored as `marl.evaluate` scores our runs.

BenchMARL 1.5.2 pins torchrl >= 0.10, < 0.12 while the project runs on torchrl 0.15, so it gets
its own virtualenv, which reuses this machine's torch and the project's editable install (one
command, from the repository root):

    python -m venv --system-site-packages .venv-benchmarl && .venv-benchmarl/bin/pip install "benchmarl==1.5.2" "torchrl>=0.10,<0.12" "tensordict>=0.10,<0.12"

then

    .venv-benchmarl/bin/python experiments/benchmarl_swimmers.py --check            # the env under that torchrl
    .venv-benchmarl/bin/python experiments/benchmarl_swimmers.py --algorithm mappo --seed 0 --frames 6000000 --out DIR

The task is the one `marl.train` trains ctde and ippo on: the batched `SwimmerEnv` (its
systems are BenchMARL's vectorized envs), each swimmer sensing its neighbours' arms,
1,024-step training episodes from random resets (gaps 6 - 30), the joint state offered to
centralized critics. BenchMARL's defaults decide everything else (MAPPO / IPPO configs, MLP
models, 6,000 frames per batch over 10 systems, its learning rate and epochs). At the end the
trained policy is replayed deterministically from the paper's start for a whole 16,384-step
episode (`marl.evaluate.rollout`) and its ratio to a lone swimmer written to DIR/result.json,
with the commit of the code that wrote it.

At each of BenchMARL's evaluations (every 120,000 frames by its default, and after the first
iteration) the policy is also replayed from the paper's start for ``--eval-steps`` steps, as
`marl.train` evaluates its runs, into DIR/metrics.csv (frames, wall time, ratio, lag, gaps);
result.json adds the frames and wall time at which that ratio first reached 1.05 and 1.2. A
BenchMARL checkpoint is kept at every evaluation: the same command again resumes from it.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl.data import Composite  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from marl.config import SwimmerConfig  # noqa: E402
from marl.torchrl_env import GROUP, SwimmerEnv  # noqa: E402

TASK_CONFIG = {"sense_neighbour_arms": True, "max_steps": 1024, "reset_gap_low": 6.0, "reset_gap_high": 30.0}


try:
    from benchmarl.environments.common import TaskClass
    from benchmarl.experiment.callback import Callback
except ImportError:  # the project's own environment: only the docstring's command makes sense there
    TaskClass = Callback = None


class SwimmersTask(TaskClass or object):
    """The swimmer task as a BenchMARL `TaskClass` (config: `SwimmerConfig` fields)."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed, device) -> Callable[[], EnvBase]:
        if continuous_actions:
            raise ValueError("the swimmers' actions are discrete (idle, toggle arm 1, toggle arm 2)")
        cfg = copy.deepcopy(self.config)
        return lambda: SwimmerEnv(batch_size=num_envs, seed=0 if seed is None else int(seed), device=device, **cfg)

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(env.config.max_steps)

    def group_map(self, env: EnvBase) -> dict:
        return {GROUP: [f"swimmer_{k}" for k in range(env.n_swimmers)]}

    def observation_spec(self, env: EnvBase) -> Composite:
        return Composite({GROUP: env.observation_spec_unbatched[GROUP].clone()})

    def info_spec(self, env: EnvBase):
        return None

    def state_spec(self, env: EnvBase):
        return Composite(state=env.observation_spec_unbatched["state"].clone())

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase):
        return None

    def get_reward_sum_transform(self, env: EnvBase):
        # The env has the team reward at the root and per swimmer; BenchMARL reads the group's.
        from torchrl.envs import RewardSum

        return RewardSum(in_keys=[(GROUP, "reward")], reset_keys=["_reset"])

    @staticmethod
    def env_name() -> str:
        return "swimmers"


def swimmer_task(config: dict | None = None) -> SwimmersTask:
    """The task with `config` (default TASK_CONFIG), its settings checked by `SwimmerConfig`."""
    if TaskClass is None:
        raise SystemExit("BenchMARL is not installed here; make its virtualenv with the command in this file's docstring")
    config = dict(config or TASK_CONFIG)
    SwimmerConfig.from_kwargs(**config)  # a bad setting is named here
    return SwimmersTask(name="pair", config=config)


def check() -> None:
    """TorchRL's spec check of the task's env under this virtualenv's torchrl, and one batch."""
    import torchrl
    from torchrl.envs.utils import check_env_specs

    task = swimmer_task()
    env = task.get_env_fun(4, False, 0, "cpu")()
    check_env_specs(env, seed=0)
    td = env.rollout(8)
    print(json.dumps({"torchrl": torchrl.__version__, "check_env_specs": "passed", "rollout": list(td.batch_size),
                      "group_map": task.group_map(env)}))


class MarlEvaluation(Callback or object):
    """At the end of each BenchMARL evaluation: `marl.train`'s deterministic replay from the
    paper's start, a row of DIR/metrics.csv (`rows` holds the earlier ones). A module-level
    class: BenchMARL pickles its callbacks."""

    def __init__(self, out: Path, sc: SwimmerConfig, eval_steps: int, rows: list, wall0: float):
        super().__init__()
        self.out, self.sc, self.eval_steps, self.rows, self.wall0 = out, sc, eval_steps, rows, wall0
        self.t0 = time.perf_counter()

    def on_evaluation_end(self, rollouts):
        from marl.evaluate import rollout, summarize
        from marl.io import write_csv

        ex, sc = self.experiment, self.sc
        wall = self.wall0 + time.perf_counter() - self.t0
        ev = summarize(rollout(ex.policy, "ctde", sc, self.eval_steps, deterministic=True), sc)
        self.rows[:] = [r for r in self.rows if int(r["steps"]) < ex.total_frames]
        self.rows.append({"steps": ex.total_frames, "wall_s": round(wall, 1), "det_ratio_to_single": ev["ratio_to_single"],
                          "det_lag": ev.get("lag"), "det_gap_min": ev["gap_min"], "det_gap_max": ev["gap_max"]})
        write_csv(self.out / "metrics.csv", self.rows)
        print(f"{ex.total_frames} frames, {wall:.0f} s: ratio {ev['ratio_to_single']:.3f}, lag {ev.get('lag')}", flush=True)


THRESHOLDS = (1.05, 1.2)


def train(algorithm: str, seed: int, frames: int, out: Path, eval_steps: int = 4096, final_eval_steps: int | None = None,
          evaluation_interval: int | None = None) -> dict:
    """Trains (or resumes from its last checkpoint) BenchMARL's `algorithm` in `out`. At each of
    BenchMARL's evaluations the policy is also replayed deterministically from the paper's start
    for `eval_steps` steps (`marl.evaluate`, as `marl.train` evaluates) into out/metrics.csv;
    result.json gets the final policy's whole-episode replay and the time to 1.05 and 1.2."""
    from benchmarl.algorithms import IppoConfig, MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from marl.evaluate import rollout, summarize
    from marl.io import atomic_write_text, read_csv
    from marl.run_folder import code_version

    algo = {"mappo": MappoConfig, "ippo": IppoConfig}[algorithm].get_from_yaml()
    exp = ExperimentConfig.get_from_yaml()
    exp.max_n_frames = int(frames)
    exp.sampling_device = exp.train_device = "cpu"
    exp.loggers = ["csv"]
    exp.create_json = True
    exp.save_folder = str(out)
    exp.evaluation_interval = max(evaluation_interval or exp.evaluation_interval, exp.on_policy_collected_frames_per_batch)
    # A checkpoint at every evaluation (the last one kept) makes the run resumable.
    exp.checkpoint_interval = exp.evaluation_interval
    exp.keep_checkpoints_num = 1
    out.mkdir(parents=True, exist_ok=True)
    exp.checkpoint_at_end = True
    checkpoints = sorted(out.glob("*/checkpoints/checkpoint_*.pt"), key=lambda f: int(f.stem.split("_")[-1]))
    rows, wall0 = [], 0.0
    if checkpoints:
        exp.restore_file = str(checkpoints[-1])
        done = int(checkpoints[-1].stem.split("_")[-1])
        # The evaluations up to the checkpoint stand; the wall time goes on from there.
        rows = [r for r in read_csv(out / "metrics.csv") if int(r["steps"]) <= done]
        wall0 = float(rows[-1]["wall_s"]) if rows else 0.0
        print(f"resuming from {checkpoints[-1]}")
    sc = SwimmerConfig.from_kwargs(**{k: v for k, v in TASK_CONFIG.items() if k != "max_steps"})
    t0 = time.perf_counter()
    task = swimmer_task()
    experiment = Experiment(task=task, algorithm_config=algo, model_config=MlpConfig.get_from_yaml(),
                            critic_model_config=MlpConfig.get_from_yaml(), seed=seed, config=exp,
                            callbacks=[MarlEvaluation(out, sc, eval_steps, rows, wall0)])
    experiment.run()
    wall = wall0 + time.perf_counter() - t0
    first = {}
    for t in THRESHOLDS:
        hit = next((r for r in rows if float(r["det_ratio_to_single"]) >= t), None)
        first[str(t)] = None if hit is None else {"steps": int(hit["steps"]), "wall_s": float(hit["wall_s"])}
    trace = rollout(experiment.policy, "ctde", sc, final_eval_steps or sc.max_steps, deterministic=True)
    res = {"algorithm": algorithm, "seed": seed, "frames": int(frames), "train_wall_s": round(wall, 1), "time_to": first,
           "code": code_version(), **summarize(trace, sc)}
    atomic_write_text(out / "result.json", json.dumps(res, indent=2, default=float) + "\n")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only check the env under this torchrl")
    ap.add_argument("--algorithm", choices=["mappo", "ippo"], default="mappo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=6_000_000)
    ap.add_argument("--eval-steps", type=int, default=4096, help="steps of the replay at each evaluation")
    ap.add_argument("--final-eval-steps", type=int, default=None, help="steps of the final replay (default a whole episode)")
    ap.add_argument("--evaluation-interval", type=int, default=None,
                    help="frames between evaluations and checkpoints, a multiple of 6,000 (default BenchMARL's 120,000)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.check:
        check()
        return 0
    if args.out is None:
        ap.error("--out is required for a training run")
    for name in ("frames", "eval_steps", "final_eval_steps", "evaluation_interval"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    res = train(args.algorithm, args.seed, args.frames, args.out, args.eval_steps, args.final_eval_steps, args.evaluation_interval)
    print(json.dumps({k: res[k] for k in ("algorithm", "seed", "frames", "train_wall_s", "time_to", "ratio_to_single", "lag", "gap_min", "gap_max")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
