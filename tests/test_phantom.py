"""The pelvis phantom (issue 9 part 1): builder, scene, treatment day, landmarks, point and
grid evaluation, label-region surfaces.

Runs on a coarse variant (organ_size 0.4 cm: ~22k dofs instead of the default's ~80k) and,
for the wall-layer check, on one whose walls and organ size are both doubled (the same
ratio as the default's 0.4 cm walls at 0.2 cm). Serial and under ``mpirun -n 2``.
"""

import femreg_fenicsx  # noqa: F401, I001

import re
from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest

from femreg_fenicsx import compat
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx import phantom
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.misfit import point_triangle_closest
from femreg_fenicsx.nodes import block_node_ids, node_set, surface_triangles
from femreg_fenicsx.exceptions import SceneError
from femreg_fenicsx.scene import Scene

REPO = Path(__file__).resolve().parents[1]
COARSE = {"organ_size": 0.4, "far_size": 3.0, "wall_cells": 1.0}
THICK = {"organ_size": 0.5, "far_size": 4.0, "wall_thickness": 0.8}


@pytest.fixture(scope="module")
def coarse_msh(session_dir):
    return meshmod.cached_msh("pelvis_phantom", directory=session_dir, **COARSE)


@pytest.fixture(scope="module")
def scene():
    return meshmod.pelvis_phantom_scene(**COARSE)


@pytest.fixture(scope="module")
def md(coarse_msh, scene):
    md = meshmod.load(coarse_msh, MPI.COMM_WORLD)
    meshmod.check_tags(scene, md)
    return md


@pytest.fixture(scope="module")
def treatments(scene, md):
    return {name: phantom.treatment_day(scene, md, name) for name in phantom.PATIENTS}


def _global_values(comm, local):
    return np.concatenate(comm.allgather(np.asarray(local)))


def test_tags_present_and_named(md, coarse_msh):
    comm = md.comm
    cells = set(_global_values(comm, md.cell_tags.values).tolist())
    facets = set(_global_values(comm, md.facet_tags.values).tolist())
    assert cells == {1, 2}  # walls are tissue (separate_walls=False)
    assert facets == set(meshmod.PELVIS_FACET_TAGS.values())
    text = Path(coarse_msh).read_text(errors="replace")
    block = text.split("$PhysicalNames")[1].split("$EndPhysicalNames")[0]
    names = {(int(d), int(t)): n for d, t, n in re.findall(r'(\d) (\d+) "([^"]+)"', block)}
    assert names == {**{(3, t): n for n, t in meshmod.PELVIS_CELL_TAGS.items() if t <= 2},
                     **{(2, t): n for n, t in meshmod.PELVIS_FACET_TAGS.items()}}


def test_scene_file_and_dofs(md, scene):
    toml = Scene.from_toml(REPO / "meshes" / "pelvis.toml")
    assert toml.mesh.builder == "pelvis_phantom" and toml.mesh.file is None
    assert toml == meshmod.pelvis_phantom_scene(base_dir=toml.base_dir)
    assert {b.name: b.role for b in toml.boundaries_with("force")} == {
        "bladder_cavity": "force", "rectum_cavity": "force"}
    assert [b.name for b in toml.boundaries_with("fixed")] == ["bone"]
    assert toml.reference.name == "tissue" and toml.reference.E == 10.0
    assert not toml.locking_subdomains()
    # the default (organ_size 0.2) measured 79,854 P1 dofs; this coarse variant ~22k
    dofs = 3 * md.mesh.topology.index_map(0).size_global
    assert 15_000 < dofs < 35_000, dofs


def _wall_cells_spanning(md, outer: list[str], inner: str) -> tuple[int, int]:
    """(cells with a vertex on ``inner`` and one on ``outer``, cells touching ``inner``)."""
    V = compat.vector_space(md.mesh, 1)
    ids = block_node_ids(V)
    tags = meshmod.PELVIS_FACET_TAGS
    on_out = node_set(V, md.facet_tags, [tags[n] for n in outer], name="out", node_ids=ids)
    on_in = node_set(V, md.facet_tags, [tags[inner]], name="in", node_ids=ids)
    nc = md.mesh.topology.index_map(3).size_local
    cv = ids[compat.dofmap_array(V)[:nc]]
    a = np.isin(cv, on_in.node_ids).any(axis=1)
    b = np.isin(cv, on_out.node_ids).any(axis=1)
    return (md.comm.allreduce(int(np.sum(a & b)), op=MPI.SUM),
            md.comm.allreduce(int(np.sum(a)), op=MPI.SUM))


def test_walls_have_two_cells_through_thickness(session_dir):
    """No tetrahedron reaches from a cavity to the wall's outer surface (so any line
    through the wall crosses at least two cells), at organ_size = wall_thickness / 2."""
    path = meshmod.cached_msh("pelvis_phantom", directory=session_dir, **THICK)
    md = meshmod.load(path, MPI.COMM_WORLD)
    for outer, inner in ((["bladder", "prostate"], "bladder_cavity"),
                         (["rectum", "prostate"], "rectum_cavity")):
        spanning, touching = _wall_cells_spanning(md, outer, inner)
        assert touching > 100 and spanning == 0, (inner, spanning, touching)


def _n_triangles(md, tag):
    """Number of facets tagged ``tag`` (each once, whichever ranks hold it). Collective."""
    V = compat.vector_space(md.mesh, 1)
    ids = block_node_ids(V)
    nodes = node_set(V, md.facet_tags, [tag], name=str(tag), node_ids=ids)
    return len(surface_triangles(V, md.facet_tags, tag, nodes, ids))


def test_conforming_interfaces(md):
    """The prostate shares mesh faces with the bladder neck and the rectal wall: a piece of
    its surface closes each organ's open outer wall."""
    surf = phantom.phantom_surfaces(md)
    assert set(surf) == set(phantom.PHANTOM_LABELS)
    tags = meshmod.PELVIS_FACET_TAGS
    for organ in ("bladder", "rectum"):
        n_wall, n_prostate = (_n_triangles(md, tags[n]) for n in (organ, "prostate"))
        n_closed = len(surf[organ][1])
        # the shared patch: part of the prostate surface, not the rest of it
        assert 10 <= n_closed - n_wall < 0.4 * n_prostate, (organ, n_closed, n_wall)
        prostate = {tuple(p) for p in np.round(surf["prostate"][0], 9).tolist()}
        shared = [tuple(p) in prostate for p in np.round(surf[organ][0], 9).tolist()]
        assert sum(shared) >= 10, organ


def test_treatment_day_plausible(treatments):
    for name, tr in treatments.items():
        s = tr.displacement_stats
        assert 0.5 <= s["bladder"]["max"] <= 1.5, (name, s)
        assert 0.5 <= s["bladder_cavity"]["max"] <= 2.0, (name, s)
        assert 0.2 <= s["prostate"]["max"] <= 0.8, (name, s)
        assert 0.1 <= s["rectum_cavity"]["max"] <= 1.5, (name, s)
        assert tr.E["prostate"] / tr.E["tissue"] == {"patient1": 12, "patient2": 35}[name]
        for surf_name, target in tr.targets.items():
            assert target.closed, surf_name
        d = np.linalg.norm(tr.landmarks_treatment - tr.landmarks_planning, axis=1)
        assert np.all((d > 0.1) & (d < 0.8)), d
    stiffer = treatments["patient2"].displacement_stats["prostate"]
    assert stiffer["max"] > 0


def _inside(points, V, F):
    """Whether points are inside a closed triangle surface of any orientation: parity of
    the crossings of a ray (Möller–Trumbore), in a direction no vertex lines up with."""
    d = np.array([0.5773, 0.5774, 0.5775])
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = B - A, C - A
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    out = []
    for p in points:
        s = p - A
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.einsum("ij,ij->i", s, h) / det
            q = np.cross(s, e1)
            b = (q @ d) / det
            t = np.einsum("ij,ij->i", e2, q) / det
        hit = (a >= 0) & (b >= 0) & (a + b <= 1) & (t > 0)
        out.append(int(np.count_nonzero(hit)) % 2 == 1)
    return np.array(out)


def test_landmarks_inside_prostate(md, treatments):
    tr = treatments["patient1"]
    lms = phantom.landmarks(tr)
    assert 3 <= len(lms) <= 5
    for when, u in (("planning", None), ("treatment", tr.u)):
        V, F = phantom.phantom_surfaces(md, u)["prostate"]
        pts = np.array([lm[0] if u is None else lm[1] for lm in lms.values()])
        radii = np.array([lm[2] for lm in lms.values()])
        assert np.all((radii >= 0.1) & (radii <= 0.3))
        assert np.all(_inside(pts, V, F)), when
        assert not np.any(_inside(pts + np.array([0.0, 0.0, 4.0]), V, F)), when
        for p, r in zip(pts, radii):
            q = np.repeat(p[None], len(F), axis=0)
            d = np.linalg.norm(point_triangle_closest(q, V[F[:, 0]], V[F[:, 1]], V[F[:, 2]])
                               - q, axis=1).min()
            assert d >= 0.5 + r - (0.05 if u is not None else 0.0), (when, p, d)


def test_displacement_at_vertices(treatments):
    u = treatments["patient2"].u
    V = u.function_space
    comm = V.mesh.comm
    n = V.dofmap.index_map.size_local
    rng = np.random.default_rng(comm.rank)
    pick = rng.choice(n, size=min(n, 300), replace=False)
    X = _global_values(comm, V.tabulate_dof_coordinates()[pick, :3])
    U = _global_values(comm, u.x.array.reshape(-1, 3)[pick])
    got = phantom.displacement_at(None, u, X)
    np.testing.assert_allclose(got, U, atol=1e-10)
    # an edge midpoint (inside a cell) and a point outside the body
    out = phantom.displacement_at(V, u, np.array([[0.0, 0.0, 30.0]]))
    assert np.all(np.isnan(out))


def test_displacement_on_grid(treatments):
    u = treatments["patient1"].u
    g = meshmod.PELVIS
    origin, spacing, size = (-17.5, -11.5, -7.25), (0.5, 0.5, 0.5), (71, 47, 29)
    grid = phantom.displacement_on_grid(u, origin, spacing, size)
    assert grid.shape == (71, 47, 29, 3)

    def at(p):
        ijk = np.rint((np.asarray(p) - origin) / spacing).astype(int)
        return grid[tuple(ijk)]

    assert np.all(np.isnan(at(g.bladder_center)))            # bladder cavity
    assert np.all(np.isnan(at(g.rectum_center)))             # rectal cavity
    bone = np.add(g.bone_center, (g.bone_radii[0], 0.0, 0.0))
    assert np.all(np.isnan(at(bone)))                         # bone
    assert np.all(np.isnan(at((17.0, 11.0, 0.0))))            # outside the ellipse
    for p in ((0.0, -6.0, 0.0), (5.0, 5.0, 3.0), g.prostate_center):
        assert np.all(np.isfinite(at(p))), p
    finite = np.isfinite(grid[..., 0])
    assert 0.5 < finite.mean() < 0.9
    # the same as point evaluation at the voxel centres, also on a rotated grid
    c, s = np.cos(0.3), np.sin(0.3)
    D = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    o2, sp2, n2 = np.array([-4.0, -5.0, -5.0]), np.array([0.3, 0.25, 0.4]), (30, 36, 20)
    grid2 = phantom.displacement_on_grid(u, o2, sp2, n2, D.ravel())
    ijk = np.stack(np.meshgrid(*[np.arange(k) for k in n2], indexing="ij"), -1).reshape(-1, 3)
    pts = o2 + (ijk * sp2) @ D.T
    ref = phantom.displacement_at(None, u, pts)
    np.testing.assert_array_equal(np.isnan(ref[:, 0]), np.isnan(grid2.reshape(-1, 3)[:, 0]))
    ok = np.isfinite(ref[:, 0])
    assert ok.mean() > 0.5
    np.testing.assert_allclose(grid2.reshape(-1, 3)[ok], ref[ok], atol=1e-9)


def test_hidden_load_not_uniform(scene, md, treatments):
    tr = treatments["patient1"]
    patient = tr.patient
    surf = phantom.phantom_surfaces(md)
    for name in ("bladder_cavity", "rectum_cavity"):
        p = phantom.hidden_pressure(patient, name, surf[name][0])
        assert p.min() >= 0 and p.max() > 1.5 * p.min(), name
    fp = ForwardProblem(scene.with_E(tr.E), md, options_prefix="test_phantom_uniform_")
    try:
        np.testing.assert_allclose(phantom.hidden_forces(fp, patient), tr.forces)
        for name in ("bladder_cavity", "rectum_cavity"):
            uni = fp.pressure_forces(1.0, [name])
            mask = np.repeat(np.any(uni.reshape(-1, 3) != 0, axis=1), 3)
            f = tr.forces * mask
            scale = float(f @ uni) / float(uni @ uni)
            assert scale > 0, name  # pushes the cavity wall outward, as a pressure
            assert np.linalg.norm(f - scale * uni) > 0.2 * np.linalg.norm(f), name
    finally:
        fp.destroy()


def test_patient_lookup():
    assert set(phantom.PATIENTS) == {"patient1", "patient2"}
    assert [p.ratio for p in phantom.PATIENTS.values()] == [12.0, 35.0]
    with pytest.raises(SceneError, match="unknown phantom patient"):
        phantom._patient("patient3")


@pytest.mark.serial
def test_label_images_of_both_days(md, treatments):
    """phantom_surfaces paints with rasterize.label_image: every label, organ volumes as
    built (the bladder and rectum filled without the prostate)."""
    sitk = pytest.importorskip("SimpleITK")
    pytest.importorskip("vtk")
    from femreg_fenicsx.imaging import rasterize

    assert rasterize.PHANTOM_LABELS == phantom.PHANTOM_LABELS
    g = meshmod.PELVIS
    ref = sitk.Image(180, 120, 50, sitk.sitkUInt8)
    ref.SetOrigin((-17.9, -11.9, -7.85))
    ref.SetSpacing((0.2, 0.2, 0.3))
    vox = 0.2 * 0.2 * 0.3
    ellipsoid = {n: 4 / 3 * np.pi * np.prod(getattr(g, f"{n}_semi_axes"))
                 for n in ("bladder", "rectum")}
    for u in (None, treatments["patient1"].u):
        surf = phantom.phantom_surfaces(md, u)
        lab = sitk.GetArrayFromImage(rasterize.label_image(surf, ref, order=phantom.PAINT_ORDER))
        assert set(np.unique(lab).tolist()) == set(range(8))
        vol = {n: vox * np.count_nonzero(lab == v) for n, v in phantom.PHANTOM_LABELS.items()}
        assert 15.0 < vol["prostate"] < 21.0, vol
        for organ in ("bladder", "rectum"):
            filled = vol[organ] + vol[f"{organ}_cavity"]
            lo, hi = (0.95, 1.05) if u is None else (1.05, 2.0)  # treatment day: fuller
            assert lo < filled / ellipsoid[organ] < hi, (organ, u is None, filled)
