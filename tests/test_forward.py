"""ForwardProblem: K(E) = Σ E_j K_j, kept factorization, forces by node id, floating scenes."""

import femreg_fenicsx  # noqa: F401, I001

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
from conftest import (match_points, owned_dof_coords, rel_diff, vec_rel_diff,
                      write_permuted_msh)

from femreg_fenicsx import CompositeSphere, ForwardProblem, LoadError, SceneError, compat
from femreg_fenicsx import mesh as meshmod

H = 0.4  # two-sphere mesh size of this module (~12k dofs)


def sphere_scene(**kw):
    return meshmod.two_spheres_scene(mesh_size=H, **kw)


@pytest.fixture(scope="module")
def sphere_md(sphere_mesh):
    return sphere_mesh(H)


@pytest.fixture(scope="module")
def sphere_fp(sphere_md):
    """A floating two-sphere problem at the scene's E; tests must not change its E."""
    fp = ForwardProblem(sphere_scene(), sphere_md)
    yield fp
    fp.destroy()


@pytest.fixture(scope="module")
def box_fp(box_scene, box_mesh):
    """The layered box (fixed bottom face); tests must not change its E."""
    fp = ForwardProblem(box_scene, box_mesh)
    yield fp
    fp.destroy()


@pytest.fixture(scope="module")
def sphere_pressure(sphere_fp):
    """(f, u) of pressure 1 on the outer surface of the floating two-sphere scene."""
    f = sphere_fp.pressure_forces(1.0)
    u = sphere_fp.solve_forces(f)
    yield f, u
    u.destroy()


def rigid_part(fp, x) -> float:
    """|projection of x onto the six rigid-body modes| / |x|, modes built here from the
    vertex coordinates (independently of the package). Collective."""
    xyz = owned_dof_coords(fp)
    u = x.getArray(readonly=True).reshape(-1, 3)
    n = len(xyz)
    R = np.zeros((6, n, 3))
    for i in range(3):
        R[i, :, i] = 1.0
    R[3, :, 0], R[3, :, 1] = -xyz[:, 1], xyz[:, 0]
    R[4, :, 1], R[4, :, 2] = -xyz[:, 2], xyz[:, 1]
    R[5, :, 2], R[5, :, 0] = -xyz[:, 0], xyz[:, 2]
    R = R.reshape(6, -1)
    G = fp.comm.allreduce(R @ R.T, op=MPI.SUM)
    g = fp.comm.allreduce(R @ u.ravel(), op=MPI.SUM)
    c = np.linalg.solve(G, g)
    return float(np.sqrt(c @ G @ c) / x.norm())


def radial(fp, u, name):
    """(r, u_r) at the vertices of a surface, in node-id order (every rank)."""
    s = fp.surfaces[name]
    d = fp.surface_displacement(u, name)
    r = np.linalg.norm(s.coords, axis=1)
    return r, np.sum(d * s.coords, axis=1) / r


# --- compat: mesh data arrays -----------------------------------------------------------------

# (DOLFINx 0.11 made Geometry.dofmaps a list property; 0.9 has a method dofmaps(i); 0.5 has
# Geometry.dofmap. compat.geometry_dofmap called dofmaps(0) and broke every ForwardProblem on
# the wheel before the working-tree fix of compat.py.)
def test_compat_geometry_dofmap(box_mesh):
    msh = box_mesh.mesh
    geo = compat.geometry_dofmap(msh)
    tdim = msh.topology.dim
    im = msh.topology.index_map(tdim)
    assert geo.shape == (im.size_local + im.num_ghosts, 4)
    assert geo.min() >= 0 and geo.max() < msh.geometry.x.shape[0]
    # the P1 dof coordinates of each cell are its geometry nodes' coordinates
    V = compat.vector_space(msh, 1)
    dofs = compat.dofmap_array(V)
    X = V.tabulate_dof_coordinates()
    np.testing.assert_allclose(X[dofs], msh.geometry.x[geo], rtol=0, atol=1e-12)


# --- K(E) = Σ E_j K_j ---------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["two_spheres", "layered_box"])
def test_K_equals_direct_assembly(case, sphere_md, box_scene, box_mesh):
    scene, md = (sphere_scene(), sphere_md) if case == "two_spheres" else (box_scene, box_mesh)
    fp = ForwardProblem(scene, md)
    assert len(fp.K_j) == 2
    assert bool(fp.bcs) == (case == "layered_box")
    rng = np.random.default_rng(42)  # same E on every rank
    for E in (rng.uniform(0.5, 500.0, size=2), np.array([3.0, 1e4])):
        fp.set_E(E)
        np.testing.assert_array_equal(fp.E, E)
        # the DG0 coefficient of the UFL form holds E per subdomain
        for sub, e in zip(scene.subdomains, E, strict=True):
            cells = md.cell_tags.indices[md.cell_tags.values == sub.tag]
            dofs = compat.dofmap_array(fp.forms.E.function_space)[cells, 0]
            np.testing.assert_array_equal(fp.forms.E.x.array[dofs], e)
        A = dolfinx.fem.petsc.assemble_matrix(compat.form(fp.forms.a), fp.bcs, 1.0)
        A.assemble()
        D = A.copy()
        D.axpy(-1.0, fp.K, PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN)
        rel = D.norm(PETSc.NormType.FROBENIUS) / A.norm(PETSc.NormType.FROBENIUS)
        assert rel <= 1e-12, (case, E, rel)
        D.destroy()
        A.destroy()
    fp.destroy()


def test_set_E_by_name_changes_only_that_subdomain(box_scene, box_mesh):
    fp = ForwardProblem(box_scene, box_mesh)
    np.testing.assert_array_equal(fp.E, [10.0, 50.0])
    fp.set_E({"top": 7.5})
    np.testing.assert_array_equal(fp.E, [10.0, 7.5])
    assert fp.E_dict() == {"bottom": 10.0, "top": 7.5}
    with pytest.raises(SceneError, match="unknown subdomains"):
        fp.set_E({"middle": 1.0})
    with pytest.raises(SceneError, match="positive finite"):
        fp.set_E([1.0, -2.0])
    with pytest.raises(SceneError, match="positive finite"):
        fp.set_E([1.0, 2.0, 3.0])
    fp.destroy()


# --- kept factorization -------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["two_spheres", "layered_box"])
def test_new_E_refactorizes_once_and_new_rhs_does_not(case, sphere_md, box_scene, box_mesh):
    scene, md = (sphere_scene(), sphere_md) if case == "two_spheres" else (box_scene, box_mesh)
    fp = ForwardProblem(scene, md)
    assert fp.stats.factorizations == 0
    b = fp.force_vector(fp.pressure_forces(1.0))
    u0 = fp.solve(b)
    assert (fp.stats.factorizations, fp.stats.solves) == (1, 1)

    # a new right-hand side: a triangular solve only
    rng = np.random.default_rng(7)
    f2 = rng.standard_normal(fp.n_force_controls)
    u2 = fp.solve_forces(f2, project=True)
    assert (fp.stats.factorizations, fp.stats.solves) == (1, 2)
    # ... and it is the solution: K u2 = P b2 (P removes the rigid part on floating scenes)
    b2 = fp.force_vector(f2)
    if fp.floating:
        fp.project_rigid(b2)
    r = fp.K.createVecLeft()
    fp.K.mult(u2, r)
    assert vec_rel_diff(r, b2) <= 1e-9

    # a new E: one numeric refactorization at the next solve, none at set_E itself
    E_new = {s.name: 3.0 * s.E + 1.0 for s in scene.subdomains}
    fp.set_E(E_new)
    assert fp.stats.factorizations == 1
    u1 = fp.solve(b)
    assert (fp.stats.factorizations, fp.stats.solves) == (2, 3)
    assert vec_rel_diff(u1, u0) > 1e-3  # E did change the answer

    # same as a fresh problem built with that E
    fresh = ForwardProblem(scene.with_E(E_new), md)
    np.testing.assert_array_equal(fresh.E, fp.E)
    u_ref = fresh.solve(b)
    assert vec_rel_diff(u1, u_ref) <= 1e-10
    # going back to the old E reproduces the old solution
    fp.set_E([s.E for s in scene.subdomains])
    assert vec_rel_diff(fp.solve(b), u0) <= 1e-10
    assert fp.stats.factorizations == 3
    assert fp.factorize() >= 0.0 and fp.stats.factorizations == 4
    for obj in (b, b2, r, u0, u1, u2, u_ref):
        obj.destroy()
    fresh.destroy()
    fp.destroy()


# --- forces are addressed by node id, independent of vertex ordering ----------------------------

def smooth_load(x):
    """A smooth vector field on (N, 3) points (not equilibrated)."""
    return np.stack([np.sin(x[:, 0]) + 0.3 * x[:, 2], np.cos(x[:, 1]) * x[:, 0],
                     0.5 + 0.1 * x[:, 0] * x[:, 1]], axis=1)


def test_force_vector_places_forces_at_their_nodes(box_fp):
    fp = box_fp
    s = fp.forces
    assert s.size > 0 and fp.n_force_controls == 3 * s.size
    assert np.all(np.diff(s.node_ids) > 0)
    # force nodes are the top face (z = 2) vertices
    np.testing.assert_allclose(s.coords[:, 2], 2.0, atol=1e-12)
    f = smooth_load(s.coords)
    b = fp.force_vector(f.ravel())
    # the value at each owned dof is the load at that dof's own coordinates
    xyz = owned_dof_coords(fp)
    arr = b.getArray(readonly=True).reshape(-1, 3)
    on_top = np.abs(xyz[:, 2] - 2.0) < 1e-12
    np.testing.assert_allclose(arr[on_top], smooth_load(xyz[on_top]), rtol=0, atol=1e-14)
    assert np.all(arr[~on_top] == 0.0)
    n_top = fp.comm.allreduce(int(on_top.sum()), op=MPI.SUM)
    assert n_top == s.size
    # and restricting back gives f exactly
    np.testing.assert_array_equal(fp.restrict_to_forces(b), f.ravel())
    with pytest.raises(LoadError, match="expected shape"):
        fp.force_vector(np.zeros(fp.n_force_controls + 3))
    b.destroy()


def test_surface_displacement_in_node_id_order(sphere_fp):
    """A prescribed smooth displacement reads back at the surface coordinates."""
    fp = sphere_fp

    def g(x):  # (3, n) -> (3, n)
        return np.stack([0.1 * x[1] * x[2], -0.05 * x[0] ** 2, 0.02 * x[0] + 0.01 * x[2]])

    u, reactions = fp.solve_prescribed({"outer_surface": g})
    s = fp.surfaces["outer_surface"]
    np.testing.assert_allclose(fp.surface_displacement(u, "outer_surface"), g(s.coords.T).T,
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(s.coords, axis=1), 3.75, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(fp.surfaces["inner_surface"].coords, axis=1),
                               3.0, rtol=1e-9)
    # the reactions are the forces that produce u: solving with them gives u back
    # (up to rigid motion: the floating solve returns the part orthogonal to it)
    assert fp.imbalance(fp.force_vector(reactions)) <= 1e-8
    v = fp.solve_forces(reactions)
    w = u.copy()
    fp.project_rigid(w)
    assert vec_rel_diff(v, w) <= 1e-8
    for obj in (u, v, w):
        obj.destroy()


@pytest.fixture(scope="module")
def permuted_box_mesh(box_msh):
    path = write_permuted_msh(box_msh, box_msh.with_name("layered_box_permuted.msh"), seed=3)
    return meshmod.load(path, MPI.COMM_WORLD)


@pytest.fixture(scope="module")
def permuted_sphere_mesh(sphere_msh):
    src = sphere_msh(H)
    path = write_permuted_msh(src, src.with_name("two_spheres_permuted.msh"), seed=5)
    return meshmod.load(path, MPI.COMM_WORLD)


def test_same_load_on_renumbered_box_gives_same_displacement(box_fp, box_scene,
                                                             permuted_box_mesh):
    """The same physical load on a mesh whose node ids are permuted."""
    other = ForwardProblem(box_scene, permuted_box_mesh)
    assert other.dofs == box_fp.dofs
    p = match_points(box_fp.forces.coords, other.forces.coords)
    assert not np.array_equal(p, np.arange(len(p)))  # the ordering really differs
    ua = box_fp.solve_forces(smooth_load(box_fp.forces.coords).ravel())
    ub = other.solve_forces(smooth_load(other.forces.coords).ravel())
    for name in ("top_face", "interface"):
        ca, cb = box_fp.surfaces[name].coords, other.surfaces[name].coords
        q = match_points(ca, cb)
        da = box_fp.surface_displacement(ua, name)
        db = other.surface_displacement(ub, name)[q]
        assert np.abs(da).max() > 1e-3
        assert rel_diff(db, da) <= 1e-10, name
    # pressure forces, too, follow the nodes
    fa, fb = box_fp.pressure_forces(2.0), other.pressure_forces(2.0)
    assert rel_diff(fb.reshape(-1, 3)[p], fa.reshape(-1, 3)) <= 1e-12
    ua.destroy()
    ub.destroy()
    other.destroy()


def test_same_pressure_on_renumbered_sphere_gives_same_displacement(
        sphere_fp, sphere_pressure, permuted_sphere_mesh):
    other = ForwardProblem(sphere_scene(), permuted_sphere_mesh)
    f, u = sphere_pressure
    ub = other.solve_forces(other.pressure_forces(1.0))
    for name in ("outer_surface", "inner_surface"):
        q = match_points(sphere_fp.surfaces[name].coords, other.surfaces[name].coords)
        assert not np.array_equal(q, np.arange(len(q)))
        da = sphere_fp.surface_displacement(u, name)
        db = other.surface_displacement(ub, name)[q]
        # floating: K is singular; the solve (support + projection) agrees to ~1e-10 only
        assert rel_diff(db, da) <= 1e-9, name
    ub.destroy()
    other.destroy()


# --- floating scene -----------------------------------------------------------------------------

def test_floating_scene_treatment(sphere_fp, sphere_pressure):
    fp = sphere_fp
    assert fp.floating and fp.scene.is_floating
    assert fp.bcs == [] and fp.fixed_blocks.size == 0
    # default: factorize K with a 3-2-1 support, remove the rigid part afterwards
    assert fp.floating_treatment == "support"
    assert "floating" in fp.treatment and "3-2-1 support" in fp.treatment
    assert fp.forces.size == fp.surfaces["outer_surface"].size


@pytest.mark.serial  # MUMPS's null-pivot count is not reliable in parallel (see forward.py)
def test_null_pivot_treatment_finds_six_modes_and_agrees(sphere_fp, sphere_pressure, sphere_md):
    fp = ForwardProblem(sphere_scene(), sphere_md, floating="null-pivots")
    assert "null-pivot detection" in fp.treatment
    f, u = sphere_pressure
    v = fp.solve_forces(f)
    assert fp.null_pivots == 6  # the six rigid-body modes, found by MUMPS
    # the same pseudo-inverse solution as the 3-2-1 support
    assert vec_rel_diff(v, u) <= 1e-9
    v.destroy()
    fp.destroy()


def test_unbalanced_load_raises_and_projection_solves(sphere_fp):
    fp = sphere_fp
    n = fp.forces.size
    f = np.tile([1.0, 0.0, 0.0], n)  # net force in x
    b = fp.force_vector(f)
    assert fp.imbalance(b) > 0.5
    with pytest.raises(LoadError, match="net force or moment"):
        fp.solve(b)
    with pytest.raises(LoadError, match="project=True"):
        fp.solve_forces(f)
    # a pure moment about z is unbalanced too
    c = fp.forces.coords
    torque = np.stack([-c[:, 1], c[:, 0], 0 * c[:, 0]], axis=1).ravel()
    with pytest.raises(LoadError):
        fp.solve_forces(torque)
    # projected: solves, and the solution has no rigid part
    f_mix = f + torque + smooth_load(c).ravel()
    u = fp.solve_forces(f_mix, project=True)
    assert rigid_part(fp, u) <= 1e-10
    bp = fp.force_vector(f_mix)
    fp.project_rigid(bp)
    assert fp.imbalance(bp) <= 1e-12
    r = fp.K.createVecLeft()
    fp.K.mult(u, r)
    assert vec_rel_diff(r, bp) <= 1e-9
    # a load that is itself a rigid mode (over all vertices) projects to zero: u = 0
    xyz = owned_dof_coords(fp)
    rot = fp.K.createVecRight()
    rot.setArray(np.stack([-xyz[:, 1], xyz[:, 0], 0 * xyz[:, 0]], axis=1).ravel())
    assert fp.imbalance(rot) > 0.99
    u0 = fp.solve(rot, project=True)
    assert u0.norm() <= 1e-12 * rot.norm()
    for obj in (b, bp, r, u, u0, rot):
        obj.destroy()


def test_pressure_solution_has_no_rigid_motion(sphere_fp, sphere_pressure):
    fp = sphere_fp
    f, u = sphere_pressure
    assert u.norm() > 0
    assert rigid_part(fp, u) <= 1e-10
    # translations: mean displacement over all vertices
    arr = u.getArray(readonly=True).reshape(-1, 3)
    n = fp.comm.allreduce(len(arr), op=MPI.SUM)
    mean_u = fp.comm.allreduce(arr.sum(axis=0), op=MPI.SUM) / n
    rms = np.sqrt(fp.comm.allreduce(float(np.sum(arr**2)), op=MPI.SUM) / n)
    assert np.linalg.norm(mean_u) <= 1e-10 * rms


def test_pressure_solution_matches_analytic(sphere_fp, sphere_pressure):
    fp = sphere_fp
    f, u = sphere_pressure
    exact = CompositeSphere(100.0, 0.40, 10.0, 0.35, a=3.0, b=3.75, pressure=1.0)
    for name, R in (("inner_surface", 3.0), ("outer_surface", 3.75)):
        r, ur = radial(fp, u, name)
        ex = float(exact.radial_displacement(R))
        assert ex < 0  # inward
        assert abs(ur.mean() - ex) <= 0.03 * abs(ex), (name, ur.mean(), ex)
        # and the field is nearly radial: tangential part small
        d = fp.surface_displacement(u, name)
        tang = d - (ur / r)[:, None] * fp.surfaces[name].coords
        assert np.linalg.norm(tang, axis=1).max() <= 0.1 * abs(ex)


def test_pressure_forces_have_no_net_force_or_moment(sphere_fp):
    fp = sphere_fp
    f = fp.pressure_forces(1.0).reshape(-1, 3)
    x = fp.forces.coords
    scale = np.linalg.norm(f, axis=1).sum()
    assert np.linalg.norm(f.sum(axis=0)) <= 1e-12 * scale
    assert np.linalg.norm(np.cross(x, f).sum(axis=0)) <= 1e-12 * scale * 3.75
    assert fp.imbalance(fp.force_vector(f.ravel())) <= 1e-12
    # inward, and Σ f·n = -p × area (polyhedral area just below the sphere's 4π b²)
    fn = np.sum(f * x, axis=1) / np.linalg.norm(x, axis=1)
    assert np.all(fn < 0)
    area = 4 * np.pi * 3.75**2
    assert 0.97 * area <= -fn.sum() <= area
    # linear in p
    np.testing.assert_allclose(fp.pressure_forces(-2.5).reshape(-1, 3), -2.5 * f, rtol=1e-13,
                               atol=1e-15 * scale)


def test_pressure_only_on_force_boundaries(sphere_fp):
    with pytest.raises(LoadError, match="'inner_surface'.*'free'"):
        sphere_fp.pressure_forces(1.0, boundaries=["inner_surface"])


# --- fixed boundary -----------------------------------------------------------------------------

def test_fixed_dofs_are_exactly_zero(box_fp):
    fp = box_fp
    assert not fp.floating and "bottom_face" in fp.treatment
    n_owned = fp.V.dofmap.index_map.size_local
    owned_fixed = fp.fixed_blocks[fp.fixed_blocks < n_owned]
    xyz = owned_dof_coords(fp)
    np.testing.assert_allclose(xyz[owned_fixed, 2], 0.0, atol=1e-12)
    n_fixed = fp.comm.allreduce(len(owned_fixed), op=MPI.SUM)
    n_bottom = fp.comm.allreduce(int(np.sum(np.abs(xyz[:, 2]) < 1e-12)), op=MPI.SUM)
    assert n_fixed == n_bottom > 0
    rng = np.random.default_rng(11)
    for f in (fp.pressure_forces(1.0), rng.standard_normal(fp.n_force_controls)):
        u = fp.solve_forces(f)
        arr = u.getArray(readonly=True).reshape(-1, 3)
        assert np.all(arr[owned_fixed] == 0.0)
        assert fp.comm.allreduce(float(np.abs(arr).max()), op=MPI.MAX) > 1e-3
        u.destroy()
    # pressing the top face down moves it down
    u = fp.solve_forces(fp.pressure_forces(1.0))
    assert fp.surface_displacement(u, "top_face")[:, 2].mean() < 0
    u.destroy()


def test_dofs_is_global_count(box_fp, box_msh):
    """P1: three unknowns per mesh node, the nodes counted by meshio from the .msh file
    itself (independently of DOLFINx's partitioned dofmap), on any rank count."""
    meshio = pytest.importorskip("meshio")
    m = meshio.read(box_msh)
    used = np.unique(np.concatenate([c.data.ravel() for c in m.cells if c.type == "tetra"]))
    assert len(used) == len(m.points)  # every node is a vertex of some tetrahedron
    assert box_fp.dofs == 3 * len(m.points)
    n = box_fp.comm.allreduce(box_fp.V.dofmap.index_map.size_local, op=MPI.SUM)
    assert box_fp.dofs == 3 * n
