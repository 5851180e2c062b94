"""Uncertainty of E with *nodal* forces profiled out (``ReducedFunctional.profiled_nodal``):
the matrix-free force Jacobian against its transpose, finite differences and a dense ridge
solve, and what the estimate reports on a scene that determines E (two spheres) and on one
whose nodal forces trade off with E (the layered box of issue 11)."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)
import math

from mpi4py import MPI
import numpy as np
import pytest

from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.experiments import synthetic_targets, table1_case
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.optimizer import EstimateOptions, estimate, initial_forces
from femreg_fenicsx.reduced import ReducedFunctional, _NodalJacobian

TRUE_TOP = 30.0


def _box_rf(box_mesh, E_top: float) -> ReducedFunctional:
    """The layered box (bottom fixed, top face loaded and moving, interface moving), exact
    targets from a uniform top pressure with the top layer at E = 30. Collective."""
    scene = meshmod.layered_box_scene(E_top=E_top)
    targets = synthetic_targets(scene, box_mesh, E_true={"top": TRUE_TOP}, pressure=1.0)
    return ReducedFunctional(ForwardProblem(scene, box_mesh, reuse="krylov"), targets)


def test_nodal_jacobian_transpose_columns_and_ridge(box_mesh):
    """A and Aᵀ are transposes (to rounding); the ln E column with the force nodes held
    matches a finite difference that holds them (forces re-derived through a DtN map at the
    perturbed E); and the CGLS profiled curvature equals the dense ridge formula
    bᵀb − bᵀA (AᵀA + λI)⁻¹ Aᵀb built from every column of A."""
    comm = MPI.COMM_WORLD
    rf = _box_rf(box_mesh, 10.0)
    fp = rf.fp
    x = rf.join([10.0], initial_forces(rf))
    op = _NodalJacobian(rf, x)
    rng = np.random.default_rng(7)  # the same global y on every rank
    y = rng.normal(size=rf.n_F)
    rho = np.random.default_rng(100 + comm.rank).normal(size=op.r_cur.size)
    lhs, rhs = op.dot(op.A(y), rho), float(y @ op.AT(rho))
    assert lhs == pytest.approx(rhs, rel=1e-9), (lhs, rhs)

    col = op.parameter_columns()[0]
    w = fp.restrict_to_forces(op.ev.u)
    eps = 1e-6
    E = np.array(fp.E, dtype=float)
    E[1] = 10.0 * math.exp(eps)
    fp.set_E(E)
    dtn = fp.dirichlet_to_neumann()
    f_eps = dtn.apply(w)  # the forces that hold the force nodes at w with E perturbed
    dtn.destroy()
    op_eps = _NodalJacobian(rf, rf.join([E[1]], f_eps))
    fd = (op_eps.r_cur - op.r_cur) / eps
    op_eps.destroy()
    # the Gauss–Newton model linearizes each vertex's distance |d| (Jacobian d̂d̂ᵀ: the
    # facet's nnᵀ, or the direction to a closest edge or corner), so compare along d̂
    d = op.r_cur.reshape(-1, 3)
    nd = np.linalg.norm(d, axis=1)
    keep = nd > 1e-8  # the force nodes start on their targets (d̂ undefined; w held: 0)
    dh = d[keep] / nd[keep, None]
    a = np.sum(dh * fd.reshape(-1, 3)[keep], axis=1)
    b = np.sum(dh * col.reshape(-1, 3)[keep], axis=1)
    # measured 2.2e-4 (the closest facet's normal vs a nearby one's on the deformed
    # target); a wrong sign, a missing E factor or w not held is off by O(1)
    rel = math.sqrt(op.dot(a - b, a - b) / op.dot(b, b))
    assert rel < 1e-3, rel
    # the same point again (op's state): E back at 10
    rf.evaluate(x)

    sigma, tau = 0.01, 0.05
    lam = (sigma / tau) ** 2
    cols = np.stack([op.A(e) for e in np.eye(rf.n_F)], axis=1)  # this rank's rows
    AtA = comm.allreduce(cols.T @ cols, op=MPI.SUM)
    Atb = comm.allreduce(cols.T @ col, op=MPI.SUM)
    S_dense = op.dot(col, col) - Atb @ np.linalg.solve(AtA + lam * np.eye(rf.n_F), Atb)
    op.destroy()
    prof = rf.profiled_nodal(x, sigma, prior=tau, rtol=1e-10, maxiter=3000)
    assert prof.converged
    assert prof.hessian[0, 0] == pytest.approx(S_dense, rel=1e-4), (prof.hessian, S_dense)
    assert S_dense < 0.9 * op.dot(col, col)  # profiling the forces out costs curvature (0.62x)
    fp.destroy()


@pytest.mark.parametrize("scene_kind", ["box", "spheres"])
def test_nodal_jacobian_direct_path_is_the_two_solve_one(scene_kind, box_mesh, sphere_mesh):
    """P1: A and Aᵀ through the DtN solve's own field E w (one solve each) equal the DtN
    map followed by a tangent (resp. an adjoint) solve (two each) to rounding, on a fixed
    scene (the box) and a floating one (the spheres: E w less its rigid-body part)."""
    comm = MPI.COMM_WORLD
    if scene_kind == "box":
        rf = _box_rf(box_mesh, 10.0)
        x = rf.join([10.0], initial_forces(rf))
    else:
        md = sphere_mesh(0.8)
        scene = meshmod.two_spheres_scene(E_inner=200.0, mesh_size=0.8)
        targets = synthetic_targets(scene, md, E_true={"inner": 100.0}, inward=0.75)
        rf = ReducedFunctional(ForwardProblem(scene, md), targets)
        x = rf.initial_controls().copy()
        x[rf.F_slice] = initial_forces(rf)
    fp = rf.fp
    try:
        op = _NodalJacobian(rf, x)
        assert op.direct
        y = np.random.default_rng(7).normal(size=rf.n_F)
        rho = np.random.default_rng(100 + comm.rank).normal(size=op.r_cur.size)
        s0 = dict(fp.stats.as_dict())
        a1, t1 = op.A(y), op.AT(rho)
        s1 = dict(fp.stats.as_dict())
        assert s1["solves_total"] - s0["solves_total"] == 2  # one DtN solve each
        op.direct = False
        a0, t0 = op.A(y), op.AT(rho)
        s2 = dict(fp.stats.as_dict())
        assert s2["solves_total"] - s1["solves_total"] == 4
        assert math.sqrt(op.dot(a1 - a0, a1 - a0)) <= 1e-10 * math.sqrt(op.dot(a0, a0))
        assert np.linalg.norm(t1 - t0) <= 1e-10 * np.linalg.norm(t0)
        op.destroy()
    finally:
        fp.destroy()


def test_nodal_valley_on_the_box_is_reported(box_mesh):
    """From E 10 (true 30) with nodal forces and no valley steps the optimizer stops
    'converged' well short of the truth (measured 25.39, −15 %): the forces trade off with
    E. The result says so — a valley warning whose profiled step points toward the truth,
    a standard deviation of ln E, not trusted. The default valley steps follow that step
    (measured on 0.5.2: 26.89 after two steps, a third undone; 0.11: 27.02): closer, and still not trusted (the
    box does not determine E with nodal forces)."""
    rf = _box_rf(box_mesh, 10.0)
    res = estimate(rf, EstimateOptions(valley_steps=0))
    rf.fp.destroy()
    rf = _box_rf(box_mesh, 10.0)
    stepped = estimate(rf, EstimateOptions())
    rf.fp.destroy()
    assert 0 < math.log(TRUE_TOP / stepped.E["top"]) < math.log(TRUE_TOP / res.E["top"])
    assert not stepped.trusted, stepped.warnings
    assert any(r["block"] == "valley" for r in stepped.history)
    assert res.reason == "converged"
    gap = math.log(TRUE_TOP / res.E["top"])
    assert gap > 0.05, res.E  # the valley this test is about
    valley = [w for w in res.warnings if "valley" in w]
    assert len(valley) == 1 and not res.trusted, res.warnings
    assert "ln E would still move by +" in valley[0], valley[0]  # toward the truth
    assert res.lnE_std is not None and 0.0 < res.lnE_std["top"] < math.inf
    assert res.noise_source == "final RMS"


def test_nodal_std_on_spheres(sphere_mesh):
    """Two spheres (Table 1, exact targets, nodal forces): E is determined — no valley
    warning, a small standard deviation that covers the actual error."""
    md = sphere_mesh(0.8)
    rec, res, rf = table1_case(md, true_E=100.0, initial_E=200.0, mesh_size=0.8)
    rf.fp.destroy()
    assert res.trusted, res.warnings
    std = res.lnE_std["inner"]
    assert 0.0 < std < 0.05, std
    assert abs(math.log(res.E["inner"] / 100.0)) < std, (res.E, std)
    assert res.E_ratio_std["inner"] == pytest.approx(res.E["inner"] / 10.0 * std)
