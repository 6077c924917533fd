"""Stable-Baselines3 PPO at the paper's Table 1 on the swimmer task, evaluated as `marl.train`
evaluates its runs: what a researcher without this project would train, and how fast it learns.

    pip install -e ".[train,bench]"
    python experiments/sb3_swimmers.py --physics rust --seed 0 --total-steps 6000000 --out DIR

The agent is the paper's: one policy over the joint state choosing one of the 8 joint
actions, SB3's `PPO("MlpPolicy")` with Table 1's settings (lr 1e-4, 16,384 steps per update,
minibatch 256, 10 epochs, gamma 0.9997, GAE lambda 0.95, clip 0.2, 128-128-64 tanh networks for
the actor and the critic) on one environment: `marl.env.JointActionEnv` (`--physics rust`) or
`NumpyJointEnv` (`--physics numpy`, experiments/numpy_swimmers.py, RK4 with 32 substeps). The
task is the one `marl.train --preset paper` trains on (16,384-step episodes, random resets
with gaps in [6, 30), Eq. 4's reward).

Every `--eval-every` steps (at the end of the update that crosses it) the policy is replayed
deterministically from the paper's start for `--eval-steps` steps by `marl.evaluate.rollout`,
the same replay and the same numbers as `marl.train`'s evaluations, always on the Rust physics
(the two agree to 1e-9 per step). DIR gets, each written atomically:

- ``metrics.csv``: one row per evaluation: steps, training wall time, ratio to a lone swimmer,
  lag, smallest and largest gap of the last quarter;
- ``last.pt`` (after every evaluation) and ``best.pt`` (the best evaluation ratio so far):
  the policy's and the optimizer's state as tensors and the step and update counts, read back
  with ``torch.load(weights_only=True)`` (SB3's own zip carries a cloudpickle payload that runs
  code when loaded: a run folder here is data only), and ``state.json`` (steps, wall time, best
  ratio, the first steps and wall time at which the ratio reached 1.05 and 1.2, the commit
  each stretch of the run ran);
- ``result.json`` at the end: the same whole-episode deterministic replay of best.pt and
  last.pt that `marl.evaluate` makes of a run folder, and the time to learn.

Run the same command again to resume an interrupted run from last.pt (a fresh SB3 PPO of the
same settings gets the saved policy, optimizer and counts; the environment restarts from a
fresh reset, so a resumed run is not bit-identical to an uninterrupted one).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from marl.config import SwimmerConfig  # noqa: E402
from marl.io import atomic_write_bytes, atomic_write_text, read_csv, write_csv  # noqa: E402
from marl.run_folder import code_version  # noqa: E402

# Table 1 of the paper in SB3's names.
TABLE1 = dict(n_steps=16384, batch_size=256, n_epochs=10, gamma=0.9997, clip_range=0.2, learning_rate=1e-4, gae_lambda=0.95)
POLICY_KWARGS = dict(net_arch=dict(pi=[128, 128, 64], vf=[128, 128, 64]), activation_fn=torch.nn.Tanh)
THRESHOLDS = (1.05, 1.2)


def make_env(physics: str):
    """The training env: the project's `JointActionEnv` or the plain numpy one."""
    if physics == "rust":
        from marl.env import JointActionEnv

        return JointActionEnv()
    if physics == "numpy":
        from numpy_swimmers import NumpyJointEnv

        return NumpyJointEnv(substeps=32)
    raise ValueError(f"physics must be 'rust' or 'numpy', got {physics!r}")


class SB3Actor:
    """An SB3 policy as the actor `marl.evaluate.rollout` replays: reads the joint state,
    writes the joint action."""

    def __init__(self, model, deterministic: bool = True):
        self.model, self.deterministic = model, deterministic

    def __call__(self, td):
        action, _ = self.model.predict(td["state"].numpy(), deterministic=self.deterministic)
        td["action"] = torch.as_tensor(np.asarray(action), dtype=torch.int64).reshape(td.batch_size)
        return td


def evaluate(model, steps: int) -> dict:
    """The deterministic replay from the paper's start, scored by `marl.evaluate.summarize`."""
    from marl.evaluate import rollout, summarize

    sc = SwimmerConfig()
    return summarize(rollout(SB3Actor(model), "centralized", sc, steps, deterministic=True), sc)


def _save(model, path: Path) -> None:
    """The model's state as plain data: tensors and numbers, no pickled code."""
    buf = io.BytesIO()
    torch.save({"policy": model.policy.state_dict(), "optimizer": model.policy.optimizer.state_dict(),
                "num_timesteps": int(model.num_timesteps), "n_updates": int(model._n_updates)}, buf)
    atomic_write_bytes(path, buf.getvalue())


def new_model(physics: str, seed: int):
    """SB3 PPO at Table 1 on a fresh env."""
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", make_env(physics), policy_kwargs=POLICY_KWARGS, device="cpu", seed=seed, verbose=0, **TABLE1)


def _load(path: Path, physics: str, seed: int):
    """A model of Table 1 with the state `_save` wrote (ValueError for a file that is not
    plain data: a crafted checkpoint runs nothing)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"{path} is not a checkpoint of plain data: {(str(e).strip().splitlines() or [type(e).__name__])[0]}") from None
    model = new_model(physics, seed)
    model.policy.load_state_dict(state["policy"])
    model.policy.optimizer.load_state_dict(state["optimizer"])
    model.num_timesteps, model._n_updates = int(state["num_timesteps"]), int(state["n_updates"])
    return model


def train(physics: str, seed: int, total_steps: int, out: Path, eval_every: int = 200_000, eval_steps: int = 4096,
          final_eval_steps: int | None = None) -> dict:
    """Trains (or resumes) the run in `out`; returns result.json's content. The final replays
    last `final_eval_steps` (default a whole episode)."""
    from stable_baselines3.common.callbacks import BaseCallback

    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    state_path, last = out / "state.json", out / "last.pt"
    settings = {"physics": physics, "seed": seed, "total_steps": total_steps, "eval_every": eval_every, "eval_steps": eval_steps}
    if last.exists() and state_path.exists():
        state = json.loads(state_path.read_text())
        fixed = lambda d: {k: v for k, v in d.items() if k != "total_steps"}  # a run may be extended
        if fixed(state["settings"]) != fixed(settings):
            raise ValueError(f"{out} holds a run with other settings {state['settings']}; got {settings}")
        state["settings"] = settings
        model = _load(last, physics, seed)
        print(f"resuming from {last} at {model.num_timesteps} steps")
    else:
        state = {"settings": settings, "steps": 0, "wall_s": 0.0, "best_ratio": None,
                 "first": {str(t): None for t in THRESHOLDS}}
        model = new_model(physics, seed)
    # Each stretch of the run (a resume starts one) records the code it ran.
    state.setdefault("code", []).append({**code_version(), "from_steps": int(model.num_timesteps)})
    rows = [r for r in read_csv(out / "metrics.csv") if int(r["steps"]) <= model.num_timesteps]
    wall0, t0 = state["wall_s"], time.perf_counter()

    class Evaluate(BaseCallback):
        """Evaluates, logs and checkpoints at the end of the update that crosses each
        `eval_every` (SB3 calls `_on_rollout_start` after each update)."""

        def __init__(self):
            super().__init__()
            self.next_eval = (model.num_timesteps // eval_every + 1) * eval_every

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            if self.num_timesteps >= self.next_eval:
                self.next_eval = (self.num_timesteps // eval_every + 1) * eval_every
                checkpoint(self.num_timesteps)

    def checkpoint(steps: int) -> None:
        wall = wall0 + time.perf_counter() - t0
        ev = evaluate(model, eval_steps)
        ratio = ev["ratio_to_single"]
        rows.append({"steps": steps, "wall_s": round(wall, 1), "det_ratio_to_single": ratio, "det_lag": ev.get("lag"),
                     "det_gap_min": ev["gap_min"], "det_gap_max": ev["gap_max"]})
        write_csv(out / "metrics.csv", rows)
        for t in THRESHOLDS:
            if state["first"][str(t)] is None and ratio >= t:
                state["first"][str(t)] = {"steps": steps, "wall_s": round(wall, 1)}
        if state["best_ratio"] is None or ratio > state["best_ratio"]:
            state["best_ratio"] = ratio
            _save(model, out / "best.pt")
        _save(model, last)
        state.update(steps=steps, wall_s=round(wall, 1))
        atomic_write_text(state_path, json.dumps(state, indent=2) + "\n")
        print(f"{steps} steps, {wall:.0f} s: ratio {ratio:.3f}, lag {ev.get('lag')}", flush=True)

    remaining = total_steps - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=Evaluate(), reset_num_timesteps=False)
    if state["steps"] < model.num_timesteps:
        checkpoint(model.num_timesteps)
    sc = SwimmerConfig()
    result = {"settings": settings, "steps": model.num_timesteps, "train_wall_s": state["wall_s"],
              "time_to": state["first"], "sb3_ppo": TABLE1, "code": state["code"]}
    for name in ("best", "final"):
        m = _load(out / ("best.pt" if name == "best" else "last.pt"), physics, seed)
        result[name] = evaluate(m, final_eval_steps or sc.max_steps)
    atomic_write_text(out / "result.json", json.dumps(result, indent=2, default=float) + "\n")
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--physics", choices=["rust", "numpy"], default="rust")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--total-steps", type=int, default=6_000_000)
    ap.add_argument("--eval-every", type=int, default=200_000, help="steps between evaluations (as marl.train)")
    ap.add_argument("--eval-steps", type=int, default=4096, help="steps of each evaluation replay")
    ap.add_argument("--final-eval-steps", type=int, default=None, help="steps of the final replays (default a whole episode)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    for name in ("total_steps", "eval_every", "eval_steps", "final_eval_steps"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        res = train(args.physics, args.seed, args.total_steps, args.out, args.eval_every, args.eval_steps, args.final_eval_steps)
    except ValueError as e:
        ap.error(str(e))
    print(json.dumps({"steps": res["steps"], "train_wall_s": res["train_wall_s"], "time_to": res["time_to"],
                      "best_ratio": res["best"]["ratio_to_single"], "best_lag": res["best"].get("lag"),
                      "final_ratio": res["final"]["ratio_to_single"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
