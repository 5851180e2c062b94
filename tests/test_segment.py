"""imaging.segment on synthetic label images that are not the pelvis phantom.

Two label images on anisotropic grids, with other names, sizes and roles than the phantom's:

- ``A`` (0.1 x 0.1 x 0.3 cm, identity direction, off-centre origin): an ellipsoidal body
  (``soft``, the reference) with a spherical inclusion (``lesion``, E estimated), a hollow
  organ (``sac`` wall around ``sac_cavity``, a force hole) and a box-shaped fixed hole
  (``bone``).
- ``B`` (0.08 x 0.12 x 0.25 cm, a rotated direction): the whole image is the body (``fat``,
  cut by the image border), two organs that touch (``nodule`` and ``gland``, both
  estimated) and a force hole (``cyst``).

Asserted: the scene file and mesh load with the naming rule's boundaries and roles; the
mesh is conforming (every label region is a union of cells bounded by tagged facets, interface
facets have the two cells of their sides, hole and body facets one); a P1 forward solve runs;
the inclusion's volume and surface match the analytic sphere to about half a voxel; the mesh
is graded; targets and distance maps from a second day's labels (the inclusion moved and
scaled by known amounts) match the analytic surfaces; bad segmentations are refused before
anything is written, naming the file and the label; organ surfaces (STL) give an equivalent
scene.
"""

import femreg_fenicsx  # noqa: F401, I001

import dataclasses
import math

from mpi4py import MPI

import numpy as np
import pytest

sitk = pytest.importorskip("SimpleITK")
pytest.importorskip("vtkmodules.vtkFiltersCore")
pytest.importorskip("skimage")
meshio = pytest.importorskip("meshio")

from femreg_fenicsx import compat  # noqa: E402
from femreg_fenicsx import mesh as meshmod  # noqa: E402
from femreg_fenicsx.exceptions import SegmentationError  # noqa: E402
from femreg_fenicsx.imaging import io as imio  # noqa: E402
from femreg_fenicsx.imaging import segment as sg  # noqa: E402
from femreg_fenicsx.misfit import TargetSurface  # noqa: E402
from femreg_fenicsx.scene import Scene  # noqa: E402

pytestmark = pytest.mark.serial

LABELS_A = {"soft": 1, "lesion": 2, "sac": 3, "sac_cavity": 4, "bone": 5}
ROLES_A = dict(reference="soft", estimate=["lesion"], holes=["bone", "sac_cavity"],
               fixed=["bone"], force=["sac_cavity"])
LABELS_B = {"fat": 1, "nodule": 2, "gland": 3, "cyst": 4}
ROLES_B = dict(reference="fat", estimate=["nodule", "gland"], holes=["cyst"], fixed=[],
               force=["cyst"])
SIZES_A = dict(organ_size=0.3, far_size=1.0, grading=1.5)
SIZES_B = dict(organ_size=0.25, far_size=0.8)


def _rotation(axis, degrees):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.radians(degrees)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


class Case:
    """A synthetic label image: the grid, the analytic shapes, the painted labels."""

    def __init__(self, spacing, size_cm, center, direction=None):
        self.h = np.asarray(spacing, float)
        self.n = np.ceil(np.asarray(size_cm) / self.h).astype(int)
        self.D = np.eye(3) if direction is None else np.asarray(direction, float)
        self.c = np.asarray(center, float)
        self.origin = self.c - self.D @ (0.5 * (self.n - 1) * self.h)
        ijk = np.indices(self.n).transpose(1, 2, 3, 0).astype(float)
        self.X = self.origin + (ijk * self.h) @ self.D.T  # voxel centres, world frame
        self.a = np.zeros(self.n, np.int16)

    def paint(self, value, mask):
        self.a[mask] = value

    def sphere(self, center, radius):
        return np.linalg.norm(self.X - center, axis=-1) <= radius

    def image(self, a=None, dtype=np.int16, spacing=None, direction=None):
        img = sitk.GetImageFromArray(np.ascontiguousarray(
            (self.a if a is None else a).transpose(2, 1, 0)).astype(dtype))
        img.SetSpacing((self.h if spacing is None else np.asarray(spacing)).tolist())
        img.SetOrigin(self.origin.tolist())
        img.SetDirection((self.D if direction is None else direction).ravel().tolist())
        return img


def case_a(shift=(0.0, 0.0, 0.0), scale=1.0):
    """Case A; the lesion moved by ``shift`` and scaled by ``scale`` (the second day)."""
    k = Case((0.1, 0.1, 0.3), (6.4, 5.4, 5.4), center=(1.0, -2.0, 0.5))
    r = (k.X - k.c) / np.array([2.9, 2.4, 2.3])
    k.paint(1, np.sum(r**2, axis=-1) <= 1)
    k.spheres = {"lesion": (k.c + np.array([-1.1, 0.0, 0.3]) + np.asarray(shift), 0.8 * scale),
                 "sac": (k.c + np.array([1.0, 0.0, 0.3]), 1.0),
                 "sac_cavity": (k.c + np.array([1.0, 0.0, 0.3]), 0.5)}
    k.paint(3, k.sphere(*k.spheres["sac"]))
    k.paint(4, k.sphere(*k.spheres["sac_cavity"]))
    k.paint(2, k.sphere(*k.spheres["lesion"]))
    b = k.X - (k.c + np.array([0.0, 0.0, -1.2]))
    k.paint(5, (np.abs(b[..., 0]) <= 1.2) & (np.abs(b[..., 1]) <= 0.5) & (np.abs(b[..., 2]) <= 0.3))
    return k


def case_b(shift=(0.0, 0.0, 0.0)):
    k = Case((0.08, 0.12, 0.25), (4.0, 3.6, 3.5), center=(-0.5, 0.3, 2.0),
             direction=_rotation((1.0, 2.0, 3.0), 25.0))
    k.paint(1, np.ones(k.n, bool))  # the body is the whole image (cut by its border)
    e = k.D  # organ offsets along the image's own axes
    k.spheres = {"nodule": (k.c + e @ [-0.45, 0.0, -0.3] + np.asarray(shift), 0.7),
                 "gland": (k.c + e @ [0.85, 0.1, -0.3], 0.8),
                 "cyst": (k.c + e @ [0.0, 0.0, 1.1], 0.35)}
    k.paint(3, k.sphere(*k.spheres["gland"]))
    k.paint(2, k.sphere(*k.spheres["nodule"]))  # overwrites the gland where they touch
    k.paint(4, k.sphere(*k.spheres["cyst"]))
    return k


# --- fixtures ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """name → (case, scene, msh path, MeshData) of the two label scenes."""
    out = {}
    for name, k, labels, roles, sizes in (("A", case_a(), LABELS_A, ROLES_A, SIZES_A),
                                          ("B", case_b(), LABELS_B, ROLES_B, SIZES_B)):
        d = tmp_path_factory.mktemp(f"scene_{name}")
        path = imio.write_image(k.image(), d / "labels.nii.gz")
        scene, msh = sg.scene_from_labels(path, labels, **roles, **sizes, out_dir=d,
                                          name=f"case_{name.lower()}")
        loaded = Scene.from_toml(d / f"case_{name.lower()}.toml")
        md = meshmod.for_scene(loaded, MPI.COMM_SELF)
        out[name] = (k, loaded, msh, md, scene)
    return out


def _topology(md):
    """(cell tag per cell, tet vertex coords (c, 4, 3), facet → cells lists, facet tag per
    facet (0 untagged), facet vertex coords (f, 3, 3))."""
    msh = md.mesh
    top = msh.topology
    top.create_connectivity(2, 3)
    top.create_connectivity(2, 0)
    nc = top.index_map(3).size_local
    nf = top.index_map(2).size_local
    ctag = np.zeros(nc, np.int32)
    ctag[md.cell_tags.indices] = md.cell_tags.values
    ftag = np.zeros(nf, np.int32)
    ftag[md.facet_tags.indices] = md.facet_tags.values
    geo = compat.geometry_dofmap(msh)
    x = msh.geometry.x
    f2c = top.connectivity(2, 3)
    f2v = top.connectivity(2, 0)
    # facet vertices → geometry nodes: through the cells' vertex → node map
    c2v = top.connectivity(3, 0)
    v2node = np.zeros(top.index_map(0).size_local + top.index_map(0).num_ghosts, np.int64)
    for c in range(nc):
        v2node[c2v.links(c)] = geo[c]
    fcells = [f2c.links(f) for f in range(nf)]
    fx = x[v2node[np.array([f2v.links(f) for f in range(nf)])]]
    return ctag, x[geo], fcells, ftag, fx


def _tet_volumes(T):
    return np.abs(np.einsum("ij,ij->i", T[:, 1] - T[:, 0],
                            np.cross(T[:, 2] - T[:, 0], T[:, 3] - T[:, 0]))) / 6.0


# --- scene file, tags, roles, conformity ------------------------------------------------------

def test_scene_file_and_roles(built):
    _, scene, msh, md, written = built["A"]
    assert msh.is_file() and scene.mesh_path() == msh.resolve()
    assert scene == written.replace(base_dir=scene.base_dir)
    assert {s.name: s.tag for s in scene.subdomains} == {"soft": 1, "lesion": 2}
    assert scene.reference.name == "soft"
    if "labels" in {f.name for f in dataclasses.fields(Scene)}:  # the map, for the other day
        assert dict(scene.labels) == LABELS_A
    roles = {b.name: (b.role, b.moving) for b in scene.boundaries}
    assert roles == {"lesion": ("free", True), "sac": ("free", True),
                     "sac_cavity": ("force", True), "bone": ("fixed", False),
                     "body": ("free", False)}
    _, scene_b, _, _, _ = built["B"]
    roles = {b.name: (b.role, b.moving) for b in scene_b.boundaries}
    # nodule|gland facets: neither side is the reference, so the label listed first (nodule)
    assert roles == {"nodule": ("free", True), "gland": ("free", True),
                     "cyst": ("force", True), "body": ("free", False)}
    assert {s.name for s in scene_b.subdomains} == {"fat", "nodule", "gland"}
    assert scene_b.is_floating


@pytest.mark.parametrize("name", ["A", "B"])
def test_conforming(built, name):
    k, scene, _, md, _ = built[name]
    ctag, T, fcells, ftag, _ = _topology(md)
    assert set(np.unique(ctag)) == {s.tag for s in scene.subdomains}
    holes = {"A": ["bone", "sac_cavity", "body"], "B": ["cyst", "body"]}[name]
    ncell = np.array([len(c) for c in fcells])
    for b in scene.boundaries:
        sel = ftag == b.tag
        assert sel.any(), b.name
        want = 1 if b.name in holes else 2
        assert np.all(ncell[sel] == want), (b.name, np.bincount(ncell[sel]))
    # every facet with one cell is tagged (hole or body); so is every facet between materials
    assert np.all(ftag[ncell == 1] > 0)
    two = np.flatnonzero(ncell == 2)
    pairs = np.sort(np.array([ctag[fcells[f]] for f in two]), axis=1)
    assert np.all(ftag[two[pairs[:, 0] != pairs[:, 1]]] > 0)
    # an estimated organ's facets lie between its cells and another material's
    for s in scene.free_subdomains:
        p = pairs[ftag[two] == s.tag]
        assert np.all((p == s.tag).sum(axis=1) == 1), s.name
    # cutting along every tagged facet leaves one connected piece per non-hole label region,
    # each of one material: the segmented surfaces are sets of mesh faces
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    inner = two[ftag[two] == 0]
    cc = np.array([fcells[f] for f in inner])
    G = coo_matrix((np.ones(len(cc)), (cc[:, 0], cc[:, 1])), shape=(len(ctag),) * 2)
    n, comp = connected_components(G, directed=False)
    regions = {"A": ["soft", "lesion", "sac"], "B": ["fat", "nodule", "gland"]}[name]
    assert n == len(regions)
    for c in range(n):
        assert len(np.unique(ctag[comp == c])) == 1
    # the hollow organ's wall is a piece of its own: of the reference material, bounded by
    # the sac and sac_cavity facets; its volume is the analytic shell's to 0.2 voxel of offset
    if name == "A":
        vol = np.bincount(comp, weights=_tet_volumes(T))
        ref = [c for c in range(n) if ctag[comp == c][0] == scene.reference.tag]
        wall = min(ref, key=lambda c: vol[c])
        exact = 4 / 3 * np.pi * (1.0 - 0.5**3)
        area = 4 * np.pi * (1.0**2 + 0.5**2)
        print(f"A sac wall: volume {vol[wall]:.4f}, exact {exact:.4f}")
        assert abs(vol[wall] - exact) / area < 0.2 * k.h.min()


def test_forward_solve(built):
    from femreg_fenicsx.nonlinear import forward_problem

    _, scene, _, md, _ = built["A"]
    fp = forward_problem(scene, md)
    try:
        f = fp.pressure_forces(1.0, ["sac_cavity"])
        u = fp.solve_forces(f)
        a = u.getArray(readonly=True)
        assert np.all(np.isfinite(a)) and np.abs(a).max() > 0
        s = fp.surfaces["sac_cavity"]
        d = fp.surface_displacement(u, "sac_cavity")
        c = s.coords.mean(axis=0)
        ur = np.sum(d * (s.coords - c), axis=1) / np.linalg.norm(s.coords - c, axis=1)
        assert np.mean(np.sign(ur) == np.sign(np.median(ur))) > 0.9  # the cavity inflates
        u.destroy()
    finally:
        fp.destroy()


# --- geometry -----------------------------------------------------------------------------------

@pytest.mark.parametrize("name,organ", [("A", "lesion"), ("B", "nodule"), ("B", "gland")])
def test_organ_geometry(built, name, organ):
    k, scene, _, md, _ = built[name]
    ctag, T, _, ftag, fx = _topology(md)
    center, R = k.spheres[organ]
    h = k.h
    # surface: the facets of the organ's boundary (B: the gland's contact patch is named
    # nodule) against the analytic sphere
    tags = [scene.boundary(organ).tag]
    P = fx[np.isin(ftag, tags)].reshape(-1, 3)
    dist = np.abs(np.linalg.norm(P - center, axis=1) - R)
    print(f"{name} {organ}: surface distance mean {dist.mean():.4f} max {dist.max():.4f} cm "
          f"(voxel {h.tolist()})")
    assert dist.mean() < 0.25 * h.min()
    assert dist.max() < 0.5 * h.max()
    # volume of the organ's cells (estimated organs have their own tag)
    V = _tet_volumes(T[ctag == scene.subdomain(organ).tag]).sum()
    exact = 4 / 3 * np.pi * R**3
    if organ == "gland":  # the nodule took a lens out of it: only the surface is checked
        return
    offset = (V - exact) / (4 * np.pi * R**2)  # the mean radial offset of the surface
    print(f"{name} {organ}: volume {V:.4f} exact {exact:.4f} ({(V / exact - 1) * 100:+.2f} %, "
          f"mean offset {offset:+.4f} cm)")
    assert abs(offset) < 0.2 * h.min()


def test_mesh_graded(built):
    _, scene, _, md, _ = built["A"]
    ctag, T, _, ftag, fx = _topology(md)
    from scipy.spatial import cKDTree

    organ_tags = [b.tag for b in scene.boundaries if b.name != "body"]
    S = fx[np.isin(ftag, organ_tags)].reshape(-1, 3)
    cen = T.mean(axis=1)
    dist, _ = cKDTree(S).query(cen)
    edge = np.mean([np.linalg.norm(T[:, i] - T[:, j], axis=1)
                    for i in range(4) for j in range(i)], axis=0)
    near, far = edge[dist < 0.3].mean(), edge[dist > 1.5].mean()
    print(f"A: mean edge {near:.3f} cm near the organs, {far:.3f} cm beyond 1.5 cm")
    assert near < 1.4 * SIZES_A["organ_size"]
    assert far > 2.0 * near


# --- the other day: targets and distance maps ---------------------------------------------------

SHIFT_A, SCALE_A = np.array([0.13, -0.07, 0.2]), 1.1
SHIFT_B = np.array([0.1, 0.15, -0.05])


@pytest.mark.parametrize("name", ["A", "B"])
def test_targets_from_labels(name, tmp_path):
    k = case_a(SHIFT_A, SCALE_A) if name == "A" else case_b(SHIFT_B)
    labels = LABELS_A if name == "A" else LABELS_B
    path = imio.write_image(k.image(), tmp_path / "treatment.nii.gz")
    organs = ["lesion", "sac", "sac_cavity"] if name == "A" else ["nodule", "cyst"]
    targets = sg.targets_from_labels(path, labels, organs, target_size=0.15)
    assert set(targets) == set(organs)
    for organ, t in targets.items():
        center, R = k.spheres[organ]
        dist = np.abs(np.linalg.norm(t.vertices - center, axis=1) - R)
        print(f"{name} {organ} target: {len(t.triangles)} triangles, distance mean "
              f"{dist.mean():.4f} max {dist.max():.4f} cm")
        assert dist.max() < 0.5 * k.h.max()
        assert dist.mean() < 0.2 * k.h.mean()
        assert str(path) in t.source and organ in t.source


def test_hollow_organ_with_a_broken_wall(tmp_path):
    """A hollow organ's wall broken at the voxel size (one 0.3 cm slice of the wall missing
    all round: the wall in two pieces, the cavity open to the tissue there; what a thin wall
    looks like on thick slices) is one organ with its contents: accepted, and its target is
    the outer surface of wall ∪ cavity (the cavity does not leak out through the gap)."""
    from scipy import ndimage

    k = case_a()
    center, R = k.spheres["sac"]
    a = k.a.copy()
    wall = a == LABELS_A["sac"]
    a[wall & (np.abs(k.X[..., 2] - center[2] - 0.2) < 0.16)] = LABELS_A["soft"]
    assert ndimage.label(a == LABELS_A["sac"], np.ones((3, 3, 3)))[1] == 2
    assert sg.enclosed_labels(a, LABELS_A)["sac"] == ["sac_cavity"]
    path = imio.write_image(k.image(a), tmp_path / "broken.nii.gz")
    sg.check_segmentations(path, None, LABELS_A)
    t = sg.targets_from_labels(path, LABELS_A, ["sac"], target_size=0.15)["sac"]
    r = np.linalg.norm(t.vertices - center, axis=1)
    dz = t.vertices[:, 2] - center[2] - 0.2
    inner = r < 0.5 * (0.5 + R)  # nearer the cavity's surface than the wall's outside
    assert inner.any(), "the gap shows as a groove"
    assert np.all(np.abs(dz[inner]) < 0.16 + k.h[2]), \
        "the cavity's surface away from the gap is part of the sac's target"
    # a wall mostly gone on this day (the cavity's shell under 70 % wall): its contents are
    # known from the other day, where the wall was resolved
    c = k.a.copy()
    c[(k.a == LABELS_A["sac"]) & (np.abs(k.X[..., 2] - center[2]) < 0.5)] = LABELS_A["soft"]
    assert sg.enclosed_labels(c, LABELS_A)["sac"] == []
    thin = imio.write_image(k.image(c), tmp_path / "thin.nii.gz")
    with pytest.raises(SegmentationError, match="'sac'.*pieces"):
        sg.check_segmentations(thin, None, LABELS_A)
    sg.check_segmentations(imio.write_image(k.image(), tmp_path / "p.nii.gz"), thin, LABELS_A)
    t = sg.targets_from_labels(thin, LABELS_A, ["sac"], target_size=0.15,
                               enclosed=sg.enclosed_labels(k.a, LABELS_A))["sac"]
    inner = np.linalg.norm(t.vertices - center, axis=1) < 0.5 * (0.5 + R)
    assert np.all(np.abs(t.vertices[inner, 2] - center[2]) < 0.5 + k.h[2]), \
        "the cavity's surface away from the missing wall is part of the sac's target"
    # a label really in two pieces (a blob away from the organ) is still refused
    b = a.copy()
    b[np.linalg.norm(k.X - (center + [0.0, 0.0, 1.6]), axis=-1) < 0.25] = LABELS_A["sac"]
    with pytest.raises(SegmentationError, match="'sac'.*2 pieces"):
        sg.check_segmentations(imio.write_image(k.image(b), tmp_path / "two.nii.gz"), None,
                               LABELS_A)


@pytest.mark.parametrize("name", ["A", "B"])
def test_distance_map_from_labels(name):
    k = case_a(SHIFT_A, SCALE_A) if name == "A" else case_b(SHIFT_B)
    labels, organ = (LABELS_A, "lesion") if name == "A" else (LABELS_B, "nodule")
    img = k.image()
    if name == "B":  # a rotated grid: resampled only when asked
        with pytest.raises(SegmentationError, match="rotation"):
            sg.distance_map_from_labels(img, labels, organ)
    dm = sg.distance_map_from_labels(img, labels, organ, resample=name == "B")
    center, R = k.spheres[organ]
    n = np.array(dm.values.shape[:3])
    axes = [dm.origin[i] + dm.spacing[i] * np.arange(n[i]) for i in range(3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    r = np.linalg.norm(X - center, axis=1)
    exact = (X - center) * (1 - R / r)[:, None]  # x - C(x)
    err = np.linalg.norm(dm.values.reshape(-1, 3) - exact, axis=1)
    border = np.any((X - dm.origin < 2.5 * dm.spacing)
                    | (dm.origin + (n - 1) * dm.spacing - X < 2.5 * dm.spacing), axis=1)
    for band in (0.5, 1.5):
        sel = (np.abs(r - R) < band) & (r > 0.3) & ~border
        print(f"{name} distance map within {band} cm of the surface: error mean "
              f"{err[sel].mean():.4f} max {err[sel].max():.4f} cm (spacing {k.h.tolist()})")
        if band < 1:
            assert err[sel].max() < dm.spacing.max()
            assert err[sel].mean() < 0.4 * dm.spacing.mean()
        else:
            assert err[sel].max() < 1.5 * dm.spacing.max()
            assert err[sel].mean() < 0.5 * dm.spacing.max()
    # its trilinear lookup at the analytic surface is small
    d, _ = dm(center + R * np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, -0.6, 0.8]]))
    assert np.linalg.norm(d, axis=1).max() < 0.5 * dm.spacing.max()


# --- refusals, before anything is written -------------------------------------------------------

def _refused(out, match, *names):
    """A context: SegmentationError whose message matches and names every one of ``names``;
    ``out`` still empty."""
    class _Ctx:
        def __enter__(self):
            self.r = pytest.raises(SegmentationError, match=match)
            self.info = self.r.__enter__()
            return self.info

        def __exit__(self, *exc):
            ok = self.r.__exit__(*exc)
            msg = str(self.info.value)
            for nm in names:
                assert str(nm) in msg, (nm, msg)
            assert list(out.iterdir()) == [], list(out.iterdir())
            return ok
    return _Ctx()


@pytest.fixture(scope="module")
def planning(tmp_path_factory):
    d = tmp_path_factory.mktemp("planning")
    k = case_a()
    return k, imio.write_image(k.image(), d / "planning.nii.gz")


def _from_labels(path, out, **kw):
    return sg.scene_from_labels(path, kw.pop("labels", LABELS_A), **ROLES_A, **SIZES_A,
                                out_dir=out, **kw)


@pytest.mark.parametrize("defect", ["missing_one_day", "empty", "two_pieces", "non_integer",
                                    "spacing", "orientation", "units_10x"])
def test_bad_labels_refused(defect, planning, tmp_path):
    k, moving = planning
    out = tmp_path / "out"
    out.mkdir()
    fixed = tmp_path / "treatment.nii.gz"
    a = k.a.copy()
    if defect == "missing_one_day":
        a[a == LABELS_A["lesion"]] = LABELS_A["soft"]
        imio.write_image(k.image(a), fixed)
        with _refused(out, "missing", fixed, "lesion", "fixed day"):
            _from_labels(moving, out, fixed_labels=fixed)
    elif defect == "empty":
        with _refused(out, "missing or empty", moving, "cyst"):
            _from_labels(moving, out, labels={**LABELS_A, "cyst": 9})
    elif defect == "two_pieces":
        blob = k.sphere(k.c + np.array([0.0, 1.6, 0.9]), 0.25)
        a[blob] = LABELS_A["lesion"]
        bad = imio.write_image(k.image(a), tmp_path / "pieces.nii.gz")
        with _refused(out, "2 pieces", bad, "lesion"):
            _from_labels(bad, out)
    elif defect == "non_integer":
        f = a.astype(np.float32)
        f[k.sphere(*k.spheres["lesion"])] = 2.5
        bad = imio.write_image(k.image(f, dtype=np.float32), tmp_path / "float.nii.gz")
        with _refused(out, "not integers", bad, "2.5"):
            _from_labels(bad, out)
    elif defect == "spacing":
        imio.write_image(k.image(spacing=k.h * [1.0, 1.0, 0.9]), fixed)
        with _refused(out, "spacing", fixed, moving, "resample"):
            _from_labels(moving, out, fixed_labels=fixed)
    elif defect == "orientation":
        imio.write_image(k.image(direction=np.diag([1.0, -1.0, -1.0])), fixed)
        with _refused(out, "direction", fixed, moving):
            _from_labels(moving, out, fixed_labels=fixed)
    elif defect == "units_10x":
        # a mm image whose spacing was taken as cm: 1.0 x 1.0 x 3.0 "cm" voxels
        big = k.image(spacing=10 * k.h)
        imio.write_image(big, fixed)
        with _refused(out, "10x", fixed, "units"):
            _from_labels(moving, out, fixed_labels=fixed)
        # against a scene (the target side: a scene exists, the other day's labels do not fit)
        with _refused(out, "10x", fixed):
            sg.targets_from_labels(fixed, LABELS_A, ["lesion"],
                                   scene_bounds=(k.X.min(axis=(0, 1, 2)),
                                                 k.X.max(axis=(0, 1, 2))))


# --- organ surfaces (STL) -----------------------------------------------------------------------

def _boundary_surface(md, tag):
    """(V, F) of the facets tagged ``tag`` (vertices merged)."""
    _, _, _, ftag, fx = _topology(md)
    P = fx[ftag == tag].reshape(-1, 3)
    V, inv = np.unique(P.round(12), axis=0, return_inverse=True)
    return V, inv.reshape(-1, 3)


@pytest.fixture(scope="module")
def stl_files(built, tmp_path_factory):
    """The surfaces of case A's labels (marching cubes, as segmentation software writes
    them) as one STL per organ, the body's under the reference's name "soft"."""
    k = built["A"][0]
    d = tmp_path_factory.mktemp("stl")
    t = sg.targets_from_labels(k.image(), LABELS_A, ["body", "lesion", "sac", "sac_cavity",
                                                     "bone"])
    files = {}
    for organ, bnd in (("soft", "body"), ("lesion", "lesion"), ("sac", "sac"),
                       ("sac_cavity", "sac_cavity"), ("bone", "bone")):
        files[organ] = d / f"{organ}.stl"
        t[bnd].write(files[organ])
    return files


def test_scene_from_surfaces(built, stl_files, tmp_path):
    _, scene_l, _, md_l, _ = built["A"]
    scene, msh = sg.scene_from_surfaces(stl_files, **ROLES_A, **SIZES_A, out_dir=tmp_path,
                                        name="from_stl")
    loaded = Scene.from_toml(tmp_path / "from_stl.toml")
    assert {(b.name, b.role, b.moving) for b in loaded.boundaries} == \
        {(b.name, b.role, b.moving) for b in scene_l.boundaries}
    assert {(s.name, s.reference) for s in loaded.subdomains} == \
        {(s.name, s.reference) for s in scene_l.subdomains}
    md = meshmod.for_scene(loaded, MPI.COMM_SELF)
    for sc, m in ((loaded, md), (scene_l, md_l)):
        ctag, T, fcells, ftag, _ = _topology(m)
        ncell = np.array([len(c) for c in fcells])
        assert np.all(ncell[ftag == sc.boundary("lesion").tag] == 2)
        assert np.all(ncell[ftag == sc.boundary("sac_cavity").tag] == 1)
    vols = []
    for sc, m in ((loaded, md), (scene_l, md_l)):
        ctag, T, _, _, _ = _topology(m)
        vols.append({s.name: _tet_volumes(T[ctag == s.tag]).sum() for s in sc.subdomains})
    print(f"volumes from STL {vols[0]}, from labels {vols[1]}")
    assert abs(vols[0]["soft"] / vols[1]["soft"] - 1) < 0.01
    # the lesion's: the mean offset of its surface (volume difference / area) below 0.2 voxel
    R = built["A"][0].spheres["lesion"][1]
    assert abs(vols[0]["lesion"] - vols[1]["lesion"]) / (4 * np.pi * R**2) < 0.02


def _sphere_surface(center, R, level=3):
    """A sphere triangulated by subdividing an octahedron ``level`` times."""
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5],
                  [0, 3, 5]])
    for _ in range(level):
        E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        Eu, inv = np.unique(E, axis=0, return_inverse=True)
        mid = len(V) + inv.reshape(3, -1).T
        V = np.concatenate([V, 0.5 * (V[Eu[:, 0]] + V[Eu[:, 1]])])
        a, b, c = F.T
        ab, bc, ca = mid.T
        F = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (ab, b, bc), (ca, bc, c),
                                                      (ab, bc, ca))])
        V /= np.linalg.norm(V, axis=1, keepdims=True)
    return np.asarray(center) + R * V, F


@pytest.mark.parametrize("defect", ["overlap", "open", "self_intersecting", "units_10x"])
def test_bad_surfaces_refused(defect, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    body = _sphere_surface((0, 0, 0), 4.0)
    a = _sphere_surface((-0.5, 0, 0), 1.0)
    b = _sphere_surface((0.9 if defect == "overlap" else 1.6, 0, 0), 0.6)
    if defect == "open":
        a = (a[0], a[1][1:])
    elif defect == "self_intersecting":
        V = a[0].copy()
        i = int(np.argmax(V[:, 0]))
        V[i] = (-0.5, 0, 0) + np.array([-1.3, 0.05, 0.02])  # pulled through the far side
        a = (V, a[1])
    elif defect == "units_10x":
        a = (10 * a[0], a[1])
        body = (10 * body[0], body[1])
    files = {}
    for nm, (V, F) in (("body", body), ("organ", a), ("other", b)):
        files[nm] = tmp_path / f"{nm}.stl"
        meshio.write_points_cells(str(files[nm]), V, [("triangle", F)])
    files["tissue"] = files.pop("body")
    kw = dict(reference="tissue", estimate=["organ"], out_dir=out)
    if defect == "overlap":
        with _refused(out, "overlap", files["organ"], files["other"], "organ", "other"):
            sg.scene_from_surfaces(files, **kw)
    elif defect == "open":
        with _refused(out, "not (watertight|closed)", files["organ"], "organ"):
            sg.scene_from_surfaces(files, **kw)
    elif defect == "self_intersecting":
        with _refused(out, "intersects itself", files["organ"], "organ"):
            sg.scene_from_surfaces(files, **kw)
    else:
        # target surfaces in mm read as cm, against an existing scene's box
        with _refused(out, "10x", files["organ"], "organ"):
            sg.check_surfaces({"organ": files["organ"]}, scene_bounds=((-4, -4, -4), (4, 4, 4)))


def test_hole_through_the_skin(tmp_path):
    """A fixed hole that crosses the body's surface (bone cut by the skin): its surface and
    the skin meet along lines where gmsh 4.8 could not parametrize the merged surface."""
    k = case_a()
    b = k.X - (k.c + np.array([0.0, 0.0, -1.2]))
    k.paint(5, (np.abs(b[..., 0]) <= 3.5) & (np.abs(b[..., 1]) <= 0.5)
            & (np.abs(b[..., 2]) <= 0.3) & (k.a > 0))
    scene, _ = sg.scene_from_labels(k.image(), LABELS_A, **ROLES_A, **SIZES_A, out_dir=tmp_path)
    md = meshmod.for_scene(Scene.from_toml(tmp_path / "scene.toml"), MPI.COMM_SELF)
    _, _, fcells, ftag, _ = _topology(md)
    ncell = np.array([len(c) for c in fcells])
    for name in ("bone", "body", "sac_cavity"):
        assert np.all(ncell[ftag == scene.boundary(name).tag] == 1), name
    assert np.all(ftag[ncell == 1] > 0)


def test_quantization_noise_follows_the_image_axes():
    """σ² = days Σ_i (m_i h_i)² / 12 area-averaged: a thin plate whose large faces face
    world x, on a grid whose coarse axis (0.3 cm) is rotated onto world x, has nearly the
    coarse axis's quantization; rotated onto world y instead, nearly the fine axes'."""
    a = 0.01  # the plate: 0.01 × 1 × 1 along world x, y, z
    V = np.array([[x, y, z] for x in (0, a) for y in (0, 1) for z in (0, 1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    F = np.array([t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))])
    target = TargetSurface("plate", V, F)
    h = np.array([0.1, 0.1, 0.3])
    img = sitk.Image(4, 4, 4, sitk.sitkUInt8)
    img.SetSpacing(tuple(h))
    area = 2 * (1.0 + a + a)

    def expected(hx, hy, hz, days=2):
        return math.sqrt(days * (2 * hx**2 + 2 * a * hy**2 + 2 * a * hz**2) / 12 / area)

    # image axes (columns of D) onto world: axis 2 (0.3) → x, axis 0 → y, axis 1 → z
    img.SetDirection((0, 0, 1, 1, 0, 0, 0, 1, 0))
    got = sg.quantization_noise(img, {"plate": target})
    assert got == pytest.approx(expected(0.3, 0.1, 0.1), rel=1e-12)
    # axis 2 → y instead: the plate's faces see the fine spacing
    img.SetDirection((1, 0, 0, 0, 0, 1, 0, -1, 0))
    got = sg.quantization_noise(img, {"plate": target}, days=1)
    assert got == pytest.approx(expected(0.1, 0.3, 0.1, days=1), rel=1e-12)
