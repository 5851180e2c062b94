"""The ``femreg`` command line.

Commands:
  femreg --version                    package, DOLFINx, PETSc and MPI versions
  femreg mesh SCENE.toml -o FILE.msh  write the mesh of a builder scene to a .msh file
  femreg forward SCENE.toml -o DIR    forward solve (pressure or prescribed inward motion)
  femreg demo -o DIR                  two-sphere forward solves against the analytic solution
  femreg estimate SCENE.toml -o DIR   estimate E and forces (targets from files or synthetic)
  femreg table1 -o DIR                the paper's Table 1 (two spheres), ours beside theirs
"""

from __future__ import annotations

from mpi4py import MPI

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from femreg_fenicsx import __version__, compat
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


def _prepare_outdir(path: str | None) -> Path:
    if path is None:
        raise FemregError("an output directory is required (-o DIR)")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FemregError(f"output {str(out)!r} exists and is not a directory")
    if MPI.COMM_WORLD.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    MPI.COMM_WORLD.Barrier()
    return out


def _radial(center: np.ndarray, magnitude: float):
    def fn(x: np.ndarray) -> np.ndarray:
        d = x - center[:, None]
        return -magnitude * d / np.linalg.norm(d, axis=0)

    return fn


def cmd_forward(args: argparse.Namespace) -> int:
    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415
    from femreg_fenicsx.forward import ForwardProblem  # noqa: PLC0415
    from femreg_fenicsx.report import surface_summary, write_displacement, write_json  # noqa: PLC0415
    from femreg_fenicsx.scene import Scene  # noqa: PLC0415

    scene = Scene.from_toml(args.scene)  # validates before anything is written
    if args.pressure is not None and args.inward is not None:
        raise FemregError("give at most one of --pressure and --inward")
    if not scene.boundaries_with("force"):
        raise FemregError(f"scene {scene.name!r} has no 'force' boundary to load")
    comm = MPI.COMM_WORLD
    t0 = time.perf_counter()
    md = meshmod.for_scene(scene, comm)
    t_mesh = time.perf_counter() - t0
    out = _prepare_outdir(args.output)
    fp = ForwardProblem(scene, md, solver=args.solver)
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
    write_json(out / "result.json", summary, comm)
    write_displacement(out / "displacement.xdmf", fp.to_function(u))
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
    if MPI.COMM_WORLD.rank == 0:
        meshmod.write_msh(scene.mesh.builder, args.output, **dict(scene.mesh.params))
        _say(f"wrote {args.output}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from femreg_fenicsx.report import forward_demo  # noqa: PLC0415

    out = _prepare_outdir(args.output)
    table = forward_demo(MPI.COMM_WORLD, mesh_size=args.mesh_size, out=out)
    _say(table)
    return 0


def _options(args: argparse.Namespace) -> Any:
    from femreg_fenicsx.optimizer import EstimateOptions  # noqa: PLC0415

    return EstimateOptions(mode=args.mode, stopping=args.stopping,
                           max_iterations=args.max_iterations, two_trial=args.two_trial,
                           block_iterations=args.block_iterations,
                           force_basis=args.force_basis, force_degree=args.force_degree,
                           noise_fraction=_noise_fraction(args))


def _noise_fraction(args: argparse.Namespace) -> float:
    if args.noise_fraction is not None:
        return args.noise_fraction
    return 0.1 if getattr(args, "noise", 0.0) > 0 else 0.0  # table1 --noise: on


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


def _pairs(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise FemregError(f"{what} {item!r}: expected NAME=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def cmd_estimate(args: argparse.Namespace) -> int:
    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415
    from femreg_fenicsx.experiments import synthetic_targets  # noqa: PLC0415
    from femreg_fenicsx.forward import ForwardProblem  # noqa: PLC0415
    from femreg_fenicsx.misfit import TargetSurface  # noqa: PLC0415
    from femreg_fenicsx.optimizer import estimate  # noqa: PLC0415
    from femreg_fenicsx.reduced import ReducedFunctional  # noqa: PLC0415
    from femreg_fenicsx.report import write_estimation  # noqa: PLC0415
    from femreg_fenicsx.scene import Scene  # noqa: PLC0415

    # validate everything before anything is written
    scene = Scene.from_toml(args.scene)
    opts = _options(args)
    _check_denoise(args)
    smooth = _smooth_levels(args)
    files = _pairs(args.target, "--target")
    true_E = {k: float(v) for k, v in _pairs(args.true_E, "--true-E").items()}
    if files and args.synthetic_inward is not None:
        raise FemregError("give either --target files or --synthetic-inward, not both")
    if not files and args.synthetic_inward is None:
        raise FemregError("no targets: give --target NAME=FILE for each moving surface, or "
                          "--synthetic-inward D (with --true-E NAME=VALUE)")
    if args.resume and not (Path(args.output) / "state.npz").is_file():
        raise FemregError(f"--resume: no checkpoint {str(Path(args.output) / 'state.npz')!r}")
    comm = MPI.COMM_WORLD
    targets = {name: TargetSurface.from_file(path, name).denoised(args.denoise_targets)
               .smoothed(smooth) for name, path in files.items()}
    md = meshmod.for_scene(scene, comm)
    if args.synthetic_inward is not None:
        scene.with_E(true_E)  # validates the names
        targets = synthetic_targets(scene, md, E_true=true_E, inward=args.synthetic_inward,
                                    denoise=args.denoise_targets, smooth=smooth)
    fp = ForwardProblem(scene, md, reuse=args.reuse)
    rf = ReducedFunctional(fp, targets)
    out = _prepare_outdir(args.output)
    _say(f"{scene.name}: {fp.dofs} dofs, {rf.n_E} moduli and {rf.n_F} force components to "
         f"estimate on {comm.size} rank(s); {fp.treatment}")
    res = estimate(rf, opts, outdir=out, resume=args.resume)
    write_estimation(out, res, rf, extra={
        "options": dataclasses.asdict(opts),
        "targets": {name: t.source for name, t in targets.items()}})
    _say(f"{res.reason} after {res.iterations} iterations: Φ = {res.phi:.4e}, RMS surface "
         f"distance {res.rms_error:.4e}")
    for name, e in res.E.items():
        _say(f"  E[{name}] = {e:.6g}  (E/E_ref = {res.E_ratio[name]:.6g})")
    _say(f"wrote {out / 'result.json'}, displacement.xdmf, convergence.png, history.jsonl")
    return 0


def cmd_table1(args: argparse.Namespace) -> int:
    from femreg_fenicsx.experiments import PAPER_TABLE1, table1  # noqa: PLC0415
    from femreg_fenicsx.report import table1_markdown, table1_plot  # noqa: PLC0415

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
    out = _prepare_outdir(args.output)
    comm = MPI.COMM_WORLD
    _say(f"Table 1: two spheres, mesh size {args.mesh_size}, {comm.size} rank(s), "
         f"mode {opts.mode}, stopping {opts.stopping}")
    rows = table1(comm, mesh_size=args.mesh_size, true_E=true_E, initial_E=init_E,
                  options=opts, target_mesh_size=args.target_mesh_size, noise=args.noise,
                  reuse=args.reuse, smooth=smooth, denoise=args.denoise_targets,
                  seed=args.seed, outdir=out)
    text = (f"# Table 1 (mesh size {args.mesh_size}, {rows[0]['dofs']} dofs"
            + (f", targets from mesh size {args.target_mesh_size}" if args.target_mesh_size else "")
            + (f", noise {args.noise} (seed {args.seed})" if args.noise else "")
            + (f", denoised (radius {args.denoise_targets})" if args.denoise_targets else "")
            + (f", polynomial force basis of degree {opts.force_degree}"
               if opts.force_basis == "polynomial" else "") + ")\n\n"
            + table1_markdown(rows, PAPER_TABLE1))
    if comm.rank == 0:
        (out / "table1.md").write_text(text)
    table1_plot(out / "table1.png", rows, PAPER_TABLE1, comm)
    _say(text)
    _say(f"wrote {out / 'table1.json'}, table1.md, table1.png")
    return 0


def _add_estimate_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", default="joint", choices=["joint", "alternating"])
    p.add_argument("--stopping", default="scaled", choices=["scaled", "paper"])
    p.add_argument("--max-iterations", type=int, default=300)
    p.add_argument("--block-iterations", type=int, default=5)
    p.add_argument("--two-trial", action="store_true", help="the paper's two-trial scheme")
    p.add_argument("--reuse", default="krylov", choices=["refactor", "krylov"],
                   help="after an E change: CG preconditioned by the kept factorization of the "
                        "old E (default; refactorizes when that gets slow), or always refactorize")
    p.add_argument("--force-basis", default="nodal", choices=["nodal", "polynomial"],
                   help="force-node displacements free per node (the paper's nodal forces), or "
                        "in the span of polynomials of degree --force-degree (smooth loads: "
                        "use on noisy targets, where nodal forces fit the noise)")
    p.add_argument("--force-degree", type=int, default=4, metavar="P",
                   help="degree of the polynomial force basis (default 4)")
    p.add_argument("--noise-fraction", type=float, default=None, metavar="K",
                   help="for noisy targets: stop once the remaining steps are below K times "
                        "the uncertainty the residuals leave (e.g. 0.1; default 0, and 0.1 for "
                        "table1 --noise)")
    p.add_argument("--denoise-targets", type=float, default=0.0, metavar="RADIUS",
                   help="denoise targets by local quadric fits over this radius (a length; "
                        "about 1.5x the mesh size) before any PN smoothing")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="femreg", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="store_true", help="print versions and exit")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command")

    f = sub.add_parser("forward", help="forward solve of a scene")
    f.add_argument("scene", help="scene TOML file")
    f.add_argument("-o", "--output", required=True, help="output directory")
    f.add_argument("--pressure", type=float, help="uniform pressure on the force boundaries (default 1)")
    f.add_argument("--inward", type=float,
                   help="prescribe an inward radial displacement of this magnitude on the force boundaries")
    f.add_argument("--center", type=float, nargs=3, default=[0.0, 0.0, 0.0],
                   help="centre of the radial displacement")
    f.add_argument("--solver", default="mumps", choices=["mumps", "cg-gamg"])
    f.set_defaults(func=cmd_forward)

    m = sub.add_parser("mesh", help="write a builder scene's mesh to .msh")
    m.add_argument("scene")
    m.add_argument("-o", "--output", required=True)
    m.set_defaults(func=cmd_mesh)

    d = sub.add_parser("demo", help="two-sphere forward solves against the analytic solution")
    d.add_argument("-o", "--output", default="out/demo")
    d.add_argument("--mesh-size", type=float, default=0.4)
    d.set_defaults(func=cmd_demo)
    e = sub.add_parser("estimate", help="estimate E and nodal forces of a scene")
    e.add_argument("scene", help="scene TOML file")
    e.add_argument("-o", "--output", required=True, help="output directory")
    e.add_argument("--target", action="append", metavar="NAME=FILE",
                   help="target surface file (STL/PLY/OBJ/VTK) of a moving surface")
    e.add_argument("--synthetic-inward", type=float, metavar="D",
                   help="make targets by an inward displacement D on the force boundaries")
    e.add_argument("--true-E", action="append", metavar="NAME=VALUE",
                   help="true E of a subdomain for synthetic targets")
    e.add_argument("--resume", action="store_true", help="continue from DIR's checkpoint")
    e.add_argument("--smooth-targets", type=int, default=None, metavar="LEVELS",
                   help="refine targets onto PN-triangle patches, removing their facet bias "
                        "(default 2 with --denoise-targets, else 0)")
    _add_estimate_options(e)
    e.set_defaults(func=cmd_estimate)

    t = sub.add_parser("table1", help="the paper's Table 1 on the two-sphere scene")
    t.add_argument("-o", "--output", default="out/table1")
    t.add_argument("--mesh-size", type=float, default=0.5)
    t.add_argument("--target-mesh-size", type=float, help="targets from another (finer) mesh")
    t.add_argument("--noise", type=float, default=0.0,
                   help="standard deviation of Gaussian noise on every target vertex (the "
                        "goal's 1 %% of the outer radius: 0.0375)")
    t.add_argument("--seed", type=int, default=0,
                   help="noise seed of the first case (case k uses seed + k)")
    t.add_argument("--smooth-targets", type=int, default=None, metavar="LEVELS",
                   help="refine targets onto PN-triangle patches, removing their facet bias "
                        "(default 2 with --target-mesh-size or --denoise-targets, else 0)")
    t.add_argument("--with-1000", action="store_true", help="add the case true E = 1000")
    t.add_argument("--cases", help="only these true E values, comma separated (e.g. 50,450)")
    _add_estimate_options(t)
    t.set_defaults(func=cmd_table1)
    return p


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
    try:
        return int(args.func(args))
    except FemregError as err:
        _say(f"femreg: error: {err}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
