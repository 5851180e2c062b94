"""The Laplace–Beltrami force basis: the surface eigenproblem against analytic spectra (sphere,
square), libigl against the scipy fallback, and ReducedFunctional.laplace_beltrami_force_basis
(orthonormal, rigid-free, one block per force boundary, the same on every rank)."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import dataclasses
import logging

from mpi4py import MPI

import numpy as np
import pytest

from femreg_fenicsx import laplace_beltrami as lb
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.exceptions import SceneError
from femreg_fenicsx.experiments import synthetic_targets
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.misfit import sphere_target
from femreg_fenicsx.reduced import ReducedFunctional

H = 0.8  # two-sphere mesh size (the session mesh test_estimate.py uses too)


@pytest.fixture(scope="module")
def md(sphere_mesh):
    return sphere_mesh(H)


def _icosphere(R: float, subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    t = sphere_target("s", R, subdivisions=subdivisions)
    return np.asarray(t.vertices), np.asarray(t.triangles)


def _square(n: int, L: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat L × L square of 2 n² triangles (alternating diagonals), tilted out of the
    xy-plane (a rotation: the spectrum must not see it); and its interior vertices."""
    s = np.linspace(0.0, L, n + 1)
    X, Y = np.meshgrid(s, s, indexing="ij")
    P = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    tris = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            tris += [[a, b, c], [a, c, d]] if (i + j) % 2 else [[a, b, d], [b, c, d]]
    th = 0.7
    Rm = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    interior = idx[1:-1, 1:-1].ravel()
    return P @ Rm.T, np.array(tris), interior


def _span_residual(Q: np.ndarray, P: np.ndarray) -> float:
    """Relative part of the columns of P outside the span of Q (least squares)."""
    c = np.linalg.lstsq(Q, P, rcond=None)[0]
    return float(np.linalg.norm(P - Q @ c) / np.linalg.norm(P))


# --- the surface eigenproblem -------------------------------------------------------------------

@pytest.mark.skipif(lb.laplace_beltrami_backend() != "libigl", reason="libigl not installed")
def test_scipy_matrices_equal_libigl():
    """The scipy fallback builds the same cotangent stiffness (−igl.cotmatrix) and mass
    matrices (igl's BARYCENTRIC and FULL) as libigl, on a sphere and on an open square."""
    for V, F in (_icosphere(2.0, 2), _square(6)[:2]):
        Ki = lb.cotangent_stiffness(V, F, backend="libigl")
        Ks = lb.cotangent_stiffness(V, F, backend="scipy")
        assert abs(Ki - Ks).max() < 1e-12 * abs(Ki).max()
        for kind in lb.MASS_KINDS:
            Mi = lb.mass_matrix(V, F, kind, backend="libigl")
            Ms = lb.mass_matrix(V, F, kind, backend="scipy")
            assert abs(Mi - Ms).max() < 1e-12 * abs(Mi).max(), kind


@pytest.mark.parametrize("mass", lb.MASS_KINDS)
@pytest.mark.parametrize("backend", ["scipy", None])
def test_sphere_spectrum_is_spherical_harmonics(mass, backend):
    """On a sphere of radius R the eigenvalues are l(l+1)/R² with multiplicities 1, 3, 5, 7
    (to 3 % on a 642-vertex icosphere), the eigenfunctions are M-orthonormal, and the first
    four span {1, x, y, z} on the surface. A Laplacian without the cotangent weights (a graph
    Laplacian) or a wrong mass scaling fails the eigenvalues."""
    R = 2.0
    V, F = _icosphere(R, 3)
    lam, phi = lb.laplace_beltrami_eigen(V, F, 16, mass=mass, backend=backend)
    l_of = np.repeat([0, 1, 2, 3], [1, 3, 5, 7])
    exact = l_of * (l_of + 1) / R**2
    assert abs(lam[0]) < 1e-10
    np.testing.assert_allclose(lam[1:], exact[1:], rtol=3e-2)
    for lo, hi in ((1, 4), (4, 9), (9, 16)):  # the clusters: each well inside its gaps
        assert np.ptp(lam[lo:hi]) < 0.1 * (lam[hi - 1] - lam[lo - 1])
    M = lb.mass_matrix(V, F, mass)
    np.testing.assert_allclose(phi.T @ (M @ phi), np.eye(16), atol=1e-10)
    assert _span_residual(phi[:, :4], np.c_[np.ones(len(V)), V]) < 1e-2
    assert _span_residual(phi[:, :9], V[:, :1] * V[:, 1:2]) < 2e-2  # xy: an l = 2 harmonic


def test_shift_invert_matches_dense(monkeypatch):
    """The sparse path (eigsh, shift-invert just below 0) gives the dense eigenvalues and,
    where the eigenvalue is simple, the same eigenfunction up to sign."""
    V, F = _icosphere(1.0, 2)
    lam_d, phi_d = lb.laplace_beltrami_eigen(V, F, 9)
    monkeypatch.setattr(lb, "DENSE_MAX", 0)
    lam_s, phi_s = lb.laplace_beltrami_eigen(V, F, 9)
    np.testing.assert_allclose(lam_s, lam_d, rtol=1e-8, atol=1e-10)
    assert abs(abs(phi_s[:, 0] @ phi_d[:, 0]) / (phi_d[:, 0] @ phi_d[:, 0]) - 1) < 1e-8
    s = np.linalg.svd(np.linalg.qr(phi_s)[0].T @ np.linalg.qr(phi_d)[0], compute_uv=False)
    assert s.min() > 1 - 1e-8  # the same span (k = 9 closes the l = 2 cluster)


def test_square_neumann_and_dirichlet_spectra():
    """An open surface: on the unit square the natural (Neumann) eigenvalues are
    π²(m² + n²) — 0, π², π², 2π² — and with the boundary vertices not free (zero there) the
    Dirichlet ones 2π², 5π², 5π², 8π²; the Dirichlet eigenfunctions vanish off ``free``."""
    V, F, interior = _square(24)
    lam, _ = lb.laplace_beltrami_eigen(V, F, 4)
    np.testing.assert_allclose(lam, np.pi**2 * np.array([0, 1, 1, 2]), rtol=2e-2, atol=1e-9)
    lam, phi = lb.laplace_beltrami_eigen(V, F, 4, free=interior, mass="consistent")
    np.testing.assert_allclose(lam, np.pi**2 * np.array([2, 5, 5, 8]), rtol=2e-2)
    assert np.all(np.delete(phi, interior, axis=0) == 0.0)


def test_eigen_rejects_bad_input(caplog):
    V, F = _icosphere(1.0, 1)
    with pytest.raises(SceneError, match="k = 0"):
        lb.laplace_beltrami_eigen(V, F, 0)
    with pytest.raises(SceneError, match="free surface vertices"):
        lb.laplace_beltrami_eigen(V, F, len(V) + 1)
    with pytest.raises(SceneError, match="mass matrix kind"):
        lb.laplace_beltrami_eigen(V, F, 4, mass="voronoi")
    with pytest.raises(SceneError, match="backend"):
        lb.laplace_beltrami_eigen(V, F, 4, backend="trimesh")
    # the handler on the logger itself: femreg's CLI (run in-process by other tests) stops
    # the package logger from propagating to the root, where caplog listens
    logger = logging.getLogger("femreg_fenicsx.laplace_beltrami")
    logger.addHandler(caplog.handler)
    try:
        with caplog.at_level(logging.WARNING, logger="femreg_fenicsx.laplace_beltrami"):
            lb.laplace_beltrami_eigen(V, F, 3)  # cuts the l = 1 triplet
    finally:
        logger.removeHandler(caplog.handler)
    assert "cuts through" in caplog.text


# --- the force basis -------------------------------------------------------------------------

def test_lb_force_basis_orthonormal_rigid_free_and_near_polynomial(md):
    """On the two spheres (floating; force boundary = the outer sphere): orthonormal columns,
    orthogonal to the rigid motions of the force nodes, 3 k − 6 of them (the six directions
    nearest the rigid motions dropped, not left as projection residue); k = 25 spans nearly
    what polynomial degree 4 does (spherical harmonics of degree <= 4), and holds Table 1's
    uniform inward displacement to 2 %."""
    scene = meshmod.two_spheres_scene(E_inner=100.0, mesh_size=H)
    targets = synthetic_targets(scene, md, E_true={"inner": 100.0}, inward=0.75)
    rf = ReducedFunctional(ForwardProblem(scene, md), targets)
    B = rf.laplace_beltrami_force_basis(25)
    assert B.shape == (rf.n_F, 3 * 25 - 6)
    np.testing.assert_allclose(B.T @ B, np.eye(B.shape[1]), atol=1e-10)
    Qf = rf.fp.force_rigid_basis()
    assert np.abs(Qf.T @ B).max() < 1e-10
    P = rf.polynomial_force_basis(4)
    cos = np.linalg.svd(P.T @ B, compute_uv=False)
    assert cos.min() > 0.99, cos.min()
    X = rf.fp.forces.coords
    w = rf.project_forces((-0.75 * X / np.linalg.norm(X, axis=1)[:, None]).ravel())
    assert np.linalg.norm(w - B @ (B.T @ w)) < 2e-2 * np.linalg.norm(w)
    assert all(np.array_equal(B, other) for other in MPI.COMM_WORLD.allgather(B))
    B_c = rf.laplace_beltrami_force_basis(9, mass="consistent")
    assert B_c.shape == (rf.n_F, 3 * 9 - 6)
    with pytest.raises(SceneError, match="free surface vertices"):  # on every rank
        rf.laplace_beltrami_force_basis(rf.fp.forces.size + 1)
    rf.fp.destroy()


def test_lb_force_basis_per_force_boundary(md):
    """Both spheres as force boundaries: each gets its own eigenfunctions — with k = 1 (the
    constants) the basis is one translation per sphere less the whole body's: 3 columns, a
    relative translation of the spheres; with k = 4 a different linear field on each sphere
    lies in the span (to 2 %)."""
    base = meshmod.two_spheres_scene(E_inner=100.0, mesh_size=H)
    scene = dataclasses.replace(base, boundaries=tuple(
        dataclasses.replace(b, role="force") for b in base.boundaries))
    targets = synthetic_targets(base, md, E_true={"inner": 100.0}, inward=0.75)
    rf = ReducedFunctional(ForwardProblem(scene, md), targets)
    X = rf.fp.forces.coords
    inner = np.linalg.norm(X, axis=1) < 3.4
    B1 = rf.laplace_beltrami_force_basis(1)
    assert B1.shape == (rf.n_F, 3)
    w = rf.project_forces(np.where(inner[:, None], [1.0, 2.0, 3.0], 0.0).ravel())
    assert np.linalg.norm(w - B1 @ (B1.T @ w)) < 1e-10 * np.linalg.norm(w)
    B = rf.laplace_beltrami_force_basis(4)
    assert B.shape == (rf.n_F, 2 * 3 * 4 - 6)
    np.testing.assert_allclose(B.T @ B, np.eye(B.shape[1]), atol=1e-10)
    w = np.where(inner[:, None], X @ np.diag([0.1, -0.2, 0.3]), X @ np.diag([-0.3, 0.0, 0.1]))
    w = rf.project_forces(w.ravel())
    assert np.linalg.norm(w - B @ (B.T @ w)) < 2e-2 * np.linalg.norm(w)
    rf.fp.destroy()


def test_lb_force_basis_open_face(box_scene, box_mesh):
    """A non-floating scene with an open force boundary (the layered box's top face): no
    rigid motion is removed (3 k columns), the basis is orthonormal and holds a uniform
    displacement of the face (its constant eigenfunction)."""
    targets = synthetic_targets(box_scene, box_mesh, E_true={"top": 50.0}, pressure=1.0)
    rf = ReducedFunctional(ForwardProblem(box_scene, box_mesh), targets)
    B = rf.laplace_beltrami_force_basis(6)
    assert B.shape == (rf.n_F, 18)
    np.testing.assert_allclose(B.T @ B, np.eye(18), atol=1e-10)
    w = np.tile([0.0, 0.0, -0.1], rf.fp.forces.size)
    assert np.linalg.norm(w - B @ (B.T @ w)) < 1e-10 * np.linalg.norm(w)
    rf.fp.destroy()


@pytest.mark.mpi
def test_lb_force_basis_same_on_ranks_and_as_serial(sphere_msh):
    """Under mpirun: bit-identical on every rank (rank 0's, broadcast), and the same span as
    a one-rank run of the same mesh (k = 9 closes the l = 2 cluster, so the span does not
    depend on which vectors the eigensolver picks within it)."""
    comm = MPI.COMM_WORLD
    spans = []
    for c in (MPI.COMM_SELF, comm):
        md = meshmod.load(sphere_msh(H), c)
        scene = meshmod.two_spheres_scene(E_inner=100.0, mesh_size=H)
        targets = synthetic_targets(scene, md, E_true={"inner": 100.0}, inward=0.75)
        rf = ReducedFunctional(ForwardProblem(scene, md), targets)
        B = rf.laplace_beltrami_force_basis(9)
        assert all(np.array_equal(B, other) for other in c.allgather(B))
        spans.append(B)
        rf.fp.destroy()
    ser, par = spans
    assert ser.shape == par.shape
    cos = np.linalg.svd(ser.T @ par, compute_uv=False)
    assert cos.min() > 1 - 1e-8, cos.min()
