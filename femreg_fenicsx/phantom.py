"""The pelvis phantom's truth: two "patients", their hidden treatment-day loads, landmarks,
and the point and grid evaluation of a displacement that images are made from.

The planning day is the mesh of the ``pelvis_phantom`` builder
(:func:`femreg_fenicsx.mesh.pelvis_phantom_scene`). A :class:`PhantomPatient` is a true
prostate stiffness (the paper's two patients: E ratio 12 and 35 against the tissue's 10)
and a load the estimator never sees: a fuller bladder (a pressure on ``bladder_cavity``
that grows towards the bladder's base, like a hydrostatic head, and a little to one side)
and rectal gas (a localised pressure bump on ``rectum_cavity``). :func:`treatment_day`
runs the forward problem with both and returns the treatment-day state: the displacement u
(material point X of the planning day is at X + u(X) on the treatment day), the deformed
moving surfaces as targets, and the calcification landmarks :data:`PHANTOM_LANDMARKS` in
both states.

:func:`displacement_at` and :func:`displacement_on_grid` evaluate a P1 displacement at
points and on an image grid (NaN outside the mesh: outside the body and in the holes) by
their own vectorised point location on each rank's cells (barycentric coordinates; no
version-dependent DOLFINx geometry API), every rank getting the whole result.
:func:`phantom_surfaces` gives closed triangle surfaces per label region, planning-day or
deformed, for :func:`femreg_fenicsx.imaging.rasterize.label_image`.

Collective: every function that takes a mesh, a forward problem or a Function (all ranks
call it with the same arguments).
"""

from __future__ import annotations

from mpi4py import MPI
from petsc4py import PETSc

import dataclasses
import logging
import time
from collections.abc import Sequence

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from femreg_fenicsx import compat
from femreg_fenicsx.exceptions import FemregError, LoadError, SceneError
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.mesh import PELVIS, PELVIS_FACET_TAGS, MeshData
from femreg_fenicsx.misfit import TargetSurface, target_from_displacement
from femreg_fenicsx.nodes import block_node_ids, node_set, surface_triangles
from femreg_fenicsx.nonlinear import forward_problem
from femreg_fenicsx.scene import Scene

__all__ = ["PAINT_ORDER", "PATIENTS", "PHANTOM_LABELS", "PHANTOM_LANDMARKS", "Landmark",
           "PhantomPatient",
           "Treatment", "displacement_at", "displacement_on_grid", "hidden_forces",
           "hidden_pressure", "landmarks", "phantom_surfaces", "treatment_day"]

log = logging.getLogger(__name__)

PHANTOM_LABELS: dict[str, int] = {"tissue": 1, "prostate": 2, "bladder": 3, "rectum": 4,
                                  "bone": 5, "bladder_cavity": 6, "rectum_cavity": 7}
"""Label values of the phantom's label images (0 outside the body); the same as
:data:`femreg_fenicsx.imaging.rasterize.PHANTOM_LABELS`, here without SimpleITK."""

#: The order in which :func:`phantom_surfaces` regions are painted (outside-in, later
#: overriding earlier), for ``label_image(..., order=PAINT_ORDER)``.
PAINT_ORDER: tuple[str, ...] = ("tissue", "prostate", "bladder", "rectum", "bladder_cavity",
                                "rectum_cavity", "bone")


# --- patients and their hidden loads -----------------------------------------------------------

@dataclasses.dataclass(frozen=True, kw_only=True)
class PhantomPatient:
    """A phantom "patient": the true prostate E and the hidden treatment-day load.

    The bladder pressure on ``bladder_cavity`` is
    ``p = bladder_pressure · (1 + bladder_gradient · (z_c − z) / c) · (1 + bladder_tilt · x / a)``
    with (a, ·, c) the bladder's semi-axes and z_c its centre height: higher at the base (a
    fuller bladder's hydrostatic head), a little higher on one side. The rectal gas is a bump
    ``gas_pressure · exp(−|x − gas_center|² / (2 gas_width²))`` on ``rectum_cavity``.
    Positive pressures push the cavity walls outward. Units: those of E (tissue E = 10).
    """

    name: str
    E_prostate: float
    E_tissue: float = 10.0
    bladder_pressure: float = 3.0
    bladder_gradient: float = 0.5
    bladder_tilt: float = 0.15
    gas_pressure: float = 6.0
    gas_center: tuple[float, float, float] = (0.0, 2.9, -2.6)
    gas_width: float = 1.2

    def __post_init__(self) -> None:
        for key in ("E_prostate", "E_tissue", "gas_width"):
            v = getattr(self, key)
            if not (np.isfinite(v) and v > 0):
                raise SceneError(f"patient {self.name!r}: {key} = {v!r} must be > 0")
        if not 0 <= self.bladder_gradient < 1 or not abs(self.bladder_tilt) < 1:
            raise SceneError(f"patient {self.name!r}: bladder_gradient and bladder_tilt must "
                             f"be in [0, 1) and (-1, 1), got {self.bladder_gradient}, {self.bladder_tilt}")

    @property
    def E(self) -> dict[str, float]:
        """True E by subdomain name."""
        return {"tissue": self.E_tissue, "prostate": self.E_prostate}

    @property
    def ratio(self) -> float:
        """True prostate/tissue E ratio."""
        return self.E_prostate / self.E_tissue


PATIENTS: dict[str, PhantomPatient] = {
    "patient1": PhantomPatient(name="patient1", E_prostate=120.0, bladder_pressure=4.5,
                               gas_pressure=8.0),
    "patient2": PhantomPatient(name="patient2", E_prostate=350.0, bladder_pressure=5.0,
                               bladder_gradient=0.4, bladder_tilt=-0.2, gas_pressure=9.0,
                               gas_center=(0.4, 3.0, -2.2), gas_width=1.0),
}
"""The paper's two patients (section 4.2: recovered E ratios 12.08 and 35.63): true prostate
E 120 and 350 against the tissue's 10, each with its own hidden load."""


def hidden_pressure(patient: PhantomPatient, boundary: str, points: np.ndarray) -> np.ndarray:
    """The hidden pressure of ``patient`` on ``boundary`` (``"bladder_cavity"`` or
    ``"rectum_cavity"``) at (n, 3) points (numpy, not collective)."""
    X = np.asarray(points, dtype=float).reshape(-1, 3)
    if boundary == "bladder_cavity":
        a, _, c = PELVIS.bladder_semi_axes
        zc = PELVIS.bladder_center[2]
        return (patient.bladder_pressure * (1 + patient.bladder_gradient * (zc - X[:, 2]) / c)
                * (1 + patient.bladder_tilt * X[:, 0] / a))
    if boundary == "rectum_cavity":
        d2 = np.sum((X - np.asarray(patient.gas_center)) ** 2, axis=1)
        return patient.gas_pressure * np.exp(-d2 / (2 * patient.gas_width ** 2))
    raise LoadError(f"hidden pressure: boundary {boundary!r}, expected 'bladder_cavity' or "
                    "'rectum_cavity'")


def _pressure_ufl(patient: PhantomPatient, boundary: str, x: ufl.SpatialCoordinate) -> ufl.core.expr.Expr:
    """:func:`hidden_pressure` as UFL of the spatial coordinate ``x``."""
    if boundary == "bladder_cavity":
        a, _, c = PELVIS.bladder_semi_axes
        zc = PELVIS.bladder_center[2]
        return (patient.bladder_pressure * (1 + patient.bladder_gradient * (zc - x[2]) / c)
                * (1 + patient.bladder_tilt * x[0] / a))
    g = patient.gas_center
    d2 = (x[0] - g[0]) ** 2 + (x[1] - g[1]) ** 2 + (x[2] - g[2]) ** 2
    return patient.gas_pressure * ufl.exp(-d2 / (2 * patient.gas_width ** 2))


def hidden_forces(fp: ForwardProblem, patient: PhantomPatient) -> np.ndarray:
    """Nodal forces of the patient's hidden pressures: the P1-consistent load
    −∫ p(x) n·v ds on ``bladder_cavity`` and ``rectum_cavity`` at the force nodes (the
    global force vector of ``fp``, as :meth:`ForwardProblem.pressure_forces`). Collective."""
    msh = fp.meshdata.mesh
    ds = ufl.Measure("ds", domain=msh, subdomain_data=fp.meshdata.facet_tags)
    n = ufl.FacetNormal(msh)
    v = ufl.TestFunction(fp.V)
    x = ufl.SpatialCoordinate(msh)
    L = None
    for name in ("bladder_cavity", "rectum_cavity"):
        bnd = fp.scene.boundary(name)
        if bnd.role != "force":
            raise LoadError(f"hidden load on {name!r}: its role is {bnd.role!r}, expected "
                            "'force'")
        term = -_pressure_ufl(patient, name, x) * ufl.dot(n, v) * ds(bnd.tag)
        L = term if L is None else L + term
    b = dolfinx.fem.petsc.assemble_vector(compat.form(L))
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    f = fp.forces.values_of(b.getArray(readonly=True)).ravel()
    b.destroy()
    return f


# --- landmarks -----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Landmark:
    """A calcification: a bright ball of ``radius`` (cm) at ``center`` (planning day)."""

    name: str
    center: tuple[float, float, float]
    radius: float


PHANTOM_LANDMARKS: tuple[Landmark, ...] = (
    Landmark("calc_left", (0.7, 0.9, -3.2), 0.15),
    Landmark("calc_right", (-0.8, 0.8, -2.8), 0.25),
    Landmark("calc_apex", (0.1, 0.7, -3.6), 0.10),
    Landmark("calc_base", (-0.1, 1.3, -2.7), 0.30),
)
"""Calcifications inside the prostate (diameters 0.2–0.6 cm, the paper's 0.25 and 0.6
among them), each centre at least 0.5 cm + its radius from the prostate surface."""


# --- point evaluation of a P1 field ---------------------------------------------------------------

def _space(fp_or_space: ForwardProblem | dolfinx.fem.FunctionSpace | None,
           u: dolfinx.fem.Function) -> dolfinx.fem.FunctionSpace:
    if fp_or_space is None:
        return u.function_space
    return fp_or_space.V if isinstance(fp_or_space, ForwardProblem) else fp_or_space


def _local_cells(V: dolfinx.fem.FunctionSpace, u: dolfinx.fem.Function | None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """(X, U): vertex coordinates (nc, 4, 3) of this rank's owned cells and u's values there
    (nc, 4, 3), for a P1 vector ``u`` (None: no values). Straight-sided tetrahedra (a curved
    mesh's corner nodes). Not collective."""
    msh = V.mesh
    nc = msh.topology.index_map(msh.topology.dim).size_local
    geo = compat.geometry_dofmap(msh)[:nc, :4]
    X = msh.geometry.x[geo][:, :, :3]
    if u is None:
        return X, None
    dofs = compat.dofmap_array(u.function_space)[:nc]
    bs = u.function_space.dofmap.index_map_bs
    if dofs.shape[1] != 4 or bs != 3:
        raise FemregError(f"point evaluation needs a P1 vector field, got {dofs.shape[1]} dofs "
                          f"per cell of block size {bs}")
    U = u.x.array.reshape(-1, 3)[dofs]
    return X, U


def _barycentric_inverse(X: np.ndarray) -> np.ndarray:
    """(nc, 3, 3) inverses of [x1 − x0, x2 − x0, x3 − x0] (columns)."""
    M = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))
    return np.linalg.inv(M)


def _interpolate(Tinv: np.ndarray, X0: np.ndarray, U: np.ndarray, cells: np.ndarray,
                 P: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """For (cell, point) pairs: whether the point is in the cell (barycentric ≥ −tol) and
    the P1 value there."""
    lam = np.einsum("nij,nj->ni", Tinv[cells], P - X0[cells])
    l0 = 1.0 - lam.sum(axis=1)
    inside = (lam.min(axis=1) >= -tol) & (l0 >= -tol)
    Uc = U[cells[inside]]
    li = lam[inside]
    val = (l0[inside, None] * Uc[:, 0] + li[:, 0, None] * Uc[:, 1] + li[:, 1, None] * Uc[:, 2]
           + li[:, 2, None] * Uc[:, 3])
    return inside, val


def _combine(comm: MPI.Comm, values: np.ndarray, found: np.ndarray) -> np.ndarray:
    """Sum values and counts over ranks (in place); NaN where no rank found the point."""
    if comm.size > 1:
        comm.Allreduce(MPI.IN_PLACE, values, op=MPI.SUM)
        comm.Allreduce(MPI.IN_PLACE, found, op=MPI.SUM)
    with np.errstate(invalid="ignore", divide="ignore"):
        values /= found[:, None]
    values[found == 0] = np.nan
    return values


def displacement_at(fp_or_space: ForwardProblem | dolfinx.fem.FunctionSpace | None,
                    u: dolfinx.fem.Function | PETSc.Vec, points: np.ndarray, *,
                    tol: float = 1e-9) -> np.ndarray:
    """The P1 displacement ``u`` at (n, 3) points (cm), on every rank. Collective: every rank
    passes the same points and gets the same (n, 3) array; NaN at points outside the mesh.

    Args:
        fp_or_space: The forward problem (then ``u`` may be its solution vector, converted by
            :meth:`ForwardProblem.to_function`), or ``u``'s function space, or None (u's own).
        u: A P1 vector Function (ghosts updated), or a solution vector of ``fp``.
        points: (n, 3) points.
        tol: Barycentric tolerance of the containment test (points on a facet count).

    Each rank locates the points in its owned cells (a KD-tree of the points queried with
    each cell's bounding sphere, then barycentric coordinates); a point on a facet between
    ranks is averaged over them (u is continuous).
    """
    if isinstance(u, PETSc.Vec):
        if not isinstance(fp_or_space, ForwardProblem):
            raise FemregError("displacement_at: a PETSc vector needs its ForwardProblem")
        u = fp_or_space.to_function(u)
    V = _space(fp_or_space, u)
    P = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 3))
    values = np.zeros((len(P), 3))
    found = np.zeros(len(P), dtype=np.int32)
    X, U = _local_cells(V, u)
    if len(P) and len(X):
        c = X.mean(axis=1)
        r = np.sqrt(np.max(np.sum((X - c[:, None]) ** 2, axis=2), axis=1))
        hits = cKDTree(P).query_ball_point(c, r * (1 + 1e-6) + 1e-12)
        counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
        if counts.sum():
            cells = np.repeat(np.arange(len(X)), counts)
            pts = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits if h])
            inside, val = _interpolate(_barycentric_inverse(X), X[:, 0], U, cells, P[pts], tol)
            pts = pts[inside]
            # a point on a facet inside this rank's share: once per rank
            pts, first = np.unique(pts, return_index=True)
            values[pts] = val[first]
            found[pts] = 1
    return _combine(V.mesh.comm, values, found)


def _grid_frame(origin: Sequence[float], spacing: Sequence[float], size: Sequence[int],
                direction: np.ndarray | Sequence[float] | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    o = np.asarray(origin, dtype=float).reshape(3)
    sp = np.asarray(spacing, dtype=float).reshape(3)
    n = np.asarray(size, dtype=np.int64).reshape(3)
    D = np.eye(3) if direction is None else np.asarray(direction, dtype=float).reshape(3, 3)
    if np.any(sp <= 0) or np.any(n <= 0):
        raise FemregError(f"grid: spacing {sp.tolist()} and size {n.tolist()} must be > 0")
    if not np.allclose(D.T @ D, np.eye(3), atol=1e-6):
        raise FemregError(f"grid: direction {D.tolist()} is not orthonormal")
    return o, sp, n, D


def displacement_on_grid(u: dolfinx.fem.Function, origin: Sequence[float],
                         spacing: Sequence[float], size: Sequence[int],
                         direction: np.ndarray | Sequence[float] | None = None, *,
                         tol: float = 1e-9, max_pairs: int = 4_000_000) -> np.ndarray:
    """The P1 displacement ``u`` at the voxel centres of an image grid. Collective: every
    rank gets the whole array.

    Voxel (i, j, k) is at ``origin + direction @ (spacing * (i, j, k))`` (ITK's convention:
    ``direction`` the 3 × 3 matrix whose columns are the index axes, or its 9 entries row by
    row as SimpleITK's GetDirection; identity by default), all in cm.

    Returns:
        (nx, ny, nz, 3) float64 array (indexed x, y, z), NaN where the voxel centre is in no
        cell (outside the body, in the bone and the cavities).

    Evaluated at every voxel of the full grid (no coarser grid): each rank scan-converts its
    owned tetrahedra (the voxel centres in each cell's bounding box, tested by barycentric
    coordinates, ``max_pairs`` cell–voxel candidates at a time), and the ranks' results are
    summed. Measured on the default phantom (104k dofs, 1 rank of a loaded 2-core machine):
    the paper's grid over the body, 360 × 240 × 50 voxels of 0.1 × 0.1 × 0.3 cm, in 11–18 s
    and ~150 MB (the cost grows with the body volume over the voxel volume, not with the
    mesh); a caller that needs it faster can evaluate a coarser grid and interpolate.
    """
    o, sp, n, D = _grid_frame(origin, spacing, size, direction)
    V = u.function_space
    X, U = _local_cells(V, u)
    nvox = int(np.prod(n))
    values = np.zeros((nvox, 3))
    found = np.zeros(nvox, dtype=np.int32)
    if len(X):
        Q = ((X - o) @ D) / sp  # vertex coordinates in index space
        lo = np.maximum(np.ceil(Q.min(axis=1) - tol), 0).astype(np.int64)
        hi = np.minimum(np.floor(Q.max(axis=1) + tol), n - 1).astype(np.int64)
        ext = np.maximum(hi - lo + 1, 0)
        counts = np.prod(ext, axis=1)
        keep = np.flatnonzero(counts > 0)
        Tinv = _barycentric_inverse(Q)
        strides = np.array([n[1] * n[2], n[2], 1], dtype=np.int64)
        start = 0
        csum = np.cumsum(counts[keep])
        while start < len(keep):
            base = csum[start - 1] if start else 0
            stop = int(np.searchsorted(csum, base + max_pairs, side="right"))
            stop = max(stop, start + 1)
            cells = keep[start:stop]
            cnt = counts[cells]
            pair_cell = np.repeat(cells, cnt)
            offs = np.arange(int(cnt.sum()), dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt,
                                                                         cnt)
            e = ext[pair_cell]
            k = offs % e[:, 2]
            j = (offs // e[:, 2]) % e[:, 1]
            i = offs // (e[:, 2] * e[:, 1])
            ijk = lo[pair_cell] + np.stack([i, j, k], axis=1)
            inside, val = _interpolate(Tinv, Q[:, 0], U, pair_cell, ijk.astype(float), tol)
            idx = ijk[inside] @ strides
            values[idx] = val
            found[idx] = 1
            start = stop
    out = _combine(V.mesh.comm, values, found)
    return out.reshape(int(n[0]), int(n[1]), int(n[2]), 3)


# --- surfaces of the label regions ----------------------------------------------------------------

def _global_vertex_values(V: dolfinx.fem.FunctionSpace, u: dolfinx.fem.Function,
                          ids: np.ndarray, node_ids: np.ndarray) -> np.ndarray:
    """u at the vertices with input node ids ``ids`` (sorted, global), on every rank."""
    im = V.dofmap.index_map
    n_owned = im.size_local
    mine = node_ids[:n_owned]
    pos = np.searchsorted(ids, mine)
    ok = (pos < len(ids)) & (ids[np.minimum(pos, len(ids) - 1)] == mine)
    out = np.zeros((len(ids), 3))
    out[pos[ok]] = u.x.array.reshape(-1, 3)[:n_owned][ok]
    V.mesh.comm.Allreduce(MPI.IN_PLACE, out, op=MPI.SUM)
    return out


def _edges(F: np.ndarray) -> np.ndarray:
    return np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)


def _is_closed(F: np.ndarray) -> bool:
    _, counts = np.unique(_edges(F), axis=0, return_counts=True)
    return bool(len(F)) and bool(np.all(counts == 2))


def _patch_closing(wall: np.ndarray, prostate: np.ndarray, walls: Sequence[np.ndarray]
                   ) -> np.ndarray:
    """The triangles of ``prostate`` that close the open surface ``wall`` (the prostate's
    patch shared with that organ): the connected piece of the prostate surface, cut along
    the edges it shares with any of ``walls`` (all organs touching it, ``wall`` among them:
    cut along one rim only, the rest of the prostate would close ``wall`` too, as the
    surface of the union), whose union with ``wall`` is closed."""
    rim = {tuple(e) for w in walls for e in _edges(w).tolist()}
    E = _edges(prostate)
    m = len(prostate)
    tri = np.tile(np.arange(m), 3)
    cut = np.array([tuple(e) in rim for e in E.tolist()])
    _, inv = np.unique(E, axis=0, return_inverse=True)
    inv = inv.ravel()
    # triangles sharing a non-rim edge are connected
    order = np.argsort(inv, kind="stable")
    si, st, sc = inv[order], tri[order], cut[order]
    same = (si[1:] == si[:-1]) & ~sc[1:]
    a, b = st[:-1][same], st[1:][same]
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(m, m))
    ncomp, comp = connected_components(graph, directed=False)
    for c in range(ncomp):
        piece = prostate[comp == c]
        if _is_closed(np.concatenate([wall, piece])):
            return piece
    raise SceneError("phantom surfaces: no piece of the prostate surface closes the organ "
                     "wall it touches (is this the pelvis_phantom mesh?)")


def phantom_surfaces(meshdata: MeshData, u: dolfinx.fem.Function | None = None
                     ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Closed triangle surfaces of the phantom's label regions, planning day (``u`` None)
    or deformed by the P1 displacement ``u`` (vertices X + u(X)). Collective; every rank gets
    the same surfaces.

    Returns:
        Label name → (vertices (n, 3) cm, triangles (m, 3)) for ``tissue`` (the body
        contour), ``prostate``, ``bladder`` and ``rectum`` (the wall's outer surface, filled:
        wall and cavity; it includes the patch shared with the prostate), ``bladder_cavity``,
        ``rectum_cavity`` and ``bone``. Paint them with
        ``label_image(surfaces, reference, order=PAINT_ORDER)``.
    """
    msh = meshdata.mesh
    V = u.function_space if u is not None else compat.vector_space(msh, 1)
    node_ids = block_node_ids(V)
    tris: dict[str, np.ndarray] = {}
    sets = {}
    for name, tag in PELVIS_FACET_TAGS.items():
        nodes = node_set(V, meshdata.facet_tags, [tag], name=name, node_ids=node_ids)
        F = surface_triangles(V, meshdata.facet_tags, tag, nodes, node_ids)
        sets[name] = nodes
        tris[name] = nodes.node_ids[F]  # global node ids
    ids = np.unique(np.concatenate([s.node_ids for s in sets.values()]))
    coords = np.zeros((len(ids), 3))
    for s in sets.values():
        coords[np.searchsorted(ids, s.node_ids)] = s.coords
    if u is not None:
        coords = coords + _global_vertex_values(V, u, ids, node_ids)
    walls = (tris["bladder"], tris["rectum"])
    regions = {"tissue": tris["body"], "prostate": tris["prostate"],
               "bladder": np.concatenate([tris["bladder"], _patch_closing(
                   tris["bladder"], tris["prostate"], walls)]),
               "rectum": np.concatenate([tris["rectum"], _patch_closing(
                   tris["rectum"], tris["prostate"], walls)]),
               "bladder_cavity": tris["bladder_cavity"],
               "rectum_cavity": tris["rectum_cavity"], "bone": tris["bone"]}
    out = {}
    for name, T in regions.items():
        used, F = np.unique(T, return_inverse=True)
        F = F.reshape(-1, 3)
        if not _is_closed(F):
            raise SceneError(f"phantom surfaces: the {name!r} surface is not closed")
        out[name] = (coords[np.searchsorted(ids, used)], F.astype(np.int64))
    return out


# --- the treatment day ----------------------------------------------------------------------------

@dataclasses.dataclass
class Treatment:
    """The treatment-day state of a patient (see :func:`treatment_day`).

    Attributes:
        patient: The patient.
        E: True E by subdomain name.
        u: The displacement, a P1 vector Function (planning X → treatment X + u(X)).
        forces: The hidden load as the global nodal force vector of the force nodes.
        force_coords: (N, 3) coordinates of those force nodes (planning day).
        targets: Moving-surface name → TargetSurface (the deformed surface). ``bladder``
            and ``rectum`` are the closed outer wall surfaces (the patch shared with the
            prostate included), as a target from labels would be; the others are the
            deformed boundaries themselves.
        landmarks_planning, landmarks_treatment: (n, 3) calcification centres of
            :data:`PHANTOM_LANDMARKS` on both days.
        displacement_stats: Per moving surface {"max": max |u|, "mean": mean |u|} (cm).
        dofs: Global unknowns of the forward problem.
        solve_seconds: Wall time of the forward problem (set-up, factorization, solve).
    """

    patient: PhantomPatient
    E: dict[str, float]
    u: dolfinx.fem.Function
    forces: np.ndarray
    force_coords: np.ndarray
    targets: dict[str, TargetSurface]
    landmarks_planning: np.ndarray
    landmarks_treatment: np.ndarray
    displacement_stats: dict[str, dict[str, float]]
    dofs: int
    solve_seconds: float


def _patient(patient: PhantomPatient | str) -> PhantomPatient:
    if isinstance(patient, PhantomPatient):
        return patient
    if patient not in PATIENTS:
        raise SceneError(f"unknown phantom patient {patient!r}, expected one of "
                         f"{sorted(PATIENTS)}")
    return PATIENTS[patient]


def treatment_day(scene: Scene, meshdata: MeshData, patient: PhantomPatient | str, *,
                  solver: str = "mumps") -> Treatment:
    """The treatment day of ``patient``: a forward run of ``scene`` with the true E and the
    hidden load (:func:`hidden_forces`). Collective.

    Args:
        scene: The pelvis phantom scene (:func:`~femreg_fenicsx.mesh.pelvis_phantom_scene`);
            its E are replaced by the patient's.
        meshdata: Its mesh (may be finer than the one used for estimation).
        patient: A :class:`PhantomPatient` or a key of :data:`PATIENTS`.
        solver: Linear solver of the forward problem.
    """
    patient = _patient(patient)
    E = {k: v for k, v in patient.E.items() if k in {s.name for s in scene.subdomains}}
    t0 = time.perf_counter()
    fp = forward_problem(scene.with_E(E), meshdata, solver=solver,
                         options_prefix="femreg_phantom_")
    try:
        f = hidden_forces(fp, patient)
        x = fp.solve_forces(f)
        seconds = time.perf_counter() - t0
        u = fp.to_function(x, name="u_true")
        stats = {}
        for name in fp.surfaces:
            mag = np.linalg.norm(fp.surface_displacement(x, name), axis=1)
            stats[name] = {"max": float(mag.max()), "mean": float(mag.mean())}
        targets: dict[str, TargetSurface] = {}
        closed = phantom_surfaces(meshdata, u)
        for name, nodes in fp.surfaces.items():
            if name in ("bladder", "rectum"):
                Vt, Ft = closed[name]
                targets[name] = TargetSurface(name=name, vertices=Vt, triangles=Ft,
                                              source=f"phantom {patient.name} treatment day")
            else:
                targets[name] = target_from_displacement(
                    name, nodes.coords, fp.surface_triangles(name),
                    fp.surface_displacement(x, name))
        dofs = fp.dofs
        force_coords = fp.forces.coords.copy()
        x.destroy()
    finally:
        fp.destroy()
    planning = np.array([lm.center for lm in PHANTOM_LANDMARKS], dtype=float)
    moved = planning + displacement_at(None, u, planning)
    log.info("phantom %s: %d dofs, forward %.1f s, max |u| %s", patient.name, dofs, seconds,
             {k: round(v["max"], 3) for k, v in stats.items()})
    return Treatment(patient=patient, E=dict(patient.E), u=u, forces=f,
                     force_coords=force_coords, targets=targets, landmarks_planning=planning,
                     landmarks_treatment=moved, displacement_stats=stats, dofs=dofs,
                     solve_seconds=seconds)


def landmarks(treatment: Treatment) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """Landmark name → (planning position, treatment-day position = planning + u there,
    radius). Not collective (the positions are on every rank already)."""
    return {lm.name: (treatment.landmarks_planning[i].copy(),
                      treatment.landmarks_treatment[i].copy(), lm.radius)
            for i, lm in enumerate(PHANTOM_LANDMARKS)}
