"""The competitors (SimpleITK Demons, B-spline) on a synthetic CT-like pair with a known field.

The pair: a textured body (smoothed noise, HU-like), an ellipsoidal organ, four small bright
calcifications, on an anisotropic grid. The treatment-day image is the planning-day image
pulled back through a known smooth field: I_t(x) = I_p(x + v(x)) with v(x) = -a g(x), g a
Gaussian bump, resampled by SimpleITK (DisplacementFieldTransform + Resample). The forward
field u (X on the planning day is at X + u(X) on the treatment day) is v's inverse, solved
pointwise by fixed-point iteration x = X - v(x), so the truth does not depend on a numerical
field inversion.
"""

import femreg_fenicsx  # noqa: F401, I001

import re
import time

import numpy as np
import pytest
from scipy import ndimage

from femreg_fenicsx.exceptions import ImageError

sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (FEMREG_IMAGING_PIP) not installed")

from femreg_fenicsx import compare  # noqa: E402

pytestmark = pytest.mark.serial

AIR = -1000.0
SPACING = (0.1, 0.1, 0.3)  # the paper's grid
SIZE = (120, 100, 32)
ORGAN_CENTRE = np.array([0.3, -0.2, 0.15])
ORGAN_SEMI_AXES = np.array([2.0, 1.5, 1.5])
BUMP_AMPLITUDE = np.array([0.35, -0.30, 0.25])  # forward field ≈ +a g at the organ (cm)
BUMP_SIGMA = 3.0
CALCIFICATIONS = np.array([[-0.8, 0.3, 0.6], [0.9, -0.6, -0.45], [0.2, 0.6, -0.6],
                           [1.2, 0.4, 0.9]]) + ORGAN_CENTRE
CALC_RADII = np.array([0.25, 0.2, 0.3, 0.25])


def _image(a_xyz, origin, spacing):
    a = np.asarray(a_xyz)
    axes = (2, 1, 0, 3) if a.ndim == 4 else (2, 1, 0)
    im = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(a, axes)), isVector=a.ndim == 4)
    im.SetOrigin(tuple(float(o) for o in origin))
    im.SetSpacing(tuple(float(s) for s in spacing))
    return im


def inverse_field(x):
    """v(x) = -a g(x): the treatment-day image at x samples the planning image at x + v(x)."""
    d = (np.asarray(x, float) - ORGAN_CENTRE) / BUMP_SIGMA
    return -BUMP_AMPLITUDE * np.exp(-0.5 * np.sum(d * d, axis=-1))[..., None]


def forward_map(X, iterations=60):
    """x(X) with x + v(x) = X, i.e. the treatment-day position X + u(X) of planning point X."""
    X = np.asarray(X, float)
    x = X.copy()
    for _ in range(iterations):
        x = X - inverse_field(x)
    return x


def make_pair(spacing=SPACING, size=SIZE, *, seed=0, calcifications=True):
    """(planning, treatment, grid points (nx, ny, nz, 3)) of the synthetic CT pair (cm)."""
    rng = np.random.default_rng(seed)
    spacing = np.asarray(spacing, float)
    size = np.asarray(size, int)
    origin = ORGAN_CENTRE - 0.5 * (size - 1) * spacing
    axes = [origin[d] + spacing[d] * np.arange(size[d]) for d in range(3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    extent = (size - 1) * spacing
    # body: an elliptic cylinder along z filling ~90 % of the field of view in x, y
    rb = 0.45 * extent[:2]
    body = np.sum(((X[..., :2] - origin[:2] - 0.5 * extent[:2]) / rb) ** 2, axis=-1) < 1
    # texture: Gaussian-smoothed noise, correlation length ~0.4 cm, ~40 HU
    tex = ndimage.gaussian_filter(rng.standard_normal(tuple(size)), 0.4 / spacing,
                                  mode="wrap")
    tex *= 40.0 / tex.std()
    organ = np.sum(((X - ORGAN_CENTRE) / ORGAN_SEMI_AXES) ** 2, axis=-1) < 1
    img = np.where(body, 20.0 + tex, AIR)
    img = img + 40.0 * ndimage.gaussian_filter(organ.astype(float), 0.5)
    if calcifications:
        # partial-volume spheres: the fraction of 4^3 sub-samples inside each sphere
        sub = (np.arange(4) + 0.5) / 4 - 0.5
        offs = np.stack(np.meshgrid(sub, sub, sub, indexing="ij"), -1).reshape(-1, 3) * spacing
        for c, r in zip(CALCIFICATIONS, CALC_RADII):
            lo = np.maximum(np.floor((c - r - origin) / spacing).astype(int) - 1, 0)
            hi = np.minimum(np.ceil((c + r - origin) / spacing).astype(int) + 2, size)
            blk = X[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
            inside = np.linalg.norm(blk[..., None, :] + offs - c, axis=-1) < r
            img[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] += 800.0 * inside.mean(axis=-1)
    img = img + 5.0 * rng.standard_normal(img.shape)
    planning = _image(img.astype(np.float32), origin, spacing)
    v = _image(inverse_field(X), origin, spacing)  # (z, y, x, 3) vector image
    tx = sitk.DisplacementFieldTransform(sitk.Cast(v, sitk.sitkVectorFloat64))
    treatment = sitk.Resample(planning, planning, tx, sitk.sitkLinear, AIR, sitk.sitkFloat32)
    return planning, treatment, X



def _organ_mask(X):
    return np.sum(((X - ORGAN_CENTRE) / ORGAN_SEMI_AXES) ** 2, axis=-1) < 1


@pytest.fixture(scope="module")
def pair():
    return make_pair()


@pytest.fixture(scope="module")
def registered(pair):
    planning, treatment, _ = pair
    organ_box = ORGAN_CENTRE + np.array([-1.0, 1.0])[:, None] * ORGAN_SEMI_AXES
    roi = compare.box_around(organ_box, 2.5)
    out = {}
    t = time.perf_counter()
    out["demons"] = compare.demons_registration(planning, treatment, roi=roi)
    out["bspline"] = compare.bspline_registration(planning, treatment, roi=roi)
    out["wall"] = time.perf_counter() - t
    out["roi"] = roi
    return out


@pytest.mark.parametrize("method", ["demons", "bspline"])
def test_registration_recovers_known_field(pair, registered, method):
    """Both competitors cut the landmark error vs identity by >= 4x (measured ~10-20x), and
    their field matches the known forward field in the organ to 25 % of its mean size
    (measured ~10-15 %): with fixed/moving swapped the error would be ~2x |u|."""
    planning, treatment, X = pair
    reg = registered[method]
    truth = forward_map(CALCIFICATIONS)
    identity = np.linalg.norm(CALCIFICATIONS - truth, axis=1)
    err = np.linalg.norm(reg.map_points(CALCIFICATIONS) - truth, axis=1)
    assert identity.mean() > 0.4
    assert err.mean() < identity.mean() / 4, (method, err, identity)
    assert err.max() < 0.15, (method, err)

    Xo = X[_organ_mask(X)]
    u = forward_map(Xo) - Xo
    d = reg.displacement_at(Xo)
    dev = np.linalg.norm(d - u, axis=1)
    size = np.linalg.norm(u, axis=1).mean()
    assert dev.mean() < 0.25 * size, (method, dev.mean(), size)
    assert np.linalg.norm(-d - u, axis=1).mean() > 1.5 * size  # the sign is what is checked

    # the field lives on the region-of-interest crop of the planning grid, world frame
    f = reg.forward_field
    assert f.GetPixelID() == sitk.sitkVectorFloat64
    assert f.GetSpacing() == pytest.approx(planning.GetSpacing())
    lo = np.asarray(f.GetOrigin())
    hi = lo + (np.asarray(f.GetSize()) - 1) * np.asarray(f.GetSpacing())
    assert np.all(lo >= np.asarray(planning.GetOrigin()) - 1e-9)
    assert np.all(lo <= registered["roi"][0] + f.GetSpacing())
    assert np.all(hi >= registered["roi"][1] - np.asarray(f.GetSpacing()))
    assert tuple(f.GetSize()) != tuple(planning.GetSize())
    assert reg.seconds > 0 and reg.parameters["library"].startswith("SimpleITK")
    with pytest.raises(ImageError, match="outside the registered field"):
        reg.map_points([[-5.5, 0.0, 0.0]])
    assert reg.map_points([[-5.5, 0.0, 0.0]], outside="identity") == pytest.approx(
        np.array([[-5.5, 0.0, 0.0]]))

    # the treatment image pulled through the field looks more like the planning image than
    # before (the residual is mostly white noise and interpolation blur of the texture)
    back = sitk.GetArrayFromImage(reg.resample_treatment(treatment))
    ref = sitk.GetArrayFromImage(compare.crop_to_box(planning, registered["roi"]))
    before = sitk.GetArrayFromImage(compare.crop_to_box(treatment, registered["roi"]))
    inner = (slice(3, -3),) * 3
    assert np.abs(back - ref)[inner].mean() < 0.85 * np.abs(before - ref)[inner].mean()


def test_competitor_time_budget(registered):
    """Both registrations of the test's pair (crop of 92 x 82 x 28 voxels) within 90 s
    together on 2 shared cores (measured 30-50 s under a load of 4-6)."""
    assert registered["wall"] < 90, registered["wall"]


def test_landmark_centroid(pair):
    """Intensity-weighted centroids find the calcifications (radius 0.2-0.3 cm on 40 HU
    texture) from guesses 0.2-0.3 cm off: within 0.05 cm on the planning image as built
    (measured <= 0.034 cm over 4 seeds), within 0.06 cm on the resampled treatment image
    (measured <= 0.051 cm: linear resampling blurs the spot over the 0.3 cm slices, and the
    3-sigma threshold then truncates it slightly asymmetrically)."""
    planning, treatment, _ = pair
    for image, truth, tol in ((planning, CALCIFICATIONS, 0.05),
                              (treatment, forward_map(CALCIFICATIONS), 0.06)):
        for c in truth:
            for off in ([0.12, -0.1, 0.15], [-0.15, 0.1, -0.2]):
                found = compare.landmark_centroid(image, c + np.asarray(off), 0.6)
                assert np.linalg.norm(found - c) < tol, (found, c)
    with pytest.raises(ImageError, match="misses the image"):
        compare.landmark_centroid(planning, [50.0, 0.0, 0.0], 0.5)
    with pytest.raises(ImageError, match="nothing brighter"):
        compare.landmark_centroid(planning, CALCIFICATIONS[0], 0.5, background=5000.0)


def _cells(line):
    return [c.strip() for c in line.strip().strip("|").split("|")]


def test_landmark_table(registered):
    """Table 2's layout: a row per landmark, Average and Time rows, a column per method."""
    truth = forward_map(CALCIFICATIONS)
    names = [f"Landmark {i + 1}" for i in range(len(truth))]
    ours = truth + np.array([0.03, -0.02, 0.01])  # stands in for the FEM result
    preds = {"identity": CALCIFICATIONS, "ours": ours,
             "demons": registered["demons"].map_points(CALCIFICATIONS),
             "bspline": registered["bspline"].map_points(CALCIFICATIONS)}
    rows = compare.landmark_errors(preds, truth, names)
    assert [r["method"] for r in rows] == list(preds)
    assert rows[1]["errors"] == pytest.approx([np.sqrt(0.03**2 + 0.02**2 + 0.01**2)] * 4)
    seconds = {"ours": 12.0, "demons": registered["demons"].seconds,
               "bspline": registered["bspline"].seconds}
    md = compare.landmark_table_markdown(rows, seconds)
    lines = md.strip().splitlines()
    assert _cells(lines[0]) == ["Landmark (error, cm)", "identity", "ours", "demons", "bspline"]
    assert re.fullmatch(r"\|(---\|){5}", lines[1])
    assert [_cells(ln)[0] for ln in lines[2:]] == [*names, "Average", "Time (s)"]
    for i, ln in enumerate(lines[2:6]):
        assert [float(c) for c in _cells(ln)[1:]] == pytest.approx(
            [r["errors"][i] for r in rows], abs=1e-4)
    assert [float(c) for c in _cells(lines[6])[1:]] == pytest.approx(
        [r["average"] for r in rows], abs=1e-4)
    t = _cells(lines[7])[1:]
    assert t[0] == "–" and float(t[1]) == 12.0
    assert float(t[2]) == pytest.approx(registered["demons"].seconds, abs=0.05)
    # the paper's orientation
    md2 = compare.landmark_table_markdown(rows, seconds, layout="method_rows", digits=3)
    l2 = md2.strip().splitlines()
    assert _cells(l2[0]) == ["Method", *[f"{n} (cm)" for n in names], "Average (cm)",
                             "Time (s)"]
    assert [_cells(ln)[0] for ln in l2[2:]] == list(preds)
    assert float(_cells(l2[3])[-2]) == pytest.approx(rows[1]["average"], abs=1e-3)
    with pytest.raises(ValueError, match="expected"):
        compare.landmark_errors({"x": truth[:2]}, truth, names)
    with pytest.raises(ValueError, match="layout"):
        compare.landmark_table_markdown(rows, layout="sideways")


def test_bad_input_is_refused(pair):
    """Pairs that cannot be registered raise ImageError naming the problem, before any work."""
    planning, treatment, _ = pair
    far = sitk.Image(treatment)
    far.SetOrigin(tuple(np.asarray(treatment.GetOrigin()) + np.array([0.0, 0.0, 100.0])))
    for fn in (compare.demons_registration, compare.bspline_registration):
        with pytest.raises(ImageError, match="do not overlap in the world frame"):
            fn(planning, far)
    flat = sitk.Image([30, 20], sitk.sitkFloat32)
    with pytest.raises(ImageError, match="treatment image: expected a 3D scalar image"):
        compare.demons_registration(planning, flat)
    with pytest.raises(ImageError, match="planning image: expected a 3D scalar image"):
        compare.bspline_registration(flat, treatment)
    with pytest.raises(ImageError, match="expected a SimpleITK.Image"):
        compare.demons_registration(np.zeros((4, 4, 4)), treatment)
    with pytest.raises(ImageError, match="does not overlap the image"):
        compare.demons_registration(planning, treatment,
                                    roi=([40.0, 40.0, 40.0], [45.0, 45.0, 45.0]))
    with pytest.raises(ValueError, match="unknown Demons variant"):
        compare.demons_registration(planning, treatment, variant="fluid")


def test_demons_variants_run(pair):
    """Every Demons variant runs (short settings on a 2x shrunk pair) and moves the
    landmarks towards their treatment-day positions; the pyramid keeps coarse voxels about
    isotropic on the paper's grid."""
    from femreg_fenicsx.compare.demons import level_shrink_factors

    assert level_shrink_factors((0.1, 0.1, 0.3), 4) == [4, 4, 1]
    assert level_shrink_factors((0.1, 0.1, 0.3), 1) == [1, 1, 1]
    planning, treatment, _ = pair
    small = [sitk.BinShrink(im, [2, 2, 1]) for im in (planning, treatment)]
    truth = forward_map(CALCIFICATIONS)
    identity = np.linalg.norm(CALCIFICATIONS - truth, axis=1).mean()
    for variant in compare.DEMONS_VARIANTS:
        reg = compare.demons_registration(*small, variant=variant, levels=(2, 1),
                                          iterations=(30, 10))
        err = np.linalg.norm(reg.map_points(CALCIFICATIONS) - truth, axis=1).mean()
        assert err < 0.5 * identity, (variant, err, identity)
        assert reg.parameters["filter"] == compare.DEMONS_VARIANTS[variant]
        assert [lv["iterations"] for lv in reg.parameters["per_level"]] == [30, 10]
