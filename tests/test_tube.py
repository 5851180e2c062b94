"""The curved tube (issue 11: smooth loads on a long curved organ, not a sphere).

Checks the ``curved_tube`` builder against the exact geometry of a bent capsule (every
boundary vertex at its tube radius from its centre-line arc; volumes and areas by Pappus),
the scene's roles, the tube loads (self-equilibrated, the shapes their docstring gives), and
what an estimate on the tube reports: under a bending load the surfaces do not determine the
core's E, and the result says so. The meshes are built directly, so the file also runs under
``mpirun -n 2``.
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import math

from mpi4py import MPI

import numpy as np
import pytest

from femreg_fenicsx import ForwardProblem, SceneError
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.exceptions import FemregError
from femreg_fenicsx.experiments import synthetic_targets, tube_forces
from femreg_fenicsx.optimizer import BASIS_CHECK_STDS, EstimateOptions, estimate
from femreg_fenicsx.reduced import ReducedFunctional
from test_benchmark_scenes import all_tags, facet_area, mesh_volume, tagged_facets

R, B, A = 5.0, 1.25, 0.75              # bend radius, tube radius, core radius (defaults)
THETA, THETA_CORE = math.radians(120.0), math.radians(90.0)
H = 0.6


def capsule_volume(r: float, theta: float) -> float:
    return math.pi * r**2 * R * theta + 4.0 / 3.0 * math.pi * r**3


def capsule_area(r: float, theta: float) -> float:
    return 2.0 * math.pi * r * R * theta + 4.0 * math.pi * r**2


def distance_to_arc(X: np.ndarray, theta: float) -> np.ndarray:
    """Distance of points to the centre-line arc (radius R about z, polar angles ±θ/2)."""
    phi = np.clip(np.arctan2(X[:, 1], X[:, 0]), -0.5 * theta, 0.5 * theta)
    C = R * np.c_[np.cos(phi), np.sin(phi), np.zeros_like(phi)]
    return np.linalg.norm(X - C, axis=1)


@pytest.fixture(scope="module")
def tube_md():
    return meshmod.for_scene(meshmod.curved_tube_scene(mesh_size=H), MPI.COMM_WORLD)


def test_curved_tube_mesh_matches_the_bent_capsules(tube_md):
    comm = tube_md.comm
    assert all_tags(tube_md.cell_tags.values, comm) == {1, 2}
    assert all_tags(tube_md.facet_tags.values, comm) == {3, 4}
    for tag, r, theta in ((3, A, THETA_CORE), (4, B, THETA)):
        X = tagged_facets(tube_md, tag).reshape(-1, 3)
        assert np.allclose(distance_to_arc(X, theta), r, rtol=0, atol=1e-6 * r)
        # inscribed facets: less area than the capsule (Pappus + two half spheres; measured
        # −3.3 % on the core, h / r = 0.8, and −1.3 % outside)
        area = facet_area(tube_md, tag)
        assert 0.95 < area / capsule_area(r, theta) < 1.0, (tag, area)
    vol = mesh_volume(tube_md)
    assert 0.95 < vol / capsule_volume(B, THETA) < 1.0  # measured −3.1 % at h 0.6


def test_curved_tube_scene_roles():
    scene = meshmod.curved_tube_scene()
    assert scene.reference.name == "sheath"
    assert [s.name for s in scene.free_subdomains] == ["core"]
    assert scene.is_floating
    assert [b.name for b in scene.boundaries_with("force")] == ["outer_surface"]
    assert {b.name for b in scene.moving_boundaries} == {"core_surface", "outer_surface"}


@pytest.mark.parametrize("params, match", [
    ({"core_radius": 1.5}, r"core_radius < outer_radius < bend_radius"),
    ({"outer_radius": 6.0}, r"core_radius < outer_radius < bend_radius"),
    ({"core_angle_deg": 150.0}, r"core_angle_deg <= angle_deg"),
    ({"angle_deg": 340.0}, r"angle_deg = 340.0 brings the tube's ends"),
    ({"mesh_size": -0.1}, r"mesh_size = -0\.1 must be a finite number > 0"),
])
def test_curved_tube_refuses_bad_geometry(params, match):
    with pytest.raises(SceneError, match=match):
        meshmod.build("curved_tube", MPI.COMM_WORLD, **params)


def test_tube_forces_are_equilibrated_and_shaped(tube_md):
    """Both loads have no net force or moment. The bending traction pushes the middle of the
    tube away from the bend's centre and its ends towards it; the pinch presses the top
    down and the bottom up around the middle, and is symmetric about z = 0 within the
    mesh's asymmetry."""
    fp = ForwardProblem(meshmod.curved_tube_scene(mesh_size=H), tube_md)
    X = fp.forces.coords
    phi = np.arctan2(X[:, 1], X[:, 0])
    e_r = np.c_[np.cos(phi), np.sin(phi), np.zeros_like(phi)]
    for load in ((1.0, 0.0), (0.0, 1.0)):
        f = tube_forces(fp, *load).reshape(-1, 3)
        scale = np.abs(f).sum()
        assert np.abs(f.sum(axis=0)).max() < 1e-12 * scale
        assert np.abs(np.cross(X - X.mean(axis=0), f).sum(axis=0)).max() < 1e-12 * scale * R
    bend = np.einsum("ij,ij->i", tube_forces(fp, 1.0, 0.0).reshape(-1, 3), e_r)
    mid, ends = np.abs(phi) < 0.15 * THETA, np.abs(phi) > 0.5 * THETA
    assert np.all(bend[mid] > 0) and np.all(bend[ends] < 0)
    pinch = tube_forces(fp, 0.0, 1.0).reshape(-1, 3)
    top, bottom = mid & (X[:, 2] > 0.8 * B), mid & (X[:, 2] < -0.8 * B)
    assert top.sum() > 3 and bottom.sum() > 3
    assert np.all(pinch[top, 2] < 0) and np.all(pinch[bottom, 2] > 0)
    fp.destroy()


def test_tube_forces_refuse_a_scene_that_is_not_a_bent_tube():
    scene = meshmod.two_spheres_scene(mesh_size=1.2)
    fp = ForwardProblem(scene, meshmod.for_scene(scene, MPI.COMM_WORLD))
    with pytest.raises(FemregError, match=r"tube_forces: .*expected a tube bent about the z axis"):
        tube_forces(fp)
    fp.destroy()


# --- what an estimate on the tube reports -------------------------------------------------------

def _tube_rf(tube_md, tube: tuple[float, float], initial_E: float) -> ReducedFunctional:
    """Exact same-mesh targets of core E 100 under tube_forces(*tube) (largest outer
    displacement about 0.25, a fifth of the tube radius), and the problem from initial_E."""
    scene = meshmod.curved_tube_scene(mesh_size=H)
    targets = synthetic_targets(scene, tube_md, E_true={"core": 100.0}, tube=tube)
    return ReducedFunctional(ForwardProblem(scene.with_E({"core": initial_E}), tube_md,
                                            reuse="krylov"), targets)


def test_bending_does_not_determine_the_core(tube_md):
    """Bent as a beam, a tube's cross-sections stay plane whatever the core's share of the
    bending stiffness, and unknown forces can scale the bend: the surfaces do not determine
    the core's E (benchmarks/RESULTS.md "Curved tube": std of ln E 2.0–2.6 at the truth for
    residuals of 1 % of the tube radius, every basis). The result says so — not trusted,
    "practically unidentifiable" — instead of reporting the E it stopped at."""
    rf = _tube_rf(tube_md, (0.015, 0.0), 200.0)
    res = estimate(rf, EstimateOptions(force_basis="polynomial", force_degree=4,
                                       max_iterations=40, noise=0.01 * B))
    assert any("practically unidentifiable" in w for w in res.warnings), res.warnings
    assert res.lnE_std["core"] > 0.5
    rf.fp.destroy()


def test_pinch_determines_the_core_with_a_surface_basis(tube_md):
    """Pinched around its middle (the cross-section squeezed), the tube's core E is
    determined, and the Laplace–Beltrami basis of the outer surface recovers it to its
    own miss of the load (it leaves 3–4 % of the force-node displacement out: measured
    −2.2 % in 333 iterations at h 0.6 on 0.5.2) — converged and trusted, but only past the
    default cap of 300 iterations, which on this flat valley ends untrusted."""
    rf = _tube_rf(tube_md, (0.0, 1.5), 200.0)
    res = estimate(rf, EstimateOptions(force_basis="laplace-beltrami", force_modes=25,
                                       max_iterations=1500))
    assert res.reason == "converged" and not res.warnings, (res.reason, res.warnings)
    assert abs(res.E["core"] / 100.0 - 1.0) < 0.04, res.E
    rf.fp.destroy()


def test_bent_tube_fails_its_basis_check(tube_md):
    """Bent as a beam, the tube's surfaces do not determine the core's E: exact targets
    from E 200, polynomial degree 4, end at 101.9 (std 5 %); degree 6 from there moves it
    to 61.4, 9.4 standard deviations (h 0.6, 0.5.2), and the result says so."""
    rf = _tube_rf(tube_md, (0.015, 0.0), 200.0)
    res = estimate(rf, EstimateOptions(force_basis="polynomial", max_iterations=1500,
                                       basis_check=True))
    rf.fp.destroy()
    bc = res.basis_check
    assert bc["in_std"]["core"] > BASIS_CHECK_STDS, bc
    assert any("richer force basis polynomial d=6" in w for w in res.warnings), res.warnings
    assert not res.trusted
