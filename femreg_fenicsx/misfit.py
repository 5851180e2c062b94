"""Target surfaces and the surface misfit Φ = ½ Σ_v |d(v + u(v), S_target)|² (paper Eq. 5).

A :class:`TargetSurface` is a closed triangle surface matched to a moving surface by name.
Targets come from a file (STL, PLY, OBJ, VTK… via meshio), from a forward run of a scene
(:func:`target_from_displacement`), or from a faceted analytic sphere (:func:`sphere_target`).
An :class:`AnalyticSphere` is an exact sphere (closest points in closed form): an oracle
without the faceted sphere's discretization bias, accepted wherever a target is.

Two distance modes:

* ``"exact"`` (default): d = p − C(p), C the exact closest point on the target triangles.
  Since ∂(½|d|²)/∂p = d wherever the closest point is unique, the misfit gradient needs no
  Jacobian of d. Closest points come from libigl's AABB tree when ``igl`` is importable,
  otherwise from scipy's cKDTree with an exact point–triangle projection over the
  provably sufficient candidate set (both exact; see :func:`closest_points`); either tree
  is built once per target and kept.
* ``"map"`` (the paper's): a vector distance map on a voxel grid (spacing in physical
  units) with trilinear lookup; the gradient is the exact derivative of the interpolant
  Jᵀd, so Φ and its gradient stay consistent.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from femreg_fenicsx.exceptions import TargetError

__all__ = ["AnalyticSphere", "DistanceMap", "TargetSurface", "check_target_placement",
           "check_targets", "closest_point_backend", "closest_points", "describe_target",
           "jet_denoise", "point_triangle_closest", "residual_jacobian", "residuals", "self_intersections",
           "sphere_target", "tangent_skirt", "target_from_displacement"]

log = logging.getLogger(__name__)

try:  # libigl's AABB tree: fastest exact closest points where it is installed
    import igl as _igl  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - depends on the environment
    _igl = None


def closest_point_backend() -> str:
    """``"libigl"`` or ``"scipy"``: which exact closest-point implementation is used."""
    return "libigl" if _igl is not None else "scipy"


# --- target surfaces --------------------------------------------------------------------------

#: the instance attribute of a :class:`TargetSurface` that keeps its search structures
_SEARCH_CACHE = "_closest_search"


def _frozen_copy(a: np.ndarray, dtype: type) -> np.ndarray:
    """A read-only C-contiguous ``dtype`` copy of ``a`` (the caller's array is neither
    aliased nor frozen)."""
    out = np.array(a, dtype=dtype, order="C", copy=True)
    out.flags.writeable = False
    return out


#: what an open target's rim does to the distance (see :class:`TargetSurface`)
RIM_MODES = ("plane", "closest")
#: the tangent skirt's width beyond an open target's rim, as a fraction of the diagonal
#: of the target's bounding box
SKIRT_WIDTH = 0.2


@dataclasses.dataclass(frozen=True)
class TargetSurface:
    """A closed, non-degenerate triangle surface.

    Args:
        name: Name of the moving surface it is the target of.
        vertices: (n, 3) coordinates.
        triangles: (m, 3) vertex indices.
        source: Where it came from (for messages).
        closed: Require a closed surface (every edge in exactly two triangles). Only
            targets of open moving surfaces (e.g. a box face) may set False; an edge in
            more than two triangles is refused either way.
        normals: Optional (n, 3) unit vertex normals (e.g. from :meth:`denoised`'s fits),
            used by :meth:`smoothed` instead of normals estimated from the triangles.
        noise: The standard deviation of the noise along the normal that the vertices
            carried before :meth:`denoised` (estimated from its quadric fits' residuals),
            or None. An estimate uses it as the noise level of its standard deviations when
            none is given: the final residuals of denoised targets are what denoising left,
            correlated over the fit radius, far below the data's accuracy.
        rim: What lies beyond an open surface's boundary (its rim): ``"plane"`` (default)
            — the surface goes on in its tangent planes, a skirt of two triangles per rim
            edge :data:`SKIRT_WIDTH` of its size wide (:func:`tangent_skirt`), so a point
            beyond the rim keeps only about its distance along the normal; ``"closest"`` —
            the plain closest point on the rim. A rim is where a segmentation or a cut ends
            the surface, not where the organ does, and its closest-point distance is
            one-sided: a moving vertex just outside a noisy target's ragged rim is pulled
            inwards, one just inside is not pushed out, so noise contracts the rim (and
            through the Poisson effect biases E). Closest points on the skirt are closest
            points on a surface like any other: Φ stays continuous, its gradient d. No
            effect on closed surfaces.

    The arrays are read-only copies: a surface does not change after construction, so its
    closest-point search structure (libigl's AABB tree or the scipy fallback's KD-tree) is
    built at the first :func:`closest_points` and kept with it.
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    source: str = "array"
    closed: bool = True
    normals: np.ndarray | None = None
    noise: float | None = None
    rim: str = "plane"

    def __post_init__(self) -> None:
        V = _frozen_copy(self.vertices, np.float64)
        F = _frozen_copy(self.triangles, np.int64)
        object.__setattr__(self, "vertices", V)
        object.__setattr__(self, "triangles", F)
        where = f"target {self.name!r} ({self.source})"
        if self.rim not in RIM_MODES:
            raise TargetError(f"{where}: rim = {self.rim!r}, expected one of {RIM_MODES}")
        if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4:
            raise TargetError(f"{where}: vertices must be an (n >= 4, 3) array, got {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or len(F) < 4:
            raise TargetError(f"{where}: triangles must be an (m >= 4, 3) array, got {F.shape}")
        if not np.all(np.isfinite(V)):
            raise TargetError(f"{where}: vertices contain NaN or inf")
        if self.normals is not None:
            N = np.ascontiguousarray(self.normals, dtype=np.float64)
            if N.shape != V.shape or not np.all(np.isfinite(N)):
                raise TargetError(f"{where}: normals must be a finite {V.shape} array, "
                                  f"got {N.shape}")
            N.flags.writeable = False
            object.__setattr__(self, "normals", N)
        if F.min() < 0 or F.max() >= len(V):
            raise TargetError(f"{where}: triangle indices outside [0, {len(V)})")
        e1 = V[F[:, 1]] - V[F[:, 0]]
        e2 = V[F[:, 2]] - V[F[:, 0]]
        area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
        scale = np.ptp(V, axis=0).max()
        bad = np.flatnonzero(area <= 1e-12 * scale**2)
        if len(bad):
            raise TargetError(f"{where}: {len(bad)} degenerate triangle(s) (zero area), "
                              f"first {bad[:5].tolist()}")
        counts = _edge_counts(F)
        n_open = int(np.sum(counts == 1))
        n_multi = int(np.sum(counts > 2))
        if n_multi or (self.closed and n_open):
            raise TargetError(f"{where}: surface is not closed: {n_open} boundary edge(s), "
                              f"{n_multi} edge(s) shared by more than two triangles")

    def __getstate__(self) -> dict[str, object]:
        # the kept closest-point search structures (an igl.AABB cannot be pickled) stay behind
        return {k: v for k, v in self.__dict__.items() if k != _SEARCH_CACHE}

    def __setstate__(self, state: dict[str, object]) -> None:
        for key in ("vertices", "triangles", "normals"):
            if isinstance(state.get(key), np.ndarray):  # unpickled arrays are writeable
                state[key] = _frozen_copy(state[key], state[key].dtype)
        self.__dict__.update(state)

    def _kept(self) -> dict[str, object]:
        """What is derived from this surface once and kept with it (search structures,
        vertex normals): not pickled, not compared."""
        cache = self.__dict__.get(_SEARCH_CACHE)
        if cache is None:
            cache = {}
            object.__setattr__(self, _SEARCH_CACHE, cache)
        return cache

    def _search(self, backend: str) -> object:
        """The closest-point search structure of ``backend`` for this surface, built on first
        use and kept: libigl's AABB tree, or :class:`_ScipyClosest` (centroid KD-tree and
        triangle corners). The surface cannot change (frozen, read-only arrays), so a kept
        structure never goes stale."""
        cache = self._kept()
        if backend not in cache:
            V, F = self._mesh()
            if backend == "libigl":
                tree = _igl.AABB()
                tree.init(V, F)
                cache[backend] = tree
            else:
                cache[backend] = _ScipyClosest(V, F)
        return cache[backend]

    def _vertex_normals(self) -> np.ndarray:
        """Unit vertex normals of :meth:`_mesh` (the given ``normals``, else
        :func:`vertex_normals`; a skirt vertex takes its rim vertex's; signs arbitrary),
        computed on first use and kept with the search structures."""
        cache = self._kept()
        if "vertex_normals" not in cache:
            N = (self.normals if self.normals is not None
                 else vertex_normals(self.vertices, self.triangles))
            src = self._kept_mesh()[2]
            cache["vertex_normals"] = N if src is None else np.concatenate([N, N[src]])
        return cache["vertex_normals"]

    def _mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The triangles closest points are searched on: the surface's own, and for an open
        one with ``rim = "plane"`` its :func:`tangent_skirt` appended (indices below the
        surface's own counts are the surface's)."""
        V, F, _ = self._kept_mesh()
        return V, F

    def _kept_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        cache = self._kept()
        if "mesh" not in cache:
            # a target built closed has no rim (checked in __post_init__): no edge count
            skirt = (tangent_skirt(self.vertices, self.triangles)
                     if self.rim == "plane" and not self.closed else None)
            if skirt is None:
                cache["mesh"] = (self.vertices, self.triangles, None)
            else:
                Vs, Fs, src = skirt
                cache["mesh"] = (np.concatenate([self.vertices, Vs]),
                                 np.concatenate([self.triangles, Fs]), src)
        return cache["mesh"]

    @classmethod
    def from_file(cls, path: Path | str, name: str, *, closed: bool = True,
                  rim: str = "plane") -> TargetSurface:
        """Read a triangle surface (STL, PLY, OBJ, VTK, …) with meshio; duplicate vertices
        (as in STL) are merged. ``closed`` and ``rim`` as in the class: an open surface
        (``closed=False``) is the target of an open moving surface only, which
        :func:`check_target_placement` enforces."""
        import meshio  # noqa: PLC0415

        path = Path(path)
        if not path.is_file():
            raise TargetError(f"target {name!r}: file {str(path)!r} does not exist")
        try:
            m = meshio.read(str(path))
        except Exception as err:  # meshio raises many types
            raise TargetError(f"target {name!r}: cannot read {str(path)!r}: {err}") from None
        tris = [c.data for c in m.cells if c.type == "triangle"]
        if not tris:
            raise TargetError(f"target {name!r}: {str(path)!r} has no triangles "
                              f"(cell types {[c.type for c in m.cells]})")
        V, F = _merge_duplicates(np.asarray(m.points, dtype=float)[:, :3], np.concatenate(tris))
        return cls(name=name, vertices=V, triangles=F, source=str(path), closed=closed, rim=rim)

    def smoothed(self, levels: int = 2) -> TargetSurface:
        """This surface refined onto its PN-triangle patches (see :func:`pn_refine`)."""
        if levels < 1:
            return self
        V, F = pn_refine(self.vertices, self.triangles, levels, normals=self.normals)
        return TargetSurface(name=self.name, vertices=V, triangles=F, closed=self.closed,
                             source=f"{self.source}, PN-smoothed x{4**levels}",
                             noise=self.noise, rim=self.rim)

    def denoised(self, radius: float, passes: int = 2) -> TargetSurface:
        """This surface with each vertex projected onto a local quadric fitted to its
        neighbours within ``radius`` (see :func:`jet_denoise`), carrying the fits' normals
        for a later :meth:`smoothed`; ``radius`` <= 0 returns it unchanged. Pick ``radius``
        about 1.5× the estimation mesh's size: smaller leaves noise the moving vertices
        cannot average, larger biases curved surfaces (a sphere of radius R moves out by
        about 0.14 radius⁴/(8R³))."""
        if radius <= 0:
            return self
        V, N, noise = jet_denoise(self.vertices, self.triangles, radius, passes=passes,
                                  return_normals=True, return_noise=True)
        return TargetSurface(name=self.name, vertices=V, triangles=self.triangles,
                             closed=self.closed, normals=N, noise=noise, rim=self.rim,
                             source=f"{self.source}, denoised (radius {radius:g})")

    def write(self, path: Path | str) -> None:
        """Write with meshio (format from the file suffix)."""
        import meshio  # noqa: PLC0415

        meshio.write_points_cells(str(path), self.vertices, [("triangle", self.triangles)])


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Unit vertex normals, independent of triangle orientation: the dominant eigenvector of
    the area-weighted sum of n nᵀ over the incident triangles (the sign is arbitrary)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # |fn| = 2 area
    area = np.linalg.norm(fn, axis=1)
    n = fn / area[:, None]
    M = np.zeros((len(V), 3, 3))
    outer = area[:, None, None] * n[:, :, None] * n[:, None, :]
    for k in range(3):
        np.add.at(M, F[:, k], outer)
    return np.linalg.eigh(M)[1][:, :, -1]


def _check_closed(F: np.ndarray) -> None:
    """Refuse open surfaces, which the quadric fit cannot denoise without bias: the fit is
    one-sided at the boundary and has too few neighbours at its corners (a box's top face).
    (Sharp edges of closed surfaces are not detected: on noisy targets facets meet at large
    angles everywhere; a quadric rounds real creases off.)"""
    n_open = _rim_edge_count(F)
    if n_open:
        raise TargetError(
            f"jet_denoise: the surface is open ({n_open} boundary edges): the quadric fit is "
            "one-sided at its boundary and biased there, with too few neighbours at its "
            "corners; denoise a closed surface (e.g. the whole organ or body surface), or do "
            "not denoise this one (radius 0) and estimate with a smooth force basis "
            "(force_basis='polynomial' or 'laplace-beltrami') and noise_fraction=0.1, which "
            "average the noise themselves")


def jet_denoise(V: np.ndarray, F: np.ndarray, radius: float, passes: int = 2, *,
                return_normals: bool = False, return_noise: bool = False) -> Any:
    """Denoise a triangle surface by local quadric ("jet", as CGAL's ``jet_smooth_point_set``)
    fitting: each vertex moves along its normal onto the height field
    z = a + b·x + c·y + d·x² + e·xy + f·y², least-squares fitted in the vertex's tangent frame
    to its mesh neighbours up to k = ceil(radius / mean edge) rings, weighted by
    exp(-2 (ring · mean edge / radius)²).

    Unlike Laplacian or Taubin smoothing it does not shrink curved surfaces: a quadric
    reproduces a sphere up to O(radius⁴/R³). Neighbours and weights come from the mesh
    topology, and tangential positions from the previous pass, not from the noisy points:
    on a curved surface a point's tangential offset grows with its height noise, and that
    correlation pulls the fit inward by about 2σ²/R (−9e-4 for σ = 0.0375, R = 3 with both
    taken from the noisy points, −7.7e-4 with ring weights alone, −7e-5 as built). Noise of
    standard deviation σ along the normal falls to about σ·√(6/n), n the
    neighbours used; pick ``radius`` at least the estimation mesh's size, so that every target
    vertex enters the fit near some moving vertex. ``passes`` > 1 refits in the frame of the
    previous fit's normals and tangential positions. Returns the new vertices (and the
    fitted unit normals, with ``return_normals``; and with ``return_noise`` the noise's
    standard deviation along the normal estimated from the first pass's residuals: per
    vertex Σ w r² of its neighbours' heights off the fitted quadric over its expectation
    per unit variance, Σ w − tr((AᵀWA)⁻¹ AᵀW²A) (the weighted fit's residual degrees of
    freedom); the mean over the vertices, square-rooted).
    """
    import scipy.sparse as sp  # noqa: PLC0415

    if not radius > 0:
        raise TargetError(f"jet_denoise: radius = {radius} must be > 0")
    V = np.asarray(V, dtype=float)
    F = np.asarray(F)
    n = len(V)
    _check_closed(F)
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    h = float(np.linalg.norm(V[edges[:, 0]] - V[edges[:, 1]], axis=1).mean())
    rings = max(1, int(np.ceil(radius / h)))
    adj = sp.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]],
                                                    np.r_[edges[:, 1], edges[:, 0]])),
                        shape=(n, n)).tocsr()
    adj = (adj + sp.identity(n, format="csr")).astype(bool).astype(np.int8)
    reach = sp.identity(n, format="csr", dtype=np.int8)
    ring_of = sp.csr_matrix((n, n), dtype=np.float64)  # ring index + 1 of every neighbour
    for k in range(1, rings + 1):
        new = (reach @ adj).astype(bool).astype(np.int8)
        ring_of = ring_of + (new - reach).astype(np.float64) * (k + 1)
        reach = new
    ring_of = (ring_of + sp.identity(n, format="csr")).tocsr()  # the vertex itself: ring 0
    ring_of.sort_indices()
    counts = np.diff(ring_of.indptr)
    if counts.min() < 10:
        raise TargetError(f"jet_denoise: radius = {radius:g} (mean edge {h:.3g}) gives only "
                          f"{counts.min()} neighbours at some vertex (need >= 10 for a "
                          "quadric fit): increase it")
    width = counts.max()
    idx = np.zeros((n, width), dtype=np.int64)
    ring = np.zeros((n, width))
    valid = np.arange(width)[None, :] < counts[:, None]
    idx[valid] = ring_of.indices
    ring[valid] = ring_of.data - 1.0
    w = np.where(valid, np.exp(-2.0 * (ring * h / radius) ** 2), 0.0)
    N = vertex_normals(V, F)
    D = V[idx] - V[:, None, :]  # (n, width, 3): neighbours relative to the vertex
    out = V
    noise = None
    for _ in range(max(1, int(passes))):
        helper = np.where(np.abs(N[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        t1 = np.cross(N, helper)
        t1 /= np.linalg.norm(t1, axis=1)[:, None]
        t2 = np.cross(N, t1)
        s = 1.0 / radius  # scaled monomials keep the normal equations well conditioned
        # Tangential positions from the previous pass: a noisy point on a curved surface is
        # shifted tangentially in proportion to its height noise, and that correlation
        # biases the fitted intercept by about -2σ²/R; smoothed positions remove it.
        L = out[idx] - out[:, None, :]
        x = s * np.einsum("nkj,nj->nk", L, t1)
        y = s * np.einsum("nkj,nj->nk", L, t2)
        z = np.einsum("nkj,nj->nk", D, N)
        A = np.stack([np.ones_like(x), x, y, x**2, x * y, y**2], axis=-1)
        AtA = np.einsum("nk,nki,nkj->nij", w, A, A)
        Atz = np.einsum("nk,nki,nk->ni", w, A, z)
        coef = np.linalg.solve(AtA, Atz[..., None])[..., 0]
        if noise is None:  # the first pass: the raw heights against the raw normals
            res = z - np.einsum("nki,ni->nk", A, coef)
            # E[Σ w r²] = σ² (Σ w − tr((AᵀWA)⁻¹ AᵀW²A)) for independent heights of variance σ²
            AtW2A = np.einsum("nk,nki,nkj->nij", w * w, A, A)
            dof = w.sum(axis=1) - np.trace(np.linalg.solve(AtA, AtW2A), axis1=1, axis2=2)
            var = np.sum(w * res * res, axis=1) / np.maximum(dof, 1e-12)
            noise = float(np.sqrt(np.mean(var)))
        out = V + coef[:, [0]] * N
        N = N - s * (coef[:, [1]] * t1 + coef[:, [2]] * t2)
        N /= np.linalg.norm(N, axis=1)[:, None]
    return (out, *((N,) if return_normals else ()), *((noise,) if return_noise else ())) \
        if (return_normals or return_noise) else out


def pn_refine(V: np.ndarray, F: np.ndarray, levels: int = 2,
              normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Refine a triangle surface onto its PN-triangle (curved point–normal, Vlachos et al.
    2001) cubic patches: each triangle becomes 4**levels, sampled on the patch.

    The patches interpolate the vertices and are continuous across edges, and approximate a
    smooth surface to O(h³) instead of the O(h²) of flat triangles: vertices of a moving
    surface that lie on the smooth organ surface are no longer biased by the target's facets.
    ``normals``: unit vertex normals to use (default: :func:`vertex_normals`).
    """
    N = vertex_normals(V, F) if normals is None else np.asarray(normals, dtype=float)
    P1, P2, P3 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    N1, N2, N3 = N[F[:, 0]], N[F[:, 1]], N[F[:, 2]]

    def edge(Pi: np.ndarray, Pj: np.ndarray, Ni: np.ndarray) -> np.ndarray:
        w = np.einsum("ij,ij->i", Pj - Pi, Ni)
        return (2 * Pi + Pj - w[:, None] * Ni) / 3

    b210, b120 = edge(P1, P2, N1), edge(P2, P1, N2)
    b021, b012 = edge(P2, P3, N2), edge(P3, P2, N3)
    b102, b201 = edge(P3, P1, N3), edge(P1, P3, N1)
    Em = (b210 + b120 + b021 + b012 + b102 + b201) / 6
    b111 = Em + (Em - (P1 + P2 + P3) / 3) / 2
    n = 2 ** int(levels)
    ij = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    index = {p: k for k, p in enumerate(ij)}
    bary = np.array([((n - i - j) / n, i / n, j / n) for i, j in ij])  # weights of P1, P2, P3
    a, b, c = bary[:, 0][:, None, None], bary[:, 1][:, None, None], bary[:, 2][:, None, None]
    pts = (P1 * a**3 + P2 * b**3 + P3 * c**3 + 3 * b210 * a**2 * b + 3 * b120 * a * b**2
           + 3 * b201 * a**2 * c + 3 * b021 * b**2 * c + 3 * b102 * a * c**2
           + 3 * b012 * b * c**2 + 6 * b111 * a * b * c)  # (samples, triangles, 3)
    local = []
    for i in range(n):
        for j in range(n - i):
            local.append((index[(i, j)], index[(i + 1, j)], index[(i, j + 1)]))
            if i + j < n - 1:
                local.append((index[(i + 1, j)], index[(i + 1, j + 1)], index[(i, j + 1)]))
    local = np.array(local)
    m, s = len(F), len(ij)
    verts = pts.transpose(1, 0, 2).reshape(-1, 3)  # triangle-major
    tris = (local[None, :, :] + s * np.arange(m)[:, None, None]).reshape(-1, 3)
    return _merge_duplicates(verts, tris)


def _merge_duplicates(V: np.ndarray, F: np.ndarray, tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` × the surface's extent (e.g. STL's repeated
    corners, or points two patches computed in a different order); returns (V, F)."""
    import scipy.sparse as sp  # noqa: PLC0415
    from scipy.sparse.csgraph import connected_components  # noqa: PLC0415
    from scipy.spatial import cKDTree  # noqa: PLC0415

    scale = max(np.ptp(V, axis=0).max(), 1.0)
    pairs = cKDTree(V).query_pairs(r=tol * scale, output_type="ndarray")
    n = len(V)
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    _, first, inverse = np.unique(label, return_index=True, return_inverse=True)
    return V[first], inverse.reshape(-1)[F]


#: Radon's degree-5 seven-point rule on a triangle: barycentric points and weights (sum 1)
_A1, _A2 = (6 - 15**0.5) / 21, (6 + 15**0.5) / 21
_W1, _W2 = (155 - 15**0.5) / 1200, (155 + 15**0.5) / 1200
_TRI_RULE = np.array([[1 / 3, 1 / 3, 1 / 3],
                      [_A1, _A1, 1 - 2 * _A1], [_A1, 1 - 2 * _A1, _A1], [1 - 2 * _A1, _A1, _A1],
                      [_A2, _A2, 1 - 2 * _A2], [_A2, 1 - 2 * _A2, _A2], [1 - 2 * _A2, _A2, _A2]])
_TRI_WEIGHTS = np.array([9 / 40, _W1, _W1, _W1, _W2, _W2, _W2])


def _unbiased_scale(V: np.ndarray, F: np.ndarray, radius: float) -> float:
    """The factor s about the centre (the origin of V) that makes a closed faceted surface
    around it unbiased against the sphere of ``radius``: the mean over directions (solid
    angle) of the signed distance of the sphere's point in that direction to the plane of
    the facet the ray crosses is zero.

    A facet with unit normal n at distance p from the centre seen along direction ω at
    radius r (ω·n = p/r) subtends dΩ = p/r³ dA, and the sphere's point Rω is R p/r − s p
    from the scaled plane, so s = R ∫ p/r dΩ / ∫ p dΩ. Integrated with a degree-5 rule per
    facet: r varies by the facet's sagitta only, so the rule is exact far below it.
    """
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    nrm = np.cross(B - A, C - A)
    area = 0.5 * np.linalg.norm(nrm, axis=1)
    p = np.abs(np.einsum("ij,ij->i", A, nrm)) / (2 * area)
    X = (_TRI_RULE[:, 0, None, None] * A + _TRI_RULE[:, 1, None, None] * B
         + _TRI_RULE[:, 2, None, None] * C)  # (7, m, 3)
    r = np.linalg.norm(X, axis=2)
    w = _TRI_WEIGHTS[:, None] * area * p / r**3  # dΩ of each quadrature point
    return float(radius * np.sum(w * p / r) / np.sum(w * p))


def sphere_target(name: str, radius: float, center: Sequence[float] = (0.0, 0.0, 0.0), *,
                  subdivisions: int = 5, unbiased: bool = False) -> TargetSurface:
    """A faceted sphere: an icosahedron subdivided ``subdivisions`` times (20·4^k triangles).

    By default its vertices lie exactly on the sphere and its flat facets inside it, so the
    surface is biased inward: points of the exact sphere are on average (mean over the
    sphere of their signed distance to the faceted surface, measured with 400k quasi-uniform
    points) this far outside it, and at most (facet centres) the last column:

    ============  =========  =============  ==========
    subdivisions  triangles  mean distance  max
    ============  =========  =============  ==========
    3             1280       2.88e-3 R      4.53e-3 R
    4             5120       7.22e-4 R      1.14e-3 R
    5 (default)   20480      1.81e-4 R      2.85e-4 R
    6             81920      4.52e-5 R      7.12e-5 R
    ============  =========  =============  ==========

    (5.4e-4 for R = 3 at 5 subdivisions. As the target of an estimate it is a misfit that
    the moving surfaces try to fit, with an E-dependent error of its own.)
    ``unbiased=True`` scales the vertices about the centre (by 1 + 1.81e-4 at 5
    subdivisions, see :func:`_unbiased_scale`) so that the facets are on the sphere on
    average: the mean signed distance above falls to 8.1e-6 R, 5.2e-7 R and 3.4e-8 R for
    2, 3 and 4 subdivisions (it shrinks as h⁴) and below 1e-8 R (the sampling noise) for
    5, while the vertices sit 1.81e-4 R outside the sphere and the facet centres up to
    1.04e-4 R inside it (5 subdivisions). For an exact sphere, with no facets at all, use
    :class:`AnalyticSphere`.

    Args:
        name: Name of the moving surface it is the target of.
        radius: Radius (> 0).
        center: Centre (3 coordinates).
        subdivisions: Number of 4-to-1 subdivisions of the icosahedron (>= 0).
        unbiased: Scale the vertices so that the surface is unbiased on average.

    Raises:
        TargetError: A radius, centre or subdivision count out of range.
    """
    if not (isinstance(radius, (int, float, np.number)) and math.isfinite(radius) and radius > 0):
        raise TargetError(f"target {name!r}: radius = {radius} must be a finite number > 0")
    c = np.asarray(center, dtype=float)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise TargetError(f"target {name!r}: center = {center!r} must be 3 finite numbers")
    if isinstance(subdivisions, bool) or not isinstance(subdivisions, (int, np.integer)) \
            or not 0 <= subdivisions <= 8:
        raise TargetError(f"target {name!r}: subdivisions = {subdivisions!r} must be an "
                          "integer in [0, 8]")
    t = (1 + 5**0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    for _ in range(int(subdivisions)):
        edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mids = 0.5 * (V[uniq[:, 0]] + V[uniq[:, 1]])
        m = len(F)
        a, b, c_ = (len(V) + inv[:m], len(V) + inv[m:2 * m], len(V) + inv[2 * m:])
        V = np.vstack([V, mids])
        F = np.concatenate([np.c_[F[:, 0], a, c_], np.c_[F[:, 1], b, a],
                            np.c_[F[:, 2], c_, b], np.c_[a, b, c_]])
    V = V / np.linalg.norm(V, axis=1)[:, None] * radius
    source = f"sphere r={radius:g}"
    if unbiased:
        scale = _unbiased_scale(V, F, radius)
        V = V * scale
        source += f", unbiased (vertices x{scale:.9g})"
    return TargetSurface(name=name, vertices=V + c, triangles=F, source=source)


def _sphere_frame(P: np.ndarray, sphere: AnalyticSphere) -> tuple[np.ndarray, np.ndarray]:
    """(ρ, n): distances |P − c| (n,) and unit directions (P − c)/ρ (n, 3); refuses the
    centre, which has no unique closest point."""
    P = np.asarray(P, dtype=float).reshape(-1, 3)
    D = P - np.asarray(sphere.center)
    rho = np.linalg.norm(D, axis=1)
    at_centre = np.flatnonzero(~(rho > 1e-12 * sphere.radius))
    if len(at_centre):
        raise TargetError(
            f"target {sphere.name!r} ({sphere.source}): {len(at_centre)} point(s) at its centre "
            f"{list(sphere.center)} (first index {int(at_centre[0])}; NaN counts too), where the "
            "closest point is not unique; expected points away from the centre")
    return rho, D / rho[:, None]


@dataclasses.dataclass(frozen=True)
class AnalyticSphere:
    """An exact sphere as a target: closest points, distances and their derivatives in
    closed form, with no facets and so no discretization bias (an oracle; compare
    :func:`sphere_target`, whose facets sit 1.81e-4 R inside the sphere on average).

    For a point P ≠ c, with ρ = |P − c| and n = (P − c)/ρ:

    * closest point C = c + R n and distance vector d = P − C = (ρ − R) n;
    * ∂(½|d|²)/∂P = d exactly: ½|d|² = ½(ρ − R)² and ∂ρ/∂P = n (also Jᵀd with the J below,
      since (I − n nᵀ) d = 0), so :func:`residuals` returns (d, d) as for triangles;
    * ∂d/∂P = I − (R/ρ)(I − n nᵀ) = n nᵀ + (1 − R/ρ)(I − n nᵀ)
      (:func:`residual_jacobian`; n nᵀ on the sphere, as a facet's).

    The centre itself has no unique closest point: points there are refused.

    Accepted wherever a target is (:func:`residuals`, :func:`residual_jacobian`,
    :func:`closest_points`, :func:`check_targets`, :func:`check_target_placement`,
    :meth:`DistanceMap.from_surface`). ``vertices`` and ``triangles`` are a faceted
    rendering (:meth:`faceted` with 3 subdivisions, unbiased) for display, writing and the
    checkpoint fingerprint of :func:`femreg_fenicsx.optimizer.estimate`; distances never use
    them. Not collective.

    Args:
        name: Name of the moving surface it is the target of.
        radius: Radius (finite, > 0).
        center: Centre (3 finite numbers; stored as a tuple of floats).
        source: Where it came from (for messages; default ``"analytic sphere r=…"``).

    Raises:
        TargetError: A radius or centre out of range.
    """

    name: str
    radius: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source: str = ""

    #: subdivisions of the faceted rendering behind ``vertices`` and ``triangles``
    RENDER_SUBDIVISIONS = 3

    def __post_init__(self) -> None:
        r = self.radius
        if isinstance(r, bool) or not isinstance(r, (int, float, np.number)) \
                or not math.isfinite(r) or not r > 0:
            raise TargetError(f"target {self.name!r}: analytic sphere radius = {r!r}, expected "
                              "a finite number > 0")
        try:
            c = np.asarray(self.center, dtype=float)
        except (TypeError, ValueError):
            c = np.full(1, np.nan)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise TargetError(f"target {self.name!r}: analytic sphere center = {self.center!r}, "
                              "expected 3 finite numbers")
        object.__setattr__(self, "radius", float(r))
        object.__setattr__(self, "center", tuple(float(x) for x in c))
        if not self.source:
            object.__setattr__(self, "source", f"analytic sphere r={float(r):.10g} "
                                               f"c=({', '.join(f'{x:g}' for x in c)})")

    @property
    def closed(self) -> bool:
        """Always True (a sphere has no boundary)."""
        return True

    @property
    def area(self) -> float:
        """4π R²."""
        return 4.0 * math.pi * self.radius**2

    def signed_distance(self, P: np.ndarray) -> np.ndarray:
        """|P − c| − R at points P (n, 3): positive outside."""
        rho, _ = _sphere_frame(P, self)
        return rho - self.radius

    def closest_points(self, P: np.ndarray) -> np.ndarray:
        """C = c + R (P − c)/|P − c| at points P (n, 3)."""
        _, n = _sphere_frame(P, self)
        return np.asarray(self.center) + self.radius * n

    def residuals(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d, g): d = P − C = (ρ − R) n and g = ∂(½|d|²)/∂P = d."""
        rho, n = _sphere_frame(P, self)
        d = (rho - self.radius)[:, None] * n
        return d, d.copy()

    def jacobian(self, P: np.ndarray) -> np.ndarray:
        """∂d/∂P = I − (R/ρ)(I − n nᵀ), shape (n, 3, 3)."""
        rho, n = _sphere_frame(P, self)
        nn = n[:, :, None] * n[:, None, :]
        return nn + (1.0 - self.radius / rho)[:, None, None] * (np.eye(3) - nn)

    def faceted(self, subdivisions: int = 5, *, unbiased: bool = True) -> TargetSurface:
        """This sphere as triangles (:func:`sphere_target`; unbiased on average by default)."""
        return sphere_target(self.name, self.radius, self.center, subdivisions=subdivisions,
                             unbiased=unbiased)

    @functools.cached_property
    def _rendering(self) -> TargetSurface:
        return self.faceted(self.RENDER_SUBDIVISIONS)

    @property
    def vertices(self) -> np.ndarray:
        """Vertices of the faceted rendering (not used for distances)."""
        return self._rendering.vertices

    @property
    def triangles(self) -> np.ndarray:
        """Triangles of the faceted rendering (not used for distances)."""
        return self._rendering.triangles

    def write(self, path: Path | str, subdivisions: int = 5) -> None:
        """Write :meth:`faceted` (``subdivisions``, unbiased) with meshio."""
        self.faceted(subdivisions).write(path)


def tangent_skirt(V: np.ndarray, F: np.ndarray, width: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """A strip of triangles continuing an open surface beyond its rim in its tangent
    planes. Each rim edge gets its own strip, ``width`` wide (default :data:`SKIRT_WIDTH`
    of the bounding box's diagonal), in its triangle's plane, normal to the edge: no crease
    along the rim, so a point beyond a rim edge keeps exactly its distance from that plane.
    At a rim vertex a triangle between its two edges' strips closes the gap (or overlaps:
    where the rim turns inwards), a crease only along those fans. Returns (the new
    vertices, the new triangles, indexed with the new vertices after V's, the rim vertex
    each new vertex continues), or None for a closed surface."""
    V = np.asarray(V, dtype=float)
    F = np.asarray(F)
    nv = len(V)
    # each triangle's edges (a, b) in its own orientation, with the opposite vertex c
    a = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    b = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    c = np.concatenate([F[:, 2], F[:, 0], F[:, 1]])
    _, inverse, counts = np.unique(np.minimum(a, b) * nv + np.maximum(a, b),
                                   return_inverse=True, return_counts=True)
    rim = np.flatnonzero(counts[inverse.ravel()] == 1)
    if not rim.size:
        return None
    a, b, c = a[rim], b[rim], c[rim]
    ne = len(rim)
    n = np.cross(V[b] - V[a], V[c] - V[a])
    o = np.cross(V[b] - V[a], n)  # in the triangle's plane, normal to the edge
    o *= np.where(np.einsum("ei,ei->e", o, V[c] - V[a]) > 0, -1.0, 1.0)[:, None]  # outwards
    o /= np.linalg.norm(o, axis=1)[:, None]
    if width is None:
        width = SKIRT_WIDTH * float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    # new vertices: a + w o and b + w o per edge (ids nv + 2e and nv + 2e + 1)
    Vn = np.empty((2 * ne, 3))
    Vn[0::2] = V[a] + width * o
    Vn[1::2] = V[b] + width * o
    src = np.empty(2 * ne, dtype=np.int64)
    src[0::2], src[1::2] = a, b
    ia, ib = nv + 2 * np.arange(ne), nv + 2 * np.arange(ne) + 1
    # (a, b, c) is the triangle's orientation; (b, a, a', b') continues it across the edge
    tris = [np.c_[b, a, ia], np.c_[b, ia, ib]]
    # the fans: at a rim vertex with two rim edges, between their strips' outer corners
    ends = np.concatenate([a, b])
    ids = np.concatenate([ia, ib])
    order = np.argsort(ends, kind="stable")
    ends, ids = ends[order], ids[order]
    first = np.flatnonzero(np.r_[True, ends[1:] != ends[:-1]])
    size = np.diff(np.r_[first, len(ends)])
    two = first[size == 2]
    if two.size:
        tris.append(np.c_[ends[two], ids[two], ids[two + 1]])
    return Vn, np.concatenate(tris), src


def target_from_displacement(name: str, coords: np.ndarray, triangles: np.ndarray,
                             displacement: np.ndarray) -> TargetSurface:
    """The deformed surface (coords + displacement) with the same triangles; open when the
    moving surface itself is open (e.g. a face of a box)."""
    F = np.asarray(triangles)
    return TargetSurface(name=name, vertices=np.asarray(coords) + np.asarray(displacement),
                         triangles=F, source="forward run", closed=_is_closed(F))


# --- exact closest points ---------------------------------------------------------------------

def point_triangle_closest(P: np.ndarray, A: np.ndarray, B: np.ndarray,
                           C: np.ndarray) -> np.ndarray:
    """Closest points on triangles (A, B, C) to points P, row by row (Ericson's regions)."""
    ab, ac, ap = B - A, C - A, P - A
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = P - B
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = P - C
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    out = np.empty_like(P)
    done = np.zeros(len(P), dtype=bool)

    def take(mask: np.ndarray, value: np.ndarray) -> None:
        m = mask & ~done
        out[m] = value[m]
        done[m] = True

    with np.errstate(divide="ignore", invalid="ignore"):
        take((d1 <= 0) & (d2 <= 0), A)
        take((d3 >= 0) & (d4 <= d3), B)
        take((d6 >= 0) & (d5 <= d6), C)
        v = d1 / (d1 - d3)
        take((vc <= 0) & (d1 >= 0) & (d3 <= 0), A + v[:, None] * ab)
        w = d2 / (d2 - d6)
        take((vb <= 0) & (d2 >= 0) & (d6 <= 0), A + w[:, None] * ac)
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        take((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), B + w[:, None] * (C - B))
        denom = 1.0 / (va + vb + vc)
        v, w = vb * denom, vc * denom
        take(np.ones(len(P), dtype=bool), A + v[:, None] * ab + w[:, None] * ac)
    return out


class _ScipyClosest:
    """Exact closest points: candidates from a KD-tree on triangle centroids.

    For each point the k nearest centroids are tested exactly, giving a distance bound d.
    Any triangle with a point within d has its centroid within d + ρ (ρ the largest
    centroid–vertex distance), so when the k-th centroid lies beyond d + ρ the answer is
    exact; the remaining points test every triangle in that ball.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, k: int = 8) -> None:
        self.V, self.F = V, F
        self.A, self.B, self.C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        cent = (self.A + self.B + self.C) / 3
        self.rho = float(np.max(np.linalg.norm(np.stack([self.A, self.B, self.C]) - cent, axis=2)))
        self.ctree = cKDTree(cent)
        self.k = min(k, len(F))

    def _best(self, Q: np.ndarray, owner: np.ndarray, tri: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pts = point_triangle_closest(Q[owner], self.A[tri], self.B[tri], self.C[tri])
        diff = pts - Q[owner]
        d2 = np.einsum("ij,ij->i", diff, diff)
        order = np.lexsort((d2, owner))  # by owner, then distance
        first = order[np.r_[0, np.flatnonzero(np.diff(owner[order])) + 1]]
        return pts[first], tri[first], d2[first]

    def __call__(self, P: np.ndarray, chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
        C = np.empty_like(P)
        I = np.empty(len(P), dtype=np.int64)
        for s in range(0, len(P), chunk):
            Q = P[s:s + chunk]
            n = len(Q)
            dk, tk = self.ctree.query(Q, k=self.k)
            dk, tk = dk.reshape(n, -1), tk.reshape(n, -1)
            tri = tk.ravel()
            pts = point_triangle_closest(np.repeat(Q, self.k, axis=0), self.A[tri], self.B[tri],
                                         self.C[tri]).reshape(n, self.k, 3)
            d2all = np.einsum("ijk,ijk->ij", pts - Q[:, None, :], pts - Q[:, None, :])
            j = np.argmin(d2all, axis=1)
            rows = np.arange(n)
            c, i, d2 = pts[rows, j], tk[rows, j], d2all[rows, j]
            unsure = np.flatnonzero(dk[:, -1] <= np.sqrt(d2) + self.rho)
            if len(unsure) and self.k < len(self.F):
                cands = self.ctree.query_ball_point(Q[unsure], np.sqrt(d2[unsure]) + self.rho + 1e-12)
                counts = np.fromiter((len(x) for x in cands), dtype=np.int64, count=len(unsure))
                tri = np.fromiter((t for x in cands for t in x), dtype=np.int64, count=counts.sum())
                own = np.repeat(np.arange(len(unsure)), counts)
                cu, iu, _ = self._best(Q[unsure], own, tri)
                c[unsure], i[unsure] = cu, iu
            C[s:s + chunk], I[s:s + chunk] = c, i
        return C, I


def closest_points(P: np.ndarray, target: TargetSurface | AnalyticSphere, *,
                   backend: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest points on ``target`` to points P (n, 3) and their triangle indices.

    An :class:`AnalyticSphere` answers in closed form (``backend`` is then ignored) and has
    no triangles: its indices are all -1.

    The search structure (libigl's AABB tree, or the fallback's centroid KD-tree) is built
    at the first call for a target and kept with it: later calls only search.

    Args:
        backend: ``"libigl"``, ``"scipy"`` or None (libigl when available).
    """
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3)
    _check_target_type("closest_points", target, (TargetSurface, AnalyticSphere))
    if len(P) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    if isinstance(target, AnalyticSphere):
        return target.closest_points(P), np.full(len(P), -1, dtype=np.int64)
    backend = backend or closest_point_backend()
    if backend == "libigl":
        if _igl is None:
            raise TargetError("closest_points: libigl is not installed")
        tree = target._search("libigl")
        V, F = target._mesh()
        _, I, C = tree.squared_distance(V, F, P)
        return np.asarray(C), np.asarray(I, dtype=np.int64)
    if backend != "scipy":
        raise TargetError(f"closest_points: backend = {backend!r}, expected 'libigl' or 'scipy'")
    return target._search("scipy")(P)


# --- the paper's vector distance map ----------------------------------------------------------

@dataclasses.dataclass
class DistanceMap:
    """Vector distance d(x) = x − C(x) sampled on a regular grid, trilinear lookup.

    Attributes:
        origin: (3,) coordinates of grid node (0, 0, 0).
        spacing: (3,) grid spacing in physical units.
        values: (nx, ny, nz, 3) distance vectors at the grid nodes.
        name: Name of the moving surface it is the target of.
    """

    origin: np.ndarray
    spacing: np.ndarray
    values: np.ndarray
    name: str = "target"

    @classmethod
    def from_surface(cls, target: TargetSurface | AnalyticSphere,
                     spacing: float | Sequence[float], *,
                     padding: float | None = None) -> DistanceMap:
        """Sample the exact vector distance to a target surface (triangles, or an exact
        sphere) on a grid covering its bounding box plus ``padding`` (default 10 grid
        cells). A node at an analytic sphere's centre, where every point of the sphere is
        closest, takes the closest point c + R e_z."""
        _check_target_type("DistanceMap.from_surface", target, (TargetSurface, AnalyticSphere))
        h = np.broadcast_to(np.asarray(spacing, dtype=float), (3,)).copy()
        if np.any(h <= 0):
            raise TargetError(f"distance map for {target.name!r}: spacing = {spacing} must be > 0")
        pad = 10 * h.max() if padding is None else float(padding)
        if isinstance(target, AnalyticSphere):
            lo = np.asarray(target.center) - target.radius - pad
            hi = np.asarray(target.center) + target.radius + pad
        else:
            lo = target.vertices.min(axis=0) - pad
            hi = target.vertices.max(axis=0) + pad
        n = np.ceil((hi - lo) / h).astype(int) + 1
        axes = [lo[i] + h[i] * np.arange(n[i]) for i in range(3)]
        X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        if isinstance(target, AnalyticSphere):
            # every point of the sphere is closest to its centre: a node there takes c + R e_z
            c = np.asarray(target.center)
            at_centre = ~(np.linalg.norm(X - c, axis=1) > 1e-12 * target.radius)
            C = np.empty_like(X)
            C[at_centre] = c + [0.0, 0.0, target.radius]
            C[~at_centre] = target.closest_points(X[~at_centre])
        else:
            C, _ = closest_points(X, target)
        return cls(origin=lo, spacing=h, values=(X - C).reshape(*n, 3), name=target.name)

    def __call__(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d, J): trilinear d(P) (n, 3) and its Jacobian ∂d/∂P (n, 3, 3)."""
        P = np.asarray(P, dtype=float).reshape(-1, 3)
        n = np.array(self.values.shape[:3])
        s = (P - self.origin) / self.spacing
        tol = 1e-9  # the grid's own last node must not be refused for a rounding ulp
        outside = np.any((s < -tol) | (s > n - 1 + tol), axis=1)
        if np.any(outside):
            raise TargetError(f"distance map {self.name!r}: {int(outside.sum())} point(s) outside "
                              f"the grid [{self.origin}, {self.origin + (n - 1) * self.spacing}]")
        s = np.clip(s, 0, n - 1)
        i0 = np.minimum(np.floor(s).astype(int), n - 2)
        t = s - i0
        d = np.zeros((len(P), 3))
        J = np.zeros((len(P), 3, 3))
        for corner in range(8):
            o = np.array([(corner >> k) & 1 for k in range(3)])
            w = np.where(o, t, 1 - t)  # (n, 3) factors
            dw = np.where(o, 1.0, -1.0) / self.spacing  # derivative of each factor
            val = self.values[i0[:, 0] + o[0], i0[:, 1] + o[1], i0[:, 2] + o[2]]
            weight = w.prod(axis=1)
            d += weight[:, None] * val
            for k in range(3):
                others = np.prod(np.delete(w, k, axis=1), axis=1)
                J[:, :, k] += (dw[k] * others)[:, None] * val
        return d, J


# --- Φ on point sets --------------------------------------------------------------------------

#: the target types that :func:`residuals` and :func:`residual_jacobian` accept
Target = TargetSurface | AnalyticSphere | DistanceMap
_TARGET_TYPES = (TargetSurface, AnalyticSphere, DistanceMap)


def _check_target_type(where: str, target: object, types: tuple[type, ...]) -> None:
    """Refuse a target of another type, naming it and the types expected."""
    if not isinstance(target, types):
        name = getattr(target, "name", None)
        what = f"target {name!r}" if isinstance(name, str) else "the target"
        raise TargetError(f"{where}: {what} is a {type(target).__name__}, expected "
                          f"{' or '.join(t.__name__ for t in types)}")


def residuals(P: np.ndarray, target: Target) -> tuple[np.ndarray, np.ndarray]:
    """(d, g): distance vectors at points P and ∂(½|d|²)/∂P for one target.

    g = d for triangles (where the closest point is unique) and for an
    :class:`AnalyticSphere` (exactly, see there); Jᵀd with the interpolant's Jacobian J for
    a :class:`DistanceMap`.
    """
    _check_target_type("residuals", target, _TARGET_TYPES)
    if isinstance(target, DistanceMap):
        d, J = target(P)
        return d, np.einsum("nij,ni->nj", J, d)
    if isinstance(target, AnalyticSphere):
        return target.residuals(P)
    C, _ = closest_points(P, target)
    d = P - C
    return d, d


#: below this fraction of the target's bounding-box diagonal a distance vector has no
#: direction to trust (:func:`residual_jacobian` then takes the interpolated vertex normal)
ZERO_DISTANCE = 1e-9


def residual_jacobian(P: np.ndarray, target: Target) -> np.ndarray:
    """∂d/∂P (n, 3, 3) for Gauss–Newton estimates: m mᵀ, m = d/|d| the direction of the
    distance vector, for triangles (exact mode; the gradient of the distance, so Jᵀd = d,
    the exact gradient); the exact I − (R/ρ)(I − n nᵀ) of an :class:`AnalyticSphere`; or
    the interpolant's Jacobian (map mode).

    m equals the closest triangle's normal where the closest point lies inside it, and it
    does not depend on which triangle is reported where the closest point lies on an edge
    or a vertex that several share: there the triangles tie, the last bits of P decide
    which one the search returns, and their normals differ (measured: one vertex's switch
    between two normals 4.5° apart moved a profiled ln E step by 3 % and a run's E by
    4.4e-5 between 1 and 2 ranks). At a distance below :data:`ZERO_DISTANCE` of the
    target's size (a vertex on its target: every vertex at the truth of same-mesh exact
    targets) d has no direction, and m is the target's vertex normals interpolated at the
    closest point — not a triangle's normal, which at a target vertex is one of its fan's,
    picked by the tie."""
    _check_target_type("residual_jacobian", target, _TARGET_TYPES)
    if isinstance(target, DistanceMap):
        return target(P)[1]
    if isinstance(target, AnalyticSphere):
        return target.jacobian(P)
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3)
    C, I = closest_points(P, target)
    return _distance_jacobian(P, C, I, target)


def _distance_jacobian(P: np.ndarray, C: np.ndarray, I: np.ndarray, target: TargetSurface
                       ) -> np.ndarray:
    """:func:`residual_jacobian` of a triangle target from the closest points C on its
    triangles I."""
    m = P - C
    dist = np.linalg.norm(m, axis=1)
    V = target.vertices
    tiny = dist <= ZERO_DISTANCE * float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    m[~tiny] /= dist[~tiny, None]
    if np.any(tiny):
        m[tiny] = _interpolated_normals(target, C[tiny], I[tiny])
    return m[:, :, None] * m[:, None, :]


def closest_point_jacobian(P: np.ndarray, target: Target) -> np.ndarray:
    """∂d/∂P (n, 3, 3) of the distance *vectors* d = P − C(P), exactly where C is smooth:
    n nᵀ where the closest point lies inside a triangle, I − t tᵀ on an edge of direction
    t, I at a vertex (the point-to-plane, point-to-line and point-to-point models), for
    triangle targets; :func:`residual_jacobian` for the others. Unlike that one (the
    distance's gradient m mᵀ, rank one everywhere) it sees what moving along the target
    costs near edges and vertices — every vertex of same-mesh targets sits on one at the
    truth — so Gauss–Newton steps on it do not slide far along the target and back
    (measured: a force-basis fit on the tube took 50 damped steps and was still 1e-5
    relative off with m mᵀ). Where the closest point is on a boundary between two
    regions the rounding picks one: for steps, not for reported curvatures."""
    _check_target_type("closest_point_jacobian", target, _TARGET_TYPES)
    if not isinstance(target, TargetSurface):
        return residual_jacobian(P, target)
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3)
    C, I = closest_points(P, target)
    return _vector_jacobian(C, I, target)


def _vector_jacobian(C: np.ndarray, I: np.ndarray, target: TargetSurface) -> np.ndarray:
    """:func:`closest_point_jacobian` of a triangle target from the closest points C on its
    triangles I."""
    V, F = target._mesh()
    F = F[I]
    A, B, D = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    M = np.stack([B - A, D - A], axis=2)
    vw = np.linalg.solve(np.einsum("kia,kib->kab", M, M),
                         np.einsum("kia,ki->ka", M, C - A)[:, :, None])[:, :, 0]
    lam = np.c_[1.0 - vw.sum(axis=1), vw]
    on = lam > 1e-7  # the triangle's vertices the closest point is not opposite to
    k = on.sum(axis=1)
    n = np.cross(B - A, D - A)
    n /= np.linalg.norm(n, axis=1)[:, None]
    out = np.broadcast_to(np.eye(3), (len(C), 3, 3)).copy()  # at a vertex
    face = k == 3
    out[face] = n[face, :, None] * n[face, None, :]
    edge = k == 2
    if np.any(edge):
        corners = np.stack([A, B, D], axis=1)[edge]  # (e, 3, 3)
        ends = np.argsort(~on[edge], axis=1, kind="stable")[:, :2]
        rows = np.arange(len(ends))
        t = corners[rows, ends[:, 1]] - corners[rows, ends[:, 0]]
        t /= np.linalg.norm(t, axis=1)[:, None]
        out[edge] -= t[:, :, None] * t[:, None, :]
    return out


def residuals_and_jacobian(P: np.ndarray, target: Target, *, vector: bool = False
                           ) -> tuple[np.ndarray, np.ndarray]:
    """(d, ∂d/∂P) at points P with one closest-point search: the distance vectors of
    :func:`residuals` and :func:`closest_point_jacobian` (``vector``) or
    :func:`residual_jacobian`."""
    _check_target_type("residuals_and_jacobian", target, _TARGET_TYPES)
    if not isinstance(target, TargetSurface):
        return residuals(P, target)[0], residual_jacobian(P, target)
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3)
    C, I = closest_points(P, target)
    J = _vector_jacobian(C, I, target) if vector else _distance_jacobian(P, C, I, target)
    return P - C, J


def _interpolated_normals(target: TargetSurface, C: np.ndarray, I: np.ndarray) -> np.ndarray:
    """Unit normals (up to sign) at points C on triangles I of ``target``: the vertex
    normals of each triangle interpolated with C's barycentric coordinates, each turned to
    the side of the vertex of largest weight (the signs of vertex normals are arbitrary).
    Where C is on an edge or a vertex, whichever of the triangles sharing it I names gives
    the same line (the same vertex normals, the same weights; a pair turned either way
    spans the same line)."""
    V, F = target._mesh()
    F = F[I]
    A, B, D = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    N = target._vertex_normals()[F]  # (k, 3 vertices, 3)
    # barycentric coordinates of C (in the triangle's plane)
    M = np.stack([B - A, D - A], axis=2)
    vw = np.linalg.solve(np.einsum("kia,kib->kab", M, M),
                         np.einsum("kia,ki->ka", M, C - A)[:, :, None])[:, :, 0]
    lam = np.clip(np.c_[1.0 - vw.sum(axis=1), vw], 0.0, 1.0)
    ref = N[np.arange(len(F)), np.argmax(lam, axis=1)]
    N = N * np.where(np.einsum("kvi,ki->kv", N, ref) < 0, -1.0, 1.0)[:, :, None]
    m = np.einsum("kv,kvi->ki", lam, N)
    return m / np.linalg.norm(m, axis=1)[:, None]


def check_targets(surface_names: Sequence[str], targets: Mapping[str, Target]) -> None:
    """Every moving surface has a target and every target a moving surface, and every
    target is a :class:`TargetSurface`, :class:`AnalyticSphere` or :class:`DistanceMap`."""
    for name, t in targets.items():
        if not isinstance(t, _TARGET_TYPES):
            raise TargetError(f"target {name!r} is a {type(t).__name__}, expected "
                              f"{' or '.join(c.__name__ for c in _TARGET_TYPES)}")
    extra = sorted(set(targets) - set(surface_names))
    if extra:
        raise TargetError(f"targets {extra} match no moving surface; moving surfaces are "
                          f"{sorted(surface_names)}")
    missing = sorted(set(surface_names) - set(targets))
    if missing:
        raise TargetError(f"moving surfaces {missing} have no target")


def self_intersections(V: np.ndarray, F: np.ndarray, limit: int = 10) -> list[tuple[int, int]]:
    """Up to ``limit`` pairs of triangles (sharing no vertex) whose interiors cross: an edge
    of one passes through the other. Candidates come from a k-d tree of the centroids within
    the largest triangle diameter; exact segment–triangle tests decide. Not collective."""
    from scipy.spatial import cKDTree  # noqa: PLC0415

    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cen = (A + B + C) / 3.0
    diam = np.max([np.linalg.norm(A - B, axis=1), np.linalg.norm(B - C, axis=1),
                   np.linalg.norm(C - A, axis=1)], axis=0)
    pairs = cKDTree(cen).query_pairs(float(diam.max()), output_type="ndarray")
    if len(pairs) == 0:
        return []
    i, j = pairs[:, 0], pairs[:, 1]
    shared = (F[i][:, :, None] == F[j][:, None, :]).any(axis=(1, 2))
    i, j = i[~shared], j[~shared]
    hit = np.zeros(len(i), dtype=bool)
    for s_, t in ((i, j), (j, i)):  # edges of s_ against triangle t
        a, b, c = A[t], B[t], C[t]
        e1, e2 = b - a, c - a
        for p, q in ((A[s_], B[s_]), (B[s_], C[s_]), (C[s_], A[s_])):
            d = q - p
            h = np.cross(d, e2)
            det = np.einsum("ij,ij->i", e1, h)
            ok = np.abs(det) > 1e-14 * np.linalg.norm(d, axis=1) * diam[t] ** 2
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            w = p - a
            u = inv * np.einsum("ij,ij->i", w, h)
            qv = np.cross(w, e1)
            v = inv * np.einsum("ij,ij->i", d, qv)
            r = inv * np.einsum("ij,ij->i", e2, qv)
            eps = 1e-9
            hit |= ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (r > eps) & (r < 1 - eps)
    k = np.flatnonzero(hit)[:limit]
    return [(int(i[n]), int(j[n])) for n in k]


def describe_target(t: Target) -> dict[str, object]:
    """What a result records of a target: its kind and source; for triangles their counts,
    whether the surface is open, the rim mode that applied (open surfaces only) and the
    denoising's noise estimate; for an analytic sphere its radius and centre; for a
    distance map its grid."""
    if isinstance(t, TargetSurface):
        n_rim = 0 if t.closed else _rim_edge_count(t.triangles)
        return {"kind": "triangles", "source": t.source, "vertices": len(t.vertices),
                "triangles": len(t.triangles), "open": bool(n_rim), "rim_edges": n_rim,
                "rim": t.rim if n_rim else None, "noise": t.noise}
    if isinstance(t, AnalyticSphere):
        return {"kind": "analytic sphere", "source": t.source, "radius": t.radius,
                "center": list(t.center)}
    if isinstance(t, DistanceMap):
        return {"kind": "distance map", "shape": list(t.values.shape[:3]),
                "spacing": np.asarray(t.spacing, dtype=float).tolist(),
                "origin": np.asarray(t.origin, dtype=float).tolist()}
    raise TargetError(f"describe_target: {type(t).__name__} is not a target")


def _edge_counts(F: np.ndarray) -> np.ndarray:
    """How many of the triangles share each of their distinct edges."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(E, axis=0, return_counts=True)[1]


def _is_closed(F: np.ndarray) -> bool:
    """Whether every edge of the triangles is shared by exactly two of them."""
    return bool(np.all(_edge_counts(F) == 2))


def _rim_edge_count(F: np.ndarray) -> int:
    """How many edges only one of the triangles has (an open surface's rim)."""
    return int(np.sum(_edge_counts(F) == 1))


def _area(V: np.ndarray, F: np.ndarray) -> float:
    return float(0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]),
                                      axis=1).sum())


#: a target's area may differ from its moving surface's by at most this factor
AREA_RATIO_LIMIT = 4.0
#: the RMS distance of a moving surface to its target may be at most this fraction of the
#: surface's size (bounding-box diagonal)
DISTANCE_LIMIT = 0.5


def check_target_placement(surfaces: Mapping[str, tuple[np.ndarray, np.ndarray]],
                           targets: Mapping[str, Target]) -> None:
    """Refuse targets that cannot be the deformed moving surfaces they are matched with, with
    the numbers that show it: an open target of a closed moving surface (a hole in the
    segmentation), a target that intersects itself, an area more than ``AREA_RATIO_LIMIT``
    times larger or smaller (wrong units: cm against mm is 100×; closed surfaces only), an
    RMS distance from the surface's vertices larger than ``DISTANCE_LIMIT`` of the surface's
    size (bounding-box diagonal: another coordinate frame or unit, another surface's
    target), or two surfaces each at least twice as close to the other's target as to their
    own (swapped names).
    Not every swap shows: on two concentric spheres the swapped targets are a deformation
    the model can produce (the outer surface pushed onto the inner's target).
    Not collective (global arrays): the same answer on every rank.

    An :class:`AnalyticSphere` is checked like triangles (area 4πR²; it cannot intersect
    itself).

    Args:
        surfaces: Moving-surface name → (vertex coordinates, triangles), global.
        targets: Name → target (distance maps are not checked).
    """
    exact = {n: t for n, t in targets.items()
             if isinstance(t, (TargetSurface, AnalyticSphere)) and n in surfaces}
    rms: dict[tuple[str, str], float] = {}

    def dist(s: str, t: str) -> float:
        if (s, t) not in rms:
            X = surfaces[s][0]
            rms[s, t] = float(np.sqrt(np.mean(np.sum((X - closest_points(X, exact[t])[0]) ** 2,
                                                     axis=1))))
        return rms[s, t]

    for name, t in exact.items():
        X, T = surfaces[name]
        n_rim = (_rim_edge_count(t.triangles) if isinstance(t, TargetSurface) and not t.closed
                 else 0)
        surface_closed = _is_closed(T)
        if n_rim and surface_closed:
            raise TargetError(
                f"target {name!r} ({t.source}) is open ({n_rim} boundary edges) but its moving "
                f"surface {name!r} is closed: expected a closed surface (a hole or a cut in "
                "the segmentation?)")
        a_s = _area(X, T)
        a_t = t.area if isinstance(t, AnalyticSphere) else _area(t.vertices, t.triangles)
        ratio = a_t / a_s if a_s > 0 else np.inf
        # areas compare only when both are closed (an open face's target may be cut larger)
        if not n_rim and surface_closed and not (1 / AREA_RATIO_LIMIT <= ratio <= AREA_RATIO_LIMIT):
            raise TargetError(
                f"target {name!r}: its area {a_t:.4g} is {ratio:.3g} times that of the moving "
                f"surface {name!r} ({a_s:.4g}); expected within 1/{AREA_RATIO_LIMIT:g} … "
                f"{AREA_RATIO_LIMIT:g} (wrong units? a factor 10 in length is 100 in area)")
        crossing = ([] if isinstance(t, AnalyticSphere)
                    else self_intersections(t.vertices, t.triangles, limit=3))
        if crossing:
            raise TargetError(f"target {name!r} ({t.source}) intersects itself: triangles "
                              f"{crossing} cross (a segmentation surface must not)")
        size = float(np.linalg.norm(X.max(axis=0) - X.min(axis=0)))
        if dist(name, name) > DISTANCE_LIMIT * size:
            raise TargetError(
                f"target {name!r}: the moving surface {name!r} is {dist(name, name):.4g} (RMS) "
                f"from it, and {size:.4g} across (bounding-box diagonal); expected at most "
                f"{DISTANCE_LIMIT:g} × its size (another coordinate frame or unit, or another "
                "surface's target?)")
    names = sorted(exact)
    for i, s_ in enumerate(names):
        for t in names[i + 1:]:
            if dist(s_, t) < 0.5 * dist(s_, s_) and dist(t, s_) < 0.5 * dist(t, t):
                raise TargetError(
                    f"targets {s_!r} and {t!r} look swapped: surface {s_!r} is "
                    f"{dist(s_, t):.4g} (RMS) from target {t!r} but {dist(s_, s_):.4g} from its "
                    f"own, and {t!r} is {dist(t, s_):.4g} from {s_!r}'s but {dist(t, t):.4g} "
                    "from its own")
