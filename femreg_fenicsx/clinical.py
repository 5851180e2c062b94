"""The paper's clinical case (section 4.2) end to end, on a pelvis phantom whose truth is known.

The pipeline a radiotherapy researcher runs on two segmented CT scans of one pelvis:

1. :func:`make_phantom_case` stands in for the scanner: the phantom scene (:mod:`femreg_fenicsx.
   phantom`) deformed by a hidden treatment-day load, both days' label images and CT-like
   images on the paper's grid (0.1 × 0.1 × 0.3 cm), the treatment-day CT the planning CT
   pulled back through the true displacement, and the calcification landmarks of both days.
   It writes what a user would have: NIfTI files and a landmark file (and the truth, apart).
2. :func:`register_labels` is what the user runs on their own files: planning labels →
   conforming scene (:func:`femreg_fenicsx.imaging.segment.scene_from_labels`), treatment
   labels → target surfaces, estimation of E and forces, then :func:`image_products`: the
   displacement on the image grid, the planning CT warped into the treatment frame, Fig. 8
   overlays and landmark errors.
3. :func:`run_phantom_case` adds the paper's comparison (identity, Demons, B-spline on the same
   image pair, with and without the calcifications in the images) and writes ``report.md`` /
   ``report.json`` with the landmark table (the paper's Table 2), per-organ surface errors, the
   recovered E ratio against the truth and the time split.

Collective: every function here is called on all ranks; image work runs on rank 0 inside
:func:`~femreg_fenicsx.collective.collective` blocks, so an error there is raised everywhere.
"""

from __future__ import annotations

from mpi4py import MPI

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from femreg_fenicsx.collective import collective, on_rank0
from femreg_fenicsx.exceptions import FemregError, ImageError
from femreg_fenicsx.report import _jsonable

__all__ = ["CASE_FILES", "PhantomCase", "Timer", "image_products", "make_phantom_case",
           "read_landmarks", "register_labels", "run_phantom_case", "write_landmarks"]

log = logging.getLogger(__name__)

#: What :func:`make_phantom_case` writes, by role (file names inside the case directory).
CASE_FILES = {
    "planning_ct": "planning_ct.nii.gz", "treatment_ct": "treatment_ct.nii.gz",
    "planning_ct_nocalc": "planning_ct_nocalc.nii.gz",
    "treatment_ct_nocalc": "treatment_ct_nocalc.nii.gz",
    "planning_labels": "planning_labels.nii.gz", "treatment_labels": "treatment_labels.nii.gz",
    "landmarks": "landmarks.json", "truth": "truth.json",
}


def _say(comm: MPI.Comm, msg: str) -> None:
    if comm.rank == 0:
        print(msg, flush=True)


class Timer:
    """Wall time per named stage, summed over repeats; shows progress as it goes."""

    def __init__(self, comm: MPI.Comm, progress: bool = True) -> None:
        self.comm, self.progress = comm, progress
        self.seconds: dict[str, float] = {}

    def stage(self, name: str, what: str):
        timer = self

        class _Stage:
            def __enter__(self):
                if timer.progress:
                    _say(timer.comm, f"[{name}] {what} ...")
                self.t0 = time.perf_counter()
                return self

            def __exit__(self, exc_type, exc, tb):
                dt = time.perf_counter() - self.t0
                timer.seconds[name] = timer.seconds.get(name, 0.0) + dt
                if timer.progress and exc_type is None:
                    _say(timer.comm, f"[{name}] {what}: {dt:.1f} s")
                return False

        return _Stage()


# --- landmarks --------------------------------------------------------------------------------

def write_landmarks(path: Path | str, names: Sequence[str], planning: np.ndarray,
                    treatment: np.ndarray | None = None, radii: Sequence[float] | None = None
                    ) -> None:
    """A landmark file: JSON ``{"units": "cm", "landmarks": [{"name", "planning": [x, y, z],
    "treatment": [x, y, z] (optional), "radius"}]}`` in the world (image) frame."""
    P = np.asarray(planning, float).reshape(-1, 3)
    T = None if treatment is None else np.asarray(treatment, float).reshape(-1, 3)
    items = []
    for i, n in enumerate(names):
        d: dict[str, Any] = {"name": str(n), "planning": P[i].tolist()}
        if T is not None:
            d["treatment"] = T[i].tolist()
        if radii is not None:
            d["radius"] = float(radii[i])
        items.append(d)
    Path(path).write_text(json.dumps({"units": "cm", "frame": "world (LPS, the images')",
                                      "landmarks": items}, indent=1))


def read_landmarks(path: Path | str) -> tuple[list[str], np.ndarray, np.ndarray | None]:
    """Names, planning-day and (if every landmark has one) treatment-day positions (cm) of a
    landmark file (JSON as :func:`write_landmarks` writes, or CSV ``name,xp,yp,zp[,xt,yt,zt]``
    in cm with a header line). Raises :class:`ImageError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"landmarks {str(path)!r}: no such file")
    try:
        if path.suffix.lower() == ".csv":
            rows = [r.split(",") for r in path.read_text().splitlines()[1:] if r.strip()]
            names = [r[0].strip() for r in rows]
            vals = np.array([[float(v) for v in r[1:]] for r in rows], float)
            if vals.ndim != 2 or vals.shape[1] not in (3, 6):
                raise ValueError("expected columns name,xp,yp,zp[,xt,yt,zt]")
            P, T = vals[:, :3], (vals[:, 3:] if vals.shape[1] == 6 else None)
        else:
            data = json.loads(path.read_text())
            if data.get("units", "cm") != "cm":
                raise ValueError(f"units {data.get('units')!r}, expected 'cm'")
            items = data["landmarks"]
            names = [str(d["name"]) for d in items]
            P = np.array([d["planning"] for d in items], float).reshape(-1, 3)
            T = (np.array([d["treatment"] for d in items], float).reshape(-1, 3)
                 if items and all("treatment" in d for d in items) else None)
    except (ValueError, KeyError, TypeError, json.JSONDecodeError) as err:
        raise ImageError(f"landmarks {str(path)!r}: {err}") from None
    if not names or not np.all(np.isfinite(P)) or (T is not None and not np.all(np.isfinite(T))):
        raise ImageError(f"landmarks {str(path)!r}: expected at least one landmark with finite "
                         "coordinates")
    return names, P, T


# --- the phantom case -------------------------------------------------------------------------

@dataclass
class PhantomCase:
    """A case directory written by :func:`make_phantom_case` (paths by role, the truth)."""

    directory: Path
    files: dict[str, Path]
    truth: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)

    @classmethod
    def open(cls, directory: Path | str) -> PhantomCase:
        d = Path(directory)
        files = {k: d / v for k, v in CASE_FILES.items()}
        missing = [str(p) for p in files.values() if not p.is_file()]
        if missing:
            raise FemregError(f"phantom case {str(d)!r}: missing {missing} (make it with "
                              "`femreg phantom`)")
        return cls(directory=d, files=files, truth=json.loads(files["truth"].read_text()))


def _check_new_dir(comm: MPI.Comm, out: Path, names: Sequence[str], overwrite: bool) -> None:
    def check() -> None:
        if out.exists() and not out.is_dir():
            raise FemregError(f"output {str(out)!r} exists and is not a directory")
        found = [n for n in names if (out / n).exists()]
        if found and not overwrite:
            raise FemregError(f"output directory {str(out)!r} holds an earlier run ({', '.join(found[:4])}"
                              f"{', …' if len(found) > 4 else ''}): pass --overwrite to replace "
                              "it, or choose another -o")

    with collective(comm, f"output directory {str(out)!r}"):
        if comm.rank == 0:
            check()


def make_phantom_case(out: Path | str, *, patient: str = "patient1",
                      comm: MPI.Comm = MPI.COMM_WORLD,
                      mesh_params: Mapping[str, Any] | None = None,
                      spacing: Sequence[float] = (0.1, 0.1, 0.3), margin: float = 1.0,
                      noise_sd: float = 20.0, seed: int = 0, overwrite: bool = False,
                      progress: bool = True) -> PhantomCase:
    """The phantom's two days as a user's files would be: label images and CT-like images of
    the planning and treatment days (NIfTI, mm on disk), the landmarks (calcification centres
    in both days) and ``truth.json`` (true E ratio, load, mesh). Collective.

    The planning-day images are rasterized from the phantom's surfaces; the treatment-day
    labels from the deformed surfaces; the treatment-day CT is the noise-free planning CT
    pulled back through the true displacement (extended smoothly into the holes and outside
    the body, inverted with SimpleITK), so the truth is exact; each day then gets its own
    scanner noise (``noise_sd``, independent draws). ``*_nocalc`` images are the same
    without the calcifications.
    """
    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415
    from femreg_fenicsx import phantom  # noqa: PLC0415

    out = Path(out)
    if patient not in phantom.PATIENTS:
        raise FemregError(f"patient {patient!r}: expected one of {sorted(phantom.PATIENTS)}")
    sp = np.asarray(spacing, float)
    if sp.shape != (3,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise FemregError(f"spacing {tuple(spacing)!r}: expected three positive lengths (cm)")
    _check_new_dir(comm, out, list(CASE_FILES.values()), overwrite)
    timer = Timer(comm, progress)
    with timer.stage("meshing", "phantom mesh (gmsh)"):
        scene = meshmod.pelvis_phantom_scene(**dict(mesh_params or {}))
        md = meshmod.for_scene(scene, comm)
    with timer.stage("estimation", f"treatment day of {patient} (forward solve, hidden load)"):
        td = phantom.treatment_day(scene, md, patient)
    with timer.stage("images", "label and CT images of both days"):
        images = _phantom_images(comm, md, td, sp, margin, noise_sd, seed)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    with collective(comm, f"writing the phantom case to {str(out)!r}"):
        if comm.rank == 0:
            from femreg_fenicsx.imaging import io  # noqa: PLC0415

            for role, img in images["images"].items():
                io.write_image(img, out / CASE_FILES[role])
            lm = images["landmarks"]
            write_landmarks(out / CASE_FILES["landmarks"], lm["names"], lm["planning"],
                            lm["treatment"], lm["radii"])
            E_ref = td.E[scene.reference.name]
            truth = {"patient": patient,
                     "load": _jsonable(dataclasses.asdict(phantom.PATIENTS[patient])),
                     "E": td.E, "E_ratio": {k: v / E_ref for k, v in td.E.items()},
                     "labels": dict(phantom.PHANTOM_LABELS),
                     "mesh": {"dofs": td.dofs, "params": dict(mesh_params or {})},
                     "spacing": sp.tolist(), "noise_sd": noise_sd, "seed": seed,
                     "max_displacement": images["max_displacement"],
                     "inversion_residual": images["inversion_residual"],
                     "timings": timer.seconds}
            (out / CASE_FILES["truth"]).write_text(json.dumps(truth, indent=1))
    return on_rank0(comm, f"reading {str(out)!r}", PhantomCase.open, out)


def _phantom_images(comm: MPI.Comm, md: Any, td: Any, spacing: np.ndarray, margin: float,
                    noise_sd: float, seed: int) -> dict[str, Any]:
    """Both days' label and CT images of the phantom (rank 0 gets them; others an empty
    dict). Collective."""
    from femreg_fenicsx import phantom  # noqa: PLC0415

    # surfaces of both days and the true displacement on the grid (collective), then the
    # images on rank 0
    planning = phantom.phantom_surfaces(md)
    treatment = phantom.phantom_surfaces(md, td.u)
    x = md.mesh.geometry.x
    lo = comm.allreduce(x.min(axis=0, initial=np.inf), op=MPI.MIN) - margin
    hi = comm.allreduce(x.max(axis=0, initial=-np.inf), op=MPI.MAX) + margin
    size = np.ceil((hi - lo) / spacing).astype(int) + 1
    grid_u = phantom.displacement_on_grid(td.u, lo, spacing, size)
    lms = phantom.landmarks(td)
    names = list(lms)
    lm_planning = np.array([lms[n][0] for n in names], float)
    lm_treatment = np.array([lms[n][1] for n in names], float)
    lm_radii = [float(lms[n][2]) for n in names]

    def on0() -> dict[str, Any]:
        from femreg_fenicsx.imaging import ct, io, rasterize, warp  # noqa: PLC0415

        ref = io.grid(lo, spacing, size)
        order = [(n, phantom.PHANTOM_LABELS[n]) for n in phantom.PAINT_ORDER]
        lab_p = rasterize.label_image(planning, ref, order)
        lab_t = rasterize.label_image(treatment, ref, order)
        known = np.all(np.isfinite(grid_u), axis=-1)
        bone = io.array_xyz(lab_p) == phantom.PHANTOM_LABELS["bone"]
        u_full = warp.extend_field(np.nan_to_num(grid_u), known, spacing, fixed_mask=bone)
        u_img = warp.field_image(u_full, ref)
        v_img, residual = warp.invert_field(u_img)
        calc = list(zip(lm_planning, lm_radii, strict=True))
        labels = dict(phantom.PHANTOM_LABELS)
        # the anatomy moves, the scanner noise does not: noise-free planning images pulled
        # back, then each day's own noise (noise pulled back with the anatomy would be a
        # texture that image registration could track, which CT noise is not)
        rng = np.random.default_rng(seed)
        days: dict[str, Any] = {}
        for sfx, c in (("", calc), ("_nocalc", [])):
            clean = ct.ct_image(lab_p, labels, noise_sd=0.0, calcifications=c)
            moved = warp.pull_back(clean, u_img, inverse=v_img, default=-1000.0)
            for day, img in (("planning", clean), ("treatment", moved)):
                a = io.array_xyz(img)
                noise = rng.normal(scale=noise_sd, size=a.shape) if noise_sd > 0 else 0.0
                days[f"{day}_ct{sfx}"] = io.image_like(img, (a + noise).astype(np.float32))
        ct_p, ct_t = days["planning_ct"], days["treatment_ct"]
        ct_p0, ct_t0 = days["planning_ct_nocalc"], days["treatment_ct_nocalc"]
        return {"images": {"planning_ct": ct_p, "treatment_ct": ct_t,
                           "planning_ct_nocalc": ct_p0, "treatment_ct_nocalc": ct_t0,
                           "planning_labels": lab_p, "treatment_labels": lab_t},
                "landmarks": {"names": names, "planning": lm_planning,
                              "treatment": lm_treatment, "radii": lm_radii},
                "max_displacement": float(np.linalg.norm(u_full, axis=-1).max()),
                "inversion_residual": float(np.max(residual))}

    result: dict[str, Any] = {}
    with collective(comm, "the phantom's images"):
        if comm.rank == 0:
            result = on0()
    return result


# --- images out of an estimate ---------------------------------------------------------------

def forward_field_image(fp: Any, u: Any, reference: Any, *, fixed_mask: np.ndarray | None = None
                        ) -> Any:
    """The FEM displacement ``u`` (PETSc vector of ``fp``) as a displacement-field image on
    ``reference``'s grid (rank 0; None elsewhere): evaluated at the voxel centres inside the
    mesh, extended smoothly into holes and outside (zero on ``fixed_mask``). Collective."""
    from femreg_fenicsx import phantom  # noqa: PLC0415

    geo = None
    if fp.comm.rank == 0:
        geo = (np.asarray(reference.GetOrigin(), float), np.asarray(reference.GetSpacing(), float),
               np.asarray(reference.GetSize(), int),
               np.asarray(reference.GetDirection(), float).reshape(3, 3))
    origin, spacing, size, direction = fp.comm.bcast(geo, root=0)
    values = phantom.displacement_on_grid(fp.to_function(u), origin, spacing, size,
                                          direction=direction)

    def on0() -> Any:
        from femreg_fenicsx.imaging import warp  # noqa: PLC0415

        known = np.all(np.isfinite(values), axis=-1)
        if not known.any():
            raise ImageError("the mesh does not overlap the image grid: are both in cm, in the "
                             "same frame?")
        full = warp.extend_field(np.nan_to_num(values), known, spacing, fixed_mask=fixed_mask)
        return warp.field_image(full, reference)

    result = None
    with collective(fp.comm, "the displacement on the image grid"):
        if fp.comm.rank == 0:
            result = on0()
    return result


def image_products(out: Path, rf: Any, x: np.ndarray, *, moving_image: Any = None,
                   fixed_image: Any = None, moving_labels: Any = None, fixed_labels: Any = None,
                   labels: Mapping[str, int] | None = None, organ: str | None = "prostate",
                   landmarks: tuple[list[str], np.ndarray, np.ndarray | None] | None = None,
                   fixed_label: str | None = "bone", timer: Timer | None = None
                   ) -> dict[str, Any]:
    """What an estimate writes besides result.json when images are given. Collective.

    * ``displacement_field.nii.gz``: the forward displacement on the moving image's grid
      (mm on disk), extended smoothly outside the mesh;
    * ``warped.nii.gz``: the moving (planning) image in the fixed (treatment) frame;
    * ``fig8.png``: the paper's Fig. 8 overlay (needs both days' labels);
    * landmark positions mapped by the estimate and, with treatment-day positions, errors.

    Returns a summary (paths, landmark errors) for result.json / the report.
    """
    from femreg_fenicsx import phantom  # noqa: PLC0415

    comm = rf.fp.comm
    timer = timer or Timer(comm, progress=False)
    summary: dict[str, Any] = {}
    u = rf.displacement(x)
    try:
        if landmarks is not None:
            names, P, T = landmarks
            mapped = P + phantom.displacement_at(rf.fp, u, P)
            summary["landmarks"] = {"names": names, "mapped": mapped.tolist()}
            if T is not None:
                summary["landmarks"]["errors"] = np.linalg.norm(mapped - T, axis=1).tolist()
        ref = moving_image if moving_image is not None else moving_labels
        if not comm.bcast(ref is not None, root=0):  # the images live on rank 0 only
            return summary
        with timer.stage("images", "displacement on the image grid, warped image"):
            fixed_mask = None
            if comm.rank == 0 and moving_labels is not None and labels and fixed_label in labels:
                from femreg_fenicsx.imaging import io  # noqa: PLC0415

                fixed_mask = io.array_xyz(moving_labels) == labels[fixed_label]
            u_img = forward_field_image(rf.fp, u, ref, fixed_mask=fixed_mask)

            def on0() -> dict[str, Any]:
                from femreg_fenicsx.imaging import io, overlay, warp  # noqa: PLC0415

                res: dict[str, Any] = {}
                io.write_image(u_img, out / "displacement_field.nii.gz")
                res["displacement_field"] = str(out / "displacement_field.nii.gz")
                v_img, resid = warp.invert_field(u_img)
                res["inversion_residual"] = float(resid)
                warped = None
                if moving_image is not None:
                    warped = warp.pull_back(moving_image, u_img, inverse=v_img, default=-1000.0)
                    io.write_image(warped, out / "warped.nii.gz")
                    res["warped"] = str(out / "warped.nii.gz")
                if (moving_labels is not None and fixed_labels is not None and labels
                        and organ in labels and moving_image is not None):
                    before = moving_image
                    if fixed_image is not None:
                        io.check_same_grid(moving_image, fixed_image, ("moving image", "fixed image"))
                    warped_labels = warp.pull_back(moving_labels, u_img, inverse=v_img,
                                                   interpolator="nearest", default=0)
                    io.write_image(warped_labels, out / "warped_labels.nii.gz")
                    overlay.fig8_overlay(out / "fig8.png", before=before, after=warped,
                                         fixed_labels=fixed_labels, moving_labels=moving_labels,
                                         warped_labels=warped_labels, organ=labels[organ])
                    res["fig8"] = str(out / "fig8.png")
                    # Dice of the organ before / after, a check of the warped labels
                    f = io.array_xyz(fixed_labels) == labels[organ]
                    for key, img in (("before", moving_labels), ("after", warped_labels)):
                        m = io.array_xyz(img) == labels[organ]
                        res.setdefault("dice", {})[key] = float(2 * (f & m).sum()
                                                                / max(f.sum() + m.sum(), 1))
                return res

            summary.update(on_rank0(comm, "writing the image products", on0))
    finally:
        u.destroy()
    return summary


# --- labels in → registration out ----------------------------------------------------------

def with_quantization_noise(options: Any, label_image: Any, targets: Mapping[str, Any],
                            comm: MPI.Comm = MPI.COMM_WORLD) -> Any:
    """``options`` (EstimateOptions) with, when it gives no noise level, the voxel
    quantization of both days' segmentations as the noise level of the reported standard
    deviations (:func:`femreg_fenicsx.imaging.segment.quantization_noise` of the label
    image the ``targets`` came from). Collective."""
    from femreg_fenicsx.imaging import segment  # noqa: PLC0415

    if options.noise is not None:
        return options
    sigma = on_rank0(comm, "the targets' quantization noise", segment.quantization_noise,
                     label_image, targets)
    return dataclasses.replace(options, noise=sigma, noise_label="voxel quantization")


def register_labels(out: Path, *, planning_labels: Path | str, treatment_labels: Path | str,
                    labels: Mapping[str, int] | None = None, comm: MPI.Comm = MPI.COMM_WORLD,
                    options: Any = None, organ_size: float = 0.25, far_size: float = 1.5,
                    nu: float = 0.4, E: Mapping[str, float] | None = None,
                    timer: Timer | None = None,
                    on_iteration: Callable[[dict[str, Any]], None] | None = None
                    ) -> tuple[Any, Any, Any]:
    """Labels in → scene (mesh), targets, estimate. Returns (scene, rf, result). Collective.

    The scene and mesh go to ``out/scene/``; the estimation's history, checkpoint and
    result.json to ``out/``. ``E``: initial guesses (and the reference's value) by label name
    (default: the reference's 10 for every subdomain).
    """
    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415
    from femreg_fenicsx.imaging import segment  # noqa: PLC0415
    from femreg_fenicsx.nonlinear import forward_problem  # noqa: PLC0415
    from femreg_fenicsx.optimizer import EstimateOptions, estimate  # noqa: PLC0415
    from femreg_fenicsx.reduced import ReducedFunctional  # noqa: PLC0415
    from femreg_fenicsx.scene import Scene  # noqa: PLC0415

    timer = timer or Timer(comm)
    labels = dict(labels or segment.DEFAULT_LABELS)
    # targets from labels carry a voxel-sized segmentation error: stop once the steps are
    # far below the uncertainty the residuals leave (EstimateOptions.noise_fraction)
    options = options or EstimateOptions(noise_fraction=0.1)

    def seg_check() -> dict[str, list[str]]:
        from femreg_fenicsx.imaging import io  # noqa: PLC0415

        p, _ = segment.read_labels(planning_labels, "planning labels")
        t, _ = segment.read_labels(treatment_labels, "treatment labels")
        segment.check_segmentations(p, t, labels, moving_name=str(planning_labels),
                                    fixed_name=str(treatment_labels))
        # hollow organs' contents, from the planning day (the treatment day's thinner walls
        # may be broken at the voxel size)
        return segment.enclosed_labels(io.array_xyz(p), labels)

    enclosed = on_rank0(comm, "checking the segmentations", seg_check)
    with timer.stage("meshing", "planning labels → conforming tetrahedral scene"):
        def mk() -> str:
            _, _ = segment.scene_from_labels(planning_labels, labels, out_dir=out / "scene",
                                             name="scene", organ_size=organ_size,
                                             far_size=far_size, nu=nu, E=E, overwrite=True)
            return str(out / "scene" / "scene.toml")

        toml = on_rank0(comm, "meshing the planning labels", mk)
        scene = Scene.from_toml(toml)
        md = meshmod.for_scene(scene, comm)
    with timer.stage("targets", "treatment labels → target surfaces"):
        names = [b.name for b in scene.moving_boundaries]
        targets = on_rank0(comm, "the treatment-day targets", segment.targets_from_labels,
                           treatment_labels, labels, names, enclosed=enclosed)
        options = with_quantization_noise(options, treatment_labels, targets, comm)
    with timer.stage("estimation", "estimating E and the forces"):
        fp = forward_problem(scene, md, reuse="krylov")
        rf = ReducedFunctional(fp, targets)
        _say(comm, f"  {fp.dofs} dofs, {rf.n_E} moduli, {rf.n_F} force components")
        res = estimate(rf, options, outdir=out, overwrite=True, on_iteration=on_iteration)
    return scene, rf, res


def _competitors(planning: Any, treatment: Any, P: np.ndarray, roi: Any,
                 quick: bool) -> dict[str, dict[str, Any]]:
    """The image registrations on one pair (rank 0): mapped landmarks, seconds, settings.

    Demons as the paper ran it (Thirion's forces, the field smoothed with σ = 1.5 voxels,
    3 levels), SimpleITK's fast symmetric forces variant (the strongest Demons measured on the
    phantom: 0.020 cm mean landmark error against Thirion's 0.060), and a B-spline
    registration (Mattes MI, L-BFGS-B, 1.5 cm control points, 20000 samples and 50 iterations
    per level: 0.15 cm against 0.27 with 5000 and 30, at 4x the time)."""
    from femreg_fenicsx.compare.bspline import bspline_registration  # noqa: PLC0415
    from femreg_fenicsx.compare.demons import demons_registration  # noqa: PLC0415

    short_d = {"levels": (4, 2), "iterations": (40, 20)} if quick else {}
    runs = (("Demons", demons_registration, {"variant": "thirion", **short_d}),
            ("Demons (fast symmetric)", demons_registration,
             {"variant": "fast_symmetric", **short_d}),
            ("B-spline", bspline_registration,
             {"iterations": 15, "shrink_factors": (4, 2), "smoothing_sigmas": (2.0, 1.0)}
             if quick else {"max_samples": 20000, "iterations": 50}))
    out = {}
    for name, fn, kw in runs:
        reg = fn(planning, treatment, roi=roi, **kw)
        out[name] = {"mapped": reg.map_points(P), "seconds": reg.seconds,
                     "parameters": reg.parameters}
    return out


def run_phantom_case(case_dir: Path | str, out: Path | str, *, comm: MPI.Comm = MPI.COMM_WORLD,
                     options: Any = None, organ_size: float = 0.25, far_size: float = 1.5,
                     competitors: bool = True, quick: bool = False, overwrite: bool = False,
                     initial_E: float = 100.0, timer: Timer | None = None) -> dict[str, Any]:
    """Labels in → report out on a phantom case (:func:`make_phantom_case`). Collective.

    Writes into ``out``: the scene and mesh, result.json of the estimate, the image products
    (:func:`image_products`), and ``report.md`` / ``report.json``: E ratio against the truth,
    per-organ surface errors, the landmark table (identity, ours, Demons, B-spline; with and
    without calcifications in the images) and the time split. ``initial_E``: the prostate's
    initial E (the paper's 100, against the tissue's 10).
    """
    from femreg_fenicsx.compare import landmarks as lmk  # noqa: PLC0415
    from femreg_fenicsx.report import write_estimation  # noqa: PLC0415

    case = PhantomCase.open(case_dir)
    out = Path(out)
    _check_new_dir(comm, out, ["report.md", "report.json", "result.json", "state.npz",
                               "history.jsonl"], overwrite)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    timer = timer or Timer(comm)
    labels = {k: int(v) for k, v in case.truth["labels"].items()}
    scene, rf, res = register_labels(out, planning_labels=case.files["planning_labels"],
                                     treatment_labels=case.files["treatment_labels"],
                                     labels=labels, comm=comm, options=options,
                                     organ_size=organ_size, far_size=far_size, timer=timer,
                                     E={"tissue": 10.0, "prostate": initial_E})
    write_estimation(out, res, rf, extra={"case": str(case.directory)})

    def read_all() -> dict[str, Any]:
        from femreg_fenicsx.imaging import io  # noqa: PLC0415

        return {k: io.read_image(p) for k, p in case.files.items() if p.name.endswith(".nii.gz")}

    imgs: dict[str, Any] = {}  # rank 0 only: images are not broadcast
    with collective(comm, "reading the case images"):
        if comm.rank == 0:
            imgs = read_all()
    names, P, T = read_landmarks(case.files["landmarks"])
    products = image_products(out, rf, res.x, moving_image=imgs.get("planning_ct"),
                              fixed_image=imgs.get("treatment_ct"),
                              moving_labels=imgs.get("planning_labels"),
                              fixed_labels=imgs.get("treatment_labels"), labels=labels,
                              landmarks=(names, P, T), timer=timer)
    ours = np.asarray(products["landmarks"]["mapped"])
    tables: dict[str, Any] = {}
    if competitors:
        with timer.stage("competitors", "Demons and B-spline on the same image pairs"):
            def comp() -> dict[str, Any]:
                from femreg_fenicsx.compare import box_around  # noqa: PLC0415
                from femreg_fenicsx.imaging.overlay import label_centroid  # noqa: PLC0415

                c = label_centroid(imgs["planning_labels"], labels["prostate"])
                roi = box_around(np.vstack([P, c[None]]), 4.0)
                return {kind: _competitors(imgs[f"planning_ct{sfx}"], imgs[f"treatment_ct{sfx}"],
                                           P, roi, quick)
                        for kind, sfx in (("with calcifications", ""),
                                          ("calcifications removed", "_nocalc"))}

            comp_res = on_rank0(comm, "the competing registrations", comp)
        for kind, methods in comp_res.items():
            pred = {"identity": P, "ours (FEM)": ours,
                    **{m: np.asarray(v["mapped"]) for m, v in methods.items()}}
            secs = {"identity": 0.0, "ours (FEM)": timer.seconds.get("estimation"),
                    **{m: v["seconds"] for m, v in methods.items()}}
            rows = lmk.landmark_errors(pred, T, names)
            tables[kind] = {"rows": rows, "seconds": secs,
                            "markdown": lmk.landmark_table_markdown(rows, secs, layout="method_rows")}
    else:
        rows = lmk.landmark_errors({"identity": P, "ours (FEM)": ours}, T, names)
        tables["labels only"] = {"rows": rows, "seconds": {},
                                 "markdown": lmk.landmark_table_markdown(rows, layout="method_rows")}
    surfaces = {"before": rf.surface_errors(None), "after": rf.surface_errors(res.x)}
    true_ratio = float(case.truth["E_ratio"]["prostate"])
    got = float(res.E_ratio["prostate"])
    report = {"case": str(case.directory), "patient": case.truth["patient"],
              "E_ratio": {"true": true_ratio, "estimated": got,
                          "relative_error": got / true_ratio - 1.0,
                          "std": (res.E_ratio_std or {}).get("prostate"),
                          "noise_level": res.noise_level, "noise_source": res.noise_source},
              "trusted": res.trusted, "warnings": res.warnings, "reason": res.reason,
              "iterations": res.iterations, "dofs": rf.fp.dofs, "surfaces": surfaces,
              "voxel": case.truth["spacing"], "landmarks": tables, "products": products,
              "timings": dict(timer.seconds), "total_seconds": sum(timer.seconds.values())}
    text = report_markdown(report)
    with collective(comm, f"writing {str(out / 'report.md')!r}"):
        if comm.rank == 0:
            (out / "report.json").write_text(json.dumps(_jsonable(report), indent=1))
            (out / "report.md").write_text(text)
    _say(comm, text)
    rf.fp.destroy()
    return report


def report_markdown(r: Mapping[str, Any]) -> str:
    """The phantom case's report as markdown."""
    e = r["E_ratio"]
    lines = [f"# Pelvis phantom, {r['patient']}: labels in → registration out", "",
             f"Prostate E ratio: **{e['estimated']:.4g}**"
             + (f" ± {e['std']:.2g} (1σ, linearized, noise {e['noise_level']:.3g} cm "
                f"{e['noise_source']})" if e.get("std") is not None else "")
             + f" (true {e['true']:.4g}, "
             f"{100 * e['relative_error']:+.2f} %); {r['iterations']} iterations, "
             f"{r['dofs']} dofs; {r['reason']}"
             + ("" if r["trusted"] else " — **not trusted**: " + "; ".join(r["warnings"])), "",
             "## Surface distance to the treatment-day segmentation (cm)", "",
             "| organ | RMS before | max before | RMS after | max after |",
             "|---|---|---|---|---|"]
    for n, b in r["surfaces"]["before"].items():
        a = r["surfaces"]["after"][n]
        lines.append(f"| {n} | {b['rms']:.4f} | {b['max']:.4f} | {a['rms']:.4f} | "
                     f"{a['max']:.4f} |")
    lines += ["", f"Voxel: {' × '.join(f'{v:g}' for v in r['voxel'])} cm.", ""]
    for kind, t in r["landmarks"].items():
        lines += [f"## Landmark errors (cm), {kind}", "", t["markdown"], ""]
    if "dice" in r["products"]:
        d = r["products"]["dice"]
        lines += [f"Prostate Dice (warped planning labels vs treatment labels): before "
                  f"{d['before']:.3f}, after {d['after']:.3f}.", ""]
    lines += ["## Time split (s)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in r["timings"].items()]
    lines += [f"| **total** | **{r['total_seconds']:.1f}** |", ""]
    return "\n".join(lines)
