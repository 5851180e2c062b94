#!/usr/bin/env python3
"""Force bases and identifiability on a curved tube: a long bent organ, not a sphere.

The ``curved_tube`` scene (:func:`femreg_fenicsx.mesh.curved_tube_scene`): a bent capsule
(centre-line arc of radius 5 over 120°, tube radius 1.25) with a stiffer core (radius 0.75,
90°), core E estimated against the sheath's 10. Loads (:func:`bending_forces`, rigid part
projected off, each scaled so that the largest displacement of the outer surface is 0.25 =
20 % of the tube radius, the paper's load size relative to its sphere):

* ``bending``: a traction cos(π φ/φ_max) e_r — the middle pushed away from the bend's centre,
  the ends towards it (the bend opens);
* ``pinch``: a pressure cos²(π φ / 2 φ_max) n_z² — top and bottom pressed together around the
  middle (the cross-section squeezed, the bend unchanged);
* ``both``: their sum, each of the same size alone.

Parts (``--parts``):

* ``span``: how much of the true force-node displacement w each basis misses,
  ‖w − B Bᵀ w‖ / ‖w‖, for polynomials of degree 2–8 in global coordinates and the first k
  Laplace–Beltrami eigenfunctions of the outer surface (issue 11: "polynomials in global
  coordinates fit long curved organs poorly").
* ``identify``: the linearized standard deviation of ln E at the truth for residuals of
  σ = 1 % of the tube radius, the forces profiled out — nodal (under the force prior of
  ``profiled_nodal``), polynomial degree 4, Laplace–Beltrami k = 25: whether the scene
  determines E at all under each load, before any optimizer runs.
* ``estimate``: recovered core E (true 100) from 200 and from 33.3, exact same-mesh targets,
  and from both with σ = 1 % noise (denoised over 1.5 h, PN-smoothed 2 levels,
  noise_fraction 0.1), per load and basis, with the result's trust warnings; the two bases
  also in ``mode="profiled"`` (variable projection).

Writes ``<out>/tube_<env>.json``, ``.md`` and ``.png``.

Run::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_tube.py --out benchmarks/results
    .venv/bin/python benchmarks/bench_tube.py --quick
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # noqa: F401  (first: the PyPI wheel must be initialised before petsc4py)

import argparse
import dataclasses
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from mpi4py import MPI

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import default_env, machine_info, write_results  # noqa: E402

from femreg_fenicsx import FemregError  # noqa: E402
from femreg_fenicsx.experiments import synthetic_targets, tube_forces  # noqa: E402
from femreg_fenicsx.forward import ForwardProblem  # noqa: E402
from femreg_fenicsx.mesh import curved_tube_scene, for_scene  # noqa: E402
from femreg_fenicsx.optimizer import EstimateOptions, estimate  # noqa: E402
from femreg_fenicsx.reduced import ReducedFunctional  # noqa: E402
from femreg_fenicsx.report import markdown_table, write_json  # noqa: E402

comm = MPI.COMM_WORLD
RADIUS = 1.25
NOISE = 0.01 * RADIUS
LARGEST = 0.2 * RADIUS
#: a pinch pressure that alone moves the outer surface about as far as a unit bending
#: traction (largest outer displacement at core E 100, h 0.4: bending 1 → 18.8, pinch 1 →
#: 0.166; h 0.6: 16.2 and 0.166)
PINCH_OVER_BENDING = 100.0
TRUE_E = 100.0
#: (bending traction, pinch pressure) of :func:`tube_forces` before scaling to LARGEST
LOADS = {"bending": (1.0, 0.0), "pinch": (0.0, 1.0), "both": (1.0, PINCH_OVER_BENDING)}
BASES = ("nodal", "polynomial d=4", "LB k=25")
#: the estimate part's runs: the bases in the joint mode, and the two bases in the profiled
#: (variable-projection) mode, whose force span S(E) B does not depend on the start
ESTIMATORS = (*BASES, "polynomial d=4 profiled", "LB k=25 profiled")


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


_SCALED: dict[str, tuple[float, float]] = {}  # per load (one scene and mesh per process)


def scaled_load(scene, md, load: str) -> tuple[float, float]:
    """The load's (bending, pinch) scaled to a largest outer displacement of LARGEST at the
    true E (one forward solve per load, kept)."""
    if load not in _SCALED:
        fp = ForwardProblem(scene.with_E({"core": TRUE_E}), md)
        u = fp.solve_forces(tube_forces(fp, *LOADS[load]))
        top = float(np.linalg.norm(fp.surface_displacement(u, "outer_surface"), axis=1).max())
        u.destroy()
        fp.destroy()
        scale = LARGEST / comm.allreduce(top, op=MPI.MAX)
        _SCALED[load] = tuple(scale * v for v in LOADS[load])
    return _SCALED[load]


def make_targets(scene, md, load: str, noise: float, seed: int, h: float) -> dict[str, Any]:
    return synthetic_targets(scene, md, E_true={"core": TRUE_E},
                             tube=scaled_load(scene, md, load), noise=noise, seed=seed,
                             denoise=1.5 * h if noise > 0 else 0.0,
                             smooth=2 if noise > 0 else 0)


def basis_of(rf: ReducedFunctional, name: str) -> np.ndarray:
    kind, n = name.split(" ")
    n = int(n.split("=")[1])
    return rf.polynomial_force_basis(n) if kind == "polynomial" else \
        rf.laplace_beltrami_force_basis(n)


def part_span(scene, md, degrees: list[int], ks: list[int]) -> list[dict[str, Any]]:
    rows = []
    for load in LOADS:
        targets = make_targets(scene, md, load, 0.0, 0, 0.0)
        rf = ReducedFunctional(ForwardProblem(scene.with_E({"core": TRUE_E}), md), targets)
        fp = rf.fp
        dtn = fp.dirichlet_to_neumann()
        w = rf.project_forces(dtn.displacement_of(tube_forces(fp, *scaled_load(scene, md, load))))
        for name in [f"polynomial d={d}" for d in degrees] + [f"LB k={k}" for k in ks]:
            B = basis_of(rf, name)
            r = w - B @ (B.T @ w)
            rows.append({"load": load, "basis": name, "unknowns": int(B.shape[1]),
                         "missed_fraction": float(np.linalg.norm(r) / np.linalg.norm(w))})
            say(f"  span {load} {name}: {B.shape[1]} unknowns, misses "
                f"{rows[-1]['missed_fraction']:.3e}")
        dtn.destroy()
        fp.destroy()
    return rows


def part_identify(scene, md) -> list[dict[str, Any]]:
    """std of ln E at the truth (true E, true forces), σ = NOISE, forces profiled out."""
    rows = []
    for load in LOADS:
        targets = make_targets(scene, md, load, 0.0, 0, 0.0)
        rf = ReducedFunctional(ForwardProblem(scene.with_E({"core": TRUE_E}), md), targets)
        fp = rf.fp
        x = rf.join(np.array([TRUE_E]), tube_forces(fp, *scaled_load(scene, md, load)))
        for name in BASES:
            t0 = time.perf_counter()
            if name == "nodal":
                prof = rf.profiled_nodal(x, NOISE)
                extra = {"cgls_iterations": prof.iterations, "converged": prof.converged}
            else:
                dtn = fp.dirichlet_to_neumann()
                B = basis_of(rf, name)
                prof = rf.profiled_lnE(x, np.stack([dtn.apply(b) for b in B.T], axis=1))
                dtn.destroy()
                extra = {"unknowns": int(B.shape[1])}
            std = float(prof.std(NOISE)[0])
            rows.append({"load": load, "basis": name, "lnE_std": std,
                         "seconds": time.perf_counter() - t0, **extra})
            say(f"  identify {load} {name}: std of ln E {100 * std:.2f} % at σ = {NOISE:g}")
        fp.destroy()
    return rows


def run_case(scene, md, load: str, basis: str, initial_E: float, noise: float, seed: int,
             h: float, max_iterations: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    targets = make_targets(scene, md, load, noise, seed, h)
    fp = ForwardProblem(scene.with_E({"core": initial_E}), md, reuse="krylov")
    rf = ReducedFunctional(fp, targets)
    nf = 0.1 if noise > 0 else 0.0
    mode = "profiled" if basis.endswith("profiled") else "joint"
    if basis == "nodal":
        opts = EstimateOptions(noise_fraction=nf, max_iterations=max_iterations)
    elif basis.startswith("polynomial"):
        opts = EstimateOptions(mode=mode, force_basis="polynomial", force_degree=4,
                               noise_fraction=nf, max_iterations=max_iterations)
    else:
        opts = EstimateOptions(mode=mode, force_basis="laplace-beltrami", force_modes=25,
                               noise_fraction=nf, max_iterations=max_iterations)
    row: dict[str, Any] = {"load": load, "basis": basis, "initial_E": initial_E,
                           "noise": noise, "seed": seed}
    try:
        res = estimate(rf, opts)
        row.update(recovered_E=res.E["core"], rel_error=(res.E["core"] - TRUE_E) / TRUE_E,
                   iterations=res.iterations, reason=res.reason, rms_error=res.rms_error,
                   lnE_std=(res.lnE_std or {}).get("core"), noise_level=res.noise_level,
                   trusted=not res.warnings, warnings=list(res.warnings))
    except FemregError as err:
        row["failed"] = f"{type(err).__name__}: {err}"
    row["seconds"] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    fp.destroy()
    return row


def _warn_short(w: str) -> str:
    for key, short in (("unidentifiable", "unidentifiable"), ("valley", "valley"),
                       ("max_iterations", "cap"), ("CGLS", "std a lower bound (CGLS)"),
                       ("bound", "bound")):
        if key in w:
            return short
    return "other"


def markdown(res: dict[str, Any]) -> str:
    s = res["settings"]
    lines = [f"# Curved tube: force bases and identifiability ({res['env']}, {res['ranks']} "
             f"rank(s), git {res.get('git_commit')})", "",
             f"Curved tube h = {s['h']} ({s.get('dofs', '?')} dofs), core E {TRUE_E:g} against "
             f"the sheath's 10; loads scaled to a largest outer displacement of {LARGEST:g} "
             f"(20 % of the tube radius); noise σ = {NOISE:g} (1 % of the radius).", ""]
    if res.get("span"):
        lines += ["## Span: part of the true force-node displacement outside each basis", ""]
        loads = list(dict.fromkeys(r["load"] for r in res["span"]))
        names = list(dict.fromkeys(r["basis"] for r in res["span"]))
        table = []
        for name in names:
            rr = {r["load"]: r for r in res["span"] if r["basis"] == name}
            table.append([name, rr[loads[0]]["unknowns"]]
                         + [f"{rr[ld]['missed_fraction']:.3f}" for ld in loads])
        lines.append(markdown_table(["basis", "unknowns", *loads], table))
        lines.append("")
    if res.get("identify"):
        lines += [f"## Identifiability: std of ln E at the truth, σ = {NOISE:g}, forces "
                  "profiled out", ""]
        loads = list(dict.fromkeys(r["load"] for r in res["identify"]))
        table = []
        for name in BASES:
            rr = {r["load"]: r for r in res["identify"] if r["basis"] == name}
            table.append([name] + [f"{100 * rr[ld]['lnE_std']:.1f} %" if ld in rr else "—"
                                   for ld in loads])
        lines.append(markdown_table(["basis", *loads], table))
        lines.append("")
    if res.get("estimate"):
        lines += ["## Recovered core E (true 100): error, iterations, std, trust", ""]
        table = []
        for r in res["estimate"]:
            if "failed" in r:
                table.append([r["load"], r["basis"], f"{r['initial_E']:g}", f"{r['noise']:g}",
                              "failed", "", "", "", r["failed"][:60]])
                continue
            warn = ", ".join(sorted({_warn_short(w) for w in r["warnings"]})) or "trusted"
            table.append([r["load"], r["basis"], f"{r['initial_E']:g}", f"{r['noise']:g}",
                          f"{100 * r['rel_error']:+.1f} %", f"{r['iterations']} ({r['reason']})",
                          f"{100 * r['lnE_std']:.1f} %" if r.get("lnE_std") else "—",
                          f"{r['seconds']:.1f}", warn])
        lines.append(markdown_table(["load", "basis", "from E", "noise", "error",
                                     "iterations", "reported std", "seconds", "warnings"],
                                    table))
        lines.append("")
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axes[0]
    for i, load in enumerate(dict.fromkeys(r["load"] for r in res.get("span", []))):
        for prefix, mk in (("polynomial", "s-"), ("LB", "o--")):
            rr = [r for r in res["span"] if r["load"] == load and r["basis"].startswith(prefix)]
            ax.semilogy([r["unknowns"] for r in rr], [r["missed_fraction"] for r in rr], mk,
                        color=f"C{i}", label=f"{load}: {prefix}")
    ax.set_xlabel("unknowns")
    ax.set_ylabel("‖w − BBᵀw‖ / ‖w‖")
    ax.set_title("curved tube: part of w outside the basis")
    ax.legend(fontsize=7)
    ax = axes[1]
    rows = [r for r in res.get("estimate", []) if "rel_error" in r]
    for i, name in enumerate(ESTIMATORS):
        rr = [r for r in rows if r["basis"] == name]
        ax.errorbar([j + 0.1 * i for j, _ in enumerate(rr)], [100 * r["rel_error"] for r in rr],
                    yerr=[100 * (r.get("lnE_std") or 0.0) for r in rr], fmt="o", color=f"C{i}",
                    label=name)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("run (load × start × noise, see the table)")
    ax.set_ylabel("error of recovered core E [%] (bars: reported std)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--h", type=float, default=None, help="mesh size (default 0.4; 0.6 --quick)")
    p.add_argument("--parts", nargs="+", default=["span", "identify", "estimate"])
    p.add_argument("--loads", nargs="+", default=list(LOADS), choices=list(LOADS))
    p.add_argument("--span-degrees", type=int, nargs="+", default=[2, 4, 6, 8])
    p.add_argument("--span-ks", type=int, nargs="+", default=[9, 25, 49, 100])
    p.add_argument("--max-iterations", type=int, default=300)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    p.add_argument("--env", default=None)
    args = p.parse_args(argv)
    h = args.h or (0.6 if args.quick else 0.4)
    for load in list(LOADS):
        if load not in args.loads:
            del LOADS[load]
    env = args.env or default_env()
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"tube_h{h:g}_{env}"
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    scene = curved_tube_scene(E_core=TRUE_E, mesh_size=h)
    md = for_scene(scene, comm)
    fp = ForwardProblem(scene, md)
    dofs = fp.dofs
    fp.destroy()
    res: dict[str, Any] = {"benchmark": "tube", "env": env, "ranks": comm.size,
                           **machine_info(),
                           "settings": {"h": h, "dofs": dofs, "loads": dict(LOADS),
                                        "largest": LARGEST, "noise": NOISE,
                                        "max_iterations": args.max_iterations,
                                        "loadavg_start": list(os.getloadavg())},
                           "estimate": []}
    if "span" in args.parts:
        say("span ...")
        res["span"] = part_span(scene, md, args.span_degrees, args.span_ks)
        write_json(Path(f"{stem}.json"), res, comm)
    if "identify" in args.parts:
        say("identify ...")
        res["identify"] = part_identify(scene, md)
        write_json(Path(f"{stem}.json"), res, comm)
    if "estimate" in args.parts:
        runs = [(200.0, 0.0), (TRUE_E / 3.0, 0.0), (200.0, NOISE), (TRUE_E / 3.0, NOISE)]
        if args.quick:
            runs = runs[:1]
        for load in LOADS:
            for E0, noise in runs:
                for b in ESTIMATORS:
                    row = run_case(scene, md, load, b, E0, noise, 1, h, args.max_iterations)
                    res["estimate"].append(row)
                    say(f"  {load} {b} from {E0:g} noise {noise:g}: "
                        + (row.get("failed") or f"{100 * row['rel_error']:+.1f} % "
                           f"({row['iterations']} its, {row['seconds']:.0f} s, {row['reason']}, "
                           f"std {100 * (row['lnE_std'] or 0):.1f} %, "
                           f"{'trusted' if row['trusted'] else 'not trusted'})"))
                    write_json(Path(f"{stem}.json"), res, comm)
    res["settings"]["loadavg_end"] = list(os.getloadavg())
    res["settings"]["dataclass_options"] = dataclasses.asdict(EstimateOptions())
    write_results(stem, res, markdown, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
