"""The profiled (variable-projection) mode: E optimized with the forces of a force basis
fitted at every E, S(E) B a with the Dirichlet-to-Neumann map at the current E
(femreg_fenicsx.profiled).

What it must do: the distance vectors' Jacobian it steps on is their derivative; its
profiled gradient is the derivative of the profiled misfit (a Taylor test through the
inner fits); its force model does not depend on the start (the joint mode's S(E₀) B does);
it recovers Table 1 cases in a few outer iterations; it resumes where it stopped; and it
refuses what it cannot do."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

from mpi4py import MPI

import numpy as np
import pytest

from femreg_fenicsx import FemregError
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx import optimizer, profiled
from femreg_fenicsx.experiments import synthetic_targets
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.misfit import (TargetSurface, closest_point_jacobian, closest_points,
                                   residual_jacobian)
from femreg_fenicsx.optimizer import EstimateOptions, estimate
from femreg_fenicsx.reduced import ReducedFunctional

H = 0.8


@pytest.fixture(scope="module")
def md(sphere_mesh):
    return sphere_mesh(H)


def _rf(md, true_E: float, initial_E: float) -> ReducedFunctional:
    scene = meshmod.two_spheres_scene(E_inner=initial_E, mesh_size=H)
    targets = synthetic_targets(scene, md, E_true={"inner": true_E}, inward=0.75)
    return ReducedFunctional(ForwardProblem(scene, md), targets)


# --- the distance vectors' Jacobian ----------------------------------------------------------

def _octahedron() -> TargetSurface:
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return TargetSurface(name="octahedron", vertices=V, triangles=F)


def test_closest_point_jacobian_is_the_derivative_of_the_distance_vectors():
    """Off a face, an edge and a vertex of an octahedron (outside it, where the closest
    point moves smoothly): ∂(P − C(P))/∂P by central differences is n nᵀ, I − t tᵀ and I.
    The distance's gradient m mᵀ (residual_jacobian) has rank one at all three, so it
    misses the edge's and the vertex's curvature the inner fit needs."""
    T = _octahedron()
    n = np.ones(3) / np.sqrt(3.0)
    P = np.array([n / np.sqrt(3.0) + 0.2 * n,  # over the face (1,2,4)'s centroid
                  [0.5, 0.5, 0.0] + 0.3 * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0),  # edge
                  [1.3, 0.05, -0.04]])  # the vertex (1, 0, 0)
    J = closest_point_jacobian(P, T)
    eps = 1e-6
    for k in range(3):
        for i in range(3):
            dp = np.zeros(3)
            dp[i] = eps
            Q = np.stack([P[k] + dp, P[k] - dp])
            C, _ = closest_points(Q, T)
            fd = ((Q[0] - C[0]) - (Q[1] - C[1])) / (2 * eps)
            np.testing.assert_allclose(J[k][:, i], fd, atol=1e-6)
    assert [int(np.linalg.matrix_rank(j, tol=1e-8)) for j in J] == [1, 2, 3]
    assert [int(np.linalg.matrix_rank(j, tol=1e-8)) for j in residual_jacobian(P, T)] == [1, 1, 1]


# --- the profiled problem --------------------------------------------------------------------

def test_profiled_gradient_is_the_derivative_of_the_profiled_misfit(md):
    """Φ_p(z) = min over the basis coefficients of Φ at ln E = z, the forces S(E) B a: its
    derivative is the joint model's profiled gradient, the Schur-corrected ∂Φ/∂z (the
    forces following E through the map at E). Central differences through the inner fits
    (each warm-started from the same coefficients) agree to 1e-4, and the one-sided Taylor
    remainder falls as h² (it would fall as h with a wrong gradient)."""
    rf = _rf(md, 50.0, 70.0)
    basis = rf.polynomial_force_basis(2)
    prof = profiled._Profile(rf, basis, rf.initial_controls())
    z0 = np.array([np.log(60.0)])
    p0 = prof.at(z0)
    prof.y_warm = prof.last_y
    n = p0.n_z
    Hff = np.linalg.pinv(p0.H[n:, n:], rcond=1e-12, hermitian=True)
    g = float(p0.g[0] - p0.H[0, n:] @ Hff @ p0.g[n:])
    h = 2e-3
    fd = (prof.at(z0 + h).phi - prof.at(z0 - h).phi) / (2 * h)
    assert fd == pytest.approx(g, rel=1e-4)
    rem = [abs(prof.at(z0 + s).phi - p0.phi - s * g) for s in (4e-3, 2e-3, 1e-3)]
    ratios = [rem[0] / rem[1], rem[1] / rem[2]]
    assert all(3.0 < q < 5.0 for q in ratios), (rem, ratios)
    rf.fp.destroy()


@pytest.mark.parametrize("scene_name", ["two spheres (floating)", "layered box (fixed face)"])
def test_p1_columns_are_the_responses_to_the_mapped_forces(md, box_scene, box_mesh, scene_name):
    """For P1 a column is the map's held solve (one solve), which must equal K⁺ S b, the
    response to the basis' forces (two solves, the route of other elements): on a floating
    scene once its rigid part is projected off, on a fixed one as it is."""
    if scene_name.startswith("two"):
        rf = _rf(md, 100.0, 200.0)
    else:
        targets = synthetic_targets(box_scene, box_mesh, E_true={"top": 30.0}, pressure=1.0)
        rf = ReducedFunctional(ForwardProblem(box_scene, box_mesh), targets)
    assert rf.fp.disc.is_p1 and rf.fp.floating == scene_name.startswith("two")
    prof = profiled._Profile(rf, rf.polynomial_force_basis(2), rf.initial_controls())
    dtn = rf.fp.dirichlet_to_neumann()
    SB, cols = prof._columns(dtn)
    for k in (0, 7, SB.shape[1] - 1):
        f = dtn.apply(prof.basis[:, k])
        np.testing.assert_allclose(SB[:, k], f, rtol=0, atol=1e-12 * np.abs(f).max())
        ref = prof._response_to_forces(f)
        np.testing.assert_allclose(cols[k], ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    dtn.destroy()
    rf.fp.destroy()


def test_profiled_force_model_does_not_depend_on_the_start(md):
    """The profiled misfit at one E is the same whichever E the run started from: the map
    is made at the E being evaluated (the joint mode's basis spans S(E₀) B, the map at its
    start: on the tube its profiled misfit has its minimum at core E 100 with E₀ = 200 and
    at 82 with E₀ = 33.3)."""
    values = []
    for start in (30.0, 300.0):
        rf = _rf(md, 100.0, start)
        prof = profiled._Profile(rf, rf.polynomial_force_basis(2), rf.initial_controls())
        values.append(prof.at(np.array([np.log(100.0)])).phi)
        rf.fp.destroy()
    assert values[0] == pytest.approx(values[1], rel=1e-10, abs=0)


@pytest.mark.parametrize("case", [(50.0, 100.0), (450.0, 500.0)])
def test_profiled_mode_recovers_table1_cases(md, case):
    """Table 1's two end cases (same-mesh targets, polynomial basis of degree 4, which
    contains the load): within 0.1 %, converged and trusted, in at most 10 outer
    iterations (measured at h 0.5: 3–7 per case, all nine within 0.032 %; the joint mode
    8–48, within 0.059 %)."""
    rf = _rf(md, *case)
    res = estimate(rf, EstimateOptions(mode="profiled", force_basis="polynomial"))
    assert res.reason == "converged" and not res.warnings, (res.reason, res.warnings)
    assert res.E["inner"] == pytest.approx(case[0], rel=1e-3)
    # the run, then the start check from the other side (on by default in this mode)
    first, check = res.trials
    assert first["iterations"] <= 10 and check["start_check"], res.trials
    assert check["start_E"]["inner"] < case[0] < first["start_E"]["inner"], res.trials
    # from below the check's run may stop in a worse minimum of the inner force fits
    # (measured on 0.9: 45.6 for 50 and 354.7 for 450; on 0.5.2 and 0.11 it agrees), which
    # the likelihood rule rules out instead of warning
    assert (check["E"]["inner"] == pytest.approx(first["E"]["inner"], rel=1e-3)
            or check["phi"] > 100 * first["phi"]), res.trials
    assert res.lnE_std["inner"] > 0
    # the controls it reports reproduce its misfit
    assert rf(res.x) == pytest.approx(res.phi, rel=1e-9)
    rf.fp.destroy()


def test_an_ambiguous_force_fit_is_not_reported_as_trusted(box_mesh):
    """The layered box with noisy open targets (σ 0.01, PN-smoothed): the inner force fits
    have many local minima (the top face's free sideways motion over the noise), and the
    profiled answers depend on the start by several stds. Refitted at the answer from
    zero and from perturbed coefficients, the fit ends far from the run's own, and the
    result says so (measured from E 10, seeds 12, 14, 16: 2ΔΦ/σ² = 35, 45, 62 on 0.5.2 with
    answers +0.10, −0.19, −0.39 in ln E; 69, 47, 34 on 0.11 with −0.21, +0.08, −0.39).
    Then the rule's two thresholds on made-up numbers."""
    scene = meshmod.layered_box_scene(mesh_size=0.5)
    for seed in (12, 14, 16):
        targets = synthetic_targets(scene, box_mesh, E_true={"top": 30.0}, pressure=1.0,
                                    noise=0.01, seed=seed, smooth=2)
        rf = ReducedFunctional(ForwardProblem(scene.with_E({"top": 10.0}), box_mesh), targets)
        res = estimate(rf, EstimateOptions(mode="profiled", force_basis="polynomial",
                                           check_start=False, noise_fraction=0.1))
        found = [w for w in res.warnings if "force fit at the answer is ambiguous" in w]
        assert res.reason == "converged" and found, (seed, res.E, res.warnings)
        assert "E[top] is not determined to its standard deviation" in found[0]
        rf.fp.destroy()
    prof = optimizer.ProfiledLnE(step=np.zeros(1), inverse_curvature=np.array([0.25]),
                                 hessian=np.eye(2), gradient=np.zeros(2), jtr=np.zeros(2),
                                 refit_phi=1.0 + 1.9e-4)
    # 2ΔΦ/σ² = 3.8 at σ = 0.01: not above the threshold; 4.4 above it
    assert optimizer.fit_warnings(rf, prof, 1.0, 0.01, 1e-5) == []
    assert len(optimizer.fit_warnings(rf, prof, 1.0 - 3e-5, 0.01, 1e-5)) == 1
    # δ = √(2ΔΦ (H⁻¹)_jj) = 0.0105: below a tolerance floor of 100 × 1e-3
    assert optimizer.fit_warnings(rf, prof, 1.0 - 3e-5, 0.01, 1e-3) == []


@pytest.mark.serial
@pytest.mark.parametrize("kill_at", [2, 7])
def test_profiled_resume_ends_where_the_uninterrupted_run_does(md, shared_tmp, kill_at):
    """Killed after 2 outer iterations (in the run) or 7 (in its start check, the run took
    4 to 7) and resumed: the checkpoint holds E, the damping, the inner fit's coefficients
    and the first run's answer, so the run goes on as it would have: the same reported E
    to the optimizer's tolerance (lnE_step_tol, 1e-5), the run's iteration count within
    its refit, and every trial's count that of its records (the iterations before the kill
    included). Alone in a process the two runs agree bitwise; after other runs (this
    file's order) they do not: a bitwise repetition of one profiled point (same z, same
    start) is exact, so it is the rounding of array sums, which depends on where numpy's
    buffers lie, that the inner fits amplify — which region of a target triangle a
    vertex's closest point is in decides its Jacobian, and which local minimum the fit
    ends in. Measured: the run's refit from zero taken or not (5 or 7 iterations, E 4e-6
    apart), and the check from below stopping at a stationary point of a worse branch of
    the fit (E 86.8, Φ 6.2e-3, ruled out) or reaching the answer (Φ 1.3e-9), either way
    in one process. So the check's own path is not compared, only what it reports."""
    opts = EstimateOptions(mode="profiled", force_basis="polynomial")
    rf = _rf(md, 100.0, 200.0)
    full = estimate(rf, opts)
    rf.fp.destroy()

    def kill(r):
        if r["iteration"] >= kill_at:
            raise KeyboardInterrupt

    d = shared_tmp / f"run{kill_at}"
    rf = _rf(md, 100.0, 200.0)
    with pytest.raises(KeyboardInterrupt):
        estimate(rf, opts, outdir=d, on_iteration=kill)
    rf.fp.destroy()
    rf = _rf(md, 100.0, 200.0)
    res = estimate(rf, opts, outdir=d, resume=True)
    rf.fp.destroy()
    assert res.E["inner"] == pytest.approx(full.E["inner"], rel=1e-5, abs=0)
    assert [t.get("start_check", False) for t in res.trials] == [False, True]
    assert abs(res.trials[0]["iterations"] - full.trials[0]["iterations"]) <= 2
    for t in res.trials:
        steps = [r for r in res.history if r["trial"] == t["trial"] and r["block"] != "initial"]
        assert t["iterations"] == len(steps), (t, [r["iteration"] for r in steps])
    assert res.iterations == len(res.history) - 2  # one initial record per trial
    # (the std scales with the residuals' σ̂, here the basis' 1e-6-sized misfit, which the
    # inner fits' minima move by 0.4 %)
    assert res.lnE_std["inner"] == pytest.approx(full.lnE_std["inner"], rel=0.05)


def test_start_check_mirrors_the_start_and_warns_on_a_spread(md):
    """The start check's start is the first start reflected about the answer in ln E (at
    least a factor 2 away); two answers more than a standard deviation apart give a
    warning naming both, and where no std exists, more than 100 lnE_step_tol apart —
    unless one fits decisively worse for the noise level (a likelihood ratio)."""
    rf = _rf(md, 100.0, 200.0)
    x = rf.initial_controls()
    trials = [{"start_E": {"inner": 200.0}, "E": {"inner": 80.0}, "x": x.tolist()}]
    assert optimizer._mirrored_start(rf, trials, 1e-5)[rf.E_slice][0] == pytest.approx(32.0)
    trials[0]["start_E"]["inner"] = 85.0  # close to the answer: a factor 2 the other way
    assert optimizer._mirrored_start(rf, trials, 1e-5)[rf.E_slice][0] == pytest.approx(40.0)
    spread = {"runs": [{"start_E": {"inner": 200.0}, "E": {"inner": 92.5}, "phi": 2.2755e-2},
                       {"start_E": {"inner": 33.3}, "E": {"inner": 59.3}, "phi": 2.2777e-2}],
              "reported": 1}
    w = optimizer.start_warnings(rf, spread, {"inner": 0.3}, 1e-5)
    assert len(w) == 1 and "depends on the start" in w[0] and "1.5 standard deviations" in w[0]
    assert optimizer.start_warnings(rf, spread, {"inner": 0.5}, 1e-5) == []
    spread["runs"][1]["E"]["inner"] = 92.5 * (1 + 5e-4)
    assert optimizer.start_warnings(rf, spread, None, 1e-5) == []
    spread["runs"][1]["E"]["inner"] = 92.5 * (1 + 5e-3)
    assert "0.5 % apart" in optimizer.start_warnings(rf, spread, None, 1e-5)[0]
    # a second answer that fits decisively worse (2 dphi / sigma^2 > 4) is ruled out
    spread["runs"][1]["E"]["inner"] = 59.3
    assert optimizer.start_warnings(rf, spread, {"inner": 0.3}, 1e-5, sigma=0.0125)  # 0.28
    spread["runs"][1]["phi"] = 2.2755e-2 + 2.5 * 0.0125**2
    assert optimizer.start_warnings(rf, spread, {"inner": 0.3}, 1e-5, sigma=0.0125) == []
    rf.fp.destroy()


def test_profiled_mode_refuses_nodal_forces():
    with pytest.raises(FemregError, match=r"mode = 'profiled' needs a force basis"):
        EstimateOptions(mode="profiled")


def test_profiled_mode_refuses_a_scene_without_force_boundary(md):
    rf = _rf(md, 100.0, 200.0)
    with pytest.raises(FemregError, match=r"mode = 'profiled': the scene has no force"):
        profiled.check_profiled(type("NoForces", (), {"n_F": 0, "fp": rf.fp,
                                                      "n_E": 1, "n_theta": 0})(),
                                "polynomial")
    rf.fp.destroy()


@pytest.mark.mpi
def test_profiled_serial_equals_parallel(sphere_msh, md):
    """Under COMM_WORLD (mpirun -n 2): the same E as a COMM_SELF run on the same .msh to
    1e-5 — not the 1e-8 of the joint mode on exact targets. Measured on 0.5.2: 8.6e-7 to
    3.7e-6 apart; the iteration counts differ by up to 2 (the last step, taken when the
    profiled step is just above lnE_step_tol, or a refit from zero coefficients at
    convergence, taken on one and not the other). The inner fits are local (the
    closest-point misfit has several minima in the force coefficients, and which region of
    a target triangle a vertex's closest point is in decides its Jacobian), so rounding
    moves the fitted forces, and E with them, by more than the outer tolerance would."""
    # the run itself (its start check from below can stop in different minima of the inner
    # fits on 1 and 2 ranks: measured 10 against 12 and 14 against 21 iterations, both ruled
    # out by the likelihood rule, the reported E 3.7e-6 and 1.5e-8 apart)
    opts = EstimateOptions(mode="profiled", force_basis="polynomial", check_start=False)

    def run(meshdata):
        rf = _rf(meshdata, 100.0, 200.0)
        res = estimate(rf, opts)
        rf.fp.destroy()
        return res.E["inner"], res.iterations, res.reason

    par = run(md)
    comm = MPI.COMM_WORLD
    ser = run(meshmod.load(sphere_msh(H), MPI.COMM_SELF)) if comm.rank == 0 else None
    ser = comm.bcast(ser, root=0)
    assert par[2] == ser[2] == "converged"
    # (a refit from zero at convergence, taken on one and not the other: 7 against 5)
    assert abs(par[1] - ser[1]) <= 3, (par, ser)
    assert par[0] == pytest.approx(ser[0], rel=1e-5, abs=0), (par, ser)


def test_cli_profiled_table1_case(shared_tmp):
    """`femreg table1 --mode profiled --force-basis polynomial --no-check-start`: the case
    within 0.1 %, one run, the options recorded."""
    import json

    from femreg_fenicsx import cli

    out = shared_tmp / "t1"
    assert cli.main(["table1", "-o", str(out), "--mesh-size", str(H), "--cases", "450",
                     "--mode", "profiled", "--force-basis", "polynomial",
                     "--no-check-start"]) == 0
    MPI.COMM_WORLD.Barrier()
    data = json.loads((out / "table1.json").read_text())
    assert data["options"]["mode"] == "profiled" and data["options"]["check_start"] is False
    (case,) = data["cases"]
    assert abs(case["rel_error"]) < 1e-3 and case["iterations"] <= 10, case
