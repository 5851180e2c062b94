#!/usr/bin/env python3
"""Accuracy against cost of P1, P2 and mixed P2-P1 (u–p), straight and curved cells.

Issue 10: the discretizations on straight and curved (ten-node) tetrahedra.

Part ``table``: the paper's nine Table 1 cases (outer E = 10, inward displacement 0.75,
joint mode, default options) with **analytic targets** — the exact deformed spheres of the
composite-sphere solution (``table1_case(..., targets="analytic")``): no inverse crime, so
the error of the recovered inner E is the finite-element model's alone. For each
configuration (element, geometry order, mesh size h) it records the dofs, every case's
recovered E and relative error, the largest \\|error\\|, iterations, factorizations and the
seconds: mesh (gmsh + distribution, once per configuration) plus each case's
``table1_case`` (targets, forward-problem set-up, ``estimate``). "Total seconds" is their
sum: the time to solution of all nine cases. The report names, from the data, the fastest
configuration with every case within 0.5 % and compares it with the fastest P1
configuration with every case within 1 % (the goal: faster).

Part ``locking``: the thick hollow sphere (a = 1, b = 2, E = 10) under internal pressure 1
(``mesh.hollow_sphere_scene``, floating) against Lamé (``analytic.HollowSphere``, exact for
any ν < 0.5): relative error of the mean radial displacement of the outer wall's vertices
for ν = 0.3 … 0.4999, per element, geometry order and mesh size.

Before timing, a warm-up at h = 1.2 compiles the forms of every (element, geometry) pair
(JIT; not counted). Wall-clock times on a shared 2-core machine: the 1-minute load average
is recorded with every configuration; read the seconds as ±30 %.

Writes ``<out>/discretization_<env>.json`` after every configuration (JSON only, so a long
run keeps what finished; ``--resume`` continues it), then ``.json``, ``.md`` and ``.png``;
refuses to replace an earlier result without ``--overwrite``.

Run::

    OPENBLAS_NUM_THREADS=1 nice -n 19 .venv/bin/python benchmarks/bench_discretization.py --quick
    OPENBLAS_NUM_THREADS=1 nice -n 19 .venv/bin/python benchmarks/bench_discretization.py
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # noqa: F401  (first: the PyPI wheel must be initialised before petsc4py)

import argparse
import datetime
import json
import logging
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from mpi4py import MPI
from petsc4py import PETSc

import numpy as np

from femreg_fenicsx import FemregError, ForwardProblem, mesh
from femreg_fenicsx.analytic import HollowSphere
from femreg_fenicsx.exceptions import LockingWarning
from femreg_fenicsx.experiments import PAPER_TABLE1, table1_case
from femreg_fenicsx.optimizer import EstimateOptions
from femreg_fenicsx.report import markdown_table, write_json

from _machine import default_env, git_dirty, machine_info, write_results  # shared with the other benchmarks

comm = MPI.COMM_WORLD
GOAL, P1_BAR = 0.005, 0.01          # every case within 0.5 %, against P1's time for 1 %
ELEMENTS = ("P1", "P2", "P2-P1")
GEOMETRY = {1: "straight", 2: "curved"}
MARKERS = {"P1": "o", "P2": "s", "P2-P1": "^"}
COLORS = {("P1", 1): "C0", ("P1", 2): "C9", ("P2", 1): "C1", ("P2", 2): "C3",
          ("P2-P1", 1): "C2", ("P2-P1", 2): "C4"}
HOLLOW = {"a": 1.0, "b": 2.0, "E": 10.0, "p_i": 1.0}
NUS = (0.3, 0.45, 0.49, 0.499, 0.4999)

# mesh sizes by (element, geometry order). Full grid: P1 at 0.2 (~2 × 20 min) does not fit
# the run's ~50 min, nor P1 on curved cells at 0.25 (there the kept-factorization CG never
# converges and every E change refactorizes: ~40 factorizations a case); P2 and P2-P1 also
# at 1.0, to place their 0.5 % crossing.
FULL = {("P1", 1): (0.5, 0.34, 0.25), ("P1", 2): (0.5, 0.34),
        ("P2", 1): (1.0, 0.8, 0.5), ("P2", 2): (1.0, 0.8, 0.5),
        ("P2-P1", 1): (1.0, 0.8, 0.5), ("P2-P1", 2): (1.0, 0.8, 0.5)}
QUICK = {("P1", 1): (0.8, 0.5), ("P1", 2): (0.8, 0.5), ("P2", 1): (0.8,), ("P2", 2): (0.8,)}
FULL_HOLLOW, QUICK_HOLLOW = (0.35, 0.25), (0.5,)


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def tmax(dt: float) -> float:
    return comm.allreduce(dt, op=MPI.MAX)


def stamp() -> dict[str, object]:
    return {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "loadavg": list(os.getloadavg())}


def key(el: str, go: int, h: float) -> str:
    return f"{el}/{GEOMETRY[go]}/h{h:g}"


def label(c: dict[str, Any]) -> str:
    return f"{c['element']} {GEOMETRY[c['geometry_order']]}"


# --- part table: Table 1 on analytic targets ----------------------------------------------------

def two_spheres_mesh(h: float, go: int) -> mesh.MeshData:
    """The mesh ``table1(..., geometry_order=go)`` estimates on (radii 3 and 3.75)."""
    return mesh.build("two_spheres", comm, mesh_size=h, inner_radius=3.0, outer_radius=3.75,
                      geometry_order=go)


def warm_up(pairs: list[tuple[str, int]]) -> float:
    """One short case per (element, geometry order) at h = 1.2: JIT-compiles the forms."""
    t0 = time.perf_counter()
    opt_log = logging.getLogger("femreg_fenicsx.optimizer")
    level = opt_log.level
    opt_log.setLevel(logging.ERROR)  # two iterations: "stopped on max_iterations" is expected
    for el, go in pairs:
        md = two_spheres_mesh(1.2, go)
        try:
            _, _, rf = table1_case(md, true_E=50.0, initial_E=100.0, mesh_size=1.2,
                                   targets="analytic", discretization=el, geometry_order=go,
                                   options=EstimateOptions(max_iterations=2))
            rf.fp.destroy()
        except (FemregError, PETSc.Error) as err:  # only compilation matters here
            say(f"  warm-up {el} {GEOMETRY[go]}: {type(err).__name__}: {err}")
    opt_log.setLevel(level)
    return tmax(time.perf_counter() - t0)


def summarize(c: dict[str, Any]) -> None:
    ok = [r for r in c["rows"] if "failed" not in r]
    errs = [abs(r["rel_error"]) for r in ok]
    c["failed"] = len(c["rows"]) - len(ok)
    c["max_abs_error"] = float(max(errs)) if errs and not c["failed"] else None
    c["mean_abs_error"] = float(np.mean(errs)) if errs else None
    c["cases_seconds"] = float(sum(r["seconds"] for r in c["rows"]))
    c["total_seconds"] = c["mesh_s"] + c["cases_seconds"]
    c["iterations"] = int(sum(r.get("iterations", 0) for r in ok))
    c["factorizations"] = int(sum(r.get("factorizations", 0) for r in ok))
    c["factorize_s"] = float(sum(r.get("factorize_s", 0.0) for r in ok))


def run_config(el: str, go: int, h: float, cases: list[tuple[float, float]],
               save) -> dict[str, Any]:
    c: dict[str, Any] = {"key": key(el, go, h), "element": el, "geometry_order": go, "h": h,
                         "cases": [list(x) for x in cases], "start": stamp(), "rows": []}
    t0 = time.perf_counter()
    md = two_spheres_mesh(h, go)
    c["mesh_s"] = tmax(time.perf_counter() - t0)
    for Et, E0 in cases:
        t1 = time.perf_counter()
        try:
            rec, _res, rf = table1_case(md, true_E=Et, initial_E=E0, mesh_size=h,
                                        targets="analytic", discretization=el,
                                        geometry_order=go)
            rf.fp.destroy()
            rec["seconds"] = tmax(rec["seconds"])
            c["dofs"] = rec["dofs"]
            say(f"    true E {Et:g}: {rec['recovered_E']:.4f} ({100 * rec['rel_error']:+.4f} %) "
                f"{rec['iterations']} its, {rec['factorizations']} factorizations, "
                f"{rec['seconds']:.1f} s ({rec['reason']})")
        except (FemregError, PETSc.Error) as err:  # recorded, not fatal
            rec = {"true_E": Et, "initial_E": E0, "seconds": tmax(time.perf_counter() - t1),
                   "failed": f"{type(err).__name__}: {err}"}
            say(f"    true E {Et:g}: FAILED {rec['failed']}")
        rec["loadavg_after"] = os.getloadavg()[0]
        c["rows"].append(rec)
        summarize(c)
        save(c)
    c["end"] = stamp()
    summarize(c)
    return c


def observed_orders(configs: list[dict[str, Any]]) -> None:
    """Per (element, geometry), log(max err ratio) / log(h ratio) against the next coarser h."""
    for el in ELEMENTS:
        for go in GEOMETRY:
            cs = sorted((c for c in configs if c["element"] == el and c["geometry_order"] == go),
                        key=lambda c: -c["h"])
            prev = None
            for c in cs:
                c["order_vs_coarser"] = None
                e = c.get("max_abs_error")
                if prev is not None and e and prev.get("max_abs_error"):
                    c["order_vs_coarser"] = (math.log(prev["max_abs_error"] / e)
                                             / math.log(prev["h"] / c["h"]))
                prev = c


def verdict(configs: list[dict[str, Any]]) -> dict[str, Any]:
    """The fastest configuration with every case within GOAL, the fastest P1 one within
    P1_BAR, and whether the first beats the second (from the data)."""
    done = [c for c in configs if c.get("max_abs_error") is not None
            and len(c["rows"]) == len(c["cases"])]
    at_goal = sorted((c for c in done if c["max_abs_error"] <= GOAL),
                     key=lambda c: c["total_seconds"])
    p1 = [c for c in done if c["element"] == "P1"]
    p1_bar = sorted((c for c in p1 if c["max_abs_error"] <= P1_BAR),
                    key=lambda c: c["total_seconds"])
    out: dict[str, Any] = {"goal": GOAL, "p1_bar": P1_BAR,
                           "fastest_at_goal": at_goal[0]["key"] if at_goal else None,
                           "fastest_p1_at_bar": p1_bar[0]["key"] if p1_bar else None,
                           "p1_at_goal": [c["key"] for c in p1 if c["max_abs_error"] <= GOAL]}
    if at_goal:
        out["fastest_at_goal_s"] = at_goal[0]["total_seconds"]
        best_other = [c for c in at_goal if c["element"] != at_goal[0]["element"]]
        if best_other:
            out["runner_up_other_element"] = best_other[0]["key"]
            out["runner_up_other_element_s"] = best_other[0]["total_seconds"]
    if p1_bar:
        out["fastest_p1_at_bar_s"] = p1_bar[0]["total_seconds"]
    elif p1:
        slowest = max(p1, key=lambda c: c["total_seconds"])
        out["p1_lower_bound_s"] = slowest["total_seconds"]
        out["p1_lower_bound_key"] = slowest["key"]
        out["p1_lower_bound_error"] = slowest["max_abs_error"]
    if at_goal and p1_bar:
        out["speedup"] = p1_bar[0]["total_seconds"] / at_goal[0]["total_seconds"]
        out["goal_met"] = out["speedup"] > 1
    elif at_goal and p1:
        out["goal_met"] = at_goal[0]["total_seconds"] < out["p1_lower_bound_s"]
        out["speedup_at_least"] = out["p1_lower_bound_s"] / at_goal[0]["total_seconds"]
    else:
        out["goal_met"] = False if not at_goal else None
    return out


# --- part locking: the hollow sphere ------------------------------------------------------------

def hollow_error(fp: ForwardProblem, u: PETSc.Vec, exact: HollowSphere, wall: str) -> float:
    """Relative error of the mean radial displacement of a wall's vertices."""
    X = fp.surfaces[wall].coords
    d = fp.surface_displacement(u, wall)
    r = np.linalg.norm(X, axis=1)
    num = comm.allreduce(float(np.sum(np.sum(d * X, axis=1) / r)), op=MPI.SUM)
    den = comm.allreduce(float(np.sum(exact.radial_displacement(r))), op=MPI.SUM)
    return num / den - 1.0


def run_locking(sizes: tuple[float, ...], geometry: tuple[int, ...],
                elements: tuple[str, ...], save) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for h in sizes:
        for go in geometry:
            t0 = time.perf_counter()
            md = mesh.build("hollow_sphere", comm, mesh_size=h, inner_radius=HOLLOW["a"],
                            outer_radius=HOLLOW["b"], geometry_order=go)
            mesh_s = tmax(time.perf_counter() - t0)
            for el in elements:
                row: dict[str, Any] = {"element": el, "geometry_order": go, "h": h,
                                       "mesh_s": mesh_s, "nu": [], "outer_error": [],
                                       "inner_error": [], "seconds": [], "start": stamp()}
                for nu in NUS:
                    t1 = time.perf_counter()
                    exact = HollowSphere(nu=nu, **HOLLOW)
                    scene = mesh.hollow_sphere_scene(E=HOLLOW["E"], nu=nu, mesh_size=h,
                                                     inner_radius=HOLLOW["a"],
                                                     outer_radius=HOLLOW["b"]) \
                        .replace(discretization=el)
                    try:
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore", LockingWarning)
                            fp = ForwardProblem(scene, md)
                        u = fp.solve_forces(fp.pressure_forces(HOLLOW["p_i"],
                                                               boundaries=["inner_wall"]))
                        eo = hollow_error(fp, u, exact, "outer_wall")
                        ei = hollow_error(fp, u, exact, "inner_wall")
                        row["dofs"] = fp.dofs
                        u.destroy()
                        fp.destroy()
                    except (FemregError, PETSc.Error) as err:
                        row.setdefault("failures", {})[str(nu)] = f"{type(err).__name__}: {err}"
                        eo = ei = None
                    row["nu"].append(nu)
                    row["outer_error"].append(eo)
                    row["inner_error"].append(ei)
                    row["seconds"].append(tmax(time.perf_counter() - t1))
                errs = " ".join("fail" if e is None else f"{100 * e:+.3f}%"
                                for e in row["outer_error"])
                say(f"  hollow {el:5s} {GEOMETRY[go]:8s} h {h:g} ({row.get('dofs')} dofs): "
                    f"outer-wall error {errs}")
                rows.append(row)
                save(rows)
    return rows


# --- report -----------------------------------------------------------------------------------

def _pct(e: float | None, digits: int = 3) -> str:
    return "–" if e is None else f"{100 * e:.{digits}f} %"


def _spct(e: float | None, digits: int = 3) -> str:
    return "–" if e is None else f"{100 * e:+.{digits}f}"


def markdown(res: dict[str, Any]) -> str:
    v, m = res["versions"], res["machine"]
    lines = [f"### {res['env']}: {res['ranks']} rank(s){' (quick)' if res['quick'] else ''}", "",
             f"DOLFINx {v['dolfinx']}, PETSc {v['petsc']}, Python {v['python']}, numpy "
             f"{v['numpy']}; {m.get('cpu_model')}, {m.get('nproc')} cores; git "
             f"{res['git_commit']}; OPENBLAS_NUM_THREADS={res['openblas_num_threads']}; "
             f"{res['date']}; warm-up {res.get('warmup_s', 0):.0f} s (not counted). Shared "
             "machine: the 1-minute load is given per configuration.", ""]
    if res.get("git_status_at_start"):
        lines += [f"Uncommitted package files at start: {', '.join(res['git_status_at_start'])}.",
                  ""]
    if res.get("code_note"):
        lines += [res["code_note"], ""]
    T = res.get("table")
    if T:
        cfgs = T["configs"]
        lines += [f"**Table 1 on analytic targets** (exact deformed spheres: no inverse crime), "
                  f"{len(T['cases'])} cases, joint mode, reuse krylov, MUMPS. Seconds = mesh + "
                  "Σ cases (targets, set-up, estimate). Order = log(max-error ratio) / log(h "
                  "ratio) against the next coarser h of the same element and geometry.", ""]
        hdr = ["element", "geometry", "h", "dofs", "max \\|error\\|", "mean \\|error\\|",
               "order", "total s", "mesh s", "iterations", "factorizations", "load",
               "≤ 0.5 %", "≤ 1 %"]
        body = []
        for c in cfgs:
            e = c.get("max_abs_error")
            o = c.get("order_vs_coarser")
            body.append([c["element"], GEOMETRY[c["geometry_order"]], f"{c['h']:g}",
                         c.get("dofs", "–"),
                         _pct(e) if not c.get("failed") else f"**{c['failed']} failed**",
                         _pct(c.get("mean_abs_error")), "–" if o is None else f"{o:.2f}",
                         f"{c['total_seconds']:.1f}", f"{c['mesh_s']:.1f}", c["iterations"],
                         c["factorizations"],
                         f"{c['start']['loadavg'][0]:.1f}–{c.get('end', c['start'])['loadavg'][0]:.1f}",
                         "yes" if e is not None and e <= GOAL else "no",
                         "yes" if e is not None and e <= P1_BAR else "no"])
        lines += [markdown_table(hdr, body), ""]
        hdr = ["element", "geometry", "h"] + [f"E {Et:g}" for Et, _ in T["cases"]]
        body = []
        for c in cfgs:
            by = {r["true_E"]: r for r in c["rows"]}
            body.append([c["element"], GEOMETRY[c["geometry_order"]], f"{c['h']:g}"]
                        + ["fail" if "failed" in by.get(Et, {"failed": 1}) else
                           _spct(by[Et]["rel_error"]) for Et, _ in T["cases"]])
        lines += ["Recovered-E error per case [%] (true E, from the paper's initial guesses):",
                  "", markdown_table(hdr, body), ""]
        V = T.get("verdict") or {}
        if V.get("fastest_at_goal"):
            s = (f"**Fastest to {100 * GOAL:g} % on every case: {V['fastest_at_goal']}**, "
                 f"{V['fastest_at_goal_s']:.1f} s")
            if V.get("runner_up_other_element"):
                s += (f" (the fastest other element there: {V['runner_up_other_element']}, "
                      f"{V['runner_up_other_element_s']:.1f} s)")
            s += ". "
        else:
            s = f"**No configuration reached {100 * GOAL:g} % on every case.** "
        if V.get("fastest_p1_at_bar"):
            s += (f"Fastest P1 to {100 * P1_BAR:g} % on every case: {V['fastest_p1_at_bar']}, "
                  f"{V['fastest_p1_at_bar_s']:.1f} s. ")
            if "speedup" in V:
                s += (f"Goal (every case within {100 * GOAL:g} % faster than P1 needs for "
                      f"{100 * P1_BAR:g} %): **{'met' if V['goal_met'] else 'not met'}**, "
                      f"{V['speedup']:.1f}× {'faster' if V['speedup'] > 1 else 'as fast'}.")
        elif V.get("p1_lower_bound_key"):
            s += (f"No P1 configuration reached {100 * P1_BAR:g} % on every case (the finest, "
                  f"{V['p1_lower_bound_key']}, is at {_pct(V['p1_lower_bound_error'])} after "
                  f"{V['p1_lower_bound_s']:.1f} s), so P1 needs more than "
                  f"{V['p1_lower_bound_s']:.1f} s for {100 * P1_BAR:g} %")
            if V.get("goal_met"):
                s += (f"; goal (every case within {100 * GOAL:g} % faster than P1 needs for "
                      f"{100 * P1_BAR:g} %) **met**, at least {V['speedup_at_least']:.1f}× "
                      "faster")
            elif "speedup_at_least" in V:
                s += ("; goal **not decided**: that P1 run took less time than the fastest "
                      f"{100 * GOAL:g} % configuration, and a P1 run reaching "
                      f"{100 * P1_BAR:g} % was not made")
            s += "."
        if V.get("p1_at_goal"):
            s += f" P1 configurations within {100 * GOAL:g} %: {', '.join(V['p1_at_goal'])}."
        lines += [s, ""]
        hdr = ["element", "geometry", f"fastest ≤ {100 * GOAL:g} %", "s",
               f"fastest ≤ {100 * P1_BAR:g} %", "s"]
        body = []
        for el in ELEMENTS:
            for go in GEOMETRY:
                cs = [c for c in cfgs if c["element"] == el and c["geometry_order"] == go
                      and c.get("max_abs_error") is not None]
                if not cs:
                    continue
                row = [el, GEOMETRY[go]]
                for bar in (GOAL, P1_BAR):
                    ok = sorted((c for c in cs if c["max_abs_error"] <= bar),
                                key=lambda c: c["total_seconds"])
                    row += ([f"h {ok[0]['h']:g} ({_pct(ok[0]['max_abs_error'])})",
                             f"{ok[0]['total_seconds']:.1f}"] if ok else ["none", "–"])
                body.append(row)
        lines += ["Per element and geometry:", "", markdown_table(hdr, body), ""]
        stalled = []
        for el in ELEMENTS:
            for go in GEOMETRY:
                cs = sorted((c for c in cfgs if c["element"] == el and c["geometry_order"] == go
                             and c.get("max_abs_error") is not None), key=lambda c: -c["h"])
                if any(c.get("order_vs_coarser") is not None and c["order_vs_coarser"] < 0.5
                       for c in cs):
                    stalled.append(f"{el} {GEOMETRY[go]} ("
                                   + " → ".join(f"h {c['h']:g}: {_pct(c['max_abs_error'])}"
                                                for c in cs) + ")")
        if stalled:
            lines += ["Max \\|error\\| not falling with refinement (order < 0.5 against the "
                      "next coarser h): " + "; ".join(stalled) + ".", ""]
    L = res.get("locking")
    if L:
        lines += ["**Locking: thick hollow sphere** (a = 1, b = 2, E = 10, internal pressure 1, "
                  "floating) — relative error of the mean radial displacement of the outer "
                  "wall's vertices against Lamé [%]:", ""]
        hdr = ["element", "geometry", "h", "dofs"] + [f"ν = {nu:g}" for nu in NUS] + ["s / solve"]
        body = [[r["element"], GEOMETRY[r["geometry_order"]], f"{r['h']:g}", r.get("dofs", "–")]
                + [_spct(e, 2) for e in r["outer_error"]]
                + [f"{np.mean(r['seconds']):.1f}"] for r in L["rows"]]
        lines += [markdown_table(hdr, body), ""]
    return "\n".join(lines)


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(1, 3, figsize=(17, 5), dpi=100)
    T = res.get("table")
    if T:
        for el in ELEMENTS:
            for go in GEOMETRY:
                cs = sorted((c for c in T["configs"] if c["element"] == el
                             and c["geometry_order"] == go and c.get("max_abs_error")),
                            key=lambda c: -c["h"])
                if not cs:
                    continue
                e = [100 * c["max_abs_error"] for c in cs]
                kw = {"marker": MARKERS[el], "color": COLORS[(el, go)],
                      "ls": "-" if go == 2 else "--", "label": f"{el} {GEOMETRY[go]}"}
                ax[0].loglog([c["total_seconds"] for c in cs], e, **kw)
                ax[1].loglog([c["dofs"] for c in cs], e, **kw)
                for c, ee in zip(cs, e):
                    ax[0].annotate(f"{c['h']:g}", (c["total_seconds"], ee), fontsize=6,
                                   xytext=(3, 3), textcoords="offset points")
        for a in ax[:2]:
            a.axhline(100 * GOAL, color="k", lw=0.8, ls="-", label=f"{100 * GOAL:g} %")
            a.axhline(100 * P1_BAR, color="k", lw=0.8, ls=":", label=f"{100 * P1_BAR:g} %")
            a.set_ylabel("max |recovered-E error| over the Table 1 cases [%]")
            a.grid(True, which="both", lw=0.3)
        ax[0].set_xlabel("time to solution of all cases [s] (mesh + set-up + estimate)")
        ax[1].set_xlabel("dofs")
        ax[0].legend(fontsize=7)
        ax[0].set_title("error against time (labels: h)", fontsize=9)
        ax[1].set_title("error against dofs", fontsize=9)
    L = res.get("locking")
    if L:
        for r in L["rows"]:
            x = [0.5 - nu for nu, e in zip(r["nu"], r["outer_error"]) if e is not None]
            y = [max(abs(100 * e), 1e-4) for e in r["outer_error"] if e is not None]
            ax[2].loglog(x, y, marker=MARKERS[r["element"]],
                         color=COLORS[(r["element"], r["geometry_order"])],
                         ls="-" if r["h"] == min(L["sizes"]) else ":",
                         label=f"{r['element']} {GEOMETRY[r['geometry_order']]} h {r['h']:g}")
        ax[2].invert_xaxis()
        ax[2].set_xlabel("0.5 − ν")
        ax[2].set_ylabel("|error of mean outer-wall u_r| [%]")
        ax[2].set_title("locking: hollow sphere under internal pressure", fontsize=9)
        ax[2].grid(True, which="both", lw=0.3)
        ax[2].legend(fontsize=6, ncol=2)
    fig.suptitle(f"Discretizations: accuracy against cost — {res['env']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --- main -------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--quick", action="store_true",
                   help="a few minutes: cases 50 and 450, P1 at 0.8 / 0.5, P2 at 0.8, the "
                        "hollow sphere at 0.5 (default out: benchmarks/out)")
    p.add_argument("--parts", nargs="+", default=["table", "locking"],
                   choices=["table", "locking"])
    p.add_argument("--configs", nargs="+", default=None, metavar="ELEMENT:ORDER:H",
                   help="configurations instead of the grid, e.g. P1:1:0.34 P2-P1:2:0.8 "
                        "(ORDER 1 straight, 2 curved)")
    p.add_argument("--geometry-orders", type=int, nargs="+", default=[1, 2], choices=[1, 2],
                   help="keep only these geometry orders (both parts)")
    p.add_argument("--cases", nargs="+", default=None, metavar="TRUE:INITIAL",
                   help="Table 1 cases (default the paper's nine; --quick 50:100 450:500)")
    p.add_argument("--hollow-sizes", type=float, nargs="+", default=None,
                   help=f"hollow-sphere mesh sizes (default {FULL_HOLLOW}; --quick "
                        f"{QUICK_HOLLOW})")
    p.add_argument("--out", type=Path, default=None,
                   help="default benchmarks/results (benchmarks/out with --quick)")
    p.add_argument("--env", default=None)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--overwrite", action="store_true", help="replace an earlier result")
    g.add_argument("--replot", action="store_true",
                   help="only rewrite .md and .png from the existing .json (no runs)")
    g.add_argument("--resume", action="store_true",
                   help="continue an earlier (interrupted) run: keep its finished "
                        "configurations with the same cases")
    args = p.parse_args(argv)
    here = Path(__file__).resolve().parent
    out = args.out or (here / "out" if args.quick else here / "results")
    grid = QUICK if args.quick else FULL
    if args.configs:
        configs = []
        for spec in args.configs:
            el, go, h = spec.split(":")
            if el not in ELEMENTS or go not in ("1", "2"):
                p.error(f"--configs {spec!r}: expected ELEMENT:ORDER:H with ELEMENT one of "
                        f"{ELEMENTS} and ORDER 1 or 2")
            configs.append((el, int(go), float(h)))
    else:
        configs = [(el, go, h) for (el, go), hs in grid.items() for h in hs]
    configs = [c for c in configs if c[1] in args.geometry_orders]
    if args.cases:
        cases = [tuple(float(x) for x in c.split(":")) for c in args.cases]
    elif args.quick:
        cases = [(50.0, 100.0), (450.0, 500.0)]
    else:
        cases = list(zip(map(float, PAPER_TABLE1["true_E"]), map(float, PAPER_TABLE1["initial_E"])))
    hollow_sizes = tuple(args.hollow_sizes or (QUICK_HOLLOW if args.quick else FULL_HOLLOW))
    env = args.env or default_env(with_closest_points=False)  # analytic targets: no closest-point backend
    stem = out / f"discretization_{env}"
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    warnings.simplefilter("ignore", LockingWarning)

    if args.replot:
        res = json.loads(Path(f"{stem}.json").read_text()) if comm.rank == 0 else None
        if comm.rank == 0:
            Path(f"{stem}.md").write_text(markdown(res))
            plot(res, Path(f"{stem}.png"))
            say(f"rewrote {stem}.md/.png from {stem}.json")
        return 0
    existing = [f"{stem}{ext}" for ext in (".json", ".md", ".png") if Path(f"{stem}{ext}").exists()]
    old = None
    if existing and not (args.overwrite or args.resume):
        say(f"refusing to replace {', '.join(existing)}: pass --overwrite (start anew) or "
            "--resume (continue an interrupted run)")
        return 2
    if args.resume:
        if comm.rank == 0 and Path(f"{stem}.json").is_file():
            old = json.loads(Path(f"{stem}.json").read_text())
        old = comm.bcast(old, root=0)
        if old is None:
            say(f"--resume: no {stem}.json to continue")
            return 2

    res: dict[str, Any] = {"benchmark": "discretization_accuracy_cost", "env": env,
                           **machine_info(), "quick": args.quick, "complete": False,
                           "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
                           "nice": os.nice(0), "command": sys.argv,
                           "git_status_at_start": git_dirty()}
    say(f"discretization benchmark {env}: parts {args.parts}; {len(configs)} configurations "
        f"× {len(cases)} cases; hollow sphere at {list(hollow_sizes)}")
    T_START = time.perf_counter()

    def save_json() -> None:
        write_json(Path(f"{stem}.json"), res, comm)

    if "table" in args.parts:
        done = {}
        if old and old.get("table"):
            done = {c["key"]: c for c in old["table"]["configs"]
                    if c.get("end") and c["cases"] == [list(x) for x in cases]}
        T = res["table"] = {"cases": [list(x) for x in cases], "configs": []}
        pairs = sorted({(el, go) for el, go, h in configs if key(el, go, h) not in done},
                       key=lambda x: (ELEMENTS.index(x[0]), x[1]))
        if pairs:
            res["warmup_s"] = warm_up(pairs)
            say(f"  warm-up {res['warmup_s']:.1f} s")
        elif old:
            res["warmup_s"] = old.get("warmup_s", 0.0)
        for el, go, h in configs:
            k = key(el, go, h)
            if k in done:
                T["configs"].append(done[k])
                say(f"  {k}: kept from the earlier run")
                continue
            say(f"  {k} ...")

            def save(c: dict[str, Any]) -> None:
                res["partial_config"] = c
                save_json()

            c = run_config(el, go, h, cases, save)
            res.pop("partial_config", None)
            T["configs"].append(c)
            observed_orders(T["configs"])
            T["verdict"] = verdict(T["configs"])
            say(f"  {k}: {c.get('dofs')} dofs, max |error| {_pct(c['max_abs_error'])}, "
                f"{c['total_seconds']:.1f} s, {c['iterations']} its, "
                f"{c['factorizations']} factorizations")
            save_json()  # JSON only: a long run keeps finished configurations
        observed_orders(T["configs"])
        T["verdict"] = verdict(T["configs"])
    if "locking" in args.parts:
        prev = (old or {}).get("locking")
        if prev and prev.get("complete") and prev["sizes"] == list(hollow_sizes):
            res["locking"] = prev
            say("  locking: kept from the earlier run")
        else:
            res["locking"] = {"sizes": list(hollow_sizes), "nus": list(NUS), **HOLLOW,
                              "rows": [], "complete": False}

            def save_rows(rows: list[dict[str, Any]]) -> None:
                res["locking"]["rows"] = rows
                save_json()

            run_locking(hollow_sizes, tuple(args.geometry_orders), ELEMENTS, save_rows)
            res["locking"]["complete"] = True
    res["complete"] = True
    res["total_s"] = tmax(time.perf_counter() - T_START)
    res["loadavg_at_end"] = list(os.getloadavg())
    write_results(stem, res, markdown, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
