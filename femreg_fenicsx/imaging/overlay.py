"""PNG overlays like the paper's Fig. 8: axial and sagittal slices through an organ, the moving
image before and after registration, the fixed day's segmentation contours in red and the
moving day's organ in blue.

Every image is a ``SimpleITK.Image`` in cm on one axis-aligned grid (the fixed image's): the
moving image and its labels resampled there before registration, the registered (warped)
moving image and its warped labels after. Slices are taken through a physical point (the
fixed organ's centroid by default) and drawn in physical units (cm) with equal aspect, so
the 0.3 cm slice spacing shows as it is.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from femreg_fenicsx.exceptions import ImageError

__all__ = ["fig8_overlay", "label_centroid"]


def _array(img) -> np.ndarray:
    import SimpleITK as sitk  # noqa: PLC0415

    return np.transpose(sitk.GetArrayFromImage(img), (2, 1, 0))  # (x, y, z)


def _axis_aligned(img, what: str) -> None:
    if not np.allclose(np.asarray(img.GetDirection()).reshape(3, 3), np.eye(3), atol=1e-9):
        raise ImageError(f"overlay: {what} has a rotated direction {img.GetDirection()}; "
                         "resample it onto an axis-aligned grid first")


def label_centroid(labels, value: int) -> np.ndarray:
    """Physical centroid (cm) of the voxels of ``labels`` equal to ``value``."""
    a = _array(labels)
    idx = np.argwhere(a == value)
    if len(idx) == 0:
        raise ImageError(f"overlay: label {value} is empty")
    c = idx.mean(axis=0)
    return np.asarray(labels.TransformContinuousIndexToPhysicalPoint(c.tolist()))


def fig8_overlay(path: Path | str, *, before, after, fixed_labels, moving_labels,
                 warped_labels, organ: int, contour_labels: Sequence[int] | None = None,
                 center: Sequence[float] | None = None, half_width: float = 5.0,
                 window: tuple[float, float] = (-200.0, 300.0),
                 titles: Mapping[str, str] | None = None) -> Path:
    """Write a 2 × 2 PNG: axial (top) and sagittal (bottom) slices of the moving image before
    (left) and after (right) registration. Red: contours of the fixed labels (every value in
    ``contour_labels``, default all non-zero values); blue: the moving organ (``organ``) —
    as it was before, and warped after.

    Args:
        path: PNG file to write.
        before: The moving image on the fixed grid, before registration.
        after: The registered moving image (warped into the fixed frame).
        fixed_labels, moving_labels, warped_labels: Label images on the same grid.
        organ: Label value of the organ (the prostate).
        center: Physical point (cm) the slices pass through (default: the fixed organ's
            centroid).
        half_width: Half the field of view around ``center``, in cm.
        window: Intensity window (HU-like).
    """
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    imgs = {"before": before, "after": after, "fixed labels": fixed_labels,
            "moving labels": moving_labels, "warped labels": warped_labels}
    ref = fixed_labels
    for what, img in imgs.items():
        _axis_aligned(img, what)
        if (img.GetSize() != ref.GetSize()
                or not np.allclose(img.GetSpacing(), ref.GetSpacing(), rtol=1e-9)
                or not np.allclose(img.GetOrigin(), ref.GetOrigin(), atol=1e-9)):
            raise ImageError(f"overlay: {what} is not on the fixed labels' grid")
    arr = {k: _array(v) for k, v in imgs.items()}
    c = np.asarray(center if center is not None else label_centroid(fixed_labels, organ), float)
    o, h, n = np.asarray(ref.GetOrigin()), np.asarray(ref.GetSpacing()), np.asarray(ref.GetSize())
    ijk = np.clip(np.rint((c - o) / h).astype(int), 0, n - 1)
    coords = [o[d] + h[d] * np.arange(n[d]) for d in range(3)]
    values = contour_labels if contour_labels is not None else sorted(
        int(v) for v in np.unique(arr["fixed labels"]) if v != 0)
    titles = dict(titles or {})
    fig, axes = plt.subplots(2, 2, figsize=(10, 9))
    views = (("axial", 2, (0, 1), "x (cm)", "y (cm)"), ("sagittal", 0, (1, 2), "y (cm)", "z (cm)"))
    for row, (view, cut, (a, b), xl, yl) in enumerate(views):
        sl = [slice(None)] * 3
        sl[cut] = ijk[cut]
        for col, (key, organ_key) in enumerate((("before", "moving labels"),
                                                ("after", "warped labels"))):
            ax = axes[row, col]
            img = arr[key][tuple(sl)].T  # rows: axis b, columns: axis a
            X, Y = coords[a], coords[b]
            ax.imshow(img, cmap="gray", vmin=window[0], vmax=window[1], origin="lower",
                      extent=(X[0] - h[a] / 2, X[-1] + h[a] / 2, Y[0] - h[b] / 2, Y[-1] + h[b] / 2),
                      interpolation="nearest")
            fixed = arr["fixed labels"][tuple(sl)].T
            for v in values:
                m = (fixed == v).astype(float)
                if m.any() and not m.all():
                    ax.contour(X, Y, m, levels=[0.5], colors="red", linewidths=1.0)
            m = (arr[organ_key][tuple(sl)].T == organ).astype(float)
            if m.any():
                ax.contour(X, Y, m, levels=[0.5], colors="deepskyblue", linewidths=1.2)
            ax.set_xlim(c[a] - half_width, c[a] + half_width)
            ax.set_ylim(c[b] - half_width, c[b] + half_width)
            ax.set_aspect("equal")
            ax.set_xlabel(xl)
            ax.set_ylabel(yl)
            ax.set_title(titles.get(f"{view} {key}", f"{view}, {key} registration"))
    fig.suptitle("red: fixed-day segmentation; blue: moving-day organ")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
