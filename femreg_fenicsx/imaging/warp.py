"""Displacement fields on image grids: extension, inversion, pull-back, point mapping.

Convention (CONVENTIONS.md): u is the **forward** field on the planning (moving) day: a
material point X of the planning day is at x = X + u(X) on the treatment (fixed) day. Its
inverse v is defined on the treatment-day grid by X(x) = x + v(x), so that
v(x) + u(x + v(x)) = 0. The treatment-day image is the planning-day image pulled back:
I_fixed(x) = I_moving(x + v(x)).

Units and frames: lengths (coordinates, displacements, spacing, smoothing scales) in cm, the
world frame of the images (SimpleITK physical frame = FEM mesh frame). Numpy fields are
indexed (i, j, k, component) = (x, y, z, c); field images are SimpleITK VectorFloat64 images
whose components are the world-frame (x, y, z) displacement, the type
``sitk.DisplacementFieldTransform`` needs. Note: ``DisplacementFieldTransform(img)`` takes
``img``'s buffer (leaves it empty); the functions here always pass it a copy.

SimpleITK does the inversion and the resampling, scipy.ndimage the trilinear sampling and
the distance transform; the extension's Jacobi sweeps are numpy. Nothing is collective.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from femreg_fenicsx.exceptions import ImageError
from femreg_fenicsx.imaging.io import array_xyz, image_like, physical_points, physical_to_index

__all__ = ["extend_field", "field_image", "inversion_residual", "invert_field", "map_points",
           "pull_back", "transform_of"]

log = logging.getLogger(__name__)

_INTERPOLATORS = {"linear": sitk.sitkLinear, "nearest": sitk.sitkNearestNeighbor,
                  "bspline": sitk.sitkBSpline}


def _down2(a: np.ndarray) -> np.ndarray:
    """2×2×2 block mean of the first three axes (edge-replicated to even sizes)."""
    pad = [(0, n % 2) for n in a.shape[:3]] + [(0, 0)] * (a.ndim - 3)
    a = np.pad(a, pad, mode="edge")
    nx, ny, nz = (n // 2 for n in a.shape[:3])
    return a.reshape((nx, 2, ny, 2, nz, 2) + a.shape[3:]).mean(axis=(1, 3, 5))


def _up2(a: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Linear upsampling by 2 (cell-aligned with :func:`_down2`), cropped to ``shape``."""
    out = [ndimage.zoom(a[..., c], 2, order=1, mode="nearest", grid_mode=True)
           for c in range(a.shape[-1])]
    return np.stack(out, axis=-1)[: shape[0], : shape[1], : shape[2]]


def _jacobi(u: np.ndarray, known: np.ndarray, spacing: np.ndarray, sweeps: int) -> np.ndarray:
    """``sweeps`` Jacobi sweeps of the 7-point Laplacian (weights 1/h² per axis, so physical
    distances count, not voxels) on the voxels not ``known``; zero-flux (edge-replicated) grid
    faces. ``u`` (nx, ny, nz, c) float32; returns the relaxed copy."""
    free = ~known
    if sweeps <= 0 or not free.any():
        return u
    w = 1.0 / np.asarray(spacing, float) ** 2
    w = (w / (2.0 * w.sum())).astype(np.float32)
    p = np.pad(np.moveaxis(u, -1, 0), ((0, 0), (1, 1), (1, 1), (1, 1)), mode="edge")
    inner = p[:, 1:-1, 1:-1, 1:-1]
    acc, tmp = np.empty_like(inner), np.empty_like(inner)
    where = np.broadcast_to(free, inner.shape)
    for _ in range(sweeps):
        np.add(p[:, :-2, 1:-1, 1:-1], p[:, 2:, 1:-1, 1:-1], out=acc)
        acc *= w[0]
        np.add(p[:, 1:-1, :-2, 1:-1], p[:, 1:-1, 2:, 1:-1], out=tmp)
        tmp *= w[1]
        acc += tmp
        np.add(p[:, 1:-1, 1:-1, :-2], p[:, 1:-1, 1:-1, 2:], out=tmp)
        tmp *= w[2]
        acc += tmp
        np.copyto(inner, acc, where=where)
        p[:, 0], p[:, -1] = p[:, 1], p[:, -2]  # ghost layers: zero flux
        p[:, :, 0], p[:, :, -1] = p[:, :, 1], p[:, :, -2]
        p[:, :, :, 0], p[:, :, :, -1] = p[:, :, :, 1], p[:, :, :, -2]
    return np.ascontiguousarray(np.moveaxis(inner, 0, -1))


def extend_field(field_xyz3: np.ndarray, known_mask: np.ndarray | None,
                 spacing: Sequence[float], *, fixed_mask: np.ndarray | None = None,
                 relax_iterations: int = 20) -> np.ndarray:
    """Extend a displacement known on part of a grid (e.g. inside the FEM mesh) to the whole
    grid, smoothly: an approximately **harmonic** extension (Laplace's equation on the unknown
    voxels, the known and fixed voxels as Dirichlet data, zero flux through the grid's faces).

    So the extension is continuous with the known values across the known region's edge,
    smooth (harmonic) inside the unknown region and bounded by the known values (maximum
    principle): no overshoot, no pull towards the known region's mean.

    Solved coarse to fine (cascadic multigrid): the known data are block-averaged down by 2
    per level until the grid is at most 16 voxels wide; a coarse voxel is data where its block
    holds data, its value the mean over the block's data voxels on the data's edge (those with
    an unknown neighbour), so the coarse levels see the edge values the extension continues. The coarsest level starts from the nearest known value (SciPy's
    Euclidean distance transform in cm) and relaxes 200 Jacobi sweeps; every finer level
    starts from the upsampled coarser solution and relaxes ``relax_iterations`` sweeps. The
    Laplacian weighs the axes by 1/h², h the level's voxel size in cm, so anisotropic voxels
    are handled in physical units. Not collective.

    Args:
        field_xyz3: (nx, ny, nz, 3) displacement in cm; values outside ``known_mask`` ignored
            (they may be NaN).
        known_mask: (nx, ny, nz) bool, where the field is known (kept exactly); None: where
            all three components are finite (unknown voxels marked NaN).
        spacing: voxel size (cm) along i, j, k.
        fixed_mask: (nx, ny, nz) bool where the displacement is zero (bone); it wins over
            ``known_mask`` and acts as known data (zero) for the extension.
        relax_iterations: Jacobi sweeps on every level but the coarsest.

    Returns:
        The extended field, (nx, ny, nz, 3) float64, cm; known voxels bit-identical to the
        input, fixed voxels exactly 0.

    Raises:
        ImageError: mismatched shapes, non-finite known values, or nothing known at all.
    """
    f = np.asarray(field_xyz3, float)
    if f.ndim == 4 and known_mask is None:
        known_mask = np.all(np.isfinite(f), axis=-1)
    known = np.asarray(known_mask, bool)
    if f.ndim != 4 or f.shape[-1] != 3 or known.shape != f.shape[:3]:
        raise ImageError(f"extend_field: field {f.shape} and mask {known.shape} must be "
                         "(nx, ny, nz, 3) and (nx, ny, nz)")
    fixed = np.zeros_like(known) if fixed_mask is None else np.asarray(fixed_mask, bool)
    if fixed.shape != known.shape:
        raise ImageError(f"extend_field: fixed_mask {fixed.shape} must be {known.shape}")
    sp = np.asarray(spacing, float)
    if sp.shape != (3,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise ImageError(f"extend_field: spacing must be three positive lengths, got {sp}")
    known = known & ~fixed
    data = known | fixed
    if not data.any():
        raise ImageError("extend_field: nothing is known (known_mask and fixed_mask empty)")
    if not np.all(np.isfinite(f[known])):
        raise ImageError("extend_field: non-finite displacement inside known_mask")
    # The extension depends on the data only through their edge layer (data voxels with an
    # unknown neighbour): coarse levels take their values from it, so that block means do not
    # pull the coarse solution towards the data's interior values.
    vals0 = np.where(known[..., None], f, 0.0).astype(np.float32)
    edge = data & ~ndimage.binary_erosion(data, border_value=1)
    nw = np.concatenate([vals0 * edge[..., None], edge[..., None], vals0, data[..., None]],
                        axis=-1).astype(np.float32)
    levels = [nw]
    while max(levels[-1].shape[:3]) > 16:
        levels.append(_down2(levels[-1]))
    est = None
    for depth in range(len(levels) - 1, -1, -1):
        lev = levels[depth]
        h = sp * 2.0**depth
        if depth == 0:
            lev_known, vals = data, vals0
        else:
            We, Wd = lev[..., 3], lev[..., 7]
            lev_known = Wd > 0
            vals = np.where((We > 0)[..., None], lev[..., :3] / np.maximum(We, 1e-30)[..., None],
                            lev[..., 4:7] / np.maximum(Wd, 1e-30)[..., None])
        if est is None:  # coarsest: nearest known value, then relax
            _, idx = ndimage.distance_transform_edt(~lev_known, sampling=h, return_indices=True)
            est = np.ascontiguousarray(vals[tuple(idx)], dtype=np.float32)
            sweeps = 200
        else:
            est = _up2(est, lev.shape[:3]).astype(np.float32)
            sweeps = int(relax_iterations)
        est[lev_known] = vals[lev_known]
        est = _jacobi(est, lev_known, h, sweeps)
    out = est.astype(float)
    out[known] = f[known]
    out[fixed] = 0.0
    return out


def field_image(values: np.ndarray, reference: sitk.Image) -> sitk.Image:
    """A VectorFloat64 displacement-field image on ``reference``'s grid from an
    (nx, ny, nz, 3) array of world-frame displacements in cm."""
    v = np.asarray(values, np.float64)
    if v.ndim != 4 or v.shape[-1] != 3:
        raise ImageError(f"field_image: expected (nx, ny, nz, 3), got {v.shape}")
    return image_like(reference, v, vector=True)


def _as_field(img: sitk.Image, what: str) -> sitk.Image:
    if img.GetDimension() != 3 or img.GetNumberOfComponentsPerPixel() != 3:
        raise ImageError(f"{what}: a 3D image with 3 components per voxel is expected, got "
                         f"{img.GetDimension()}D with {img.GetNumberOfComponentsPerPixel()}")
    return sitk.Cast(img, sitk.sitkVectorFloat64)


def transform_of(field_img: sitk.Image) -> sitk.DisplacementFieldTransform:
    """``x ↦ x + d(x)`` (trilinear in d, zero displacement outside the grid) from a field
    image, built on a copy (the transform would empty its argument)."""
    return sitk.DisplacementFieldTransform(sitk.Image(_as_field(field_img, "field")))


def _sampler(field: sitk.Image):
    """``points (N, 3) cm ↦ field values (N, c)``: trilinear, constant extrapolation beyond
    the grid (scipy.ndimage.map_coordinates, mode "nearest"); the array is extracted once."""
    a = array_xyz(field)
    comps = [np.ascontiguousarray(a[..., c]) for c in range(a.shape[-1])]

    def sample(points: np.ndarray) -> np.ndarray:
        idx = physical_to_index(field, points).T
        return np.stack([ndimage.map_coordinates(ac, idx, order=1, mode="nearest")
                         for ac in comps], axis=1)

    return sample


def _sample(field: sitk.Image, points: np.ndarray) -> np.ndarray:
    """A field image sampled trilinearly at physical points (N, 3) (cm), constant
    extrapolation beyond the grid."""
    return _sampler(field)(points)


def _inverse_residual_vectors(u: sitk.Image, v: sitk.Image) -> np.ndarray:
    x = physical_points(v)
    vv = array_xyz(v).reshape(-1, 3)
    return vv + _sample(u, x + vv)


def inversion_residual(forward: sitk.Image, inverse: sitk.Image) -> np.ndarray:
    """|v(x) + u(x + v(x))| (cm) at every voxel x of the inverse's grid, (nx, ny, nz); u is
    sampled trilinearly, held constant beyond its grid."""
    u = _as_field(forward, "forward field")
    v = _as_field(inverse, "inverse field")
    r = _inverse_residual_vectors(u, v)
    return np.linalg.norm(r, axis=1).reshape(tuple(v.GetSize()))


def invert_field(forward_field_img: sitk.Image, *, max_iterations: int = 20,
                 tolerance: float = 1e-6, enforce_boundary: bool = False,
                 polish_iterations: int = 50) -> tuple[sitk.Image, float]:
    """The inverse displacement field v of the forward field u, on the same grid.

    SimpleITK's InvertDisplacementFieldImageFilter (fixed-point iteration v ← -u∘(id + v)).
    Its interpolation of u stops at the grid's faces, which leaves the outer one or two voxel
    layers unconverged (residual up to |u| there, so its own max-error stopping test never
    fires and it runs ``max_iterations``); the voxels left with a residual > ``tolerance``
    get up to ``polish_iterations`` more sweeps of the same fixed-point update with u sampled
    trilinearly and held constant beyond the grid. The iteration contracts when |∇u| < 1
    (measured: interior residual 6e-3, 3e-4, 6e-7 cm after 5, 10, 20 ITK iterations for
    |∇u| = 0.16). Cost: 16–25 s for 360 × 240 × 50 voxels (the paper's grid over a 36 × 24 ×
    15 cm body) on 2 shared cores, max residual 1e-6 cm for |∇u| = 0.28; 1.5 GB peak.

    Args:
        forward_field_img: u, a 3-component image (cm, world frame).
        max_iterations: the ITK filter's iteration cap.
        tolerance: target residual (cm) of the polish sweeps; also passed to the filter as
            its max-error threshold (its own voxel-scaled unit), the mean threshold a tenth.
        enforce_boundary: the filter's option forcing v = 0 on the grid's faces (then the
            polish sweeps undo it where u ≠ 0 there).
        polish_iterations: fixed-point sweeps on the voxels left above ``tolerance``.

    Returns:
        ``(v, max_residual)``: v a VectorFloat64 image (cm) on u's grid, and the largest
        residual |v(x) + u(x + v(x))| (cm) over the grid (logged).

    Raises:
        ImageError: not a 3D 3-component image.
    """
    u = _as_field(forward_field_img, "invert_field")
    f = sitk.InvertDisplacementFieldImageFilter()
    f.SetMaximumNumberOfIterations(int(max_iterations))
    f.SetMaxErrorToleranceThreshold(float(tolerance))
    f.SetMeanErrorToleranceThreshold(float(tolerance) / 10)
    f.SetEnforceBoundaryCondition(bool(enforce_boundary))
    v = f.Execute(u)
    v.CopyInformation(u)
    r = _inverse_residual_vectors(u, v)
    rn = np.linalg.norm(r, axis=1)
    bad = np.flatnonzero(rn > tolerance)
    n_bad = bad.size
    if bad.size and polish_iterations:
        x = physical_points(v)[bad]
        vv = array_xyz(v).reshape(-1, 3)
        vb = vv[bad]
        su = _sampler(u)
        rb = rn[bad]
        for _ in range(polish_iterations):
            vb = -su(x + vb)
            rb = np.linalg.norm(vb + su(x + vb), axis=1)
            if rb.max() <= tolerance:
                break
        vv[bad] = vb
        v = field_image(vv.reshape(tuple(u.GetSize()) + (3,)), u)
        rn[bad] = rb
    rmax = float(rn.max())
    log.info("field inverted: max residual |v + u(x+v)| = %.3g cm (%d voxels polished)",
             rmax, n_bad)
    return v, rmax


def pull_back(image: sitk.Image, forward_field_img: sitk.Image, *,
              interpolator: str = "linear", default: float = 0.0,
              inverse: sitk.Image | None = None) -> sitk.Image:
    """The image in the other day's frame: out(x) = image(x + v(x)), v the inverse of the
    forward field u (X ↦ X + u(X)). With u the planning → treatment field and ``image`` the
    planning-day image, ``out`` is the treatment-day image on u's grid.

    Args:
        image: the image to warp (cm, world frame); any grid.
        forward_field_img: u (cm), whose grid is the output grid.
        interpolator: "linear" for intensities, "nearest" for label images, "bspline".
        default: value where x + v(x) falls outside ``image`` (e.g. -1000 for CT air, 0 for
            labels).
        inverse: v when already computed (:func:`invert_field`), to warp several images
            through one inversion.

    Returns:
        The pulled-back image, same pixel type as ``image``, on u's grid.

    Raises:
        ImageError: unknown interpolator, or not a 3D vector field.
    """
    if interpolator not in _INTERPOLATORS:
        raise ImageError(f"pull_back: interpolator {interpolator!r}: expected one of "
                         f"{sorted(_INTERPOLATORS)}")
    u = _as_field(forward_field_img, "pull_back forward field")
    v = invert_field(u)[0] if inverse is None else _as_field(inverse, "pull_back inverse")
    return sitk.Resample(image, u, transform_of(v), _INTERPOLATORS[interpolator],
                         float(default), image.GetPixelID())


def map_points(points: np.ndarray, forward_field_img: sitk.Image) -> np.ndarray:
    """Points carried by the forward field: x = X + u(X), u trilinear on its grid.

    Args:
        points: (N, 3) planning-day positions X (cm, world frame), e.g. landmark centres.
        forward_field_img: u (cm).

    Returns:
        (N, 3) treatment-day positions (cm).

    Raises:
        ImageError: a point outside the field's grid (named by its row).
    """
    u = _as_field(forward_field_img, "map_points field")
    P = np.atleast_2d(np.asarray(points, float))
    if P.shape[1] != 3:
        raise ImageError(f"map_points: points must be (N, 3), got {P.shape}")
    idx = physical_to_index(u, P)
    size = np.asarray(u.GetSize())
    out = np.any((idx < -1e-9) | (idx > size - 1 + 1e-9), axis=1)
    if out.any():
        raise ImageError(f"map_points: points {np.flatnonzero(out).tolist()} lie outside the "
                         f"field's grid (continuous indices {idx[out].round(2).tolist()})")
    return P + _sample(u, P)
