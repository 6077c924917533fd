"""Three-sphere swimmers in Stokes flow: a PettingZoo parallel environment.

| | |
|---|---|
| Agents | ``swimmer_0`` (back) ... ``swimmer_{N-1}`` (front); N = ``n_swimmers`` (default 2) |
| Actions | ``Discrete(3)`` per swimmer: 0 idle, 1 toggle arm 1 (rear), 2 toggle arm 2 (front) |
| Observations | ``Box(0, 1, (D,), float32)`` per swimmer: ``[arm 1, arm 2, gap behind, gap ahead]`` (D = 4); with ``sense_neighbour_arms=True`` then the arms of the neighbour behind and ahead (+4), with ``sense_chain_ends=True`` then whether there is a neighbour behind and ahead (+2); `marl.layout` names every column |
| State | ``Box(0, 1, (3N - 1,), float32)``: every arm state (swimmer 0 arm 1, arm 2, swimmer 1 ...), then every gap |
| Reward | Eq. 4 of Liu et al. 2023, the same team reward for every swimmer |
| Termination | smallest gap <= ``d_lower`` (or spheres touching within a step), largest gap >= ``d_upper`` |
| Truncation | after ``max_steps`` steps (16,384) |

Observations: an arm state is 1 when extended, 0 when contracted. A gap ``d`` is seen as
``(d - d_lower) / (d_upper - d_lower)`` clipped to [0, 1]: the distance a swimmer can sense to
its neighbour behind and ahead. A swimmer without a neighbour on one side sees 1 there, as
if it were at ``d_upper``. The joint state is what the paper's centralized agent sees.

What each swimmer senses, by variant: by default its own two arm states and the two gaps to
its neighbours, nothing else (no trace of a neighbour's stroke phase but what the gaps
show). With ``sense_neighbour_arms=True`` also its neighbours' arm states (``[arm 1, arm 2]``
of the swimmer behind, then of the one ahead; ``0, 0`` on a side without a neighbour), as a
swimmer could sense a neighbour's shape through the flow it makes. With
``sense_chain_ends=True`` also whether it has a neighbour behind and ahead: its place in the
chain, defined at every chain length. ``sense_behind`` says which swimmers sense their
neighbour behind: ``"all"`` (the default), ``"head"`` (only the chain's head: every follower
senses its leader only, as a pair's rear swimmer does, the head its follower, as a pair's front
swimmer does; a pair senses as with "all") or ``"none"``; the others read the fields of the one
behind as where there is none. The env's default is the paper's observation; the Rust
core builds every variant. `marl.train` trains its decentralized modes (ctde, ippo) with the
neighbours' arms sensed (``--sense-neighbour-arms``, default true), the variant in which
ctde learns the centralized agent's gait.

Reset: ``reset(seed, options)``; without options the arm states are uniformly random and each
gap uniform in ``[reset_gap_low, reset_gap_high)`` (default [6, 30)), or, with probability
``reset_start_share`` (default 0), the evaluation start (every arm extended, every gap
``reset_start_gap``, default 20). ``options={"gaps":
[d_1, ...], "extended": [[a1, a2], ...]}`` sets either or both explicitly (the paper's
evaluation start is ``{"gaps": [20.0], "extended": [[True, True], [True, True]]}``). The draws
come from ChaCha8 in the Rust core, seeded by ``seed``: portable and the same as system 0 of
the batched TorchRL env (`marl.torchrl_env`).

Info per swimmer: ``displacement`` (its centroid's motion over the last step), ``centroid``,
``gaps`` (all gaps) and ``collided``.

Render modes: ``"ansi"`` (a line of text) and ``"rgb_array"`` (spheres and arms drawn).

The centralized view (one agent choosing among 3^N - 1 joint actions, `marl.joint`) is
`JointActionEnv`, a gymnasium env over the same core.
"""

from __future__ import annotations


import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl import joint
from marl.config import SwimmerConfig
from marl.layout import state_dim


def parallel_env(**kwargs) -> "SwimmerParallelEnv":
    """The PettingZoo parallel environment; every keyword is a `SwimmerConfig` field or
    ``render_mode``."""
    return SwimmerParallelEnv(**kwargs)


def env(**kwargs):
    """The AEC form of the environment (PettingZoo's `parallel_to_aec`)."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))


def _fresh_seed() -> int:
    return int(np.random.SeedSequence().generate_state(1, np.uint64)[0])


def check_seed(seed) -> int:
    """A reset seed as a Python int in [0, 2**64), or a ValueError naming it."""
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**64:
        raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}")
    return int(seed)


def check_action_code(agent: str, value) -> int:
    """One swimmer's action as a Python int, or a ValueError naming the value."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        if isinstance(value, np.ndarray) and value.shape == () and np.issubdtype(value.dtype, np.integer):
            value = value.item()
        else:
            raise ValueError(f"action for {agent} must be an integer 0, 1 or 2, got {value!r}")
    if not 0 <= int(value) <= 2:
        raise ValueError(f"action for {agent} must be 0 (idle), 1 or 2 (toggle arm 1 or 2), got {value}")
    return int(value)


def parse_reset_options(options, n_swimmers: int) -> dict:
    """Checks reset options {"gaps": [...], "extended": [[a1, a2], ...]} into kernel kwargs."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict, got {type(options).__name__}")
    # Other keys are ignored, as PettingZoo's own API test expects of an env.
    out = {}
    if options.get("gaps") is not None:
        raw = np.asarray(options["gaps"], dtype=object).reshape(-1)
        numbers = all(isinstance(g, (int, float, np.integer, np.floating)) and not isinstance(g, (bool, np.bool_)) for g in raw)
        if raw.shape != (n_swimmers - 1,) or not numbers:
            raise ValueError(f"gaps must be {n_swimmers - 1} numbers, got {options['gaps']!r}")
        out["gaps"] = [float(g) for g in raw]
    if options.get("extended") is not None:
        ext = np.asarray(options["extended"], dtype=object)
        if ext.shape != (n_swimmers, 2) or not all(isinstance(v, (bool, np.bool_)) for v in ext.flat):
            raise ValueError(
                f"extended must be {n_swimmers} pairs of booleans [arm 1, arm 2], got {options['extended']!r}"
            )
        out["extended"] = [[bool(a), bool(b)] for a, b in ext]
    return out


class SwimmerParallelEnv(ParallelEnv):
    """N Oseen-coupled three-sphere swimmers; see the module docstring for the spec card."""

    metadata = {
        "name": "three_sphere_swimmers_v0",
        "render_modes": ["ansi", "rgb_array"],
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(self, render_mode: str | None = None, **config):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.config = SwimmerConfig.from_kwargs(**config)
        n = self.config.n_swimmers
        self._kernel = self.config.task_batch(1, 0)
        self._seeded = False
        self.possible_agents = [f"swimmer_{k}" for k in range(n)]
        self.agents: list[str] = []
        self._obs_space = spaces.Box(0.0, 1.0, (self.config.agent_obs_dim,), np.float32)
        self._act_space = spaces.Discrete(3)
        self.state_space = spaces.Box(0.0, 1.0, (state_dim(n),), np.float32)
        self._obs = np.zeros((n, self.config.agent_obs_dim), np.float32)
        self._state = np.zeros(state_dim(n), np.float32)

    # The same space object for every agent and call (PettingZoo's API test asks for that),
    # held by the env itself: a cache keyed by the env would keep every env alive.
    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    # The core steps every system of its batch; this view is the batch of one.
    def _observe(self, obs: np.ndarray, state: np.ndarray) -> dict:
        self._obs, self._state = obs[0], state[0]
        return {a: self._obs[k] for k, a in enumerate(self.agents)}

    def _infos(self, disp: np.ndarray, collided: bool = False) -> dict:
        cent = self._kernel.centroids()[0]
        gaps = self._kernel.gaps()[0]
        return {
            a: {"displacement": float(disp[k]), "centroid": float(cent[k]), "gaps": gaps.copy(), "collided": collided}
            for k, a in enumerate(self.agents)
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        ic = parse_reset_options(options, self.config.n_swimmers)
        if seed is None and not self._seeded:
            seed = _fresh_seed()
        if seed is not None:
            seed = check_seed(seed)
            self._seeded = True
        self._kernel.reset_one(0, seed=seed, **ic)
        self.agents = list(self.possible_agents)
        return self._observe(*self._kernel.observe()), self._infos(np.zeros(self.config.n_swimmers))

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("the episode is over (terminated or truncated): call reset() before step()")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict from agent name to action, got {type(actions).__name__}")
        missing = [a for a in self.agents if a not in actions]
        extra = [a for a in actions if a not in self.agents]
        if missing or extra:
            raise ValueError(f"actions must name every live agent once: missing {missing}, unknown {extra}")
        codes = np.array([[check_action_code(a, actions[a]) for a in self.agents]], np.int64)
        res = self._kernel.step(codes)
        r, te, tr = float(res.reward[0]), bool(res.terminated[0]), bool(res.truncated[0])
        obs = self._observe(res.observation, res.state)
        infos = self._infos(res.displacement[0], bool(res.collided[0]))
        rewards = {a: r for a in self.agents}
        terms = {a: te for a in self.agents}
        truncs = {a: tr for a in self.agents}
        if te or tr:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        return self._state.copy()

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='ansi' or 'rgb_array'")
            return None
        pos = self._kernel.positions()[0]
        if self.render_mode == "ansi":
            return render_ansi(pos, self._kernel.gaps()[0])
        return render_rgb(pos, self.config.radius)

    def close(self):
        pass


def render_ansi(positions: np.ndarray, gaps: np.ndarray, width: int = 100) -> str:
    """One text line: ``o`` spheres joined by ``-`` arms, ``.`` water, then the gaps."""
    x = positions[..., 0].reshape(-1)
    lo, hi = x.min() - 1.0, x.max() + 1.0
    col = lambda v: int(round((v - lo) / (hi - lo) * (width - 1)))
    line = ["."] * width
    for s in range(positions.shape[0]):
        a, b, c = (col(v) for v in positions[s, :, 0])
        for i in range(a, c + 1):
            line[i] = "-"
        for i in (a, b, c):
            line[i] = "o"
    return "".join(line) + "  gaps " + " ".join(f"{g:.2f}" for g in gaps)


def render_rgb(positions: np.ndarray, radius: float, size: tuple[int, int] = (160, 640)) -> np.ndarray:
    """An (H, W, 3) uint8 picture: blue spheres on grey arms over white, +x to the right."""
    h, w = size
    x = positions[..., 0].reshape(-1)
    lo, hi = x.min() - 2 * radius, x.max() + 2 * radius
    scale = (w - 1) / (hi - lo)
    img = np.full((h, w, 3), 255, np.uint8)
    yc = h // 2
    for s in range(positions.shape[0]):
        x0, x2 = ((positions[s, [0, 2], 0] - lo) * scale).astype(int)
        img[yc - 1 : yc + 2, x0 : x2 + 1] = (110, 110, 110)
    yy, xx = np.mgrid[0:h, 0:w]
    r_px = max(2.0, radius * scale)
    colours = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189)]
    for s in range(positions.shape[0]):
        for xs in positions[s, :, 0]:
            cx = (xs - lo) * scale
            img[(xx - cx) ** 2 + (yy - yc) ** 2 <= r_px**2] = colours[s % len(colours)]
    return img


class JointActionEnv(gymnasium.Env):
    """The paper's centralized view: one agent sees the joint state and picks one of the
    3^N - 1 joint actions (`marl.joint` gives the order). Built on `SwimmerParallelEnv`, so the
    task is the same; ``info`` holds the per-swimmer infos."""

    metadata = SwimmerParallelEnv.metadata

    def __init__(self, render_mode: str | None = None, **config):
        self.parallel = SwimmerParallelEnv(render_mode=render_mode, **config)
        self.render_mode = render_mode
        n = self.parallel.config.n_swimmers
        self.action_space = spaces.Discrete(joint.n_joint_actions(n))
        self.observation_space = self.parallel.state_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = None if seed is None else check_seed(seed)  # numpy integers too, as parallel_env takes
        super().reset(seed=seed)
        _, infos = self.parallel.reset(seed=seed, options=options)
        return self.parallel.state(), infos

    def step(self, action):
        n = self.parallel.config.n_swimmers
        a = np.asarray(action)
        if a.ndim != 0 or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"action must be one integer joint action in [0, {self.action_space.n}), got {action!r}")
        codes = joint.decode(a, n).reshape(-1)
        acts = {a: int(codes[k]) for k, a in enumerate(self.parallel.possible_agents)}
        _, rewards, terms, truncs, infos = self.parallel.step(acts)
        a0 = self.parallel.possible_agents[0]
        return self.parallel.state(), rewards[a0], terms[a0], truncs[a0], infos

    def render(self):
        return self.parallel.render()
