"""Closed triangle surfaces → a label image on a reference grid (VTK's scan conversion).

A voxel gets a label when its **centre** lies inside that label's closed surface; labels are
painted in the order given (later overrides earlier), so nested organs (a cavity inside a
wall inside the body) come out right when listed outside-in. Surfaces are in cm, world frame
(the reference image's physical frame); the reference may have any rotation.

The scan conversion is ``vtkPolyDataToImageStencil`` (exact point-in-polyhedron for voxel
centres by slicing the surface at each voxel row), restricted to each surface's bounding box.
Nothing here is collective.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping

import numpy as np
import SimpleITK as sitk

from femreg_fenicsx.exceptions import SegmentationError
from femreg_fenicsx.imaging.io import affine, image_like

__all__ = ["PHANTOM_LABELS", "check_closed", "label_image", "surface_mask"]

log = logging.getLogger(__name__)

PHANTOM_LABELS: dict[str, int] = {"tissue": 1, "prostate": 2, "bladder": 3, "rectum": 4,
                                  "bone": 5, "bladder_cavity": 6, "rectum_cavity": 7}
"""The phantom's label values (CONVENTIONS), also the default label map; 0 is outside."""


def _as_surface(name: str, surface) -> tuple[np.ndarray, np.ndarray]:
    try:
        V, F = surface
        V = np.asarray(V, float)
        F = np.asarray(F)
    except (TypeError, ValueError) as e:
        raise SegmentationError(f"surface {name!r}: expected (vertices (n, 3) cm, triangles "
                                f"(m, 3)), got {type(surface).__name__}") from e
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4 or not np.all(np.isfinite(V)):
        raise SegmentationError(f"surface {name!r}: vertices must be a finite (n >= 4, 3) "
                                f"array, got shape {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) < 4 or not np.issubdtype(F.dtype, np.integer):
        raise SegmentationError(f"surface {name!r}: triangles must be an integer (m >= 4, 3) "
                                f"array, got shape {F.shape}, dtype {F.dtype}")
    if F.min() < 0 or F.max() >= len(V):
        raise SegmentationError(f"surface {name!r}: triangle indices outside [0, {len(V)})")
    return V, F.astype(np.int64)


def check_closed(name: str, F: np.ndarray) -> None:
    """Raise SegmentationError unless every edge of the triangles ``F`` is shared by exactly
    two triangles (a closed, manifold-edged surface; orientation is not checked)."""
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    bad = int(np.count_nonzero(counts != 2))
    if bad:
        raise SegmentationError(f"surface {name!r} is not closed: {bad} edges are not shared by "
                                "exactly two triangles (a label needs a watertight surface)")


def surface_mask(V: np.ndarray, F: np.ndarray, reference: sitk.Image
                 ) -> tuple[tuple[slice, slice, slice], np.ndarray] | None:
    """Voxels of ``reference`` whose centres are inside the closed surface (V cm, F).

    Returns:
        ``(block, mask)``: ``block`` the (i, j, k) slices of the surface's bounding box in
        the grid, ``mask`` a bool array of that block's shape, indexed (i, j, k); or None when
        the surface's bounding box misses the grid.
    """
    import vtk
    from vtk.util import numpy_support as ns

    A = affine(reference)
    D = A[:3, :3] / np.asarray(reference.GetSpacing())[None, :]
    sp = np.asarray(reference.GetSpacing(), float)
    size = np.asarray(reference.GetSize()[:3])
    # the grid's own axis-aligned frame: q = D^T (p - origin); voxel (i,j,k) at q = sp * ijk
    Q = (np.asarray(V, float) - A[:3, 3]) @ D
    lo = np.maximum(np.floor(Q.min(axis=0) / sp).astype(int) - 1, 0)
    hi = np.minimum(np.ceil(Q.max(axis=0) / sp).astype(int) + 1, size - 1)
    if np.any(hi < lo):
        return None
    pts = vtk.vtkPoints()
    pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(Q), deep=True))
    cells = vtk.vtkCellArray()
    conn = np.ascontiguousarray(np.asarray(F, np.int64).ravel())
    offsets = np.arange(0, conn.size + 1, 3, dtype=np.int64)
    cells.SetData(ns.numpy_to_vtkIdTypeArray(offsets, deep=True),
                  ns.numpy_to_vtkIdTypeArray(conn, deep=True))
    poly = vtk.vtkPolyData()
    poly.SetPoints(pts)
    poly.SetPolys(cells)

    stencil = vtk.vtkPolyDataToImageStencil()
    stencil.SetInputData(poly)
    stencil.SetOutputOrigin(0.0, 0.0, 0.0)
    stencil.SetOutputSpacing(*sp.tolist())
    stencil.SetOutputWholeExtent(int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1]),
                                 int(lo[2]), int(hi[2]))
    stencil.SetTolerance(0.0)
    to_image = vtk.vtkImageStencilToImage()
    to_image.SetInputConnection(stencil.GetOutputPort())
    to_image.SetInsideValue(1)
    to_image.SetOutsideValue(0)
    to_image.SetOutputScalarTypeToUnsignedChar()
    to_image.Update()
    out = to_image.GetOutput()
    shape = hi - lo + 1
    m = ns.vtk_to_numpy(out.GetPointData().GetScalars()).reshape(shape[2], shape[1], shape[0])
    block = tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi, strict=True))
    return block, m.transpose(2, 1, 0).astype(bool)


def _order_items(surfaces: Mapping, order) -> list[tuple[str, int]]:
    if order is None:
        order = list(surfaces)
    if isinstance(order, Mapping):
        items = [(str(k), int(v)) for k, v in order.items()]
    else:
        items = []
        for entry in order:
            if isinstance(entry, str):
                if entry not in PHANTOM_LABELS:
                    raise SegmentationError(f"label {entry!r} has no value: give the order as "
                                            "a mapping name → value or (name, value) pairs")
                items.append((entry, PHANTOM_LABELS[entry]))
            else:
                name, value = entry
                items.append((str(name), int(value)))
    for name, value in items:
        if name not in surfaces:
            raise SegmentationError(f"label {name!r} is in the label order but has no surface "
                                    f"(surfaces given: {sorted(surfaces)})")
        if not 0 < value < 65536:
            raise SegmentationError(f"label {name!r}: value {value} outside 1..65535")
    return items


def label_image(surfaces: Mapping[str, tuple[np.ndarray, np.ndarray]], reference: sitk.Image,
                order: Mapping[str, int] | Iterable | None = None) -> sitk.Image:
    """Paint closed surfaces into a label image on the reference grid.

    Args:
        surfaces: label name → (vertices (n, 3) in cm, world frame; triangles (m, 3)). Each
            must be closed (every edge shared by two triangles); orientation does not matter.
        reference: the grid (origin, spacing, direction, size; values ignored).
        order: the label map in painting order, later overriding earlier: a mapping
            name → value, a sequence of (name, value) pairs, or of names (values from
            :data:`PHANTOM_LABELS`); None paints ``surfaces`` in dict order with
            PHANTOM_LABELS values. Surfaces not named in ``order`` are not painted.

    Returns:
        A UInt8 (UInt16 when a value exceeds 255) image on ``reference``'s grid: 0 where no
        surface contains the voxel centre.

    Raises:
        SegmentationError: naming the label: malformed or open surface, no value, unknown
        name.
    """
    items = _order_items(surfaces, order)
    dtype = np.uint8 if max((v for _, v in items), default=0) <= 255 else np.uint16
    lab = np.zeros(tuple(reference.GetSize()[:3]), dtype)
    for name, value in items:
        V, F = _as_surface(name, surfaces[name])
        check_closed(name, F)
        got = surface_mask(V, F, reference)
        if got is None:
            log.warning("label %r: its surface lies outside the reference grid", name)
            continue
        block, mask = got
        lab[block][mask] = value
        log.debug("label %r = %d: %d voxels", name, value, int(mask.sum()))
    return image_like(reference, lab)
