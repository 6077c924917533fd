"""The swimmers' physics in plain vectorized numpy: what a researcher without this project would
write, and an independent cross-check of the Rust kernel (tests/test_numpy_physics.py).

B systems of N three-sphere swimmers on the x axis, stepped at once. Swimmer s has spheres 1, 2,
3 (rear to front) at x1, x1 + L1, x1 + L1 + L2; its arms are pulled by tensions T1 (spheres 1-2)
and T2 (spheres 2-3), so the forces on its spheres are (T1, T2 - T1, -T2): force-free by
construction. The sphere velocities are V = H F with the colinear Oseen mobility,
H_ii = 1 / (6 pi R), H_ij = 1 / (4 pi |x_i - x_j|) (viscosity 1). The arm rates are prescribed
(an arm toggled in a step moves at constant rate over the unit step), which fixes the 2N
tensions: with the arm-difference matrix D (2N x 3N, V2 - V1 and V3 - V2 of each swimmer) and
F = -D^T T, (D H D^T) T = -dL/dt. The rear spheres then move with V1, the others follow their
arms, and classical RK4 with `substeps` fixed substeps integrates the rear positions over the
step. Nothing here is shared with the Rust kernel.

    sw = NumpySwimmers(gaps, extended)      # gaps (B, N-1), extended (B, N, 2) bool
    disp = sw.step(actions)                 # actions (B, N) in {0, 1, 2}: centroid displacements (B, N)
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces


class Contact(ValueError):
    """A step that would bring two spheres within 2 radii (nothing moved)."""


class NumpySwimmers:
    def __init__(self, gaps, extended, radius: float = 1.0, arm_extended: float = 10.0, arm_contracted: float = 6.0, substeps: int = 512):
        gaps = np.asarray(gaps, dtype=float)
        ext = np.asarray(extended, dtype=bool)
        if ext.ndim != 3 or ext.shape[2] != 2:
            raise ValueError(f"extended must have shape (B, N, 2), got {ext.shape}")
        B, N, _ = ext.shape
        if gaps.shape != (B, N - 1):
            raise ValueError(f"gaps must have shape ({B}, {N - 1}), got {gaps.shape}")
        if np.any(gaps <= 2 * radius):
            raise ValueError(f"every gap must exceed 2 radii (contact), got {gaps.min()}")
        self.R, self.le, self.lc, self.substeps = radius, arm_extended, arm_contracted, int(substeps)
        self.ext = ext.copy()
        lengths = self._lengths(ext)  # (B, N, 2)
        # Rear positions: swimmer 0's rear sphere at 0, each next one beyond the previous
        # swimmer's front sphere by its gap.
        x1 = np.zeros((B, N))
        for s in range(1, N):
            x1[:, s] = x1[:, s - 1] + lengths[:, s - 1].sum(-1) + gaps[:, s - 1]
        self.x1 = x1
        # D: (2N, 3N), row 2s + a is the rate of arm a of swimmer s: V[3s + a + 1] - V[3s + a].
        D = np.zeros((2 * N, 3 * N))
        for s in range(N):
            for a in range(2):
                D[2 * s + a, 3 * s + a], D[2 * s + a, 3 * s + a + 1] = -1.0, 1.0
        self.D = D

    def _lengths(self, ext: np.ndarray) -> np.ndarray:
        return np.where(ext, self.le, self.lc)

    def spheres(self, x1: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """Sphere centres (B, 3N) from rear positions (B, N) and arm lengths (B, N, 2)."""
        x = np.stack([x1, x1 + lengths[..., 0], x1 + lengths[..., 0] + lengths[..., 1]], axis=-1)
        return x.reshape(x.shape[0], -1)

    def rear_velocity(self, x1: np.ndarray, lengths: np.ndarray, rates: np.ndarray) -> np.ndarray:
        """Velocities (B, N) of the rear spheres for arm lengths and rates (B, N, 2)."""
        x = self.spheres(x1, lengths)  # (B, 3N)
        r = np.abs(x[:, :, None] - x[:, None, :])
        n = x.shape[1]
        eye = np.eye(n, dtype=bool)
        H = np.where(eye, 1.0 / (6 * np.pi * self.R), 1.0 / (4 * np.pi * np.where(eye, 1.0, r)))
        A = self.D @ H @ self.D.T  # (B, 2N, 2N)
        T = np.linalg.solve(A, -rates.reshape(len(x), -1)[..., None])[..., 0]  # (B, 2N)
        F = -T @ self.D  # (B, 3N)
        V = np.einsum("bij,bj->bi", H, F)
        return V[:, 0::3]

    def step(self, actions) -> np.ndarray:
        """One unit step of every system; returns the swimmers' centroid displacements (B, N)."""
        a = np.asarray(actions)
        if a.shape != self.x1.shape or not np.issubdtype(a.dtype, np.integer) or np.any((a < 0) | (a > 2)):
            raise ValueError(f"actions must be integers in {{0, 1, 2}} of shape {self.x1.shape}, got {a!r}")
        toggled = np.stack([a == 1, a == 2], axis=-1)  # (B, N, 2)
        start = self._lengths(self.ext)
        end_ext = self.ext ^ toggled
        rates = self._lengths(end_ext) - start  # constant over the unit step
        c0 = self.centroids()
        x1 = self.x1.copy()
        h = 1.0 / self.substeps
        f = lambda t, x: self.rear_velocity(x, start + t * rates, rates)
        for i in range(self.substeps):
            t = i * h
            k1 = f(t, x1)
            k2 = f(t + h / 2, x1 + h / 2 * k1)
            k3 = f(t + h / 2, x1 + h / 2 * k2)
            k4 = f(t + h, x1 + h * k3)
            x1 = x1 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        # (Contact is judged at the step's end only; the kernel also watches the substeps.)
        old = self.x1, self.ext
        self.x1, self.ext = x1, end_ext
        if np.any(self.gaps() <= 2 * self.R):
            gap = self.gaps().min()
            self.x1, self.ext = old
            raise Contact(f"contact: a gap would fall to {gap:.3f} <= 2 radii; nothing moved")
        return self.centroids() - c0

    def centroids(self) -> np.ndarray:
        """(B, N): the mean of each swimmer's three sphere centres."""
        L = self._lengths(self.ext)
        return self.x1 + (2 * L[..., 0] + L[..., 1]) / 3

    def gaps(self) -> np.ndarray:
        """(B, N - 1): front sphere of swimmer k to rear sphere of swimmer k + 1."""
        L = self._lengths(self.ext)
        front = self.x1 + L.sum(-1)
        return self.x1[:, 1:] - front[:, :-1]


class NumpyJointEnv(gymnasium.Env):
    """The paper's task (Eq. 4) on `NumpySwimmers`, as a Gymnasium env with joint actions: the
    plain single-system env a researcher would hand to Stable-Baselines3. Same observation
    (the joint state: every arm, 1 = extended, then every gap scaled to [0, 1]), the same
    joint-action order (``j + 1`` in base 3, swimmer 0 the lowest digit), rewards, bounds and
    resets as `marl.env.JointActionEnv`; the random resets draw from numpy's generator, not
    the kernel's ChaCha8, so only explicit starts (``options``) replay the same episodes."""

    metadata = {"render_modes": []}

    def __init__(self, n_swimmers: int = 2, substeps: int = 256, max_steps: int = 16384, d_lower: float = 5.0,
                 d_soft: float = 6.0, d_upper: float = 70.0, r_soft: float = -0.3, r_terminate: float = -1.0,
                 reset_gap_low: float = 6.0, reset_gap_high: float = 30.0):
        self.n, self.substeps, self.max_steps = n_swimmers, substeps, max_steps
        self.d_lower, self.d_soft, self.d_upper, self.r_soft, self.r_terminate = d_lower, d_soft, d_upper, r_soft, r_terminate
        self.reset_gaps = (reset_gap_low, reset_gap_high)
        self.action_space = spaces.Discrete(3**n_swimmers - 1)
        self.observation_space = spaces.Box(0.0, 1.0, (3 * n_swimmers - 1,), np.float32)
        self.sw = None

    def _state(self) -> np.ndarray:
        arms = self.sw.ext[0].reshape(-1).astype(np.float32)
        g = np.clip((self.sw.gaps()[0] - self.d_lower) / (self.d_upper - self.d_lower), 0.0, 1.0).astype(np.float32)
        return np.concatenate([arms, g])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        gaps, ext = options.get("gaps"), options.get("extended")
        if gaps is None:
            gaps = self.np_random.uniform(*self.reset_gaps, self.n - 1)
        if ext is None:
            ext = self.np_random.random((self.n, 2)) < 0.5
        self.sw = NumpySwimmers(np.asarray(gaps, float)[None], np.asarray(ext, bool)[None], substeps=self.substeps)
        self.t = 0
        return self._state(), {}

    def step(self, action):
        j = int(action) + 1
        codes = np.array([[(j // 3**k) % 3 for k in range(self.n)]])
        self.t += 1
        try:
            disp = self.sw.step(codes)[0]
        except Contact:  # a collision: the swimmers stay where they were
            return self._state(), self.r_terminate, True, False, {"collided": True}
        g = self.sw.gaps()[0]
        if g.min() <= self.d_lower or g.max() >= self.d_upper:
            reward, terminated = self.r_terminate, True
        elif g.min() < self.d_soft:
            reward, terminated = self.r_soft, False
        else:
            reward, terminated = float(disp.sum()), False
        return self._state(), reward, terminated, (not terminated and self.t >= self.max_steps), {"displacement": disp}
