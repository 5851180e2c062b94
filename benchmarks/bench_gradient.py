#!/usr/bin/env python3
"""Cost of the misfit Φ and its gradient ∇Φ on the two-sphere scene, in solver units.

Issue goal: "(Φ + ∇Φ) ≤ 3 triangular solves on F-changes; ≤ 0.3 factorizations on small
E-changes". For each mesh size h, on the scene with targets made at E_inner = 150 and the
controls at E_inner = 200 with the paper's initial forces (a realistic first iterate):

* one factorization (first: symbolic + numeric; then numeric only, same E) and one
  triangular solve (new right-hand side; median of ``--solves``);
* an F-change (forces × (1 + 1e-3 ξ), ξ standard normal per component) and an E-change
  (E_inner × 1.001): Φ alone and Φ + ∇Φ, each at a fresh x (``rf.evaluate`` caches the last
  x), repeated ``--repeats`` times, medians reported; E-changes with ``reuse="refactor"``
  (numeric refactorization) and ``reuse="krylov"`` (CG preconditioned by the kept
  factorization of K(E_old));
* a breakdown of Φ + ∇Φ: factorization, triangular/Krylov solves (``fp.stats`` deltas),
  the closest-point misfit (``residuals`` wrapped with a timer inside ``reduced``), and the
  rest; plus ``closest_points`` on the deformed surface vertices timed on its own for every
  available backend (scipy always; libigl where ``igl`` imports);
* the paper's approach for the same gradient, one linear solve per parameter
  (du/df_j = K⁺ e_j per force component, du/dE = −K⁺ K_j u per free E): timed on a subset
  (``--paper-subset`` components + the E) and *extrapolated* to all 3·N_force + n_E
  parameters; the subset's components are checked against the adjoint gradient.

Every time is wall clock (``time.perf_counter``), max over ranks. The machine is shared and
noisy (2 cores, other jobs): repeat and read medians; the 1-minute load average is recorded.

Writes ``<out>/gradient_<env>.json``, ``.md`` and ``.png``; ``<env>`` names the stack
(``debian-0.5.2``, ``wheel-0.11.0``) and the closest-point backend in use (``-igl``).

Run::

    PYTHONPATH=. /usr/bin/python3 benchmarks/bench_gradient.py [--quick] [--sizes 0.4 0.22]
    PYTHONPATH=. .venv-wheel/bin/python benchmarks/bench_gradient.py
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # noqa: F401  (first: the PyPI wheel must be initialised before petsc4py)

import argparse
import os
import sys
import time
from pathlib import Path

from mpi4py import MPI

import numpy as np

import femreg_fenicsx.reduced as reduced_mod
from femreg_fenicsx import ForwardProblem, mesh
from femreg_fenicsx.experiments import synthetic_targets
from femreg_fenicsx.misfit import closest_point_backend, closest_points
from femreg_fenicsx.optimizer import initial_forces
from femreg_fenicsx.reduced import ReducedFunctional
from femreg_fenicsx.report import markdown_table, write_json

DEFAULT_SIZES = (0.4, 0.22, 0.16)
QUICK_SIZES = (0.4,)
E_TRUE, E_START = 150.0, 200.0
GOAL_F, GOAL_E = 3.0, 0.3

comm = MPI.COMM_WORLD


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def tmax(dt: float) -> float:
    return comm.allreduce(dt, op=MPI.MAX)


def timed(fn, *args, **kwargs):
    """(result, seconds): fn run from a barrier, the max wall-clock time over ranks."""
    comm.Barrier()
    t0 = time.perf_counter()
    res = fn(*args, **kwargs)
    return res, tmax(time.perf_counter() - t0)


# --- machine ----------------------------------------------------------------------------------

from _machine import default_env, machine_info, rerender, write_results  # noqa: E402  (shared with the other benchmarks)

# --- instrumentation: time spent in the closest-point misfit inside ReducedFunctional ---------

MISFIT = {"s": 0.0, "calls": 0}
_residuals = reduced_mod.residuals


def _timed_residuals(P, target):
    t0 = time.perf_counter()
    out = _residuals(P, target)
    MISFIT["s"] += time.perf_counter() - t0
    MISFIT["calls"] += 1
    return out


reduced_mod.residuals = _timed_residuals


def measure(fn, fp: ForwardProblem) -> dict[str, float]:
    """Run fn() from a barrier; its wall time and the breakdown (max over ranks)."""
    s0 = fp.stats.as_dict()
    m0 = MISFIT["s"]
    comm.Barrier()
    t0 = time.perf_counter()
    fn()
    total = time.perf_counter() - t0
    s1 = fp.stats.as_dict()
    d = {k: s1[k] - s0[k] for k in s1}
    rec = {"total_s": total, "factorize_s": d["factorize_s"], "solve_s": d["solve_s"],
           "krylov_s": d["krylov_s"], "misfit_s": MISFIT["s"] - m0,
           "factorizations": d["factorizations"], "solves": d["solves"],
           "krylov_solves": d["krylov_solves"], "krylov_iterations": d["krylov_iterations"],
           "krylov_fallbacks": d["krylov_fallbacks"]}
    # the Krylov route's preconditioner applications call the KSP directly: they are inside
    # krylov_s, not in solve_s, so the parts do not overlap
    rec["rest_s"] = (total - rec["factorize_s"] - rec["solve_s"] - rec["krylov_s"]
                     - rec["misfit_s"])
    return {k: (tmax(v) if isinstance(v, float) else v) for k, v in rec.items()}


def median_record(recs: list[dict[str, float]]) -> dict[str, float]:
    out = {k: float(np.median([r[k] for r in recs])) for k in recs[0]}
    out["all_total_s"] = [r["total_s"] for r in recs]
    return out


def random_load(fp: ForwardProblem, seed: int):
    f = np.random.default_rng(seed).standard_normal(fp.n_force_controls)
    b = fp.force_vector(f)
    fp.project_rigid(b)
    return b


def surface_points(rf: ReducedFunctional, x: np.ndarray) -> dict[str, np.ndarray]:
    ev = rf.evaluate(x)
    u = ev.u.getArray(readonly=True).reshape(-1, 3)
    return {name: nodes.local_coords() + u[nodes.blocks] for name, nodes in rf.fp.surfaces.items()}


def closest_point_times(rf: ReducedFunctional, x: np.ndarray, reps: int) -> dict[str, object]:
    """closest_points on the deformed surface vertices alone, per backend (median)."""
    pts = surface_points(rf, x)
    out: dict[str, object] = {"points": {k: int(comm.allreduce(len(v), op=MPI.SUM))
                                         for k, v in pts.items()},
                              "target_triangles": {k: int(len(t.triangles))
                                                   for k, t in rf.targets.items()}}
    backends = ["scipy"] + (["libigl"] if closest_point_backend() == "libigl" else [])
    ref = None
    for be in backends:
        ts = []
        for _ in range(reps):
            comm.Barrier()
            t0 = time.perf_counter()
            C = {k: closest_points(P, rf.targets[k], backend=be)[0] for k, P in pts.items()}
            ts.append(tmax(time.perf_counter() - t0))
        out[be] = {"median_s": float(np.median(ts)), "all_s": ts}
        if ref is None:
            ref = C
        else:
            out[be]["max_diff_vs_scipy"] = max(float(np.abs(C[k] - ref[k]).max(initial=0.0))
                                               for k in C)
    return out


# --- the paper's approach: one solve per parameter -------------------------------------------

def per_parameter_gradient(rf: ReducedFunctional, x: np.ndarray, n_sub: int,
                           seed: int = 1) -> dict[str, object]:
    """∂Φ/∂p_j = gᵀ du/dp_j with one solve per parameter, on a subset; extrapolated."""
    fp = rf.fp
    ev = rf.evaluate(x)
    grad = rf.gradient(x)  # the adjoint gradient (factorization current at x)
    g, u = ev.g, ev.u
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(rf.n_F, size=min(n_sub, rf.n_F), replace=False))
    vals, ts = [], []
    for j in idx:
        comm.Barrier()
        t0 = time.perf_counter()
        e = np.zeros(rf.n_F)
        e[j] = 1.0
        b = fp.force_vector(rf.project_forces(e))
        du = fp.solve(b, project=True)
        vals.append(g.dot(du))
        ts.append(tmax(time.perf_counter() - t0))
        b.destroy()
        du.destroy()
    E_vals, E_ts = [], []
    y = fp.K.createVecLeft()
    for j in rf._free:  # noqa: SLF001  (indices of the free subdomains)
        comm.Barrier()
        t0 = time.perf_counter()
        fp.K_j[j].mult(u, y)
        y.scale(-1.0)
        du = fp.solve(y, project=True)
        E_vals.append(g.dot(du))
        E_ts.append(tmax(time.perf_counter() - t0))
        du.destroy()
    y.destroy()
    adj_F = grad[rf.F_slice][idx]
    scale = max(float(np.abs(adj_F).max()), 1e-300)
    n_params = rf.n_F + rf.n_E
    t_param = float(np.median(ts + E_ts))
    return {"subset_force_components": int(len(idx)), "n_E": rf.n_E, "n_force_nodes":
            rf.n_F // 3, "n_params_total": n_params, "per_param_median_s": t_param,
            "subset_s": float(sum(ts) + sum(E_ts)),
            "extrapolated_total_s": t_param * n_params,
            "max_abs_diff_F_rel_to_max": float(np.abs(np.array(vals) - adj_F).max() / scale),
            "E_direct": E_vals, "E_adjoint": grad[rf.E_slice].tolist(),
            "E_rel_diff": [float(abs(a - b) / max(abs(b), 1e-300))
                           for a, b in zip(E_vals, grad[rf.E_slice])]}


# --- one mesh size ------------------------------------------------------------------------------

def run_size(h: float, repeats: int, n_solves: int, n_sub: int, warm: bool = False) -> dict:
    rec: dict[str, object] = {"h": h}
    md, rec["mesh_s"] = timed(mesh.two_spheres, comm, mesh_size=h)
    scene = mesh.two_spheres_scene(E_inner=E_START, mesh_size=h)
    targets, rec["targets_s"] = timed(synthetic_targets, scene, md, E_true={"inner": E_TRUE},
                                      inward=0.75)
    f0 = None
    for reuse in ("refactor", "krylov"):
        fp = ForwardProblem(scene, md, reuse=reuse)
        rf = ReducedFunctional(fp, targets)
        rec["dofs"] = fp.dofs
        rec["n_force_nodes"] = rf.n_F // 3
        rec["surface_vertices"] = {k: int(v.size) for k, v in fp.surfaces.items()}
        if f0 is None:
            f0, rec["initial_forces_s"] = timed(initial_forces, rf)
        x0 = rf.join([E_START], f0)
        fp.set_E(rf.split(x0)[0])
        r: dict[str, object] = {}
        r["factorize_first_s"] = tmax(fp.factorize())
        big = fp.dofs > 100_000  # factorizations cost ~30 s there: fewer repeats
        if reuse == "refactor":
            r["factorize_numeric_s"] = float(np.median([tmax(fp.factorize())
                                                        for _ in range(1 if warm or big else 2)]))
        ts = []
        for k in range(n_solves):
            b = random_load(fp, k)
            xv, dt = timed(fp.solve, b)
            ts.append(dt)
            xv.destroy()
            b.destroy()
        r["solve_s"] = float(np.median(ts))
        r["solve_all_s"] = ts
        rf.value_and_gradient(x0)  # warm (the factorization is current at x0)
        rng = np.random.default_rng(7)
        x = x0.copy()
        if reuse == "refactor":  # F-changes do not depend on the reuse route
            phi, both = [], []
            for _ in range(repeats):
                x = x.copy()
                x[rf.F_slice] *= 1 + 1e-3 * rng.standard_normal(rf.n_F)
                xa = x.copy()
                phi.append(measure(lambda xa=xa, rf=rf: rf(xa), fp))
                x = x.copy()
                x[rf.F_slice] *= 1 + 1e-3 * rng.standard_normal(rf.n_F)
                xb = x.copy()
                both.append(measure(lambda xb=xb, rf=rf: rf.value_and_gradient(xb), fp))
            r["F_change"] = {"phi": median_record(phi), "phi_grad": median_record(both)}
            r["closest_points_alone"] = closest_point_times(rf, x, max(repeats, 3))
            r["paper_per_parameter"] = per_parameter_gradient(rf, x, n_sub)
            # the adjoint gradient alone at a current factorization, for the same comparison
            x = x.copy()
            x[rf.F_slice] *= 1 + 1e-3 * rng.standard_normal(rf.n_F)
            rf(x)
            r["adjoint_gradient_only_s"] = timed(rf.gradient, x)[1]
        phi, both = [], []
        n_E = 1 if warm else (min(repeats, 2) if big else repeats)
        r["E_change_repeats"] = n_E
        for _ in range(n_E):
            x = x.copy()
            x[rf.E_slice] *= 1.001
            xa = x.copy()
            phi.append(measure(lambda xa=xa, rf=rf: rf(xa), fp))
            x = x.copy()
            x[rf.E_slice] *= 1.001
            xb = x.copy()
            both.append(measure(lambda xb=xb, rf=rf: rf.value_and_gradient(xb), fp))
        r["E_change"] = {"phi": median_record(phi), "phi_grad": median_record(both)}
        r["stats"] = fp.stats.as_dict()
        rec[reuse] = r
        fp.destroy()
    ref, kry = rec["refactor"], rec["krylov"]
    fac = ref["factorize_first_s"]
    rec["ratios"] = {
        "F_phi_grad_over_solve": ref["F_change"]["phi_grad"]["total_s"] / ref["solve_s"],
        "F_phi_over_solve": ref["F_change"]["phi"]["total_s"] / ref["solve_s"],
        "F_phi_grad_minus_misfit_over_solve":
            (ref["F_change"]["phi_grad"]["total_s"] - ref["F_change"]["phi_grad"]["misfit_s"])
            / ref["solve_s"],
        "E_refactor_phi_grad_over_fact": ref["E_change"]["phi_grad"]["total_s"] / fac,
        "E_krylov_phi_grad_over_fact": kry["E_change"]["phi_grad"]["total_s"] / fac,
        "E_refactor_phi_grad_over_numeric_fact":
            ref["E_change"]["phi_grad"]["total_s"] / ref["factorize_numeric_s"],
        "E_krylov_phi_grad_over_numeric_fact":
            kry["E_change"]["phi_grad"]["total_s"] / ref["factorize_numeric_s"],
        "paper_extrapolated_over_adjoint_phi_grad":
            ref["paper_per_parameter"]["extrapolated_total_s"]
            / ref["F_change"]["phi_grad"]["total_s"],
    }
    rec["loadavg_1min_after"] = os.getloadavg()[0]
    return rec


# --- reports ----------------------------------------------------------------------------------

def markdown(res: dict) -> str:
    v, m = res["versions"], res["machine"]
    g = lambda x: f"{x:.3g}"  # noqa: E731
    lines = [f"### {res['env']}: {res['ranks']} rank(s), {res['date']}", "",
             f"DOLFINx {v['dolfinx']}, PETSc {v['petsc']}, {v['mpi']}, Python {v['python']}, "
             f"numpy {v['numpy']}, scipy {v.get('scipy')}, libigl {v.get('libigl')}; "
             f"closest points: **{res['closest_point_backend']}**; {m.get('cpu_model')}, "
             f"{m.get('nproc')} cores; load average at start {m['loadavg_at_start'][0]:.1f}; "
             f"git {res['git_commit']}. Medians of {res['repeats']} repeats "
             f"(E-changes above 100k dofs: 2; triangular solve: median of {res['solves']}).", ""]
    if res.get("note"):
        lines += [res["note"], ""]
    hdr = ["h", "dofs", "force nodes", "factorize s", "refactor s", "solve s",
           "F: Φ s", "F: Φ+∇Φ s", "F: (Φ+∇Φ)/solve", "÷ in-situ solve", "of which misfit s",
           "E refactor: Φ+∇Φ s", "/fact", "E krylov: Φ+∇Φ s", "/fact", "CG its/solve"]
    body = []
    for r in res["sizes"]:
        ref, kry, q = r["refactor"], r["krylov"], r["ratios"]
        fg = ref["F_change"]["phi_grad"]
        kp = kry["E_change"]["phi_grad"]
        its = kp["krylov_iterations"] / max(kp["krylov_solves"] + kp["krylov_fallbacks"], 1)
        body.append([f"{r['h']:g}", r["dofs"], r["n_force_nodes"], g(ref["factorize_first_s"]),
                     g(ref["factorize_numeric_s"]), g(ref["solve_s"]),
                     g(ref["F_change"]["phi"]["total_s"]),
                     g(ref["F_change"]["phi_grad"]["total_s"]),
                     f"**{q['F_phi_grad_over_solve']:.1f}**",
                     f"{fg['total_s'] / (fg['solve_s'] / max(fg['solves'], 1)):.1f}",
                     g(ref["F_change"]["phi_grad"]["misfit_s"]),
                     g(ref["E_change"]["phi_grad"]["total_s"]),
                     f"**{q['E_refactor_phi_grad_over_fact']:.2f}**", g(kp["total_s"]),
                     f"**{q['E_krylov_phi_grad_over_fact']:.2f}**", f"{its:.1f}"])
    lines += [markdown_table(hdr, body), ""]
    lines += [f"Goals: F-change (Φ+∇Φ)/solve ≤ {GOAL_F:g}; E-change (Φ+∇Φ)/factorization ≤ "
              f"{GOAL_E:g} (\"/fact\" divides by the first, symbolic + numeric, "
              "factorization; \"÷ in-situ solve\" divides by the mean triangular solve inside "
              "the same Φ+∇Φ calls, which is less exposed to load swings than the separately "
              "timed solve).", ""]
    hdr = ["h", "case", "total s", "factorize s", "solves s", "Krylov s", "misfit s",
           "rest s", "factorizations", "solves", "CG its"]
    body = []
    for r in res["sizes"]:
        for label, rr in (("F-change Φ+∇Φ", r["refactor"]["F_change"]["phi_grad"]),
                          ("E-change Φ+∇Φ refactor", r["refactor"]["E_change"]["phi_grad"]),
                          ("E-change Φ+∇Φ krylov", r["krylov"]["E_change"]["phi_grad"])):
            body.append([f"{r['h']:g}", label, g(rr["total_s"]), g(rr["factorize_s"]),
                         g(rr["solve_s"]), g(rr["krylov_s"]), g(rr["misfit_s"]),
                         g(rr["rest_s"]), f"{rr['factorizations']:g}", f"{rr['solves']:g}",
                         f"{rr['krylov_iterations']:g}"])
    lines += ["Breakdown (medians; \"solves s\" are triangular solves outside the Krylov "
              "route, whose own preconditioner solves are inside \"Krylov s\"):", "",
              markdown_table(hdr, body), ""]
    hdr = ["h", "surface points", "target triangles", "scipy s", "libigl s",
           "misfit in Φ+∇Φ s", "solve s"]
    body = []
    for r in res["sizes"]:
        c = r["refactor"]["closest_points_alone"]
        body.append([f"{r['h']:g}", sum(c["points"].values()),
                     sum(c["target_triangles"].values()), g(c["scipy"]["median_s"]),
                     g(c["libigl"]["median_s"]) if "libigl" in c else "n/a",
                     g(r["refactor"]["F_change"]["phi_grad"]["misfit_s"]),
                     g(r["refactor"]["solve_s"])])
    lines += ["Closest points on the deformed surface vertices, alone:", "",
              markdown_table(hdr, body), ""]
    hdr = ["h", "parameters", "subset", "s per parameter", "extrapolated s",
           "adjoint Φ+∇Φ s", "ratio", "max \\|Δ\\| / max \\|∂Φ/∂f\\|", "∂Φ/∂E rel. diff"]
    body = []
    for r in res["sizes"]:
        p = r["refactor"]["paper_per_parameter"]
        body.append([f"{r['h']:g}", p["n_params_total"],
                     f"{p['subset_force_components']} F + {p['n_E']} E",
                     g(p["per_param_median_s"]), g(p["extrapolated_total_s"]),
                     g(r["refactor"]["F_change"]["phi_grad"]["total_s"]),
                     f"{r['ratios']['paper_extrapolated_over_adjoint_phi_grad']:.0f}×",
                     f"{p['max_abs_diff_F_rel_to_max']:.1e}",
                     ", ".join(f"{d:.1e}" for d in p["E_rel_diff"])])
    lines += ["The paper's approach (one solve per parameter), timed on the subset and "
              "**extrapolated** to all 3·N_force + n_E parameters:", "",
              markdown_table(hdr, body), ""]
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    rows = res["sizes"]
    n = np.array([r["dofs"] for r in rows], dtype=float)
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.4), dpi=110)
    q = lambda key: [r["ratios"][key] for r in rows]  # noqa: E731
    ax[0].semilogx(n, q("F_phi_grad_over_solve"), "o-", label="Φ+∇Φ")
    ax[0].semilogx(n, q("F_phi_over_solve"), "s--", label="Φ alone")
    ax[0].semilogx(n, q("F_phi_grad_minus_misfit_over_solve"), "^:",
                   label="Φ+∇Φ without closest points")
    ax[0].axhline(GOAL_F, color="k", lw=0.8, ls="--", label=f"goal {GOAL_F:g}")
    ax[0].set_ylabel("time / one triangular solve")
    ax[0].set_title("F-change (f × (1 + 1e-3 ξ))", fontsize=9)
    ax[1].semilogx(n, q("E_refactor_phi_grad_over_fact"), "o-", label="refactor")
    ax[1].semilogx(n, q("E_krylov_phi_grad_over_fact"), "s-", label="krylov")
    ax[1].axhline(GOAL_E, color="k", lw=0.8, ls="--", label=f"goal {GOAL_E:g}")
    ax[1].set_ylabel("Φ+∇Φ time / one factorization")
    ax[1].set_title("E-change (E × 1.001)", fontsize=9)
    adj = [r["refactor"]["F_change"]["phi_grad"]["total_s"] for r in rows]
    pap = [r["refactor"]["paper_per_parameter"]["extrapolated_total_s"] for r in rows]
    ax[2].loglog(n, adj, "o-", label="adjoint Φ+∇Φ (measured)")
    ax[2].loglog(n, pap, "s--", label="one solve per parameter (extrapolated)")
    ax[2].set_ylabel("seconds")
    ax[2].set_title("gradient cost", fontsize=9)
    for a in ax:
        a.set_xlabel("dofs")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(f"Two spheres — {res['env']} ({res['closest_point_backend']} closest points)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--sizes", type=float, nargs="+", default=None,
                   help=f"mesh sizes h (default {' '.join(map(str, DEFAULT_SIZES))})")
    p.add_argument("--quick", action="store_true",
                   help=f"CI-sized run: sizes {' '.join(map(str, QUICK_SIZES))}")
    p.add_argument("--repeats", type=int, default=None, help="repeats per timing (default 5, "
                   "3 with --quick; at most 2 E-changes above 100k dofs)")
    p.add_argument("--solves", type=int, default=7, help="triangular solves timed")
    p.add_argument("--paper-subset", type=int, default=50,
                   help="force components timed for the per-parameter approach")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out",
                   help="output directory (default benchmarks/out)")
    p.add_argument("--env", default=None, help="name of this environment in the file names")
    p.add_argument("--report-only", action="store_true",
                   help="only re-render .md/.png from an existing JSON")
    args = p.parse_args(argv)
    sizes = args.sizes or (QUICK_SIZES if args.quick else DEFAULT_SIZES)
    repeats = args.repeats or (3 if args.quick else 5)
    env = args.env or default_env()
    stem = args.out / f"gradient_{env}"
    if args.report_only:
        rerender(stem, markdown, plot)
        return 0
    res = {"benchmark": "gradient_two_spheres", "env": env, **machine_info(),
           "problem": {"E_true_inner": E_TRUE, "E_start_inner": E_START, "E_outer": 10.0,
                       "inward": 0.75, "targets": "same mesh", "solver": "mumps"},
           "repeats": repeats, "solves": args.solves, "sizes": []}
    say(f"gradient benchmark {env}: sizes {list(sizes)}, backend {closest_point_backend()}")
    t0 = time.perf_counter()
    run_size(1.0, 1, 2, 5, warm=True)  # JIT compile, first-call overheads
    res["warmup_s"] = tmax(time.perf_counter() - t0)
    for h in sizes:
        r = run_size(h, repeats, args.solves, args.paper_subset)
        res["sizes"].append(r)
        q = r["ratios"]
        say(f"  h={h:<5} dofs={r['dofs']:>7} fact={r['refactor']['factorize_first_s']:.3f}s "
            f"solve={r['refactor']['solve_s']:.4f}s | F: (Φ+∇Φ)/solve="
            f"{q['F_phi_grad_over_solve']:.2f} (misfit "
            f"{r['refactor']['F_change']['phi_grad']['misfit_s']:.4f}s) | E: refactor "
            f"{q['E_refactor_phi_grad_over_fact']:.3f} krylov {q['E_krylov_phi_grad_over_fact']:.3f}"
            f" fact | paper/adjoint {q['paper_extrapolated_over_adjoint_phi_grad']:.0f}× "
            f"load {r['loadavg_1min_after']:.1f}")
        write_json(Path(f"{stem}.json"), res, comm)
    res["loadavg_at_end"] = list(os.getloadavg())
    res["total_s"] = tmax(time.perf_counter() - T_START)
    write_results(stem, res, markdown, plot)
    return 0


T_START = time.perf_counter()

if __name__ == "__main__":
    sys.exit(main())
