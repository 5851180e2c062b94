#!/usr/bin/env python3
"""Force bases under a load none of them contains: nodal, polynomial, Laplace–Beltrami.

The two-sphere scene (outer E = 10) is loaded not by Table 1's uniform inward displacement
(an affine field: exactly in the polynomial basis) but by a *pinch*: a uniform pressure on two
opposite spherical caps of the outer sphere (half-angle ``--cap-deg`` about ±z, nodal forces =
the P1-consistent pressure load masked to the caps' nodes, equilibrated by symmetry, rigid part
projected off), scaled so that the largest displacement of the outer surface is 0.75 (the
paper's load size). Targets: the deformed moving surfaces of a forward run with the true E on
the same mesh, optionally with Gaussian noise σ on every vertex (σ = 1 % of the outer radius,
0.0375).

Parts (``--parts``):

* ``span``: how much of the true force-node displacement w (the pinch's, rigid part off)
  each basis misses, ‖w − B Bᵀ w‖ / ‖w‖, and its number of unknowns, at the true E = 150.
* ``estimate``: recovered inner E for true E 50, 150, 450 (from 100, 200, 500), noise-free and
  with noise, for nodal forces, polynomial degree 4 and Laplace–Beltrami k in ``--ks``
  (monkeypatched into ``force_basis="polynomial"``). Noisy runs use ``noise_fraction=0.1``
  (as bench_noise.py). Goal of issue 11: every case within 5 % with such a load.

Writes ``<out>/force_basis_<env>.json``, ``.md`` and ``.png``.

Run::

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_force_basis.py --out benchmarks/results
    .venv/bin/python benchmarks/bench_force_basis.py --quick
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
from femreg_fenicsx.forward import ForwardProblem  # noqa: E402
from femreg_fenicsx.mesh import two_spheres, two_spheres_scene  # noqa: E402
from femreg_fenicsx.misfit import target_from_displacement  # noqa: E402
from femreg_fenicsx.optimizer import EstimateOptions, estimate  # noqa: E402
from femreg_fenicsx.reduced import ReducedFunctional  # noqa: E402
from femreg_fenicsx.report import markdown_table, write_json  # noqa: E402

comm = MPI.COMM_WORLD
NOISE = 0.0375  # 1 % of the outer radius 3.75
CASES = ((50.0, 100.0), (150.0, 200.0), (450.0, 500.0))
GOAL = 0.05


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


PROFILE = {"value": "sharp"}  # the caps' pressure profile (set by --profile)


def pinch_forces(fp: ForwardProblem, cap_deg: float) -> np.ndarray:
    """Nodal forces of an inward pressure on the two caps θ < cap_deg about ±z of the force
    boundary (θ the angle from the axis): uniform 1 (``"sharp"``) or cos²(π θ / 2 cap_deg)
    (``"smooth"``, continuous with its slope at the rim); equilibrated (rigid part off)."""
    f = fp.pressure_forces(1.0).reshape(-1, 3)
    X = fp.forces.coords
    theta = np.arccos(np.clip(np.abs(X[:, 2]) / np.linalg.norm(X, axis=1), 0.0, 1.0))
    t0 = np.radians(cap_deg)
    if PROFILE["value"] == "sharp":
        weight = (theta < t0).astype(float)
    else:
        weight = np.where(theta < t0, np.cos(0.5 * np.pi * theta / t0) ** 2, 0.0)
    f = (f * weight[:, None]).ravel()
    Q = fp.force_rigid_basis()
    return f - Q @ (Q.T @ f)


def make_targets(scene, md, true_E: float, cap_deg: float, noise: float, seed: int
                 ) -> tuple[dict[str, Any], float]:
    """Targets of the pinch at the true E, scaled to a largest outer displacement of 0.75."""
    fp = ForwardProblem(scene.with_E({"inner": true_E}), md)
    u = fp.solve_forces(pinch_forces(fp, cap_deg))
    disp = {name: fp.surface_displacement(u, name) for name in fp.surfaces}
    scale = 0.75 / float(np.linalg.norm(disp["outer_surface"], axis=1).max())
    rng = np.random.default_rng(seed)
    targets = {}
    for name, nodes in fp.surfaces.items():
        d = scale * disp[name]
        if noise > 0:
            d = d + rng.normal(scale=noise, size=d.shape)
        targets[name] = target_from_displacement(name, nodes.coords, fp.surface_triangles(name), d)
    u.destroy()
    fp.destroy()
    return targets, scale


def bases(rf: ReducedFunctional, ks: list[int], degrees: list[int]) -> dict[str, np.ndarray]:
    out = {f"polynomial d={d}": rf.polynomial_force_basis(d) for d in degrees}
    out.update({f"LB k={k}": rf.laplace_beltrami_force_basis(k) for k in ks})
    return out


def part_span(md, scene, cap_deg: float, ks: list[int], degrees: list[int]) -> dict[str, Any]:
    targets, scale = make_targets(scene, md, 150.0, cap_deg, 0.0, 0)
    rf = ReducedFunctional(ForwardProblem(scene.with_E({"inner": 150.0}), md), targets)
    fp = rf.fp
    f = scale * pinch_forces(fp, cap_deg)
    dtn = fp.dirichlet_to_neumann()
    w = rf.project_forces(dtn.displacement_of(f))
    rows = []
    for name, B in bases(rf, ks, degrees).items():
        t0 = time.perf_counter()
        r = w - B @ (B.T @ w)
        rows.append({"basis": name, "unknowns": int(B.shape[1]),
                     "missed_fraction": float(np.linalg.norm(r) / np.linalg.norm(w)),
                     "missed_max": float(np.abs(r).max()), "w_max": float(np.abs(w).max()),
                     "seconds": time.perf_counter() - t0})
        say(f"  span {name}: {B.shape[1]} unknowns, misses {rows[-1]['missed_fraction']:.3e}")
    t0 = time.perf_counter()
    rf.laplace_beltrami_force_basis(max(ks))
    t_lb = time.perf_counter() - t0
    dtn.destroy()
    out = {"true_E": 150.0, "force_nodes": fp.forces.size, "moving_vertices":
           sum(n.size for n in fp.surfaces.values()), "rows": rows,
           "lb_basis_seconds_kmax": t_lb}
    fp.destroy()
    return out


def run_case(md, scene, true_E: float, initial_E: float, basis: str, cap_deg: float,
             noise: float, seed: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    targets, _ = make_targets(scene, md, true_E, cap_deg, noise, seed)
    fp = ForwardProblem(scene.with_E({"inner": initial_E}), md, reuse="krylov")
    rf = ReducedFunctional(fp, targets)
    nf = 0.1 if noise > 0 else 0.0
    if basis == "nodal":
        opts = EstimateOptions(noise_fraction=nf)
    else:
        opts = EstimateOptions(force_basis="polynomial", force_degree=4, noise_fraction=nf)
        if basis.startswith("LB"):
            k = int(basis.split("=")[1])
            rf.polynomial_force_basis = lambda degree, rf=rf, k=k: rf.laplace_beltrami_force_basis(k)
    row: dict[str, Any] = {"basis": basis, "true_E": true_E, "initial_E": initial_E,
                           "noise": noise, "seed": seed}
    try:
        res = estimate(rf, opts)
        row.update(recovered_E=res.E["inner"], rel_error=(res.E["inner"] - true_E) / true_E,
                   iterations=res.iterations, reason=res.reason, rms_error=res.rms_error,
                   lnE_std=(res.lnE_std or {}).get("inner"))
    except FemregError as err:
        row["failed"] = f"{type(err).__name__}: {err}"
    row["seconds"] = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    fp.destroy()
    return row


def markdown(res: dict[str, Any]) -> str:
    s = res["settings"]
    lines = [f"# Force bases under a pinch load ({res['env']}, {res['ranks']} rank(s), git "
             f"{res.get('git_commit')})", "",
             f"Two spheres, h = {s['h']}, outer E = 10; load: {s['profile']} pressure on two caps "
             f"of half-angle {s['cap_deg']}° about ±z, largest outer displacement 0.75; targets "
             f"from the same mesh, noise σ = {s['noise']} where marked.", ""]
    if "span" in res:
        sp = res["span"]
        lines += [f"## Span: true force-node displacement missed by each basis (true E "
                  f"{sp['true_E']:g}, {sp['force_nodes']} force nodes, {sp['moving_vertices']} "
                  "moving vertices)", ""]
        lines.append(markdown_table(["basis", "unknowns", "‖w − BBᵀw‖/‖w‖", "max missed / max w"],
                                    [[r["basis"], r["unknowns"], f"{r['missed_fraction']:.3e}",
                                      f"{r['missed_max'] / r['w_max']:.3e}"]
                                     for r in sp["rows"]]))
        lines.append("")
    if res.get("estimate"):
        lines += ["## Recovered inner E (error %, iterations)", ""]
        rows = res["estimate"]
        bases_ = list(dict.fromkeys(r["basis"] for r in rows))
        for noise in sorted({r["noise"] for r in rows}):
            lines.append(f"### noise σ = {noise:g}")
            lines.append("")
            head = ["true E"] + bases_
            table = []
            for Et in sorted({r["true_E"] for r in rows}):
                cells = [f"{Et:g}"]
                for b in bases_:
                    r = next((r for r in rows if r["basis"] == b and r["true_E"] == Et
                              and r["noise"] == noise), None)
                    if r is None:
                        cells.append("—")
                    elif "failed" in r:
                        cells.append("failed")
                    else:
                        cells.append(f"{100 * r['rel_error']:+.2f}% ({r['iterations']})")
                table.append(cells)
            worst = []
            for b in bases_:
                errs = [abs(r["rel_error"]) for r in rows if r["basis"] == b
                        and r["noise"] == noise and "rel_error" in r]
                worst.append(f"{100 * max(errs):.2f}%" if errs else "—")
            table.append(["largest"] + worst)
            lines.append(markdown_table(head, table))
            lines.append("")
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    if "span" in res:
        ax = axes[0]
        for prefix, mk in (("polynomial", "s-"), ("LB", "o-")):
            rr = [r for r in res["span"]["rows"] if r["basis"].startswith(prefix)]
            ax.semilogy([r["unknowns"] for r in rr], [r["missed_fraction"] for r in rr], mk,
                        label=prefix)
            for r in rr:
                ax.annotate(r["basis"].split(" ")[1], (r["unknowns"], r["missed_fraction"]),
                            fontsize=7)
        ax.set_xlabel("unknowns")
        ax.set_ylabel("‖w − BBᵀw‖ / ‖w‖")
        ax.set_title("pinch load: part outside the basis")
        ax.legend()
    ax = axes[1]
    rows = [r for r in res.get("estimate", []) if "rel_error" in r]
    bases_ = list(dict.fromkeys(r["basis"] for r in rows))
    for i, b in enumerate(bases_):
        for noise, mk in ((0.0, "o"), (NOISE, "x")):
            rr = [r for r in rows if r["basis"] == b and r["noise"] == noise]
            if rr:
                ax.plot([r["true_E"] * (1 + 0.03 * (i - len(bases_) / 2)) for r in rr],
                        [100 * r["rel_error"] for r in rr], mk, color=f"C{i}",
                        label=f"{b}{' noisy' if noise else ''}")
    ax.axhline(100 * GOAL, color="r", lw=0.8)
    ax.axhline(-100 * GOAL, color="r", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("true inner E")
    ax.set_ylabel("error of recovered E [%]")
    ax.set_ylim(-30, 30)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def merge(paths: list[Path], out: Path) -> int:
    """One result from several runs of the same settings (their estimate rows joined, the
    first span part); written next to ``out`` under the first file's name."""
    import json  # noqa: PLC0415

    parts = [json.loads(path.read_text()) for path in paths]
    res = parts[0]
    res["merged_from"] = [str(path) for path in paths]
    res["estimate"] = [r for part in parts for r in part.get("estimate", [])]
    span = next((part["span"] for part in parts if "span" in part), None)
    if span is not None:
        res["span"] = span
    res["settings"]["noises"] = sorted({r["noise"] for r in res["estimate"]})
    out.mkdir(parents=True, exist_ok=True)
    write_results(out / paths[0].stem, res, markdown, plot)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--h", type=float, default=None, help="mesh size (default 0.5; 0.8 --quick)")
    p.add_argument("--cap-deg", type=float, default=40.0)
    p.add_argument("--profile", choices=["sharp", "smooth"], default="sharp")
    p.add_argument("--ks", type=int, nargs="+", default=[25, 49, 100])
    p.add_argument("--span-ks", type=int, nargs="+", default=[9, 16, 25, 49, 100, 196])
    p.add_argument("--span-degrees", type=int, nargs="+", default=[2, 4, 6, 8])
    p.add_argument("--bases", nargs="+", default=None,
                   help="default: nodal, polynomial d=4, LB k=<each of --ks>")
    p.add_argument("--noises", type=float, nargs="+", default=[0.0, NOISE])
    p.add_argument("--parts", nargs="+", default=["span", "estimate"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    p.add_argument("--env", default=None)
    p.add_argument("--merge", nargs="+", type=Path, default=[],
                   help="only merge these JSON files (e.g. runs split by noise) into --out")
    args = p.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.out)
    h = args.h or (0.8 if args.quick else 0.5)
    cases = CASES[:1] if args.quick else CASES
    PROFILE["value"] = args.profile
    basis_names = args.bases or (["nodal", "polynomial d=4"] + [f"LB k={k}" for k in args.ks])
    env = args.env or default_env()
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"force_basis_{args.profile}_h{h:g}_{env}"
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    md = two_spheres(comm, mesh_size=h)
    scene = two_spheres_scene(E_inner=100.0, E_outer=10.0, mesh_size=h)
    res: dict[str, Any] = {"benchmark": "force_basis_two_spheres_pinch", "env": env,
                           "ranks": comm.size, **machine_info(),
                           "settings": {"h": h, "cap_deg": args.cap_deg,
                                        "profile": args.profile, "noise": NOISE,
                                        "noises": args.noises, "bases": basis_names,
                                        "cases": [list(c) for c in cases], "seed": args.seed,
                                        "loadavg_start": list(os.getloadavg()),
                                        "options_note": "force basis runs: EstimateOptions("
                                        "force_basis='polynomial', force_degree=4, "
                                        "noise_fraction=0.1 if noisy else 0), LB monkeypatched"},
                           "estimate": []}
    if "span" in args.parts:
        say("span ...")
        res["span"] = part_span(md, scene, args.cap_deg, args.span_ks, args.span_degrees)
        write_json(Path(f"{stem}.json"), res, comm)
    if "estimate" in args.parts:
        for noise in args.noises:
            for k, (Et, E0) in enumerate(cases):
                for b in basis_names:
                    b_key = "nodal" if b == "nodal" else b
                    row = run_case(md, scene, Et, E0, b_key, args.cap_deg, noise,
                                   args.seed + k)
                    res["estimate"].append(row)
                    say(f"  noise {noise:g} true {Et:g} {b}: "
                        + (row.get("failed") or f"{100 * row['rel_error']:+.2f}% "
                           f"({row['iterations']} its, {row['seconds']:.0f} s, {row['reason']})"))
                    write_json(Path(f"{stem}.json"), res, comm)
    res["settings"]["loadavg_end"] = list(os.getloadavg())
    res["settings"]["dataclass_options"] = dataclasses.asdict(EstimateOptions())
    write_results(stem, res, markdown, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
