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
episode (`marl.evaluate.rollout`) and its ratio to a lone swimmer written to DIR/result.json.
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
except ImportError:  # the project's own environment: only the docstring's command makes sense there
    TaskClass = None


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


def train(algorithm: str, seed: int, frames: int, out: Path) -> dict:
    from benchmarl.algorithms import IppoConfig, MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from marl.evaluate import rollout, summarize

    algo = {"mappo": MappoConfig, "ippo": IppoConfig}[algorithm].get_from_yaml()
    exp = ExperimentConfig.get_from_yaml()
    exp.max_n_frames = int(frames)
    exp.sampling_device = exp.train_device = "cpu"
    exp.loggers = ["csv"]
    exp.create_json = True
    exp.save_folder = str(out)
    exp.evaluation_interval = max(exp.evaluation_interval, exp.on_policy_collected_frames_per_batch)
    exp.checkpoint_interval = 0
    out.mkdir(parents=True, exist_ok=True)
    task = swimmer_task()
    experiment = Experiment(task=task, algorithm_config=algo, model_config=MlpConfig.get_from_yaml(),
                            critic_model_config=MlpConfig.get_from_yaml(), seed=seed, config=exp)
    t0 = time.perf_counter()
    experiment.run()
    wall = time.perf_counter() - t0
    sc = SwimmerConfig.from_kwargs(**{k: v for k, v in TASK_CONFIG.items() if k != "max_steps"})
    trace = rollout(experiment.policy, "ctde", sc, sc.max_steps, deterministic=True)
    res = {"algorithm": algorithm, "seed": seed, "frames": int(frames), "train_wall_s": round(wall, 1), **summarize(trace, sc)}
    from marl.io import atomic_write_text

    atomic_write_text(out / "result.json", json.dumps(res, indent=2, default=float) + "\n")
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only check the env under this torchrl")
    ap.add_argument("--algorithm", choices=["mappo", "ippo"], default="mappo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=6_000_000)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.check:
        check()
        return 0
    if args.out is None:
        ap.error("--out is required for a training run")
    if args.frames < 1:
        ap.error(f"--frames must be >= 1, got {args.frames}")
    res = train(args.algorithm, args.seed, args.frames, args.out)
    print(json.dumps({k: res[k] for k in ("algorithm", "seed", "frames", "train_wall_s", "ratio_to_single", "lag", "gap_min", "gap_max")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
