"""Images in and out: NIfTI/NRRD files (mm on disk) ↔ ``SimpleITK.Image`` in cm in memory.

Frames and units:

* In memory every image is a ``SimpleITK.Image`` whose origin and spacing are in **cm** and
  whose physical frame is SimpleITK's (ITK's LPS convention: +x patient left, +y posterior,
  +z superior), which is the world frame of the FEM mesh. The direction may be any rotation.
* On disk NIfTI has no cm unit: files store **mm** (``xyzt_units`` = mm). :func:`read_image`
  checks the header's spatial unit with nibabel (ITK already rescales m and µm to mm) and
  divides by 10; :func:`write_image` multiplies by 10. nibabel reports the same file in RAS
  (x and y negated); :func:`read_image` checks that both readers put every voxel at the same
  physical point (an ambiguous qform/sform pair is refused rather than guessed).
* Vector images (3 components per voxel) are displacement fields in this package: their
  components are lengths and are converted too (cm in memory, mm on disk).
* numpy arrays exchanged with the rest of the package are indexed (i, j, k) = (x, y, z), the
  transpose of ``sitk.GetArrayFromImage`` (which is (z, y, x)); vector fields are
  (nx, ny, nz, 3). :func:`array_xyz` and :func:`image_like` convert.

Nothing here is collective (pure numpy/SimpleITK on one process).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from femreg_fenicsx.exceptions import ImageError

__all__ = ["MM_PER_CM", "affine", "array_xyz", "check_same_grid", "grid", "image_like",
           "physical_points", "read_image", "write_image"]

log = logging.getLogger(__name__)

MM_PER_CM = 10.0
"""Files store mm, memory holds cm."""

_NIFTI = (".nii", ".nii.gz")
_NRRD = (".nrrd", ".nhdr")
_META = (".mha", ".mhd")
_UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "meter": 1000.0, "um": 1e-3,
               "micron": 1e-3}


def _suffix(path: Path) -> str:
    name = path.name.lower()
    for s in _NIFTI + _NRRD + _META:
        if name.endswith(s):
            return s
    return path.suffix.lower()


def _check_geometry(img: sitk.Image, what: str) -> None:
    """Refuse images that are not 3D, or have non-finite/non-positive spacing or origin."""
    if img.GetDimension() != 3:
        raise ImageError(f"{what}: a 3D image is expected, got {img.GetDimension()}D "
                         f"(size {img.GetSize()})")
    sp = np.asarray(img.GetSpacing(), float)
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise ImageError(f"{what}: spacing must be finite and positive, got {tuple(sp)}")
    if not np.all(np.isfinite(img.GetOrigin())):
        raise ImageError(f"{what}: origin must be finite, got {img.GetOrigin()}")
    D = np.asarray(img.GetDirection(), float).reshape(3, 3)
    if not np.all(np.isfinite(D)) or not np.allclose(D.T @ D, np.eye(3), atol=1e-4):
        raise ImageError(f"{what}: the direction matrix must be orthonormal, got {D.tolist()}")
    if min(img.GetSize()) < 1:
        raise ImageError(f"{what}: empty image (size {img.GetSize()})")


def _nifti_unit_scale(path: Path, units: str | None) -> float:
    """Factor mm-per-(unit SimpleITK reports) for a NIfTI file: 1 when the header says mm, m
    or µm (ITK rescales those to mm), the factor of ``units`` when the header says nothing."""
    import nibabel as nib

    try:
        hdr = nib.load(str(path)).header
        space_unit = hdr.get_xyzt_units()[0]
    except Exception as e:  # noqa: BLE001 -- any reader failure means the file is unusable
        raise ImageError(f"{path}: nibabel cannot read the NIfTI header ({e})") from e
    if space_unit in ("mm", "meter", "micron"):
        if units is not None and units != {"meter": "m", "micron": "um"}.get(space_unit,
                                                                             space_unit):
            log.warning("%s: header says %s; units=%r ignored", path, space_unit, units)
        return 1.0
    if units is None:
        raise ImageError(f"{path}: the NIfTI header's spatial unit is {space_unit!r} (not mm, m "
                         "or µm), so the voxel size in cm is unknown: fix the header "
                         "(xyzt_units) or pass units='mm' (or 'cm', 'm') explicitly")
    return _unit_factor(path, units)


def _nrrd_header_field(path: Path, field: str) -> str | None:
    """The value of a NRRD header field (``space units``), read from the file's text header
    (SimpleITK does not report it): the lines up to the first empty line."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError as e:
        raise ImageError(f"{path}: cannot read the NRRD header ({e})") from e
    for raw in head.split(b"\n\n", 1)[0].split(b"\n")[1:]:
        line = raw.decode("latin-1").strip()
        if line.startswith("#") or ":" not in line:
            continue
        key, _, value = line.partition(":")
        if key.strip().lower() == field:
            return value.strip().lstrip("=").strip()
    return None


def _nrrd_unit_scale(path: Path, units: str | None) -> float:
    """mm per file unit for a NRRD file: its ``space units`` field when present (it wins over
    ``units``), else ``units``, else mm (NRRD's ``space`` names a scanner frame, whose unit is
    DICOM's mm)."""
    found = _nrrd_header_field(path, "space units")
    if found is not None:
        us = set(re.findall(r'"([^"]*)"', found)) or set(found.split())
        us = {u.strip().lower() for u in us}
        if len(us) != 1 or next(iter(us)) not in _UNIT_TO_MM:
            raise ImageError(f"{path}: NRRD space units {found!r}: expected one of "
                             f"{sorted(_UNIT_TO_MM)}, the same on every axis")
        unit = next(iter(us))
        if units is not None and units != unit:
            log.warning("%s: header says space units %r; units=%r ignored", path, unit, units)
        return _UNIT_TO_MM[unit]
    return _unit_factor(path, units) if units is not None else 1.0


def _unit_factor(path: Path, units: str) -> float:
    if units not in _UNIT_TO_MM:
        raise ImageError(f"{path}: units={units!r}: expected one of {sorted(_UNIT_TO_MM)}")
    return _UNIT_TO_MM[units]


def _check_nifti_frame(path: Path, img_mm: sitk.Image) -> None:
    """Refuse an ambiguous NIfTI frame: a qform and an sform (both set) that place the corner
    voxels at different points (readers differ in which one they use), or nibabel (RAS) and
    SimpleITK (LPS) placing them differently. Tolerance: 5 % of the smallest voxel size."""
    import nibabel as nib

    nimg = nib.load(str(path))
    hdr = nimg.header
    # nibabel's affines are in the header's unit; ITK rescaled m and µm to mm
    to_mm = {"meter": 1000.0, "micron": 1e-3}.get(hdr.get_xyzt_units()[0], 1.0)
    size = np.asarray(img_mm.GetSize()[:3])
    corners = np.array([[i, j, k] for i in (0, size[0] - 1) for j in (0, size[1] - 1)
                        for k in (0, size[2] - 1)], float)
    tol = 0.05 * float(min(img_mm.GetSpacing()[:3]))

    def lps(A: np.ndarray) -> np.ndarray:
        A = np.asarray(A, float) * to_mm
        return (corners @ A[:3, :3].T + A[:3, 3]) * np.array([-1.0, -1.0, 1.0])

    if int(hdr["qform_code"]) > 0 and int(hdr["sform_code"]) > 0:
        err = float(np.max(np.abs(lps(hdr.get_qform()) - lps(hdr.get_sform()))))
        if err > tol:
            raise ImageError(f"{path}: its qform and sform disagree (they place a corner voxel "
                             f"{err:.3g} mm apart): the physical frame is ambiguous; rewrite the "
                             "file with one orientation (or set the unwanted one's code to 0)")
    lps_itk = np.array([img_mm.TransformContinuousIndexToPhysicalPoint(c.tolist())
                        for c in corners])
    err = float(np.max(np.abs(lps(nimg.affine) - lps_itk)))
    if err > tol:
        raise ImageError(f"{path}: nibabel and SimpleITK place a corner voxel {err:.3g} mm "
                         "apart (a sheared or non-orthonormal sform?): the physical frame is "
                         "ambiguous; rewrite the file with one consistent orientation")


def read_image(path: str | Path, *, units: str | None = None) -> sitk.Image:
    """Read a 3D image (NIfTI ``.nii``/``.nii.gz``, NRRD ``.nrrd``/``.nhdr``, MetaImage
    ``.mha``/``.mhd``) and return it with origin and spacing in **cm**.

    Args:
        path: the file.
        units: the file's length unit when the header does not state one (NIfTI
            ``xyzt_units`` = unknown): ``"mm"``, ``"cm"``, ``"m"`` or ``"um"``. A NIfTI header
            that says mm, m or µm always wins. NRRD without ``space units`` and MetaImage are
            read as mm unless ``units`` says otherwise.

    Returns:
        The image in the world (LPS) frame, lengths in cm; vector images (displacement fields)
        also have their components in cm.

    Raises:
        ImageError: naming ``path``: missing/unreadable file, unknown format, not 3D, spacing
        not finite and positive, unknown NIfTI units, or an ambiguous NIfTI frame.
    """
    path = Path(path)
    suffix = _suffix(path)
    if suffix not in _NIFTI + _NRRD + _META:
        raise ImageError(f"{path}: unknown image format {suffix!r}: expected NIfTI (.nii, "
                         ".nii.gz), NRRD (.nrrd, .nhdr) or MetaImage (.mha, .mhd)")
    if not path.is_file():
        raise ImageError(f"{path}: no such file")
    try:
        img = sitk.ReadImage(str(path))
    except RuntimeError as e:
        raise ImageError(f"{path}: SimpleITK cannot read it ({str(e).strip().splitlines()[-1]})"
                         ) from e
    if img.GetDimension() == 4 and img.GetSize()[3] == 1:
        img = img[:, :, :, 0]
    _check_geometry(img, str(path))
    if suffix in _NIFTI:
        scale = _nifti_unit_scale(path, units)
        _check_nifti_frame(path, img)
    elif suffix in _NRRD:
        scale = _nrrd_unit_scale(path, units)
    else:
        scale = _unit_factor(path, units) if units is not None else 1.0
    # scale: mm per file unit as SimpleITK reported it; memory holds cm
    f = scale / MM_PER_CM
    return _scaled(img, f)


def _scaled(img: sitk.Image, f: float) -> sitk.Image:
    """A copy of ``img`` with origin, spacing (and vector components) multiplied by ``f``."""
    if img.GetNumberOfComponentsPerPixel() > 1:
        out = sitk.GetImageFromArray(sitk.GetArrayFromImage(img).astype(np.float64) * f,
                                     isVector=True)
    else:
        out = sitk.Image(img)
    out.SetOrigin(tuple(float(o) * f for o in img.GetOrigin()))
    out.SetSpacing(tuple(float(s) * f for s in img.GetSpacing()))
    out.SetDirection(img.GetDirection())
    return out


def write_image(img: sitk.Image, path: str | Path) -> Path:
    """Write an in-memory (cm) image to NIfTI/NRRD/MetaImage in **mm**.

    NIfTI files get ``xyzt_units`` = mm (SimpleITK writes qform and sform, both equal);
    vector images (displacement fields) get their components converted to mm as well. Parent
    directories are created.

    Args:
        img: a 3D image, origin/spacing in cm, world (LPS) frame.
        path: the target file (``.nii.gz`` recommended).

    Returns:
        The path written.

    Raises:
        ImageError: unknown suffix, or an image that is not 3D / has invalid spacing (nothing
        written).
    """
    path = Path(path)
    suffix = _suffix(path)
    if suffix not in _NIFTI + _NRRD + _META:
        raise ImageError(f"{path}: cannot write format {suffix!r}: use .nii.gz, .nii, .nrrd "
                         "or .mha")
    _check_geometry(img, f"image to write to {path}")
    out = _scaled(img, MM_PER_CM)
    path.parent.mkdir(parents=True, exist_ok=True)
    sitk.WriteImage(out, str(path), True)
    return path


def array_xyz(img: sitk.Image) -> np.ndarray:
    """The voxel values indexed (i, j, k) = (x, y, z): shape (nx, ny, nz) for scalar images,
    (nx, ny, nz, c) for vector images. A copy (a transposed view of SimpleITK's copy)."""
    a = sitk.GetArrayFromImage(img)
    return a.transpose(2, 1, 0, 3) if a.ndim == 4 else a.transpose(2, 1, 0)


def image_like(reference: sitk.Image, array_xyz: np.ndarray, *,
               vector: bool = False) -> sitk.Image:
    """A SimpleITK image with ``reference``'s origin, spacing and direction (cm) and the
    values of ``array_xyz`` (indexed (i, j, k); (nx, ny, nz, c) when ``vector``).

    The pixel type follows the array's dtype (vector images of float64 arrays are
    VectorFloat64, the type displacement-field transforms need).

    Raises:
        ImageError: when the array's shape does not match the reference's size.
    """
    a = np.asarray(array_xyz)
    size = tuple(reference.GetSize())
    want = size + ((a.shape[-1],) if vector else ())
    if a.shape != want or (vector and a.ndim != 4):
        raise ImageError(f"array of shape {a.shape} does not fit the reference grid of size "
                         f"{size} ({'vector' if vector else 'scalar'} image expected, "
                         f"shape {want})")
    if a.dtype == bool:
        a = a.astype(np.uint8)
    t = a.transpose(2, 1, 0, 3) if vector else a.transpose(2, 1, 0)
    out = sitk.GetImageFromArray(np.ascontiguousarray(t), isVector=vector)
    out.SetOrigin(reference.GetOrigin())
    out.SetSpacing(reference.GetSpacing())
    out.SetDirection(reference.GetDirection())
    return out


def grid(origin: Sequence[float], spacing: Sequence[float], size: Sequence[int],
         direction: Sequence[float] | np.ndarray | None = None, *,
         pixel_type: int = sitk.sitkUInt8) -> sitk.Image:
    """An empty (zero) reference image: the grid other images are made on.

    Args:
        origin: physical position (cm) of voxel (0, 0, 0)'s centre, world frame.
        spacing: voxel size (cm) along the image axes, e.g. the paper's (0.1, 0.1, 0.3).
        size: number of voxels (nx, ny, nz).
        direction: 3×3 rotation (columns = image axes in the world frame), flat or 3×3;
            identity by default.
        pixel_type: a SimpleITK pixel type.

    Raises:
        ImageError: spacing not finite/positive, size < 1, direction not a rotation.
    """
    size = [int(n) for n in size]
    if len(size) != 3 or min(size) < 1:
        raise ImageError(f"grid: size must be three positive integers, got {size}")
    img = sitk.Image(size, pixel_type)
    sp = [float(s) for s in spacing]
    if len(sp) != 3 or not np.all(np.isfinite(sp)) or min(sp) <= 0:
        raise ImageError(f"grid: spacing must be three finite positive lengths (cm), got {sp}")
    img.SetSpacing(sp)
    img.SetOrigin([float(o) for o in origin])
    if direction is not None:
        D = np.asarray(direction, float).reshape(3, 3)
        if not np.allclose(D.T @ D, np.eye(3), atol=1e-6):
            raise ImageError(f"grid: direction must be orthonormal, got {D.tolist()}")
        img.SetDirection(D.ravel().tolist())
    _check_geometry(img, "grid")
    return img


def affine(img: sitk.Image) -> np.ndarray:
    """The 4×4 matrix mapping a (continuous) voxel index (i, j, k, 1) to the physical point
    (x, y, z, 1) in cm, world (LPS) frame: ``x = origin + D @ diag(spacing) @ index``."""
    D = np.asarray(img.GetDirection(), float).reshape(3, 3)
    A = np.eye(4)
    A[:3, :3] = D * np.asarray(img.GetSpacing(), float)[None, :]
    A[:3, 3] = img.GetOrigin()
    return A


def physical_points(img: sitk.Image) -> np.ndarray:
    """Voxel-centre coordinates (cm, world frame), shape (nx·ny·nz, 3), in the order of
    ``array_xyz(img).reshape(-1)`` (i slowest, k fastest)."""
    nx, ny, nz = img.GetSize()[:3]
    A = affine(img)
    idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"),
                   axis=-1).reshape(-1, 3).astype(float)
    return idx @ A[:3, :3].T + A[:3, 3]


def physical_to_index(img: sitk.Image, points: np.ndarray) -> np.ndarray:
    """Continuous voxel indices (i, j, k) of physical points (cm, world frame), (N, 3)."""
    A = affine(img)
    return (np.asarray(points, float) - A[:3, 3]) @ np.linalg.inv(A[:3, :3]).T


def check_same_grid(a: sitk.Image, b: sitk.Image, names: Sequence[str] = ("a", "b"), *,
                    rtol: float = 1e-5) -> None:
    """Raise unless ``a`` and ``b`` share size, spacing, origin and direction.

    Tolerances: spacing relative ``rtol``; origin ``rtol``·1e3 of the smallest voxel size
    (NIfTI stores float32 offsets); direction 1e-5 (absolute, per entry).

    Args:
        a, b: the images.
        names: how to call them in the message (typically their file names).

    Raises:
        ImageError: naming both and every quantity that differs (with both values).
    """
    na, nb = names
    diffs = []
    if tuple(a.GetSize()) != tuple(b.GetSize()):
        diffs.append(f"size {a.GetSize()} vs {b.GetSize()}")
    sa, sb = np.asarray(a.GetSpacing()), np.asarray(b.GetSpacing())
    if sa.shape != sb.shape or not np.allclose(sa, sb, rtol=rtol, atol=0):
        diffs.append(f"spacing {tuple(sa)} vs {tuple(sb)} cm")
    oa, ob = np.asarray(a.GetOrigin()), np.asarray(b.GetOrigin())
    if oa.shape != ob.shape or np.max(np.abs(oa - ob)) > 1e3 * rtol * float(min(sa.min(), sb.min())):
        diffs.append(f"origin {tuple(oa)} vs {tuple(ob)} cm")
    da, db = np.asarray(a.GetDirection()), np.asarray(b.GetDirection())
    if da.shape != db.shape or np.max(np.abs(da - db)) > 1e-5:
        diffs.append(f"direction {tuple(np.round(da, 6))} vs {tuple(np.round(db, 6))}")
    if diffs:
        raise ImageError(f"{na} and {nb} are not on the same grid: " + "; ".join(diffs)
                         + " (resample one onto the other, or state the transform between them)")
