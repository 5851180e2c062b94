#!/usr/bin/env python3
"""Noisy targets: Table 1 with targets from a twice-finer mesh plus Gaussian vertex noise,
against the accuracy the noise allows at all.

For each noise seed, the nine Table 1 cases are run (case k draws its noise with seed
``seed + k``) with the settings the goal needs: a polynomial force basis (nodal forces
leave E undetermined under noise: more force unknowns than distance residuals), targets
denoised by local quadric fits over ``--denoise`` and PN-smoothed, and stopping floored at
10 % of the residuals' uncertainty (``noise_fraction=0.1``). Goal: every case within
5 % at σ = 1 % of the outer radius (0.0375).

The bound: the linearized (Cramér–Rao) standard deviation of ln E at the true E for the same
parametrization (E, force basis, rigid translations) and noise σ on the normal distance,
with the residual Jacobian evaluated at the moving vertices and weighted by (target
vertices / moving vertices) of each surface — what an estimator that used every target
vertex could reach — and the same with one residual of full σ per moving vertex.

Writes ``<out>/noise_<env>.json``, ``.md`` and ``.png``.

Run::

    PYTHONPATH=. /usr/bin/python3 benchmarks/bench_noise.py                 # h 0.34, seeds 0 100
    PYTHONPATH=. /usr/bin/python3 benchmarks/bench_noise.py --quick         # CI-sized
    PYTHONPATH=. /usr/bin/python3 benchmarks/bench_noise.py --from out/noise34_s0 out/noise34_s100
      (takes the cases from ``femreg table1 ... -o DIR`` runs with the same settings)
"""

from __future__ import annotations

from mpi4py import MPI

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must be initialised before petsc4py)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import default_env, machine_info, write_results  # noqa: E402

from femreg_fenicsx.experiments import (  # noqa: E402
    PAPER_TABLE1,
    inward_radial,
    synthetic_targets,
    table1,
)
from femreg_fenicsx.forward import ForwardProblem  # noqa: E402
from femreg_fenicsx.mesh import two_spheres, two_spheres_scene  # noqa: E402
from femreg_fenicsx.optimizer import EstimateOptions  # noqa: E402
from femreg_fenicsx.reduced import ReducedFunctional  # noqa: E402
from femreg_fenicsx.report import write_json  # noqa: E402

comm = MPI.COMM_WORLD


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def linearized_std(h: float, h_target: float, true_E: list[float], sigma: float,
                   degree: int) -> list[dict[str, float]]:
    """std(ln E) of the linearized least-squares problem at each true E (see module doc)."""
    md, md_t = two_spheres(comm, mesh_size=h), two_spheres(comm, mesh_size=h_target)
    fp_t = ForwardProblem(two_spheres_scene(mesh_size=h_target), md_t)
    n_target = {n: fp_t.surfaces[n].size for n in fp_t.surfaces}
    fp_t.destroy()
    out = []
    for E in true_E:
        scene = two_spheres_scene(E_inner=E, mesh_size=h)
        fp = ForwardProblem(scene, md)
        names = list(fp.surfaces)
        normal = {n: fp.surfaces[n].coords / np.linalg.norm(fp.surfaces[n].coords, axis=1)[:, None]
                  for n in names}

        def radial(u, fp=fp, names=names, normal=normal):
            return np.concatenate([np.einsum("ij,ij->i", fp.surface_displacement(u, n), normal[n])
                                   for n in names])

        u, _ = fp.solve_prescribed({b.name: inward_radial(0.75)
                                    for b in scene.boundaries_with("force")})
        y = fp.K.createVecLeft()
        fp.K_j[0].mult(u, y)
        y.scale(-E)
        du = fp.solve(y, project=True)
        cols = [radial(du)]  # ∂(normal displacement)/∂ ln E
        for v in (y, du, u):
            v.destroy()
        targets = synthetic_targets(scene, md, E_true={"inner": E}, inward=0.75)
        B = ReducedFunctional(fp, targets).polynomial_force_basis(degree)  # rigid-free
        dtn = fp.dirichlet_to_neumann()
        for k in range(B.shape[1]):
            uk = fp.solve_forces(dtn.apply(B[:, k]), project=True)
            cols.append(radial(uk))
            uk.destroy()
        dtn.destroy()
        for k in range(3):  # the rigid translations of a floating scene
            cols.append(np.concatenate([normal[n][:, k] for n in names]))
        J = np.array(cols).T
        n_moving = [fp.surfaces[n].size for n in names]
        row = {"true_E": E, "parameters": J.shape[1]}
        for key, w in (("all_target_vertices", [n_target[n] / m for n, m in zip(names, n_moving)]),
                       ("moving_vertices", [1.0] * len(names))):
            sw = np.concatenate([np.full(m, np.sqrt(wi) / sigma) for m, wi in zip(n_moving, w)])
            jE, JF = sw * J[:, 0], sw[:, None] * J[:, 1:]
            U, sv, _ = np.linalg.svd(JF, full_matrices=False)
            U = U[:, sv > 1e-9 * sv[0]]
            r = jE - U @ (U.T @ jE)  # the part of the E column no force pattern can produce
            row[key] = float(1.0 / np.linalg.norm(r))
        out.append(row)
        fp.destroy()
    return out


def markdown(res: dict[str, Any]) -> str:
    s = res["settings"]
    lines = [f"# Noisy targets ({res['env']}, {res['ranks']} rank(s), git {res.get('git_commit')})",
             "",
             f"Mesh size {s['h']}, targets from {s['h_target']} with Gaussian noise σ = "
             f"{s['noise']} on every vertex, denoised over radius {s['denoise']}, PN-smoothed "
             f"({s['smooth']} levels), force basis {s['force_basis']} (degree "
             f"{s['force_degree']}). Bound: linearized std of ln E (all target vertices / "
             "moving vertices only).", ""]
    seeds = list(res["runs"])
    head = "| true E | initial E | " + " | ".join(f"seed {k}: error (its)" for k in seeds)
    lines += [head + " | bound 1σ | 1σ moving only |",
              "|" + "---|" * (4 + len(seeds))]
    bound = {b["true_E"]: b for b in res.get("bound", [])}
    for i, Et in enumerate(res["true_E"]):
        cells = []
        for k in seeds:
            r = res["runs"][k]["cases"][i] if i < len(res["runs"][k]["cases"]) else None
            cells.append("—" if r is None else
                         f"{100 * r['rel_error']:+.2f}% ({r['iterations']})")
        b = bound.get(Et)
        lines.append(f"| {Et:g} | {res['initial_E'][i]:g} | " + " | ".join(cells) + " | "
                     + (f"{100 * b['all_target_vertices']:.2f}% | {100 * b['moving_vertices']:.2f}% |"
                        if b else "— | — |"))
    for k in seeds:
        c = res["runs"][k]["cases"]
        errs = [abs(r["rel_error"]) for r in c]
        lines.append("")
        lines.append(f"Seed {k}: largest |error| {100 * max(errs):.2f}%, "
                     f"{sum(r['iterations'] for r in c)} iterations, "
                     f"{sum(r['seconds'] for r in c):.0f} s; within 5 %: "
                     f"{sum(e < 0.05 for e in errs)}/{len(errs)}.")
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(7, 4.2))
    if res.get("bound"):
        E = [b["true_E"] for b in res["bound"]]
        s = np.array([b["all_target_vertices"] for b in res["bound"]]) * 100
        ax.fill_between(E, -2 * s, 2 * s, color="0.85", label="±2σ linearized bound")
    for k, run in res["runs"].items():
        c = run["cases"]
        ax.plot([r["true_E"] for r in c], [100 * r["rel_error"] for r in c], "o-",
                label=f"seed {k}")
    ax.plot(PAPER_TABLE1["true_E"], PAPER_TABLE1["rel_error_pct"], "x--", color="k",
            label="paper (no noise)")
    ax.axhline(5, color="r", lw=0.8)
    ax.axhline(-5, color="r", lw=0.8)
    ax.set_xlabel("true inner E")
    ax.set_ylabel("error of recovered E [%]")
    ax.set_title(f"σ = {res['settings']['noise']}, h = {res['settings']['h']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--h", type=float, default=None, help="mesh size (default 0.34; 0.8 --quick)")
    p.add_argument("--h-target", type=float, default=None, help="target mesh size (h / 2)")
    p.add_argument("--noise", type=float, default=0.0375)
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="default 0 100")
    p.add_argument("--denoise", type=float, default=None, help="default 1.5 h")
    p.add_argument("--force-basis", default="polynomial", choices=["nodal", "polynomial"])
    p.add_argument("--force-degree", type=int, default=4)
    p.add_argument("--quick", action="store_true", help="coarse mesh, two cases, one seed")
    p.add_argument("--from", dest="from_dirs", nargs="+", type=Path, default=[],
                   help="femreg table1 output directories to take runs from")
    p.add_argument("--no-bound", action="store_true")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    p.add_argument("--env", default=None)
    args = p.parse_args(argv)
    h = args.h or (0.8 if args.quick else 0.34)
    h_t = args.h_target or h / 2
    denoise = round(1.5 * h, 6) if args.denoise is None else args.denoise
    seeds = args.seeds or ([0] if args.quick else [0, 100])
    true_E = [50.0, 450.0] if args.quick else [float(v) for v in PAPER_TABLE1["true_E"]]
    init_E = [100.0, 500.0] if args.quick else [float(v) for v in PAPER_TABLE1["initial_E"]]
    opts = EstimateOptions(force_basis=args.force_basis, force_degree=args.force_degree,
                           noise_fraction=0.1)
    env = args.env or default_env()
    stem = args.out / f"noise_{env}"
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("femreg_fenicsx.experiments").setLevel(logging.INFO)
    settings = {"h": h, "h_target": h_t, "noise": args.noise, "denoise": denoise, "smooth": 2,
                "force_basis": args.force_basis, "force_degree": args.force_degree,
                "options": dataclasses.asdict(opts)}
    res = {"benchmark": "noise_two_spheres", "env": env, "ranks": comm.size,
           **machine_info(), "settings": settings, "true_E": true_E, "initial_E": init_E,
           "runs": {}}
    for d in args.from_dirs:  # runs made with femreg table1 and the same settings
        data = json.loads((d / "table1.json").read_text())
        got = (data["mesh_size"], data["target_mesh_size"], data["noise"],
               data.get("denoise_targets"), data["options"].get("noise_fraction"),
               data["options"]["force_basis"])
        want = (h, h_t, args.noise, denoise, opts.noise_fraction, args.force_basis)
        if None in got or not np.allclose([float(g) for g in got[:5]],
                                          [float(w) for w in want[:5]]) or got[5] != want[5]:
            raise SystemExit(f"{d}/table1.json has settings {got}, expected {want}")
        res["runs"][str(data["seed"])] = {"source": str(d), "cases": data["cases"]}
    for seed in seeds:
        if str(seed) in res["runs"]:
            continue
        t0 = time.perf_counter()
        say(f"seed {seed}: {len(true_E)} cases at h {h}, targets {h_t}")
        rows = table1(comm, mesh_size=h, true_E=true_E, initial_E=init_E, options=opts,
                      target_mesh_size=h_t, noise=args.noise, seed=seed, denoise=denoise,
                      smooth=2)
        res["runs"][str(seed)] = {"cases": rows, "wall_s": time.perf_counter() - t0}
        write_json(Path(f"{stem}.json"), res, comm)
    if not args.no_bound:
        say("linearized bound ...")
        res["bound"] = linearized_std(h, h_t, true_E, args.noise, args.force_degree)
    write_results(stem, res, markdown, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
