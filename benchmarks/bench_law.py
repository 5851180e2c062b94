#!/usr/bin/env python3
"""Linear elasticity against neo-Hookean on the two-sphere scene at 10 % and 20 % compression.

The paper's synthetic load is the outer sphere (radius 3.75) moved inward by 0.75 (20 %);
the README's "Hyperelasticity" section also uses 0.375 (10 %). Core E = 150, outer E = 10
(the reference), mesh size 0.5 by default (the README's), same-mesh targets, 1 rank.

* **Forward**: for each law (``"linear"``, ``"neo-hookean"``) and each compression, the mean
  radial displacement of the inner (core) surface and of the outer surface, Newton
  iterations and seconds (``fp.solve_prescribed``, as in ``tests/test_nonlinear.py``).
* **Estimation**: targets are the deformed moving surfaces of that forward run (as
  :func:`femreg_fenicsx.experiments.synthetic_targets` makes them), estimated with each law
  from core E = ``--initial-E`` (195, the README's) with ``EstimateOptions(max_iterations=
  --max-iterations)``, otherwise defaults: the cross-model cases (NH targets → linear
  model, linear targets → NH model) and the same-law controls. Reported: recovered E,
  error against 150, iterations, stop reason, trusted / trust warnings, RMS surface
  distance, seconds, Newton failures the line search backed off from, Newton iterations.
  A case that raises (e.g. ``NewtonError`` after 20 failed trial steps) is recorded as
  failed, not fatal.

The JSON is rewritten after every case, so a partial run keeps what it measured; ``--cases``
runs a subset and merges it into the existing JSON (same ``--mesh-size``).

Wall-clock times on a shared, noisy 2-core machine (the 1-minute load average is recorded
with every case): read them as ±50 %.

Writes ``<out>/law_<env>.json``, ``.md`` and ``.png``.

Run::

    PYTHONPATH=. .venv/bin/python benchmarks/bench_law.py --out benchmarks/results
    PYTHONPATH=. .venv/bin/python benchmarks/bench_law.py --cases nh:lin lin:nh --inward 0.75
"""

from __future__ import annotations

from mpi4py import MPI

import argparse
import datetime
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import femreg_fenicsx  # noqa: F401, I001  (before petsc4py: the PyPI wheel must be initialised first)
from femreg_fenicsx import FemregError, mesh
from femreg_fenicsx.experiments import inward_radial
from femreg_fenicsx.misfit import target_from_displacement
from femreg_fenicsx.nonlinear import forward_problem
from femreg_fenicsx.optimizer import EstimateOptions, estimate
from femreg_fenicsx.reduced import ReducedFunctional
from femreg_fenicsx.report import markdown_table

comm = MPI.COMM_WORLD
E_TRUE = 150.0
OUTER_RADIUS = 3.75
LAWS = {"lin": "linear", "nh": "neo-hookean"}
SHORT = {v: k for k, v in LAWS.items()}
ALL_CASES = ("lin:lin", "nh:lin", "lin:nh", "nh:nh")  # targets' law : model's law


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def tmax(dt: float) -> float:
    return comm.allreduce(dt, op=MPI.MAX)


sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import default_env, machine_info, rerender, write_results  # noqa: E402  (shared with the other benchmarks)


def stamp() -> dict[str, object]:
    return {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "loadavg": list(os.getloadavg())}


class _Count(logging.Handler):
    """Counts the optimizer's "a trial step failed" warnings (Newton failures backed off)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.n = 0

    def emit(self, record: logging.LogRecord) -> None:
        if "trial step failed" in record.getMessage():
            self.n += 1


def scene(law: str, h: float, E_inner: float):
    return mesh.two_spheres_scene(E_inner=E_inner, mesh_size=h).replace(law=law)


def mean_radial(fp, u, name: str) -> float:
    X = fp.surfaces[name].coords
    d = fp.surface_displacement(u, name)
    return float(np.mean(np.sum(d * X, axis=1) / np.linalg.norm(X, axis=1)))


def forward(md, h: float, law: str, inward: float) -> tuple[dict[str, Any], dict | None]:
    """Forward run of ``law`` at E = 150 with the outer sphere moved inward: numbers and targets
    (None when Newton fails)."""
    fp = forward_problem(scene(law, h, E_TRUE), md, options_prefix=f"bl_{SHORT[law]}_tg_")
    st = stamp()
    comm.Barrier()
    t0 = time.perf_counter()
    rec: dict[str, Any] = {"law": law, "inward": inward, "dofs": fp.dofs, "start": st}
    try:
        u, reactions = fp.solve_prescribed({b.name: inward_radial(inward)
                                    for b in fp.scene.boundaries_with("force")})
    except FemregError as err:
        rec.update(seconds=tmax(time.perf_counter() - t0), failed=f"{type(err).__name__}: {err}")
        fp.destroy()
        return rec, None
    rec["seconds"] = tmax(time.perf_counter() - t0)
    rec["inner_u_r"] = mean_radial(fp, u, "inner_surface")
    rec["outer_u_r"] = mean_radial(fp, u, "outer_surface")
    rec["newton_iterations"] = int(getattr(fp, "newton_iterations", 0))
    if law != "linear":  # can the model reach this state under its own reactions as dead loads?
        X = fp.surfaces["inner_surface"].coords
        t1 = time.perf_counter()
        try:
            u2 = fp.solve_forces(reactions)
            d = fp.surface_displacement(u2, "inner_surface")
            rec["force_resolve"] = {"ok": True, "inner_u_r": float(np.mean(
                np.sum(d * X, axis=1) / np.linalg.norm(X, axis=1)))}
            u2.destroy()
        except FemregError as err:
            rec["force_resolve"] = {"ok": False, "failed": f"{type(err).__name__}: {err}"}
        rec["force_resolve"]["seconds"] = tmax(time.perf_counter() - t1)
    targets = {n: target_from_displacement(n, fp.surfaces[n].coords, fp.surface_triangles(n),
                                           fp.surface_displacement(u, n)) for n in fp.surfaces}
    u.destroy()
    fp.destroy()
    return rec, targets


def estimate_case(md, h: float, targets: dict, target_law: str, model_law: str, inward: float,
                  E0: float, max_iterations: int) -> dict[str, Any]:
    rec: dict[str, Any] = {"targets_law": target_law, "model_law": model_law, "inward": inward,
                           "initial_E": E0, "start": stamp()}
    counter = _Count()
    logging.getLogger("femreg_fenicsx.optimizer").addHandler(counter)
    fp = forward_problem(scene(model_law, h, E0), md)
    comm.Barrier()
    t0 = time.perf_counter()
    try:
        res = estimate(ReducedFunctional(fp, targets),
                       EstimateOptions(max_iterations=max_iterations))
    except FemregError as err:
        rec["failed"] = f"{type(err).__name__}: {err}"
        res = None
    rec["seconds"] = tmax(time.perf_counter() - t0)
    logging.getLogger("femreg_fenicsx.optimizer").removeHandler(counter)
    rec["newton_failures_backed_off"] = counter.n
    rec["newton_iterations"] = int(getattr(fp, "newton_iterations", 0))
    if res is not None:
        e = float(res.E["inner"])
        rec.update(recovered_E=e, rel_error=e / E_TRUE - 1, iterations=int(res.iterations),
                   reason=res.reason, trusted=bool(res.trusted), warnings=list(res.warnings),
                   rms_error=float(res.rms_error), phi=float(res.phi),
                   lnE_std=res.lnE_std, estimate_s=float(res.timings["total_s"]),
                   factorizations=int(fp.stats.factorizations))
    rec["end"] = stamp()
    fp.destroy()
    return rec


# --- reports ----------------------------------------------------------------------------------

def _pct(v: float) -> str:
    return f"{100 * v:+.1f} %"


def markdown(res: dict[str, Any]) -> str:
    m = res["versions"]
    lines = [f"# Linear against neo-Hookean on the two-sphere scene ({res['env']})", "",
             f"git {res.get('library_commit') or res.get('git_commit')}, {res['date']}, "
             f"{res['ranks']} rank(s); DOLFINx "
             f"{m.get('dolfinx')}, PETSc {m.get('petsc')}; mesh size {res['h']} "
             f"({res.get('dofs')} dofs), core E = {E_TRUE:g}, outer E = 10, outer sphere "
             f"moved inward (outer radius {OUTER_RADIUS}); same-mesh targets; estimates from "
             f"core E = {res['initial_E']:g}, max_iterations = {res['max_iterations']}, "
             "other options default.", ""]
    if res.get("note"):
        lines += [f"Note: {res['note']}", ""]
    lines += ["## Forward", ""]
    rows = []
    for r in res["forward"]:
        comp = f"{r['inward']:g} ({100 * r['inward'] / OUTER_RADIUS:.0f} %)"
        if "failed" in r:
            rows.append([comp, r["law"], "**failed**", r["failed"], "–", f"{r['seconds']:.1f}",
                         "–", f"{r['start']['loadavg'][0]:.1f}"])
            continue
        fr = r.get("force_resolve")
        resolve = "–" if fr is None else (f"ok: inner u_r {fr['inner_u_r']:.4f}" if fr["ok"]
                                          else f"**failed**: {fr['failed']}")
        rows.append([comp, r["law"], f"{r['inner_u_r']:.4f}", f"{r['outer_u_r']:.4f}",
                     r["newton_iterations"] or "–", f"{r['seconds']:.1f}", resolve,
                     f"{r['start']['loadavg'][0]:.1f}"])
    lines += [markdown_table(["inward", "law", "inner surface mean u_r", "outer surface mean u_r",
                              "Newton its", "s", "its own reactions as dead loads, from u = 0",
                              "load"], rows), ""]
    fw = {(r["law"], r["inward"]): r for r in res["forward"] if "failed" not in r}
    for inward in sorted({r["inward"] for r in res["forward"]}):
        a, b = fw.get(("neo-hookean", inward)), fw.get(("linear", inward))
        if a and b:
            lines.append(f"* inward {inward:g}: neo-Hookean / linear inner u_r = "
                         f"{a['inner_u_r'] / b['inner_u_r']:.2f}")
    lines += ["", "## Estimation (targets' law → model's law)", ""]
    rows = []
    for r in res["estimates"]:
        comp = f"{r['inward']:g} ({100 * r['inward'] / OUTER_RADIUS:.0f} %)"
        case = f"{r['targets_law']} → {r['model_law']}"
        load = f"{r['start']['loadavg'][0]:.1f}–{r['end']['loadavg'][0]:.1f}"
        if "failed" in r:
            rows.append([comp, case, "**failed**", "–", "–", r["failed"], "–", "–",
                         f"{r['seconds']:.0f}", r["newton_failures_backed_off"], load])
            continue
        trust = "yes" if r["trusted"] else "**no**: " + "; ".join(r["warnings"])
        rows.append([comp, case, f"{r['recovered_E']:.2f}", _pct(r["rel_error"]),
                     r["iterations"], r["reason"], trust, f"{r['rms_error']:.3g}",
                     f"{r['seconds']:.0f}", r["newton_failures_backed_off"], load])
    lines += [markdown_table(["inward", "case", "recovered E", "error vs 150", "its", "reason",
                              "trusted", "RMS distance", "s", "Newton failures backed off",
                              "load"], rows), ""]
    return "\n".join(lines)


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    fw = [r for r in res["forward"] if "failed" not in r]
    for law, mk in (("linear", "o-"), ("neo-hookean", "s-")):
        pts = sorted((r["inward"], r["inner_u_r"]) for r in fw if r["law"] == law)
        if pts:
            ax1.plot([100 * p[0] / OUTER_RADIUS for p in pts], [p[1] for p in pts], mk,
                     label=law)
    ax1.set_xlabel("compression of the outer sphere (%)")
    ax1.set_ylabel("inner surface mean u_r")
    ax1.set_title("forward, core E = 150")
    ax1.legend()
    ests = res["estimates"]
    labels, vals, colors = [], [], []
    for r in ests:
        labels.append(f"{100 * r['inward'] / OUTER_RADIUS:.0f} % {SHORT[r['targets_law']]}"
                      f"→{SHORT[r['model_law']]}")
        ok = "failed" not in r
        vals.append(r["recovered_E"] if ok else 0.0)
        colors.append("tab:red" if not ok else ("tab:green" if r["trusted"] else "tab:orange"))
    ax2.bar(range(len(vals)), vals, color=colors)
    for i, r in enumerate(ests):
        if "failed" in r:
            ax2.text(i, 5, "failed\n(Newton)", color="tab:red", ha="center", fontsize=8)
    ax2.axhline(E_TRUE, color="k", ls="--", lw=1, label="true E = 150")
    ax2.set_xticks(range(len(vals)))
    ax2.set_xticklabels(labels, rotation=45, ha="right", fontsize=8)
    ax2.set_ylabel("recovered core E")
    ax2.set_title("estimates (green trusted, orange untrusted, red failed)")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--mesh-size", type=float, default=0.5)
    p.add_argument("--inward", type=float, nargs="+", default=[0.375, 0.75],
                   help="inward displacements of the outer sphere (default 0.375 0.75)")
    p.add_argument("--cases", nargs="*", default=list(ALL_CASES), choices=ALL_CASES,
                   help="targets:model laws (default all four; none: the forward part only)")
    p.add_argument("--initial-E", type=float, default=195.0)
    p.add_argument("--max-iterations", type=int, default=150)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    p.add_argument("--env", default=None, help="name of this environment in the file names")
    p.add_argument("--report-only", action="store_true",
                   help="only re-render .md/.png from an existing JSON")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    env = args.env or default_env()
    stem = args.out / f"law_{env}"
    if args.report_only:
        rerender(stem, markdown, plot)
        return 0
    h = args.mesh_size
    res: dict[str, Any] = {"benchmark": "law_two_spheres", "env": env, **machine_info(), "h": h,
                           "initial_E": args.initial_E, "max_iterations": args.max_iterations,
                           "forward": [], "estimates": []}
    old = Path(f"{stem}.json")
    if old.exists():
        prev = json.loads(old.read_text())
        if prev.get("h") == h:  # merge: keep the cases not re-run now
            res["forward"] = [r for r in prev["forward"] if r["inward"] not in args.inward]
            res["estimates"] = [r for r in prev["estimates"]
                                if not (r["inward"] in args.inward and
                                        f"{SHORT[r['targets_law']]}:{SHORT[r['model_law']]}"
                                        in args.cases)]
    args.out.mkdir(parents=True, exist_ok=True)

    def save() -> None:
        res["forward"].sort(key=lambda r: (r["inward"], r["law"]))
        order = {c: i for i, c in enumerate(ALL_CASES)}
        res["estimates"].sort(key=lambda r: (r["inward"], order[
            f"{SHORT[r['targets_law']]}:{SHORT[r['model_law']]}"]))
        write_results(stem, res, markdown, plot, echo=False)

    md = mesh.two_spheres(comm, mesh_size=h)
    say(f"law benchmark {env}: h={h}, inward {args.inward}, cases {args.cases}")
    t_all = time.perf_counter()
    for inward in args.inward:
        targets = {}
        for law in ("linear", "neo-hookean"):
            rec, tg = forward(md, h, law, inward)
            res["dofs"] = rec["dofs"]
            res["forward"].append(rec)
            targets[law] = tg
            say(f"  forward {law:<11} inward {inward}: " + (
                rec.get("failed", "") or f"inner u_r {rec['inner_u_r']:.4f}, outer u_r "
                f"{rec['outer_u_r']:.4f}, {rec['seconds']:.1f} s, load {rec['start']['loadavg'][0]:.2f}"))
        save()
        for case in ALL_CASES:
            if case not in args.cases:
                continue
            tl, ml = (LAWS[s] for s in case.split(":"))
            if targets[tl] is None:
                say(f"  {case} inward {inward}: no targets (forward failed)")
                continue
            r = estimate_case(md, h, targets[tl], tl, ml, inward, args.initial_E,
                              args.max_iterations)
            res["estimates"].append(r)
            save()
            say(f"  {case:<7} inward {inward}: " + (
                r.get("failed", "")[:200] if "failed" in r else
                f"E {r['recovered_E']:.3f} ({100 * r['rel_error']:+.2f} %), {r['iterations']} its,"
                f" {r['reason']}, trusted {r['trusted']}, rms {r['rms_error']:.3g}")
                + f", {r['seconds']:.0f} s, Newton failures backed off "
                f"{r['newton_failures_backed_off']}, load {r['start']['loadavg'][0]:.2f}–"
                f"{r['end']['loadavg'][0]:.2f}")
    res["wall_s"] = tmax(time.perf_counter() - t_all)
    save()
    if comm.rank == 0:
        print(markdown(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
