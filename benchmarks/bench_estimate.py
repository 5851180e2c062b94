#!/usr/bin/env python3
"""Estimation benchmarks on the two-sphere scene: Table 1, robustness, modes, time to solution.

Parts (``--parts``, default all; each part is merged into the same JSON, so parts can be
run one at a time):

* ``a``: the paper's Table 1 (nine cases, outer E = 10, inward displacement 0.75) with
  targets made on the same mesh, joint mode, default options: recovered E, errors,
  iterations (total against the paper's 176), seconds; plus true E = 1000 from 1500.
* ``b``: targets from a twice-finer mesh (``target_mesh_size = h / 2``): no inverse crime.
  Goal: every case within 2 %.
* ``c``: Gaussian noise of 1 % of the outer radius (σ = 0.0375) on every target vertex
  (same-mesh targets). Goal: every case within 5 %.
* ``d``: modes on three cases (true 50, 250, 450): joint vs alternating
  (``EstimateOptions(mode="alternating")``), and two_trial on vs off (joint): iterations and
  errors. The joint, one-trial rows are taken from part ``a`` when it was run at the same h.
* ``f``: valley steps (``EstimateOptions.valley_steps``): Table 1 at mesh sizes 0.8 and
  0.6, joint and alternating, Dirichlet and zero initial forces, each with the valley step
  off (0) and on (the default): iterations, largest error, runs flagged, steps taken.
* ``e``: time to solution of one case (true 150 from 200) at ``--h-large`` (≈ 50k dofs) with
  ``reuse="refactor"`` and ``reuse="krylov"``, as a multiple of one factorization there
  (measured first: symbolic + numeric, and a numeric refactorization). Goal: ≤ 20.

Wall-clock times on a shared, noisy 2-core machine (other jobs run; the 1-minute load
average is recorded with every part): read them as ±50 %.

Writes ``<out>/estimate_<env>.json``, ``.md`` and ``.png``.

Run::

    PYTHONPATH=. /usr/bin/python3 benchmarks/bench_estimate.py --parts a   # one at a time
    PYTHONPATH=. /usr/bin/python3 benchmarks/bench_estimate.py --quick
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # noqa: F401  (first: the PyPI wheel must be initialised before petsc4py)

import argparse
import dataclasses
import datetime
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from mpi4py import MPI

import numpy as np

from femreg_fenicsx import FemregError, ForwardProblem, mesh
from femreg_fenicsx.experiments import PAPER_TABLE1, table1, table1_case
from femreg_fenicsx.optimizer import EstimateOptions
from femreg_fenicsx.report import markdown_table, write_json

comm = MPI.COMM_WORLD
NOISE = 0.0375  # 1 % of the outer radius 3.75
GOAL_B, GOAL_C, GOAL_E = 0.02, 0.05, 20.0
D_CASES = ((50.0, 100.0), (250.0, 300.0), (450.0, 500.0))


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def tmax(dt: float) -> float:
    return comm.allreduce(dt, op=MPI.MAX)


from _machine import default_env, machine_info, write_results  # noqa: E402  (shared with the other benchmarks)


def stamp() -> dict[str, object]:
    return {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "loadavg": list(os.getloadavg())}


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if "failed" not in r]
    errs = [abs(r["rel_error"]) for r in ok]
    return {"cases": len(rows), "failed": len(rows) - len(ok),
            "total_iterations": int(sum(r["iterations"] for r in ok)),
            "max_abs_rel_error": float(max(errs)) if errs else None,
            "total_seconds": float(sum(r["seconds"] for r in ok))}


PROGRESS: dict[str, Any] = {}  # partial results, written after every case


def run_table(h: float, cases: tuple, label: str = "", **kw: Any) -> dict[str, Any]:
    """Table 1 cases one by one; a case that raises is recorded as failed (not fatal)."""
    t0 = time.perf_counter()
    st = stamp()
    rows: list[dict[str, Any]] = []
    for Et, E0 in cases:
        t1 = time.perf_counter()
        try:
            rows += table1(comm, mesh_size=h, true_E=[Et], initial_E=[E0], **kw)
        except FemregError as err:
            rows.append({"true_E": Et, "initial_E": E0, "seconds": time.perf_counter() - t1,
                         "failed": f"{type(err).__name__}: {err}"})
            say(f"  case true E {Et:g} ({label}) FAILED: {rows[-1]['failed']}")
        if PROGRESS.get("save"):
            PROGRESS["save"](label, rows)
    return {"h": h, **{k: v for k, v in kw.items() if k != "options"},
            "options": dataclasses.asdict(kw.get("options") or EstimateOptions()),
            "rows": rows, "summary": summary(rows), "wall_s": tmax(time.perf_counter() - t0),
            "start": st, "end": stamp()}


# --- parts ------------------------------------------------------------------------------------

def part_a(h: float, cases: tuple, quick: bool) -> dict[str, Any]:
    out = run_table(h, cases, label="a")
    if not quick:
        out["E1000"] = run_table(h, ((1000.0, 1500.0),), label="a/E1000")
    return out


def part_b(h: float, cases: tuple) -> dict[str, Any]:
    return run_table(h, cases, label="b", target_mesh_size=h / 2)


def part_c(h: float, cases: tuple) -> dict[str, Any]:
    return run_table(h, cases, label="c", noise=NOISE)


def part_d(h: float, cases: tuple, prev_a: dict[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {"h": h, "cases": [list(c) for c in cases]}
    joint_rows = None
    if prev_a is not None and prev_a.get("h") == h:
        by_true = {r["true_E"]: r for r in prev_a["rows"]}
        if all(c[0] in by_true for c in cases):
            joint_rows = [by_true[c[0]] for c in cases]
            out["joint_from_part_a"] = True
    if joint_rows is None:
        out["joint_from_part_a"] = False
        joint_rows = run_table(h, cases, label="d/joint")["rows"]
    out["joint"] = {"rows": joint_rows, "summary": summary(joint_rows)}
    out["alternating"] = run_table(h, cases, label="d/alternating",
                                   options=EstimateOptions(mode="alternating"))
    out["two_trial"] = run_table(h, cases, label="d/two_trial",
                                 options=EstimateOptions(two_trial=True))
    # both modes side by side on targets without the inverse crime: from a twice-finer mesh
    # (part b's) and with part c's noise
    out["by_targets"] = {}
    for kind, kw in (("finer mesh", {"target_mesh_size": h / 2}), ("noisy", {"noise": NOISE})):
        out["by_targets"][kind] = {
            mode: run_table(h, cases, label=f"d/{kind}/{mode}",
                            options=EstimateOptions(mode=mode), **kw)
            for mode in ("joint", "alternating")}
    return out


F_MESH_SIZES = (0.8, 0.6)


def part_f(hs: tuple, cases: tuple) -> dict[str, Any]:
    """Each (mode, start) with valley_steps 0 and the default, at each mesh size."""
    default = EstimateOptions().valley_steps
    out: dict[str, Any] = {"valley_steps": default, "runs": []}
    for h in hs:
        for mode in ("joint", "alternating"):
            for start in ("dirichlet", "zero"):
                for steps in (0, default):
                    opts = EstimateOptions(mode=mode, initial_forces=start, valley_steps=steps)
                    r = run_table(h, cases, label=f"f/{h:g}/{mode}/{start}/{steps}",
                                  options=opts)
                    ok = [row for row in r["rows"] if "failed" not in row]
                    r["summary"]["flagged"] = sum(1 for row in ok if row["warnings"])
                    r["summary"]["valley_steps"] = sum(row["valley_steps"] for row in ok)
                    out["runs"].append({**r, "h": h, "mode": mode, "initial_forces": start,
                                        "valley_steps": steps})
    return out


def part_e(h: float) -> dict[str, Any]:
    out: dict[str, Any] = {"h": h, "case": {"true_E": 150.0, "initial_E": 200.0},
                           "start": stamp()}
    md = mesh.two_spheres(comm, mesh_size=h)
    scene = mesh.two_spheres_scene(E_inner=200.0, mesh_size=h)
    fp = ForwardProblem(scene, md)
    out["dofs"] = fp.dofs
    out["factorize_first_s"] = tmax(fp.factorize())
    fp.set_E({"inner": 201.0})
    out["factorize_numeric_s"] = tmax(fp.factorize())
    fp.destroy()
    say(f"  e: {out['dofs']} dofs, factorization {out['factorize_first_s']:.2f} s, numeric "
        f"{out['factorize_numeric_s']:.2f} s")
    for reuse in ("refactor", "krylov"):
        t0 = time.perf_counter()
        rec, res, rf = table1_case(md, true_E=150.0, initial_E=200.0, mesh_size=h, reuse=reuse)
        wall = tmax(time.perf_counter() - t0)
        tm = res.timings
        s = rf.fp.stats
        r = {**rec, "wall_s": wall, "estimate_s": tm["total_s"], "timings": tm,
             "mean_factorize_s_in_run": s.factorize_s / max(s.factorizations, 1),
             "over_first_factorization": tm["total_s"] / out["factorize_first_s"],
             "over_numeric_factorization": tm["total_s"] / out["factorize_numeric_s"],
             "with_setup_over_first_factorization": rec["seconds"] / out["factorize_first_s"],
             "loadavg_after": os.getloadavg()[0]}
        out[reuse] = r
        rf.fp.destroy()
        say(f"  e/{reuse}: recovered {rec['recovered_E']:.3f} ({100 * rec['rel_error']:+.3f} %)"
            f" in {rec['iterations']} its, estimate {tm['total_s']:.1f} s = "
            f"{r['over_first_factorization']:.1f} factorizations "
            f"({s.factorizations} factorizations, {s.krylov_solves} Krylov solves, "
            f"{s.krylov_fallbacks} fallbacks)")
    out["end"] = stamp()
    return out


# --- reports ----------------------------------------------------------------------------------

def _rows_table(rows: list[dict[str, Any]], paper: bool = False) -> str:
    hdr = ["true E", "initial E", "recovered E", "error", "iterations", "factorizations",
           "seconds", "stop"]
    if paper:
        hdr += ["paper error", "paper its"]
    p = {t: (e, n) for t, e, n in zip(PAPER_TABLE1["true_E"], PAPER_TABLE1["rel_error_pct"],
                                      PAPER_TABLE1["iterations"])}
    body = []
    for r in rows:
        if "failed" in r:
            body.append([f"{r['true_E']:g}", f"{r['initial_E']:g}", "**failed**",
                         r["failed"][:90], "–", "–", f"{r['seconds']:.1f}", "exception"]
                        + (["–", "–"] if paper else []))
            continue
        row = [f"{r['true_E']:g}", f"{r['initial_E']:g}", f"{r['recovered_E']:.3f}",
               f"{100 * r['rel_error']:+.3f} %", r["iterations"], r["factorizations"],
               f"{r['seconds']:.1f}", r["reason"]]
        if paper:
            pe = p.get(int(r["true_E"]))
            row += [f"{pe[0]:+.1f} %", pe[1]] if pe else ["–", "–"]
        body.append(row)
    return markdown_table(hdr, body)


def _summ(s: dict[str, Any]) -> str:
    failed = f" ({s['failed']} failed)" if s.get("failed") else ""
    err = "n/a" if s["max_abs_rel_error"] is None else f"{100 * s['max_abs_rel_error']:.3f} %"
    return (f"{s['cases']} cases{failed}: {s['total_iterations']} iterations in total, "
            f"largest \\|error\\| {err}, {s['total_seconds']:.0f} s")


def markdown(res: dict[str, Any]) -> str:
    v, m = res["versions"], res["machine"]
    P = res["parts"]
    lines = [f"### {res['env']}: {res['ranks']} rank(s)", "",
             f"DOLFINx {v['dolfinx']}, PETSc {v['petsc']}, Python {v['python']}, numpy "
             f"{v['numpy']}, scipy {v['scipy']}; closest points {res['closest_point_backend']}; "
             f"{m.get('cpu_model')}, {m.get('nproc')} cores; git {res['git_commit']}. "
             "Shared machine: the load average (1 min) is given per part.", ""]
    if "a" in P:
        a = P["a"]
        lines += [f"**(a) Table 1, same-mesh targets**, h = {a['h']:g} ({a['rows'][0]['dofs']} "
                  f"dofs), joint mode; {a['start']['date']}, load "
                  f"{a['start']['loadavg'][0]:.1f}–{a['end']['loadavg'][0]:.1f}:", "",
                  _rows_table(a["rows"] + a.get("E1000", {}).get("rows", []), paper=True), "",
                  f"Table 1 cases: {_summ(a['summary'])} (the paper: "
                  f"{sum(PAPER_TABLE1['iterations'])} iterations, largest \\|error\\| 18 %).",
                  ""]
    if "b" in P:
        b = P["b"]
        ok = b["summary"]["max_abs_rel_error"] <= GOAL_B
        lines += [f"**(b) targets from a twice-finer mesh** (h = {b['h']:g}, targets at "
                  f"h = {b['target_mesh_size']:g}); load {b['start']['loadavg'][0]:.1f}:", "",
                  _rows_table(b["rows"]), "",
                  f"{_summ(b['summary'])}. Goal within {100 * GOAL_B:g} %: "
                  f"**{'met' if ok else 'not met'}**.", ""]
    if "c" in P:
        c = P["c"]
        ok = c["summary"]["max_abs_rel_error"] <= GOAL_C
        lines += [f"**(c) Gaussian noise σ = {c['noise']:g}** (1 % of the outer radius) on every "
                  f"target vertex, h = {c['h']:g}; load {c['start']['loadavg'][0]:.1f}:", "",
                  _rows_table(c["rows"]), "",
                  f"{_summ(c['summary'])}. Goal within {100 * GOAL_C:g} %: "
                  f"**{'met' if ok else 'not met'}**.", ""]
    if "d" in P:
        d = P["d"]
        hdr = ["true E", "joint its", "joint error", "alternating its", "alternating error",
               "two-trial its", "two-trial error"]
        body = []
        def cell(r: dict[str, Any]) -> list[Any]:
            if "failed" in r:
                return ["failed", r["failed"][:60]]
            return [r["iterations"], f"{100 * r['rel_error']:+.3f} %"]

        for rj, ra, rt in zip(d["joint"]["rows"], d["alternating"]["rows"],
                              d["two_trial"]["rows"]):
            body.append([f"{rj['true_E']:g}", *cell(rj), *cell(ra), *cell(rt)])
        body.append(["total / seconds", d["joint"]["summary"]["total_iterations"],
                     f"{d['joint']['summary']['total_seconds']:.0f} s",
                     d["alternating"]["summary"]["total_iterations"],
                     f"{d['alternating']['summary']['total_seconds']:.0f} s",
                     d["two_trial"]["summary"]["total_iterations"],
                     f"{d['two_trial']['summary']['total_seconds']:.0f} s"])
        lines += [f"**(d) modes**, h = {d['h']:g} (joint rows "
                  f"{'from part (a)' if d['joint_from_part_a'] else 'run here'}); two-trial is "
                  "joint mode with a restart from the recovered E:", "",
                  markdown_table(hdr, body), ""]
        if d.get("by_targets"):
            hdr = ["targets", "true E", "joint its", "joint error", "joint factorizations",
                   "alternating its", "alternating error", "alternating factorizations"]
            body = []
            for kind, modes in d["by_targets"].items():
                for rj, ra in zip(modes["joint"]["rows"], modes["alternating"]["rows"]):
                    body.append([kind, f"{rj['true_E']:g}", *cell(rj),
                                 rj.get("factorizations", "-"), *cell(ra),
                                 ra.get("factorizations", "-")])
                body.append([kind, "total / seconds",
                             modes["joint"]["summary"]["total_iterations"],
                             f"{modes['joint']['summary']['total_seconds']:.0f} s", "",
                             modes["alternating"]["summary"]["total_iterations"],
                             f"{modes['alternating']['summary']['total_seconds']:.0f} s", ""])
            lines += ["Both modes on targets from a twice-finer mesh and on noisy targets "
                      "(nodal forces, default options otherwise):", "",
                      markdown_table(hdr, body), ""]
    if "e" in P:
        e = P["e"]
        hdr = ["reuse", "recovered E", "error", "iterations", "forward / adjoint solves",
               "factorizations", "Krylov solves (fallbacks)", "estimate s",
               "÷ one factorization", "÷ in-run factorization", "with target + setup ÷ factorization"]
        body = []
        e_fac_run = e.get("refactor", {}).get("mean_factorize_s_in_run")
        for reuse in ("refactor", "krylov"):
            if reuse not in e:
                continue
            r = e[reuse]
            t = r["timings"]
            body.append([reuse, f"{r['recovered_E']:.3f}", f"{100 * r['rel_error']:+.3f} %",
                         r["iterations"], f"{t['forward_solves']} / {t['adjoint_solves']}",
                         t["factorizations"],
                         f"{t['krylov_solves']} ({t['krylov_fallbacks']})",
                         f"{r['estimate_s']:.1f}",
                         f"**{r['over_first_factorization']:.1f}**",
                         f"{r['estimate_s'] / e_fac_run:.1f}" if e_fac_run else "–",
                         f"{r['with_setup_over_first_factorization']:.1f}"])
        lines += [f"**(e) time to solution**, true 150 from 200, h = {e['h']:g} ({e['dofs']} "
                  f"dofs); one factorization there {e['factorize_first_s']:.2f} s (numeric "
                  f"refactorization {e['factorize_numeric_s']:.2f} s), measured just before; "
                  f"load {e['start']['loadavg'][0]:.1f}–{e['end']['loadavg'][0]:.1f}. "
                  f"Goal ≤ {GOAL_E:g} factorizations:", "", markdown_table(hdr, body), "",
                  "\"estimate s\" is `estimate()` (initial forces, Dirichlet-to-Neumann set-up, "
                  "iterations, stopping tests); \"in-run factorization\" is the mean "
                  "factorization time inside the refactor run (same load as the run itself); "
                  "the last column adds target synthesis and assembly.", ""]
    if "f" in P:
        f = P["f"]
        hdr = ["h", "mode", "initial forces", "valley steps off: its", "largest error",
               "flagged", "on: its", "largest error", "flagged", "steps taken", "seconds off / on"]
        body = []
        runs = f["runs"]
        for off, on in zip(runs[0::2], runs[1::2]):
            so, sn = off["summary"], on["summary"]
            body.append([f"{off['h']:g} ({off['rows'][0].get('dofs', '?')} dofs)", off["mode"],
                         off["initial_forces"], so["total_iterations"],
                         f"{100 * so['max_abs_rel_error']:.3f} %", so["flagged"],
                         sn["total_iterations"], f"{100 * sn['max_abs_rel_error']:.3f} %",
                         sn["flagged"], sn["valley_steps"],
                         f"{so['total_seconds']:.0f} / {sn['total_seconds']:.0f}"])
        n_cases = len(runs[0]["rows"]) if runs else 0
        lines += [f"**(f) valley steps** ({n_cases} Table 1 cases per row, same-mesh targets, "
                  f"nodal forces; \"flagged\": runs with a trust warning; valley_steps "
                  f"{f['valley_steps']} against 0):", "", markdown_table(hdr, body), ""]
    return "\n".join(lines)


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    P = res["parts"]
    fig, ax = plt.subplots(1, 5, figsize=(23, 4.4), dpi=100)
    ax[0].plot(PAPER_TABLE1["true_E"], PAPER_TABLE1["rel_error_pct"], "k.--", label="paper")
    for key, label, mk in (("a", "(a) same mesh", "o-"), ("b", "(b) finer targets", "s-"),
                           ("c", "(c) noise 1 %", "^-")):
        if key in P:
            rows = P[key]["rows"]
            ax[0].plot([r["true_E"] for r in rows], [100 * r["rel_error"] for r in rows], mk,
                       label=label)
    for g, ls in ((GOAL_B, ":"), (GOAL_C, "--")):
        ax[0].axhspan(-100 * g, 100 * g, color="g", alpha=0.07)
        ax[0].axhline(100 * g, color="g", lw=0.6, ls=ls)
        ax[0].axhline(-100 * g, color="g", lw=0.6, ls=ls)
    top = max([8.0] + [100 * r["rel_error"] + 3 for k in "abc" if k in P
                       for r in P[k]["rows"] if "failed" not in r])
    ax[0].set_ylim(-20, top)
    ax[0].set_xlabel("true inner E")
    ax[0].set_ylabel("relative error [%]")
    ax[0].legend(fontsize=7)
    ax[0].set_title("recovered E (goals ±2 % finer targets, ±5 % noise)", fontsize=9)
    x = np.arange(len(PAPER_TABLE1["true_E"]))
    w = 0.2
    ax[1].bar(x - 1.5 * w, PAPER_TABLE1["iterations"], w, label="paper", color="0.5")
    for k, (key, label) in enumerate((("a", "(a)"), ("b", "(b)"), ("c", "(c)"))):
        if key in P:
            by = {r["true_E"]: r["iterations"] for r in P[key]["rows"]}
            ax[1].bar(x + (k - 0.5) * w, [by.get(float(t), 0) for t in PAPER_TABLE1["true_E"]],
                      w, label=label)
    ax[1].set_xticks(x, [f"{t:g}" for t in PAPER_TABLE1["true_E"]])
    ax[1].set_xlabel("true inner E")
    ax[1].set_ylabel("iterations")
    ax[1].legend(fontsize=7)
    ax[1].set_title("iterations per case", fontsize=9)
    if "d" in P:
        keys = ("joint", "alternating", "two_trial")
        its = [P["d"][k]["summary"]["total_iterations"] for k in keys]
        errs = [100 * (P["d"][k]["summary"]["max_abs_rel_error"] or float("nan")) for k in keys]
        ax[2].bar(np.arange(3), its, color=["C0", "C1", "C2"])
        for i, (n, e) in enumerate(zip(its, errs)):
            ax[2].annotate(f"max |err| {e:.2f} %", (i, n), ha="center", va="bottom", fontsize=7)
        ax[2].set_xticks(np.arange(3), keys)
        ax[2].set_ylabel("total iterations on 3 cases")
        ax[2].set_title("(d) modes (true 50, 250, 450)", fontsize=9)
    if "e" in P:
        reuses = [k for k in ("refactor", "krylov") if k in P["e"]]
        xs = np.arange(len(reuses))
        ax[3].bar(xs - 0.2, [P["e"][k]["over_first_factorization"] for k in reuses], 0.4,
                  color="C3", label="÷ factorization measured first")
        fac_run = P["e"].get("refactor", {}).get("mean_factorize_s_in_run")
        if fac_run:
            ax[3].bar(xs + 0.2, [P["e"][k]["estimate_s"] / fac_run for k in reuses], 0.4,
                      color="C4", label="÷ mean factorization in the refactor run")
        ax[3].axhline(GOAL_E, color="k", ls="--", lw=0.8, label=f"goal {GOAL_E:g}")
        ax[3].set_xticks(np.arange(len(reuses)), reuses)
        ax[3].set_ylabel("estimate time / one factorization")
        ax[3].set_title(f"(e) time to solution, {P['e']['dofs']} dofs", fontsize=9)
        ax[3].legend(fontsize=7)
    if "f" in P:
        runs = P["f"]["runs"]
        labels = [f"{r['h']:g} {r['mode'][:5]} {r['initial_forces'][:4]}" for r in runs[0::2]]
        xs = np.arange(len(labels))
        for k, (sel, name) in enumerate(((runs[0::2], "valley steps off"),
                                         (runs[1::2], "on (default)"))):
            ax[4].bar(xs + (k - 0.5) * 0.4,
                      [100 * r["summary"]["max_abs_rel_error"] for r in sel], 0.4, label=name)
        ax[4].axhline(0.1, color="k", ls="--", lw=0.8, label="0.1 %")
        ax[4].set_xticks(xs, labels, rotation=30, fontsize=7)
        ax[4].set_ylabel("largest |error| over the cases [%]")
        ax[4].set_title("(f) valley steps", fontsize=9)
        ax[4].legend(fontsize=7)
    fig.suptitle(f"Two-sphere estimation — {res['env']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--parts", nargs="+", default=list("abcdef"), choices=list("abcdef"))
    p.add_argument("--h", type=float, default=None, help="mesh size of parts a–d (default 0.45;"
                   " 0.8 with --quick)")
    p.add_argument("--h-large", type=float, default=None,
                   help="mesh size of part e (default 0.22 ≈ 50k dofs; 0.6 with --quick)")
    p.add_argument("--quick", action="store_true",
                   help="CI-sized: coarse meshes, two Table 1 cases, no E = 1000 case")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    p.add_argument("--env", default=None)
    p.add_argument("--cases", nargs="+", default=None, metavar="TRUE:INITIAL",
                   help="Table 1 cases for parts a–c (default the paper's nine)")
    p.add_argument("--fresh", action="store_true", help="discard parts of an existing JSON")
    args = p.parse_args(argv)
    h = args.h or (0.8 if args.quick else 0.45)
    h_large = args.h_large or (0.6 if args.quick else 0.22)
    cases = (((50.0, 100.0), (250.0, 300.0)) if args.quick
             else tuple(zip(map(float, PAPER_TABLE1["true_E"]),
                            map(float, PAPER_TABLE1["initial_E"]))))
    if args.cases:
        cases = tuple(tuple(float(v) for v in c.split(":")) for c in args.cases)
    d_cases = cases if args.quick else D_CASES
    env = args.env or default_env()
    stem = args.out / f"estimate_{env}"
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("femreg_fenicsx.experiments").setLevel(logging.INFO)

    old = None
    if comm.rank == 0 and Path(f"{stem}.json").is_file() and not args.fresh:
        old = json.loads(Path(f"{stem}.json").read_text())
    old = comm.bcast(old, root=0)
    res = {"benchmark": "estimate_two_spheres", "env": env, **machine_info(),
           "parts": (old or {}).get("parts", {})}
    say(f"estimation benchmark {env}: parts {args.parts}, h {h}, h_large {h_large}")
    for part in args.parts:
        t0 = time.perf_counter()
        say(f"part {part} ...")

        def save(label: str, rows: list[dict[str, Any]], part: str = part) -> None:
            res.setdefault("partial", {})[f"{part}:{label}"] = rows
            write_json(Path(f"{stem}.json"), res, comm)

        PROGRESS["save"] = save
        if part == "a":
            r = part_a(h, cases, args.quick)
        elif part == "b":
            r = part_b(h, cases)
        elif part == "c":
            r = part_c(h, cases)
        elif part == "d":
            r = part_d(h, d_cases, res["parts"].get("a"))
        elif part == "f":
            r = part_f(F_MESH_SIZES[:1] if args.quick else F_MESH_SIZES, cases)
        else:
            r = part_e(h_large)
        r["part_wall_s"] = tmax(time.perf_counter() - t0)
        r["python_executable"] = sys.executable
        res["parts"][part] = r
        res.get("partial", {}).pop(f"{part}:", None)
        for key in [k for k in res.get("partial", {}) if k.startswith(f"{part}:")]:
            res["partial"].pop(key)
        say(f"part {part} done in {r['part_wall_s']:.0f} s")
        write_results(stem, res, markdown, plot, echo=False)
    if comm.rank == 0:
        print(markdown(res), flush=True)
        print(f"wrote {stem}.json/.md/.png", flush=True)
    comm.Barrier()
    return 0


if __name__ == "__main__":
    sys.exit(main())
