"""The reduced functional Φ(x) and its one-adjoint gradient: Taylor tests, solver reuse,
counters, floating-scene structure, fixed vertices, serial vs parallel.

Taylor test: with the exact gradient, r(ε) = |Φ(x + εδ) − Φ(x) − ε ∇Φ·δ| = O(ε²), so
halving ε divides r by 4 (rate log2 r(ε)/r(ε/2) = 2); without the gradient term the rate is 1.
Φ is only piecewise smooth, hence the small starting steps. Exact mode: where the closest
target feature switches, the Hessian jumps (Φ stays C¹ as long as the points are off the
target's medial axis, e.g. outside a convex target). Map mode: ∇d̃ jumps across grid-cell
faces, so Φ has kinks there. All tests are collective (same order on every rank).
The targets are made once, on rank 0 from a COMM_SELF copy of the same .msh, and broadcast:
every rank holds identical arrays, and the other ranks do not repeat the work.
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

from mpi4py import MPI

import dataclasses

import numpy as np
import pytest
from conftest import check_rates, rel_diff, taylor

from femreg_fenicsx import ForwardProblem
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.experiments import inward_radial, synthetic_targets
from femreg_fenicsx.misfit import DistanceMap, residuals, sphere_target
from femreg_fenicsx.reduced import ReducedFunctional

COMM = MPI.COMM_WORLD
H = 0.7  # two-sphere mesh size of this module (~2.8k dofs)
E_TRUE, E0 = 150.0, 140.0
MAP_SPACING = 0.35


# --- fixtures ----------------------------------------------------------------------------------

def on_rank0(fn):
    """fn() on rank 0 only, its result broadcast; an error is re-raised on every rank
    (so a failure on rank 0 cannot leave the others waiting). Collective."""
    out, err = None, None
    if COMM.rank == 0:
        try:
            out = fn()
        except Exception as e:  # re-raised below on all ranks
            err = f"{type(e).__name__}: {e}"
    out, err = COMM.bcast((out, err), root=0)
    if err is not None:
        raise RuntimeError(f"on rank 0: {err}")
    return out


def sphere_scene(msh, E_inner=E0):
    return meshmod.two_spheres_scene(E_inner=E_inner, mesh_size=H, msh_file=str(msh))


@pytest.fixture(scope="module")
def msh(sphere_msh):
    return sphere_msh(H)


@pytest.fixture(scope="module")
def self_md(msh):
    """The same .msh on COMM_SELF, rank 0 only (None elsewhere)."""
    return meshmod.load(msh, MPI.COMM_SELF) if COMM.rank == 0 else None


@pytest.fixture(scope="module")
def truth(msh, self_md):
    """(targets, true nodal forces, distance maps): the paper's set-up with E_inner = 150,
    an inward radial displacement of 0.75 on the outer surface; made on rank 0 (COMM_SELF)
    and broadcast, so every rank holds identical arrays."""
    def make():
        scene = sphere_scene(msh, E_TRUE)
        targets = synthetic_targets(scene, self_md, E_true={"inner": E_TRUE}, inward=0.75)
        fp = ForwardProblem(scene, self_md, options_prefix="test_truth_")
        u, reactions = fp.solve_prescribed({"outer_surface": inward_radial(0.75)})
        u.destroy()
        fp.destroy()
        maps = {k: DistanceMap.from_surface(t, MAP_SPACING, padding=0.8)
                for k, t in targets.items()}
        return targets, reactions, maps

    return on_rank0(make)


@pytest.fixture(scope="module")
def sphere_fp(msh, sphere_mesh):
    fp = ForwardProblem(sphere_scene(msh), sphere_mesh(H))
    yield fp
    fp.destroy()


@pytest.fixture(scope="module")
def sphere_rf(sphere_fp, truth):
    return ReducedFunctional(sphere_fp, truth[0], rigid_controls="translations")


@pytest.fixture(scope="module")
def x0(sphere_rf, truth):
    """E 7 % below the truth, 0.8 × the true forces, a small rigid translation."""
    return sphere_rf.join([E0], 0.8 * truth[1], c=[0.01, -0.02, 0.005])


def direction(rf, x, parts, seed=0):
    """Random δ in the named blocks, each scaled like its block of x (same on all ranks)."""
    rng = np.random.default_rng(seed)
    d = np.zeros(rf.size)
    scale = {"E": np.abs(x[rf.E_slice]).max() if rf.n_E else 0.0,
             "F": np.abs(x[rf.F_slice]).max(), "c": 0.1}
    for p in parts:
        sl = {"E": rf.E_slice, "F": rf.F_slice, "c": rf.c_slice}[p]
        d[sl] = scale[p] * rng.standard_normal(sl.stop - sl.start)
    return d


def assert_taylor(rf, x, dx, eps0, n=5):
    r0, r1 = taylor(rf, x, dx, eps0, n)
    check_rates(r0, r1)
    return r1


# --- Taylor tests, exact mode ------------------------------------------------------------------

@pytest.mark.parametrize("parts, eps0", [("E", 2e-3), ("F", 1e-4), ("c", 1e-4), ("EFc", 1e-4)],
                         ids=["E", "F", "c", "all"])
def test_taylor_two_spheres(sphere_rf, x0, parts, eps0):
    assert (sphere_rf.n_E, sphere_rf.n_c) == (1, 3)
    assert_taylor(sphere_rf, x0, direction(sphere_rf, x0, parts, seed=len(parts)), eps0)


def test_taylor_rotations(sphere_fp, sphere_rf, truth, x0):
    """rigid_controls="all": the rotation coefficients (c = L θ) too."""
    rf = ReducedFunctional(sphere_fp, truth[0], rigid_controls="all")
    assert rf.n_c == 6 and rf.layout()["c"]["modes"][3:] == ["L*rx", "L*ry", "L*rz"]
    x = rf.join(x0[sphere_rf.E_slice], x0[sphere_rf.F_slice],
                c=[0.01, -0.02, 0.005, 0.02, 0.0, -0.01])
    dx = np.zeros(rf.size)
    dx[rf.c_slice] = 0.1 * np.random.default_rng(9).standard_normal(6)
    dx[rf.c_slice.start:rf.c_slice.start + 3] = 0.0  # rotations only
    assert_taylor(rf, x, dx, 1e-4)


@pytest.fixture(scope="module")
def box_targets():
    """Closed targets for the layered box's open moving surfaces (its own deformed surfaces
    are open, which TargetSurface rejects): large spheres just above the top face and just
    below the interface. The surface points lie *outside* these convex targets, where
    ½ dist² is C¹ with a Lipschitz gradient; inside a polyhedron it has kinks on the
    bisector planes of adjacent faces (the closest point jumps), which spoil Taylor rates."""
    R = 6.0
    return {"top_face": sphere_target("top_face", R, (2.0, 2.0, 2.1 + R), subdivisions=4),
            "interface": sphere_target("interface", R, (2.0, 2.0, 0.95 - R), subdivisions=4)}


@pytest.fixture(scope="module")
def box_fp(box_scene, box_mesh):
    fp = ForwardProblem(box_scene, box_mesh)
    yield fp
    fp.destroy()


@pytest.mark.parametrize("parts, eps0", [("E", 2e-3), ("F", 1e-4), ("EF", 1e-4)],
                         ids=["E", "F", "both"])
def test_taylor_layered_box(box_fp, box_targets, parts, eps0):
    rf = ReducedFunctional(box_fp, box_targets)
    assert (rf.n_E, rf.n_c, rf.E_names) == (1, 0, ["top"])
    x = rf.join([55.0], 0.8 * box_fp.pressure_forces(5.0))
    assert_taylor(rf, x, direction(rf, x, parts, seed=10 + len(parts)), eps0)


# --- Taylor tests, map mode --------------------------------------------------------------------

@pytest.fixture(scope="module")
def map_rf(sphere_fp, truth):
    return ReducedFunctional(sphere_fp, truth[2])


def grid_cells(rf, x):
    """Grid cell of every (local) moving-surface point at x, all surfaces concatenated."""
    ev = rf.evaluate(x)
    u = ev.u.getArray(readonly=True).reshape(-1, 3)
    out = []
    for name, nodes in rf.fp.surfaces.items():
        dmap = rf.targets[name]
        P = nodes.local_coords() + u[nodes.blocks]
        out.append(np.floor((P - dmap.origin) / dmap.spacing).astype(np.int64))
    return np.concatenate(out)


def cell_changes(rf, x, xs):
    """Number of surface points (global) whose grid cell at any of xs differs from x's."""
    c0 = grid_cells(rf, x)
    changed = np.zeros(len(c0), dtype=bool)
    for y in xs:
        changed |= np.any(grid_cells(rf, y) != c0, axis=1)
    return COMM.allreduce(int(changed.sum()), op=MPI.SUM)


@pytest.mark.parametrize("parts, candidates", [
    ("E", (2e-3, 1e-3, 5e-4, 2.5e-4)),
    ("F", (1e-4, 3e-5, 1e-5, 3e-6)),
    ("c", (1e-4, 3e-5, 1e-5, 3e-6)),
    ("EFc", (1e-4, 3e-5, 1e-5, 3e-6)),
], ids=["E", "F", "c", "all"])
def test_taylor_map_mode(map_rf, x0, parts, candidates):
    """Map mode: Φ is smooth (polynomial in the points) only while each point stays in one
    grid cell; where a point crosses a cell face ∇d̃ jumps and Φ has a kink, which spoils
    the rates at any ε. The first step is the largest candidate for which no surface point
    changes cell at any of the five steps (for F and c the points move on straight lines,
    so then none does for any smaller ε either); the remainder is then cleanly O(ε²)."""
    dx = direction(map_rf, x0, parts, seed=20 + len(parts))
    map_rf.gradient(x0)
    c0 = grid_cells(map_rf, x0)
    for eps0 in candidates:
        changed = np.zeros(len(c0), dtype=bool)

        def probe(y, changed=changed):
            changed[:] |= np.any(grid_cells(map_rf, y) != c0, axis=1)

        r0, r1 = taylor(map_rf, x0, dx, eps0, probe=probe)
        if COMM.allreduce(int(changed.sum()), op=MPI.SUM) == 0:
            break
    else:
        pytest.fail(f"every step in {candidates} moves a surface point into another cell")
    check_rates(r0, r1)
    assert r1[-1] > 1e-11 * map_rf(x0)  # the rates are not measured in rounding noise


def test_map_mode_E_central_difference(map_rf, x0):
    """Map mode, δ in E, by a central difference at a crossing-free ε (error O(ε²) plus
    rounding/ε, ~2e-8 at ε = 1e-4): checks ∂Φ/∂E itself, which the Taylor test only
    checks along δ to the few percent its rates resolve."""
    dx = direction(map_rf, x0, "E", seed=3)
    eps = next((e for e in (1e-4, 3e-5, 1e-5)
                if cell_changes(map_rf, x0, [x0 + e * dx, x0 - e * dx]) == 0), None)
    assert eps is not None, "every step moves a surface point into another grid cell"
    g = map_rf.gradient(x0)
    cd = (map_rf(x0 + eps * dx) - map_rf(x0 - eps * dx)) / (2 * eps)
    assert abs(cd - g @ dx) <= 1e-6 * abs(g @ dx)
    assert abs(g[0]) > 0


def test_map_and_exact_modes_see_the_same_targets(map_rf, sphere_rf, x0):
    """A sanity check, not an accuracy test: at spacing 0.35 the trilinear map's error in d
    (~h²/8 Σ|∂²d| from the curvature, plus ~h/4 × the 0.2 rad kinks of the coarse target
    polyhedron: 0.02–0.04) is a large fraction of the distances (~0.15), so Φ differs by
    ~25 %; the gradients still point the same way."""
    phi_m, g_m = map_rf.value_and_gradient(x0)
    phi_e, g_e = sphere_rf.value_and_gradient(x0)
    assert abs(phi_m - phi_e) < 0.4 * phi_e
    cos = float(g_m @ g_e / (np.linalg.norm(g_m) * np.linalg.norm(g_e)))
    assert cos > 0.9, cos


# --- solver reuse and counters -----------------------------------------------------------------

def test_krylov_gradient_equals_refactor(msh, sphere_mesh, sphere_rf, truth, x0):
    """reuse="krylov": after an E change, CG preconditioned by the kept factorization gives
    the refactorization's Φ and gradient to ~1e-9, without refactorizing."""
    fp = ForwardProblem(sphere_scene(msh), sphere_mesh(H), reuse="krylov",
                        options_prefix="test_krylov_")
    try:
        rf = ReducedFunctional(fp, truth[0])
        rf.gradient(x0)
        assert fp.stats.factorizations == 1
        before = dict(fp.stats.as_dict())
        x1 = x0.copy()
        x1[rf.E_slice] *= 1.03
        phi_k, g_k = rf.value_and_gradient(x1)
        assert fp.stats.factorizations == before["factorizations"]
        assert fp.stats.krylov_solves == before["krylov_solves"] + 2  # forward and adjoint
        assert fp.stats.krylov_fallbacks == 0
        phi_r, g_r = sphere_rf.value_and_gradient(x1)
        assert abs(phi_k - phi_r) <= 1e-10 * phi_r
        assert rel_diff(g_k, g_r) <= 1e-9
        assert rel_diff(g_k[rf.E_slice], g_r[rf.E_slice]) <= 1e-9
    finally:
        fp.destroy()


def test_krylov_refactorization_budget(msh, sphere_mesh, sphere_rf, truth, x0):
    """reuse="krylov" with a budget: once the CG solves on one factorization have taken more
    iterations than ``krylov_refactor_budget`` in all, the next new E refactorizes first
    (and the rent starts again); without one (None) every E change stays on CG. Φ and ∇Φ
    are the refactorization's to solver tolerance either way."""
    counts = {}
    for budget in (None, 6):
        fp = ForwardProblem(sphere_scene(msh), sphere_mesh(H), reuse="krylov",
                            krylov_refactor_budget=budget, options_prefix="test_budget_")
        try:
            rf = ReducedFunctional(fp, truth[0])
            rf.gradient(x0)
            facts, its = [], []
            for k in range(1, 6):
                x1 = x0.copy()
                x1[rf.E_slice] *= 1.0 + 0.02 * k
                phi_k, g_k = rf.value_and_gradient(x1)
                facts.append(fp.stats.factorizations)
                its.append(fp.stats.krylov_iterations)
                phi_r, g_r = sphere_rf.value_and_gradient(x1)
                assert abs(phi_k - phi_r) <= 1e-10 * phi_r
                assert rel_diff(g_k, g_r) <= 1e-9
            assert fp.stats.krylov_fallbacks == 0
            counts[budget] = (facts, its)
        finally:
            fp.destroy()
    facts, its = counts[None]
    assert facts == [1] * 5  # the first factorization serves every E
    facts, its = counts[6]
    assert facts[-1] > 1, counts
    # a refactorization happens exactly after the rent passed the budget
    rent, n = 0, 1
    prev_its = 0
    for f, i in zip(facts, its):
        if f > n:  # refactorized at this E: the rent before it had passed the budget
            assert rent > 6, (facts, its)
            n, rent = f, 0
        rent += i - prev_its
        prev_its = i


def test_one_adjoint_per_gradient(sphere_rf, x0):
    """One forward and one adjoint solve per new x, whatever the number of controls (here
    ~1400); repeated calls at the same x are served from the cache; E changes cost one
    (re)factorization."""
    rf, fp = sphere_rf, sphere_rf.fp
    assert rf.size > 1000
    rng = np.random.default_rng(5)
    xa = x0 + 1e-3 * np.abs(x0).max() * np.r_[0.0, rng.standard_normal(rf.size - 1)]
    rf.gradient(xa)  # brings the factorization to E(xa)
    n_fwd, n_adj = rf.n_forward, rf.n_adjoint
    solves, facts = fp.stats.solves, fp.stats.factorizations
    xb = xa.copy()
    xb[rf.F_slice] *= 1.01  # same E
    xc = xb.copy()
    xc[rf.E_slice] *= 1.01
    for k, x in enumerate([xb, xc], start=1):
        g = rf.gradient(x)
        assert (rf.n_forward, rf.n_adjoint) == (n_fwd + k, n_adj + k)
        assert fp.stats.solves == solves + 2 * k
        np.testing.assert_array_equal(rf.gradient(x), g)
        rf(x)
        rf.value_and_gradient(x)
        assert (rf.n_forward, rf.n_adjoint) == (n_fwd + k, n_adj + k)
        assert fp.stats.solves == solves + 2 * k
    assert fp.stats.factorizations == facts + 1  # only for the E change
    # a value first, then the gradient: still one forward solve
    xd = xc.copy()
    xd[rf.c_slice] += 0.01
    rf(xd)
    rf.gradient(xd)
    assert (rf.n_forward, rf.n_adjoint) == (n_fwd + 3, n_adj + 3)


# --- floating scenes ---------------------------------------------------------------------------

def rigid_force_pattern(X, t, w):
    """Nodal forces t + w × (X − X̄): a net force and a net moment, no deformation."""
    return (t + np.cross(w, X - X.mean(axis=0))).ravel()


def test_floating_force_gradient_is_equilibrated(sphere_rf, x0):
    """∂Φ/∂f lies in the equilibrated subspace: P_f g_F = g_F, and (checked independently
    of the package's projector) its net force and net moment vanish."""
    g = sphere_rf.gradient(x0)
    gF = g[sphere_rf.F_slice]
    assert np.linalg.norm(gF) > 0
    assert rel_diff(sphere_rf.project_forces(gF), gF) <= 1e-12
    X = sphere_rf.fp.forces.coords
    G = gF.reshape(-1, 3)
    L = np.abs(X).max()
    scale = np.linalg.norm(gF)
    assert np.linalg.norm(G.sum(axis=0)) <= 1e-12 * scale * np.sqrt(len(G))
    moment = np.cross(X - X.mean(axis=0), G).sum(axis=0)
    assert np.linalg.norm(moment) <= 1e-12 * scale * L * np.sqrt(len(G))


def test_floating_phi_invariant_to_rigid_force_pattern(sphere_rf, x0):
    """Adding a net force and moment to f changes neither Φ nor ∇Φ (forces act through
    their equilibrated part)."""
    rf = sphere_rf
    X = rf.fp.forces.coords
    f0 = x0[rf.F_slice]
    rng = np.random.default_rng(8)
    big = 0.5 * np.abs(f0).max() * len(X)  # comparable to the sum of |f|
    pattern = rigid_force_pattern(X, big * rng.standard_normal(3),
                                  big / 3.75 * rng.standard_normal(3))
    assert np.linalg.norm(pattern) > 0.1 * np.linalg.norm(f0)
    np.testing.assert_allclose(rf.project_forces(pattern), 0, atol=1e-12 * np.linalg.norm(pattern))
    phi0, g0 = rf.value_and_gradient(x0)
    x1 = x0.copy()
    x1[rf.F_slice] += pattern
    phi1, g1 = rf.value_and_gradient(x1)
    assert abs(phi1 - phi0) <= 1e-10 * phi0
    assert rel_diff(g1, g0) <= 1e-9


# --- fixed scenes ------------------------------------------------------------------------------

def test_fixed_vertices_get_no_gradient(box_scene, box_mesh, box_targets):
    """Layered box with the sides also moving: the sides' bottom vertices lie on the fixed
    face. There u = 0 and the misfit gradient ∂Φ/∂p is zeroed (they cannot move), though
    their distance to the target is not zero; the gradient still passes a Taylor test."""
    boundaries = tuple(dataclasses.replace(b, moving=True) if b.name == "sides" else b
                       for b in box_scene.boundaries)
    scene = box_scene.replace(boundaries=boundaries)
    fp = ForwardProblem(scene, box_mesh, options_prefix="test_sides_")
    try:
        targets = dict(box_targets)
        targets["sides"] = sphere_target("sides", 1.5, (2.0, 2.0, 1.0), subdivisions=3)
        rf = ReducedFunctional(fp, targets)
        x = rf.join([55.0], 0.8 * fp.pressure_forces(5.0))
        ev = rf.evaluate(x)
        n_owned = fp.V.dofmap.index_map.size_local
        fixed = fp.fixed_blocks[fp.fixed_blocks < n_owned]
        sides = fp.surfaces["sides"]
        on_fixed = np.intersect1d(sides.blocks, fixed)
        assert COMM.allreduce(len(on_fixed), op=MPI.SUM) >= 16  # the four bottom edges
        u = ev.u.getArray(readonly=True).reshape(-1, 3)
        g = ev.g.getArray(readonly=True).reshape(-1, 3)
        np.testing.assert_array_equal(u[on_fixed], 0.0)
        np.testing.assert_array_equal(g[on_fixed], 0.0)
        # ... although those vertices are off the target
        P = fp.V.tabulate_dof_coordinates()[on_fixed, :3]
        d, _ = residuals(P, targets["sides"])
        assert COMM.allreduce(float(np.sum(d * d)), op=MPI.SUM) > 1e-3
        # every other moving vertex away from the fixed face does get a gradient
        free = np.setdiff1d(sides.blocks, fixed)
        assert COMM.allreduce(int(np.sum(np.linalg.norm(g[free], axis=1) > 0)), op=MPI.SUM) > 0
        assert_taylor(rf, x, direction(rf, x, "EF", seed=30), 1e-4)
    finally:
        fp.destroy()


# --- serial vs parallel ------------------------------------------------------------------------

@pytest.mark.mpi
def test_serial_and_parallel_agree(msh, self_md, truth, sphere_rf, x0):
    """The same .msh on COMM_SELF (rank 0) and on COMM_WORLD: same Φ and gradient (forces
    and controls are ordered by node id, independent of the partition). Skipped on one rank
    (``mpi``), where it would compare two serial runs."""
    def serial():
        fp = ForwardProblem(sphere_scene(msh), self_md, options_prefix="test_self_")
        try:
            rf = ReducedFunctional(fp, truth[0])
            return rf.force_node_ids, rf.value_and_gradient(x0)
        finally:
            fp.destroy()

    ids_s, (phi_s, g_s) = on_rank0(serial)
    np.testing.assert_array_equal(sphere_rf.force_node_ids, ids_s)
    phi_w, g_w = sphere_rf.value_and_gradient(x0)
    assert abs(phi_w - phi_s) <= 1e-10 * phi_s
    assert rel_diff(g_w, g_s) <= 1e-10
    for sl in (sphere_rf.E_slice, sphere_rf.F_slice, sphere_rf.c_slice):
        assert rel_diff(g_w[sl], g_s[sl]) <= 1e-10
    # and every rank holds the same gradient
    assert max(COMM.allgather(rel_diff(g_w, COMM.bcast(g_w, root=0)))) == 0.0
