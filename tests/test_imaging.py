"""imaging.io, imaging.rasterize, imaging.warp and imaging.ct against analytic truth.

io: NIfTI/NRRD/MHA round trips (cm in memory, mm on disk), nibabel's RAS frame against
SimpleITK's LPS frame, header units, bad files. rasterize: an icosphere's voxel volume against
4/3 π r³, nested labels, an open surface refused. warp: a Gaussian bump displacement
u(x) = a exp(-|x - c|²/s²) e: inverse residual, pull-back of a ball, point mapping, extension.
ct: per-label mean intensities, calcification centroids, reproducible noise.
"""

import femreg_fenicsx  # noqa: F401, I001

import numpy as np
import pytest
from scipy import ndimage

sitk = pytest.importorskip("SimpleITK")
nib = pytest.importorskip("nibabel")
pytest.importorskip("vtk")

from femreg_fenicsx.exceptions import ImageError, SegmentationError  # noqa: E402
from femreg_fenicsx.imaging import ct, io, rasterize, warp  # noqa: E402

pytestmark = pytest.mark.serial

SPACING = (0.1, 0.1, 0.3)


def _rotation(ax: float, az: float) -> np.ndarray:
    ca, sa, cz, sz = np.cos(ax), np.sin(ax), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ rx


def _points(origin, spacing, direction, size) -> np.ndarray:
    """Voxel centres (cm) computed here, independently of io: x = o + D diag(sp) ijk."""
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in size], indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(origin) + (ijk * np.asarray(spacing)) @ np.asarray(direction).T


# ------------------------------------------------------------------------------------- io


@pytest.fixture(scope="module")
def rotated():
    origin, D, size = (1.5, -2.0, 3.25), _rotation(0.2, 0.3), (7, 6, 5)
    ref = io.grid(origin, SPACING, size, D, pixel_type=sitk.sitkFloat32)
    vals = np.random.default_rng(1).normal(size=size).astype(np.float32)
    return io.image_like(ref, vals), origin, D, size, vals


def test_nifti_round_trip_mm_on_disk(rotated, tmp_path):
    img, origin, D, size, vals = rotated
    path = io.write_image(img, tmp_path / "a.nii.gz")
    n = nib.load(str(path))
    assert n.header.get_xyzt_units()[0] == "mm"
    np.testing.assert_allclose(n.header.get_zooms()[:3], [1.0, 1.0, 3.0], rtol=1e-6)
    back = io.read_image(path)
    np.testing.assert_allclose(back.GetOrigin(), origin, atol=1e-6)
    np.testing.assert_allclose(back.GetSpacing(), SPACING, rtol=1e-6)
    np.testing.assert_allclose(np.reshape(back.GetDirection(), (3, 3)), D, atol=1e-6)
    np.testing.assert_array_equal(io.array_xyz(back), vals)
    # nibabel: RAS mm; the same voxel centres as our LPS cm
    ras = nib.affines.apply_affine(n.affine, np.stack(np.meshgrid(
        *[np.arange(k) for k in size], indexing="ij"), -1).reshape(-1, 3))
    lps_cm = ras * np.array([-1.0, -1.0, 1.0]) / 10.0
    truth = _points(origin, SPACING, D, size)
    np.testing.assert_allclose(lps_cm, truth, atol=1e-5)
    np.testing.assert_allclose(io.physical_points(back), truth, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(n.dataobj), vals)  # same (i, j, k) order
    # physical_to_index inverts physical_points
    np.testing.assert_allclose(io.physical_to_index(back, truth[[0, 17, -1]]),
                               [[0, 0, 0], np.unravel_index(17, size), np.subtract(size, 1)],
                               atol=1e-6)


@pytest.mark.parametrize("suffix", [".nrrd", ".mha"])
def test_nrrd_mha_round_trip(rotated, tmp_path, suffix):
    img, origin, D, size, vals = rotated
    path = io.write_image(img, tmp_path / f"a{suffix}")
    raw = sitk.ReadImage(str(path))  # on disk: mm
    np.testing.assert_allclose(raw.GetSpacing(), [1.0, 1.0, 3.0], rtol=1e-6)
    back = io.read_image(path)
    np.testing.assert_allclose(back.GetOrigin(), origin, atol=1e-6)
    np.testing.assert_allclose(back.GetSpacing(), SPACING, rtol=1e-6)
    np.testing.assert_allclose(np.reshape(back.GetDirection(), (3, 3)), D, atol=1e-6)
    np.testing.assert_array_equal(io.array_xyz(back), vals)


def test_vector_field_components_in_mm_on_disk(rotated, tmp_path):
    img = rotated[0]
    u = np.random.default_rng(2).normal(size=tuple(img.GetSize()) + (3,))
    path = io.write_image(warp.field_image(u, img), tmp_path / "u.nii.gz")
    on_disk = np.asarray(nib.load(str(path)).dataobj).reshape(u.shape)
    np.testing.assert_allclose(on_disk, 10.0 * u, rtol=1e-12)
    np.testing.assert_allclose(io.array_xyz(io.read_image(path)), u, rtol=1e-12)


def _nifti(path, unit):
    A = np.diag([-1.0, -1.0, 3.0, 1.0])
    A[:3, 3] = [10.0, 20.0, 30.0]
    n = nib.Nifti1Image(np.zeros((4, 5, 6), np.float32), A)
    n.header.set_xyzt_units(unit)
    nib.save(n, str(path))
    return path


def test_header_units(tmp_path):
    # no unit in the header: refused unless stated
    p = _nifti(tmp_path / "unknown.nii.gz", "unknown")
    with pytest.raises(ImageError, match="unknown.nii.gz.*spatial unit"):
        io.read_image(p)
    np.testing.assert_allclose(io.read_image(p, units="mm").GetSpacing(), [0.1, 0.1, 0.3])
    np.testing.assert_allclose(io.read_image(p, units="cm").GetSpacing(), [1.0, 1.0, 3.0])
    np.testing.assert_allclose(io.read_image(p, units="mm").GetOrigin(), [-1.0, -2.0, 3.0])
    with pytest.raises(ImageError, match="units='inch'"):
        io.read_image(p, units="inch")
    # a stated unit wins over units=
    p = _nifti(tmp_path / "m.nii.gz", "meter")
    np.testing.assert_allclose(io.read_image(p, units="mm").GetSpacing(), [100.0, 100.0, 300.0])
    p = _nifti(tmp_path / "um.nii.gz", "micron")
    np.testing.assert_allclose(io.read_image(p).GetSpacing(), [1e-4, 1e-4, 3e-4])
    # NIfTI has no cm code; NRRD does ("space units"), SimpleITK ignores it, read_image not
    hdr = (b'NRRD0004\ntype: float\ndimension: 3\nspace: left-posterior-superior\n'
           b'sizes: 4 5 6\nspace directions: (0.1,0,0) (0,0.1,0) (0,0,0.3)\n'
           b'space units: "cm" "cm" "cm"\nkinds: domain domain domain\nendian: little\n'
           b'encoding: raw\nspace origin: (1,2,3)\n\n')
    p = tmp_path / "cm.nrrd"
    p.write_bytes(hdr + np.zeros(120, np.float32).tobytes())
    img = io.read_image(p)
    np.testing.assert_allclose(img.GetSpacing(), [0.1, 0.1, 0.3], rtol=1e-12)
    np.testing.assert_allclose(img.GetOrigin(), [1.0, 2.0, 3.0], rtol=1e-12)
    p.write_bytes(hdr.replace(b'"cm" "cm" "cm"', b'"cm" "mm" "cm"') + bytes(480))
    with pytest.raises(ImageError, match="cm.nrrd.*space units"):
        io.read_image(p)


def test_bad_files(tmp_path):
    with pytest.raises(ImageError, match="nothere.nii.gz: no such file"):
        io.read_image(tmp_path / "nothere.nii.gz")
    flat = tmp_path / "flat.nii.gz"
    sitk.WriteImage(sitk.Image([8, 9], sitk.sitkUInt8), str(flat))
    with pytest.raises(ImageError, match="flat.nii.gz: a 3D image is expected, got 2D"):
        io.read_image(flat)
    junk = tmp_path / "junk.nii.gz"
    junk.write_bytes(b"not an image")
    with pytest.raises(ImageError, match="junk.nii.gz"):
        io.read_image(junk)
    with pytest.raises(ImageError, match="a.png: unknown image format"):
        io.read_image(tmp_path / "a.png")
    # qform and sform placing the voxels differently: refused, not guessed
    p = _nifti(tmp_path / "amb.nii.gz", "mm")
    n = nib.load(str(p))
    A, B = n.affine.copy(), n.affine.copy()
    B[:3, 3] += [5.0, 0.0, 0.0]  # sform 5 mm off the qform
    n.set_qform(A, code=1)
    n.set_sform(B, code=1)
    nib.save(n, str(p))
    with pytest.raises(ImageError, match="amb.nii.gz.*ambiguous"):
        io.read_image(p)
    with pytest.raises(ImageError, match="2D"):
        io.write_image(sitk.Image([4, 4], sitk.sitkUInt8), tmp_path / "w.nii.gz")
    assert not (tmp_path / "w.nii.gz").exists()


def test_check_same_grid(rotated):
    img = rotated[0]
    io.check_same_grid(img, sitk.Image(img))
    other = sitk.Image(img)
    other.SetSpacing((1.0, 1.0, 3.0))
    with pytest.raises(ImageError, match=r"day1.nii and day2.nii .*spacing"):
        io.check_same_grid(img, other, ("day1.nii", "day2.nii"))
    with pytest.raises(ImageError, match="direction must be orthonormal"):
        io.grid((0, 0, 0), SPACING, (4, 4, 4), np.diag([1.0, 1.0, 2.0]))
    with pytest.raises(ImageError, match="spacing must be three finite positive"):
        io.grid((0, 0, 0), (0.1, 0.0, 0.3), (4, 4, 4))


# ------------------------------------------------------------------------------ rasterize


def icosphere(centre, radius, level=4):
    """A closed triangulated sphere (vertices on the sphere) by icosahedron subdivision."""
    t = (1 + 5**0.5) / 2
    V = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t),
         (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    F = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    V = [np.asarray(v, float) / np.linalg.norm(v) for v in V]
    for _ in range(level):
        mid, F2 = {}, []

        def m(a, b, mid=mid):
            key = (min(a, b), max(a, b))
            if key not in mid:
                p = V[a] + V[b]
                V.append(p / np.linalg.norm(p))
                mid[key] = len(V) - 1
            return mid[key]

        for a, b, c in F:
            ab, bc, ca = m(a, b), m(b, c), m(c, a)
            F2 += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        F = F2
    return np.asarray(centre) + radius * np.asarray(V), np.asarray(F, np.int64)


def _polyhedron_volume(V, F):
    return abs(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum()) / 6


def test_rasterized_sphere_volume_and_nesting():
    centre = np.array([0.37, -0.21, 0.55])
    D = _rotation(0.25, -0.4)
    # the sphere near the grid's middle, its centre off the voxel lattice
    origin = centre - D @ (np.array([40.37, 40.21, 15.43]) * SPACING)
    ref = io.grid(origin, SPACING, (81, 81, 31), D)
    r_out, r_in = 3.0, 1.5
    outer, inner = icosphere(centre, r_out), icosphere(centre, r_in)
    lab = rasterize.label_image({"tissue": outer, "prostate": inner}, ref,
                                {"tissue": 1, "prostate": 2})
    a = io.array_xyz(lab)
    voxel = float(np.prod(SPACING))
    d = np.linalg.norm(io.physical_points(ref) - centre, axis=1).reshape(a.shape)
    hmax = max(SPACING)
    for value, (V, F), r in ((1, outer, r_out), (2, inner, r_in)):
        got = np.count_nonzero(a >= value) * voxel
        exact = 4 / 3 * np.pi * r**3
        poly = _polyhedron_volume(V, F)  # the icosphere is 0.2 % (level 4) inside the sphere
        layer = 4 * np.pi * r**2 * hmax
        assert abs(got - poly) < 0.02 * layer, (value, got, poly)
        assert abs(got - exact) < 0.05 * layer, (value, got, exact)
        # voxel centres are inside exactly when inside the polyhedron (within the facets' sag)
        n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        sag = r - np.min(np.abs(np.einsum('ij,ij->i', n, V[F[:, 0]] - centre))
                         / np.linalg.norm(n, axis=1))  # the facets' deepest point
        assert d[a >= value].max() < r + 1e-9
        assert d[a < value].min() > r - sag - 1e-9
    # nested: 2 inside 1, 1 between, 0 outside; centroid of the inner label at the centre
    assert np.all(d[a == 2] < r_in) and np.all(d[a == 1] > r_in - 0.02)
    assert np.all(d[a == 0] > r_out - 0.02)
    cen = io.physical_points(ref)[(a == 2).ravel()].mean(axis=0)
    np.testing.assert_allclose(cen, centre, atol=0.01)


def test_open_surface_refused():
    ref = io.grid((-2, -2, -2), SPACING, (40, 40, 14))
    V, F = icosphere((0, 0, 0), 1.0, level=2)
    with pytest.raises(SegmentationError, match="'bladder' is not closed: 3 edges"):
        rasterize.label_image({"bladder": (V, F[1:])}, ref, {"bladder": 3})
    with pytest.raises(SegmentationError, match="'bone'"):
        rasterize.label_image({"bone": (V[:, :2], F)}, ref, {"bone": 5})


# ----------------------------------------------------------------------------------- warp

A_BUMP, S_BUMP = 0.5, 3.0
C_BUMP = np.array([0.03, -0.07, 0.1])
E_BUMP = np.array([0.6, 0.0, 0.8])


def bump(X):
    return A_BUMP * np.exp(-((X - C_BUMP) ** 2).sum(-1) / S_BUMP**2)[..., None] * E_BUMP


def bump_jacobian_det(X):
    g = np.exp(-((X - C_BUMP) ** 2).sum(-1) / S_BUMP**2)
    grad_g = -2 * (X - C_BUMP) / S_BUMP**2 * g[..., None]  # ∇u = a e ⊗ ∇g: det = 1 + a e·∇g
    return 1 + A_BUMP * grad_g @ E_BUMP


@pytest.fixture(scope="module")
def field():
    size = (90, 90, 36)  # 9 × 9 × 10.8 cm around the bump
    ref = io.grid(C_BUMP - np.array([45, 45, 18]) * SPACING, SPACING, size,
                  pixel_type=sitk.sitkFloat32)
    X = io.physical_points(ref).reshape(size + (3,))
    U = warp.field_image(bump(X), ref)
    V, rmax = warp.invert_field(U)
    return ref, X, U, V, rmax


def test_invert_field_residual(field):
    ref, X, U, V, rmax = field
    # |∇u| = a |e| max|∇g| = 0.5 · sqrt(2/e)/3 ≈ 0.14: the fixed point contracts
    res = warp.inversion_residual(U, V)
    assert rmax < 1e-5 and res.max() < 1e-5, (rmax, res.max())
    # against the analytic forward map: v(X + u(X)) = -u(X) at material points X
    rng = np.random.default_rng(3)
    Xs = C_BUMP + rng.uniform(-3, 3, (200, 3))
    xs = Xs + bump(Xs)
    err = np.linalg.norm(warp._sample(V, xs) + bump(Xs), axis=1)
    assert err.max() < 5e-3, err.max()  # trilinear interpolation of v on 0.1 × 0.1 × 0.3


def test_map_points_matches_analytic(field):
    ref, X, U, V, rmax = field
    rng = np.random.default_rng(4)
    P = C_BUMP + rng.uniform(-4, 4, (300, 3))
    err = np.linalg.norm(warp.map_points(P, U) - (P + bump(P)), axis=1)
    # trilinear error ≤ Σ_d h_d²/8 · max|∂²u/∂x_d²| = (0.09 + 0.01 + 0.01)/8 · 2a/s² ≈ 1.5e-3
    # cm (measured 1.15e-3)
    assert err.max() < 1.6e-3, err.max()
    with pytest.raises(ImageError, match=r"points \[1\] lie outside"):
        warp.map_points(np.array([C_BUMP, C_BUMP + 20.0]), U)


def test_pull_back_moves_ball_by_u(field):
    ref, X, U, V, rmax = field
    R, h = 0.6, 0.3
    d = np.linalg.norm(X - C_BUMP, axis=-1)
    ball = np.clip(0.5 - (d - R) / h, 0.0, 1.0)  # anti-aliased ball centred at C_BUMP
    img = io.image_like(ref, ball.astype(np.float32))
    v_before = io.array_xyz(V)
    out = io.array_xyz(warp.pull_back(img, U, inverse=V)).astype(float)
    np.testing.assert_array_equal(io.array_xyz(V), v_before)  # V not consumed

    def centroid(w):
        return (X.reshape(-1, 3) * w.reshape(-1, 1)).sum(0) / w.sum()

    shift = centroid(out) - centroid(ball)
    # the pushed-forward mass: ∫ (X + u(X)) I(X) J(X) dX / ∫ I J dX, quadrature on the voxels
    w = ball * bump_jacobian_det(X)
    truth = centroid(w) + (bump(X) * w[..., None]).reshape(-1, 3).sum(0) / w.sum() \
        - centroid(ball)
    u_c = A_BUMP * E_BUMP
    assert np.linalg.norm(shift - truth) < 0.005, (shift, truth)
    assert np.linalg.norm(shift - u_c) < 0.03, (shift, u_c)  # < 0.3 of the finest voxel
    # nearest-neighbour pull-back of a label image keeps labels
    lab = io.image_like(ref, (d < R).astype(np.uint8))
    out_lab = warp.pull_back(lab, U, inverse=V, interpolator="nearest")
    assert out_lab.GetPixelID() == sitk.sitkUInt8
    assert set(np.unique(io.array_xyz(out_lab))) == {0, 1}
    with pytest.raises(ImageError, match="interpolator 'cubic'"):
        warp.pull_back(lab, U, inverse=V, interpolator="cubic")


def test_pull_back_inverts_itself_without_given_inverse():
    ref = io.grid((-2, -2, -2), SPACING, (40, 40, 14), pixel_type=sitk.sitkFloat32)
    X = io.physical_points(ref).reshape(40, 40, 14, 3)
    U = warp.field_image(np.zeros((40, 40, 14, 3)) + [0.2, 0.0, 0.0], ref)  # uniform shift
    img = io.image_like(ref, X[..., 0].astype(np.float32))  # I(x) = x
    out = io.array_xyz(warp.pull_back(img, U, default=-99.0))
    # I_t(x) = I(x - 0.2) = x - 0.2 inside; the default where x - 0.2 leaves the grid
    np.testing.assert_allclose(out[2:], X[2:, ..., 0] - 0.2, atol=1e-5)
    assert np.all(out[:2] == -99.0)


def test_extend_field_smooth_and_exact_on_known(field):
    ref, X, U, V, rmax = field
    u = bump(X)
    d = np.linalg.norm(X - C_BUMP, axis=-1)
    r0 = 2.5
    known = d < r0
    given = np.where(known[..., None], u, np.nan)
    ext = warp.extend_field(given, None, SPACING)  # known = finite voxels
    assert np.all(np.isfinite(ext))
    np.testing.assert_array_equal(ext[known], u[known])  # known values untouched
    # u is radial, so its values on the known ball's edge are (nearly) one constant g and the
    # harmonic extension (zero flux at the grid's faces) is that constant: g between
    # u(r0 - voxel) and u(r0) on the voxelized edge
    hi = bump(C_BUMP + [r0 - max(SPACING), 0, 0])
    lo = bump(C_BUMP + [r0, 0, 0])
    out = ext[~known]
    for c in (0, 2):
        assert out[:, c].min() > 0.98 * lo[c] and out[:, c].max() < 1.02 * hi[c], c
    assert np.abs(out[:, 1]).max() < 1e-6
    # smooth: no jump larger than the field's own largest neighbour difference
    for ax in range(3):
        jump = np.abs(np.diff(ext, axis=ax)).max()
        own = np.abs(np.diff(u, axis=ax)).max()
        assert jump <= 1.0001 * own, (ax, jump, own)
    # a constant is reproduced everywhere; fixed voxels are zero and the rest in between
    c = np.full(u.shape, np.nan)
    c[known] = [0.1, -0.2, 0.3]
    np.testing.assert_allclose(warp.extend_field(c, known, SPACING)[~known],
                               np.broadcast_to([0.1, -0.2, 0.3], out.shape), atol=1e-6)
    fixed = X[..., 0] > C_BUMP[0] + 3.5
    ext = warp.extend_field(c, known, SPACING, fixed_mask=fixed)
    assert np.all(ext[fixed] == 0.0)
    t = ext[~fixed & ~known] / [0.1, -0.2, 0.3]  # maximum principle: 0 <= u/c <= 1
    assert t.min() > -1e-6 and t.max() < 1 + 1e-6
    assert np.all(np.diff(ext[45:, 45, 18, 0]) <= 1e-7)  # decreasing towards the bone
    with pytest.raises(ImageError, match="nothing is known"):
        warp.extend_field(np.full(u.shape, np.nan), None, SPACING)


# ------------------------------------------------------------------------------------- ct

LABELS = {"tissue": 1, "prostate": 2, "bladder_cavity": 6, "rectum_cavity": 7, "bone": 5}


@pytest.fixture(scope="module")
def labels():
    return labels_image()


def labels_image():
    """A small rotated-grid label image: tissue box, prostate ball, two cavities, bone."""
    size = (60, 50, 20)
    D = _rotation(0.1, 0.2)
    ref = io.grid(-D @ (np.array([30, 25, 10]) * SPACING), SPACING, size, D)
    P = io.physical_points(ref).reshape(size + (3,))
    lab = np.zeros(size, np.uint8)
    lab[3:-3, 3:-3, 2:-2] = 1
    lab[np.linalg.norm(P - [0.0, 0.0, 0.0], axis=-1) < 1.5] = 2
    lab[np.linalg.norm(P - [-1.6, 0.9, 1.5], axis=-1) < 1.0] = 6
    lab[np.linalg.norm(P - [1.6, 0.9, -1.5], axis=-1) < 1.0] = 7
    lab[40:50, 5:15, 3:8] = 5
    return io.image_like(ref, lab)


def test_ct_mean_per_label(labels):
    img = ct.ct_image(labels, LABELS)
    assert img.GetPixelID() == sitk.sitkFloat32
    io.check_same_grid(img, labels)
    a, lab = io.array_xyz(img).astype(float), io.array_xyz(labels)
    names = {0: "outside", **{v: k for k, v in LABELS.items()}}
    for value, name in names.items():
        core = (lab == value)
        # away from the edges (the partial-volume blur reaches ~2 in-plane voxels)
        core = ndimage.binary_erosion(core, np.ones((5, 5, 3)), border_value=1)
        n = np.count_nonzero(core)
        assert n > 100, (name, n)
        tol = 4 * 20.0 / np.sqrt(n) + 0.5
        assert abs(a[core].mean() - ct.DEFAULT_INTENSITIES[name]) < tol, name
        assert abs(a[core].std() - 20.0) < 2.0, name
    with pytest.raises(ImageError, match=r"label values \[7\] occur"):
        ct.ct_image(labels, {k: v for k, v in LABELS.items() if k != "rectum_cavity"})
    with pytest.raises(ImageError, match="'seminal' has no intensity"):
        ct.ct_image(labels, {**LABELS, "seminal": 9})
    other = ct.ct_image(labels, LABELS, intensities={"prostate": 60.0}, noise_sd=0.0)
    assert io.array_xyz(other)[30, 25, 10] == pytest.approx(60.0, abs=1e-4)


def test_ct_calcifications_and_seed(labels):
    calc = [((0.23, -0.31, 0.12), 0.3), ((-0.6, 0.5, -0.45), 0.2)]
    img = io.array_xyz(ct.ct_image(labels, LABELS, calcifications=calc, seed=7)).astype(float)
    again = io.array_xyz(ct.ct_image(labels, LABELS, calcifications=calc, seed=7))
    np.testing.assert_array_equal(img, again)  # same seed, same image
    plain = io.array_xyz(ct.ct_image(labels, LABELS, seed=7)).astype(float)
    other = io.array_xyz(ct.ct_image(labels, LABELS, seed=8))
    assert np.abs(other - plain).mean() > 10  # another seed, other noise
    P = io.physical_points(labels).reshape(img.shape + (3,))
    near = np.zeros(img.shape, bool)
    for c, r in calc:
        d = np.linalg.norm(P - c, axis=-1)
        near |= d < r + 0.6
        assert img[d <= d.min()].min() > 800  # the voxel nearest the centre is bright
        assert np.count_nonzero(img[d < r] > 500) >= 4 * r / 0.3  # not a single voxel
        w = np.where((d < r + 0.3) & (img - 45 > 100), img - 45, 0.0)
        cen = (P * w[..., None]).reshape(-1, 3).sum(0) / w.sum()
        assert np.linalg.norm(cen - c) < 0.05, (c, cen)
        # the excess over the plain image integrates to the ball's volume × (1000 - 45)
        excess = (img - plain)[d < r + 0.6].sum() * np.prod(SPACING)
        assert excess == pytest.approx(4 / 3 * np.pi * r**3 * (1000 - 45), rel=0.03)
    # without calcifications the same seed gives the same image away from them
    np.testing.assert_array_equal(img[~near], plain[~near])
