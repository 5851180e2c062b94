"""Target surfaces and the surface misfit: exact closest points, the distance map, validation.

Φ = ½ Σ_v |d(p_v)|², d(p) = p − C(p) with C the closest point on the target triangles
(exact mode) or the trilinear interpolant d̃ of d sampled on a grid (map mode). Everything
here is numpy on global arrays (nothing collective) except the ReducedFunctional checks at
the end, which fail before any collective operation on every rank alike.
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import dataclasses

import meshio
import numpy as np
import pytest
from scipy.spatial import cKDTree
from conftest import match_points

from femreg_fenicsx import ForwardProblem, TargetError
from femreg_fenicsx.misfit import (DistanceMap, TargetSurface, check_targets,
                                   closest_point_backend, closest_point_jacobian,
                                   closest_points,
                                   jet_denoise, point_triangle_closest,
                                   residual_jacobian, residuals, sphere_target,
                                   vertex_normals)
from femreg_fenicsx.misfit import _merge_duplicates
from femreg_fenicsx.reduced import ReducedFunctional

CENTER = np.array([0.1, -0.2, 0.3])


def unit_vectors(n: int, seed: int) -> np.ndarray:
    u = np.random.default_rng(seed).standard_normal((n, 3))
    return u / np.linalg.norm(u, axis=1)[:, None]


def ellipsoid_target(name: str = "ellipsoid") -> TargetSurface:
    """A closed surface with long thin, unequal triangles (stresses the candidate search)."""
    s = sphere_target(name, 1.0, subdivisions=2)
    rng = np.random.default_rng(3)
    V = s.vertices * np.array([3.0, 1.0, 0.3]) * (1 + 0.05 * rng.standard_normal((len(s.vertices), 1)))
    return TargetSurface(name=name, vertices=V + CENTER, triangles=s.triangles)


def query_points(target: TargetSurface, n: int = 120, seed: int = 0) -> np.ndarray:
    """Points inside, near (within 1e-3 of the scale) and far (2-10 x the scale) from a
    target, plus its vertices, edge midpoints and the centre itself (last; for a sphere
    it is equidistant from many triangles)."""
    rng = np.random.default_rng(seed)
    V, F = target.vertices, target.triangles
    c = V.mean(axis=0)
    scale = np.ptp(V, axis=0).max() / 2
    inside = c + 0.9 * (V[rng.integers(0, len(V), n)] - c) * rng.uniform(0, 1, (n, 1))
    inside += 0.02 * scale * rng.standard_normal((n, 3))  # off the symmetry rays (no ties)
    k = rng.integers(0, len(V), n)
    near = V[k] + 1e-3 * scale * rng.standard_normal((n, 3))
    far = c + scale * rng.uniform(2, 10, (n, 1)) * unit_vectors(n, seed + 1)
    mids = 0.5 * (V[F[:20, 0]] + V[F[:20, 1]])
    return np.vstack([inside, near, far, V[:20], mids, c[None, :]])


def brute_force(P: np.ndarray, target: TargetSurface) -> tuple[np.ndarray, np.ndarray]:
    """(closest points, distances) over all point-triangle pairs."""
    V, F = target.vertices, target.triangles
    n, m = len(P), len(F)
    Q = np.repeat(P, m, axis=0)
    T = np.tile(np.arange(m), n)
    C = point_triangle_closest(Q, V[F[T, 0]], V[F[T, 1]], V[F[T, 2]]).reshape(n, m, 3)
    dist = np.linalg.norm(C - P[:, None, :], axis=2)
    best = np.argmin(dist, axis=1)
    return C[np.arange(n), best], dist[np.arange(n), best]


# --- exact closest points ----------------------------------------------------------------------

def test_point_triangle_closest_is_the_projection():
    """c = point_triangle_closest(p, T) lies in T and satisfies (p − c)·(q − c) ≤ 0 for all
    q in T (the projection's variational inequality; linear in q, so T's vertices suffice)."""
    rng = np.random.default_rng(7)
    n = 4000
    A, B, C = (rng.standard_normal((n, 3)) for _ in range(3))
    P = 2.0 * rng.standard_normal((n, 3))
    P[:500] = A[:500] + 0.3 * (B[:500] - A[:500]) + 0.3 * (C[:500] - A[:500])  # in-plane
    X = point_triangle_closest(P, A, B, C)
    # barycentric coordinates of X (least squares in the triangle's plane)
    M = np.stack([B - A, C - A], axis=2)  # (n, 3, 2)
    vw = np.linalg.solve(np.einsum("nki,nkj->nij", M, M),
                         np.einsum("nki,nk->ni", M, X - A)[:, :, None])[:, :, 0]
    assert np.max(np.linalg.norm(A + np.einsum("nij,nj->ni", M, vw) - X, axis=1)) < 1e-12
    assert vw.min() > -1e-12 and np.max(vw.sum(axis=1)) < 1 + 1e-12
    worst = max(float(np.max(np.einsum("ij,ij->i", P - X, Q - X))) for Q in (A, B, C))
    assert worst < 1e-12
    np.testing.assert_allclose(X[:500], P[:500], atol=1e-12)


@pytest.mark.parametrize("shape", ["sphere", "ellipsoid"])
def test_closest_points_exact_against_brute_force(shape):
    """The KD-tree candidate search finds the global closest point: distances and points
    agree with the minimum over all triangles to 1e-12, for points inside, near and far."""
    target = (sphere_target("s", 1.3, CENTER, subdivisions=2) if shape == "sphere"
              else ellipsoid_target())
    P = query_points(target)
    C_ref, d_ref = brute_force(P, target)
    for backend in sorted({"scipy", closest_point_backend()}):
        C, I = closest_points(P, target, backend=backend)
        d = np.linalg.norm(P - C, axis=1)
        np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(C[:-1], C_ref[:-1], rtol=0, atol=1e-12)  # not the centre
        # the reported triangle carries the closest point
        V, F = target.vertices, target.triangles[I]
        on_tri = point_triangle_closest(P, V[F[:, 0]], V[F[:, 1]], V[F[:, 2]])
        np.testing.assert_allclose(on_tri, C, rtol=0, atol=1e-12)
    # points on the surface are their own closest points
    np.testing.assert_allclose(closest_points(target.vertices, target)[0], target.vertices,
                               atol=1e-14)
    assert closest_points(np.zeros((0, 3)), target)[0].shape == (0, 3)


@pytest.mark.skipif(closest_point_backend() != "libigl",
                    reason="libigl (igl) is not installed: only the scipy backend exists here")
def test_libigl_and_scipy_backends_agree():
    target = ellipsoid_target()
    P = query_points(target, n=500, seed=5)
    C1, _ = closest_points(P, target, backend="libigl")
    C2, _ = closest_points(P, target, backend="scipy")
    np.testing.assert_allclose(np.linalg.norm(P - C1, axis=1), np.linalg.norm(P - C2, axis=1),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(C1, C2, rtol=0, atol=1e-12)


def test_unknown_backend():
    with pytest.raises(TargetError, match="backend"):
        closest_points(np.zeros((1, 3)), sphere_target("s", 1.0, subdivisions=1), backend="cgal")


def _edge_points(target: TargetSurface, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Points above the midpoints of edges that two triangles share, along the mean of
    their normals, whose closest point is that midpoint (a tie between the two triangles;
    where the surface is convex), and the two triangles' unit normals (k, 2, 3)."""
    V, F = target.vertices, target.triangles
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.linalg.norm(n, axis=1)[:, None]
    n *= np.sign(np.einsum("ij,ij->i", n, V[F].mean(axis=1) - V.mean(axis=0)))[:, None]
    seen: dict[tuple[int, int], int] = {}
    P, M, N = [], [], []
    for t, tri in enumerate(F[:200]):
        for a, b in ((0, 1), (1, 2), (2, 0)):
            e = (min(tri[a], tri[b]), max(tri[a], tri[b]))
            if e in seen:
                m = n[t] + n[seen[e]]
                M.append(0.5 * (V[e[0]] + V[e[1]]))
                P.append(M[-1] + offset * m / np.linalg.norm(m))
                N.append((n[t], n[seen[e]]))
            else:
                seen[e] = t
    P, M, N = np.array(P), np.array(M), np.array(N)
    on_edge = np.linalg.norm(closest_points(P, target)[0] - M, axis=1) < 1e-12
    return P[on_edge], N[on_edge]


@pytest.mark.serial
def test_residual_jacobian_is_the_distance_gradient_and_tie_free():
    """The Gauss–Newton Jacobian of a triangle target is m mᵀ, m = d/|d|: Jᵀd = d (the
    exact gradient) at every point, the closest triangle's n nᵀ inside a triangle, and
    above an edge that two triangles share (a tie: the last bits of P decide which one the
    search reports) it is the same whichever wins, not either triangle's n nᵀ. On its
    target (d = 0, no direction) a point gets the vertex normals interpolated, tie-free too."""
    target = ellipsoid_target()
    P = query_points(target)[:-1]  # (not the centre: equidistant from many triangles)
    J = residual_jacobian(P, target)
    d, g = residuals(P, target)
    np.testing.assert_allclose(np.einsum("nij,ni->nj", J, d), g, atol=1e-13)
    # rank-one orthogonal projectors
    np.testing.assert_allclose(np.einsum("nij,njk->nik", J, J), J, atol=1e-13)
    np.testing.assert_allclose(np.trace(J, axis1=1, axis2=2), 1.0, atol=1e-13)
    # inside a triangle (points just off the triangle centroids): the triangle's normal
    V, F = target.vertices, target.triangles
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.linalg.norm(n, axis=1)[:, None]
    Q = V[F].mean(axis=1) + 1e-4 * n
    _, I = closest_points(Q, target)
    inside = I == np.arange(len(F))
    assert inside.sum() > 0.9 * len(F)
    np.testing.assert_allclose(residual_jacobian(Q[inside], target),
                               n[inside][:, :, None] * n[inside][:, None, :], atol=1e-9)
    # above shared edges: the direction of d, between the two normals
    E, N = _edge_points(target, 0.05)
    assert len(E) > 50
    JE = residual_jacobian(E, target)
    dE, _ = residuals(E, target)
    m = dE / np.linalg.norm(dE, axis=1)[:, None]
    np.testing.assert_allclose(JE, m[:, :, None] * m[:, None, :], atol=1e-13)
    mean = N.sum(axis=1) / np.linalg.norm(N.sum(axis=1), axis=1)[:, None]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", m, mean)), 1.0, atol=1e-12)
    bent = np.einsum("ij,ij->i", N[:, 0], N[:, 1]) < 1 - 1e-4  # the normals differ
    assert bent.sum() > 50
    for k in range(2):
        face = N[bent, k, :, None] * N[bent, k, None, :]
        assert np.min(np.abs(JE[bent] - face).max(axis=(1, 2))) > 1e-5
    # the same surface with its triangles in another order: the same Jacobian above the ties
    perm = np.random.default_rng(1).permutation(len(F))
    other = TargetSurface(name="ellipsoid", vertices=V, triangles=F[perm][:, [1, 2, 0]])
    np.testing.assert_allclose(residual_jacobian(E, other), JE, atol=1e-12)
    # on the target (d = 0): at a vertex its vertex normal, at an edge's midpoint the mean
    # of its two vertices' normals — whichever triangle of the fan the search reports
    N = vertex_normals(V, F)
    on = residual_jacobian(V[:5], target)
    np.testing.assert_allclose(on, N[:5, :, None] * N[:5, None, :], atol=1e-12)
    np.testing.assert_allclose(residual_jacobian(V[:5], other), on, atol=1e-12)
    a, b = F[:20, 0], F[:20, 1]
    mid = N[a] + N[b] * np.sign(np.einsum("ij,ij->i", N[a], N[b]))[:, None]
    mid /= np.linalg.norm(mid, axis=1)[:, None]
    on = residual_jacobian(0.5 * (V[a] + V[b]), target)
    np.testing.assert_allclose(on, mid[:, :, None] * mid[:, None, :], atol=1e-9)
    np.testing.assert_allclose(residual_jacobian(0.5 * (V[a] + V[b]), other), on, atol=1e-9)


# --- the icosphere and Φ on a sphere -----------------------------------------------------------

def sagitta(target: TargetSurface, center: np.ndarray, radius: float) -> float:
    """s = r − min over triangles of the distance from the centre to the triangle: the
    surface lies between the spheres of radius r − s and r."""
    V, F = target.vertices, target.triangles
    X = point_triangle_closest(np.tile(center, (len(F), 1)), V[F[:, 0]], V[F[:, 1]], V[F[:, 2]])
    return float(radius - np.linalg.norm(X - center, axis=1).min())


@pytest.mark.parametrize("k", [0, 2, 5])
def test_sphere_target_vertices_on_the_sphere(k):
    r = 2.5
    t = sphere_target("s", r, CENTER, subdivisions=k)
    assert t.vertices.shape == (10 * 4**k + 2, 3)
    assert t.triangles.shape == (20 * 4**k, 3)
    np.testing.assert_allclose(np.linalg.norm(t.vertices - CENTER, axis=1), r, rtol=1e-14)
    # enclosed volume between the inscribed spheres r - s and r; s shrinks 4x per subdivision
    s = sagitta(t, CENTER, r)
    V, F = t.vertices - CENTER, t.triangles
    vol = abs(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum()) / 6
    assert 4 / 3 * np.pi * (r - s) ** 3 < vol < 4 / 3 * np.pi * r**3
    assert 0 < s < r * 0.3 / 4**k  # 0.205 r for the icosahedron, 2.85e-4 r at k = 5


def test_sphere_target_rejects_bad_radius():
    with pytest.raises(TargetError, match="radius"):
        sphere_target("s", 0.0)


@pytest.mark.parametrize("delta", [0.05, -0.05])
def test_phi_on_offset_sphere(delta):
    """Points at radius r + δ against sphere_target(r): Φ ≈ ½ N δ².

    Tolerance: the icosphere lies between the spheres of radius r − s and r (s from its
    triangles, 2.8e-4 r at subdivisions=5), so each distance lies in [|δ|, |δ| + s] outside
    and [|δ| − s, |δ|] inside, i.e. ½N δ² ≤ Φ ≤ ½N (|δ| + s)² (outside) and
    ½N (|δ| − s)² ≤ Φ ≤ ½N δ² (inside): a relative band of about 2 s/|δ| ≈ 1.1 %.
    """
    r, N = 1.0, 2000
    t = sphere_target("s", r, CENTER, subdivisions=5)
    s = sagitta(t, CENTER, r)
    assert s < 3e-4
    P = CENTER + (r + delta) * unit_vectors(N, 11)
    d, g = residuals(P, t)
    np.testing.assert_array_equal(g, d)  # exact mode: ∂(½|d|²)/∂p = d
    phi = 0.5 * float(np.sum(d * d))
    a = abs(delta)
    lo, hi = (a, a + s) if delta > 0 else (a - s, a)
    assert 0.5 * N * lo**2 * (1 - 1e-12) <= phi <= 0.5 * N * hi**2 * (1 + 1e-12)
    assert abs(phi / (0.5 * N * delta**2) - 1) < 2.1 * s / a


# --- the distance map --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sphere4():
    return sphere_target("s", 1.0, CENTER, subdivisions=4)


@pytest.fixture(scope="module")
def sphere4_maps(sphere4):
    """Distance maps of the subdivisions=4 icosphere at spacings 0.2 and 0.1."""
    return {h: DistanceMap.from_surface(sphere4, h, padding=0.2) for h in (0.2, 0.1)}


@pytest.mark.parametrize("delta", [0.05, -0.05])
def test_map_and_exact_phi_agree_within_grid_resolution(sphere4, sphere4_maps, delta):
    """|Φ_map − Φ_exact| ≤ N (|δ| e + e²/2), e = max |d̃ − d| (Cauchy–Schwarz on
    ½|d̃|² − ½|d|² = d·(d̃ − d) + ½|d̃ − d|², |d| ≈ |δ|), and a priori

        e ≤ (√3/8) h² Σ_k max|∂_kk d_i| + 2 s ≤ 0.75 h² r / ρ_min² + 2 s,

    the trilinear error bound for the smooth sphere distance d = x (1 − r/|x|)
    (|∂_kk (x_i/|x|)| ≤ 1.155/|x|²; ρ_min = | |δ| − r | − √3 h the closest a grid cell
    around the points comes to the centre) plus twice the icosphere's sagitta s (the
    polyhedron's d is within s of the sphere's, and interpolation is max-norm stable).
    Φ_map − Φ_exact is O(h²): halving h must shrink it by at least 3 (it is ~4).
    """
    r, N = 1.0, 2000
    s = sagitta(sphere4, CENTER, r)
    P = CENTER + (r + delta) * unit_vectors(N, 12)
    d, _ = residuals(P, sphere4)
    phi = 0.5 * float(np.sum(d * d))
    diffs = {}
    for h, dmap in sphere4_maps.items():
        dm, _ = residuals(P, dmap)
        e = float(np.max(np.linalg.norm(dm - d, axis=1)))
        rho_min = r + delta - np.sqrt(3) * h
        assert e <= 0.75 * h**2 * r / rho_min**2 + 2 * s
        diffs[h] = abs(0.5 * float(np.sum(dm * dm)) - phi)
        d_max = float(np.max(np.linalg.norm(d, axis=1)))
        assert diffs[h] <= N * (d_max * e + 0.5 * e**2)
    assert diffs[0.1] < diffs[0.2] / 3
    assert diffs[0.1] < 0.08 * phi


def points_inside_cells(dmap: DistanceMap, n: int, seed: int, margin: float = 0.1) -> np.ndarray:
    """Random points whose fractional cell coordinates lie in [margin, 1 − margin]."""
    rng = np.random.default_rng(seed)
    shape = np.array(dmap.values.shape[:3])
    cells = rng.integers(0, shape - 1, (n, 3))
    frac = rng.uniform(margin, 1 - margin, (n, 3))
    return dmap.origin + (cells + frac) * dmap.spacing


def test_map_gradient_is_the_interpolant_derivative(sphere4_maps):
    """g = Jᵀ d̃ is the exact derivative of ½|d̃|²: d̃ is linear along each axis inside a
    cell, so ½|d̃|² is quadratic there and a central difference inside the cell is exact
    up to rounding. J is likewise checked against differences of d̃."""
    dmap = sphere4_maps[0.2]
    P = points_inside_cells(dmap, 3000, seed=2)
    d, g = residuals(P, dmap)
    _, J = dmap(P)
    eta = 1e-3 * dmap.spacing[0]  # stays inside the cell (margin 0.1 cells)
    g_fd = np.zeros_like(g)
    J_fd = np.zeros_like(J)
    for k in range(3):
        e = np.zeros(3)
        e[k] = eta
        dp, _ = dmap(P + e)
        dm_, _ = dmap(P - e)
        g_fd[:, k] = (0.5 * np.sum(dp * dp, axis=1) - 0.5 * np.sum(dm_ * dm_, axis=1)) / (2 * eta)
        J_fd[:, :, k] = (dp - dm_) / (2 * eta)
    assert np.max(np.abs(g - g_fd)) <= 1e-9 * np.max(np.abs(g))
    assert np.max(np.abs(J - J_fd)) <= 1e-9 * np.max(np.abs(J))


def test_map_reproduces_nodes_and_affine_fields(sphere4, sphere4_maps):
    """d̃ equals the exact d at grid nodes, and trilinear lookup is exact for affine fields."""
    dmap = sphere4_maps[0.2]
    shape = np.array(dmap.values.shape[:3])
    idx = np.random.default_rng(4).integers(0, shape - 1, (300, 3))  # (last node: see below)
    X = dmap.origin + idx * dmap.spacing
    d_exact = X - closest_points(X, sphere4)[0]
    np.testing.assert_allclose(dmap(X)[0], d_exact, rtol=0, atol=1e-12)
    A = np.array([[1.0, 2.0, -0.5], [0.3, -1.0, 0.0], [0.0, 0.7, 2.0]])
    b = np.array([0.1, 0.2, 0.3])
    axes = [dmap.origin[i] + dmap.spacing[i] * np.arange(shape[i]) for i in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    affine = DistanceMap(origin=dmap.origin, spacing=dmap.spacing, values=G @ A.T + b)
    P = points_inside_cells(dmap, 500, seed=6, margin=0.0)
    dP, JP = affine(P)
    np.testing.assert_allclose(dP, P @ A.T + b, atol=1e-12)
    np.testing.assert_allclose(JP, np.broadcast_to(A, JP.shape), atol=1e-11)


def test_map_accepts_its_own_last_grid_node(sphere4_maps):
    dmap = sphere4_maps[0.2]
    n = np.array(dmap.values.shape[:3])
    X = dmap.origin + (n - 1) * dmap.spacing
    np.testing.assert_allclose(dmap(X[None, :])[0][0], dmap.values[-1, -1, -1], atol=1e-12)


def test_map_rejects_points_outside_and_bad_spacing(sphere4, sphere4_maps):
    dmap = sphere4_maps[0.2]
    hi = dmap.origin + (np.array(dmap.values.shape[:3]) - 1) * dmap.spacing
    with pytest.raises(TargetError, match="outside the grid"):
        dmap(np.array([hi + 1e-6]))
    with pytest.raises(TargetError, match="spacing"):
        DistanceMap.from_surface(sphere4, 0.0)


# --- validation --------------------------------------------------------------------------------

def _ico():
    t = sphere_target("s", 1.0, subdivisions=1)
    return t.vertices.copy(), t.triangles.copy()


def _open():
    V, F = _ico()
    return V, F[1:]


def _degenerate():
    V, F = _ico()
    # move a vertex onto the midpoint of the opposite edge of one of its triangles
    a, b, c = F[0]
    V[a] = 0.5 * (V[b] + V[c])
    return V, F


def _nan():
    V, F = _ico()
    V[3, 1] = np.nan
    return V, F


def _bad_index():
    V, F = _ico()
    F[0, 0] = len(V)
    return V, F


def _nonmanifold():
    V, F = _ico()
    a, b = F[0, :2]  # a third and fourth triangle on edge (a, b)
    V = np.vstack([V, [3.0, 3.0, 3.0], [3.0, -3.0, 2.0]])
    return V, np.vstack([F, [a, b, len(V) - 2], [b, a, len(V) - 1]])


@pytest.mark.parametrize("make, match", [
    (_open, "not closed: [1-9][0-9]* boundary edge"),
    (_degenerate, "degenerate"),
    (_nan, "NaN"),
    (_bad_index, "outside"),
    (_nonmanifold, "more than two"),
    (lambda: (_ico()[0][:, :2], _ico()[1]), r"vertices must be an \(n >= 4, 3\)"),
    (lambda: (_ico()[0], _ico()[1][:, :2]), r"triangles must be an \(m >= 4, 3\)"),
    (lambda: (_ico()[0].ravel(), _ico()[1]), "vertices must be"),
    (lambda: (_ico()[0][:3], np.array([[0, 1, 2]] * 4)), "vertices must be"),
], ids=["open", "degenerate", "nan", "index", "nonmanifold", "vertex_shape",
        "triangle_shape", "flat_vertices", "too_few"])
def test_target_surface_validation(make, match):
    V, F = make()
    with pytest.raises(TargetError, match=match) as err:
        TargetSurface(name="prostate", vertices=V, triangles=F)
    assert "'prostate'" in str(err.value)  # the message names the target


def test_check_targets_names():
    t = sphere_target("a", 1.0, subdivisions=1)
    check_targets(["a", "b"], {"a": t, "b": t})
    with pytest.raises(TargetError, match=r"targets \['c'\] match no moving surface"):
        check_targets(["a", "b"], {"a": t, "b": t, "c": t})
    with pytest.raises(TargetError, match=r"moving surfaces \['b'\] have no target"):
        check_targets(["a", "b"], {"a": t})


@pytest.fixture(scope="module")
def box_fp(box_scene, box_mesh):
    fp = ForwardProblem(box_scene, box_mesh)
    yield fp
    fp.destroy()


def test_reduced_functional_checks_target_names(box_fp):
    """Collective-safe: every rank raises the same error before any collective call."""
    t = sphere_target("x", 3.0, (2.0, 2.0, 1.0), subdivisions=1)
    assert sorted(box_fp.surfaces) == ["interface", "top_face"]
    with pytest.raises(TargetError, match=r"\['bogus'\] match no moving surface"):
        ReducedFunctional(box_fp, {"interface": t, "top_face": t, "bogus": t})
    with pytest.raises(TargetError, match=r"\['top_face'\] have no target"):
        ReducedFunctional(box_fp, {"interface": t})
    dmap = DistanceMap.from_surface(t, 1.0, padding=1.0)
    rf = ReducedFunctional(box_fp, {"interface": t, "top_face": dmap})  # mixed modes are fine
    assert rf.n_c == 0 and rf.n_E == 1


# --- files -------------------------------------------------------------------------------------

def assert_same_surface(a: TargetSurface, b: TargetSurface, tol: float) -> None:
    """Same vertices (any order) and same oriented triangles (any order, any rotation)."""
    p = match_points(a.vertices, b.vertices, tol=tol)  # b.vertices[p] == a.vertices
    inv = np.empty_like(p)
    inv[p] = np.arange(len(p))

    def canon(F):
        F = np.asarray(F)
        rolled = np.stack([np.roll(F, -k, axis=1) for k in range(3)])  # (3, m, 3)
        k = np.argmin(F, axis=1)
        return np.sort(rolled[k, np.arange(len(F))].view([("", F.dtype)] * 3).ravel())

    np.testing.assert_array_equal(canon(inv[b.triangles]), canon(a.triangles))


@pytest.mark.serial
@pytest.mark.parametrize("ext", ["stl", "obj", "ply", "vtk"])
def test_from_file_round_trip(tmp_path, ext):
    """Written by meshio, read back by TargetSurface.from_file: the same surface."""
    t = sphere_target("liver", 1.7, CENTER, subdivisions=2)
    path = tmp_path / f"liver.{ext}"
    meshio.write_points_cells(str(path), t.vertices, [("triangle", t.triangles)])
    r = TargetSurface.from_file(path, "liver")
    assert r.name == "liver" and r.source == str(path)
    assert r.vertices.shape == t.vertices.shape and r.triangles.shape == t.triangles.shape
    assert_same_surface(t, r, tol=1e-6 if ext == "stl" else 1e-12)
    # write() round-trips too
    t.write(tmp_path / f"again.{ext}")
    assert_same_surface(t, TargetSurface.from_file(tmp_path / f"again.{ext}", "liver"),
                        tol=1e-6 if ext == "stl" else 1e-12)


@pytest.mark.serial
@pytest.mark.parametrize("ext", ["stl", "obj"])
def test_from_file_merges_duplicate_vertices(tmp_path, ext):
    """A triangle soup (three own vertices per triangle, as STL stores them) is merged into
    a closed surface."""
    t = sphere_target("s", 1.2, CENTER, subdivisions=2)
    soup = t.vertices[t.triangles.ravel()]
    path = tmp_path / f"soup.{ext}"
    if ext == "stl":  # hand-written ASCII STL, full precision
        lines = ["solid soup"]
        for tri in soup.reshape(-1, 3, 3):
            lines += ["facet normal 0 0 0", " outer loop"]
            lines += [f"  vertex {x:.17g} {y:.17g} {z:.17g}" for x, y, z in tri]
            lines += [" endloop", "endfacet"]
        path.write_text("\n".join(lines + ["endsolid soup", ""]))
    else:
        meshio.write_points_cells(str(path), soup,
                                  [("triangle", np.arange(len(soup)).reshape(-1, 3))])
    r = TargetSurface.from_file(path, "s")
    assert r.vertices.shape == t.vertices.shape
    assert_same_surface(t, r, tol=1e-12)


@pytest.mark.serial
def test_from_file_errors(tmp_path):
    with pytest.raises(TargetError, match="does not exist"):
        TargetSurface.from_file(tmp_path / "missing.stl", "s")
    V, F = _open()
    path = tmp_path / "open.obj"
    meshio.write_points_cells(str(path), V, [("triangle", F)])
    with pytest.raises(TargetError, match="not closed") as err:
        TargetSurface.from_file(path, "s")
    assert str(path) in str(err.value)  # names the file
    opened = TargetSurface.from_file(path, "s", closed=False, rim="closest")
    assert not opened.closed and opened.rim == "closest" and len(opened.triangles) == len(F)
    with pytest.raises(TargetError, match="rim = 'flat'"):
        TargetSurface.from_file(path, "s", closed=False, rim="flat")
    bad = tmp_path / "garbage.stl"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(TargetError, match="garbage.stl"):
        TargetSurface.from_file(bad, "s")
    lines = tmp_path / "lines.vtk"
    meshio.write_points_cells(str(lines), V, [("line", F[:, :2])])
    with pytest.raises(TargetError, match="no triangles"):
        TargetSurface.from_file(lines, "s")


# --- PN-triangle smoothing of targets --------------------------------------------------------

def test_pn_smoothing_interpolates_and_removes_facet_bias():
    """Refined PN patches keep the original vertices, stay closed, and put points of the
    smooth surface much closer to the target than flat triangles do (O(h³) vs O(h²))."""
    target = sphere_target("s", 3.0, subdivisions=3)
    rng = np.random.default_rng(11)
    d = rng.standard_normal((3000, 3))
    P = 3.0 * d / np.linalg.norm(d, axis=1)[:, None]  # points on the smooth sphere
    flat = np.linalg.norm(P - closest_points(P, target)[0], axis=1).mean()
    smooth = target.smoothed(2)
    assert smooth.closed and len(smooth.triangles) == 16 * len(target.triangles)
    # every original vertex is a vertex of the refined surface
    dist, _ = cKDTree(smooth.vertices).query(target.vertices)
    assert dist.max() < 1e-12
    pn = np.linalg.norm(P - closest_points(P, smooth)[0], axis=1).mean()
    assert pn < flat / 8
    # orientation of the input triangles does not matter
    flipped = TargetSurface("s", target.vertices, target.triangles[:, [0, 2, 1]])
    np.testing.assert_allclose(np.sort(flipped.smoothed(1).vertices, axis=0),
                               np.sort(target.smoothed(1).vertices, axis=0), atol=1e-12)


# --- denoising of targets (local quadric fits) -----------------------------------------------

def _noisy_sphere(seed: int, sigma: float = 0.0375, radius: float = 3.0, subdivisions: int = 4):
    """Icosphere vertices moved along their normals by N(0, sigma²) (and the clean ones)."""
    t = sphere_target("s", radius, subdivisions=subdivisions)
    n = t.vertices / radius
    eps = np.random.default_rng(seed).normal(scale=sigma, size=(len(n), 1))
    return t, t.vertices + eps * n


def test_jet_denoise_keeps_a_clean_sphere():
    """A quadric reproduces the sphere: vertices move by O(radius⁴/R³) only."""
    t = sphere_target("s", 3.0, subdivisions=4)
    V = jet_denoise(t.vertices, t.triangles, 0.5)
    assert np.abs(np.linalg.norm(V, axis=1) - 3.0).max() < 2e-4


def test_jet_denoise_reduces_noise_without_shrinking():
    """Normal noise σ = 0.0375 on a sphere of radius 3 (2562 vertices, edge 0.23): the
    spread of the radii falls by more than 2× and their mean stays where the noisy mean
    is, to 2e-4. (Tangential positions from the noisy points put the mean about
    2σ²/R ≈ 8e-4 inside; Laplacian smoothing shrinks the sphere more still.)"""
    for seed in range(3):
        t, Vn = _noisy_sphere(seed)
        r_noisy = np.linalg.norm(Vn, axis=1)
        den = TargetSurface("s", Vn, t.triangles).denoised(0.5)
        r = np.linalg.norm(den.vertices, axis=1)
        assert r.std() < r_noisy.std() / 2
        assert abs(r.mean() - r_noisy.mean()) < 2e-4, (seed, r.mean() - r_noisy.mean())
        assert den.closed and np.array_equal(den.triangles, t.triangles)
        assert "denoised" in den.source


@pytest.mark.parametrize("sigma, rel", [(0.0125, 0.1), (0.0375, 0.1), (0.1, 0.25)])
def test_denoising_estimates_the_noise_it_removes(sigma, rel):
    """The quadric fits' residuals estimate the noise along the normal (their weighted
    residual degrees of freedom Σ w − tr((AᵀWA)⁻¹AᵀW²A) in the denominator): within 10 %
    on a noisy sphere of radius 3 and on an ellipsoid (semi-axes 3, 2, 1.5), over radii
    of 1.5 and 2.5 mean edges (0.23), for noise up to 1 % of the radius; at 3.3 % (0.44
    edges) up to 25 % high (measured 1.155× on the sphere, 1.22× on the ellipsoid at 2.5
    edges: the noisy normals tilt the fit
    frames), high and not low; on a clean sphere below 2e-4 (the quadric's own misfit).
    The plain count of weights n_eff = (Σw)²/Σw² for that denominator made it 1.4× too
    large on Table 1's targets. The estimate is kept by smoothed()."""
    t = sphere_target("s", 3.0, subdivisions=4)
    h = float(np.linalg.norm(t.vertices[t.triangles[:, 0]] - t.vertices[t.triangles[:, 1]],
                             axis=1).mean())
    for shape in ((1.0, 1.0, 1.0), (1.0, 2.0 / 3.0, 0.5)):
        V0 = t.vertices * np.array(shape)
        N = vertex_normals(V0, t.triangles)
        eps = np.random.default_rng(4).normal(scale=sigma, size=(len(V0), 1))
        for radius in (1.5 * h, 2.5 * h):
            den = TargetSurface("s", V0 + eps * N, t.triangles).denoised(radius)
            assert den.noise == pytest.approx(sigma, rel=rel), (shape, radius, den.noise)
            assert den.noise > 0.95 * sigma, (shape, radius, den.noise)
            assert den.smoothed(1).noise == den.noise
    assert TargetSurface("s", t.vertices, t.triangles).denoised(1.5 * h).noise < 2e-4
    assert TargetSurface("s", t.vertices, t.triangles).noise is None


def test_jet_denoise_bad_radius():
    t = sphere_target("s", 3.0, subdivisions=3)
    # radius 0: the surface unchanged (the same vertices, no normals fitted); a positive
    # radius does move vertices (by O(radius^4 / R^3) on a clean sphere, so not by much)
    plain = TargetSurface("s", t.vertices, t.triangles)
    same = plain.denoised(0.0)
    np.testing.assert_array_equal(same.vertices, t.vertices)
    np.testing.assert_array_equal(same.triangles, t.triangles)
    assert same.normals is None and "denoised" not in same.source
    moved = plain.denoised(0.5)
    assert 0 < np.abs(moved.vertices - t.vertices).max() < 1e-2 and moved.normals is not None
    with pytest.raises(TargetError, match="radius"):
        jet_denoise(t.vertices, t.triangles, -1.0)
    with pytest.raises(TargetError, match="neighbours"):
        jet_denoise(t.vertices, t.triangles, 1e-3)  # one ring only: too few for a quadric


def test_merge_duplicates_across_rounding_boundaries():
    """Points 1e-16 apart that straddle any rounding grid are merged (a PN refinement of a
    noisy target once came out open because shared edge points were split)."""
    base = np.array([[0.1, 0.2, 0.3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    half = 0.5e-10  # half the default grid step at unit scale
    for offset in (half, 3 * half, 0.0):
        p = np.array([offset, 0.0, 0.0])
        V = np.vstack([base, p - 1e-17, p + 1e-17, p + [0.0, 1e-6, 0.0]])
        V2, F2 = _merge_duplicates(V, np.array([[4, 1, 2], [5, 2, 3], [6, 1, 3]]))
        assert len(V2) == len(V) - 1, offset
        assert F2[0, 0] == F2[1, 0] != F2[2, 0]


def test_denoised_target_carries_fitted_normals():
    """denoised() keeps the fits' unit normals (radial on a sphere: median error below 5°,
    largest below 15°, for noise σ = 0.16 × the edge) and smoothed() uses them; normals of
    the wrong shape are refused."""
    t, Vn = _noisy_sphere(0)
    den = TargetSurface("s", Vn, t.triangles).denoised(0.5)
    radial = den.vertices / np.linalg.norm(den.vertices, axis=1)[:, None]
    angle = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", den.normals, radial)),
                                         0, 1)))
    assert np.median(angle) < 5 and angle.max() < 15, (np.median(angle), angle.max())
    assert den.smoothed(1).closed
    with pytest.raises(TargetError, match="normals"):
        TargetSurface("s", t.vertices, t.triangles, normals=np.ones((3, 3)))


def test_denoising_an_open_surface_is_refused_with_what_to_do(box_mesh, box_scene):
    """The layered box's top face is an open target surface: denoising it is refused (the
    quadric fit is one-sided at the boundary and ran out of neighbours at the corners) with
    a message saying what to do instead; a closed surface of the same mesh denoises."""
    fp = ForwardProblem(box_scene, box_mesh)
    nodes = fp.surfaces["top_face"]
    top = TargetSurface(name="top_face", vertices=nodes.coords,
                        triangles=fp.surface_triangles("top_face"), closed=False)
    with pytest.raises(TargetError, match=r"open \(\d+ boundary edges\).*radius 0"):
        top.denoised(0.75)
    V, F = _icosphere_like()
    closed = TargetSurface(name="ball", vertices=V, triangles=F)
    assert np.all(np.isfinite(closed.denoised(0.5).vertices))
    fp.destroy()


def _icosphere_like():
    """A closed triangulated sphere of radius 2 (octahedron refined three times)."""
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5],
                  [0, 3, 5]])
    for _ in range(3):
        mid = {}
        newF = []
        Vl = list(V)
        for tri in F:
            m = []
            for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                key = (min(a, b), max(a, b))
                if key not in mid:
                    mid[key] = len(Vl)
                    Vl.append((V[a] + V[b]) / 2)
                m.append(mid[key])
            newF += [[tri[0], m[0], m[2]], [m[0], tri[1], m[1]], [m[2], m[1], tri[2]],
                     [m[0], m[1], m[2]]]
        V, F = np.array(Vl), np.array(newF)
    return 2 * V / np.linalg.norm(V, axis=1)[:, None], F


# --- an open target's rim ---------------------------------------------------------------------

def _open_cap(rim: str = "plane", n: int = 12) -> TargetSurface:
    """A curved open surface: the cap z = 0.2 (x² + y²) + 0.3 x y over the unit square's grid
    (the xy term: a cell's two triangles are not coplanar)."""
    t = np.linspace(0.0, 1.0, n + 1)
    X, Y = np.meshgrid(t, t, indexing="ij")
    x, y = X.ravel(), Y.ravel()
    V = np.c_[x, y, 0.2 * (x**2 + y**2) + 0.3 * x * y]
    k = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    F = np.r_[np.c_[k, k + n + 1, k + 1], np.c_[k + 1, k + n + 1, k + n + 2]]
    return TargetSurface(name="cap", vertices=V, triangles=F, closed=False, rim=rim)


def test_beyond_an_open_targets_rim_only_the_normal_distance_counts():
    """On a flat open square, a point beyond an edge or a corner of its rim keeps only its
    height (rim = "plane": the tangent skirt), not the sideways distance to the rim
    ("closest"); inside the rim both are the closest point; beyond the skirt (0.2 of the
    square's diagonal) the distance is to the skirt's edge; a closed target has no skirt."""
    t = np.linspace(0.0, 1.0, 5)
    X, Y = np.meshgrid(t, t, indexing="ij")
    V = np.c_[X.ravel(), Y.ravel(), np.zeros(25)]
    k = (np.arange(4)[:, None] * 5 + np.arange(4)[None, :]).ravel()
    F = np.r_[np.c_[k, k + 5, k + 1], np.c_[k + 1, k + 5, k + 6]]
    P = np.array([[1.2, 0.55, 0.2],     # beyond the edge x = 1
                  [1.1, 1.15, -0.1],    # beyond the corner (1, 1)
                  [0.4, 0.6, 0.3],      # over the inside
                  [1.0, 0.5, 0.25]])    # over the rim itself
    plane = TargetSurface(name="sq", vertices=V, triangles=F, closed=False)
    closest = TargetSurface(name="sq", vertices=V, triangles=F, closed=False, rim="closest")
    d, g = residuals(P, plane)
    assert np.allclose(d, [[0, 0, 0.2], [0, 0, -0.1], [0, 0, 0.3], [0, 0, 0.25]], atol=1e-14)
    assert np.array_equal(g, d)
    assert np.allclose(residuals(P, closest)[0],
                       [[0.2, 0, 0.2], [0.1, 0.15, -0.1], [0, 0, 0.3], [0, 0, 0.25]], atol=1e-14)
    w = 0.2 * np.sqrt(2.0)  # the skirt's width; its edge x = 1 + w beside the corner's
    far = residuals(np.array([[1.0 + w + 0.3, 0.5, 0.1]]), plane)[0][0]
    assert np.allclose(far, [0.3, 0.0, 0.1], atol=1e-12)
    nn = np.diag([0.0, 0.0, 1.0])
    assert np.allclose(residual_jacobian(P[:2], plane), nn, atol=1e-14)
    assert np.allclose(closest_point_jacobian(P[:2], plane), nn, atol=1e-14)
    # the paper's distance map samples the same distance
    dm = DistanceMap.from_surface(plane, 0.05)
    assert np.allclose(dm(P[:1])[0], [[0, 0, 0.2]], atol=1e-12)
    octa = TargetSurface(name="o", vertices=np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0],
                                                      [0, -1, 0], [0, 0, 1], [0, 0, -1.0]]),
                         triangles=np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                                             [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]))
    assert octa._mesh()[1] is octa.triangles
    with pytest.raises(TargetError, match=r"target 'sq'.*rim = 'flat'.*plane.*closest"):
        TargetSurface(name="sq", vertices=V, triangles=F, closed=False, rim="flat")


def test_rim_distance_is_continuous_and_its_gradient_is_the_distance_vector():
    """On a curved open cap: along paths from under or over the cap to beyond a rim edge
    and through a rim corner the distance is continuous, and the misfit's gradient d is
    its derivative there (central differences), on the skirt and in the corner between two
    strips; the sideways part of the plain closest point's distance is gone."""
    cap = _open_cap()
    s = np.linspace(0.8, 1.3, 401)
    # from the convex side, across a rim edge: the strip is in the rim triangle's plane,
    # so the distance vector itself has no jump (Φ is C¹ there)
    path = np.c_[s, np.full_like(s, 0.43), np.full_like(s, -0.3)]
    d, _ = residuals(path, cap)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert np.linalg.norm(np.diff(d, axis=0), axis=1).max() < 2 * steps.max()
    # through a corner, or from the concave side, the distance (Φ) has no jump: the
    # distance vector may, where two strips or the cap's own curvature meet concavely
    for z in (-0.3, 0.6):
        path = np.c_[s, -0.1 - 0.5 * (s - 0.8), np.full_like(s, z)]
        dist = np.linalg.norm(residuals(path, cap)[0], axis=1)
        assert np.abs(np.diff(dist)).max() < 1.01 * steps.max(), z
    # beyond the edges y = 0 and x = 1 (from below and above), beyond the corner (1, 0)
    P = np.array([[0.47, -0.2, -0.1], [0.5, -0.3, 0.3], [1.3, 0.5, 0.5],
                  [1.2, -0.25, -0.2], [1.1, -0.4, 0.4]])
    d, g = residuals(P, cap)
    assert np.array_equal(g, d)
    h = 1e-6
    for i in range(len(P)):
        fd = np.array([(0.5 * np.sum(residuals(P[i:i + 1] + e, cap)[0] ** 2)
                        - 0.5 * np.sum(residuals(P[i:i + 1] - e, cap)[0] ** 2)) / (2 * h)
                       for e in h * np.eye(3)])
        assert np.allclose(fd, g[i], atol=1e-8), (i, fd, g[i])
        m = d[i] / np.linalg.norm(d[i])
        assert abs(m[2]) < 0.999  # a normal of the curved rim, not the z axis
        plain = residuals(P[i:i + 1], dataclasses.replace(cap, rim="closest"))[0][0]
        assert np.linalg.norm(d[i]) < np.linalg.norm(plain) - 1e-3  # the sideways part gone
