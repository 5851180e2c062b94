#!/usr/bin/env python3
"""Forward-solver benchmark on the two-sphere scene (floating, pressure 1, E ratio 10).

For each mesh size h it records: dofs; wall-clock seconds of gmsh meshing + distribution
(``mesh.two_spheres``), assembly of the per-subdomain K_j (``ForwardProblem(...)``), the first
MUMPS factorization (symbolic + numeric), the first solve, a re-solve for a new right-hand side
(median of 3), a numeric refactorization after ``set_E`` (median of 2); and the error of the
surface radial displacement against the analytic composite sphere at r = 3 and r = 3.75
(|mean radial error| and RMS radial error). Every time is the maximum over ranks, measured
from a barrier with ``time.perf_counter``.

Writes ``<out>/forward_<env>.json``, ``.md`` and ``.png`` (error against factorization +
solve time, log-log). ``<env>`` names the stack (``debian-0.5.2``, ``wheel-0.11.0``, with
``-np<N>`` for N ranks) unless ``--env`` is given.

Run::

    PYTHONPATH=. /usr/bin/python3 benchmarks/bench_forward.py [--sizes 0.6 0.45] [--quick]
    mpirun --allow-run-as-root -n 2 env PYTHONPATH=. /usr/bin/python3 benchmarks/bench_forward.py
    PYTHONPATH=. .venv-wheel/bin/python benchmarks/bench_forward.py
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # first: the PyPI wheel must be initialised before petsc4py

import argparse
import datetime
import os
import platform
import resource
import sys
import time
from pathlib import Path

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np

from femreg_fenicsx import CompositeSphere, ForwardProblem, mesh
from femreg_fenicsx.report import markdown_table, write_json

DEFAULT_SIZES = (0.6, 0.45, 0.34, 0.25, 0.2, 0.16)
QUICK_SIZES = (0.9, 0.7)
E_INNER, NU_INNER, E_OUTER, NU_OUTER = 100.0, 0.40, 10.0, 0.35
PRESSURE = 1.0
SURFACES = (("inner_surface", 3.0), ("outer_surface", 3.75))

comm = MPI.COMM_WORLD
PETSc.Log.begin()  # PETSc's event log: splits a factorization into symbolic and numeric phases
_EVENTS = {"sym": "MatLUFactorSym", "num": "MatLUFactorNum", "matsolve": "MatSolve"}
MUMPS_ORDERINGS = {0: "AMD", 1: "user", 2: "AMF", 3: "SCOTCH", 4: "PORD", 5: "METIS", 6: "QAMD",
                   7: "auto"}


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def events() -> dict[str, tuple[int, float]]:
    """(count, seconds, max over ranks) of the PETSc events so far."""
    out = {}
    for key, name in _EVENTS.items():
        info = PETSc.Log.Event(name).getPerfInfo()
        out[key] = (int(info["count"]), comm.allreduce(float(info["time"]), op=MPI.MAX))
    return out


def delta(a: dict, b: dict) -> dict[str, dict[str, float]]:
    return {k: {"count": b[k][0] - a[k][0], "s": b[k][1] - a[k][1]} for k in a}


def mumps_info(fp: ForwardProblem) -> dict[str, object]:
    """Facts of the kept MUMPS factorization (global: INFOG/RINFOG)."""
    try:
        F = fp.ksp.getPC().getFactorMatrix()
        return {"ordering": MUMPS_ORDERINGS.get(F.getMumpsInfog(7), F.getMumpsInfog(7)),
                "factor_entries": int(F.getMumpsInfog(29)),
                "flops_elimination": float(F.getMumpsRinfog(3)),
                "mem_mb_max_rank": int(F.getMumpsInfog(21)),
                "mem_mb_total": int(F.getMumpsInfog(22)),
                "null_pivots": int(F.getMumpsInfog(28))}
    except PETSc.Error:
        return {}


def timed(fn, *args, **kwargs):
    """(result, seconds): fn run from a barrier, the max wall-clock time over ranks."""
    comm.Barrier()
    t0 = time.perf_counter()
    res = fn(*args, **kwargs)
    dt = time.perf_counter() - t0
    return res, comm.allreduce(dt, op=MPI.MAX)


# --- machine --------------------------------------------------------------------------------

from _machine import cpu_info, default_env, git_commit, write_results  # noqa: E402  (shared)


def machine_info() -> dict[str, object]:
    import gmsh  # noqa: PLC0415

    vers = dict(femreg_fenicsx.compat.versions())
    if not getattr(gmsh, "isInitialized", lambda: False)():  # library version, not the API's
        gmsh.initialize()
        vers["gmsh"] = gmsh.option.getString("General.Version")
        gmsh.finalize()
    else:
        vers["gmsh"] = gmsh.option.getString("General.Version")
    vers["femreg_fenicsx"] = femreg_fenicsx.__version__
    return {"versions": vers, "machine": cpu_info(), "ranks": comm.size,
            "hostname": platform.node(), "python_executable": sys.executable,
            "git_commit": git_commit(),
            "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}


# --- one mesh size --------------------------------------------------------------------------

def radial_errors(fp: ForwardProblem, u, exact: CompositeSphere) -> dict[str, dict[str, float]]:
    out = {}
    for name, R in SURFACES:
        s = fp.surfaces[name]
        d = fp.surface_displacement(u, name)
        r = np.linalg.norm(s.coords, axis=1)
        n = s.coords / r[:, None]
        ur = np.sum(d * n, axis=1)
        ut = np.linalg.norm(d - ur[:, None] * n, axis=1)
        e = ur - exact.radial_displacement(r)
        ex = float(exact.radial_displacement(R))
        out[name] = {"vertices": int(s.size), "exact_u_r": ex,
                     "fem_mean_u_r": float(ur.mean()),
                     "abs_mean_err": float(abs(e.mean())),
                     "rms_err": float(np.sqrt(np.mean(e**2))),
                     "max_abs_err": float(np.abs(e).max()),
                     "rel_rms_err": float(np.sqrt(np.mean(e**2)) / abs(ex)),
                     "rms_tangential": float(np.sqrt(np.mean(ut**2))),
                     "radius_dev_max": float(np.abs(r - R).max())}
    return out


def random_load(fp: ForwardProblem, seed: int):
    """An equilibrated random nodal load on the force nodes (same on every rank)."""
    f = np.random.default_rng(seed).standard_normal(fp.n_force_controls)
    b = fp.force_vector(f)
    fp.project_rigid(b)
    return b


def run_size(h: float, n_resolve: int = 3, n_refactor: int = 2,
             fp_kwargs: dict[str, object] | None = None) -> dict[str, object]:
    rec: dict[str, object] = {"h": h}
    md, rec["mesh_s"] = timed(mesh.two_spheres, comm, mesh_size=h)
    tdim = md.mesh.topology.dim
    rec["cells"] = md.mesh.topology.index_map(tdim).size_global
    rec["vertices"] = md.mesh.topology.index_map(0).size_global
    scene = mesh.two_spheres_scene(E_inner=E_INNER, E_outer=E_OUTER, nu_inner=NU_INNER,
                                   nu_outer=NU_OUTER, mesh_size=h)
    fp, rec["assemble_s"] = timed(ForwardProblem, scene, md, **(fp_kwargs or {}))
    rec["floating_treatment"] = getattr(fp, "floating_treatment", None)
    rec["treatment"] = fp.treatment
    rec["dofs"] = fp.dofs
    rec["assemble_s_stats"] = comm.allreduce(fp.stats.assemble_s, op=MPI.MAX)

    f, rec["pressure_forces_s"] = timed(fp.pressure_forces, PRESSURE)
    ev0 = events()
    comm.Barrier()
    rec["factorize_s"] = comm.allreduce(fp.factorize(), op=MPI.MAX)  # its own timer
    rec["factorize_events"] = delta(ev0, events())
    rec["mumps"] = mumps_info(fp)
    u, rec["first_solve_s"] = timed(fp.solve_forces, f)
    exact = CompositeSphere(E_INNER, NU_INNER, E_OUTER, NU_OUTER, pressure=PRESSURE)
    rec["errors"] = radial_errors(fp, u, exact)
    u.destroy()

    # re-solve for new right-hand sides (the factorization is kept)
    ts = []
    for k in range(n_resolve):
        b = random_load(fp, seed=k)
        x, dt = timed(fp.solve, b)
        ts.append(dt)
        x.destroy()
        b.destroy()
    rec["resolve_all_s"] = ts
    rec["resolve_s"] = float(np.median(ts))

    # numeric refactorization after a new E (same pattern, no symbolic phase)
    ts, set_e = [], []
    factors = [2.0, 0.5, 3.0, 0.25][:n_refactor]
    ev0 = events()
    for fac in factors:
        _, dt_set = timed(fp.set_E, [E_INNER * fac, E_OUTER])
        set_e.append(dt_set)
        comm.Barrier()
        ts.append(comm.allreduce(fp.factorize(), op=MPI.MAX))
    rec["refactor_events"] = delta(ev0, events())  # a symbolic count > 0 would be a bug
    rec["set_E_s"] = float(np.median(set_e))
    rec["refactor_all_s"] = ts
    rec["refactor_s"] = float(np.median(ts))
    # the refactorized solver still solves correctly: check against the analytic solution
    E_last = E_INNER * factors[-1]
    u = fp.solve_forces(f)
    chk = radial_errors(fp, u, CompositeSphere(E_last, NU_INNER, E_OUTER, NU_OUTER,
                                               pressure=PRESSURE))
    rec["refactor_check"] = {"E_inner": E_last,
                             **{k: v["rel_rms_err"] for k, v in chk.items()}}
    u.destroy()
    rec["stats"] = {k: comm.allreduce(v, op=MPI.MAX) for k, v in fp.stats.as_dict().items()}
    rec["peak_rss_mib_max_rank"] = comm.allreduce(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, op=MPI.MAX)
    fp.destroy()
    rec["loadavg_1min_after"] = os.getloadavg()[0]
    return rec


# --- reports --------------------------------------------------------------------------------

def orders(rows: list[dict]) -> dict[str, object]:
    """Observed convergence orders p (error ~ h^p, h ~ dofs^(-1/3)) between successive sizes
    and a least-squares fit over all sizes."""
    out: dict[str, object] = {}
    if len(rows) < 2:
        return out
    n = np.array([r["dofs"] for r in rows], dtype=float)
    for name, _ in SURFACES:
        for key in ("rms_err", "abs_mean_err"):
            e = np.array([r["errors"][name][key] for r in rows])
            pair = [float(-3 * np.log(e[i + 1] / e[i]) / np.log(n[i + 1] / n[i]))
                    for i in range(len(rows) - 1)]
            fit = float(-3 * np.polyfit(np.log(n), np.log(e), 1)[0])
            out[f"{name}.{key}"] = {"successive": pair, "fit": fit}
    return out


def markdown(res: dict) -> str:
    rows = res["sizes"]
    hdr = ["h", "dofs", "mesh s", "assemble s", "factorize s", "(symbolic)", "re-solve s",
           "refactor s", "refac/fac", "fac/re-solve", "inner \\|mean err\\|", "inner RMS err",
           "outer \\|mean err\\|", "outer RMS err"]
    body = []
    t3 = lambda x: f"{x:.3g}"  # noqa: E731
    e2 = lambda x: f"{x:.2e}"  # noqa: E731
    for r in rows:
        ei, eo = r["errors"]["inner_surface"], r["errors"]["outer_surface"]
        body.append([f"{r['h']:g}", r["dofs"], t3(r["mesh_s"]), t3(r["assemble_s"]),
                     t3(r["factorize_s"]), t3(r["factorize_events"]["sym"]["s"]),
                     t3(r["resolve_s"]), t3(r["refactor_s"]),
                     f"{r['refactor_s'] / r['factorize_s']:.2f}",
                     f"{r['factorize_s'] / r['resolve_s']:.0f}", e2(ei["abs_mean_err"]),
                     e2(ei["rms_err"]), e2(eo["abs_mean_err"]), e2(eo["rms_err"])])
    v, m = res["versions"], res["machine"]
    lines = [f"### {res['env']}: {res['ranks']} rank(s), {res['date']}", "",
             f"DOLFINx {v['dolfinx']}, PETSc {v['petsc']}, {v['mpi']}, gmsh {v['gmsh']}, "
             f"Python {v['python']}, numpy {v['numpy']}; {m.get('cpu_model')}, "
             f"{m.get('nproc')} cores, {m.get('mem_total_gib')} GiB; git {res['git_commit']}.",
             ""]
    if rows:
        r0 = rows[-1]
        lines += [f"Floating treatment: {r0['floating_treatment']} ({r0['treatment']}). MUMPS "
                  f"ordering {r0['mumps'].get('ordering')}; (symbolic) = MatLUFactorSym "
                  "seconds inside the first factorization; refactorizations ran "
                  f"{sum(r['refactor_events']['sym']['count'] for r in rows)} symbolic "
                  "phases in total. Times: max over ranks, s; re-solve median of 3, refactor "
                  "median of 2. Errors: radial displacement at the surface vertices minus the "
                  "analytic composite sphere.", ""]
    lines += [markdown_table(hdr, body), ""]
    for f in res.get("failures", []):
        lines += [f"**h = {f['h']:g} failed:** {f['error']}", ""]
    if rows:
        ex = rows[0]["errors"]
        lines.append("Exact u_r: inner {:.6g}, outer {:.6g}. Orders p (error ~ h^p, "
                     "h ~ dofs^-1/3), least-squares over all sizes: ".format(
                         ex["inner_surface"]["exact_u_r"], ex["outer_surface"]["exact_u_r"])
                     + ", ".join(f"{k} {o['fit']:.2f}" for k, o in res["orders"].items()) + ".")
        lines.append("")
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    rows = res["sizes"]
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=120)
    t = np.array([r["factorize_s"] + r["first_solve_s"] for r in rows])
    for (name, R), col in zip(SURFACES, ("C0", "C1")):
        rms = [r["errors"][name]["rms_err"] for r in rows]
        mean = [r["errors"][name]["abs_mean_err"] for r in rows]
        ax.loglog(t, rms, "o-", color=col, label=f"{name} (r = {R}) RMS radial error")
        ax.loglog(t, mean, "s--", color=col, alpha=0.6, ms=4,
                  label=f"{name} |mean radial error|")
    for r, ti in zip(rows, t):
        ax.annotate(f"{r['dofs'] / 1000:.0f}k", (ti, r["errors"]["outer_surface"]["rms_err"]),
                    textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("first factorization + solve [s] (max over ranks)")
    ax.set_ylabel("radial displacement error")
    ax.set_title(f"Two spheres, pressure 1, E ratio 10 — {res['env']}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--sizes", type=float, nargs="+", default=None,
                   help=f"mesh sizes h (default {' '.join(map(str, DEFAULT_SIZES))})")
    p.add_argument("--quick", action="store_true",
                   help=f"CI-sized run: sizes {' '.join(map(str, QUICK_SIZES))}")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out",
                   help="output directory (default benchmarks/out)")
    p.add_argument("--env", default=None, help="name of this environment in the file names")
    p.add_argument("--petsc-option", action="append", default=[], metavar="KEY=VALUE",
                   help="extra PETSc option of the forward KSP, without prefix "
                        "(e.g. mat_mumps_cntl_3=1e-6); repeatable")
    p.add_argument("--floating", default=None,
                   help="ForwardProblem(floating=...) for the floating scene, e.g. 'support' "
                        "or 'null-pivots' (default: the package's default)")
    p.add_argument("--no-warmup", action="store_true",
                   help="skip the coarse warm-up run (JIT compilation then lands in the "
                        "first size's assembly time)")
    args = p.parse_args(argv)
    popts = dict(kv.split("=", 1) for kv in args.petsc_option)
    fp_kwargs: dict[str, object] = {"petsc_options": popts} if popts else {}
    if args.floating:
        fp_kwargs["floating"] = args.floating
    sizes = args.sizes or (QUICK_SIZES if args.quick else DEFAULT_SIZES)
    env = args.env or default_env(with_closest_points=False)
    stem = args.out / f"forward_{env}"

    res = {"benchmark": "forward_two_spheres", "env": env, **machine_info(),
           "problem": {"E_inner": E_INNER, "nu_inner": NU_INNER, "E_outer": E_OUTER,
                       "nu_outer": NU_OUTER, "pressure": PRESSURE, "floating": True,
                       "solver": "mumps", "forward_problem_kwargs": fp_kwargs},
           "sizes": []}
    say(f"forward benchmark {env}: {comm.size} rank(s), sizes {list(sizes)}")
    say(f"  {res['versions']}")
    say(f"  {res['machine']}")
    say(f"  ForwardProblem kwargs {fp_kwargs}, git {res['git_commit']}")
    if not args.no_warmup:  # compile the forms (JIT cache) so the first size is not penalised
        t0 = time.perf_counter()
        run_size(1.0, n_resolve=1, n_refactor=1, fp_kwargs=fp_kwargs)
        res["warmup_s"] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
        say(f"  warm-up (h = 1.0) {res['warmup_s']:.2f} s")
    for h in sizes:
        try:
            r = run_size(h, fp_kwargs=fp_kwargs)
        except femreg_fenicsx.FemregError as e:  # e.g. MUMPS missed null pivots: record, go on
            res.setdefault("failures", []).append({"h": h, "error": f"{type(e).__name__}: {e}"})
            say(f"  h={h:<5} FAILED: {type(e).__name__}: {e}")
            write_json(Path(f"{stem}.json"), res, comm)
            continue
        res["sizes"].append(r)
        res["orders"] = orders(res["sizes"])
        ei, eo = r["errors"]["inner_surface"], r["errors"]["outer_surface"]
        say(f"  h={h:<5} dofs={r['dofs']:>7} mesh={r['mesh_s']:.2f}s assemble="
            f"{r['assemble_s']:.2f}s factorize={r['factorize_s']:.3f}s "
            f"(sym {r['factorize_events']['sym']['s']:.3f}s) "
            f"re-solve={r['resolve_s']:.4f}s refactor={r['refactor_s']:.3f}s | "
            f"rms err inner={ei['rms_err']:.3e} outer={eo['rms_err']:.3e} "
            f"(|mean| {ei['abs_mean_err']:.2e}, {eo['abs_mean_err']:.2e}) "
            f"rss={r['peak_rss_mib_max_rank']:.0f}MiB load={r['loadavg_1min_after']:.1f}")
        write_json(Path(f"{stem}.json"), res, comm)  # after every size: partial results
    res["orders"] = orders(res["sizes"])
    res["loadavg_at_end"] = list(os.getloadavg())
    res["total_s"] = comm.allreduce(time.perf_counter() - T_START, op=MPI.MAX)
    write_results(stem, res, markdown, plot)
    return 0


T_START = time.perf_counter()

if __name__ == "__main__":
    sys.exit(main())
