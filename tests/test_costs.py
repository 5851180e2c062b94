"""What the expensive operations cost and how they are counted: the closest-point search
structure kept per target (libigl's AABB tree, the scipy fallback's KD-tree) gives the
closest points of a per-call search bit for bit; ``ForwardProblem.stats`` counts every solve
of a default estimate by kind (forward, adjoint, tangent, Dirichlet-to-Neumann, prescribed…)
and every factorization, checked against PETSc's own event counts (MatSolve,
MatLUFactorNum) and against the calls the optimizer made.

Collective (every rank runs the same estimate); the target tests are local.
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import copy
import pickle

from petsc4py import PETSc

import numpy as np
import pytest

from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx import misfit
from femreg_fenicsx.experiments import synthetic_targets
from femreg_fenicsx.forward import SOLVE_KINDS, DirichletToNeumann, ForwardProblem, Stats
from femreg_fenicsx.misfit import TargetSurface, closest_points, sphere_target
from femreg_fenicsx.optimizer import EstimateOptions, estimate
from femreg_fenicsx.reduced import ReducedFunctional

H = 0.8  # two-sphere mesh size (as tests/test_estimate.py)

PETSc.Log.begin()  # the event counts below (no effect on the results)


def _points(target: TargetSurface, n: int = 3000, seed: int = 0) -> np.ndarray:
    """Points near the target's vertices (inside, outside, a few far away)."""
    rng = np.random.default_rng(seed)
    V = target.vertices[rng.integers(0, len(target.vertices), n)]
    c = target.vertices.mean(axis=0)
    P = c + (V - c) * (1 + 0.1 * rng.standard_normal((n, 1))) + 0.02 * rng.standard_normal((n, 3))
    P[:10] = c + 10 * rng.standard_normal((10, 3))
    return P


# --- the kept closest-point search ---------------------------------------------------------------

@pytest.mark.skipif(misfit._igl is None, reason="libigl is not installed (the scipy fallback)")
def test_kept_aabb_tree_is_bitwise_the_per_call_search():
    """The kept AABB tree answers exactly as igl.point_mesh_squared_distance (which builds a
    tree each call) did, and is built once per target."""
    t = sphere_target("s", 3.0, subdivisions=4, unbiased=True)
    P = _points(t)
    _, I0, C0 = misfit._igl.point_mesh_squared_distance(P, t.vertices, t.triangles)
    C1, I1 = closest_points(P, t)
    tree = t._search("libigl")
    C2, I2 = closest_points(P[::-1], t)
    assert t._search("libigl") is tree  # kept, not rebuilt
    np.testing.assert_array_equal(C1, C0)
    np.testing.assert_array_equal(I1, I0)
    np.testing.assert_array_equal(C2, C0[::-1])
    np.testing.assert_array_equal(I2, I0[::-1])


def test_kept_kdtree_is_bitwise_a_fresh_search(monkeypatch):
    """The scipy fallback's kept searcher (also the default without libigl) answers exactly
    as a fresh one, and (both exact) within rounding of libigl where that is installed."""
    t = sphere_target("s", 3.0, subdivisions=4, unbiased=True)
    P = _points(t, seed=1)
    C0, I0 = misfit._ScipyClosest(t.vertices, t.triangles)(P)
    C1, I1 = closest_points(P, t, backend="scipy")
    searcher = t._search("scipy")
    C2, I2 = closest_points(P, t, backend="scipy")
    assert t._search("scipy") is searcher
    with monkeypatch.context() as m:  # as without libigl
        m.setattr(misfit, "_igl", None)
        C3, I3 = closest_points(P, t)
    assert t._search("scipy") is searcher
    for C, I in ((C1, I1), (C2, I2), (C3, I3)):
        np.testing.assert_array_equal(C, C0)
        np.testing.assert_array_equal(I, I0)
    if misfit._igl is not None:
        Cl, _ = closest_points(P, t, backend="libigl")
        d_s = np.linalg.norm(P - C0, axis=1)
        d_l = np.linalg.norm(P - Cl, axis=1)
        assert np.max(np.abs(d_s - d_l)) <= 1e-14 * 10 * 3.0


def test_targets_cannot_change_under_their_kept_tree():
    """A target's arrays are read-only copies (the caller's stay writeable and unaliased),
    so the kept tree cannot go stale; pickling and copying leave the tree behind and keep
    the arrays read-only; a derived target gets its own tree."""
    base = sphere_target("s", 1.0, subdivisions=2)
    V, F = base.vertices.copy(), base.triangles.copy()
    t = TargetSurface(name="s", vertices=V, triangles=F)
    assert not np.shares_memory(t.vertices, V) and V.flags.writeable
    with pytest.raises(ValueError):
        t.vertices[0, 0] = 5.0
    with pytest.raises(ValueError):
        t.triangles[0, 0] = 1
    P = _points(t, 200)
    C, I = closest_points(P, t)
    for other in (pickle.loads(pickle.dumps(t)), copy.deepcopy(t)):
        assert misfit._SEARCH_CACHE not in other.__dict__
        assert not other.vertices.flags.writeable and not other.triangles.flags.writeable
        np.testing.assert_array_equal(closest_points(P, other)[0], C)
    assert misfit._SEARCH_CACHE in t.__dict__
    smooth = t.smoothed(1)
    assert misfit._SEARCH_CACHE not in smooth.__dict__
    assert not np.array_equal(closest_points(P, smooth)[0], C)


# --- solve counts --------------------------------------------------------------------------------

def _events() -> dict[str, int]:
    return {name: int(PETSc.Log.Event(name).getPerfInfo()["count"])
            for name in ("MatSolve", "MatLUFactorNum")}


def test_stats_kinds_and_total():
    s = Stats()
    for k, kind in enumerate(SOLVE_KINDS):
        for _ in range(k + 1):
            s.count_solve(kind)
    d = s.as_dict()
    assert d["solves_total"] == sum(range(1, len(SOLVE_KINDS) + 1))
    assert d["solves_total"] == sum(d[f"solves_{kind}"] for kind in SOLVE_KINDS)
    with pytest.raises(ValueError):
        s.count_solve("bogus")


def test_estimate_counts_every_solve(sphere_mesh, monkeypatch):
    """A default estimate (Table 1 setup: Dirichlet initial forces, displacement force
    variables, scaled stopping) on the two-sphere scene: its timings list every solve by
    kind and sum to the total; forward and adjoint solves are the reduced functional's
    counts, the Dirichlet-to-Neumann solves and inverse solves the calls of
    DirichletToNeumann.solve (each apply's, and direct ones) and .displacement_of, one DtN
    factorization per map, one prescribed solve
    (the initial forces); and PETSc's own counts agree: its triangular solves (MatSolve)
    are the kept factorization's solves and refinements plus the DtN and prescribed solves,
    its numeric factorizations (MatLUFactorNum) the factorizations."""
    md = sphere_mesh(H)
    scene = meshmod.two_spheres_scene(E_inner=200.0, mesh_size=H)
    targets = synthetic_targets(scene, md, E_true={"inner": 100.0}, inward=0.75)
    fp = ForwardProblem(scene, md)
    rf = ReducedFunctional(fp, targets)
    calls = {"apply": 0, "solve": 0, "displacement_of": 0, "maps": 0}
    for name in ("apply", "solve", "displacement_of", "__init__"):
        orig = getattr(DirichletToNeumann, name)

        def spy(self, *args, _orig=orig, _name=name, **kwargs):
            calls["maps" if _name == "__init__" else _name] += 1
            return _orig(self, *args, **kwargs)

        monkeypatch.setattr(DirichletToNeumann, name, spy)
    e0 = _events()
    try:
        res = estimate(rf, EstimateOptions(max_iterations=40))
        e1 = _events()
        t = res.timings
        s = fp.stats
    finally:
        fp.destroy()
    assert res.reason == "converged" and abs(res.E["inner"] / 100.0 - 1) < 1e-2
    kinds = {kind: t[f"solves_{kind}"] for kind in SOLVE_KINDS}
    assert t["solves_total"] == sum(kinds.values()) == s.solves_total
    # the reduced functional's counters (timings' forward_solves / adjoint_solves)
    assert kinds["forward"] == t["forward_solves"] == rf.n_forward > 0
    assert kinds["adjoint"] == t["adjoint_solves"] == rf.n_adjoint > 0
    # scaled stopping: one Gauss–Newton re-solve per free subdomain per E test
    assert kinds["tangent"] > 0 and kinds["tangent"] % rf.n_E == 0
    # one map per trial (and one for the force-profiled stopping check, where it runs)
    assert calls["maps"] == t["factorizations_dtn"] >= len(res.trials) == 1
    # the trial's force scale, then the starting variables (unless remembered)
    assert calls["displacement_of"] == kinds["dtn_inverse"] >= 1
    # the DtN matrix's solves: DirichletToNeumann.solve, once per apply and for the rest
    assert calls["solve"] == kinds["dtn"] >= calls["apply"] > 0
    assert kinds["prescribed"] == t["factorizations_prescribed"] == 1  # initial forces
    assert kinds["forces"] == kinds["other"] == 0
    # by path: the kept factorization of K served every solve but the DtN and prescribed
    assert t["krylov_solves"] == t["krylov_fallbacks"] == 0  # reuse="refactor"
    assert t["solves"] == t["solves_total"] - kinds["dtn"] - kinds["prescribed"]
    # PETSc's own counts on this rank (every rank takes part in every solve)
    assert e1["MatSolve"] - e0["MatSolve"] == \
        t["solves"] + t["refinements"] + kinds["dtn"] + kinds["prescribed"]
    assert e1["MatLUFactorNum"] - e0["MatLUFactorNum"] == t["factorizations"]
    assert t["factorizations"] > t["factorizations_dtn"] + t["factorizations_prescribed"]


def test_no_resolve_when_map_solves_differ_in_last_bits(sphere_mesh, monkeypatch):
    """On several ranks a Dirichlet-to-Neumann solve of the same right-hand side differs
    from run to run in its last bits. The accepted iterate's controls are mapped again from
    its variables (forces = S w), and came out a few ulps off the point just evaluated:
    the reduced functional's cache missed and every iteration paid one more forward and
    adjoint solve (measured on 2 ranks at 40k dofs: 77 forward solves for 35 iterations,
    against 42 on 1 rank). Simulated serially (each map application perturbed by ~1e-15
    relative): the counts stay those of the unperturbed run."""
    md = sphere_mesh(H)
    scene = meshmod.two_spheres_scene(E_inner=200.0, mesh_size=H)
    targets = synthetic_targets(scene, md, E_true={"inner": 100.0}, inward=0.75)

    def run():
        fp = ForwardProblem(scene, md)
        rf = ReducedFunctional(fp, targets)
        try:
            res = estimate(rf, EstimateOptions(max_iterations=40))
            return res, rf.n_forward, rf.n_adjoint
        finally:
            fp.destroy()

    exact, n_fwd, n_adj = run()
    rng = np.random.default_rng(3)
    orig = DirichletToNeumann.apply
    monkeypatch.setattr(DirichletToNeumann, "apply", lambda self, w: (
        lambda f: f * (1.0 + 1e-15 * rng.standard_normal(f.shape)))(orig(self, w)))
    noisy, m_fwd, m_adj = run()
    assert exact.reason == noisy.reason == "converged"
    assert abs(noisy.iterations - exact.iterations) <= 2, (noisy.iterations, exact.iterations)
    assert exact.iterations > 10
    assert m_fwd <= n_fwd + 3 and m_adj <= n_adj + 3, (m_fwd, n_fwd, m_adj, n_adj)
