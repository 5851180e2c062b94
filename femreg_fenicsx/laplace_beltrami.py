"""Laplace–Beltrami eigenfunctions of a triangulated surface: a smooth basis on the surface.

The P1 finite-element discretization of −Δ_Γ on a triangle mesh is the generalized
eigenproblem K φ = λ M φ with K the cotangent stiffness matrix (K_ij = −½ (cot α_ij +
cot β_ij) over the two angles opposite edge ij, K_ii = −Σ_j K_ij: positive semidefinite, its
null space the constants of each connected component) and M the mass matrix, consistent
(M_ij = A/12, M_ii = A/6 summed over the triangles) or lumped (barycentric: A/3 to each
vertex). The first eigenfunctions are the smoothest fields on the surface, whatever its
shape: on a sphere of radius R they are the spherical harmonics (λ = l(l+1)/R², multiplicity
2l + 1); on a long tube, the modes along its axis come first.

The matrices come from libigl (``igl.cotmatrix``, ``igl.massmatrix``) when it is importable
and from a small scipy implementation of the same formulas otherwise (the tests check they
agree). The eigenpairs are found by ``scipy.sparse.linalg.eigsh`` in shift-invert mode just
below 0 (dense ``scipy.linalg.eigh`` on small surfaces). Nothing here is collective.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from femreg_fenicsx.exceptions import SceneError

try:  # libigl's cotangent Laplacian and mass matrix where it is installed
    import igl as _igl  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - depends on the environment
    _igl = None

__all__ = ["MASS_KINDS", "cotangent_stiffness", "laplace_beltrami_backend",
           "laplace_beltrami_eigen", "mass_matrix"]

log = logging.getLogger(__name__)

#: mass matrices of the eigenproblem
MASS_KINDS = ("lumped", "consistent")

#: surfaces with at most this many free vertices are solved densely
DENSE_MAX = 600


def laplace_beltrami_backend() -> str:
    """``"libigl"`` or ``"scipy"``: which implementation builds the matrices by default."""
    return "libigl" if _igl is not None else "scipy"


def _check_mesh(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise SceneError(f"surface mesh: vertices {V.shape} and triangles {F.shape}, "
                         "expected (n, 3) and (m, 3)")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise SceneError("surface mesh: a triangle indexes a vertex out of range")
    return V, F


def _backend(backend: str | None) -> str:
    backend = backend or laplace_beltrami_backend()
    if backend not in ("libigl", "scipy"):
        raise SceneError(f"Laplace-Beltrami backend = {backend!r}, expected 'libigl' or 'scipy'")
    if backend == "libigl" and _igl is None:
        raise SceneError("Laplace-Beltrami backend 'libigl': igl is not installed")
    return backend


def _areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]),
                                axis=1)


def cotangent_stiffness(V: np.ndarray, F: np.ndarray, *, backend: str | None = None
                        ) -> scipy.sparse.csr_matrix:
    """The cotangent stiffness matrix K (n, n) of −Δ_Γ: symmetric positive semidefinite,
    rows summing to 0 (``−igl.cotmatrix``)."""
    V, F = _check_mesh(V, F)
    n = len(V)
    if _backend(backend) == "libigl":
        return (-_igl.cotmatrix(V, F)).tocsr()
    rows, cols, vals = [], [], []
    for c in range(3):  # the angle at vertex c is opposite edge (a, b)
        a, b = (c + 1) % 3, (c + 2) % 3
        ea, eb = V[F[:, a]] - V[F[:, c]], V[F[:, b]] - V[F[:, c]]
        cross = np.linalg.norm(np.cross(ea, eb), axis=1)
        w = 0.5 * np.einsum("ij,ij->i", ea, eb) / np.maximum(cross, 1e-300)
        i, j = F[:, a], F[:, b]
        rows += [i, j, i, j]
        cols += [j, i, i, j]
        vals += [-w, -w, w, w]
    return scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                          np.concatenate(cols))), shape=(n, n))


def mass_matrix(V: np.ndarray, F: np.ndarray, kind: str = "lumped", *,
                backend: str | None = None) -> scipy.sparse.csr_matrix:
    """The P1 mass matrix (n, n): ``"consistent"`` (``igl.MASSMATRIX_TYPE_FULL``) or
    ``"lumped"``, a third of each triangle's area to its vertices
    (``igl.MASSMATRIX_TYPE_BARYCENTRIC``)."""
    if kind not in MASS_KINDS:
        raise SceneError(f"mass matrix kind = {kind!r}, expected one of {MASS_KINDS}")
    V, F = _check_mesh(V, F)
    n = len(V)
    if _backend(backend) == "libigl":
        t = (_igl.MASSMATRIX_TYPE_FULL if kind == "consistent"
             else _igl.MASSMATRIX_TYPE_BARYCENTRIC)
        return _igl.massmatrix(V, F, t).tocsr()
    A = _areas(V, F)
    if kind == "lumped":
        d = np.bincount(F.ravel(), weights=np.repeat(A / 3.0, 3), minlength=n)
        return scipy.sparse.diags(d).tocsr()
    rows, cols, vals = [], [], []
    for a in range(3):
        for b in range(3):
            rows.append(F[:, a])
            cols.append(F[:, b])
            vals.append(A / (6.0 if a == b else 12.0))
    return scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                          np.concatenate(cols))), shape=(n, n))


def laplace_beltrami_eigen(V: np.ndarray, F: np.ndarray, k: int, *, mass: str = "lumped",
                           free: np.ndarray | None = None, backend: str | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest eigenpairs of −Δ_Γ on the surface (V, F).

    Args:
        V, F: Vertices (n, 3) and triangles (m, 3) of the surface.
        k: Number of eigenfunctions (1 <= k <= number of free vertices).
        mass: ``"lumped"`` or ``"consistent"`` mass matrix.
        free: Optional indices of the vertices where the eigenfunctions are free; they are
            zero at the others (a homogeneous Dirichlet condition there, e.g. where the
            surface meets a fixed boundary). Default: all (the natural condition on the
            surface's own boundary curves, if any).
        backend: ``"libigl"``, ``"scipy"`` or None (libigl when available).

    Returns:
        (λ, Φ): eigenvalues (k,) ascending and eigenfunctions (n, k), M-orthonormal
        (Φᵀ M Φ = I), zero off ``free``. Within an eigenvalue of multiplicity > 1 the vectors
        are any orthonormal basis of its eigenspace, and if k cuts through such a cluster the
        span itself is arbitrary (a warning is logged): on a sphere take k = (l + 1)².
    """
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
        raise SceneError(f"Laplace-Beltrami basis: k = {k!r}, expected an integer >= 1")
    V, F = _check_mesh(V, F)
    K = cotangent_stiffness(V, F, backend=backend)
    M = mass_matrix(V, F, mass, backend=backend)
    n = len(V)
    idx = np.arange(n) if free is None else np.unique(np.asarray(free, dtype=np.int64))
    nf = len(idx)
    if k > nf:
        raise SceneError(f"Laplace-Beltrami basis: k = {k} > {nf} free surface vertices")
    Kf = K[idx][:, idx].tocsc()
    Mf = M[idx][:, idx].tocsc()
    want = min(k + 1, nf)  # one more: to tell whether k cuts through a multiple eigenvalue
    if nf <= DENSE_MAX or want >= nf - 1:
        lam, phi = scipy.linalg.eigh(Kf.toarray(), Mf.toarray(), subset_by_index=[0, want - 1])
    else:
        # shift-invert just below 0: K - σM is positive definite (K is semidefinite), and
        # the eigenvalues nearest σ are the smallest; a seeded start vector: reproducible
        area = float(Mf.sum())
        sigma = -1e-2 / max(area, 1e-300)
        v0 = np.random.default_rng(0).standard_normal(nf)
        lam, phi = scipy.sparse.linalg.eigsh(Kf, k=want, M=Mf, sigma=sigma, which="LM", v0=v0)
    order = np.argsort(lam)
    lam, phi = lam[order], phi[:, order]
    if want > k:
        gap = lam[k] - lam[k - 1]
        if gap <= 1e-3 * max(abs(lam[k]), 1e-300):
            log.warning("Laplace-Beltrami basis: k = %d cuts through a (nearly) multiple "
                        "eigenvalue (λ_%d = %.6g, λ_%d = %.6g): the span is arbitrary within "
                        "it; choose k to close the cluster", k, k, lam[k - 1], k + 1, lam[k])
    lam, phi = lam[:k], phi[:, :k]
    # M-orthonormalize (eigsh's vectors are, to its tolerance; make it exact)
    G = phi.T @ (Mf @ phi)
    C = np.linalg.cholesky(0.5 * (G + G.T))
    phi = np.linalg.solve(C, phi.T).T
    out = np.zeros((n, k))
    out[idx] = phi
    return lam, out
