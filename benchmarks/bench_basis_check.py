#!/usr/bin/env python3
"""The basis check (issue 11): does E move when the force basis is enriched?

Each case is estimated with the polynomial force basis of degree 4 and
``EstimateOptions(basis_check=True)``: E again with degree 6 from the answer
(:func:`femreg_fenicsx.optimizer.basis_check`). Reported per case: the error of E, its
reported std, the error in stds, the check's change of ln E in stds, and whether the result
is trusted (the check warns beyond ``BASIS_CHECK_STDS``). Cases: Table 1 (same-mesh exact
targets at h 0.8: the load is in the basis), Table 1 from a twice-finer target mesh with
noise σ 0.0375 (PN-smoothed), the two spheres under a smooth pinch no basis contains (exact,
from bench_force_basis.py), and the curved tube (h 0.6) bent (its core E undetermined)
and pinched, exact targets.

Writes ``<out>/basis_check_<env>.json``, ``.md`` and ``.png``.

Run::

    PYTHONPATH=. .venv/bin/python benchmarks/bench_basis_check.py
    PYTHONPATH=. .venv/bin/python benchmarks/bench_basis_check.py --quick   # Table 1 exact only
"""

from __future__ import annotations

from mpi4py import MPI

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must be initialised before petsc4py)

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_force_basis  # noqa: E402
from _machine import default_env, machine_info, write_results  # noqa: E402

from femreg_fenicsx import mesh as meshmod  # noqa: E402
from femreg_fenicsx.experiments import synthetic_targets, table1_case  # noqa: E402
from femreg_fenicsx.forward import ForwardProblem  # noqa: E402
from femreg_fenicsx.optimizer import BASIS_CHECK_STDS, EstimateOptions, estimate  # noqa: E402
from femreg_fenicsx.reduced import ReducedFunctional  # noqa: E402
from femreg_fenicsx.report import write_json  # noqa: E402

comm = MPI.COMM_WORLD


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def row(case: str, res: Any, true: float, name: str, seconds: float) -> dict[str, Any]:
    std = (res.lnE_std or {}).get(name)
    ln_err = math.log(res.E[name] / true)
    bc = res.basis_check
    return {"case": case, "true_E": true, "E": res.E[name], "error": res.E[name] / true - 1,
            "std": std, "error_in_std": abs(ln_err) / std if std else None,
            "richer_E": bc["E"][name], "richer_error": bc["E"][name] / true - 1,
            "change_in_std": bc["in_std"][name], "check_iterations": bc["iterations"],
            "iterations": res.iterations, "trusted": res.trusted, "warnings": res.warnings,
            "basis_warning": any("richer force basis" in w for w in res.warnings),
            "seconds": seconds, "check_seconds": bc["seconds"]}


def cases(quick: bool):
    opts = EstimateOptions(force_basis="polynomial", basis_check=True, max_iterations=1500)
    md = meshmod.two_spheres(comm, mesh_size=0.8)
    for E, E0 in ((150.0, 200.0), (450.0, 500.0)):
        t = time.perf_counter()
        _, res, rf = table1_case(md, true_E=E, initial_E=E0, mesh_size=0.8, options=opts)
        rf.fp.destroy()
        yield row(f"Table 1 {E:g}, exact", res, E, "inner", time.perf_counter() - t)
    if quick:
        return
    md2 = meshmod.two_spheres(comm, mesh_size=0.4)
    t = time.perf_counter()
    noisy = EstimateOptions(force_basis="polynomial", basis_check=True, noise_fraction=0.1)
    _, res, rf = table1_case(md, true_E=150.0, initial_E=200.0, mesh_size=0.8,
                             target_meshdata=md2, smooth=2, noise=0.0375, options=noisy)
    rf.fp.destroy()
    yield row("Table 1 150, finer noisy targets", res, 150.0, "inner", time.perf_counter() - t)
    bench_force_basis.PROFILE["value"] = "smooth"
    scene = meshmod.two_spheres_scene(mesh_size=0.8)
    for E, E0 in ((50.0, 100.0), (150.0, 200.0), (450.0, 500.0)):
        targets, _ = bench_force_basis.make_targets(scene, md, E, 60.0, 0.0, 0)
        t = time.perf_counter()
        rf = ReducedFunctional(ForwardProblem(scene.with_E({"inner": E0}), md), targets)
        res = estimate(rf, opts)
        rf.fp.destroy()
        yield row(f"spheres, smooth pinch {E:g}, exact", res, E, "inner",
                  time.perf_counter() - t)
    tube = meshmod.curved_tube_scene(mesh_size=0.6)
    tmd = meshmod.for_scene(tube, comm)
    for label, load, E0 in (("bent", (0.015, 0.0), 200.0), ("bent", (0.015, 0.0), 33.3),
                            ("pinched", (0.0, 1.5), 200.0)):
        targets = synthetic_targets(tube, tmd, E_true={"core": 100.0}, tube=load)
        t = time.perf_counter()
        rf = ReducedFunctional(ForwardProblem(tube.with_E({"core": E0}), tmd, reuse="krylov"),
                               targets)
        res = estimate(rf, opts)
        rf.fp.destroy()
        yield row(f"tube {label} from {E0:g}, exact", res, 100.0, "core",
                  time.perf_counter() - t)


def _f(v: float | None, fmt: str) -> str:
    return "–" if v is None else format(v, fmt)


def markdown(res: dict[str, Any]) -> str:
    lines = [f"Polynomial degree 4, basis check with degree 6 (warns beyond "
             f"{res['settings']['stds']:g} stds); {res['env']}, commit {res.get('git_commit')}.",
             "", "| case | E error | std | error / std | degree 6: E error | change / std | "
             "trusted | s (check) |", "|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        lines.append(f"| {r['case']} | {100 * r['error']:+.2f} % | "
                     f"{_f(None if r['std'] is None else 100 * r['std'], '.2g')} % | "
                     f"{_f(r['error_in_std'], '.1f')} | {100 * r['richer_error']:+.2f} % | "
                     f"{_f(r['change_in_std'], '.1f')} | "
                     f"{'yes' if r['trusted'] else 'no' + (' (basis)' if r['basis_warning'] else '')} | "
                     f"{r['seconds']:.0f} ({r['check_seconds']:.0f}) |")
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    runs = [r for r in res["runs"] if r["error_in_std"] is not None
            and r["change_in_std"] is not None]
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in runs:
        ax.scatter(r["change_in_std"], r["error_in_std"],
                   color="C3" if r["basis_warning"] else "C0")
        ax.annotate(r["case"], (r["change_in_std"], r["error_in_std"]), fontsize=6)
    ax.axvline(res["settings"]["stds"], color="gray", lw=0.8, ls="--")
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("basis check: |Δ ln E| / std")
    ax.set_ylabel("|ln(E / E_true)| / std")
    ax.set_title("does the basis check see the error? (red: warned)", fontsize=9)
    fig.text(0.01, 0.01, f"{res['env']} · {res.get('git_commit')}", fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--quick", action="store_true", help="Table 1 exact cases only")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--env", default=None)
    args = p.parse_args(argv)
    env = args.env or default_env()
    stem = args.out / f"basis_check_{env}{'_quick' if args.quick else ''}"
    res: dict[str, Any] = {"benchmark": "basis_check", "env": env, **machine_info(),
                           "settings": {"degree": 4, "richer": 6, "stds": BASIS_CHECK_STDS},
                           "runs": []}
    for r in cases(args.quick):
        res["runs"].append(r)
        say(f"{r['case']}: E {100 * r['error']:+.2f} % (std {r['std']}), degree 6 "
            f"{100 * r['richer_error']:+.2f} %, change {r['change_in_std']} std, "
            f"{'trusted' if r['trusted'] else 'flagged'}")
        write_json(Path(f"{stem}.json"), res, comm)
    write_results(stem, res, markdown, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
