"""The ``femreg`` command line.

Commands:
  femreg --version                    package, DOLFINx, PETSc and MPI versions
  femreg mesh SCENE.toml -o FILE.msh  write the mesh of a builder scene to a .msh file
  femreg forward SCENE.toml -o DIR    forward solve (pressure or prescribed inward motion)
  femreg demo -o DIR                  two-sphere forward solves against the analytic solution
  femreg estimate SCENE.toml -o DIR   estimate E and forces (targets from files or synthetic)
  femreg table1 -o DIR                the paper's Table 1 (two spheres), ours beside theirs
  femreg scene-from-labels LABELS.nii.gz -o SCENE.toml
                                      a conforming scene (mesh + TOML) from a label image
  femreg scene-from-surfaces NAME=FILE... -o SCENE.toml
                                      the same from one closed surface per organ
  femreg phantom -o DIR               the pelvis phantom's two days as label/CT images
  femreg phantom-case -o DIR          the paper's clinical case on the phantom: labels in,
                                      registration, Demons and B-spline, report out
"""

from __future__ import annotations

from mpi4py import MPI

import argparse
import contextlib
import dataclasses
import logging
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from femreg_fenicsx import __version__, compat
from femreg_fenicsx.collective import collective
from femreg_fenicsx.exceptions import FemregError

log = logging.getLogger("femreg")


class _RankZero(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return MPI.COMM_WORLD.rank == 0


class _Stdout(logging.StreamHandler):
    """A handler on whatever sys.stdout is when a record is emitted (pytest's capture,
    Jupyter and callers of main() replace it; a stream bound at setup may be closed)."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stdout

    @stream.setter
    def stream(self, value) -> None:
        pass


def _setup_logging(verbose: bool) -> None:
    handler = _Stdout()
    handler.addFilter(_RankZero())
    handler.setFormatter(logging.Formatter("%(message)s"))
    pkg = logging.getLogger("femreg_fenicsx")
    for lg in (log, pkg):
        lg.handlers[:] = [handler]
        lg.setLevel(logging.DEBUG if verbose else logging.INFO)
        lg.propagate = False


def _say(msg: str) -> None:
    if MPI.COMM_WORLD.rank == 0:
        print(msg, flush=True)


def version_text() -> str:
    v = compat.versions()
    return (f"femreg_fenicsx {__version__}\nDOLFINx {v['dolfinx']}\nPETSc {v['petsc']}\n"
            f"MPI {v['mpi']} (mpi4py {v['mpi4py']})\nPython {v['python']}, numpy {v['numpy']}")


#: files that mark an output directory as holding a run's results
RUN_FILES = ("result.json", "history.jsonl", "state.npz", "table1.json", "demo.json")
LOCK_NAME = ".femreg.lock"


def _previous_run(out: Path) -> list[str]:
    """The result files of an earlier run in ``out`` (and in table1's case folders)."""
    if not out.is_dir():
        return []
    found = [n for n in RUN_FILES if (out / n).exists()]
    found += sorted(str(p.relative_to(out)) for p in out.glob("case_E*/history.jsonl"))
    return found


def _check_outdir(path: str | None, *, resume: bool = False, overwrite: bool = False) -> Path:
    """Refuse an output directory that cannot be used, or that holds an earlier run's
    results unless ``overwrite`` (or ``resume``) says so. Writes nothing. Collective."""
    if path is None:
        raise FemregError("an output directory is required (-o DIR)")
    out = Path(path)

    def check() -> None:
        if out.exists() and not out.is_dir():
            raise FemregError(f"output {str(out)!r} exists and is not a directory")
        parent = next((p for p in [out, *out.parents] if p.exists()), Path("."))
        if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
            raise FemregError(f"output {str(out)!r}: {str(parent)!r} is not a writable directory")
        found = _previous_run(out)
        if found and not (resume or overwrite):
            shown = ", ".join(found[:4]) + (", …" if len(found) > 4 else "")
            raise FemregError(f"output directory {str(out)!r} holds an earlier run ({shown}): "
                              "pass --overwrite to replace it"
                              + (", --resume to continue it" if "state.npz" in found else "")
                              + ", or choose another -o")

    with collective(MPI.COMM_WORLD, f"output directory {str(out)!r}"):
        if MPI.COMM_WORLD.rank == 0:
            check()
    return out


@contextlib.contextmanager
def _run_lock(out: Path) -> Iterator[Path]:
    """Create ``out`` and hold ``out/.femreg.lock`` while a run writes there: a second run
    into the same directory is refused (a lock whose process is gone on this host is taken
    over). Collective."""
    comm = MPI.COMM_WORLD
    lock = out / LOCK_NAME
    me = f"{os.getpid()} {socket.gethostname()}"

    def take() -> None:
        out.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = lock.read_text().split() if lock.is_file() else []
                if len(owner) == 2 and owner[1] == socket.gethostname() and owner[0].isdigit() \
                        and not _pid_alive(int(owner[0])):
                    log.info("taking over the stale lock %s (process %s is gone)", lock, owner[0])
                    lock.unlink(missing_ok=True)
                    continue
                raise FemregError(f"output directory {str(out)!r} is in use by another femreg "
                                  f"run (process {' on '.join(owner) or '?'}; lock file "
                                  f"{str(lock)!r}): wait for it, or choose another -o") from None
            with os.fdopen(fd, "w") as f:
                f.write(me)
            return

    with collective(comm, f"output directory {str(out)!r}"):
        if comm.rank == 0:
            take()
    try:
        yield out
    finally:
        if comm.rank == 0:
            with contextlib.suppress(OSError):
                if lock.read_text() == me:
                    lock.unlink()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _radial(center: np.ndarray, magnitude: float):
    def fn(x: np.ndarray) -> np.ndarray:
        d = x - center[:, None]
        return -magnitude * d / np.linalg.norm(d, axis=0)

    return fn


def cmd_forward(args: argparse.Namespace) -> int:
    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415
    from femreg_fenicsx.nonlinear import forward_problem  # noqa: PLC0415
    from femreg_fenicsx.report import surface_summary, write_displacement, write_json  # noqa: PLC0415
    from femreg_fenicsx.scene import Scene  # noqa: PLC0415

    scene = Scene.from_toml(args.scene)  # validates before anything is written
    if args.pressure is not None and args.inward is not None:
        raise FemregError("give at most one of --pressure and --inward")
    if not scene.boundaries_with("force"):
        raise FemregError(f"scene {scene.name!r} has no 'force' boundary to load")
    out = _check_outdir(args.output, overwrite=args.overwrite)
    comm = MPI.COMM_WORLD
    t0 = time.perf_counter()
    md = meshmod.for_scene(scene, comm)
    t_mesh = time.perf_counter() - t0
    fp = forward_problem(scene, md, solver=args.solver, discretization=args.element)
    if args.inward is not None:
        center = np.array(args.center, dtype=float)
        fns = {b.name: _radial(center, args.inward) for b in scene.boundaries_with("force")}
        u, _ = fp.solve_prescribed(fns)
        load = {"inward_displacement": args.inward, "center": list(center)}
        treatment = (f"displacement prescribed on {sorted(fns)} (Dirichlet, nonsingular), "
                     f"{fp.solver}")
    else:
        p = 1.0 if args.pressure is None else args.pressure
        u = fp.solve_forces(fp.pressure_forces(p))
        load = {"pressure": p}
        treatment = fp.treatment
    summary = {
        "scene": scene.name, "load": load, "dofs": fp.dofs, "ranks": comm.size,
        "E": fp.E_dict(), "treatment": treatment,
        "surfaces": {n: surface_summary(fp, u, n) for n in fp.surfaces},
        "timings": {"mesh_s": t_mesh, **fp.stats.as_dict()},
        "versions": compat.versions(),
    }
    with _run_lock(out):
        write_displacement(out / "displacement.xdmf", fp.to_function(u))
        write_json(out / "result.json", summary, comm)  # last: its presence means done
    _say(f"{scene.name}: {fp.dofs} dofs on {comm.size} rank(s); {treatment}")
    for name, s in summary["surfaces"].items():
        _say(f"  {name}: mean |u| {s['mean_abs_u']:.6g}, mean radial u {s['mean_radial_u']:.6g}")
    _say(f"wrote {out / 'result.json'} and {out / 'displacement.xdmf'}")
    return 0


def cmd_mesh(args: argparse.Namespace) -> int:
    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415
    from femreg_fenicsx.scene import Scene  # noqa: PLC0415

    scene = Scene.from_toml(args.scene)
    if scene.mesh.builder is None:
        raise FemregError(f"scene {scene.name!r} already reads its mesh from a file")
    target = Path(args.output)
    with collective(MPI.COMM_WORLD, f"writing {str(target)!r}"):
        if MPI.COMM_WORLD.rank == 0:
            if target.exists() and not args.overwrite:
                raise FemregError(f"{str(target)!r} exists: pass --overwrite to replace it")
            if target.suffix != ".msh":
                raise FemregError(f"-o {str(target)!r}: expected a .msh file name")
            tmp = target.with_name(f".{target.stem}.{os.getpid()}.tmp.msh")
            try:
                meshmod.write_msh(scene.mesh.builder, tmp, **dict(scene.mesh.params))
                tmp.replace(target)
            finally:
                tmp.unlink(missing_ok=True)
    _say(f"wrote {args.output}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from femreg_fenicsx.report import forward_demo  # noqa: PLC0415

    if not args.mesh_size > 0:
        raise FemregError(f"--mesh-size = {args.mesh_size}, expected > 0")
    out = _check_outdir(args.output, overwrite=args.overwrite)
    with _run_lock(out):
        table = forward_demo(MPI.COMM_WORLD, mesh_size=args.mesh_size, out=out)
    _say(table)
    return 0


def _options(args: argparse.Namespace) -> Any:
    from femreg_fenicsx.optimizer import EstimateOptions  # noqa: PLC0415

    return EstimateOptions(mode=args.mode, stopping=args.stopping, variables=args.variables,
                           max_iterations=args.max_iterations, two_trial=args.two_trial,
                           block_iterations=args.block_iterations, hold=args.hold,
                           force_basis=args.force_basis, force_degree=args.force_degree,
                           force_modes=args.force_modes, noise=args.noise_level,
                           noise_fraction=_noise_fraction(args),
                           valley_steps=args.valley_steps, check_start=args.check_start,
                           basis_check=args.basis_check)


def _noise_fraction(args: argparse.Namespace) -> float:
    if args.noise_fraction is not None:
        return args.noise_fraction
    # on for noisy targets: table1 --noise, and targets from label images (voxel-sized
    # segmentation error: a step far below what the residuals leave changes nothing)
    noisy = (getattr(args, "noise", 0.0) > 0 or getattr(args, "target_labels", None)
             or args.command == "phantom-case")
    return 0.1 if noisy else 0.0


def _check_denoise(args: argparse.Namespace) -> None:
    if args.denoise_targets < 0:
        raise FemregError(f"--denoise-targets = {args.denoise_targets}, expected a radius >= 0")


def _smooth_levels(args: argparse.Namespace, other_mesh: bool = False) -> int:
    """--smooth-targets, by default 2 for denoised targets or targets from another mesh:
    faceted targets make the misfit rough (each vertex's closest facet switches), which
    biases E and lets runs on different rank counts end apart (README "Parallel runs")."""
    smooth = args.smooth_targets
    if smooth is None:
        smooth = 2 if (args.denoise_targets > 0 or other_mesh) else 0
    if smooth < 0:
        raise FemregError(f"--smooth-targets = {smooth}, expected a number of levels >= 0")
    return smooth


def _parameter_controls(items: list[str] | None) -> dict[str, list[str]]:
    """--estimate-parameter NAME:SUBDOMAIN (repeatable) → {NAME: [SUBDOMAIN, ...]}."""
    out: dict[str, list[str]] = {}
    for item in items or []:
        name, sep, sub = (t.strip() for t in item.partition(":"))
        if not sep or not name or not sub:
            raise FemregError(f"--estimate-parameter {item!r}: expected NAME:SUBDOMAIN, e.g. "
                              "nu:core")
        out.setdefault(name, []).append(sub)
    return out


def _pairs(items: list[str], what: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise FemregError(f"{what} {item!r}: expected NAME=VALUE")
        k, v = (t.strip() for t in item.split("=", 1))
        if not k or not v:
            raise FemregError(f"{what} {item!r}: expected NAME=VALUE with both given")
        if k in out:
            raise FemregError(f"{what} {k!r} given twice ({out[k]!r} and {v!r}); give each "
                              "name once")
        out[k] = v
    return out


def _finite(text: str) -> float:
    """argparse type: a finite float (no nan, no inf: they would run and write invalid JSON)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def cmd_estimate(args: argparse.Namespace) -> int:
    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415
    from femreg_fenicsx.experiments import synthetic_targets  # noqa: PLC0415
    from femreg_fenicsx.misfit import TargetSurface  # noqa: PLC0415
    from femreg_fenicsx.nonlinear import forward_problem  # noqa: PLC0415
    from femreg_fenicsx.optimizer import (  # noqa: PLC0415
        discretization_check,
        discretization_warnings,
        estimate,
    )
    from femreg_fenicsx.reduced import ReducedFunctional  # noqa: PLC0415
    from femreg_fenicsx.report import write_estimation  # noqa: PLC0415
    from femreg_fenicsx.scene import Scene  # noqa: PLC0415

    # validate everything before anything is written
    scene = Scene.from_toml(args.scene)
    opts = _options(args)
    _check_denoise(args)
    smooth = _smooth_levels(args)
    files = _pairs(args.target, "--target")
    true_E = {k: _finite_value(v, f"--true-E {k}") for k, v in _pairs(args.true_E, "--true-E").items()}
    given = [w for w, v in (("--target files", files), ("--synthetic-inward",
                                                        args.synthetic_inward is not None),
                            ("--target-labels", args.target_labels)) if v]
    if len(given) > 1:
        raise FemregError(f"give one kind of targets, not both {' and '.join(given)}")
    if not given:
        raise FemregError("no targets: give --target NAME=FILE for each moving surface, "
                          "--target-labels FILE (the other day's label image), or "
                          "--synthetic-inward D (with --true-E NAME=VALUE)")
    labels = _label_map(args, scene)
    images = _read_estimate_images(args, labels)
    organ = args.overlay_organ or next((sd.name for sd in scene.free_subdomains), None)
    if args.overlay_organ and args.overlay_organ not in labels:
        raise FemregError(f"--overlay-organ {args.overlay_organ!r}: not a label of the map "
                          f"{sorted(labels)}")
    if args.resume and args.overwrite:
        raise FemregError("give at most one of --resume and --overwrite")
    out = _check_outdir(args.output, resume=args.resume, overwrite=args.overwrite)
    comm = MPI.COMM_WORLD
    if args.resume:
        with collective(comm, "--resume"):
            state = out / "state.npz"
            if comm.rank == 0 and not state.is_file():
                raise FemregError(f"--resume: checkpoint {str(state)!r} is not a file"
                                  if state.exists() else f"--resume: no checkpoint {str(state)!r}")
    # read open or closed: ReducedFunctional refuses an open target of a closed moving surface
    targets = {name: TargetSurface.from_file(path, name, closed=False)
               .denoised(args.denoise_targets).smoothed(smooth) for name, path in files.items()}
    if args.target_labels:
        targets = _label_targets(args, scene, labels, smooth)
        if args.target_from != "distance-map":
            from femreg_fenicsx.clinical import with_quantization_noise  # noqa: PLC0415

            opts = with_quantization_noise(opts, args.target_labels, targets)
    md = meshmod.for_scene(scene, comm)
    if args.synthetic_inward is not None:
        scene.with_E(true_E)  # validates the names
        targets = synthetic_targets(scene, md, E_true=true_E, inward=args.synthetic_inward,
                                    denoise=args.denoise_targets, smooth=smooth,
                                    solver=args.solver)
    targets = {n: dataclasses.replace(t, rim=args.target_rim)
               if isinstance(t, TargetSurface) and t.rim != args.target_rim else t
               for n, t in targets.items()}
    fp = forward_problem(scene, md, reuse=_reuse(args), solver=args.solver,
                        discretization=args.element)
    # checks the targets against their surfaces, and the parameter controls
    rf = ReducedFunctional(fp, targets, parameters=_parameter_controls(args.estimate_parameter))
    extra = f", {rf.n_theta} further parameters ({', '.join(rf.theta_names)})" if rf.n_theta else ""
    _say(f"{scene.name}: {fp.dofs} dofs, {rf.n_E} moduli and {rf.n_F} force components{extra} "
         f"to estimate on {comm.size} rank(s); {fp.treatment}")
    with _run_lock(out):
        res = estimate(rf, opts, outdir=out, resume=args.resume, overwrite=args.overwrite)
        if args.discretization_check != "off":
            element = None if args.discretization_check == "auto" else args.discretization_check
            if element == fp.disc.kind:
                raise FemregError(f"--discretization-check {element}: that is the model's own "
                                  "element; give a higher one or 'auto'")
            _say("discretization check: re-estimating on a higher-order element ...")
            res.discretization_check = discretization_check(rf, res.x, element=element,
                                                            options=opts)
            res.warnings.extend(discretization_warnings(res.discretization_check))
        products = {}
        if images:
            from femreg_fenicsx.clinical import image_products  # noqa: PLC0415

            _say("images: the displacement on the image grid, the warped image, overlays ...")
            products = image_products(out, rf, res.x, labels=labels, organ=organ, **images)
        write_estimation(out, res, rf, extra={
            "options": dataclasses.asdict(opts), "images": products})
    _say(f"{res.reason} after {res.iterations} iterations: Φ = {res.phi:.4e}, RMS surface "
         f"distance {res.rms_error:.4e}")
    _say(_surface_table(rf, res))
    for name, e in res.E.items():
        std = (res.lnE_std or {}).get(name)
        _say(f"  E[{name}] = {e:.6g}  (E/E_ref = {res.E_ratio[name]:.6g})"
             + (f"  ± {100 * std:.2g} % (1σ, linearized, noise {res.noise_level:.3g} "
                f"{res.noise_source})" if std is not None else ""))
    for name, v in res.parameters.items():
        std = (res.parameter_std or {}).get(name)
        _say(f"  {name} = {v:.6g}" + (f"  ± {std:.2g} (1σ, linearized)" if std is not None
                                      else ""))
    bc = res.basis_check
    if bc:
        _say(f"  basis check: with {bc['richer']} ln E changes by "
             + ", ".join(f"{k} {v:+.3g}" + (f" ({bc['in_std'][k]:.2g} std)"
                                           if bc["in_std"].get(k) is not None else "")
                         for k, v in bc["ln_change"].items()))
    chk = res.discretization_check
    if chk and "relative_change" in chk:
        _say(f"  discretization check: on {chk['element']} ({chk['dofs']} dofs) E changes by "
             + ", ".join(f"{k} {100 * v:+.2g} %" for k, v in chk["relative_change"].items())
             + " (about the discretization error of the E above)")
    elif chk:
        _say(f"  discretization check skipped: {chk['skipped']}")
    _say(f"wrote {out / 'result.json'}, displacement.xdmf, convergence.png, history.jsonl"
         + "".join(f", {Path(products[k]).name}" for k in ("displacement_field", "warped",
                                                            "fig8") if k in products))
    lm = products.get("landmarks")
    if lm and "errors" in lm:
        _say("  landmark errors (cm): " + ", ".join(f"{n} {e:.3f}" for n, e in
                                                 zip(lm["names"], lm["errors"], strict=True)))
    if res.warnings:
        for w in res.warnings:
            _say(f"femreg: WARNING: {w}")
        _say("femreg: the estimate is not trustworthy (result.json: \"trusted\": false); "
             "exit status 3")
        return 3
    return 0


def _label_map(args: argparse.Namespace, scene: Any) -> dict[str, int]:
    """--labels NAME=VALUE (comma separated or repeated), else the scene's [labels]."""
    return _parse_labels(args.labels) or dict(scene.labels)


def _parse_labels(given: list[str] | None) -> dict[str, int]:
    items = [t for item in (given or []) for t in item.split(",") if t.strip()]
    out: dict[str, int] = {}
    for k, v in _pairs(items, "--labels").items():
        try:
            out[k] = int(v)
        except ValueError:
            raise FemregError(f"--labels {k}={v}: expected an integer label value") from None
        if out[k] <= 0:
            raise FemregError(f"--labels {k}={v}: expected a positive label value (0 is the "
                              "background)")
    if len(set(out.values())) != len(out):
        raise FemregError(f"--labels: a value is given to more than one name: {out}")
    return out


def _read_estimate_images(args: argparse.Namespace, labels: dict[str, int]) -> dict[str, Any]:
    """The image inputs of estimate, read and checked on rank 0 before anything is written
    (the other ranks get an empty dict: the images are only used on rank 0). Collective."""
    from femreg_fenicsx.clinical import read_landmarks  # noqa: PLC0415

    paths = {"moving_image": args.moving_image, "fixed_image": args.fixed_image,
             "moving_labels": args.moving_labels, "fixed_labels": args.target_labels}
    if not any(paths[k] for k in ("moving_image", "fixed_image", "moving_labels")) \
            and not args.landmarks:
        return {}
    if args.fixed_image and not args.moving_image:
        raise FemregError("--fixed-image needs --moving-image (the image to warp)")
    if (args.moving_labels or args.target_labels) and args.moving_image and not labels:
        raise FemregError("label images need a label map: --labels NAME=VALUE,... (or a scene "
                          "made by scene-from-labels, which records it)")
    out: dict[str, Any] = {}
    comm = MPI.COMM_WORLD
    with collective(comm, "reading the images"):
        if args.landmarks:
            out["landmarks"] = read_landmarks(args.landmarks)
        if comm.rank == 0 and any(paths.values()):
            from femreg_fenicsx.imaging import io  # noqa: PLC0415

            imgs = {k: io.read_image(p) for k, p in paths.items() if p}
            ref_key = "moving_image" if "moving_image" in imgs else "moving_labels"
            if ref_key in imgs:
                for k, img in imgs.items():
                    if k != ref_key:
                        io.check_same_grid(imgs[ref_key], img, (f"--{ref_key.replace('_', '-')}"
                                                                f" {paths[ref_key]}",
                                                                f"{k} {paths[k]}"))
            out.update(imgs)
    if comm.rank != 0:
        out = {k: v for k, v in out.items() if k == "landmarks"}
        out.update({k: None for k in paths})
    return out


def _label_targets(args: argparse.Namespace, scene: Any, labels: dict[str, int],
                   smooth: int) -> dict[str, Any]:
    """Targets of the moving surfaces from the other day's label image. Collective."""
    from femreg_fenicsx.collective import on_rank0  # noqa: PLC0415
    from femreg_fenicsx.imaging import segment  # noqa: PLC0415

    if not labels:
        raise FemregError("--target-labels needs a label map: --labels NAME=VALUE,... (or a "
                          "scene made by scene-from-labels, which records it)")
    names = [b.name for b in scene.moving_boundaries]

    def make() -> dict[str, Any]:
        enclosed = None
        if args.moving_labels:  # hollow organs' contents from the moving day (its walls)
            from femreg_fenicsx.imaging import io  # noqa: PLC0415

            moving = io.read_image(args.moving_labels)
            segment.check_segmentations(moving, args.target_labels, labels,
                                        moving_name=args.moving_labels,
                                        fixed_name=args.target_labels)
            enclosed = segment.enclosed_labels(io.array_xyz(moving), labels)
        if args.target_from == "distance-map":
            return {n: segment.distance_map_from_labels(args.target_labels, labels, n,
                                                        enclosed=enclosed) for n in names}
        return segment.targets_from_labels(args.target_labels, labels, names,
                                           enclosed=enclosed)

    targets = on_rank0(MPI.COMM_WORLD, f"targets from {args.target_labels!r}", make)
    if args.target_from == "distance-map":
        return targets
    return {n: t.denoised(args.denoise_targets).smoothed(smooth) for n, t in targets.items()}


def cmd_scene_from_labels(args: argparse.Namespace) -> int:
    from femreg_fenicsx.collective import on_rank0  # noqa: PLC0415
    from femreg_fenicsx.imaging import segment  # noqa: PLC0415

    target = Path(args.output)
    if target.suffix != ".toml":
        raise FemregError(f"-o {str(target)!r}: expected a scene file name ending in .toml")
    labels = _parse_labels(args.labels) or dict(segment.DEFAULT_LABELS)
    E = {k: _finite_value(v, f"--E {k}") for k, v in _pairs(args.E, "--E").items()}
    roles = {k: (None if getattr(args, k) is None else
                 [t.strip() for item in getattr(args, k) for t in item.split(",") if t.strip()])
             for k in ("estimate", "holes", "fixed", "force")}

    def make() -> str:
        scene, msh = segment.scene_from_labels(
            args.labels_image, labels, reference=args.reference, nu=args.nu, E=E,
            organ_size=args.organ_size, far_size=args.far_size, out_dir=target.parent,
            name=target.stem, overwrite=args.overwrite, **roles)
        scene = scene.replace(labels=labels)
        scene.to_toml(target)
        return f"{scene.name}: {len(scene.subdomains)} subdomains, boundaries " + ", ".join(
            f"{b.name} ({b.role}{', moving' if b.moving else ''})" for b in scene.boundaries) \
            + f"; wrote {target} and {msh}"

    if not args.labels:
        _say(f"labels: the phantom's {segment.DEFAULT_LABELS} (give --labels NAME=VALUE,... "
             "for your own)")
    _say(on_rank0(MPI.COMM_WORLD, f"meshing {args.labels_image!r}", make))
    return 0


def cmd_scene_from_surfaces(args: argparse.Namespace) -> int:
    from femreg_fenicsx.collective import on_rank0  # noqa: PLC0415
    from femreg_fenicsx.imaging import segment  # noqa: PLC0415

    target = Path(args.output)
    if target.suffix != ".toml":
        raise FemregError(f"-o {str(target)!r}: expected a scene file name ending in .toml")
    files = _pairs(args.surface, "surface")
    if not files:
        raise FemregError("give one closed surface per organ: NAME=FILE (STL/PLY/OBJ/VTK, cm), "
                          "the body's outer surface under the reference's name")
    E = {k: _finite_value(v, f"--E {k}") for k, v in _pairs(args.E, "--E").items()}
    roles = {k: [t.strip() for item in (getattr(args, k) or []) for t in item.split(",")
                 if t.strip()] for k in ("estimate", "holes", "fixed", "force")}

    def make() -> str:
        scene, msh = segment.scene_from_surfaces(
            files, reference=args.reference, nu=args.nu, E=E, organ_size=args.organ_size,
            far_size=args.far_size, out_dir=target.parent, name=target.stem,
            overwrite=args.overwrite, **roles)
        return f"{scene.name}: {len(scene.subdomains)} subdomains, boundaries " + ", ".join(
            f"{b.name} ({b.role}{', moving' if b.moving else ''})" for b in scene.boundaries) \
            + f"; wrote {target} and {msh}"

    _say(on_rank0(MPI.COMM_WORLD, "meshing the surfaces", make))
    return 0


def cmd_phantom(args: argparse.Namespace) -> int:
    from femreg_fenicsx.clinical import make_phantom_case  # noqa: PLC0415

    case = make_phantom_case(args.output, patient=args.patient,
                             mesh_params=_mesh_params(args), spacing=args.spacing,
                             noise_sd=args.noise_sd, seed=args.seed, overwrite=args.overwrite)
    _say(f"wrote the phantom case ({case.truth['patient']}, true prostate E ratio "
         f"{case.truth['E_ratio']['prostate']:g}) to {case.directory}: "
         + ", ".join(p.name for p in case.files.values()))
    return 0


def _mesh_params(args: argparse.Namespace) -> dict[str, float]:
    params = {}
    if args.phantom_organ_size is not None:
        params["organ_size"] = args.phantom_organ_size
    if args.phantom_far_size is not None:
        params["far_size"] = args.phantom_far_size
    return params


def cmd_phantom_case(args: argparse.Namespace) -> int:
    from femreg_fenicsx.clinical import PhantomCase, Timer, make_phantom_case, run_phantom_case  # noqa: PLC0415

    out = Path(args.output)
    comm = MPI.COMM_WORLD
    opts = _options(args)
    if args.case:
        case = PhantomCase.open(args.case)
    else:
        _say(f"making the phantom case ({args.patient}) in {out / 'case'} ...")
        case = make_phantom_case(out / "case", patient=args.patient,
                                 mesh_params=_mesh_params(args), spacing=args.spacing,
                                 noise_sd=args.noise_sd, seed=args.seed,
                                 overwrite=args.overwrite)
    timer = Timer(comm)
    report = run_phantom_case(case.directory, out / "registration", comm=comm, options=opts,
                              organ_size=args.organ_size, far_size=args.far_size,
                              competitors=not args.no_competitors, quick=args.quick,
                              overwrite=args.overwrite, timer=timer)
    _say(f"wrote {out / 'registration' / 'report.md'} (labels in → report out: "
         f"{report['total_seconds']:.0f} s)")
    return 0 if report["trusted"] else 3


def _surface_table(rf: Any, res: Any) -> str:
    """Per moving surface: RMS and max distance to its target before and after. Collective."""
    before, after = rf.surface_errors(None), rf.surface_errors(res.x)
    w = max(len(n) for n in before)
    lines = [f"  {'surface':<{w}}  vertices  RMS before  max before  RMS after   max after"]
    for n, b in before.items():
        a = after[n]
        lines.append(f"  {n:<{w}}  {b['vertices']:>8d}  {b['rms']:10.4g}  {b['max']:10.4g}  "
                     f"{a['rms']:10.4g}  {a['max']:10.4g}")
    return "\n".join(lines)


def _finite_value(text: str, what: str) -> float:
    try:
        return _finite(text)
    except argparse.ArgumentTypeError as err:
        raise FemregError(f"{what}: {err}") from None


def cmd_table1(args: argparse.Namespace) -> int:
    from femreg_fenicsx.experiments import PAPER_TABLE1, table1  # noqa: PLC0415

    opts = _options(args)
    _check_denoise(args)
    if args.noise < 0:
        raise FemregError(f"--noise = {args.noise}, expected a standard deviation >= 0")
    if args.mesh_size <= 0:
        raise FemregError(f"--mesh-size = {args.mesh_size}, expected > 0")
    true_E = PAPER_TABLE1["true_E"] + ([1000] if args.with_1000 else [])
    init_E = PAPER_TABLE1["initial_E"] + ([1500] if args.with_1000 else [])
    if args.cases:
        try:
            wanted = [float(v) for v in args.cases.split(",")]
        except ValueError:
            raise FemregError(f"--cases {args.cases!r}: expected comma-separated true E values "
                              f"from {true_E}") from None
        unknown = [w for w in wanted if w not in true_E]
        if unknown:
            raise FemregError(f"--cases: {unknown} are not Table 1 cases {true_E}")
        pairs = [(t, i) for t, i in zip(true_E, init_E) if t in wanted]
        true_E, init_E = [p[0] for p in pairs], [p[1] for p in pairs]
    smooth = _smooth_levels(args, other_mesh=bool(args.target_mesh_size))
    if args.target_mesh_size is not None and not args.target_mesh_size > 0:
        raise FemregError(f"--target-mesh-size = {args.target_mesh_size}, expected > 0")
    out = _check_outdir(args.output, overwrite=args.overwrite)
    comm = MPI.COMM_WORLD
    _say(f"Table 1: two spheres, mesh size {args.mesh_size}, {comm.size} rank(s), "
         f"mode {opts.mode}, stopping {opts.stopping}")
    with _run_lock(out):
        rows = table1(comm, mesh_size=args.mesh_size, true_E=true_E, initial_E=init_E,
                      options=opts, target_mesh_size=args.target_mesh_size, noise=args.noise,
                      reuse=_reuse(args), smooth=smooth, denoise=args.denoise_targets,
                      seed=args.seed, outdir=out, overwrite=args.overwrite,
                      targets=args.targets, discretization=args.element or "P1",
                      solver=args.solver)
        _write_table1_report(out, args, opts, rows)
    return 0


def _write_table1_report(out: Path, args: argparse.Namespace, opts: Any,
                         rows: list[dict[str, Any]]) -> None:
    from femreg_fenicsx.experiments import PAPER_TABLE1  # noqa: PLC0415
    from femreg_fenicsx.report import table1_markdown, table1_plot, write_text  # noqa: PLC0415

    comm = MPI.COMM_WORLD
    text = (f"# Table 1 (mesh size {args.mesh_size}, {rows[0]['dofs']} dofs"
            + (f", {args.element}" if args.element not in (None, "P1") else "")
            + (", analytic targets" if args.targets == "analytic" else "")
            + (f", targets from mesh size {args.target_mesh_size}" if args.target_mesh_size else "")
            + (f", noise {args.noise} (seed {args.seed})" if args.noise else "")
            + (f", denoised (radius {args.denoise_targets})" if args.denoise_targets else "")
            + (f", polynomial force basis of degree {opts.force_degree}"
               if opts.force_basis == "polynomial" else "") + ")\n\n"
            + table1_markdown(rows, PAPER_TABLE1))
    write_text(out / "table1.md", text, comm)
    table1_plot(out / "table1.png", rows, PAPER_TABLE1, comm)
    _say(text)
    _say(f"wrote {out / 'table1.json'}, table1.md, table1.png")


def _reuse(args: argparse.Namespace) -> str:
    """--reuse, defaulting to 'krylov' with a direct solver and 'refactor' with CG."""
    if args.reuse is not None:
        return args.reuse
    return "krylov" if args.solver in ("mumps", "mumps-cholesky") else "refactor"


def _add_discretization_options(p: argparse.ArgumentParser) -> None:
    from femreg_fenicsx.scene import ELEMENTS  # noqa: PLC0415

    p.add_argument("--element", default=None, choices=list(ELEMENTS),
                   help="displacement discretization (default: the scene's 'discretization', "
                        "else P1): P1 (the paper's), P2, or P2-P1 (mixed u-p, for nearly "
                        "incompressible subdomains, where P1 locks)")
    p.add_argument("--solver", default="mumps",
                   choices=["mumps", "mumps-cholesky", "cg-gamg", "cg-hypre"],
                   help="linear solver of every solve: MUMPS LU (default), MUMPS LDL^T, or CG "
                        "with GAMG / hypre BoomerAMG (not for P2-P1)")


def _add_estimate_options(p: argparse.ArgumentParser) -> None:
    _add_discretization_options(p)
    p.add_argument("--mode", default="joint", choices=["joint", "alternating", "profiled"],
                   help="joint L-BFGS-B over E and forces (default), the alternation of E and "
                        "F blocks, or profiled: E optimized with the forces of a force basis "
                        "fitted at every E (variable projection; needs --force-basis)")
    p.add_argument("--stopping", default="scaled", choices=["scaled", "paper"])
    p.add_argument("--variables", default="scaled", choices=["scaled", "raw"],
                   help="optimizer variables of both modes: ln E and forces as force-node "
                        "displacements (scaled, default), or E and nodal forces as they are "
                        "(raw: the paper's alternation)")
    p.add_argument("--max-iterations", type=int, default=300)
    p.add_argument("--block-iterations", type=int, default=3,
                   help="L-BFGS-B iterations per F or E block of --mode alternating "
                        "(default 3, measured; the paper: 5)")
    p.add_argument("--hold", default=None, choices=["displacement", "forces"],
                   help="what the E block of --mode alternating holds: the force-node "
                        "displacements (default with nodal forces; the forces follow E "
                        "through the Dirichlet-to-Neumann map) or the forces (the paper's; "
                        "default with a --force-basis)")
    p.add_argument("--check-start", action=argparse.BooleanOptionalAction, default=None,
                   help="run again from the first start reflected about the answer in ln E, "
                        "report the lower misfit and warn if the two answers differ by more "
                        "than a standard deviation while fitting about equally well "
                        "(default: on with --mode profiled, off otherwise)")
    p.add_argument("--basis-check", action="store_true",
                   help="after the estimate, estimate again with a richer force basis "
                        "(polynomial degree + 2, Laplace-Beltrami (floor(sqrt k) + 2)^2 modes) "
                        "from the answer, and warn if E moves by more than 3 standard "
                        "deviations: then the basis, not the data, decides E")
    p.add_argument("--valley-steps", type=int, default=3, metavar="N",
                   help="after convergence, at most N steps along a valley where E and the "
                        "forces trade off, where the profiled Gauss-Newton model says E would "
                        "still move (each kept only if the misfit fell; default 3, 0: only "
                        "warn of the valley)")
    p.add_argument("--two-trial", action="store_true", help="the paper's two-trial scheme")
    p.add_argument("--reuse", default=None, choices=["refactor", "krylov"],
                   help="after an E change: CG preconditioned by the kept factorization of the "
                        "old E (default with a direct solver; refactorizes when that gets slow), "
                        "or always refactorize (default with CG)")
    p.add_argument("--force-basis", default="nodal",
                   choices=["nodal", "polynomial", "laplace-beltrami"],
                   help="force-node displacements free per node (the paper's nodal forces), or "
                        "in the span of polynomials of degree --force-degree, or of the first "
                        "--force-modes Laplace-Beltrami eigenfunctions of each force boundary "
                        "(smooth loads: use on noisy targets, where nodal forces fit the noise)")
    p.add_argument("--force-degree", type=int, default=4, metavar="P",
                   help="degree of the polynomial force basis (default 4)")
    p.add_argument("--force-modes", type=int, default=25, metavar="K",
                   help="eigenfunctions per force boundary of the Laplace-Beltrami basis "
                        "(default 25)")
    p.add_argument("--noise-level", type=_finite, default=None, metavar="SIGMA",
                   help="noise level of the targets (a length) for the reported standard "
                        "deviations of E (default: estimated from the final residuals, "
                        "which reads 0.6-0.75x low on noisy spheres)")
    p.add_argument("--noise-fraction", type=_finite, default=None, metavar="K",
                   help="for noisy targets: stop once the remaining steps are below K times "
                        "the uncertainty the residuals leave (e.g. 0.1; default 0, and 0.1 for "
                        "table1 --noise, estimate --target-labels and phantom-case)")
    p.add_argument("--denoise-targets", type=_finite, default=0.0, metavar="RADIUS",
                   help="denoise targets by local quadric fits over this radius (a length; "
                        "about 1.5x the mesh size) before any PN smoothing")


def _add_overwrite(p: argparse.ArgumentParser,
                   text: str = "replace the results of an earlier run in the output directory "
                               "(refused without it)") -> None:
    p.add_argument("--overwrite", action="store_true", help=text)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="femreg", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="store_true", help="print versions and exit")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command")

    f = sub.add_parser("forward", help="forward solve of a scene")
    f.add_argument("scene", help="scene TOML file")
    f.add_argument("-o", "--output", required=True, help="output directory")
    f.add_argument("--pressure", type=_finite, help="uniform pressure on the force boundaries (default 1)")
    f.add_argument("--inward", type=_finite,
                   help="prescribe an inward radial displacement of this magnitude on the force boundaries")
    f.add_argument("--center", type=_finite, nargs=3, default=[0.0, 0.0, 0.0],
                   help="centre of the radial displacement")
    _add_discretization_options(f)
    _add_overwrite(f)
    f.set_defaults(func=cmd_forward)

    m = sub.add_parser("mesh", help="write a builder scene's mesh to .msh")
    m.add_argument("scene")
    m.add_argument("-o", "--output", required=True)
    _add_overwrite(m, "replace an existing .msh file")
    m.set_defaults(func=cmd_mesh)

    d = sub.add_parser("demo", help="two-sphere forward solves against the analytic solution")
    d.add_argument("-o", "--output", default="out/demo")
    d.add_argument("--mesh-size", type=_finite, default=0.4)
    _add_overwrite(d)
    d.set_defaults(func=cmd_demo)
    e = sub.add_parser("estimate", help="estimate E and nodal forces of a scene")
    e.add_argument("scene", help="scene TOML file")
    e.add_argument("-o", "--output", required=True, help="output directory")
    e.add_argument("--target", action="append", metavar="NAME=FILE",
                   help="target surface file (STL/PLY/OBJ/VTK) of a moving surface: closed "
                        "where the moving surface is closed, and may be open (a cut surface) "
                        "where it is open (e.g. a box face; see --target-rim)")
    e.add_argument("--synthetic-inward", type=_finite, metavar="D",
                   help="make targets by an inward displacement D on the force boundaries")
    e.add_argument("--true-E", action="append", metavar="NAME=VALUE",
                   help="true E of a subdomain for synthetic targets")
    e.add_argument("--resume", action="store_true", help="continue from DIR's checkpoint")
    e.add_argument("--estimate-parameter", action="append", metavar="NAME:SUBDOMAIN",
                   help="also estimate this parameter of the law in this subdomain (e.g. "
                        "nu:core; repeatable); ν is bounded to [0.01, 0.4999]")
    e.add_argument("--discretization-check", default="off", choices=["off", "auto", "P2", "P2-P1"],
                   help="after the estimate, re-estimate E on a higher-order element of the same "
                        "mesh and report the change (about the discretization error of E; 'auto': "
                        "P2, or P2-P1 where a subdomain has nu > 0.45; skipped above 300k dofs); "
                        "costs a second estimate on about 8x the dofs")
    e.add_argument("--smooth-targets", type=int, default=None, metavar="LEVELS",
                   help="refine targets onto PN-triangle patches, removing their facet bias "
                        "(default 2 with --denoise-targets, else 0)")
    e.add_argument("--target-rim", default="plane", choices=["plane", "closest"],
                   help="beyond an open target's boundary (a cut surface, a box face): "
                        "'plane' (default) counts only the distance along the normal there, as "
                        "if the surface went on flat; 'closest' the plain closest point, which "
                        "noise on the boundary biases (measured on the layered box with 1%% "
                        "noise: E 30 %% low); no effect on closed targets")
    e.add_argument("--target-labels", metavar="FILE",
                   help="the other (fixed) day's label image: the targets of the moving "
                        "surfaces are its label boundaries (label map from --labels or the "
                        "scene's [labels])")
    e.add_argument("--target-from", default="surfaces", choices=["surfaces", "distance-map"],
                   help="with --target-labels: the label boundaries as triangle surfaces "
                        "(marching cubes, smoothed; default) or as the paper's vector distance "
                        "maps on the voxel grid (SciPy's distance transform)")
    e.add_argument("--labels", action="append", metavar="NAME=VALUE,...",
                   help="label value of each named region of the label images (default: the "
                        "scene's [labels], written by scene-from-labels)")
    e.add_argument("--moving-image", metavar="FILE",
                   help="the moving (planning) day's image: warped into the fixed frame "
                        "(warped.nii.gz) with the estimated displacement")
    e.add_argument("--fixed-image", metavar="FILE", help="the fixed day's image (checked to "
                   "be on the moving image's grid)")
    e.add_argument("--moving-labels", metavar="FILE",
                   help="the moving day's label image (with --target-labels: fig8.png overlays)")
    e.add_argument("--overlay-organ", metavar="NAME",
                   help="the label shown in blue on fig8.png (default: the first estimated "
                        "subdomain)")
    e.add_argument("--landmarks", metavar="FILE",
                   help="landmarks (JSON or CSV, cm): their mapped positions and, where the "
                        "file gives treatment-day positions, the errors")
    _add_estimate_options(e)
    _add_overwrite(e)
    e.set_defaults(func=cmd_estimate)

    sl = sub.add_parser("scene-from-labels",
                        help="a conforming tetrahedral scene (mesh + TOML) from a label image")
    sl.add_argument("labels_image", help="label image (NIfTI/NRRD/MetaImage; mm on disk)")
    sl.add_argument("-o", "--output", required=True, help="scene TOML to write (the .msh "
                    "goes beside it)")
    sl.add_argument("--labels", action="append", metavar="NAME=VALUE,...",
                    help="label value of each region (default: the phantom's)")
    sl.add_argument("--reference", default="tissue", help="the reference material's label")
    sl.add_argument("--estimate", action="append", metavar="NAME,...",
                    help="labels with their own E (estimated)")
    sl.add_argument("--holes", action="append", metavar="NAME,...",
                    help="labels that are holes (cavities, bone): their surfaces are boundaries")
    sl.add_argument("--fixed", action="append", metavar="NAME,...", help="fixed boundaries")
    sl.add_argument("--force", action="append", metavar="NAME,...", help="force boundaries")
    sl.add_argument("--nu", type=_finite, default=0.4, help="Poisson ratio (default 0.4)")
    sl.add_argument("--E", action="append", metavar="NAME=VALUE",
                    help="E of the reference (default 10) or initial E of an estimated label "
                         "(default the reference's)")
    sl.add_argument("--organ-size", type=_finite, default=0.25,
                    help="edge length on the organ surfaces, cm (default 0.25)")
    sl.add_argument("--far-size", type=_finite, default=1.5,
                    help="edge length far from the organs, cm (default 1.5)")
    _add_overwrite(sl)
    sl.set_defaults(func=cmd_scene_from_labels)

    ss = sub.add_parser("scene-from-surfaces",
                        help="a conforming tetrahedral scene from closed organ surfaces")
    ss.add_argument("surface", nargs="+", metavar="NAME=FILE",
                    help="a closed surface per organ (STL/PLY/OBJ/VTK, cm); the body's outer "
                         "surface under the reference's name")
    ss.add_argument("-o", "--output", required=True, help="scene TOML to write")
    ss.add_argument("--reference", default="tissue", help="the body's (reference) name")
    for flag, text in (("--estimate", "organs with their own E (estimated)"),
                       ("--holes", "organs that are holes (cavities, bone)"),
                       ("--fixed", "fixed boundaries"), ("--force", "force boundaries")):
        ss.add_argument(flag, action="append", metavar="NAME,...", help=text)
    ss.add_argument("--nu", type=_finite, default=0.4, help="Poisson ratio (default 0.4)")
    ss.add_argument("--E", action="append", metavar="NAME=VALUE",
                    help="E of the reference (default 10) or initial E of an estimated organ")
    ss.add_argument("--organ-size", type=_finite, default=0.25, help="edge length on organs, cm")
    ss.add_argument("--far-size", type=_finite, default=1.5, help="edge length far away, cm")
    _add_overwrite(ss)
    ss.set_defaults(func=cmd_scene_from_surfaces)

    for name, helptext in (("phantom", "the pelvis phantom's two days as label and CT images"),
                           ("phantom-case", "the clinical case on the phantom, labels in → "
                                            "report out, with Demons and B-spline")):
        ph = sub.add_parser(name, help=helptext)
        ph.add_argument("-o", "--output", required=True, help="output directory")
        ph.add_argument("--patient", default="patient1",
                        help="patient1 (true prostate E ratio 12) or patient2 (35)")
        ph.add_argument("--spacing", type=_finite, nargs=3, default=[0.1, 0.1, 0.3],
                        metavar=("DX", "DY", "DZ"), help="voxel size, cm (default the paper's)")
        ph.add_argument("--noise-sd", type=_finite, default=20.0, help="CT noise, HU")
        ph.add_argument("--seed", type=int, default=0)
        ph.add_argument("--phantom-organ-size", type=_finite, default=None,
                        help="the phantom mesh's edge length on organ surfaces, cm")
        ph.add_argument("--phantom-far-size", type=_finite, default=None,
                        help="the phantom mesh's edge length far from the organs, cm")
        _add_overwrite(ph)
        if name == "phantom":
            ph.set_defaults(func=cmd_phantom)
            continue
        ph.add_argument("--case", help="an existing phantom case directory (default: make one "
                        "in DIR/case)")
        ph.add_argument("--organ-size", type=_finite, default=0.25,
                        help="edge length of the registration mesh on organ surfaces, cm")
        ph.add_argument("--far-size", type=_finite, default=1.5,
                        help="edge length of the registration mesh far from organs, cm")
        ph.add_argument("--no-competitors", action="store_true", help="skip Demons/B-spline")
        ph.add_argument("--quick", action="store_true",
                        help="short competitor settings (tests)")
        _add_estimate_options(ph)
        ph.set_defaults(func=cmd_phantom_case)

    t = sub.add_parser("table1", help="the paper's Table 1 on the two-sphere scene")
    t.add_argument("-o", "--output", default="out/table1")
    t.add_argument("--mesh-size", type=_finite, default=0.5)
    t.add_argument("--target-mesh-size", type=_finite, help="targets from another (finer) mesh")
    t.add_argument("--noise", type=_finite, default=0.0,
                   help="standard deviation of Gaussian noise on every target vertex (the "
                        "goal's 1 %% of the outer radius: 0.0375)")
    t.add_argument("--seed", type=int, default=0,
                   help="noise seed of the first case (case k uses seed + k)")
    t.add_argument("--smooth-targets", type=int, default=None, metavar="LEVELS",
                   help="refine targets onto PN-triangle patches, removing their facet bias "
                        "(default 2 with --target-mesh-size or --denoise-targets, else 0)")
    t.add_argument("--with-1000", action="store_true", help="add the case true E = 1000")
    t.add_argument("--cases", help="only these true E values, comma separated (e.g. 50,450)")
    t.add_argument("--targets", default="forward", choices=["forward", "analytic"],
                   help="targets from a forward run on the mesh (the paper's, default) or the "
                        "exact deformed spheres of the analytic composite sphere (an oracle: "
                        "no inverse crime, so the discretization error shows)")
    _add_estimate_options(t)
    _add_overwrite(t)
    t.set_defaults(func=cmd_table1)
    return p


_INTERRUPTED = False


def _on_sigint(signum: int, frame: Any) -> None:
    global _INTERRUPTED
    _INTERRUPTED = True
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        _say(version_text())
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    _setup_logging(args.verbose)
    comm = MPI.COMM_WORLD
    # Ctrl-C as Python's KeyboardInterrupt (not a silent end), so that femreg can say what
    # was kept (mesh.py keeps it so across gmsh, which resets SIGINT)
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _on_sigint)
    interrupted = ("femreg: interrupted (finished iterations are in the output directory's "
                   "history.jsonl and state.npz: --resume continues)")
    try:
        return int(args.func(args))
    except FemregError as err:  # raised on every rank (femreg_fenicsx.collective)
        _say(f"femreg: error: {err}")
        return 2
    except KeyboardInterrupt:
        _say(interrupted)
        return 130
    except Exception:
        if _INTERRUPTED:  # the KeyboardInterrupt hit a PETSc callback, which re-raised it
            _say(interrupted)  # as a PETSc error
            return 130
        if comm.size == 1:
            raise
        # an unexpected error on some ranks only would leave the others waiting forever
        import traceback  # noqa: PLC0415

        sys.stderr.write(f"femreg: internal error on rank {comm.rank}:\n"
                         f"{traceback.format_exc()}")
        sys.stderr.flush()
        comm.Abort(3)
        return 3


if __name__ == "__main__":
    sys.exit(main())
