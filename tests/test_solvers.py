"""Solver variants: CG + GAMG with the rigid-body near-null space, and the Dirichlet-to-
Neumann map used to precondition force estimation."""

import femreg_fenicsx  # noqa: F401, I001

from mpi4py import MPI

import numpy as np
import pytest

from femreg_fenicsx import ForwardProblem, LoadError
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.experiments import inward_radial, synthetic_targets
from femreg_fenicsx.optimizer import EstimateOptions, estimate
from femreg_fenicsx.reduced import ReducedFunctional


@pytest.fixture(scope="module")
def box():
    scene = meshmod.layered_box_scene(mesh_size=0.5)
    return scene, meshmod.for_scene(scene, MPI.COMM_WORLD)


@pytest.fixture(scope="module")
def spheres():
    scene = meshmod.two_spheres_scene(mesh_size=0.7)
    return scene, meshmod.for_scene(scene, MPI.COMM_WORLD)


@pytest.mark.parametrize("which", ["box", "spheres"])
def test_cg_gamg_matches_mumps(which, request):
    """The iterative option gives the direct answer, fixed and floating (null space)."""
    scene, md = request.getfixturevalue(which)
    direct = ForwardProblem(scene, md)
    cg = ForwardProblem(scene, md, solver="cg-gamg", options_prefix="test_gamg_")
    f = direct.pressure_forces(1.0)
    ud, uc = direct.solve_forces(f), cg.solve_forces(f)
    assert (ud - uc).norm() / ud.norm() < 1e-9
    assert 0 < cg.ksp.getIterationNumber() < 200
    assert "GAMG" in cg.treatment or not cg.floating


def test_dirichlet_to_neumann(spheres):
    """S w reproduces w at the force nodes, S is symmetric, S kills rigid motion,
    and displacement_of inverts it on equilibrated forces."""
    scene, md = spheres
    fp = ForwardProblem(scene, md)
    dtn = fp.dirichlet_to_neumann()
    n = fp.n_force_controls
    rng = np.random.default_rng(3)
    w1, w2 = rng.standard_normal(n), rng.standard_normal(n)
    w1 = MPI.COMM_WORLD.bcast(w1, root=0)
    w2 = MPI.COMM_WORLD.bcast(w2, root=0)
    f1, f2 = dtn.apply(w1), dtn.apply(w2)
    # symmetric
    assert abs(w2 @ f1 - w1 @ f2) <= 1e-10 * abs(w2 @ f1)
    # positive semi-definite and equilibrated
    assert w1 @ f1 > 0
    # solving with those forces puts the force nodes at w (up to rigid motion)
    u = fp.solve_forces(f1)
    w_back = fp.restrict_to_forces(u).reshape(-1, 3)
    d = w_back - w1.reshape(-1, 3)
    X = fp.forces.coords - fp.forces.coords.mean(axis=0)
    # remove the best rigid motion (translation + small rotation) from the difference
    A = np.zeros((3 * len(X), 6))
    for i in range(3):
        A[i::3, i] = 1.0
    A[0::3, 3], A[1::3, 3] = -X[:, 1], X[:, 0]
    A[1::3, 4], A[2::3, 4] = -X[:, 2], X[:, 1]
    A[2::3, 5], A[0::3, 5] = -X[:, 0], X[:, 2]
    coef, *_ = np.linalg.lstsq(A, d.ravel(), rcond=None)
    assert np.linalg.norm(d.ravel() - A @ coef) < 1e-8 * np.linalg.norm(w1)
    # rigid w gives no force
    t = np.tile([1.0, -2.0, 0.5], len(X))
    assert np.linalg.norm(dtn.apply(t)) < 1e-9 * np.linalg.norm(f1)
    # displacement_of inverts apply (up to rigid motion, which S ignores)
    w_inv = dtn.displacement_of(f1)
    assert np.linalg.norm(dtn.apply(w_inv) - f1) < 1e-8 * np.linalg.norm(f1)
    dtn.destroy()


def test_prescribed_from_node_array(box):
    """A prescribed displacement given as node values equals the same given as a callable."""
    scene, md = box
    fp = ForwardProblem(scene, md)
    fn = inward_radial(0.1, center=(2.0, 2.0, -5.0))
    nodes = fp.boundary_nodes("top_face")
    values = fn(nodes.coords.T).T
    u1, r1 = fp.solve_prescribed({"top_face": fn})
    u2, r2 = fp.solve_prescribed({"top_face": values})
    assert (u1 - u2).norm() <= 1e-12 * u1.norm()
    assert np.linalg.norm(r1 - r2) <= 1e-10 * np.linalg.norm(r1)
    with pytest.raises(LoadError, match="expected shape"):
        fp.solve_prescribed({"top_face": values[:-1]})


@pytest.mark.parametrize("rtol", [1e-12, 1e-8])
def test_estimate_with_cg_gamg_gives_the_direct_E(sphere_mesh, rtol):
    """A Table 1 case (true 100 from 200, same-mesh targets) estimated with CG + GAMG in every
    solve (forward, adjoint, Dirichlet-to-Neumann, initial forces) converges to MUMPS's E, also
    with a Krylov tolerance of 1e-8 (inexact solves, hence inexact gradients: L-BFGS-B must
    not stall on them). Measured on 0.5.2: 38 iterations each; E 3.6e-12 (rtol 1e-12) and
    6.5e-7 (1e-8) from MUMPS's serially, within 4e-8 on 2 ranks (three runs). At rtol 1e-6 it
    still converges (E within 4.2e-5) but where it stops is not reproducible on 2 ranks
    (37 or 30 iterations in three runs; 2-rank runs are not bitwise reproducible — even
    MUMPS's E differs by ~1e-12 between them — and at 1e-6 that is enough to move the stop;
    which part of the stack varies was not traced), so that tolerance is not tested here."""
    md = sphere_mesh(0.8)
    scene = meshmod.two_spheres_scene(E_inner=200.0, mesh_size=0.8)
    targets = synthetic_targets(scene, md, E_true={"inner": 100.0}, inward=0.75)
    res = {}
    for solver, opts in (("mumps", None), ("cg-gamg", {"ksp_rtol": rtol})):
        fp = ForwardProblem(scene, md, solver=solver, petsc_options=opts,
                            options_prefix=f"t_est_{solver.replace('-', '_')}_")
        res[solver] = estimate(ReducedFunctional(fp, targets), EstimateOptions())
        fp.destroy()
    d, c = res["mumps"], res["cg-gamg"]
    assert d.reason == "converged" and c.reason == "converged", (d.reason, c.reason)
    assert abs(d.E["inner"] / 100.0 - 1) < 1e-3, d.E
    assert abs(c.E["inner"] / d.E["inner"] - 1) < (1e-9 if rtol < 1e-10 else 1e-4), (c.E, d.E)
    assert abs(c.iterations - d.iterations) <= 3, (c.iterations, d.iterations)


def test_synthetic_targets_use_the_solver_given(spheres, monkeypatch):
    """The forward run that makes synthetic targets uses the estimation's solver (table1
    --solver cg-gamg at 1M dofs died in a MUMPS LU factorization of the target run, out of
    memory), and its targets are MUMPS's to CG's tolerance."""
    from femreg_fenicsx import experiments  # noqa: PLC0415

    scene, md = spheres
    used = []
    real = experiments.forward_problem

    def spy(*args, **kwargs):
        used.append(kwargs.get("solver"))
        return real(*args, **kwargs)

    monkeypatch.setattr(experiments, "forward_problem", spy)
    cg = synthetic_targets(scene, md, E_true={"inner": 150.0}, solver="cg-gamg")
    direct = synthetic_targets(scene, md, E_true={"inner": 150.0})
    assert used == ["cg-gamg", "mumps"]
    for name, t in direct.items():
        size = np.ptp(t.vertices, axis=0).max()
        assert np.max(np.abs(cg[name].vertices - t.vertices)) < 1e-9 * size, name
