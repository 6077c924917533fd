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

import numpy as np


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
        self.x1, self.ext = x1, end_ext
        if np.any(self.gaps() <= 2 * self.R):
            raise ValueError(f"contact: a gap fell to {self.gaps().min():.3f} <= 2 radii")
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
