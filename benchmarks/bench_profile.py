#!/usr/bin/env python3
"""Where an estimate's time goes (issue 13's hot-path profile), and what the kept-
factorization CG's refactorization budget saves.

One Table 1 case (two spheres, same-mesh targets from true E, the defaults: joint mode,
nodal forces, MUMPS LU, ``reuse="krylov"``) estimated under cProfile, once per variant of
``krylov_refactor_budget`` (default: none and 60, the new default), in one process so the
variants are compared side by side. The time is split

* by phase (wall clock, max over ranks): set-up (mesh, targets, forward problem), up to
  iteration 0 (first factorization, initial forces, the Dirichlet-to-Neumann map), the
  iterations, and after the stop (the nodal-force uncertainty, result);
* by part, over the whole estimate: factorizations, direct solves with K, CG on the kept
  factorization (its triangular solves included), Dirichlet-to-Neumann solves (the solver
  counters of ``fp.stats``); the closest-point queries, the gradient's sensitivity products
  and the force ↔ dof maps (cProfile cumulative times of ``misfit.closest_points``,
  ``ForwardProblem.sensitivities`` and ``nodes``' maps); the rest is everything else
  (Python, assembly of loads, L-BFGS-B, bookkeeping).

Writes ``<out>/profile_<env>.json``, ``.md`` and ``.png``. Under ``mpirun -n 2`` the env tag
ends in ``-np2``; with both files present the markdown adds the 2-rank speedup per part.
With ``OPENBLAS_NUM_THREADS`` above 1 (one rank using both cores through threaded BLAS: the
fair serial baseline of a 2-rank run) it ends in ``-blas<n>``.

Run::

    PYTHONPATH=. OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_profile.py [--quick]
    OPENBLAS_NUM_THREADS=1 mpirun -n 2 .venv/bin/python benchmarks/bench_profile.py
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # noqa: F401  (first: the PyPI wheel must be initialised before petsc4py)

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from pathlib import Path

from mpi4py import MPI

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import default_env, machine_info, rerender, write_results  # noqa: E402

from femreg_fenicsx import mesh  # noqa: E402
from femreg_fenicsx.experiments import synthetic_targets  # noqa: E402
from femreg_fenicsx.forward import ForwardProblem  # noqa: E402
from femreg_fenicsx.optimizer import EstimateOptions, estimate  # noqa: E402
from femreg_fenicsx.reduced import ReducedFunctional  # noqa: E402
from femreg_fenicsx.report import markdown_table  # noqa: E402

comm = MPI.COMM_WORLD
HERE = Path(__file__).resolve().parent
#: cProfile entries (file suffix, function) summed into a part (cumulative seconds)
PROFILED = {
    "closest points": [("misfit.py", "closest_points")],
    "sensitivities": [("forward.py", "sensitivities")],
    "force ↔ dof maps": [("nodes.py", "values_of"), ("nodes.py", "scatter_into")],
}
PARTS = ("factorizations", "direct solves (K)", "kept-factorization CG",
         "Dirichlet-to-Neumann solves", *PROFILED, "rest")


def tmax(v: float) -> float:
    return comm.allreduce(float(v), op=MPI.MAX)


def _cumulative(stats: pstats.Stats, entries: list[tuple[str, str]]) -> float:
    total = 0.0
    for (file, _, func), (_, _, _, ct, _) in stats.stats.items():  # type: ignore[attr-defined]
        if any(file.endswith(f) and func == fn for f, fn in entries):
            total += ct
    return total


def run_case(md, h: float, true_E: float, initial_E: float, budget: int | None,
             solver: str = "mumps") -> dict:
    t0 = time.perf_counter()
    scene = mesh.two_spheres_scene(E_inner=initial_E, mesh_size=h)
    targets = synthetic_targets(scene, md, E_true={"inner": true_E}, inward=0.75)
    fp = ForwardProblem(scene, md, reuse="krylov", krylov_refactor_budget=budget, solver=solver)
    rf = ReducedFunctional(fp, targets)
    t_setup = time.perf_counter() - t0
    marks: list[tuple[float, dict]] = []

    def on_iteration(_r: dict) -> None:
        marks.append((time.perf_counter(), dict(fp.stats.as_dict())))

    prof = cProfile.Profile()
    t1 = time.perf_counter()
    prof.enable()
    res = estimate(rf, EstimateOptions(), on_iteration=on_iteration)
    prof.disable()
    t_end = time.perf_counter()
    st = fp.stats.as_dict()
    pst = pstats.Stats(prof)
    total = t_end - t1
    parts = {"factorizations": st["factorize_s"], "direct solves (K)": st["solve_s"],
             "kept-factorization CG": st["krylov_s"],
             "Dirichlet-to-Neumann solves": st["dtn_solve_s"]}
    parts.update({k: _cumulative(pst, v) for k, v in PROFILED.items()})
    parts = {k: tmax(v) for k, v in parts.items()}
    total = tmax(total)
    parts["rest"] = max(total - sum(parts.values()), 0.0)
    first, last = marks[0], marks[-1]
    it_stats = {k: last[1][k] - first[1][k] for k in ("krylov_solves", "krylov_iterations",
                                                      "factorizations", "solves_total")}
    out = {"budget": budget, "dofs": fp.dofs, "E": res.E["inner"],
           "rel_error": res.E["inner"] / true_E - 1, "iterations": res.iterations,
           "reason": res.reason, "warnings": res.warnings,
           "phases": {"set-up": tmax(t_setup), "to iteration 0": tmax(first[0] - t1),
                      "iterations": tmax(last[0] - first[0]),
                      "after the stop": tmax(t_end - last[0])},
           "estimate_s": total, "parts": parts,
           "stats": dict(st), "iteration_stats": it_stats}
    fp.destroy()
    return out


def markdown(res: dict) -> str:
    m = res["machine"]
    lines = [f"# Where an estimate's time goes ({res['env']})", "",
             f"Table 1 case true E = {res['true_E']:g} from {res['initial_E']:g}, mesh size "
             f"{res['mesh_size']}, {res['runs'][0]['dofs']} dofs, {m['ranks']} rank(s), "
             f"{res.get('solver', 'mumps')}; "
             f"{m['machine'].get('cpu_model')}, git {m.get('git_commit')}, {m['date']}; "
             "seconds are wall clock, max over ranks.", ""]
    hdr = ["refactorization budget", "iterations", "error", "CG iterations in the iterations",
           "factorizations in the iterations", *res["runs"][0]["phases"], "estimate"]
    body = []
    for r in res["runs"]:
        s = r["iteration_stats"]
        body.append([str(r["budget"]), str(r["iterations"]), f"{100 * r['rel_error']:+.4f} %",
                     str(s["krylov_iterations"]), str(s["factorizations"]),
                     *[f"{v:.1f}" for v in r["phases"].values()], f"{r['estimate_s']:.1f}"])
    lines += [markdown_table(hdr, body), ""]
    hdr = ["part", *[f"budget {r['budget']} (s)" for r in res["runs"]],
           *[f"share, budget {r['budget']}" for r in res["runs"]]]
    body = [[p, *[f"{r['parts'][p]:.2f}" for r in res["runs"]],
             *[f"{100 * r['parts'][p] / r['estimate_s']:.1f} %" for r in res["runs"]]]
            for p in PARTS]
    lines += ["Parts of the estimate (from iteration 0's preparation to the result):", "",
              markdown_table(hdr, body), ""]
    other = res.get("other_ranks")
    if other:
        hdr = ["part or phase", f"speedup, {other['ranks']} ranks over 1 (budget "
               f"{other['budget']})"]
        lines += [markdown_table(hdr, [[k, f"{v:.2f}"] for k, v in other["speedups"].items()]),
                  ""]
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    runs = res["runs"]
    fig, ax = plt.subplots(figsize=(9.5, 3.6))
    left = np.zeros(len(runs))
    for p in PARTS:
        v = np.array([r["parts"][p] for r in runs])
        ax.barh(range(len(runs)), v, left=left, label=p)
        left += v
    ax.set_yticks(range(len(runs)), [f"budget {r['budget']}" for r in runs])
    ax.set_xlabel("seconds (estimate, wall clock)")
    m = res["machine"]
    ax.set_title(f"{runs[0]['dofs']} dofs, {m['ranks']} rank(s), {res['env']}, "
                 f"git {m.get('git_commit')}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mesh-size", type=float, default=0.25)
    p.add_argument("--quick", action="store_true", help="mesh size 0.6 (CI)")
    p.add_argument("--true-E", type=float, default=100.0)
    p.add_argument("--initial-E", type=float, default=200.0)
    p.add_argument("--budgets", default="none,60",
                   help="comma-separated krylov_refactor_budget values ('none': no limit)")
    p.add_argument("--solver", default="mumps", choices=["mumps", "mumps-cholesky"],
                   help="K's direct solver (file tag -cholesky for LDLᵀ)")
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args()
    env = default_env()
    if args.solver == "mumps-cholesky":
        env += "-cholesky"
    blas = os.environ.get("OPENBLAS_NUM_THREADS", "")
    if blas not in ("", "1"):  # threaded BLAS (the fair 1-rank baseline on 2 cores)
        env += f"-blas{blas}"
    stem = args.out / f"profile_{env}"
    if args.report_only:
        rerender(stem, markdown, plot)
        return
    h = 0.6 if args.quick else args.mesh_size
    budgets = [None if b.strip().lower() == "none" else int(b) for b in args.budgets.split(",")]
    md = mesh.two_spheres(comm, mesh_size=h)
    runs = [run_case(md, h, args.true_E, args.initial_E, b, args.solver) for b in budgets]
    res = {"env": env, "machine": machine_info(), "mesh_size": h, "solver": args.solver,
           "openblas_threads": blas or None,
           "true_E": args.true_E,
           "initial_E": args.initial_E, "runs": runs}
    # the 1-rank file beside a several-rank run: speedup per part of the last variant
    if comm.size > 1:
        serial = args.out / f"profile_{env.replace(f'-np{comm.size}', '')}.json"
        if serial.is_file():
            ser = json.loads(serial.read_text())
            a = next((r for r in ser["runs"] if r["budget"] == runs[-1]["budget"]
                      and r["dofs"] == runs[-1]["dofs"]), None)
            if a is not None:
                sp = {k: a["parts"][k] / v for k, v in runs[-1]["parts"].items() if v > 0}
                sp.update({k: a["phases"][k] / v for k, v in runs[-1]["phases"].items()
                           if v > 0})
                sp["whole estimate"] = a["estimate_s"] / runs[-1]["estimate_s"]
                res["other_ranks"] = {"ranks": comm.size, "budget": runs[-1]["budget"],
                                      "speedups": sp}
    args.out.mkdir(parents=True, exist_ok=True)
    write_results(stem, res, markdown, plot)


if __name__ == "__main__":
    main()
