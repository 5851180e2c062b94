"""Results on disk and on screen: JSON (atomic, rank 0), XDMF fields, summary tables."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mpi4py import MPI

import dolfinx
import dolfinx.io
import numpy as np

__all__ = ["forward_demo", "markdown_table", "surface_summary", "write_displacement", "write_json"]


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: Path | str, data: Mapping[str, Any], comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Write JSON atomically (temp file + rename) on rank 0. Collective (barrier)."""
    path = Path(path)
    if comm.rank == 0:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(_jsonable(data), indent=2))
        tmp.replace(path)
    comm.Barrier()


def write_displacement(path: Path | str, u: dolfinx.fem.Function) -> None:
    """Write the mesh and a displacement Function to XDMF (ParaView). Collective."""
    msh = u.function_space.mesh
    with dolfinx.io.XDMFFile(msh.comm, str(path), "w") as f:
        f.write_mesh(msh)
        f.write_function(u)


def surface_summary(fp: Any, u: Any, name: str) -> dict[str, float]:
    """Mean |u|, mean radial u (about the surface centroid), and vertex count. Collective."""
    s = fp.surfaces[name]
    d = fp.surface_displacement(u, name)
    c = s.coords.mean(axis=0)
    r = s.coords - c
    ur = np.sum(d * r, axis=1) / np.linalg.norm(r, axis=1)
    return {"vertices": s.size, "mean_abs_u": float(np.linalg.norm(d, axis=1).mean()),
            "mean_radial_u": float(ur.mean())}


def markdown_table(header: list[str], rows: list[list[Any]]) -> str:
    """A GitHub markdown table."""
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def forward_demo(comm: MPI.Comm, *, mesh_size: float = 0.4, out: Path | None = None) -> str:
    """Two-sphere forward solves (pressure 1 on a floating scene; inward 0.75 prescribed)
    against the analytic composite sphere, for E ratios 10 and 100. Collective."""
    from femreg_fenicsx.analytic import CompositeSphere  # noqa: PLC0415
    from femreg_fenicsx.forward import ForwardProblem  # noqa: PLC0415
    from femreg_fenicsx.mesh import two_spheres, two_spheres_scene  # noqa: PLC0415

    t0 = time.perf_counter()
    md = two_spheres(comm, mesh_size=mesh_size)
    t_mesh = time.perf_counter() - t0
    rows = []
    records = []
    for E_in in (100.0, 1000.0):
        scene = two_spheres_scene(E_inner=E_in, mesh_size=mesh_size)
        fp = ForwardProblem(scene, md)
        cases = {
            "pressure 1": (fp.solve_forces(fp.pressure_forces(1.0)),
                           CompositeSphere(E_in, 0.40, 10.0, 0.35, pressure=1.0)),
            "inward 0.75": (fp.solve_prescribed(
                {"outer_surface": lambda x: -0.75 * x / np.linalg.norm(x, axis=0)})[0],
                CompositeSphere(E_in, 0.40, 10.0, 0.35, u_outer=-0.75)),
        }
        for load, (u, exact) in cases.items():
            for name, R in (("inner_surface", exact.a), ("outer_surface", exact.b)):
                s = fp.surfaces[name]
                d = fp.surface_displacement(u, name)
                r = np.linalg.norm(s.coords, axis=1)
                ur = np.sum(d * s.coords, axis=1) / r
                ex = float(exact.radial_displacement(R))
                err = float(abs(np.mean(ur - exact.radial_displacement(r))))
                rows.append([f"{E_in / 10:.0f}", load, name, float(ur.mean()), ex, err])
                records.append({"E_ratio": E_in / 10, "load": load, "surface": name,
                                "fem_mean_radial_u": float(ur.mean()), "exact": ex,
                                "abs_error": err})
        stats = fp.stats.as_dict()
        dofs = fp.dofs
        treatment = fp.treatment
        fp.destroy()
    table = markdown_table(["E ratio", "load", "surface", "FEM mean u_r", "exact u_r",
                            "|error|"], rows)
    text = (f"Two concentric spheres (r = 3, 3.75), mesh size {mesh_size}: {dofs} dofs on "
            f"{comm.size} rank(s), mesh {t_mesh:.2f} s, factorization "
            f"{stats['factorize_s'] / max(stats['factorizations'], 1):.2f} s\n"
            f"pressure case: {treatment}\n\n{table}\n")
    if out is not None:
        write_json(Path(out) / "demo.json", {"mesh_size": mesh_size, "dofs": dofs,
                                             "ranks": comm.size, "cases": records,
                                             "timings": stats}, comm)
        if comm.rank == 0:
            (Path(out) / "demo.md").write_text(text)
    return text
