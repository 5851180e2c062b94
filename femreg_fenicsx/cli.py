"""The ``femreg`` command line.

Commands:
  femreg --version                    package, DOLFINx, PETSc and MPI versions
  femreg mesh SCENE.toml -o FILE.msh  write the mesh of a builder scene to a .msh file
  femreg forward SCENE.toml -o DIR    forward solve (pressure or prescribed inward motion)
  femreg demo -o DIR                  two-sphere forward solves against the analytic solution
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from femreg_fenicsx import compat  # noqa: I001  (first: PyPI wheel initialisation)
from mpi4py import MPI

import numpy as np

from femreg_fenicsx import __version__
from femreg_fenicsx.exceptions import FemregError

log = logging.getLogger("femreg")


class _RankZero(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return MPI.COMM_WORLD.rank == 0


def _setup_logging(verbose: bool) -> None:
    handler = logging.StreamHandler(sys.stdout)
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
    else:
        p = 1.0 if args.pressure is None else args.pressure
        u = fp.solve_forces(fp.pressure_forces(p))
        load = {"pressure": p}
    summary = {
        "scene": scene.name, "load": load, "dofs": fp.dofs, "ranks": comm.size,
        "E": fp.E_dict(), "treatment": fp.treatment,
        "surfaces": {n: surface_summary(fp, u, n) for n in fp.surfaces},
        "timings": {"mesh_s": t_mesh, **fp.stats.as_dict()},
        "versions": compat.versions(),
    }
    write_json(out / "result.json", summary, comm)
    write_displacement(out / "displacement.xdmf", fp.to_function(u))
    _say(f"{scene.name}: {fp.dofs} dofs on {comm.size} rank(s); {fp.treatment}")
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
