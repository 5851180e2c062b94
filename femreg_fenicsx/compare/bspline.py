"""A B-spline (free-form deformation) registration with SimpleITK's ImageRegistrationMethod.

A cubic B-spline transform whose control grid is set by a control-point spacing in cm
(``BSplineTransformInitializer``), Mattes mutual information (default) or mean squares (after
histogram matching) on a seeded random sample of at most ``max_samples`` voxels per level,
L-BFGS-B or gradient descent, on ITK's multi-resolution pyramid (shrink 4, 2, 1 with Gaussian
smoothing 2, 1, 0 voxels by default). The optimised transform is sampled into a
displacement field on the planning grid (``TransformToDisplacementField``).

Registered with fixed = planning image and moving = treatment image, so the field maps a
planning-day point X to X + d(X) on the treatment day: our forward displacement (see
:mod:`femreg_fenicsx.compare`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np

from femreg_fenicsx.compare import Registration, _sitk, prepare_pair
from femreg_fenicsx.exceptions import ImageError

_log = logging.getLogger(__name__)

METRICS = ("mean_squares", "mattes")
OPTIMIZERS = ("lbfgsb", "gradient_descent")


def bspline_registration(planning, treatment, *, control_spacing: float = 1.5,
                         metric: str = "mattes", optimizer: str = "lbfgsb",
                         shrink_factors: Sequence[int] = (4, 2, 1),
                         smoothing_sigmas: Sequence[float] = (2.0, 1.0, 0.0),
                         iterations: int = 30, roi=None,
                         histogram_matching: bool = True, max_samples: int | None = 5000,
                         seed: int = 20260101) -> Registration:
    """B-spline registration of a CT pair: the forward displacement on the planning grid.

    Not collective (SimpleITK, one process; ITK threads).

    Args:
        planning: planning-day image (SimpleITK, cm, any direction), the fixed image; the field
            lives on its grid (or its crop to ``roi``).
        treatment: treatment-day image, the moving image (resampled onto the planning crop's
            grid, then histogram-matched to it).
        control_spacing: B-spline control-point spacing (cm) on the finest level: the mesh has
            max(1, round(extent / control_spacing)) intervals per axis there.
        metric: ``"mattes"`` (Mattes mutual information, 50 bins; the default, robust to the
            body/air edge) or ``"mean_squares"`` (same modality, after histogram matching).
        optimizer: ``"lbfgsb"`` (ITK's L-BFGS-B) or ``"gradient_descent"`` (learning rate
            estimated every iteration from physical shifts).
        shrink_factors: ITK pyramid shrink factors per level, coarse to fine (the same on
            every axis: SimpleITK's pyramid is isotropic in voxels).
        smoothing_sigmas: Gaussian smoothing per level, voxels.
        iterations: maximum optimiser iterations per level.
        roi: optional (lower, upper) world-frame box (cm) to register in.
        histogram_matching: match the treatment image's histogram to the planning image's.
        max_samples: metric samples per level (random, seeded), as a per-level sampling
            percentage min(1, max_samples / voxels of the level); None uses every voxel.
        seed: seed of the metric sampler (reproducible runs).

    Returns:
        A :class:`Registration` named ``"bspline"``.

    Raises:
        ImageError: the images are not 3D scalar or do not overlap, or ``roi`` misses them.
        ValueError: unknown metric/optimizer, or bad pyramid lengths.
    """
    sitk = _sitk()
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {METRICS}")
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {optimizer!r}; expected one of {OPTIMIZERS}")
    shrink_factors = [int(s) for s in shrink_factors]
    smoothing_sigmas = [float(s) for s in smoothing_sigmas]
    if len(shrink_factors) != len(smoothing_sigmas) or not shrink_factors:
        raise ValueError(f"shrink_factors {shrink_factors} and smoothing_sigmas "
                         f"{smoothing_sigmas} must be non-empty and of the same length")
    if min(shrink_factors) < 1:
        raise ValueError(f"shrink_factors must be >= 1, got {shrink_factors}")
    if control_spacing <= 0:
        raise ValueError(f"control_spacing must be > 0 cm, got {control_spacing}")
    if max_samples is not None and max_samples < 100:
        raise ValueError(f"max_samples must be >= 100 or None, got {max_samples}")
    t0 = time.perf_counter()
    fixed, moving = prepare_pair(planning, treatment, roi=roi,
                                 histogram_matching=histogram_matching)
    extent = (np.asarray(fixed.GetSize()) - 1) * np.asarray(fixed.GetSpacing())
    mesh = [int(max(1, round(e / control_spacing))) for e in extent]
    # one mesh on every level: SimpleITK's mesh refinement (SetInitialTransformAsBSpline with
    # scale factors) fails with L-BFGS-B ("BoundSelection array does not have sufficient number
    # of elements"), and the cost per metric sample does not depend on the mesh size
    tx = sitk.BSplineTransformInitializer(fixed, mesh, 3)

    reg = sitk.ImageRegistrationMethod()
    if metric == "mean_squares":
        reg.SetMetricAsMeanSquares()
    else:
        reg.SetMetricAsMattesMutualInformation(numberOfHistogramBins=50)
    n_vox = [float(np.prod([max(1, n // f) for n in fixed.GetSize()])) for f in shrink_factors]
    percent = [1.0 if max_samples is None else min(1.0, max_samples / n) for n in n_vox]
    if max_samples is not None:
        reg.SetMetricSamplingStrategy(reg.RANDOM)
        reg.SetMetricSamplingPercentagePerLevel(percent, int(seed))
    else:
        reg.SetMetricSamplingStrategy(reg.NONE)
    if optimizer == "lbfgsb":
        reg.SetOptimizerAsLBFGSB(gradientConvergenceTolerance=1e-5,
                                 numberOfIterations=int(iterations),
                                 maximumNumberOfCorrections=5,
                                 maximumNumberOfFunctionEvaluations=4 * int(iterations),
                                 costFunctionConvergenceFactor=1e7)
    else:
        reg.SetOptimizerAsGradientDescent(learningRate=1.0, numberOfIterations=int(iterations),
                                          convergenceMinimumValue=1e-6,
                                          convergenceWindowSize=10,
                                          estimateLearningRate=reg.EachIteration)
        reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetShrinkFactorsPerLevel(shrink_factors)
    reg.SetSmoothingSigmasPerLevel(smoothing_sigmas)
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOff()
    reg.SetInitialTransform(tx, inPlace=True)

    per_level: list[dict] = []
    current: dict = {}
    clock = [time.perf_counter()]

    def _iteration():
        current.update(iterations=int(reg.GetOptimizerIteration()) + 1,
                       metric=float(reg.GetMetricValue()))

    def _level_done():
        if current:
            now = time.perf_counter()
            per_level.append(dict(current, level=len(per_level),
                                  shrink=shrink_factors[len(per_level)],
                                  seconds=now - clock[0]))
            clock[0] = now
            _log.info("bspline level %d: %d iterations, metric %.4g, %.1f s", len(per_level),
                      current["iterations"], current["metric"], per_level[-1]["seconds"])
            current.clear()

    reg.AddCommand(sitk.sitkIterationEvent, _iteration)
    reg.AddCommand(sitk.sitkMultiResolutionIterationEvent, _level_done)
    reg.AddCommand(sitk.sitkEndEvent, _level_done)
    try:
        final = reg.Execute(fixed, moving)
    except RuntimeError as exc:
        raise ImageError(f"B-spline registration failed in SimpleITK: "
                         f"{str(exc).strip().splitlines()[-1]}") from exc
    stop = reg.GetOptimizerStopConditionDescription()
    field = sitk.TransformToDisplacementField(final, sitk.sitkVectorFloat64, fixed.GetSize(),
                                              fixed.GetOrigin(), fixed.GetSpacing(),
                                              fixed.GetDirection())
    seconds = time.perf_counter() - t0
    return Registration(
        name="bspline", seconds=seconds, forward_field=field,
        parameters={"library": f"SimpleITK {sitk.Version.VersionString()}",
                    "control_spacing_cm": float(control_spacing), "mesh_size": mesh,
                    "metric": metric, "optimizer": optimizer,
                    "shrink_factors": shrink_factors,
                    "smoothing_sigmas_voxels": smoothing_sigmas,
                    "iterations": int(iterations), "per_level": per_level,
                    "stop_condition": stop, "final_metric": float(reg.GetMetricValue()),
                    "max_samples": max_samples, "sampling_percentage_per_level": percent,
                    "seed": int(seed),
                    "roi": None if roi is None else [np.asarray(b, float).tolist() for b in roi],
                    "grid_size": list(fixed.GetSize()), "spacing_cm": list(fixed.GetSpacing()),
                    "histogram_matching": histogram_matching})
