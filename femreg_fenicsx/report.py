"""Results on disk and on screen: JSON (atomic, rank 0), XDMF fields, summary tables."""

from __future__ import annotations

from mpi4py import MPI

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import dolfinx
import dolfinx.io
import numpy as np

from femreg_fenicsx import compat
from femreg_fenicsx.collective import collective

__all__ = ["forward_demo", "markdown_table", "surface_summary", "write_displacement", "write_json",
           "write_text"]


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):  # numpy integers, floats and bools
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(path: Path | str, data: Mapping[str, Any], comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Write JSON atomically (temp file + rename) on rank 0; an error there (disk full, a
    NaN, which is no JSON) is raised on every rank and leaves no file behind. Collective."""
    path = Path(path)
    with collective(comm, f"writing {str(path)!r}"):
        if comm.rank == 0:
            _atomic_write(path, json.dumps(_jsonable(data), indent=2, allow_nan=False))


def _atomic_write(path: Path, text: str) -> None:
    """Write a file through a temporary one and a rename (no half-written file). Not
    collective."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: Path | str, text: str, comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Write a text file atomically on rank 0 (errors raised on every rank). Collective."""
    path = Path(path)
    with collective(comm, f"writing {str(path)!r}"):
        if comm.rank == 0:
            _atomic_write(path, text)


def write_displacement(path: Path | str, u: dolfinx.fem.Function) -> None:
    """Write the mesh and a displacement Function to XDMF (ParaView). Collective."""
    msh = u.function_space.mesh
    degree = 2 if compat.geometry_dofmap(msh).shape[1] == 10 else 1
    if degree > 1:  # XDMF wants the geometry's degree: a curved mesh gets its P2 interpolant
        v = dolfinx.fem.Function(compat.vector_space(msh, degree), name=u.name)
        v.interpolate(u)
        u = v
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
        write_text(Path(out) / "demo.md", text, comm)
    return text


# --- estimation results -----------------------------------------------------------------------

def _pyplot():
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def convergence_plot(path: Path | str, history: list[dict[str, Any]],
                     comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Φ and |∇Φ| against iteration, and E against iteration (the paper's Fig. 6), drawn on
    rank 0. Collective (an error there is raised on every rank)."""
    with collective(comm, f"writing {str(path)!r}"):
        if comm.rank == 0 and history:
            _convergence_plot(path, history)


def _convergence_plot(path: Path | str, history: list[dict[str, Any]]) -> None:
    plt = _pyplot()
    it = [r["iteration"] for r in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].semilogy(it, [max(r["phi"], 1e-300) for r in history], label="Φ")
    ax[0].semilogy(it, [max(r["grad_F_norm"], 1e-300) for r in history], label="|∂Φ/∂F|")
    ax[0].semilogy(it, [max(r["grad_E_norm"], 1e-300) for r in history], label="|∂Φ/∂E|")
    ax[0].set_xlabel("iteration")
    ax[0].legend()
    ax[0].set_title("convergence")
    names = list(history[0]["E"])
    for name in names:
        ax[1].plot(it, [r["E"][name] for r in history], label=name)
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("E")
    ax[1].legend()
    ax[1].set_title("Young's moduli")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_estimation(outdir: Path | str, res: Any, rf: Any, *, extra: Mapping[str, Any] | None = None) -> None:
    """result.json, displacement.xdmf and convergence.png of an estimation. Collective."""
    from femreg_fenicsx import compat  # noqa: PLC0415
    from femreg_fenicsx.misfit import describe_target  # noqa: PLC0415

    outdir = Path(outdir)
    fp = rf.fp
    data = {"scene": fp.scene.name, "E": res.E, "E_ratio": res.E_ratio,
            "reference": fp.scene.reference.name, "iterations": res.iterations,
            "reason": res.reason, "trusted": res.trusted, "warnings": res.warnings,
            "lnE_std": res.lnE_std, "E_ratio_std": getattr(res, "E_ratio_std", None),
            "noise_level": getattr(res, "noise_level", None),
            "noise_source": getattr(res, "noise_source", None),
            "parameters": getattr(res, "parameters", {}),
            "parameter_std": getattr(res, "parameter_std", None),
            "correlations": getattr(res, "correlations", None),
            "discretization": fp.disc.kind, "law": fp.scene.law,
            "discretization_check": getattr(res, "discretization_check", None),
            "basis_check": getattr(res, "basis_check", None),
            "phi": res.phi, "rms_error": res.rms_error,
            "history": res.history, "timings": res.timings, "trials": res.trials,
            "surfaces": {"before": rf.surface_errors(None), "after": rf.surface_errors(res.x)},
            "targets": {name: describe_target(t) for name, t in rf.targets.items()},
            "dofs": fp.dofs, "ranks": fp.comm.size, "dolfinx_version": compat.DOLFINX_VERSION,
            "treatment": fp.treatment, "control_layout": rf.layout(with_node_ids=False),
            "forces": {"node_ids": rf.force_node_ids, "values": res.x[rf.F_slice].reshape(-1, 3)},
            **(extra or {})}
    u = rf.displacement(res.x)
    write_displacement(outdir / "displacement.xdmf", fp.to_function(u))
    u.destroy()
    convergence_plot(outdir / "convergence.png", res.history, fp.comm)
    write_json(outdir / "result.json", data, fp.comm)  # last: its presence means complete


def table1_markdown(rows: list[dict[str, Any]], paper: Mapping[str, list[Any]] | None = None) -> str:
    """Our Table 1 beside the paper's, as markdown."""
    header = ["true E", "initial E", "recovered E", "error", "iterations", "seconds"]
    body = [[f"{r['true_E']:g}", f"{r['initial_E']:g}", f"{r['recovered_E']:.3f}",
             f"{100 * r['rel_error']:+.3f}%", r["iterations"], f"{r['seconds']:.1f}"] for r in rows]
    text = "Ours:\n\n" + markdown_table(header, body)
    total = sum(r["iterations"] for r in rows)
    worst = max(abs(r["rel_error"]) for r in rows) if rows else float("nan")
    text += f"\n\nTotal iterations {total}; largest |error| {100 * worst:.3f}%.\n"
    if paper is not None:
        pr = [[f"{t:g}", f"{i:g}", f"{e:.2f}", f"{p:+.1f}%", n, "-"] for t, i, e, p, n in zip(
            paper["true_E"], paper["initial_E"], paper["recovered_E"], paper["rel_error_pct"],
            paper["iterations"])]
        text += "\nThe paper (Table 1):\n\n" + markdown_table(header, pr)
        text += (f"\n\nTotal iterations {sum(paper['iterations'])}; largest |error| "
                 f"{max(abs(p) for p in paper['rel_error_pct']):.1f}%.\n")
    return text


def table1_plot(path: Path | str, rows: list[dict[str, Any]], paper: Mapping[str, list[Any]],
                comm: MPI.Comm = MPI.COMM_WORLD) -> None:
    """Relative error of recovered E against true E, ours and the paper's, drawn on rank 0.
    Collective (an error there is raised on every rank)."""
    with collective(comm, f"writing {str(path)!r}"):
        if comm.rank == 0:
            _table1_plot(path, rows, paper)


def _table1_plot(path: Path | str, rows: list[dict[str, Any]],
                 paper: Mapping[str, list[Any]]) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(paper["true_E"], paper["rel_error_pct"], "s--", label="paper")
    ax[0].plot([r["true_E"] for r in rows], [100 * r["rel_error"] for r in rows], "o-",
               label="femreg_fenicsx")
    ax[0].axhline(0, color="k", lw=0.5)
    ax[0].set_xlabel("true inner E (outer E = 10)")
    ax[0].set_ylabel("relative error of recovered E [%]")
    ax[0].legend()
    cases = sorted(set(paper["true_E"]) | {r["true_E"] for r in rows})
    pos = {e: i for i, e in enumerate(cases)}
    ax[1].bar([pos[e] - 0.2 for e in paper["true_E"]], paper["iterations"], 0.4, label="paper")
    ax[1].bar([pos[r["true_E"]] + 0.2 for r in rows], [r["iterations"] for r in rows], 0.4,
              label="femreg_fenicsx")
    ax[1].set_xticks(range(len(cases)), [f"{e:g}" for e in cases])
    ax[1].set_xlabel("true inner E")
    ax[1].set_ylabel("L-BFGS-B iterations")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
