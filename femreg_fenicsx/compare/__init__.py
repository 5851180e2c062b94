"""The methods we are measured against: thin wrappers around SimpleITK (Demons, B-spline).

Nothing here imports dolfinx, petsc4py or mpi4py, and nothing is collective: call it on one
rank (rank 0) with images in memory (:class:`SimpleITK.Image`, origin and spacing in **cm**,
any direction).

**Which image is which.** Our displacement convention is the forward field on the planning day:
a material point X of the planning-day image is at x = X + u(X) on the treatment day, so the
treatment-day image is I_treat(x) = I_plan(X(x)). SimpleITK's registrations return a field d on
the *fixed* image's grid that maps a fixed-grid point p to p + d(p) in the *moving* image. So
every function here registers with **fixed = planning image, moving = treatment image**, and
the field it returns *is* our forward displacement u, sampled on (a crop of) the planning
grid. (This is the reverse of the FEM side's naming, where the planning day is the "moving"
configuration; the functions here therefore name their arguments ``planning`` and
``treatment``, never fixed/moving.)

Every method returns a :class:`Registration`: its name, wall time, the forward field as a
SimpleITK vector image in the world frame, the parameters used, and ``map_points`` (trilinear
on that field) to send planning-day points to their treatment-day positions.

**Speed.** Register in a region of interest around the prostate (``roi=box_around(organ
points, 4.0)``): on a 360 × 240 × 50 image at 0.1 × 0.1 × 0.3 cm the ±4 cm box is 122 × 112 × 38
voxels, where the defaults took 7–10 s (Demons) and 50–65 s (B-spline) on this project's
2-core machine under a load of 4–6 (measured December 2026, SimpleITK 2.6.0). The B-spline
cost is set by ``max_samples`` × iterations × control points, hardly by the image size.

**Which tools.** Both methods are SimpleITK (installed with the imaging extras); elastix is
not needed: PyPI's ``itk-elastix`` 0.25.4 resolves (pip's dry run) with seven ITK 5.4.7
wheels for the same B-spline/Mattes/L-BFGS-B family.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from femreg_fenicsx.exceptions import ImageError

_log = logging.getLogger(__name__)


def _sitk():
    try:
        import SimpleITK as sitk
    except ImportError as exc:  # pragma: no cover - SimpleITK is installed by `make`
        raise ImportError("femreg_fenicsx.compare needs SimpleITK (pip install SimpleITK)") from exc
    return sitk


def physical_to_index(image, points) -> np.ndarray:
    """Continuous (i, j, k) = (x, y, z) indices of physical points in an image, vectorised.

    Args:
        image: a 3D SimpleITK image (origin and spacing in cm, any direction).
        points: (n, 3) world-frame points (cm).

    Returns:
        (n, 3) continuous indices, index 0 at the first voxel's centre (ITK's convention).
    """
    P = np.atleast_2d(np.asarray(points, dtype=float))
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got shape {np.shape(points)}")
    D = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
    o = np.asarray(image.GetOrigin(), dtype=float)
    s = np.asarray(image.GetSpacing(), dtype=float)
    # x = o + D diag(s) idx  =>  idx = diag(1/s) D^T (x - o)  (D orthonormal)
    return ((P - o) @ D) / s


def index_to_physical(image, index) -> np.ndarray:
    """World-frame points (cm) of (n, 3) continuous (i, j, k) indices, vectorised."""
    I = np.atleast_2d(np.asarray(index, dtype=float))
    D = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
    o = np.asarray(image.GetOrigin(), dtype=float)
    s = np.asarray(image.GetSpacing(), dtype=float)
    return o + (I * s) @ D.T


def box_around(points, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned world-frame box (lower, upper) of points, grown by ``margin`` cm."""
    P = np.atleast_2d(np.asarray(points, dtype=float))
    if P.size == 0 or P.shape[1] != 3:
        raise ValueError(f"points must be a non-empty (n, 3) array, got shape {P.shape}")
    return P.min(axis=0) - margin, P.max(axis=0) + margin


def crop_to_box(image, box):
    """The sub-image of ``image`` covering a world-frame box, physical frame kept.

    Args:
        image: a 3D SimpleITK image.
        box: (lower, upper) corners in the world frame (cm); with a rotated direction the crop
            is the index-aligned bounding box of the box's 8 corners, clamped to the image.

    Returns:
        The cropped image (same spacing and direction, shifted origin), a view's copy.

    Raises:
        ImageError: the box does not overlap the image.
    """
    lo, hi = (np.asarray(b, dtype=float).reshape(3) for b in box)
    if np.any(hi <= lo):
        raise ImageError(f"region of interest: upper corner {hi} not above lower corner {lo}")
    corners = np.array([[(lo, hi)[a][0], (lo, hi)[b][1], (lo, hi)[c][2]]
                        for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    idx = physical_to_index(image, corners)
    size = np.asarray(image.GetSize())
    i0 = np.clip(np.floor(idx.min(axis=0)).astype(int), 0, size)
    i1 = np.clip(np.ceil(idx.max(axis=0)).astype(int) + 1, 0, size)
    if np.any(i1 - i0 < 2):
        raise ImageError(f"region of interest {lo.tolist()}..{hi.tolist()} cm does not overlap the "
                         f"image (origin {image.GetOrigin()}, size {image.GetSize()}, spacing "
                         f"{image.GetSpacing()} cm)")
    return image[int(i0[0]):int(i1[0]), int(i0[1]):int(i1[1]), int(i0[2]):int(i1[2])]


def check_pair(planning, treatment) -> None:
    """Refuse an image pair that cannot be registered (not 3D scalar, or not overlapping).

    Not collective.

    Raises:
        ImageError: naming the image (planning/treatment) and what is wrong.
    """
    for name, im in (("planning", planning), ("treatment", treatment)):
        if not hasattr(im, "GetDimension"):
            raise ImageError(f"{name} image: expected a SimpleITK.Image, got {type(im).__name__}")
        if im.GetDimension() != 3 or im.GetNumberOfComponentsPerPixel() != 1:
            raise ImageError(f"{name} image: expected a 3D scalar image, got dimension "
                             f"{im.GetDimension()} with {im.GetNumberOfComponentsPerPixel()} "
                             "components")
    extent = []
    for im in (planning, treatment):
        # the voxels' outer faces (half a voxel beyond the corner centres), so one-slice
        # images still have an extent
        n = np.asarray(im.GetSize()) - 0.5
        corners = np.array([[a, b, c] for a in (-0.5, n[0]) for b in (-0.5, n[1])
                            for c in (-0.5, n[2])])
        x = index_to_physical(im, corners)
        extent.append((x.min(axis=0), x.max(axis=0)))
    lo = np.maximum(extent[0][0], extent[1][0])
    hi = np.minimum(extent[0][1], extent[1][1])
    if np.any(hi <= lo):
        raise ImageError("planning and treatment images do not overlap in the world frame "
                         f"(planning {extent[0][0]}..{extent[0][1]}, treatment {extent[1][0]}.."
                         f"{extent[1][1]} cm): same frame and units (cm) expected")


def prepare_pair(planning, treatment, *, roi=None, histogram_matching: bool = True):
    """Float32 planning image (cropped to ``roi``) and the treatment image on its grid.

    The treatment image is resampled (linear, identity transform) onto the planning crop's grid
    so both share one grid, then histogram-matched to the planning image (ITK's
    HistogramMatchingImageFilter, 1024 levels, 7 match points, threshold at the mean intensity:
    the usual set-up for CT pairs). Returns (planning_crop, treatment_on_crop).
    """
    sitk = _sitk()
    check_pair(planning, treatment)
    fixed = sitk.Cast(planning, sitk.sitkFloat32)
    if roi is not None:
        fixed = crop_to_box(fixed, roi)
    moving = sitk.Resample(sitk.Cast(treatment, sitk.sitkFloat32), fixed, sitk.Transform(),
                           sitk.sitkLinear, float(np.min(sitk.GetArrayViewFromImage(treatment))),
                           sitk.sitkFloat32)
    if histogram_matching:
        moving = sitk.HistogramMatching(moving, fixed, numberOfHistogramLevels=1024,
                                        numberOfMatchPoints=7, thresholdAtMeanIntensity=True)
    return fixed, moving


@dataclass(kw_only=True)
class Registration:
    """One registration's result, the forward displacement on the planning grid.

    Attributes:
        name: the method ("demons", "bspline", ...).
        seconds: wall time of the registration itself (s), pre-processing included.
        forward_field: SimpleITK vector image (sitkVectorFloat64, 3 components, world-frame
            vectors in cm) on the planning image's grid or its region-of-interest crop (origin,
            spacing and direction of the planning image, so it is defined in the world frame):
            the planning-day point X is at X + d(X) on the treatment day. It was obtained with
            fixed = planning image and moving = treatment image, so SimpleITK's field *is* the
            forward displacement (see the module docstring).
        parameters: everything that determined the result (iterations, smoothing, levels, ...).
    """

    name: str
    seconds: float
    forward_field: Any
    parameters: dict = field(default_factory=dict)

    def field_array(self) -> np.ndarray:
        """The forward field as an (nx, ny, nz, 3) numpy array (cm, world-frame vectors)."""
        sitk = _sitk()
        return np.transpose(sitk.GetArrayFromImage(self.forward_field), (2, 1, 0, 3))

    def displacement_at(self, points, *, outside: str = "raise") -> np.ndarray:
        """Trilinear interpolation of the forward field at world-frame points, vectorised.

        Args:
            points: (n, 3) planning-day points (cm, world frame).
            outside: what to do with points outside the field's grid (e.g. outside the region
                of interest): ``"raise"`` an :class:`ImageError`, or ``"identity"`` (zero
                displacement there, ITK's DisplacementFieldTransform behaviour).

        Returns:
            (n, 3) displacements d(X) in cm.
        """
        if outside not in ("raise", "identity"):
            raise ValueError(f"outside must be 'raise' or 'identity', got {outside!r}")
        idx = physical_to_index(self.forward_field, points)
        size = np.asarray(self.forward_field.GetSize())
        out = np.any((idx < -1e-9) | (idx > size - 1 + 1e-9), axis=1)
        if out.any() and outside == "raise":
            raise ImageError(f"{self.name}: {int(out.sum())} of {len(idx)} points lie outside the "
                             f"registered field's grid (origin {self.forward_field.GetOrigin()}, "
                             f"size {tuple(size)}); enlarge the region of interest")
        arr = self.field_array()
        d = np.stack([ndimage.map_coordinates(arr[..., c], idx.T, order=1, mode="nearest")
                      for c in range(3)], axis=1)
        d[out] = 0.0
        return d

    def map_points(self, points, *, outside: str = "raise") -> np.ndarray:
        """Treatment-day positions X + d(X) of planning-day points X: (n, 3), cm, world frame.

        d is interpolated trilinearly on :attr:`forward_field` (see :meth:`displacement_at`).
        """
        P = np.atleast_2d(np.asarray(points, dtype=float))
        return P + self.displacement_at(P, outside=outside)

    def resample_treatment(self, treatment):
        """The treatment image pulled onto the field's grid, I_treat(X + d(X)) (linear).

        A good registration makes it look like the planning image on that grid.
        """
        sitk = _sitk()
        f = sitk.Cast(self.forward_field, sitk.sitkVectorFloat64)
        tx = sitk.DisplacementFieldTransform(sitk.Image(f))  # the transform empties its input
        return sitk.Resample(sitk.Cast(treatment, sitk.sitkFloat32), self.forward_field, tx,
                             sitk.sitkLinear, 0.0, sitk.sitkFloat32)


from femreg_fenicsx.compare.bspline import bspline_registration  # noqa: E402
from femreg_fenicsx.compare.demons import DEMONS_VARIANTS, demons_registration  # noqa: E402
from femreg_fenicsx.compare.landmarks import (  # noqa: E402
    landmark_centroid,
    landmark_errors,
    landmark_table_markdown,
)

__all__ = [
    "DEMONS_VARIANTS",
    "Registration",
    "box_around",
    "bspline_registration",
    "check_pair",
    "crop_to_box",
    "demons_registration",
    "index_to_physical",
    "landmark_centroid",
    "landmark_errors",
    "landmark_table_markdown",
    "physical_to_index",
    "prepare_pair",
]
