"""Analytic composite sphere (Lamé): a core of radius a inside a shell of radius b.

Core: u_r = A r; shell: u_r = B r + C / r². Continuity of u_r and σ_rr at r = a, and at
r = b either σ_rr = -p (uniform external pressure) or u_r = u_b (prescribed radial
displacement). σ_rr = 3κ A in the core and 3κ B − 4μ C / r³ in the shell (κ bulk modulus).
Not collective.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["CompositeSphere"]


def _lame(E: float, nu: float) -> tuple[float, float]:
    mu = E / (2 * (1 + nu))
    kappa = E / (3 * (1 - 2 * nu))
    return kappa, mu


@dataclasses.dataclass(frozen=True)
class CompositeSphere:
    """Exact radial displacement of the two-sphere scene.

    Args:
        E_inner, nu_inner, E_outer, nu_outer: Materials of core and shell.
        a, b: Inner and outer radius.
        pressure: External pressure on r = b (positive inward), or
        u_outer: prescribed radial displacement on r = b (negative inward). Exactly one.
    """

    E_inner: float
    nu_inner: float
    E_outer: float
    nu_outer: float
    a: float = 3.0
    b: float = 3.75
    pressure: float | None = None
    u_outer: float | None = None

    def __post_init__(self) -> None:
        if (self.pressure is None) == (self.u_outer is None):
            raise ValueError("CompositeSphere: give exactly one of pressure or u_outer")

    @property
    def coefficients(self) -> tuple[float, float, float]:
        """(A, B, C)."""
        k1, _ = _lame(self.E_inner, self.nu_inner)
        k2, m2 = _lame(self.E_outer, self.nu_outer)
        a, b = self.a, self.b
        M = np.array([
            [a, -a, -1 / a**2],                      # u continuous at a
            [3 * k1, -3 * k2, 4 * m2 / a**3],        # σ_rr continuous at a
            [0.0, 0.0, 0.0],
        ])
        rhs = np.zeros(3)
        if self.pressure is not None:
            M[2] = [0.0, 3 * k2, -4 * m2 / b**3]
            rhs[2] = -self.pressure
        else:
            M[2] = [0.0, b, 1 / b**2]
            rhs[2] = self.u_outer
        A, B, C = np.linalg.solve(M, rhs)
        return float(A), float(B), float(C)

    def radial_displacement(self, r: np.ndarray | float) -> np.ndarray:
        """u_r(r)."""
        A, B, C = self.coefficients
        r = np.asarray(r, dtype=float)
        shell = np.where(r > self.a, r, 1.0)  # no division at r = 0
        return np.where(r <= self.a, A * r, B * r + C / shell**2)

    def displacement(self, x: np.ndarray) -> np.ndarray:
        """Displacement vectors at points x of shape (n, 3)."""
        x = np.asarray(x, dtype=float)
        r = np.linalg.norm(x, axis=1)
        ur = self.radial_displacement(r)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = x * (ur / np.where(r > 0, r, 1.0))[:, None]
        return out
