"""CT-like images from a label image: piecewise-constant Hounsfield-like intensities,
partial-volume blur, optional bright calcifications (landmarks), Gaussian noise.

Generic: any label names and values, any grid (origin, spacing, direction). Lengths in cm,
world frame (the label image's physical frame). Nothing here is collective.

Default intensities (HU-like, :data:`DEFAULT_INTENSITIES`; names are the phantom's labels,
``outside`` is label value 0):

==================  ======  ==========================================================
name                HU      meaning
==================  ======  ==========================================================
``outside``         -1000   air around the body (label 0)
``tissue``            40    soft tissue, fat/muscle average (the FEM reference material)
``prostate``          45    prostate gland (soft-tissue range 35–45, kept distinct)
``bladder``           30    bladder wall
``bladder_cavity``     5    urine
``rectum``            35    rectal wall
``rectum_cavity``   -900    rectal gas
``bone``             700    pelvic bone (cortical/trabecular average)
==================  ======  ==========================================================

Calcifications are balls of :data:`CALCIFICATION_HU` (1000 HU), anti-aliased by their exact
voxel coverage (8³ sub-samples per voxel), replacing the tissue intensity in proportion to the
covered fraction. The same ``seed`` gives the same noise whatever the calcifications, so an
image with calcifications and one without (``calcifications=()``) differ only near them.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from femreg_fenicsx.exceptions import ImageError
from femreg_fenicsx.imaging.io import affine, array_xyz, image_like, physical_to_index

__all__ = ["CALCIFICATION_HU", "DEFAULT_INTENSITIES", "calcification_coverage", "ct_image"]

log = logging.getLogger(__name__)

DEFAULT_INTENSITIES: dict[str, float] = {
    "outside": -1000.0, "tissue": 40.0, "prostate": 45.0, "bladder": 30.0,
    "bladder_cavity": 5.0, "rectum": 35.0, "rectum_cavity": -900.0, "bone": 700.0}
"""Hounsfield-like intensity per label name; ``outside`` is label value 0 (see module doc)."""

CALCIFICATION_HU = 1000.0
"""Intensity of a calcification (fully covered voxel, before blur and noise)."""

_SUB = 8  # sub-samples per voxel and axis for the calcification coverage


def _calcifications(calcifications) -> list[tuple[np.ndarray, float]]:
    out = []
    for n, entry in enumerate(calcifications):
        try:
            centre, radius = entry
            c = np.asarray(centre, float).reshape(3)
            r = float(radius)
        except (TypeError, ValueError) as e:
            raise ImageError(f"calcification {n}: expected (centre (x, y, z) cm, radius cm), "
                             f"got {entry!r}") from e
        if not np.all(np.isfinite(c)) or not (np.isfinite(r) and r > 0):
            raise ImageError(f"calcification {n}: centre {c.tolist()} must be finite and the "
                             f"radius {r} positive (cm)")
        out.append((c, r))
    return out


def calcification_coverage(reference: sitk.Image, centre: Sequence[float], radius: float
                           ) -> tuple[tuple[slice, slice, slice], np.ndarray] | None:
    """The fraction of each voxel of ``reference`` covered by the ball (centre, radius) (cm).

    Returns:
        ``(block, fraction)``: the (i, j, k) slices of the ball's bounding box in the grid and
        the covered fraction (float64 in [0, 1], estimated with 8³ sub-samples per voxel) on
        that block; None when the ball misses the grid.
    """
    A = affine(reference)
    sp = np.asarray(reference.GetSpacing(), float)
    size = np.asarray(reference.GetSize()[:3])
    c = np.asarray(centre, float)
    ic = physical_to_index(reference, c[None, :])[0]
    half = radius / sp + 1.0
    lo = np.maximum(np.floor(ic - half).astype(int), 0)
    hi = np.minimum(np.ceil(ic + half).astype(int), size - 1)
    if np.any(hi < lo):
        return None
    offs = (np.arange(_SUB) + 0.5) / _SUB - 0.5  # sub-sample offsets in voxel units
    axes = [np.add.outer(np.arange(lo[d], hi[d] + 1), offs).ravel() for d in range(3)]
    I, J, K = np.meshgrid(*axes, indexing="ij")
    idx = np.stack([I, J, K], axis=-1)
    pts = idx @ A[:3, :3].T + A[:3, 3]
    inside = (((pts - c) ** 2).sum(-1) <= radius * radius).astype(float)
    shape = tuple(int(h - l + 1) for l, h in zip(lo, hi, strict=True))
    frac = inside.reshape(shape[0], _SUB, shape[1], _SUB, shape[2], _SUB).mean(axis=(1, 3, 5))
    block = tuple(slice(int(l), int(h) + 1) for l, h in zip(lo, hi, strict=True))
    return block, frac


def ct_image(label_img: sitk.Image, labels: Mapping[str, int], *,
             intensities: Mapping[str, float] | None = None, noise_sd: float = 20.0,
             seed: int = 0, calcifications: Sequence = (), smooth_sigma: float = 0.05,
             calcification_hu: float = CALCIFICATION_HU) -> sitk.Image:
    """A CT-like image on the label image's grid.

    Steps: every voxel gets its label's intensity (label 0: ``intensities["outside"]``);
    calcification balls replace that intensity by ``calcification_hu`` in proportion to the
    voxel fraction they cover; a Gaussian blur of ``smooth_sigma`` cm (per axis, in physical
    units, so anisotropic voxels get ``smooth_sigma / spacing`` voxels) models the scanner's
    partial volume; white Gaussian noise of ``noise_sd`` is added (``numpy`` generator seeded
    with ``seed``, drawn independently of the calcifications).

    Args:
        label_img: an integer label image (cm, world frame), any grid.
        labels: label name → value (values > 0); every nonzero value in the image must be
            listed. Names are looked up in ``intensities``.
        intensities: name → intensity (HU-like); merged over :data:`DEFAULT_INTENSITIES`, so
            only the names that differ or are new need giving.
        noise_sd: standard deviation of the added noise (0: none).
        seed: the noise generator's seed (same seed, same noise).
        calcifications: a sequence of ``(centre (x, y, z) cm, radius cm)``; empty for an image
            without them.
        smooth_sigma: partial-volume blur (cm); 0 disables it.
        calcification_hu: intensity of a fully covered calcification voxel.

    Returns:
        A Float32 ``SimpleITK.Image`` with ``label_img``'s origin, spacing and direction.

    Raises:
        ImageError: a non-integer or non-3D label image, a label value present in the image but
        not in ``labels``, a label name without an intensity, a bad calcification entry or
        negative ``noise_sd``/``smooth_sigma``.
    """
    if label_img.GetDimension() != 3 or label_img.GetNumberOfComponentsPerPixel() != 1:
        raise ImageError(f"ct_image: a 3D scalar label image is expected, got "
                         f"{label_img.GetDimension()}D with "
                         f"{label_img.GetNumberOfComponentsPerPixel()} components")
    lab = array_xyz(label_img)
    if not np.issubdtype(lab.dtype, np.integer):
        raise ImageError(f"ct_image: the label image must have an integer pixel type, got "
                         f"{label_img.GetPixelIDTypeAsString()}")
    if noise_sd < 0 or smooth_sigma < 0:
        raise ImageError(f"ct_image: noise_sd ({noise_sd}) and smooth_sigma ({smooth_sigma} cm) "
                         "must be >= 0")
    table = dict(DEFAULT_INTENSITIES)
    table.update({str(k): float(v) for k, v in (intensities or {}).items()})
    by_value: dict[int, float] = {0: table["outside"]}
    for name, value in labels.items():
        if int(value) <= 0:
            raise ImageError(f"ct_image: label {name!r} has value {value}; values must be > 0 "
                             "(0 is outside)")
        if name not in table:
            raise ImageError(f"ct_image: label {name!r} has no intensity: pass "
                             f"intensities={{{name!r}: HU}} (known: {sorted(table)})")
        by_value[int(value)] = table[name]
    present = np.unique(lab)
    unknown = sorted(set(present.tolist()) - set(by_value))
    if unknown:
        raise ImageError(f"ct_image: label values {unknown} occur in the label image but not in "
                         f"labels {dict(labels)}")
    lut_vals = np.array(sorted(by_value))
    lut = np.array([by_value[v] for v in lut_vals])
    img = lut[np.searchsorted(lut_vals, lab)].astype(np.float64)

    for n, (c, r) in enumerate(_calcifications(calcifications)):
        got = calcification_coverage(label_img, c, r)
        if got is None:
            log.warning("calcification %d at %s cm lies outside the grid", n, c.tolist())
            continue
        block, frac = got
        img[block] = (1.0 - frac) * img[block] + frac * float(calcification_hu)
        log.debug("calcification %d: r = %.3g cm, %.3g voxels covered", n, r, frac.sum())

    if smooth_sigma > 0:
        sig = smooth_sigma / np.asarray(label_img.GetSpacing(), float)
        img = ndimage.gaussian_filter(img, sig, mode="nearest", truncate=4.0)
    if noise_sd > 0:
        rng = np.random.default_rng(seed)
        img += rng.normal(0.0, float(noise_sd), img.shape)
    return image_like(label_img, img.astype(np.float32))
