#!/usr/bin/env python3
"""Direct against iterative solvers on the two-sphere scene: time, memory and accuracy.

For each mesh size h (one gmsh mesh, shared) and each solver of ``ForwardProblem`` — MUMPS LU
(the default), MUMPS LDLᵀ (``mumps-cholesky``), CG + GAMG and CG + BoomerAMG (``cg-gamg``,
``cg-hypre``; both with the rigid-body near-null space, rtol 1e-12) — one process of its own
(so that its peak memory is its own) records: assembly of the K_j, the setup (factorization,
or the preconditioner's setup), the first solve of the pressure load, a re-solve for a new
right-hand side (median of 2), a new E (refactorization / preconditioner rebuild + solve),
Krylov iterations, peak resident memory, MUMPS's own memory estimate, and the radial
displacement error against the analytic composite sphere (the same for every solver to the
solver tolerance: the discretization error, here to show that no solver loses accuracy).
Direct solvers are skipped above ``--max-direct-dofs`` (memory); a solver whose allocation
fails (MUMPS INFOG(1) = -13) is reported as not fitting; a run above ``--timeout`` seconds is
killed and reported so (exit status 1, as for any other failure).

Writes ``<out>/solvers_<env>.json``, ``.md`` and ``.png`` (time and memory against dofs).

    PYTHONPATH=. .venv/bin/python benchmarks/bench_solvers.py [--quick]
    PYTHONPATH=. .venv/bin/python benchmarks/bench_solvers.py --sizes 0.22 0.16 0.11
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # noqa: F401  (first: the PyPI wheel must initialise before petsc4py)

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT_SIZES = (0.22, 0.16, 0.11)
QUICK_SIZES = (0.6,)
SOLVERS = ("mumps", "mumps-cholesky", "cg-gamg", "cg-hypre")


def worker(h: float, solver: str, msh: str) -> dict:
    """One solver on one mesh (this process only): bench_forward's scene, load, random
    right-hand sides and error measure."""
    from mpi4py import MPI  # noqa: PLC0415

    from bench_forward import (  # noqa: PLC0415
        E_INNER,
        E_OUTER,
        NU_INNER,
        NU_OUTER,
        PRESSURE,
        radial_errors,
        random_load,
    )

    from femreg_fenicsx import CompositeSphere, ForwardProblem  # noqa: PLC0415
    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415

    comm = MPI.COMM_WORLD
    rec: dict = {"h": h, "solver": solver}
    md = meshmod.load(msh, comm)
    scene = meshmod.two_spheres_scene(E_inner=E_INNER, E_outer=E_OUTER, nu_inner=NU_INNER,
                                      nu_outer=NU_OUTER, mesh_size=h, msh_file=msh)
    t0 = time.perf_counter()
    fp = ForwardProblem(scene, md, solver=solver)
    rec["assemble_s"] = time.perf_counter() - t0
    rec["dofs"] = fp.dofs
    print(f"DOFS {fp.dofs}", flush=True)  # known to the parent even if the setup fails
    f = fp.pressure_forces(PRESSURE)
    rec["setup_s"] = fp.factorize()
    t0 = time.perf_counter()
    u = fp.solve_forces(f)
    rec["first_solve_s"] = time.perf_counter() - t0
    rec["iterations"] = int(fp.ksp.getIterationNumber())
    errors = radial_errors(fp, u, CompositeSphere(E_INNER, NU_INNER, E_OUTER, NU_OUTER,
                                                  pressure=PRESSURE))
    rec["rel_rms_err_inner"] = errors["inner_surface"]["rel_rms_err"]
    rec["rel_rms_err_outer"] = errors["outer_surface"]["rel_rms_err"]
    rec["u_norm"] = float(u.norm())
    u.destroy()
    ts = []
    for seed in (0, 1):
        b = random_load(fp, seed)
        t0 = time.perf_counter()
        x = fp.solve(b)
        ts.append(time.perf_counter() - t0)
        x.destroy()
        b.destroy()
    rec["resolve_s"] = float(np.median(ts))
    rec["resolve_iterations"] = int(fp.ksp.getIterationNumber())
    fp.set_E([2.0 * E_INNER, E_OUTER])
    rec["new_E_setup_s"] = fp.factorize()
    t0 = time.perf_counter()
    u = fp.solve_forces(f)
    rec["new_E_solve_s"] = time.perf_counter() - t0
    u.destroy()
    if solver.startswith("mumps"):
        F = fp.ksp.getPC().getFactorMatrix()
        rec["mumps_mem_mb"] = int(F.getMumpsInfog(22))
        rec["factor_entries"] = int(F.getMumpsInfog(29))
    rec["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    fp.destroy()
    return rec


def markdown(res: dict) -> str:
    from femreg_fenicsx.report import markdown_table  # noqa: PLC0415

    v, m = res["versions"], res["machine"]
    lines = [f"### {res['env']}: solvers, {res['date']}", "",
             f"DOLFINx {v.get('dolfinx')}, PETSc {v.get('petsc')}, {v.get('mpi')}; "
             f"{m.get('cpu_model')}, {m.get('nproc')} cores, {m.get('mem_total_gib')} GiB, load "
             f"{m.get('loadavg_at_start')} at start; git {res['git_commit']}. One process per "
             "(mesh, solver), 1 rank, OpenBLAS threads "
             f"{os.environ.get('OPENBLAS_NUM_THREADS', 'default')}. Times in s; new E = "
             "refactorization (or preconditioner rebuild) + solve; error = RMS radial "
             "displacement error / exact (inner, outer surface).", ""]
    hdr = ["h", "dofs", "solver", "assemble", "setup", "solve (its.)", "re-solve (its.)",
           "new E", "peak RSS MiB", "MUMPS MB", "rel. error inner / outer"]
    body = []
    g = lambda x: "–" if x is None else f"{x:.3g}"  # noqa: E731
    for r in res["runs"]:
        if "error" in r:
            body.append([f"{r['h']:g}", r.get("dofs", "–"), r["solver"], r["error"]]
                        + [""] * (len(hdr) - 4))
            continue
        body.append([f"{r['h']:g}", r["dofs"], r["solver"], g(r["assemble_s"]), g(r["setup_s"]),
                     f"{r['first_solve_s']:.3g} ({r['iterations']})",
                     f"{r['resolve_s']:.3g} ({r['resolve_iterations']})",
                     g(r["new_E_setup_s"] + r["new_E_solve_s"]), f"{r['peak_rss_mib']:.0f}",
                     g(r.get("mumps_mem_mb")),
                     f"{r['rel_rms_err_inner']:.2e} / {r['rel_rms_err_outer']:.2e}"])
    lines += [markdown_table(hdr, body), ""]
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.2), dpi=110)
    for k, s in enumerate(SOLVERS):
        rows = [r for r in res["runs"] if r["solver"] == s and "error" not in r]
        if not rows:
            continue
        n = [r["dofs"] for r in rows]
        a1.loglog(n, [r["setup_s"] + r["first_solve_s"] for r in rows], "o-", color=f"C{k}",
                  label=f"{s}: setup + solve")
        a1.loglog(n, [r["resolve_s"] for r in rows], "s--", color=f"C{k}", alpha=0.6, ms=4,
                  label=f"{s}: re-solve")
        a2.loglog(n, [r["peak_rss_mib"] for r in rows], "o-", color=f"C{k}", label=s)
    a1.set_xlabel("dofs")
    a1.set_ylabel("seconds")
    a2.set_xlabel("dofs")
    a2.set_ylabel("peak resident memory [MiB]")
    for a in (a1, a2):
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(f"Two spheres, one rank — {res['env']} (git {res['git_commit']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=float, nargs="+", default=None)
    p.add_argument("--solvers", nargs="+", default=list(SOLVERS), choices=SOLVERS)
    p.add_argument("--quick", action="store_true", help=f"mesh size {QUICK_SIZES}")
    p.add_argument("--max-direct-dofs", type=int, default=450_000,
                   help="skip MUMPS above this many dofs (memory)")
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    p.add_argument("--out", type=Path, default=HERE / "out")
    p.add_argument("--env", default=None)
    p.add_argument("--worker", nargs=3, metavar=("H", "SOLVER", "MSH"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        rec = worker(float(args.worker[0]), args.worker[1], args.worker[2])
        print("RESULT " + json.dumps(rec), flush=True)
        return 0

    from mpi4py import MPI  # noqa: PLC0415

    from _machine import default_env, machine_info, write_results  # noqa: PLC0415

    from femreg_fenicsx import mesh as meshmod  # noqa: PLC0415

    if MPI.COMM_WORLD.size > 1:
        raise SystemExit("bench_solvers.py runs each solver in a 1-rank process of its own: "
                         "start it without mpirun")
    from petsc4py import PETSc  # noqa: PLC0415

    solvers = [s for s in args.solvers
               if s != "cg-hypre" or PETSc.Sys.hasExternalPackage("hypre")]
    env = args.env or default_env(with_closest_points=False)
    args.out.mkdir(parents=True, exist_ok=True)
    res = {"benchmark": "solvers", "env": env, **machine_info(), "runs": [],
           "solvers_without_hypre": sorted(set(args.solvers) - set(solvers))}
    tmp = Path(tempfile.mkdtemp(prefix="femreg-bench-solvers-"))
    try:
        for h in args.sizes or (QUICK_SIZES if args.quick else DEFAULT_SIZES):
            t0 = time.perf_counter()
            msh = meshmod.cached_msh("two_spheres", directory=tmp, mesh_size=h)
            print(f"h = {h}: mesh in {time.perf_counter() - t0:.1f} s", flush=True)
            dofs = None
            for s in solvers:
                if s.startswith("mumps") and dofs is not None and dofs > args.max_direct_dofs:
                    res["runs"].append({"h": h, "solver": s, "dofs": dofs,
                                        "error": f"skipped: {dofs} dofs > --max-direct-dofs"})
                    continue
                cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(h), s,
                       str(msh)]
                try:
                    r = subprocess.run(cmd, capture_output=True, text=True,
                                       timeout=args.timeout)
                    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
                    if r.returncode != 0 or not line:
                        tail = (r.stderr.strip().splitlines() or ["?"])[-1]
                        # MUMPS's INFOG(1) = -13 (or -9): an allocation it could not get
                        nomem = any(f"INFOG(1)={c}" in tail for c in (-13, -9)) or \
                            "MemoryError" in tail
                        why = "does not fit in memory" if nomem else "failed"
                        rec = {"h": h, "solver": s, "error": f"{why}: {tail[:160]}"}
                        known = [ln for ln in r.stdout.splitlines() if ln.startswith("DOFS ")]
                        if known:
                            rec["dofs"] = dofs = int(known[-1].split()[1])
                    else:
                        rec = json.loads(line[-1][7:])
                        dofs = rec["dofs"]
                except subprocess.TimeoutExpired:
                    rec = {"h": h, "solver": s, "error": f"killed after {args.timeout:.0f} s"}
                res["runs"].append(rec)
                print(json.dumps(rec), flush=True)
                write_results(args.out / f"solvers_{env}", res, markdown, plot, echo=False)
            msh.unlink(missing_ok=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    write_results(args.out / f"solvers_{env}", res, markdown, plot)
    # a solver that does not fit at a size is a result, not a failure of the benchmark
    return 0 if all("error" not in r or r["error"].startswith(("skipped", "does not fit"))
                    for r in res["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
