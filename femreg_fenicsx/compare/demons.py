"""SimpleITK's Demons registration, the paper's comparison (section 4.2, Table 2).

Thirion's demons [Thi98] as ITK implements it (``DemonsRegistrationFilter``): the demons force
from the intensity difference and the image gradient, and after every iteration a Gaussian
smoothing of the whole displacement field (σ in voxels, "its usual smoothing": 1–2 voxels).
The symmetric, fast-symmetric (ESM) and diffeomorphic variants are offered by name. It runs on a
coarse-to-fine pyramid (``BinShrink`` by per-axis factors chosen so the coarse voxels are about
isotropic on anisotropic CT grids), each level starting from the previous level's field, after
histogram matching of the treatment image to the planning image.

Registered with fixed = planning image and moving = treatment image, so the field returned
maps a planning-day point X to X + d(X) on the treatment day: our forward displacement (see
:mod:`femreg_fenicsx.compare`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np

from femreg_fenicsx.compare import Registration, _sitk, prepare_pair

_log = logging.getLogger(__name__)

#: Demons variants by name → the SimpleITK filter class name.
DEMONS_VARIANTS = {
    "thirion": "DemonsRegistrationFilter",
    "symmetric": "SymmetricForcesDemonsRegistrationFilter",
    "fast_symmetric": "FastSymmetricForcesDemonsRegistrationFilter",
    "diffeomorphic": "DiffeomorphicDemonsRegistrationFilter",
}


def level_shrink_factors(spacing: Sequence[float], factor: int) -> list[int]:
    """Per-axis shrink factors for one pyramid level: ``factor`` along the finest axis, fewer
    along coarser axes so the shrunk voxels are about isotropic (0.1×0.1×0.3 cm, factor 4 →
    (4, 4, 1); factor 2 → (2, 2, 1))."""
    s = np.asarray(spacing, dtype=float)
    return [int(max(1, round(factor * s.min() / si))) for si in s]


def demons_registration(planning, treatment, *, variant: str = "thirion",
                        sigma_voxels: float = 1.5, levels: Sequence[int] = (4, 2, 1),
                        iterations: Sequence[int] = (100, 60, 30), roi=None,
                        histogram_matching: bool = True, max_rms_change: float = 1e-6,
                        max_step_voxels: float = 0.5) -> Registration:
    """Demons registration of a CT pair: the forward displacement on the planning grid.

    Not collective (SimpleITK, one process; ITK threads).

    Args:
        planning: planning-day image (SimpleITK, cm, any direction), the fixed image of the
            registration; the field lives on its grid (or on its crop to ``roi``).
        treatment: treatment-day image, the moving image; resampled onto the planning (crop)
            grid first, then histogram-matched to it.
        variant: one of :data:`DEMONS_VARIANTS` ("thirion" is the paper's).
        sigma_voxels: standard deviation of the Gaussian smoothing of the displacement field
            after every iteration, in voxels of the current level (ITK's convention).
        levels: pyramid shrink factors, coarse to fine, along the finest axis (see
            :func:`level_shrink_factors`); ``(1,)`` is single resolution.
        iterations: demons iterations per level (same length as ``levels``).
        roi: optional (lower, upper) world-frame box (cm) to register in, e.g. the prostate's
            bounding box grown by a margin (:func:`femreg_fenicsx.compare.box_around`); the
            field is then defined on that crop of the planning grid, still in the world frame.
        histogram_matching: match the treatment image's histogram to the planning image's.
        max_rms_change: ITK's stopping test on the RMS of one iteration's update (cm); the
            tiny default lets ``iterations`` decide (ITK's 0.02 was meant for mm).
        max_step_voxels: the largest update per iteration (voxels) of the fast-symmetric and
            diffeomorphic variants.

    Returns:
        A :class:`Registration` named ``"demons"`` (``"demons-<variant>"`` for the others).

    Raises:
        ImageError: the images are not 3D scalar or do not overlap, or ``roi`` misses them.
        ValueError: unknown variant, or ``levels``/``iterations`` of different lengths.
    """
    sitk = _sitk()
    if variant not in DEMONS_VARIANTS:
        raise ValueError(f"unknown Demons variant {variant!r}; expected one of "
                         f"{sorted(DEMONS_VARIANTS)}")
    levels, iterations = list(levels), list(iterations)
    if len(levels) != len(iterations) or not levels:
        raise ValueError(f"levels {levels} and iterations {iterations} must be non-empty and "
                         "of the same length")
    if sigma_voxels <= 0:
        raise ValueError(f"sigma_voxels must be > 0, got {sigma_voxels}")
    t0 = time.perf_counter()
    fixed, moving = prepare_pair(planning, treatment, roi=roi,
                                 histogram_matching=histogram_matching)

    demons = getattr(sitk, DEMONS_VARIANTS[variant])()
    demons.SetStandardDeviations(float(sigma_voxels))
    demons.SetSmoothDisplacementField(True)
    demons.SetMaximumRMSError(float(max_rms_change))
    if hasattr(demons, "SetMaximumUpdateStepLength"):
        demons.SetMaximumUpdateStepLength(float(max_step_voxels))

    field = None
    per_level = []
    for factor, n_it in zip(levels, iterations):
        shrink = level_shrink_factors(fixed.GetSpacing(), factor)
        if any(f > 1 for f in shrink):
            f_img, m_img = sitk.BinShrink(fixed, shrink), sitk.BinShrink(moving, shrink)
        else:
            f_img, m_img = fixed, moving
        if field is None:
            init = sitk.Image(f_img.GetSize(), sitk.sitkVectorFloat64, 3)
            init.CopyInformation(f_img)
        else:
            init = sitk.Resample(field, f_img, sitk.Transform(), sitk.sitkLinear, 0.0,
                                 sitk.sitkVectorFloat64, True)
        demons.SetNumberOfIterations(int(n_it))
        field = demons.Execute(f_img, m_img, init)
        per_level.append({"shrink": shrink, "iterations": int(demons.GetElapsedIterations()),
                          "rms_change": float(demons.GetRMSChange()),
                          "metric": float(demons.GetMetric())})
        _log.info("demons (%s) level %s: %d iterations, RMS change %.3g cm, metric %.4g",
                  variant, shrink, per_level[-1]["iterations"], per_level[-1]["rms_change"],
                  per_level[-1]["metric"])
    field = sitk.Cast(field, sitk.sitkVectorFloat64)
    seconds = time.perf_counter() - t0
    name = "demons" if variant == "thirion" else f"demons-{variant}"
    return Registration(
        name=name, seconds=seconds, forward_field=field,
        parameters={"library": f"SimpleITK {sitk.Version.VersionString()}",
                    "filter": DEMONS_VARIANTS[variant], "sigma_voxels": float(sigma_voxels),
                    "levels": levels, "iterations": iterations, "per_level": per_level,
                    "roi": None if roi is None else [np.asarray(b, float).tolist() for b in roi],
                    "grid_size": list(fixed.GetSize()), "spacing_cm": list(fixed.GetSpacing()),
                    "histogram_matching": histogram_matching,
                    "max_rms_change": float(max_rms_change)})
