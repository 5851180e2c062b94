"""A nearly singular scene: a two-layer box held only by a strip of facets 0.02 wide along
one edge of its bottom face, the rest of which carries the unknown forces (the force
boundary touches the fixed one along a single edge). Rotation about the strip is resisted
only by the strip's width, so K is nearly singular: every solve must still pass its
backward-error check, agree across solvers, and fail loudly (naming the scene) when it
does not meet the tolerance."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

from mpi4py import MPI
from petsc4py import PETSc

import gmsh
import numpy as np
import pytest

from femreg_fenicsx import ForwardProblem, mesh as meshmod
from femreg_fenicsx.exceptions import SolverError
from femreg_fenicsx.scene import Boundary, MeshSpec, Scene, Subdomain

DELTA = 0.02  # strip width
E_TRUE = 30.0


def _build_strip_box(path, delta, h=0.3):
    """2 × 2 × 1 box of two layers; bottom face split into the strip [0, δ] × [0, 2]
    (tag 5) and the rest (tag 4); interface 3, top and sides 6. Mesh size δ at the strip."""
    gmsh.initialize()
    gmsh.option.setNumber("General.Terminal", 0)
    occ = gmsh.model.occ
    lower, upper = occ.addBox(0, 0, 0, 2, 2, 0.5), occ.addBox(0, 0, 0.5, 2, 2, 0.5)
    occ.fragment([(3, lower), (3, upper)], [(2, occ.addRectangle(0, 0, 0, delta, 2))])
    occ.synchronize()
    vols = sorted(gmsh.model.getEntities(3), key=lambda e: occ.getCenterOfMass(*e)[2])
    groups = {3: [], 4: [], 5: [], 6: []}
    for _, s in gmsh.model.getEntities(2):
        x0, _, z0, x1, _, z1 = gmsh.model.getBoundingBox(2, s)
        if abs(z1 - z0) < 1e-6 and abs(z0) < 1e-6:
            groups[5 if x1 < delta + 1e-6 else 4].append(s)
        elif abs(z1 - z0) < 1e-6 and abs(z0 - 0.5) < 1e-6:
            groups[3].append(s)
        else:
            groups[6].append(s)
    gmsh.model.addPhysicalGroup(3, [vols[0][1]], 1)
    gmsh.model.addPhysicalGroup(3, [vols[1][1]], 2)
    for tag, ents in groups.items():
        gmsh.model.addPhysicalGroup(2, ents, tag)
    field = gmsh.model.mesh.field
    d = field.add("Distance")
    field.setNumbers(d, "SurfacesList", groups[5])
    t = field.add("Threshold")
    for key, val in (("InField", d), ("SizeMin", delta), ("SizeMax", h), ("DistMin", delta),
                     ("DistMax", 4 * h)):
        field.setNumber(t, key, val)
    field.setAsBackgroundMesh(t)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.CharacteristicLengthMax", h)
    gmsh.model.mesh.generate(3)
    gmsh.write(str(path))
    gmsh.finalize()


@pytest.fixture(scope="module")
def strip(session_dir):
    comm = MPI.COMM_WORLD
    path = session_dir / "strip_box.msh"
    if comm.rank == 0:
        _build_strip_box(path, DELTA)
    comm.Barrier()
    scene = Scene(
        name="strip_box",
        subdomains=(Subdomain(tag=1, name="bottom", E=10.0, nu=0.3, reference=True),
                    Subdomain(tag=2, name="top", E=E_TRUE, nu=0.3)),
        boundaries=(Boundary(tag=3, name="interface", role="free"),
                    Boundary(tag=4, name="loaded", role="force"),
                    Boundary(tag=5, name="strip", role="fixed", moving=False),
                    Boundary(tag=6, name="outer", role="free")),
        mesh=MeshSpec(file=str(path)))
    return scene, meshmod.load(path, comm)


def _solve(scene, md, solver):
    fp = ForwardProblem(scene, md, solver=solver)
    b = fp.force_vector(fp.pressure_forces(1.0))
    u = fp.solve_forces(fp.pressure_forces(1.0))
    return fp, b, u


def test_direct_solves_pass_the_backward_check_and_agree(strip):
    """MUMPS LU and LDLᵀ agree to 1e-9 on the nearly singular K; their backward errors are
    at rounding level although |Kx − b| / |b| is far above it (what a |b|-relative residual
    test would have called a failure)."""
    scene, md = strip
    out = {}
    for solver in ("mumps", "mumps-cholesky"):
        fp, b, u = _solve(scene, md, solver)
        eta = fp.check_residual(fp.K, u, b, "test")
        r = fp.K.createVecLeft()
        fp.K.mult(u, r)
        r.axpy(-1.0, b)
        rel_b = r.norm() / b.norm()
        assert eta < 1e-14 and rel_b > 100 * eta, (solver, eta, rel_b)
        # the load turns the body about the strip: displacements ≫ the box's size
        assert MPI.COMM_WORLD.allreduce(float(np.abs(u.getArray()).max()), op=MPI.MAX) > 50.0
        out[solver] = fp.vertex_values(u)
        fp.destroy()
    diff = np.linalg.norm(out["mumps-cholesky"] - out["mumps"])
    scale = np.linalg.norm(out["mumps"])
    assert MPI.COMM_WORLD.allreduce(diff**2) ** 0.5 <= 1e-9 * MPI.COMM_WORLD.allreduce(scale**2) ** 0.5


def test_cg_gamg_meets_the_backward_check_and_agrees_with_lu(strip):
    scene, md = strip
    res = {}
    for solver in ("mumps", "cg-gamg"):
        fp, b, u = _solve(scene, md, solver)
        assert fp.check_residual(fp.K, u, b, "test") <= fp.residual_tol
        res[solver] = fp.vertex_values(u)
        fp.destroy()
    comm = MPI.COMM_WORLD
    diff = comm.allreduce(float(np.sum((res["cg-gamg"] - res["mumps"]) ** 2))) ** 0.5
    scale = comm.allreduce(float(np.sum(res["mumps"] ** 2))) ** 0.5
    assert diff <= 1e-8 * scale


def test_a_solve_failing_the_check_names_the_scene_on_every_rank(strip):
    scene, md = strip
    fp = ForwardProblem(scene, md, residual_tol=1e-20)
    with pytest.raises(SolverError, match=r"scene 'strip_box'.*backward error"):
        fp.solve_forces(fp.pressure_forces(1.0))
    assert fp.stats.refinements == fp.REFINEMENT_STEPS  # refinement tried first
    fp.destroy()


def test_force_nodes_on_the_shared_edge_are_fixed(strip):
    """The vertices the force face shares with the strip (the edge x = δ, z = 0) are fixed,
    not force unknowns."""
    scene, md = strip
    fp = ForwardProblem(scene, md)
    X = fp.forces.coords
    on_strip = (X[:, 0] <= DELTA + 1e-9) & (np.abs(X[:, 2]) < 1e-9)
    assert len(X) > 0 and not np.any(on_strip)
    strip_nodes = fp.boundary_nodes("strip").coords
    assert np.sum(np.abs(strip_nodes[:, 0] - DELTA) < 1e-9) >= 2 * int(2 / 0.3)
    fp.destroy()


def test_the_norm_used_is_the_infinity_norm(strip):
    """check_residual's value is |r|∞ / (|K|∞ |x|∞ + |b|∞), computed here independently."""
    scene, md = strip
    fp, b, u = _solve(scene, md, "mumps")
    r = fp.K.createVecLeft()
    fp.K.mult(u, r)
    r.axpy(-1.0, b)
    inf = PETSc.NormType.NORM_INFINITY
    expected = r.norm(inf) / (fp.K.norm(inf) * u.norm(inf) + b.norm(inf))
    assert fp.check_residual(fp.K, u, b, "test") == pytest.approx(expected, rel=1e-12)
    fp.destroy()
