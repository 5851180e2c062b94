"""Discretizations, laws and solvers behind the forward interface: P2 and mixed P2–P1 u–p
against locking, the vertex maps, laws linear / affine / nonlinear in E (detected), user
parameters as controls (Taylor tests), every solve's residual check, and the solver choice.

Locking oracle: the thick hollow sphere (a = 1, b = 2) under internal pressure, whose Lamé
solution holds for any ν < 1/2 (:class:`femreg_fenicsx.analytic.HollowSphere`). All tests
are collective (the same order on every rank).
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

from mpi4py import MPI

import warnings

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import pytest
import ufl
from conftest import check_rates, taylor

from femreg_fenicsx import ForwardProblem, compat
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.analytic import HollowSphere
from femreg_fenicsx.discretization import ELEMENTS, discretization
from femreg_fenicsx.exceptions import LockingWarning, SceneError, SolverError
from femreg_fenicsx.experiments import analytic_targets, inward_radial, synthetic_targets
from femreg_fenicsx.forms import isotropic_stress
from femreg_fenicsx.optimizer import (
    EstimateOptions,
    discretization_check,
    discretization_warnings,
    estimate,
    higher_element,
)
from femreg_fenicsx.reduced import ReducedFunctional
from femreg_fenicsx.scene import ELEMENTS as SCENE_ELEMENTS
from femreg_fenicsx.scene import LOCKING_NU, Scene

COMM = MPI.COMM_WORLD
H_HOLLOW = 0.35  # hollow-sphere mesh size (P2: 18k dofs)
H_SPHERES = 0.8  # two-sphere mesh size of the Taylor tests (P2: 15k dofs)


@pytest.fixture(scope="module")
def hollow_msh(session_dir):
    return meshmod.cached_msh("hollow_sphere", directory=session_dir, mesh_size=H_HOLLOW)


@pytest.fixture(scope="module")
def hollow_md(hollow_msh):
    return meshmod.load(hollow_msh, COMM)


def hollow_scene(hollow_msh, nu, kind="P1"):
    return meshmod.hollow_sphere_scene(nu=nu, mesh_size=H_HOLLOW, msh_file=str(hollow_msh)) \
        .replace(discretization=kind)


def radial_error(fp, u, exact, wall):
    """Relative error of the mean radial displacement of a wall's vertices."""
    X = fp.surfaces[wall].coords
    d = fp.surface_displacement(u, wall)
    r = np.linalg.norm(X, axis=1)
    return float(np.mean(np.sum(d * X, axis=1) / r) / np.mean(exact.radial_displacement(r)) - 1)


def quiet_forward(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LockingWarning)
        return ForwardProblem(*args, **kwargs)


# --- the vertex maps --------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["P2", "P2-P1"])
def test_vertex_maps(hollow_md, kind):
    """S P = I on the vertices, P reproduces a linear field exactly, Sᵀ is S's adjoint."""
    d = discretization(hollow_md.mesh, kind, n_pressures=2)
    n = d.V.dofmap.index_map.size_local
    X = d.V.tabulate_dof_coordinates()[:n, :3]
    A = np.array([[1.0, 2, 3], [0, 1, -1], [2, 0, 1]])
    lin = (X @ A.T + 0.5).ravel()
    w = d.from_vertices(lin)
    assert np.abs(d.vertex_values(w) - lin).max() < 1e-13
    f = dolfinx.fem.Function(d.W)
    (f.sub(0) if d.mixed else f).interpolate(lambda x: A @ x[:3] + 0.5)
    nw = w.getLocalSize()
    assert np.abs(w.getArray(readonly=True) - f.x.array[:nw]).max() < 1e-13
    rng = np.random.default_rng(COMM.rank)
    g, y = rng.standard_normal(3 * n), d.w_vector()
    y.setArray(rng.standard_normal(nw))
    lhs = COMM.allreduce(float(g @ d.vertex_values(y)), op=MPI.SUM)
    assert abs(lhs - d.from_vertices(g, transpose_of_S=True).dot(y)) < 1e-10 * abs(lhs)
    d.destroy()


def test_elements_agree_with_the_scene_list():
    assert tuple(ELEMENTS) == SCENE_ELEMENTS


@pytest.mark.parametrize("kind", list(ELEMENTS))
def test_patch_test_linear_field(spheres_msh, spheres_md, kind):
    """A linear displacement prescribed on the surface of a homogeneous solid ball (the
    two-sphere scene with equal materials) is reproduced exactly at the interior vertices."""
    scene = meshmod.two_spheres_scene(E_inner=10.0, nu_inner=0.35, mesh_size=H_SPHERES,
                                      msh_file=str(spheres_msh)).replace(discretization=kind)
    fp = ForwardProblem(scene, spheres_md)

    def field(x):
        return -0.01 * x[:3] + 0.002 * x[[1, 2, 0]]

    u, _ = fp.solve_prescribed({"outer_surface": field})
    X = fp.surfaces["inner_surface"].coords
    assert np.abs(fp.surface_displacement(u, "inner_surface") - field(X.T).T).max() < 1e-12
    fp.destroy()


# --- locking ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def curved_msh(session_dir):
    """The hollow sphere with ten-node (curved) tetrahedra: no O(h²) facet error."""
    return meshmod.cached_msh("hollow_sphere", directory=session_dir, mesh_size=H_HOLLOW,
                              geometry_order=2)


@pytest.fixture(scope="module")
def curved_md(curved_msh):
    return meshmod.load(curved_msh, COMM)


@pytest.mark.parametrize("nu", [0.49, 0.499, 0.4999])
def test_hollow_sphere_under_pressure_mixed_is_locking_free(curved_msh, curved_md, nu):
    """Internal pressure, curved mesh of size 0.35: P2–P1's mean radial displacement of both
    walls is within 1 % of Lamé's at every ν (measured −0.6 … −0.3 %), where P1 is more than
    10 % off (measured −60 % at 0.49, −99 % at 0.4999) and P2 alone degrades as ν → 1/2
    (−7.6 % on the outer wall at 0.4999)."""
    exact = HollowSphere(a=1.0, b=2.0, E=10.0, nu=nu, p_i=1.0)
    errs = {}
    for kind in ("P1", "P2", "P2-P1"):
        fp = quiet_forward(hollow_scene(curved_msh, nu, kind), curved_md)
        u = fp.solve_forces(fp.pressure_forces(1.0))
        errs[kind] = [radial_error(fp, u, exact, wall) for wall in ("inner_wall", "outer_wall")]
        fp.destroy()
    assert max(abs(e) for e in errs["P2-P1"]) < 0.01, errs
    assert min(errs["P1"]) < -0.10 and max(errs["P1"]) < -0.10, errs
    assert abs(errs["P2"][1]) > abs(errs["P2-P1"][1]), errs


@pytest.mark.parametrize("nu", [0.49, 0.4999])
def test_hollow_sphere_prescribed_mixed_on_straight_cells(hollow_msh, hollow_md, nu):
    """Exact Lamé displacement prescribed on the inner wall of the straight-sided mesh (its
    facet error does not enter a prescribed displacement): P2–P1 gives the outer wall's
    radial displacement within 0.2 % (measured ≤ 0.06 %), P2 alone is worse."""
    exact = HollowSphere(a=1.0, b=2.0, E=10.0, nu=nu, p_i=1.0)
    errs = {}
    for kind in ("P2", "P2-P1"):
        fp = quiet_forward(hollow_scene(hollow_msh, nu, kind), hollow_md)
        u, _ = fp.solve_prescribed({"inner_wall": lambda x: exact.displacement(x[:3].T).T})
        errs[kind] = radial_error(fp, u, exact, "outer_wall")
        fp.destroy()
    assert abs(errs["P2-P1"]) < 2e-3, errs
    assert abs(errs["P2"]) > abs(errs["P2-P1"]), errs


def test_p1_warns_above_the_locking_threshold(hollow_msh, hollow_md):
    with pytest.warns(LockingWarning, match=r"'wall'.*P2-P1"):
        ForwardProblem(hollow_scene(hollow_msh, 0.49), hollow_md).destroy()
    with warnings.catch_warnings():
        warnings.simplefilter("error", LockingWarning)
        ForwardProblem(hollow_scene(hollow_msh, LOCKING_NU), hollow_md).destroy()
        ForwardProblem(hollow_scene(hollow_msh, 0.49, "P2-P1"), hollow_md).destroy()


def test_mixed_refuses_what_it_cannot_do(hollow_msh, hollow_md):
    scene = hollow_scene(hollow_msh, 0.3, "P2-P1")
    with pytest.raises(SceneError, match="saddle point"):
        ForwardProblem(scene, hollow_md, solver="cg-gamg")
    with pytest.raises(SceneError, match="isotropic linear law only"):
        ForwardProblem(scene, hollow_md, law=lambda eps, p: isotropic_stress(eps, p))
    with pytest.raises(SceneError, match="nu > 0"):
        ForwardProblem(hollow_scene(hollow_msh, 0.0, "P2-P1"), hollow_md)


def test_scene_discretization_in_toml(tmp_path):
    scene = meshmod.hollow_sphere_scene(nu=0.49).replace(discretization="P2-P1")
    text = scene.to_toml()
    assert 'discretization = "P2-P1"' in text
    assert Scene.from_dict(scene.to_dict()).discretization == "P2-P1"
    assert "discretization" not in meshmod.hollow_sphere_scene().to_dict()
    with pytest.raises(SceneError, match=r"discretization = 'Q2'.*'P1', 'P2', 'P2-P1'"):
        Scene.from_dict({**scene.to_dict(), "discretization": "Q2"})


# --- solvers ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["P1", "P2-P1"])
def test_cholesky_matches_lu(hollow_msh, hollow_md, kind):
    scene = hollow_scene(hollow_msh, 0.45, kind)
    a = ForwardProblem(scene, hollow_md, options_prefix="t_lu_")
    b = ForwardProblem(scene, hollow_md, solver="mumps-cholesky", options_prefix="t_ldlt_")
    f = a.pressure_forces(1.0)
    ua, ub = a.solve_forces(f), b.solve_forces(f)
    assert (ua - ub).norm() < 1e-10 * ua.norm()
    assert "LDL" in b.treatment
    for fp in (a, b):
        fp.destroy()


def test_every_solve_uses_the_chosen_solver(box_scene, box_mesh):
    """CG + GAMG in the forward, Dirichlet-to-Neumann and prescribed-displacement solves
    gives MUMPS's answers (P2, a fixed face)."""
    scene = box_scene.replace(discretization="P2")
    a = ForwardProblem(scene, box_mesh, options_prefix="t_mumps_")
    b = ForwardProblem(scene, box_mesh, solver="cg-gamg", options_prefix="t_gamg_")
    f = a.pressure_forces(2.0)
    assert (a.solve_forces(f) - b.solve_forces(f)).norm() < 1e-8 * a.solve_forces(f).norm()
    w = 0.01 * np.random.default_rng(1).standard_normal(a.n_force_controls)
    fa, fb = a.dirichlet_to_neumann().apply(w), b.dirichlet_to_neumann().apply(w)
    assert np.linalg.norm(fa - fb) < 1e-7 * np.linalg.norm(fa)
    ua, ra = a.solve_prescribed({"top_face": inward_radial(0.1, (2.0, 2.0, -10.0))})
    ub, rb = b.solve_prescribed({"top_face": inward_radial(0.1, (2.0, 2.0, -10.0))})
    assert (ua - ub).norm() < 1e-8 * ua.norm()
    assert np.linalg.norm(ra - rb) < 1e-7 * np.linalg.norm(ra)
    for fp in (a, b):
        fp.destroy()


def test_a_solve_above_the_residual_tolerance_is_an_error(hollow_msh, hollow_md):
    fp = ForwardProblem(hollow_scene(hollow_msh, 0.3), hollow_md, residual_tol=1e-300)
    with pytest.raises(SolverError, match=r"scene 'hollow_sphere'.*backward error"):
        fp.solve_forces(fp.pressure_forces(1.0))
    fp.destroy()


def test_stiffness_contrast_1e4(box_scene, box_mesh):
    """A layer 1e4 times stiffer than the other: the solve passes its residual check with a
    residual far below the tolerance."""
    scene = box_scene.with_E({"top": 1e5})
    fp = ForwardProblem(scene, box_mesh)
    u = fp.solve_forces(fp.pressure_forces(1.0))
    assert fp.check_residual(fp.K, u, fp.force_vector(fp.pressure_forces(1.0)), "test") < 1e-10
    fp.destroy()


# --- laws and parameters as controls ---------------------------------------------------------------

@pytest.fixture(scope="module")
def spheres_msh(sphere_msh):
    return sphere_msh(H_SPHERES)


@pytest.fixture(scope="module")
def spheres_md(sphere_mesh):
    return sphere_mesh(H_SPHERES)


@pytest.fixture(scope="module")
def spheres_targets(spheres_msh):
    """Targets of the two-sphere scene (P1 forward at E_inner = 150), the same on all ranks."""
    scene = meshmod.two_spheres_scene(mesh_size=H_SPHERES, msh_file=str(spheres_msh))
    md = meshmod.load(spheres_msh, MPI.COMM_SELF)
    return synthetic_targets(scene, md, E_true={"inner": 150.0}, inward=0.6)


def spheres_scene(spheres_msh, kind="P1", nu_inner=0.40):
    return meshmod.two_spheres_scene(E_inner=130.0, nu_inner=nu_inner, mesh_size=H_SPHERES,
                                     msh_file=str(spheres_msh)).replace(discretization=kind)


def start(rf, fp):
    """E off the truth, forces 0.8 × a pressure, a small translation."""
    return rf.join([130.0], 0.8 * fp.pressure_forces(2.0), c=[0.01, -0.02, 0.005])


def random_direction(rf, x, seed):
    rng = np.random.default_rng(seed)
    d = np.zeros(rf.size)
    d[rf.E_slice] = 130.0 * rng.standard_normal(rf.n_E)
    d[rf.F_slice] = np.abs(x[rf.F_slice]).max() * rng.standard_normal(rf.n_F)
    d[rf.c_slice] = 0.1 * rng.standard_normal(rf.n_c)
    return d


@pytest.mark.parametrize("kind", ["P2", "P2-P1"])
def test_taylor_higher_order(spheres_msh, spheres_md, spheres_targets, kind):
    """∇Φ in E, forces and rigid controls through the load map B and the vertex map S."""
    fp = ForwardProblem(spheres_scene(spheres_msh, kind), spheres_md)
    rf = ReducedFunctional(fp, spheres_targets)
    x = start(rf, fp)
    check_rates(*taylor(rf, x, random_direction(rf, x, seed=3), 1e-4))
    fp.destroy()


def fibre_law(eps, p):
    """Transversely isotropic: the isotropic law plus a fibre stiffness k_f along e_z (an
    E-independent term: the law is affine in E)."""
    a = ufl.as_vector([0.0, 0.0, 1.0])
    A = ufl.outer(a, a)
    return isotropic_stress(eps, p) + p["k_f"] * ufl.inner(A, eps) * A


def scaled_law(eps, p):
    """Nonlinear in E: σ = (E/10)^1.5 · 10 σ_iso(E = 1)."""
    return 10.0 * (p["E"] / 10.0) ** 1.5 * isotropic_stress(eps, {"E": 1.0, "nu": p["nu"]})


@pytest.mark.parametrize("law, linear, affine", [(isotropic_stress, True, False),
                                                 (fibre_law, True, True),
                                                 (scaled_law, False, False)],
                         ids=["isotropic", "fibre", "E^1.5"])
def test_law_linearity_is_detected_and_gradients_hold(spheres_msh, spheres_md, spheres_targets,
                                                      law, linear, affine):
    params = {"k_f": {"inner": 40.0, "outer": 5.0}} if law is fibre_law else None
    fp = ForwardProblem(spheres_scene(spheres_msh), spheres_md, law=law, parameters=params)
    assert fp.linear_in_E is linear and (fp.K_0 is not None) is affine
    if linear:  # K = K_0 + Σ E_j K_j equals the form assembled at this E
        A = dolfinx.fem.petsc.create_matrix(fp._a)
        compat.assemble_matrix_into(A, fp._a, fp.bcs, 1.0)
        A.axpy(-1.0, fp.K)
        assert A.norm() < 1e-12 * fp.K.norm()
        A.destroy()
    rf = ReducedFunctional(fp, spheres_targets)
    x = start(rf, fp)
    check_rates(*taylor(rf, x, random_direction(rf, x, seed=5), 1e-4))
    fp.destroy()


@pytest.mark.parametrize("name, values, step", [
    ("nu", {"inner": 0.40, "outer": 0.35}, {"inner": 0.02, "outer": -0.01}),
    ("k_f", {"inner": 40.0, "outer": 5.0}, {"inner": 2.0, "outer": 1.0}),
], ids=["nu", "fibre"])
def test_taylor_other_parameters(spheres_msh, spheres_md, spheres_targets, name, values, step):
    """∂Φ/∂ν_j and ∂Φ/∂k_f,j (a user parameter) from one DG0 sensitivity assembly: Taylor
    rates ≥ 1.9 along a direction in the per-subdomain values."""
    fp = ForwardProblem(spheres_scene(spheres_msh), spheres_md, law=fibre_law,
                        parameters={"k_f": {"inner": 40.0, "outer": 5.0}})
    fp.set_parameter(name, values)
    rf = ReducedFunctional(fp, spheres_targets)
    x = start(rf, fp)
    theta0 = fp.parameter(name)
    np.testing.assert_allclose(theta0, [values["inner"], values["outer"]])
    g = rf.parameter_gradient(x, name)
    phi0 = rf(x)
    d = np.array([step["inner"], step["outer"]])
    eps = 2.0 ** -np.arange(5)
    r0, r1 = [], []
    for e in eps:
        fp.set_parameter(name, theta0 + e * d)
        phi = rf(x)
        r0.append(abs(phi - phi0))
        r1.append(abs(phi - phi0 - e * float(g @ d)))
    fp.set_parameter(name, theta0)
    assert rf(x) == pytest.approx(phi0, rel=1e-12)  # the cache follows the parameter
    check_rates(np.array(r0), np.array(r1))
    fp.destroy()


# --- estimation with the locking-free element, and the discretization check --------------------

@pytest.mark.serial
def test_composite_sphere_nu049_estimate_and_discretization_check(session_dir):
    """E of a nearly incompressible core (ν = 0.49, true E 150) from the exact deformed
    spheres (no inverse crime), curved mesh of size 0.6: P2-P1 recovers it within 1 %
    (measured −0.55 %), P1 is biased by more than 2 % (+3.3 %), and the discretization check
    of the P1 estimate (a re-estimate on P2-P1) predicts P1's error within 30 % (+3.8 %)."""
    path = meshmod.cached_msh("two_spheres", directory=session_dir, mesh_size=0.6,
                              geometry_order=2)
    md = meshmod.load(path, COMM)
    scene = meshmod.two_spheres_scene(E_inner=195.0, nu_inner=0.49, mesh_size=0.6,
                                      msh_file=str(path))
    targets = analytic_targets(scene, E_true={"inner": 150.0}, inward=0.75, radii=(3.0, 3.75))
    fp = quiet_forward(scene, md, reuse="krylov")
    rf = ReducedFunctional(fp, targets)
    res = estimate(rf, EstimateOptions())
    err_p1 = res.E["inner"] / 150.0 - 1
    assert res.reason == "converged" and err_p1 > 0.02, res.E
    assert higher_element(rf) == "P2-P1"
    check = discretization_check(rf, res.x)
    assert check["element"] == "P2-P1" and check["reason"] == "converged", check
    err_mixed = check["E"]["inner"] / 150.0 - 1
    assert abs(err_mixed) < 0.01, check
    predicted = 1.0 / (1.0 + check["relative_change"]["inner"]) - 1.0  # E_P1 / E_hi − 1
    assert abs(predicted - err_p1) < 0.3 * err_p1, (predicted, err_p1)
    assert discretization_warnings(check) == []  # a 3.7 % change is below the 5 % warning
    big = {**check, "relative_change": {"inner": -0.08}}
    assert "changes by -8 % on P2-P1" in discretization_warnings(big)[0]
    fp.destroy()


def test_cook_membrane_p2_reaches_the_reference_with_fewer_dofs():
    """Cook's membrane (thin slab ≈ plane stress, E = 1, ν = 1/3, total shear load 1): P2 at
    mesh size 4 (4.7k dofs) is within 0.5 % of the published u_y(48, 52) = 23.97 (measured
    −0.38 %), closer than P1 at mesh size 1 with 2.5× the dofs (−0.59 %)."""
    from test_benchmark_scenes import _face_value

    from femreg_fenicsx.analytic import COOK_MEMBRANE_REFERENCE

    ref = COOK_MEMBRANE_REFERENCE["plane_stress"]
    tips, dofs = {}, {}
    for kind, h in (("P1", 1.0), ("P2", 4.0)):
        scene = meshmod.cook_membrane_scene(E=ref["E"], nu=ref["nu"], thickness=1.0,
                                            mesh_size=h).replace(discretization=kind)
        fp = ForwardProblem(scene, meshmod.for_scene(scene, COMM))
        loaded = fp.surfaces["loaded"]
        tris, X = fp.surface_triangles("loaded"), loaded.coords
        area = 0.5 * np.linalg.norm(np.cross(X[tris[:, 1]] - X[tris[:, 0]],
                                             X[tris[:, 2]] - X[tris[:, 0]]), axis=1)
        share = np.zeros(loaded.size)
        np.add.at(share, tris.ravel(), np.repeat(area / 3.0, 3))
        f = np.zeros((loaded.size, 3))
        f[:, 1] = ref["total_load"] / 16.0 * share  # P1-consistent uniform shear traction
        u = fp.solve_forces(f.ravel())
        uy = fp.surface_displacement(u, "loaded")[:, 1]
        tips[kind] = np.mean([_face_value(X, tris, uy, (48.0, 52.0, z)) for z in (0, 0.5, 1)])
        dofs[kind] = fp.dofs
        fp.destroy()
    err = {k: t / ref["u_y"] - 1 for k, t in tips.items()}
    assert abs(err["P2"]) < 5e-3 and abs(err["P2"]) < abs(err["P1"]), err
    assert dofs["P2"] < dofs["P1"] / 2, dofs


def test_thin_wall_two_elements_through():
    """A thin hollow sphere (a = 0.9, b = 1, mesh size 0.05: two elements through the wall,
    43k dofs) under internal pressure: the solve passes its residual check far below the
    tolerance and P1 is within 1 % of Lamé on the outer wall (measured −0.47 %)."""
    scene = meshmod.hollow_sphere_scene(inner_radius=0.9, outer_radius=1.0, mesh_size=0.05,
                                        nu=0.3)
    fp = ForwardProblem(scene, meshmod.for_scene(scene, COMM))
    f = fp.pressure_forces(1.0)
    u = fp.solve_forces(f)
    exact = HollowSphere(a=0.9, b=1.0, E=10.0, nu=0.3, p_i=1.0)
    assert abs(radial_error(fp, u, exact, "outer_wall")) < 0.01
    b = fp.force_vector(f)
    assert fp.check_residual(fp.K, u, b, "test", singular=True) < 1e-10
    fp.destroy()
