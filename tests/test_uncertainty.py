"""Calibration of the reported uncertainty of E (issue 11): the linearized standard deviation
of ln E with the forces profiled out (``ReducedFunctional.profiled_lnE``) against the
scatter of ln E over noise draws, and the residual noise estimate σ̂ = sqrt(2Φ / (N − p)).

benchmarks/bench_uncertainty.py is the full measurement (20 seeds, two E; RESULTS.md
"Calibrated uncertainty of E"); this is its reduced form: 12 seeds at E = 300 on the
coarse mesh, same-mesh targets with noise σ = 0.0375 on every vertex, PN-smoothed, not
denoised, tight tolerances.
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import math

from mpi4py import MPI

import numpy as np
import pytest

from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx import reduced
from femreg_fenicsx.exceptions import FemregError
from femreg_fenicsx.experiments import table1_case
from femreg_fenicsx.optimizer import EstimateOptions
from femreg_fenicsx.reduced import residual_noise_estimate

H = 0.8
SIGMA = 0.0375  # 1 % of the outer radius


def test_residual_noise_estimate():
    """σ̂² = 2Φ / (N − p): the unbiased variance of linear least squares, checked on a random
    regression (200 draws of 300 residuals, 40 parameters), where the RMS is low by
    sqrt((N − p) / N); N ≤ p is refused."""
    rng = np.random.default_rng(0)
    N, p, s = 300, 40, 0.3
    A = rng.normal(size=(N, p))
    est, rms = [], []
    for _ in range(200):
        y = rng.normal(scale=s, size=N)
        r = y - A @ np.linalg.lstsq(A, y, rcond=None)[0]
        phi = 0.5 * float(r @ r)
        est.append(residual_noise_estimate(phi, N, p) ** 2)
        rms.append(2 * phi / N)
    assert np.mean(est) == pytest.approx(s**2, rel=0.02)
    assert np.mean(rms) == pytest.approx(s**2 * (N - p) / N, rel=0.02)
    with pytest.raises(FemregError, match="no degree of freedom"):
        residual_noise_estimate(1.0, 10, 10)
    with pytest.raises(FemregError, match="phi"):
        residual_noise_estimate(float("nan"), 10, 2)


def test_denoised_targets_report_the_fits_noise_level():
    """On denoised targets the result's standard deviations use the noise level the
    denoising fits estimated (noise_source "denoising fits"), not the final residuals,
    which are what denoising left (correlated over the fit radius): Table 1's case 300,
    σ = 1 % of the outer radius. The level is σ within 10 % (the residuals' estimate is
    0.4×); measured over 16 seeds at this case, the reported std is 0.95× the observed
    scatter of ln E (0.0719 against 0.0760 ± 0.014), the residual-based one 0.40×."""
    md = meshmod.two_spheres(MPI.COMM_WORLD, mesh_size=H)
    opts = EstimateOptions(force_basis="polynomial", force_degree=4, noise_fraction=0.1)
    rec, res, rf = table1_case(md, true_E=300.0, initial_E=400.0, mesh_size=H, options=opts,
                               noise=SIGMA, seed=2, denoise=1.2, smooth=2)
    assert res.noise_source == "denoising fits"
    assert res.noise_level == pytest.approx(SIGMA, rel=0.1)
    n = sum(nodes.size for nodes in rf.fp.surfaces.values())
    assert math.sqrt(2 * res.phi / (n - 73)) < 0.6 * res.noise_level  # what it would have used
    rf.fp.destroy()


@pytest.mark.slow
def test_reported_std_matches_scatter():
    """Over 12 noise draws at E = 300 the standard deviation for the given σ is within 40 %
    of the observed standard deviation of ln E (a 3× error of either would fail); the
    estimated σ̂ = sqrt(2Φ / (N − p)) is below σ (the smooth 73-parameter fit still takes up
    more of the noise than a linear model would: see RESULTS.md), so the std it gives is a
    lower bound, and it is at least the RMS-based one."""
    md = meshmod.two_spheres(MPI.COMM_WORLD, mesh_size=H)
    opts = EstimateOptions(force_basis="polynomial", lnE_step_tol=1e-6, f_step_tol=1e-5)
    seen: dict[str, reduced.ProfiledLnE] = {}
    orig = reduced.ReducedFunctional.profiled_lnE

    def capture(rf, x, directions):
        seen["prof"] = orig(rf, x, directions)
        return seen["prof"]

    ln, given, est, rms_based = [], [], [], []
    reduced.ReducedFunctional.profiled_lnE = capture
    try:
        for seed in range(12):
            rec, res, rf = table1_case(md, true_E=300.0, initial_E=400.0, mesh_size=H,
                                       options=opts, noise=SIGMA, seed=seed, smooth=2)
            prof = seen.pop("prof")
            n = rf.evaluate(res.x).n_vertices
            rf.fp.destroy()
            assert prof.n_parameters == prof.hessian.shape[0] == 73  # 1 + 69 + 3
            ln.append(math.log(rec["recovered_E"] / 300.0))
            given.append(prof.std_of(res.phi, n, noise=SIGMA)[0])
            est.append(prof.std_of(res.phi, n)[0])
            rms_based.append(res.lnE_std["inner"])
    finally:
        reduced.ReducedFunctional.profiled_lnE = orig
    observed = float(np.std(ln, ddof=1))
    ratio = float(np.mean(given)) / observed
    assert 0.6 < ratio < 1.4, (ratio, observed, np.mean(given))
    assert np.mean(rms_based) <= np.mean(est) < np.mean(given), (rms_based, est, given)


def test_noisy_open_targets_are_not_biased_by_their_rims(box_mesh):
    """The layered box (bottom fixed, top face loaded, top-layer E 30 against 10) with noise
    σ = 0.01 on every target vertex, PN-smoothed, 12 seeds, joint mode from E 60: both
    targets are open (the top face and the interface end at the sides). With the plain
    closest point (rim = "closest") the ragged rims pull the moving rims inwards and E
    comes out 31 % low on average (ln −0.38, the scatter 0.13: every seed low); with the
    rims' tangent skirts (the default) the mean is within 0.2 in ln E and the reported std
    matches the scatter (measured: −0.10 ± 0.04, scatter 0.14 against stds of 0.14)."""
    import dataclasses

    from femreg_fenicsx.experiments import synthetic_targets
    from femreg_fenicsx.forward import ForwardProblem
    from femreg_fenicsx.optimizer import estimate
    from femreg_fenicsx.reduced import ReducedFunctional

    scene = meshmod.layered_box_scene(mesh_size=0.5)
    opts = EstimateOptions(force_basis="polynomial", noise_fraction=0.1, check_start=False)
    ln, std = {"plane": [], "closest": []}, []
    for seed in range(10, 22):
        noisy = synthetic_targets(scene, box_mesh, E_true={"top": 30.0}, pressure=1.0,
                                  noise=0.01, seed=seed, smooth=2)
        for rim in ln:
            targets = {k: dataclasses.replace(t, rim=rim) for k, t in noisy.items()}
            rf = ReducedFunctional(ForwardProblem(scene.with_E({"top": 60.0}), box_mesh),
                                   targets)
            res = estimate(rf, opts)
            rf.fp.destroy()
            ln[rim].append(math.log(res.E["top"] / 30.0))
            if rim == "plane":
                std.append(res.lnE_std["top"])
    plane, closest = np.array(ln["plane"]), np.array(ln["closest"])
    assert closest.mean() < -0.25 and np.all(closest < 0), closest  # the bias it removes
    assert abs(plane.mean()) < 0.2, plane
    assert 0.6 < plane.std(ddof=1) / np.mean(std) < 1.6, (plane.std(ddof=1), np.mean(std))
