"""Segmentations → surfaces → a conforming tetrahedral scene (gmsh), targets and checks.

Everything here is in **cm**, in the world frame (the images' physical LPS frame, which is the
FEM mesh's frame). Label images are ``SimpleITK.Image`` (origin, spacing, any direction) or
files read by :func:`femreg_fenicsx.imaging.io.read_image` (mm on disk → cm).

The route from a label image (:func:`scene_from_labels`):

1. :func:`label_surfaces`: VTK's ``vtkSurfaceNets3D`` on all labels at once gives one
   multi-label triangle surface whose triangles carry the two labels they separate, so two
   touching organs share the very same interface triangles; it is smoothed with VTK's
   windowed-sinc filter (non-manifold smoothing on: the triple lines where three labels meet
   are smoothed along themselves, nothing is torn apart). The windowed-sinc filter does not
   shrink: the surface nets' own constrained Laplacian smoothing shrank a 1 cm voxel sphere
   at 0.1 × 0.1 × 0.3 cm by 13 % in volume, the windowed-sinc one changes it by < 1 %.
2. The triangles are split by label pair into patches; every patch becomes a gmsh discrete
   surface, ``classifySurfaces`` (angle π: split only at the patch borders, which are
   non-manifold lines, and where a patch is not parametrizable) + ``createGeometry``
   reparametrize them, and gmsh remeshes them with a size field (``organ_size`` on the
   moving surfaces, ``fixed_size`` on the fixed ones, graded to ``far_size`` away from them;
   the body's surface at ``far_size``). Patches between two voids (a hole against the
   outside: bone cut by the skin or the image border) are kept through the classification
   so that the lines where a hole meets the skin split the patches, and are dropped after.
3. One volume per connected region of a non-hole label, bounded by its patches (the holes'
   patches are the holes' boundaries), meshed by Delaunay (``Mesh.Algorithm3D = 1``:
   deterministic); physical volumes per material, physical surfaces per boundary name.

Boundary names follow the naming rule of the scene conventions, for a facet between labels
A and B: if one side is a hole → the hole's name; elif one side is outside (value 0) →
``"body"``; else the side that is not the reference label; if neither is, the label listed
first. Roles: ``fixed`` and ``force`` as given, all others ``free``; every boundary is a
moving surface except the fixed ones and ``"body"``.

Also: :func:`targets_from_labels` (target surfaces of the other day: the boundary of
``binary_fill_holes`` of each label, by marching cubes), :func:`distance_map_from_labels`
(the paper's vector distance map), :func:`check_segmentations` and :func:`check_surfaces`
(bad input refused before anything is written, naming the file and the label).

This module never imports dolfinx (gmsh, VTK, SimpleITK, scikit-image and SciPy only).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import signal
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from femreg_fenicsx.exceptions import SceneError, SegmentationError, TargetError
from femreg_fenicsx.misfit import DistanceMap, TargetSurface, self_intersections
from femreg_fenicsx.scene import Boundary, MeshSpec, Scene, Subdomain

__all__ = ["DEFAULT_LABELS", "EXPECTED_EXTENTS", "LabelSurfaces", "PHANTOM_ROLES", "check_segmentations",
           "check_surfaces", "enclosed_labels",
           "distance_map_from_labels", "label_surfaces", "quantization_noise", "read_labels",
           "scene_from_labels",
           "scene_from_surfaces", "targets_from_labels"]

log = logging.getLogger(__name__)

#: The phantom's label map (value per name), the default of the examples.
DEFAULT_LABELS: dict[str, int] = {"tissue": 1, "prostate": 2, "bladder": 3, "rectum": 4,
                                  "bone": 5, "bladder_cavity": 6, "rectum_cavity": 7}
#: The phantom's roles: the defaults of :func:`scene_from_labels`.
PHANTOM_ROLES: dict[str, tuple[str, ...]] = {
    "estimate": ("prostate",), "holes": ("bone", "bladder_cavity", "rectum_cavity"),
    "fixed": ("bone",), "force": ("bladder_cavity", "rectum_cavity")}
#: The boundary name of facets between the domain and the outside (label value 0).
BODY = "body"
#: Plausible largest extent (cm) of one label region; outside it the units are off (a mm
#: image read as cm makes a 4 cm prostate 40 "cm" wide).
EXTENT_RANGE = (0.2, 100.0)
#: Plausible largest extents (cm) of the phantom's organs by name (adult pelvis), the ranges
#: :func:`check_segmentations` uses for these names (others: :data:`EXTENT_RANGE`).
EXPECTED_EXTENTS: dict[str, tuple[float, float]] = {
    "prostate": (1.5, 9.0), "bladder": (2.0, 20.0), "bladder_cavity": (0.5, 20.0),
    "rectum": (1.0, 30.0), "rectum_cavity": (0.3, 30.0), "bone": (2.0, 60.0),
    "tissue": (3.0, 80.0)}


# --- label images -----------------------------------------------------------------------------

def read_labels(source: Any, what: str = "label image") -> tuple[Any, str]:
    """(image, name for messages) of a label image given as a path (read in cm by
    :func:`femreg_fenicsx.imaging.io.read_image`) or a ``SimpleITK.Image`` (already in cm).

    Raises:
        SegmentationError: the file is missing/unreadable or the voxels are not integers.
    """
    import SimpleITK as sitk  # noqa: PLC0415

    if isinstance(source, sitk.Image):
        img, where = source, f"{what} (in memory)"
    else:
        from femreg_fenicsx.exceptions import ImageError  # noqa: PLC0415
        from femreg_fenicsx.imaging.io import read_image  # noqa: PLC0415

        where = str(source)
        try:
            img = read_image(source)
        except ImageError as err:
            raise SegmentationError(f"{what} {err}") from None
    if img.GetDimension() != 3 or img.GetNumberOfComponentsPerPixel() != 1:
        raise SegmentationError(f"{where}: a label image must be a 3D scalar image, got "
                                f"{img.GetDimension()}D with {img.GetNumberOfComponentsPerPixel()}"
                                " components")
    return img, where


def _label_array(img: Any, where: str) -> np.ndarray:
    """The label values indexed (i, j, k), as int32; non-integer voxels are refused."""
    import SimpleITK as sitk  # noqa: PLC0415

    a = sitk.GetArrayFromImage(img).transpose(2, 1, 0)
    if not np.issubdtype(a.dtype, np.integer):
        bad = ~np.isfinite(a) | (a != np.round(a))
        if np.any(bad):
            examples = np.unique(a[bad])[:5].tolist()
            raise SegmentationError(f"{where}: {int(bad.sum())} voxel values are not integers "
                                    f"(e.g. {examples}; a label image holds one integer label "
                                    "per voxel; is this an intensity image or an interpolated "
                                    "resampling?)")
    return np.ascontiguousarray(a.astype(np.int32))


def _frame(img: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(origin (3,), spacing (3,), direction (3, 3)) in cm: x = origin + D @ (spacing * ijk)."""
    return (np.asarray(img.GetOrigin(), float), np.asarray(img.GetSpacing(), float),
            np.asarray(img.GetDirection(), float).reshape(3, 3))


def _check_label_map(labels: Mapping[str, int]) -> dict[str, int]:
    out: dict[str, int] = {}
    for name, value in labels.items():
        if not isinstance(name, str) or not name.strip():
            raise SceneError(f"label map: name {name!r} must be a non-empty string")
        if name == BODY:
            raise SceneError(f"label map: {BODY!r} is reserved for the outer boundary (facets "
                             "against label 0); rename that label")
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
            raise SceneError(f"label map: {name} = {value!r}, expected a positive integer "
                             "(0 is outside the body)")
        out[name] = int(value)
    if len(set(out.values())) != len(out):
        raise SceneError(f"label map: two names share a value: {out}")
    if not out:
        raise SceneError("label map: no labels given")
    return out


# --- labels → surfaces ------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class LabelSurfaces:
    """A multi-label triangle surface in world coordinates (cm).

    Attributes:
        vertices: (n, 3) coordinates.
        triangles: (m, 3) vertex indices.
        pairs: (m, 2) the label values on the two sides of each triangle, sorted (0 =
            outside). Touching labels share their interface triangles.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    pairs: np.ndarray


def _vtk_image(a: np.ndarray, spacing: np.ndarray) -> Any:
    """A vtkImageData of the (i, j, k) array with ``spacing``, origin 0 and no direction."""
    from vtkmodules.util.numpy_support import numpy_to_vtk  # noqa: PLC0415
    from vtkmodules.vtkCommonDataModel import vtkImageData  # noqa: PLC0415

    img = vtkImageData()
    img.SetDimensions(*a.shape)
    img.SetSpacing(*spacing)
    # VTK's point order is x fastest: the (k, j, i) C order of the array
    img.GetPointData().SetScalars(numpy_to_vtk(np.ascontiguousarray(a.transpose(2, 1, 0))
                                               .ravel(), deep=True))
    return img


def _polydata_arrays(pd: Any) -> tuple[np.ndarray, np.ndarray]:
    from vtkmodules.util.numpy_support import vtk_to_numpy  # noqa: PLC0415

    if pd.GetNumberOfPoints() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    V = vtk_to_numpy(pd.GetPoints().GetData()).astype(float)
    polys = pd.GetPolys()
    F = vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64)
    off = vtk_to_numpy(polys.GetOffsetsArray())
    if len(off) > 1 and np.any(np.diff(off) != 3):
        raise SegmentationError("surface extraction produced non-triangle polygons")
    return V, F.reshape(-1, 3)


def _polydata(V: np.ndarray, F: np.ndarray) -> Any:
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray  # noqa: PLC0415
    from vtkmodules.vtkCommonCore import vtkPoints  # noqa: PLC0415
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData  # noqa: PLC0415

    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(V, dtype=float), deep=True))
    cells = vtkCellArray()
    off = np.arange(0, 3 * len(F) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtkIdTypeArray(off, deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(F, dtype=np.int64).ravel(),
                                          deep=True))
    pd = vtkPolyData()
    pd.SetPoints(pts)
    pd.SetPolys(cells)
    return pd


def _windowed_sinc(pd: Any, iterations: int, passband: float, *,
                   nonmanifold: bool = True) -> Any:
    """VTK's windowed-sinc (non-shrinking) smoothing; the connectivity is kept."""
    from vtkmodules.vtkFiltersCore import vtkWindowedSincPolyDataFilter  # noqa: PLC0415

    w = vtkWindowedSincPolyDataFilter()
    w.SetInputData(pd)
    w.SetNumberOfIterations(int(iterations))
    w.SetPassBand(float(passband))
    w.NormalizeCoordinatesOn()
    w.BoundarySmoothingOn()
    w.FeatureEdgeSmoothingOff()
    w.SetNonManifoldSmoothing(nonmanifold)
    w.Update()
    return w.GetOutput()


def label_surfaces(image: Any, values: Sequence[int], *, smoothing_iterations: int = 20,
                   passband: float = 0.01) -> LabelSurfaces:
    """The boundaries of the given labels as one shared triangle surface (world frame, cm).

    ``vtkSurfaceNets3D`` on the label image padded with one voxel of 0 (labels that reach the
    image border are closed there: a cut face of the body), without its own smoothing, then
    VTK's windowed-sinc smoothing of the whole multi-label surface, then the image's affine
    (direction and origin) applied. Voxels of other values count as outside.

    Args:
        image: A label ``SimpleITK.Image`` (cm).
        values: Label values to extract (positive).
        smoothing_iterations, passband: Of ``vtkWindowedSincPolyDataFilter`` (0 iterations:
            the unsmoothed surface nets, a voxel staircase).
    """
    from vtkmodules.util.numpy_support import vtk_to_numpy  # noqa: PLC0415
    from vtkmodules.vtkFiltersCore import vtkSurfaceNets3D  # noqa: PLC0415

    origin, spacing, D = _frame(image)
    a = np.pad(_label_array(image, "label image"), 1)
    sn = vtkSurfaceNets3D()
    sn.SetInputData(_vtk_image(a, spacing))
    for i, v in enumerate(values):
        sn.SetValue(i, int(v))
    sn.SetBackgroundLabel(0)
    sn.SetSmoothing(False)
    sn.SetOutputMeshTypeToTriangles()
    sn.Update()
    out = sn.GetOutput()
    pairs = vtk_to_numpy(out.GetCellData().GetArray("BoundaryLabels")).astype(np.int64)
    if smoothing_iterations > 0:
        out = _windowed_sinc(out, smoothing_iterations, passband)
    V, F = _polydata_arrays(out)
    V = (V - spacing) @ D.T + origin  # undo the padding, then the image's direction and origin
    return LabelSurfaces(vertices=V, triangles=F, pairs=np.sort(pairs.reshape(-1, 2), axis=1))


# --- naming -----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _Labels:
    """What the mesher needs to know about the labels."""

    names: dict[int, str]          # value → name (value 0 = outside)
    order: dict[int, int]          # value → position in the user's list
    holes: frozenset[int]
    reference: int                 # the reference label's value

    def is_void(self, v: int) -> bool:
        return v == 0 or v in self.holes

    def boundary_name(self, a: int, b: int) -> str:
        """The conventions' naming rule for a facet between labels ``a`` and ``b``."""
        for v in (a, b):
            if v in self.holes:
                return self.names[v]
        if a == 0 or b == 0:
            return BODY
        if a == self.reference:
            return self.names[b]
        if b == self.reference:
            return self.names[a]
        return self.names[min((a, b), key=lambda v: self.order[v])]


# --- gmsh -------------------------------------------------------------------------------------

class _Gmsh:
    """gmsh initialized for one build (Python's Ctrl-C handler kept), finalized after unless
    someone else had initialized it."""

    def __enter__(self) -> Any:
        import gmsh  # noqa: PLC0415

        try:
            self.mine = not gmsh.isInitialized()
        except AttributeError:  # gmsh 4.8 has no isInitialized
            self.mine = True
        if self.mine:
            handler = signal.getsignal(signal.SIGINT)
            gmsh.initialize()
            if handler is not None:
                signal.signal(signal.SIGINT, handler)
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add(f"femreg_segment_{time.monotonic_ns()}")
        gmsh.logger.start()
        return gmsh

    def __exit__(self, *exc: object) -> None:
        import gmsh  # noqa: PLC0415

        gmsh.logger.stop()
        if self.mine:
            gmsh.finalize()
        else:
            gmsh.model.remove()


def _set_field_list(gmsh: Any, field: int, names: Sequence[str], values: Sequence[int]) -> None:
    """``setNumbers`` under the option's name of this gmsh (renamed across versions)."""
    for name in names:
        try:
            gmsh.model.mesh.field.setNumbers(field, name, list(values))
            return
        except Exception:  # noqa: BLE001 - gmsh raises a bare Exception for unknown options
            continue
    raise SegmentationError(f"gmsh {gmsh.__version__}: none of the field options {names}")


def _union_find_groups(items: Sequence[int], links: Mapping[int, Sequence[int]]) -> list[list[int]]:
    """Connected groups of ``items``; ``links`` maps a key to items that share it."""
    parent = {s: s for s in items}

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for members in links.values():
        for x in members[1:]:
            parent[find(x)] = find(members[0])
    groups: dict[int, list[int]] = {}
    for s in items:
        groups.setdefault(find(s), []).append(s)
    return list(groups.values())


def _gmsh_failure(gmsh: Any, err: Exception, surface_pairs: Mapping[int, tuple[int, int]],
                  labels: _Labels, surf: LabelSurfaces, where: str) -> SegmentationError:
    """A SegmentationError naming the labels whose surfaces gmsh could not mesh: those of
    the surfaces (``#tag``) and points (``point (x, y, z)``) its messages mention, else all."""
    msgs = "\n".join(gmsh.logger.get()[-40:]) + "\n" + str(err)
    involved: set[int] = set()
    for tag in re.findall(r"#(\d+)", msgs):
        involved.update(surface_pairs.get(int(tag), ()))
    pts = re.findall(r"point\s*\(?\s*([-\d.eE+]+)[ ,]+([-\d.eE+]+)[ ,]+([-\d.eE+]+)", msgs)
    if pts and len(surf.triangles):
        from scipy.spatial import cKDTree  # noqa: PLC0415

        cen = surf.vertices[surf.triangles].mean(axis=1)
        _, idx = cKDTree(cen).query(np.array(pts, dtype=float), k=min(8, len(cen)))
        involved.update(np.unique(surf.pairs[np.atleast_2d(idx).ravel()]).tolist())
    names = sorted({labels.names[v] for v in involved if v != 0} or
                   {labels.names[v] for v in np.unique(surf.pairs) if v != 0})
    last = [m for m in msgs.splitlines() if "rror" in m][-3:] or [str(err)]
    return SegmentationError(
        f"{where}: gmsh could not mesh the surfaces of the labels {names} (surfaces that "
        f"intersect or touch where they should not, or a pinched label): "
        f"{' | '.join(s.strip() for s in last)}")


def _edges(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unique sorted edges, their triangle counts)."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(E, axis=0, return_counts=True)


def _same_topology(V: np.ndarray, F0: np.ndarray, F1: np.ndarray) -> bool:
    """Whether the decimated patch F1 is a clean copy of F0's topology: the same border
    edges and Euler characteristic, every inner edge in two triangles, no repeated or
    degenerate triangles."""
    if not len(F1):
        return False
    E0, c0 = _edges(F0)
    E1, c1 = _edges(F1)
    if np.any(c1 > 2) or len(np.unique(np.sort(F1, axis=1), axis=0)) != len(F1):
        return False
    if not np.array_equal(E0[c0 == 1], E1[c1 == 1]):
        return False
    chi0 = len(np.unique(F0)) - len(E0) + len(F0)
    chi1 = len(np.unique(F1)) - len(E1) + len(F1)
    n = np.cross(V[F1[:, 1]] - V[F1[:, 0]], V[F1[:, 2]] - V[F1[:, 0]])
    lmax = np.max([np.linalg.norm(V[F1[:, a]] - V[F1[:, b]], axis=1)
                   for a, b in ((0, 1), (1, 2), (2, 0))], axis=0)
    return chi0 == chi1 and bool(np.all(np.linalg.norm(n, axis=1) > 1e-8 * lmax**2))


def _decimated(V: np.ndarray, F: np.ndarray, pid: np.ndarray, edge: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each patch (triangles of one ``pid``) decimated by VTK's ``vtkDecimatePro`` towards
    the mean edge length ``edge[pid]``, its border vertices kept (boundary vertex deletion
    off, topology preserved), so that touching patches still share their border lines.
    DecimatePro only deletes vertices: the kept ones are the input's, found by an id array.
    gmsh's reparametrization and meshing time grows with the input triangles (a pelvis at
    0.1 × 0.1 × 0.3 cm: ~1M surface-net triangles on the skin and the bone).

    Returns:
        (V, F, pid) of the decimated surface.
    """
    from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy  # noqa: PLC0415
    from vtkmodules.vtkFiltersCore import vtkDecimatePro  # noqa: PLC0415

    Fs, Ps = [], []
    for k in range(len(edge)):
        Fk = F[pid == k]
        if not len(Fk):
            continue
        Ek = np.concatenate([Fk[:, [0, 1]], Fk[:, [1, 2]], Fk[:, [2, 0]]])
        now = float(np.linalg.norm(V[Ek[:, 0]] - V[Ek[:, 1]], axis=1).mean())
        keep = (now / edge[k]) ** 2 if edge[k] > 0 else 1.0  # triangle count ∝ 1 / edge²
        if keep > 0.7 or len(Fk) < 200:
            Fs.append(Fk)
            Ps.append(np.full(len(Fk), k))
            continue
        used = np.unique(Fk)
        local = np.searchsorted(used, Fk)
        pd = _polydata(V[used], local)
        ids = numpy_to_vtk(used.astype(np.int64), deep=True)
        ids.SetName("ids")
        pd.GetPointData().AddArray(ids)
        dec = vtkDecimatePro()
        dec.SetInputData(pd)
        dec.SetTargetReduction(1.0 - max(keep, 200.0 / len(Fk)))
        dec.PreserveTopologyOn()
        dec.BoundaryVertexDeletionOff()
        dec.SplittingOff()
        dec.SetFeatureAngle(180.0)
        dec.Update()
        out = dec.GetOutput()
        _, Fd = _polydata_arrays(out)
        back = vtk_to_numpy(out.GetPointData().GetArray("ids")).astype(np.int64)
        Fd = back[Fd]
        if not _same_topology(V, Fk, Fd):  # e.g. a two-triangle pillow split off
            log.debug("patch %d: decimation changed its topology, kept as it was", k)
            Fd = Fk
        Fs.append(Fd)
        Ps.append(np.full(len(Fd), k))
    F2 = np.concatenate(Fs)
    used = np.unique(F2)
    return V[used], np.searchsorted(used, F2), np.concatenate(Ps)


def _mesh(surf: LabelSurfaces, labels: _Labels, materials: Mapping[int, int],
          subdomain_names: Mapping[int, str], tags: Mapping[str, int], *, organ_size: float,
          far_size: float, grading: float | None, msh_path: Path, where: str,
          fixed_names: frozenset[str] = frozenset(), fixed_size: float | None = None,
          decimate: bool = True) -> dict[str, Any]:
    """Conforming tetrahedra of the label regions bounded by ``surf`` (current gmsh model),
    written to ``msh_path``.

    Args:
        materials: non-hole label value → cell tag of its subdomain.
        subdomain_names: cell tag → subdomain name.
        tags: boundary name → facet tag.
        fixed_names: Boundaries meshed at ``fixed_size`` (default ``organ_size``), not
            ``organ_size``: fixed, not moving surfaces such as bone.
        decimate: Decimate the body's surface patches (the skin, remeshed at ``far_size``)
            towards 0.25 × ``far_size`` first: on a pelvis-sized image at 0.1 × 0.1 × 0.3 cm
            they are 391k of the 541k surface-net triangles, and gmsh's classification and
            reparametrization took 38 + 36 s CPU with them, 13 + 4 s without. The organs'
            and holes' patches are not decimated (a decimated bone patch made a two-triangle
            closed piece that gmsh split forever).

    Returns:
        Statistics (cells, nodes, facets per boundary, time).
    """
    t0 = time.perf_counter()
    # void|void patches (a hole against the outside or another hole) bound no volume but are
    # kept through the classification: where a hole reaches the body's surface (bone cut by
    # the skin or the image border) they make the lines where the skin and the hole's
    # surface meet non-manifold, so that gmsh splits the patches there (without them the
    # skin and the hole's surface merged into one surface gmsh 4.8 could not parametrize:
    # "Invalid exterior boundary mesh for parametrization"); they get no physical group
    F, P = surf.triangles, surf.pairs
    used = np.unique(F)
    renum = np.full(len(surf.vertices), -1, dtype=np.int64)
    renum[used] = np.arange(len(used))
    V, F = surf.vertices[used], renum[F]
    upairs, pid = np.unique(P, axis=0, return_inverse=True)
    pid = pid.ravel()
    fixed_size = organ_size if fixed_size is None else fixed_size

    def size_of(name: str) -> float:
        return far_size if name == BODY else fixed_size if name in fixed_names else organ_size

    if decimate:
        t_dec = time.perf_counter()
        n_in = len(F)
        V, F, pid = _decimated(V, F, pid, np.array(
            [0.25 * far_size if labels.boundary_name(a, b) == BODY
             and not (labels.is_void(a) and labels.is_void(b)) else 0.0 for a, b in upairs]))
        log.info("%s: surface decimated from %d to %d triangles in %.1f s", where, n_in,
                 len(F), time.perf_counter() - t_dec)
    with _Gmsh() as gmsh:
        mesh = gmsh.model.mesh
        for k in range(len(upairs)):
            gmsh.model.addDiscreteEntity(2, k + 1)
        mesh.addNodes(2, 1, np.arange(1, len(V) + 1), V.ravel())
        for k in range(len(upairs)):
            mesh.addElementsByType(k + 1, 2, [], (F[pid == k] + 1).ravel())
        try:
            # angle π: split only where the patches meet (non-manifold lines) and where a
            # patch is not parametrizable
            mesh.classifySurfaces(math.pi, True, True, math.pi)
            mesh.createGeometry()
        except Exception as err:  # noqa: BLE001 - gmsh raises a bare Exception
            raise _gmsh_failure(gmsh, err, {}, labels, surf, where) from None
        key = {tuple(r): int(p) for r, p in zip(np.sort(F + 1, axis=1).tolist(), pid)}
        patch: dict[int, int] = {}
        for _, s in gmsh.model.getEntities(2):
            _, _, nodes = mesh.getElements(2, s)
            if not len(nodes) or not len(nodes[0]):
                continue
            T = np.sort(np.asarray(nodes[0], dtype=np.int64).reshape(-1, 3), axis=1)
            got = {key.get(tuple(r), -1) for r in T[: min(len(T), 50)].tolist()}
            if len(got) != 1 or -1 in got:
                raise SegmentationError(f"{where}: gmsh's surface classification mixed the "
                                        f"label pairs {[tuple(upairs[g]) for g in got if g >= 0]}")
            patch[s] = got.pop()
        spairs = {s: (int(upairs[p][0]), int(upairs[p][1])) for s, p in patch.items()
                  if not (labels.is_void(int(upairs[p][0])) and labels.is_void(int(upairs[p][1])))}
        names_of = {s: labels.boundary_name(a, b) for s, (a, b) in spairs.items()}
        fld = mesh.field
        thresholds = []
        for size in sorted({size_of(n) for n in names_of.values() if n != BODY}):
            group = [s for s, n in names_of.items() if n != BODY and size_of(n) == size]
            dist = fld.add("Distance")
            _set_field_list(gmsh, dist, ("SurfacesList", "FacesList"), group)
            thr = fld.add("Threshold")
            fld.setNumber(thr, "InField", dist)
            fld.setNumber(thr, "SizeMin", size)
            fld.setNumber(thr, "SizeMax", far_size)
            fld.setNumber(thr, "DistMin", 0.5 * size)
            fld.setNumber(thr, "DistMax", 4.0 * far_size if grading is None else grading)
            thresholds.append(thr)
        if len(thresholds) > 1:
            low = fld.add("Min")
            _set_field_list(gmsh, low, ("FieldsList",), thresholds)
            fld.setAsBackgroundMesh(low)
        elif thresholds:
            fld.setAsBackgroundMesh(thresholds[0])
        for opt, val in (("Mesh.MeshSizeFromPoints", 0), ("Mesh.MeshSizeFromCurvature", 0),
                         ("Mesh.MeshSizeExtendFromBoundary", 0), ("Mesh.Algorithm3D", 1),
                         ("Mesh.Optimize", 1),
                         ("Mesh.MeshSizeMin", 0.25 * min(organ_size, fixed_size)),
                         ("Mesh.MeshSizeMax", far_size)):
            gmsh.option.setNumber(opt, val)
        # (no separate generate(2) here: geo.synchronize() below drops a surface mesh, and
        # generate(3) meshed the surfaces a second time — 35 s CPU on a pelvis-sized image)
        # one volume per non-hole label, bounded by its patches, grouped into shells
        # (connected through their curves; the widest one the outer shell)
        volumes: dict[int, int] = {}
        for value in materials:
            surfs = [s for s, pr in spairs.items() if value in pr]
            if not surfs:
                raise SegmentationError(f"{where}: label {labels.names[value]!r} has no surface")
            links: dict[int, list[int]] = {}
            for s in surfs:
                for _, c in gmsh.model.getBoundary([(2, s)], oriented=False):
                    links.setdefault(abs(c), []).append(s)
            shells = _union_find_groups(surfs, links)

            def width(group: list[int]) -> float:
                bb = np.array([gmsh.model.getBoundingBox(2, s) for s in group])
                return float(np.linalg.norm(bb[:, 3:].max(axis=0) - bb[:, :3].min(axis=0)))

            shells.sort(key=width, reverse=True)
            loops = [gmsh.model.geo.addSurfaceLoop(g) for g in shells]
            volumes[value] = gmsh.model.geo.addVolume(loops)
        gmsh.model.geo.synchronize()
        by_tag: dict[int, list[int]] = {}
        for value, vol in volumes.items():
            by_tag.setdefault(materials[value], []).append(vol)
        for tag, vols in by_tag.items():
            gmsh.model.addPhysicalGroup(3, vols, tag)
            gmsh.model.setPhysicalName(3, tag, subdomain_names[tag])
        by_name: dict[str, list[int]] = {}
        for s, (a, b) in spairs.items():
            by_name.setdefault(labels.boundary_name(a, b), []).append(s)
        for name, surfs in by_name.items():
            gmsh.model.addPhysicalGroup(2, surfs, tags[name])
            gmsh.model.setPhysicalName(2, tags[name], name)
        try:
            mesh.generate(3)
        except Exception as err:  # noqa: BLE001
            raise _gmsh_failure(gmsh, err, spairs, labels, surf, where) from None
        stats: dict[str, Any] = {"cells": {}, "facets": {}}
        for value, vol in volumes.items():
            _, etags, _ = mesh.getElements(3, vol)
            n = int(sum(len(t) for t in etags))
            if n == 0:
                raise SegmentationError(f"{where}: gmsh made no tetrahedra in label "
                                        f"{labels.names[value]!r}")
            stats["cells"][labels.names[value]] = n
        for name, surfs in by_name.items():
            stats["facets"][name] = int(sum(len(t) for s in surfs
                                            for t in mesh.getElements(2, s)[1]))
        stats["nodes"] = int(len(mesh.getNodes()[0]))
        msh_path.parent.mkdir(parents=True, exist_ok=True)
        # MSH 2.2: 4.1 adds the reparametrized discrete surfaces' parametrizations (30 of the
        # 39 MB of a pelvis-sized scene of 161k tetrahedra; its load took 15 s), and gmsh
        # 4.8 cannot write them as 4.0; binary: smaller and faster (gmsh opens it)
        gmsh.option.setNumber("Mesh.MshFileVersion", 2.2)
        gmsh.option.setNumber("Mesh.Binary", 1)
        gmsh.option.setNumber("Mesh.SaveAll", 0)
        gmsh.write(str(msh_path))
    stats["seconds"] = time.perf_counter() - t0
    return stats


# --- scenes -----------------------------------------------------------------------------------

def _build_scene(surf: LabelSurfaces, labels: dict[str, int], *, reference: str,
                 estimate: Sequence[str], holes: Sequence[str], fixed: Sequence[str],
                 force: Sequence[str], E: Mapping[str, float] | None, nu: float,
                 organ_size: float, far_size: float, grading: float | None, out_dir: Path,
                 name: str, where: str, record_labels: bool = True,
                 fixed_size: float | None = None) -> tuple[Scene, Path]:
    msh, toml = out_dir / f"{name}.msh", out_dir / f"{name}.toml"
    info = _Labels(names={0: "outside", **{v: n for n, v in labels.items()}},
                   order={v: i for i, v in enumerate(labels.values())},
                   holes=frozenset(labels[h] for h in holes), reference=labels[reference])
    # subdomains: the reference material (every non-hole label not estimated), one per estimate
    materials = {v: labels[reference] for n, v in labels.items() if n not in holes}
    for n in estimate:
        materials[labels[n]] = labels[n]
    E = dict(E or {})
    unknown = set(E) - {reference, *estimate}
    if unknown:
        raise SceneError(f"E: {sorted(unknown)} are not subdomains; the subdomains are "
                         f"{[reference, *estimate]}")
    E_ref = float(E.get(reference, 10.0))
    subs = [Subdomain(tag=labels[reference], name=reference, E=E_ref, nu=nu, reference=True)]
    subs += [Subdomain(tag=labels[n], name=n, E=float(E.get(n, E_ref)), nu=nu) for n in estimate]
    # boundaries: every name the rule gives to a facet between a volume and anything else
    present = {tuple(p) for p in np.unique(surf.pairs, axis=0).tolist()}
    names = {info.boundary_name(a, b) for a, b in present
             if not (info.is_void(a) and info.is_void(b))}
    for role, given in (("fixed", fixed), ("force", force)):
        missing = sorted(set(given) - names)
        if missing:
            raise SceneError(f"{where}: {role} boundaries {missing} are not boundaries of the "
                             f"mesh; its boundaries are {sorted(names)}")
    both = sorted(set(fixed) & set(force))
    if both:
        raise SceneError(f"boundaries {both} cannot be both fixed and force")
    body_tag = max(labels.values()) + 1
    tags = {n: (body_tag if n == BODY else labels[n]) for n in names}
    order = sorted(names, key=lambda n: tags[n])
    bnds = [Boundary(tag=tags[n], name=n,
                     role="fixed" if n in fixed else "force" if n in force else "free",
                     moving=not (n in fixed or n == BODY)) for n in order]
    extra: dict[str, Any] = {}
    if record_labels and "labels" in {f.name for f in dataclasses.fields(Scene)}:
        extra["labels"] = dict(labels)  # the map the other day's label image is read with
    scene = Scene(name=name, subdomains=tuple(subs), boundaries=tuple(bnds),
                  mesh=MeshSpec(file=msh.name), base_dir=out_dir.resolve(), **extra)
    stats = _mesh(surf, info, materials, {sd.tag: sd.name for sd in subs}, tags,
                  organ_size=organ_size, far_size=far_size, grading=grading, msh_path=msh,
                  where=where, fixed_names=frozenset(fixed),
                  fixed_size=math.sqrt(organ_size * far_size) if fixed_size is None
                  else fixed_size)
    scene.to_toml(toml)
    log.info("%s: %d tetrahedra, %d nodes in %.1f s → %s", where, sum(stats["cells"].values()),
             stats["nodes"], stats["seconds"], msh)
    return scene, msh


def _check_roles(labels: Mapping[str, int], reference: str, estimate: Sequence[str],
                 holes: Sequence[str]) -> None:
    for what, names in (("reference", [reference]), ("estimate", estimate), ("holes", holes)):
        unknown = [n for n in names if n not in labels]
        if unknown:
            raise SceneError(f"{what}: {unknown} are not in the label map {sorted(labels)}")
    if reference in holes or reference in estimate:
        raise SceneError(f"reference {reference!r} cannot be a hole or estimated")
    both = sorted(set(estimate) & set(holes))
    if both:
        raise SceneError(f"labels {both} cannot be both estimated and holes")


def _check_out(out_dir: Path | str, name: str, overwrite: bool) -> Path:
    out_dir = Path(out_dir)
    if not overwrite:
        there = [str(p) for p in (out_dir / f"{name}.toml", out_dir / f"{name}.msh")
                 if p.exists()]
        if there:
            raise SceneError(f"{there} exist: not overwritten (pass overwrite=True, or "
                             "--overwrite)")
    return out_dir


def _check_sizes(organ_size: float, far_size: float, fixed_size: float | None = None) -> None:
    for key, v in (("organ_size", organ_size), ("far_size", far_size),
                   ("fixed_size", organ_size if fixed_size is None else fixed_size)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                or not v > 0:
            raise SceneError(f"{key} = {v!r} must be a finite number > 0 (cm)")
    if far_size < organ_size:
        raise SceneError(f"far_size = {far_size} must be >= organ_size = {organ_size}")


def scene_from_labels(label_image: Any, labels: Mapping[str, int] | None = None, *,
                      reference: str = "tissue", estimate: Sequence[str] | None = None,
                      holes: Sequence[str] | None = None, fixed: Sequence[str] | None = None,
                      force: Sequence[str] | None = None,
                      E: Mapping[str, float] | None = None, nu: float = 0.4,
                      organ_size: float = 0.25, far_size: float = 1.5,
                      grading: float | None = None, fixed_size: float | None = None,
                      out_dir: Path | str = ".", name: str = "scene", overwrite: bool = False,
                      smoothing_iterations: int = 20, fixed_labels: Any | None = None,
                      resample: bool = False) -> tuple[Scene, Path]:
    """A conforming tetrahedral scene from a planning-day label image: writes
    ``out_dir/<name>.msh`` and ``out_dir/<name>.toml`` (mesh path relative), an editable scene.

    The label image is checked first (:func:`check_segmentations`: every label present and
    in one piece, no unknown values, plausible extents in cm); nothing is written when it or
    an argument is refused, or when the files exist and ``overwrite`` is False. Defaults are
    the phantom's (:data:`DEFAULT_LABELS`, :data:`PHANTOM_ROLES`).

    Args:
        label_image: Path (NIfTI/NRRD/MetaImage, mm on disk) or ``SimpleITK.Image`` (cm).
        labels: Name → label value (default :data:`DEFAULT_LABELS`), in the order the naming
            rule uses ("the label listed first").
        reference: The label whose material is the reference (E held fixed); every non-hole
            label not in ``estimate`` is meshed with the reference material.
        estimate: Labels with their own subdomain (E estimated).
        holes: Labels that are cavities or bone: no elements, their surface a boundary.
        fixed: Boundary names with zero displacement (not moving surfaces).
        force: Boundary names where unknown forces act.
            (``estimate``, ``holes``, ``fixed``, ``force`` not given: the phantom's
            :data:`PHANTOM_ROLES`, restricted to the labels of the map.)
        E: Young's modulus per subdomain name (default 10 for the reference, the reference's
            value as the initial guess of the estimated ones). nu: Poisson ratio of all.
        organ_size: Target edge length (cm) on every surface except the body's and the fixed
            ones.
        far_size: Edge length (cm) far from the organs (the body skin, the bulk of tissue).
        fixed_size: Edge length (cm) on the fixed boundaries (bone: not in the misfit);
            default the geometric mean of ``organ_size`` and ``far_size``.
        grading: Distance (cm) from the organ surfaces over which the size grows from
            ``organ_size`` to ``far_size`` (default 4 × far_size).
        out_dir, name: Where the files go.
        overwrite: Replace existing files.
        smoothing_iterations: Windowed-sinc iterations on the label surfaces.
        fixed_labels: The other day's label image (path or image), checked against this one
            before anything is written (:func:`check_segmentations`: every organ on both
            days, the same spacing and orientation unless ``resample``, extents that agree).
        resample: The caller resamples one day onto the other (see
            :func:`check_segmentations`).

    Not collective (gmsh, serial): run it on one rank.

    Returns:
        (scene, path of the ``.msh``).

    Raises:
        SegmentationError: the label image is unusable (names the file and label), or gmsh
            cannot mesh its surfaces (names the labels involved).
        SceneError: inconsistent arguments, or existing files without ``overwrite``.
    """
    labels = _check_label_map(DEFAULT_LABELS if labels is None else labels)
    # the phantom's roles (PHANTOM_ROLES) for the arguments not given, limited to the labels
    # of the map
    estimate, holes, fixed, force = (
        [n for n in PHANTOM_ROLES[key] if n in labels] if given is None else list(given)
        for key, given in (("estimate", estimate), ("holes", holes), ("fixed", fixed),
                           ("force", force)))
    _check_roles(labels, reference, estimate, holes)
    _check_sizes(organ_size, far_size, fixed_size)
    out_dir = _check_out(out_dir, name, overwrite)
    img, where = read_labels(label_image)
    fixed_img, fixed_where = (None, None) if fixed_labels is None else \
        read_labels(fixed_labels, "fixed label image")
    check_segmentations(img, fixed_img, labels, moving_name=where, fixed_name=fixed_where,
                        resample=resample)
    surf = label_surfaces(img, sorted(labels.values()), smoothing_iterations=smoothing_iterations)
    return _build_scene(surf, labels, reference=reference, estimate=list(estimate),
                        holes=list(holes), fixed=list(fixed), force=list(force), E=E, nu=nu,
                        organ_size=organ_size, far_size=far_size, grading=grading,
                        fixed_size=fixed_size, out_dir=out_dir, name=name, where=where)


# --- closed surfaces, one per organ -----------------------------------------------------------

def _read_surface(path: Path | str, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) of a triangle surface file, duplicate vertices merged (STL)."""
    path = Path(path)
    try:
        t = TargetSurface.from_file(path, name)
    except TargetError as err:
        raise SegmentationError(f"{path}: surface {name!r}: {err}") from None
    return np.array(t.vertices), np.array(t.triangles)


def _edge_counts(F: np.ndarray) -> tuple[int, int]:
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, c = np.unique(E, axis=0, return_counts=True)
    return int(np.sum(c == 1)), int(np.sum(c > 2))


def _signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6)


def _oriented(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """The triangles of a closed surface consistently oriented, outward (VTK's
    ``vtkPolyDataNormals``: consistency and auto-orientation; STL files, or facets exported
    from a mesh, need not be)."""
    from vtkmodules.vtkFiltersCore import vtkPolyDataNormals  # noqa: PLC0415

    f = vtkPolyDataNormals()
    f.SetInputData(_polydata(V, F))
    f.SplittingOff()
    f.ConsistencyOn()
    f.AutoOrientNormalsOn()
    f.ComputePointNormalsOff()
    f.ComputeCellNormalsOff()
    f.Update()
    V2, F2 = _polydata_arrays(f.GetOutput())
    if len(V2) != len(V) or len(F2) != len(F) or not np.allclose(V2, V):
        return F
    if _signed_volume(V, F2) < 0:
        F2 = F2[:, ::-1]
    return np.ascontiguousarray(F2)


def check_surfaces(surfaces: Mapping[str, Path | str | tuple[np.ndarray, np.ndarray]], *,
                   extent_range: tuple[float, float] = EXTENT_RANGE,
                   scene_bounds: tuple[Sequence[float], Sequence[float]] | None = None
                   ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read and check organ surfaces (one closed surface per organ); returns name → (V, F),
    the triangles oriented consistently and outward. Not collective.

    Refused, naming the file and the organ: unreadable, not watertight (an edge not in
    exactly two triangles), self-intersecting (:func:`femreg_fenicsx.misfit.self_intersections`),
    two organs whose surfaces cross (overlap), an extent outside ``extent_range`` cm (units
    off by 10×); with ``scene_bounds`` ((lo, hi) corners of a scene mesh, cm): a surface
    larger than twice the scene or centred outside it (units off by 10×).
    """
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    src: dict[str, str] = {}
    for name, s in surfaces.items():
        if isinstance(s, tuple):
            V, F = (np.asarray(s[0], float), np.asarray(s[1], np.int64))
            src[name] = f"surface {name!r} (in memory)"
        else:
            V, F = _read_surface(s, name)
            src[name] = str(s)
        n_open, n_multi = _edge_counts(F)
        if n_open or n_multi:
            raise SegmentationError(f"{src[name]}: surface {name!r} is not watertight: "
                                    f"{n_open} open edge(s), {n_multi} edge(s) in more than two "
                                    "triangles (expected a closed surface)")
        hits = self_intersections(V, F, limit=3)
        if hits:
            raise SegmentationError(f"{src[name]}: surface {name!r} intersects itself "
                                    f"(triangles {hits} cross)")
        ext = float(np.ptp(V, axis=0).max())
        if not extent_range[0] <= ext <= extent_range[1]:
            raise SegmentationError(
                f"{src[name]}: surface {name!r} is {ext:.4g} cm across, outside the plausible "
                f"{extent_range[0]:g}–{extent_range[1]:g} cm: units off by 10x (mm read as "
                "cm?)")
        if scene_bounds is not None:
            lo_s, hi_s = (np.asarray(b, float) for b in scene_bounds)
            e_scene = float(np.max(hi_s - lo_s))
            mid = 0.5 * (V.min(axis=0) + V.max(axis=0))
            if ext > 2.0 * e_scene or np.any(mid < lo_s - 0.25 * e_scene) \
                    or np.any(mid > hi_s + 0.25 * e_scene):
                raise SegmentationError(
                    f"{src[name]}: surface {name!r} is {ext:.4g} cm across, centred at "
                    f"{np.round(mid, 3).tolist()}, but the scene spans {e_scene:.4g} cm "
                    f"({np.round(lo_s, 3).tolist()} to {np.round(hi_s, 3).tolist()}): units "
                    "off by 10x (mm read as cm?)")
        out[name] = (V, _oriented(V, F))
    names = list(out)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            Va, Fa = out[a]
            Vb, Fb = out[b]
            lo = np.maximum(Va.min(axis=0), Vb.min(axis=0))
            hi = np.minimum(Va.max(axis=0), Vb.max(axis=0))
            if np.any(lo > hi):
                continue
            V = np.concatenate([Va, Vb])
            F = np.concatenate([Fa, Fb + len(Va)])
            hits = [(s, t) for s, t in self_intersections(V, F, limit=50)
                    if (s < len(Fa)) != (t < len(Fa))]
            if hits:
                raise SegmentationError(f"{src[a]} and {src[b]}: surfaces {a!r} and {b!r} "
                                        "intersect (organs overlap)")
    return out


def _refined(V: np.ndarray, F: np.ndarray, edge: float) -> tuple[np.ndarray, np.ndarray]:
    """(V, F) split linearly (VTK's ``vtkLinearSubdivisionFilter``, the geometry unchanged)
    until the mean edge is at most ``edge``: gmsh's reparametrization of a discrete surface
    coarser than the size it remeshes to made overlapping facets (gmsh 4.8)."""
    from vtkmodules.vtkFiltersModeling import vtkLinearSubdivisionFilter  # noqa: PLC0415

    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    mean = float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).mean())
    levels = max(0, math.ceil(math.log2(mean / edge))) if mean > edge else 0
    if levels == 0:
        return V, F
    f = vtkLinearSubdivisionFilter()
    f.SetInputData(_polydata(V, F))
    f.SetNumberOfSubdivisions(min(levels, 4))
    f.Update()
    return _polydata_arrays(f.GetOutput())


def _inside(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Whether points P lie inside the closed surface (V, F) (VTK's enclosed-points test)."""
    from vtkmodules.util.numpy_support import numpy_to_vtk  # noqa: PLC0415
    from vtkmodules.vtkCommonCore import vtkPoints  # noqa: PLC0415
    from vtkmodules.vtkCommonDataModel import vtkPolyData  # noqa: PLC0415
    from vtkmodules.vtkFiltersModeling import vtkSelectEnclosedPoints  # noqa: PLC0415

    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(P, dtype=float), deep=True))
    q = vtkPolyData()
    q.SetPoints(pts)
    sel = vtkSelectEnclosedPoints()
    sel.SetInputData(q)
    sel.SetSurfaceData(_polydata(V, F))
    sel.Update()
    return np.array([sel.IsInside(i) for i in range(len(P))], dtype=bool)


def scene_from_surfaces(surface_files: Mapping[str, Path | str | tuple[np.ndarray, np.ndarray]],
                        *, reference: str, estimate: Sequence[str] = (),
                        holes: Sequence[str] = (), fixed: Sequence[str] = (),
                        force: Sequence[str] = (), E: Mapping[str, float] | None = None,
                        nu: float = 0.4, organ_size: float = 0.25, far_size: float = 1.5,
                        grading: float | None = None, fixed_size: float | None = None,
                        out_dir: Path | str = ".", name: str = "scene",
                        overwrite: bool = False) -> tuple[Scene, Path]:
    """A conforming scene from closed organ surfaces (STL/PLY/OBJ/VTK, one per organ, or
    (V, F) arrays), cm, world frame; same outputs and roles as :func:`scene_from_labels`.

    The surfaces must not touch or cross; they nest: each surface's region is what it
    encloses minus the surfaces directly inside it, and the outermost surface (which must
    enclose all others) is the body, its region the label ``reference`` (give the body
    surface under the reference's name, e.g. ``"tissue"``). Its boundary is named ``body``;
    every other surface is named by the naming rule (normally its own name). The surfaces
    are remeshed to ``organ_size`` / ``far_size`` like label surfaces.
    """
    if reference not in surface_files:
        raise SceneError(f"reference {reference!r}: give the body's outer surface under that "
                         f"name; got surfaces {sorted(surface_files)}")
    labels = {n: i + 1 for i, n in enumerate(surface_files)}
    _check_roles(labels, reference, estimate, holes)
    _check_sizes(organ_size, far_size, fixed_size)
    out_dir = _check_out(out_dir, name, overwrite)
    surfs = check_surfaces(surface_files)
    names = list(surfs)
    # nesting: parent = the smallest surface containing a vertex of the surface
    vols = {n: abs(_signed_volume(*surfs[n])) for n in names}
    parent: dict[str, str | None] = {}
    for n in names:
        P = surfs[n][0][:1]
        around = [m for m in names if m != n and vols[m] > vols[n] and _inside(*surfs[m], P)[0]]
        parent[n] = min(around, key=vols.get) if around else None
    roots = [n for n in names if parent[n] is None]
    if roots != [reference]:
        raise SegmentationError(f"surfaces: the outermost surface must be {reference!r} and "
                                f"enclose all others; outermost are {roots}")
    Vs, Fs, Ps = [], [], []
    off = 0
    for n in names:
        V, F = _refined(*surfs[n], 0.5 * organ_size)
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
        outer = 0 if parent[n] is None else labels[parent[n]]
        Ps.append(np.tile(sorted((labels[n], outer)), (len(F), 1)))
    surf = LabelSurfaces(vertices=np.concatenate(Vs), triangles=np.concatenate(Fs),
                         pairs=np.concatenate(Ps))
    return _build_scene(surf, labels, reference=reference, estimate=list(estimate),
                        holes=list(holes), fixed=list(fixed), force=list(force), E=E, nu=nu,
                        organ_size=organ_size, far_size=far_size, grading=grading,
                        fixed_size=fixed_size, out_dir=out_dir, name=name, where="surfaces",
                        record_labels=False)


# --- targets from the other day's labels ------------------------------------------------------

#: A label whose outer voxel shell is at least this fraction another label's voxels is that
#: label's contents (a cavity: urine in the bladder wall, gas in the rectal wall).
ENCLOSED_FRACTION = 0.7


def enclosed_labels(a: np.ndarray, labels: Mapping[str, int]) -> dict[str, list[str]]:
    """Per label, the labels it encloses (transitively): label H is enclosed by L when at
    least :data:`ENCLOSED_FRACTION` of the voxels just outside H (its 26-neighbour shell) are
    L's. A hollow organ's segmentation is a wall around its contents; at the voxel size a
    thin wall can be broken in places (a fuller bladder thins its wall below a 0.3 cm slice),
    so the organ is wall ∪ contents, not the wall alone."""
    from scipy import ndimage  # noqa: PLC0415

    names = {v: n for n, v in labels.items()}
    direct: dict[str, list[str]] = {n: [] for n in labels}
    ball = np.ones((3, 3, 3), dtype=bool)
    for h, vh in labels.items():
        mask = a == vh
        if not mask.any():
            continue
        idx = np.argwhere(mask)
        lo, hi = np.maximum(idx.min(axis=0) - 1, 0), idx.max(axis=0) + 2
        sub = tuple(slice(int(x), int(y)) for x, y in zip(lo, hi, strict=True))
        m = mask[sub]
        shell = ndimage.binary_dilation(m, ball) & ~m
        vals, counts = np.unique(a[sub][shell], return_counts=True)
        if not len(vals):
            continue
        k = int(np.argmax(counts))
        if vals[k] != 0 and vals[k] in names and counts[k] >= ENCLOSED_FRACTION * counts.sum():
            direct[names[int(vals[k])]].append(h)
    out: dict[str, list[str]] = {}
    for n in labels:
        seen, todo = [], list(direct[n])
        while todo:
            h = todo.pop()
            if h not in seen and h != n:
                seen.append(h)
                todo.extend(direct[h])
        out[n] = seen
    return out


def _organ_mask(a: np.ndarray, labels: Mapping[str, int], name: str,
                enclosed: Mapping[str, Sequence[str]] | None = None) -> np.ndarray:
    """The voxels of label ``name`` and of the labels it encloses (:func:`enclosed_labels`)."""
    enclosed = enclosed_labels(a, labels) if enclosed is None else enclosed
    return np.isin(a, [labels[name], *(labels[h] for h in enclosed.get(name, ()))])


def _merge_enclosed(*maps: Mapping[str, Sequence[str]] | None) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for m in maps:
        for k, v in (m or {}).items():
            out.setdefault(k, [])
            out[k] += [h for h in v if h not in out[k]]
    return out


def _filled_mask(a: np.ndarray, labels: Mapping[str, int], name: str, where: str,
                 enclosed: Mapping[str, Sequence[str]] | None = None) -> np.ndarray:
    """fill_holes(mask of ``name`` ∪ the labels it encloses: found on ``a`` itself, and those
    given in ``enclosed``, e.g. from the other day, where a thin wall was resolved);
    ``"body"``: fill_holes(every non-zero label)."""
    from scipy import ndimage  # noqa: PLC0415

    if name == BODY:
        mask = np.isin(a, list(labels.values()))
    else:
        if name not in labels:
            raise SegmentationError(f"{where}: no label {name!r} in the label map {sorted(labels)}")
        mask = a == labels[name]
        if mask.any():
            mask = _organ_mask(a, labels, name,
                               _merge_enclosed(enclosed_labels(a, labels), enclosed))
    if not mask.any():
        raise SegmentationError(f"{where}: label {name!r} (value {labels.get(name, 'any')}) is "
                                "empty")
    return ndimage.binary_fill_holes(mask)


def quantization_noise(label_image: Any, targets: Mapping[str, TargetSurface], *,
                       days: int = 2) -> float:
    """The standard deviation of the distance residuals that segmenting on the voxel grid
    leaves: a boundary placed to the nearest voxel face is off along each image axis i by a
    uniform error of width h_i, i.e. by σ² = Σ_i (m_i h_i)² / 12 along a surface normal with
    components m_i in the image axes; averaged over the targets' area and summed over
    ``days`` independent segmentations (2: the moving surfaces come from the other day's
    labels on the same kind of grid). A model (smoothing lowers it, segmentation mistakes
    raise it) for the noise level of label targets when none is given. Not collective."""
    img, _ = read_labels(label_image)
    _, h, D = _frame(img)
    num = den = 0.0
    for t in targets.values():
        V, F = np.asarray(t.vertices, float), np.asarray(t.triangles, int)
        n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        area2 = np.linalg.norm(n, axis=1)
        ok = area2 > 0
        m = (n[ok] / area2[ok, None]) @ D  # the normal's components along the image axes
        num += float(np.sum(0.5 * area2[ok] * np.sum((m * h) ** 2, axis=1) / 12.0))
        den += float(np.sum(0.5 * area2[ok]))
    if den <= 0:
        raise SegmentationError("quantization_noise: the targets have no area")
    return float(np.sqrt(days * num / den))


def targets_from_labels(label_image: Any, labels: Mapping[str, int],
                        names: Sequence[str], *, smoothing_iterations: int = 20,
                        passband: float = 0.01, target_size: float | None = None,
                        scene_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
                        enclosed: Mapping[str, Sequence[str]] | None = None
                        ) -> dict[str, TargetSurface]:
    """Target surfaces (cm, world frame) from the treatment day's label image.

    The target of boundary ``L`` is the boundary of ``scipy.ndimage.binary_fill_holes`` of
    the mask of ``L`` (``"bladder"``: the outer wall surface; ``"bladder_cavity"``: the
    cavity; ``"body"``: the outside of all labels): scikit-image's marching cubes on the
    padded mask at level 0.5 with the image's spacing, VTK's windowed-sinc smoothing, VTK's
    quadric decimation when ``target_size`` (mean edge length, cm) is given, then the image's
    affine; closed, oriented outward.

    Args:
        label_image: Path or ``SimpleITK.Image`` (cm).
        labels: Name → value.
        names: The boundaries wanted (label names, or ``"body"``).
        smoothing_iterations, passband: Of VTK's windowed-sinc filter.
        target_size: Decimate to about this mean edge length (cm).
        scene_bounds: (lo, hi) corners of the scene mesh (cm): refuse labels whose size does
            not fit it (units off by 10×), and labels in pieces (:func:`check_segmentations`).
        enclosed: Label → the labels it encloses (:func:`enclosed_labels` of the other day,
            where a hollow organ's wall was resolved), added to those found on this image.

    Not collective.

    Raises:
        SegmentationError: a label is missing/empty, or its surface is not closed; with
            ``scene_bounds``: its size does not fit the scene, or it is in pieces.
    """
    from skimage.measure import marching_cubes  # noqa: PLC0415

    img, where = read_labels(label_image)
    if scene_bounds is not None:
        check_segmentations(img, None, labels, moving_name=where, scene_bounds=scene_bounds,
                            only=_subset(labels, names, where))
    a = _label_array(img, where)
    origin, spacing, D = _frame(img)
    out: dict[str, TargetSurface] = {}
    for name in names:
        mask = np.pad(_filled_mask(a, labels, name, where, enclosed), 1).astype(np.float32)
        V, F, _, _ = marching_cubes(mask, level=0.5, spacing=tuple(spacing))
        F = F.astype(np.int64)
        pd = _windowed_sinc(_polydata(V, F), smoothing_iterations, passband, nonmanifold=False) \
            if smoothing_iterations > 0 else _polydata(V, F)
        if target_size is not None:
            from vtkmodules.vtkFiltersCore import vtkQuadricDecimation  # noqa: PLC0415

            Vs, Fs = _polydata_arrays(pd)
            area = 0.5 * np.linalg.norm(np.cross(Vs[Fs[:, 1]] - Vs[Fs[:, 0]],
                                                 Vs[Fs[:, 2]] - Vs[Fs[:, 0]]), axis=1).sum()
            want = max(area / (0.433 * target_size**2), 100.0)
            if want < len(Fs):
                dec = vtkQuadricDecimation()
                dec.SetInputData(pd)
                dec.SetTargetReduction(1.0 - want / len(Fs))
                dec.VolumePreservationOn()
                dec.Update()
                pd = dec.GetOutput()
        V, F = _polydata_arrays(pd)
        V = (V - spacing) @ D.T + origin
        if _signed_volume(V, F) < 0:
            F = F[:, ::-1]
        try:
            out[name] = TargetSurface(name=name, vertices=V, triangles=F,
                                      source=f"{where}, label {name!r}")
        except TargetError as err:
            raise SegmentationError(f"{where}: the surface of label {name!r}: {err}") from None
    return out


def _axis_aligned(img: Any, where: str, resample: bool) -> Any:
    """``img`` with the identity direction: flips and axis permutations are undone exactly
    (SimpleITK's DICOMOrient to LPS); a rotation is resampled (nearest neighbour, same
    spacing) only when ``resample``."""
    import SimpleITK as sitk  # noqa: PLC0415

    D = np.asarray(img.GetDirection(), float).reshape(3, 3)
    if np.allclose(D, np.eye(3), atol=1e-6):
        return img
    out = sitk.DICOMOrient(img, "LPS")
    if np.allclose(np.asarray(out.GetDirection()).reshape(3, 3), np.eye(3), atol=1e-6):
        return out
    if not resample:
        raise SegmentationError(f"{where}: the image's direction is a rotation {D.round(4).tolist()}"
                                ", not axis-aligned: a distance map needs an axis-aligned grid "
                                "(pass resample=True to resample it, nearest neighbour)")
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    corners *= np.asarray(img.GetSize(), float) - 1
    A = D * np.asarray(img.GetSpacing(), float)[None, :]
    X = corners @ A.T + np.asarray(img.GetOrigin())
    h = np.asarray(img.GetSpacing(), float)
    lo, hi = X.min(axis=0) - h, X.max(axis=0) + h
    size = [int(n) for n in np.ceil((hi - lo) / h) + 1]
    return sitk.Resample(img, size, sitk.Transform(), sitk.sitkNearestNeighbor, lo.tolist(),
                         h.tolist(), np.eye(3).ravel().tolist(), 0, img.GetPixelID())


def distance_map_from_labels(label_image: Any, labels: Mapping[str, int], name: str, *,
                             resample: bool = False, smoothing: float = 1.0,
                             scene_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
                             enclosed: Mapping[str, Sequence[str]] | None = None) -> DistanceMap:
    """The paper's vector distance map d(x) = x − C(x) to the boundary of
    ``binary_fill_holes(mask of name)`` (as :func:`targets_from_labels`), on the image's
    voxel-centre grid (cm, world frame). Not collective.

    The distance: SciPy's ``distance_transform_edt`` (``sampling`` = spacing,
    ``return_indices``) gives, for each voxel, the nearest voxel centre across the boundary;
    the boundary is taken on that voxel's face: the distance is shortened by the half-voxel
    exit distance along the vector (sub-voxel correction), so it vanishes midway between
    inside and outside voxels. The direction: the gradient of that signed distance smoothed by
    a Gaussian of ``smoothing`` × the largest spacing (the nearest voxel's direction alone is
    quantized: 0.5 cm vector errors at 0.1 × 0.1 × 0.3 cm where the distance is within
    0.16 cm); where that gradient vanishes (medial points) the nearest voxel's direction.

    The grid of :class:`~femreg_fenicsx.misfit.DistanceMap` is axis-aligned (origin and
    positive spacing): flipped or permuted axes are reoriented exactly, a rotated image is
    refused unless ``resample`` (nearest neighbour onto an axis-aligned grid).

    Args:
        label_image: Path or ``SimpleITK.Image`` (cm).
        labels: Name → value.
        name: The boundary (a label name, or ``"body"``).
        resample: Resample a rotated image onto an axis-aligned grid.
        smoothing: Gaussian width of the direction, in units of the largest spacing (0: the
            nearest voxel's direction).
        scene_bounds: (lo, hi) corners of the scene mesh (cm): refuse labels whose size does
            not fit it (units off by 10×, :func:`check_segmentations`).

    Raises:
        SegmentationError: the label is missing/empty, the image is rotated without
            ``resample``, or its size does not fit ``scene_bounds``.
    """
    from scipy import ndimage  # noqa: PLC0415

    img, where = read_labels(label_image)
    if scene_bounds is not None:
        check_segmentations(img, None, labels, moving_name=where, scene_bounds=scene_bounds,
                            only=_subset(labels, [name], where))
    img = _axis_aligned(img, where, resample)
    a = _label_array(img, where)
    origin, h, _ = _frame(img)
    mask = _filled_mask(a, labels, name, where, enclosed)
    ijk = np.indices(a.shape).transpose(1, 2, 3, 0).astype(float)
    d = np.zeros(a.shape + (3,))
    for side in (mask, ~mask):  # voxels of `side` → nearest voxel of the other side
        if not (~side).any():
            continue
        _, idx = ndimage.distance_transform_edt(side, sampling=h, return_indices=True)
        vec = (ijk - np.moveaxis(idx, 0, -1)) * h  # from the nearest voxel across to here
        r = np.linalg.norm(vec, axis=-1)
        u = vec / np.where(r > 0, r, 1.0)[..., None]
        with np.errstate(divide="ignore"):
            exit_ = np.min(np.where(np.abs(u) > 1e-12, 0.5 * h / np.abs(u), np.inf), axis=-1)
        shorten = np.where(r > 0, np.maximum(r - exit_, 0.0) / np.where(r > 0, r, 1.0), 0.0)
        d[side] = (vec * shorten[..., None])[side]
        del idx, vec, u
    if smoothing > 0:
        dist = np.linalg.norm(d, axis=-1)
        phi = np.where(mask, -dist, dist)  # signed, positive outside
        g = np.stack(np.gradient(ndimage.gaussian_filter(phi, sigma=smoothing * h.max() / h,
                                                         mode="nearest"), *h), axis=-1)
        gn = np.linalg.norm(g, axis=-1)
        ok = gn > 0.2  # |grad| of a distance is 1; small where two sides are equally near
        d[ok] = (phi[ok] / gn[ok])[:, None] * g[ok]
    return DistanceMap(origin=origin, spacing=h, values=d, name=name)


def _subset(labels: Mapping[str, int], names: Sequence[str], where: str) -> list[str]:
    """The label names of the boundaries ``names`` (``"body"``: every label)."""
    if BODY in names:
        return list(labels)
    missing = [n for n in names if n not in labels]
    if missing:
        raise SegmentationError(f"{where}: no label {missing} in the label map {sorted(labels)}")
    return list(names)


# --- validation -------------------------------------------------------------------------------

def check_segmentations(moving: Any, fixed: Any | None, labels: Mapping[str, int], *,
                        resample: bool = False, moving_name: str | None = None,
                        fixed_name: str | None = None,
                        extents: Mapping[str, tuple[float, float]] | None = None,
                        scene_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
                        only: Sequence[str] | None = None,
                        enclosed: Mapping[str, Sequence[str]] | None = None) -> None:
    """Refuse unusable label images before anything is written; the message names the file
    and the label. A hollow organ (a label that encloses others, :func:`enclosed_labels`) is
    checked with its contents, as found on that day, on the moving day (where its wall was
    resolved) or given in ``enclosed``.

    Per image (the planning day ``moving`` and, if given, the treatment day ``fixed``): the
    voxels are integers of the label map (or 0); every label is present (an organ missing from
    one day), non-empty and one connected piece (26-connectivity); each label's largest
    extent lies in its range (``extents``, name → (lo, hi) cm, over :data:`EXPECTED_EXTENTS`
    by name, else :data:`EXTENT_RANGE`), and the body (all labels) fits ``scene_bounds``
    ((lo, hi) corners of the scene mesh, cm) within a factor 2 when given (units off by 10×).
    Between the two days: the same spacing and orientation unless ``resample``, and each
    label's extent within a factor 3.

    Args:
        moving, fixed: Paths or ``SimpleITK.Image`` (cm).
        labels: Name → value.
        resample: The caller resamples one day onto the other (spacing/orientation may
            differ).
        moving_name, fixed_name: Names for messages of in-memory images.
        extents: Plausible (lo, hi) largest extent (cm) per label name.
        scene_bounds: (lo, hi) corners of the scene mesh (cm).
        only: Check presence, pieces and extents of these labels only (the others of the
            map are still known values).

    Not collective.

    Raises:
        SegmentationError: naming the file (or ``moving_name``/``fixed_name``) and label.
    """
    from scipy import ndimage  # noqa: PLC0415

    labels = _check_label_map(labels)
    ranges = {**EXPECTED_EXTENTS, **(extents or {})}
    moving_enclosed: dict[str, list[str]] = {}
    given_enclosed = enclosed
    days = [("moving", moving, moving_name)]
    if fixed is not None:
        days.append(("fixed", fixed, fixed_name))
    spans: dict[str, dict[str, float]] = {}
    frames = {}
    values = np.array(sorted(labels.values()))
    for day, src, nm in days:
        img, where = read_labels(src, f"{day} label image")
        where = nm or where
        origin, spacing, D = _frame(img)
        frames[day] = (where, spacing, D)
        a = _label_array(img, where)
        present, counts = np.unique(a, return_counts=True)
        unknown = sorted(set(present.tolist()) - {0, *labels.values()})
        if unknown:
            raise SegmentationError(f"{where}: label values {unknown} are not in the label map "
                                    f"{labels} (0 is outside)")
        A = D * spacing[None, :]
        ext: dict[str, float] = {}
        # a hollow organ's contents: those found on this day and on the moving day (the
        # planning scan, where its wall was resolved), and those given
        enclosed = _merge_enclosed(enclosed_labels(a, labels), moving_enclosed, given_enclosed)
        if day == "moving":
            moving_enclosed = enclosed
        for name, v in labels.items():
            if only is not None and name not in only:
                continue
            mask = a == v
            if v not in present:
                raise SegmentationError(f"{where}: label {name!r} (value {v}) is missing or "
                                        f"empty ({day} day)")
            # a hollow organ is one piece with its contents (a thin wall may be broken at
            # the voxel size); the pieces are counted on the label's own voxels
            organ = _organ_mask(a, labels, name, enclosed) if enclosed[name] else mask
            pieces, n_pieces = ndimage.label(organ, structure=np.ones((3, 3, 3), dtype=bool))
            if n_pieces != 1:
                sizes = np.sort(ndimage.sum_labels(mask, pieces, range(1, n_pieces + 1)))[::-1]
                with_ = f" with {enclosed[name]}" if enclosed[name] else ""
                raise SegmentationError(f"{where}: label {name!r} (value {v}){with_} is in "
                                        f"{n_pieces} pieces of {sizes[:5].astype(int).tolist()} "
                                        "voxels; expected one connected piece (26-connectivity)")
            idx = np.argwhere(mask)
            lo, hi = idx.min(axis=0), idx.max(axis=0) + 1
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                for z in (lo[2], hi[2])], float) - 0.5
            X = corners @ A.T
            e = float(np.ptp(X, axis=0).max())
            lo_e, hi_e = ranges.get(name, EXTENT_RANGE)
            if not lo_e <= e <= hi_e:
                raise SegmentationError(
                    f"{where}: label {name!r} is {e:.4g} cm across, outside the plausible "
                    f"{lo_e:g}–{hi_e:g} cm: units off by 10x (an image in mm read as cm, or "
                    "converted twice?)")
            ext[name] = e
        if scene_bounds is not None:
            body = np.argwhere(np.isin(a, values))
            corners = np.array([body.min(axis=0), body.max(axis=0) + 1], float) - 0.5
            X = corners @ A.T + origin
            e_img = np.ptp(X, axis=0).max()
            e_scene = float(np.max(np.asarray(scene_bounds[1]) - np.asarray(scene_bounds[0])))
            if not 0.5 <= e_img / e_scene <= 2.0:
                raise SegmentationError(
                    f"{where}: the labels span {e_img:.4g} cm but the scene mesh "
                    f"{e_scene:.4g} cm (ratio {e_img / e_scene:.3g}): units off by 10x?")
        spans[day] = ext
    if fixed is None:
        return
    (wm, hm, Dm), (wf, hf, Df) = frames["moving"], frames["fixed"]
    if not resample:
        if not np.allclose(hm, hf, rtol=1e-3):
            ratio = float(np.exp(np.mean(np.log(hf / hm))))
            units = (f"; {ratio:.3g} times larger: units off by 10x (mm read as cm, or "
                     "converted twice?)") if not 1 / 5 <= ratio <= 5 else ""
            raise SegmentationError(f"{wf}: spacing {np.round(hf, 6).tolist()} cm differs from "
                                    f"the moving image {wm}'s {np.round(hm, 6).tolist()}{units} "
                                    "(pass resample=True to resample one onto the other)")
        if not np.allclose(Dm, Df, atol=1e-3):
            raise SegmentationError(f"{wf}: direction {Df.round(4).tolist()} differs from the "
                                    f"moving image {wm}'s {Dm.round(4).tolist()} (pass "
                                    "resample=True, or state the transform)")
    for name in spans["moving"]:
        r = spans["fixed"][name] / spans["moving"][name]
        if not 1 / 3 <= r <= 3:
            raise SegmentationError(
                f"{wf}: label {name!r} is {spans['fixed'][name]:.4g} cm across, "
                f"{r:.3g} times its extent in {wm} ({spans['moving'][name]:.4g} cm): units "
                "off by 10x in one of them?")
