"""Three-sphere swimmers in a plane, in plain vectorized numpy: the independent reference for
swimmers off a common axis (tests/test_numpy_plane.py), written from the equations alone.

B systems of N Najafi-Golestanian swimmers in the xy plane, stepped at once. Swimmer s has its
middle sphere at c_s and its axis along e_s = (cos theta_s, sin theta_s); its rear sphere lies at
c_s - L1 e_s and its front sphere at c_s + L2 e_s (arm 1 the rear arm). It moves as a rigid body,
its middle sphere at V_s and spinning at Omega_s about z, while its arms change at the rates it
controls, so sphere i of swimmer s moves at

    u_i = V_s + Omega_s z x (r_i - c_s) + (-dL1/dt e_s, 0, +dL2/dt e_s)_i.

The mobility is the three-dimensional Oseen tensor restricted to the plane (every sphere and
force lies in it), u = M F with M_ii = I / (6 pi a) and M_ij = (I + r r^T / |r|^2) / (8 pi |r|)
(viscosity 1), or the Rotne-Prager-Yamakawa tensor; each swimmer is force-free and torque-free.
With K the rigid-body map (the sphere velocities of unit V_x, V_y and Omega of each swimmer) and
w the arm rates' part of u, F = M^-1 (K X + w) and K^T F = 0 (K^T sums a swimmer's forces and
torques) give the 3N unknowns X = (V, Omega):

    (K^T M^-1 K) X = -K^T M^-1 w.

Classical RK4 with `substeps` fixed substeps integrates the middle spheres and the headings over
a step. Nothing here is shared with the Rust kernel or with experiments/numpy_swimmers.py.

    sw = NumpyPlane(centres, headings, extended)   # (B, N, 2), (B, N), (B, N, 2) bool
    disp = sw.step(actions)                        # (B, N) in {0, 1, 2}: centroid displacements (B, N, 2)
"""

from __future__ import annotations

import numpy as np


class Contact(ValueError):
    """A step that would bring spheres of two swimmers within 2 radii (nothing moved)."""


class NumpyPlane:
    def __init__(self, centres, headings, extended, radius: float = 1.0, arm_extended: float = 10.0, arm_contracted: float = 6.0,
                 substeps: int = 256, mobility: str = "oseen"):
        c = np.asarray(centres, dtype=float)
        th = np.asarray(headings, dtype=float)
        ext = np.asarray(extended, dtype=bool)
        if ext.ndim != 3 or ext.shape[2] != 2:
            raise ValueError(f"extended must have shape (B, N, 2), got {ext.shape}")
        B, N, _ = ext.shape
        if c.shape != (B, N, 2) or th.shape != (B, N):
            raise ValueError(f"centres must have shape ({B}, {N}, 2) and headings ({B}, {N}), got {c.shape} and {th.shape}")
        if mobility not in ("oseen", "rpy"):
            raise ValueError(f"mobility must be 'oseen' or 'rpy', got {mobility!r}")
        self.R, self.le, self.lc, self.substeps, self.mobility = radius, arm_extended, arm_contracted, int(substeps), mobility
        self.c, self.theta, self.ext = c.copy(), th.copy(), ext.copy()
        if self._closest(self.spheres(c, th, self._lengths(ext))) <= 2 * radius:
            raise ValueError("two swimmers' spheres lie within 2 radii (contact)")

    def _lengths(self, ext: np.ndarray) -> np.ndarray:
        return np.where(ext, self.le, self.lc)

    @staticmethod
    def spheres(c: np.ndarray, theta: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """Sphere centres (B, N, 3, 2), rear to front, from middle spheres (B, N, 2), headings
        (B, N) and arm lengths (B, N, 2)."""
        e = np.stack([np.cos(theta), np.sin(theta)], -1)
        return np.stack([c - lengths[..., 0:1] * e, c, c + lengths[..., 1:2] * e], axis=-2)

    def mobility_matrix(self, x: np.ndarray) -> np.ndarray:
        """(B, 2M, 2M) for sphere centres x (B, M, 2): the pair tensors in 2 x 2 blocks."""
        B, M, _ = x.shape
        d = x[:, :, None, :] - x[:, None, :, :]  # (B, M, M, 2)
        r = np.linalg.norm(d, axis=-1)
        eye = np.eye(M, dtype=bool)
        safe = np.where(eye, 1.0, r)
        rr = d[..., :, None] * d[..., None, :] / (safe**2)[..., None, None]  # (B, M, M, 2, 2)
        I2 = np.eye(2)
        if self.mobility == "oseen":
            pair = (I2 + rr) / (8 * np.pi * safe)[..., None, None]
        else:
            a2 = (self.R / safe) ** 2
            pair = ((1 + 2 * a2 / 3)[..., None, None] * I2 + (1 - 2 * a2)[..., None, None] * rr) / (8 * np.pi * safe)[..., None, None]
        blocks = np.where(eye[None, :, :, None, None], I2 / (6 * np.pi * self.R), pair)
        return blocks.transpose(0, 1, 3, 2, 4).reshape(B, 2 * M, 2 * M)

    def velocities(self, c: np.ndarray, theta: np.ndarray, lengths: np.ndarray, rates: np.ndarray) -> tuple:
        """(V (B, N, 2), Omega (B, N), forces (B, N, 3, 2)) of the middle spheres, the spins and
        the sphere forces for arm lengths and rates (B, N, 2)."""
        B, N, _ = c.shape
        x = self.spheres(c, theta, lengths)  # (B, N, 3, 2)
        e = np.stack([np.cos(theta), np.sin(theta)], -1)
        # K: (B, 6N, 3N); sphere (s, i) under swimmer s's unit V_x, V_y and Omega.
        K = np.zeros((B, N, 3, 2, N, 3))
        arm = np.array([-1.0, 0.0, 1.0])[None, None, :, None]  # rear, middle, front along e
        lever = (x - c[:, :, None, :])  # (B, N, 3, 2)
        for s in range(N):
            K[:, s, :, 0, s, 0] = 1.0
            K[:, s, :, 1, s, 1] = 1.0
            K[:, s, :, :, s, 2] = np.stack([-lever[:, s, :, 1], lever[:, s, :, 0]], -1)  # z x lever
        K = K.reshape(B, 6 * N, 3 * N)
        speeds = np.stack([rates[..., 0], np.zeros_like(rates[..., 0]), rates[..., 1]], -1)[..., None]  # (B, N, 3, 1)
        w = (arm * speeds * e[:, :, None, :]).reshape(B, 6 * N)
        M = self.mobility_matrix(x.reshape(B, 3 * N, 2))
        Minv_K = np.linalg.solve(M, K)
        Minv_w = np.linalg.solve(M, w[..., None])[..., 0]
        A = np.einsum("bij,bik->bjk", K, Minv_K)
        X = np.linalg.solve(A, -np.einsum("bij,bi->bj", K, Minv_w)[..., None])[..., 0].reshape(B, N, 3)
        F = (np.einsum("bij,bj->bi", Minv_K, X.reshape(B, 3 * N)) + Minv_w).reshape(B, N, 3, 2)
        return X[..., :2], X[..., 2], F

    def advance(self, lengths_rates, t0: float = 0.0, t1: float = 1.0, substeps: int | None = None) -> None:
        """Integrates the middle spheres and headings from t0 to t1 under a stroke of one's
        choosing: `lengths_rates(t)` gives the arm lengths and their rates (B, N, 2) at time t."""
        n = self.substeps if substeps is None else int(substeps)
        h = (t1 - t0) / n
        y = np.concatenate([self.c, self.theta[..., None]], -1)  # (B, N, 3)

        def f(t, y):
            L, dL = lengths_rates(t)
            V, W, _ = self.velocities(y[..., :2], y[..., 2], L, dL)
            return np.concatenate([V, W[..., None]], -1)

        for i in range(n):
            t = t0 + i * h
            k1 = f(t, y)
            k2 = f(t + h / 2, y + h / 2 * k1)
            k3 = f(t + h / 2, y + h / 2 * k2)
            k4 = f(t + h, y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.c, self.theta = y[..., :2], y[..., 2]

    def step(self, actions) -> np.ndarray:
        """One unit step (an arm toggled moves at constant rate over it); returns each swimmer's
        centroid displacement (B, N, 2). Contact at the step's end: nothing moves, `Contact`."""
        a = np.asarray(actions)
        if a.shape != self.theta.shape or not np.issubdtype(a.dtype, np.integer) or np.any((a < 0) | (a > 2)):
            raise ValueError(f"actions must be integers in {{0, 1, 2}} of shape {self.theta.shape}, got {a!r}")
        toggled = np.stack([a == 1, a == 2], axis=-1)
        start, end_ext = self._lengths(self.ext), self.ext ^ toggled
        rates = self._lengths(end_ext) - start
        before = self.c, self.theta, self.ext
        c0 = self.centroids()
        self.advance(lambda t: (start + t * rates, rates))
        self.ext = end_ext
        if self._closest(self.spheres(self.c, self.theta, self._lengths(self.ext))) <= 2 * self.R:
            self.c, self.theta, self.ext = before
            raise Contact("contact: two swimmers' spheres would come within 2 radii; nothing moved")
        return self.centroids() - c0

    def centroids(self, lengths: np.ndarray | None = None) -> np.ndarray:
        """(B, N, 2): the mean of each swimmer's three sphere centres."""
        return self.spheres(self.c, self.theta, self._lengths(self.ext) if lengths is None else lengths).mean(-2)

    @staticmethod
    def _closest(x: np.ndarray) -> float:
        """Smallest distance between spheres of different swimmers (inf for one swimmer)."""
        B, N = x.shape[:2]
        if N < 2:
            return np.inf
        flat = x.reshape(B, 3 * N, 2)
        d = np.linalg.norm(flat[:, :, None] - flat[:, None], axis=-1)
        owner = np.repeat(np.arange(N), 3)
        return float(d[:, owner[:, None] != owner[None, :]].min())
