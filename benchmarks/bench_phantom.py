#!/usr/bin/env python3
"""The paper's clinical case on the pelvis phantom (issue 9): the numbers of its goals.

Two parts, for each "patient" (true prostate E ratio 12 and 35):

* ``same-mesh``: targets are the treatment day's deformed surfaces on the phantom's own mesh
  (the inverse crime: what the estimator can do when the targets are exact); goal E ratio
  within 2 %, RMS surface error ≤ 0.03 cm.
* ``labels``: the whole path a user runs (``femreg phantom-case``): label images on the
  paper's 0.1 × 0.1 × 0.3 cm grid → a new conforming mesh (no inverse crime) → targets from
  the treatment-day labels → estimate → warped image, overlays, landmark errors against
  identity, Demons and B-spline (with and without the calcifications in the images); goals E
  ratio within 10 %, RMS below the voxel size, our landmark errors below every other
  method's, the whole case under 10 minutes.

Writes ``<out>/phantom_<env>.json``, ``.md`` and ``.png``; each labels-in case directory and
its report stays under ``<out>/phantom_cases/``.

Run::

    PYTHONPATH=. .venv/bin/python benchmarks/bench_phantom.py                 # both parts
    PYTHONPATH=. .venv/bin/python benchmarks/bench_phantom.py --parts labels --patients patient1
"""

from __future__ import annotations

from mpi4py import MPI

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must be initialised before petsc4py)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import default_env, machine_info, write_results  # noqa: E402

from femreg_fenicsx import clinical, phantom  # noqa: E402
from femreg_fenicsx import mesh as meshmod  # noqa: E402
from femreg_fenicsx.nonlinear import forward_problem  # noqa: E402
from femreg_fenicsx.optimizer import EstimateOptions, estimate  # noqa: E402
from femreg_fenicsx.reduced import ReducedFunctional  # noqa: E402

comm = MPI.COMM_WORLD


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def same_mesh(patient: str, opts: EstimateOptions) -> dict[str, Any]:
    scene = meshmod.pelvis_phantom_scene()
    t0 = time.perf_counter()
    md = meshmod.for_scene(scene, comm)
    t_mesh = time.perf_counter() - t0
    td = phantom.treatment_day(scene, md, patient)
    fp = forward_problem(scene, md, reuse="krylov")
    rf = ReducedFunctional(fp, td.targets)
    t0 = time.perf_counter()
    res = estimate(rf, opts)
    t_est = time.perf_counter() - t0
    true = td.E["prostate"] / td.E["tissue"]
    after = rf.surface_errors(res.x)
    row = {"patient": patient, "true_ratio": true, "ratio": res.E_ratio["prostate"],
           "error": res.E_ratio["prostate"] / true - 1.0, "iterations": res.iterations,
           "reason": res.reason, "trusted": res.trusted, "rms": res.rms_error,
           "surfaces_after": after, "dofs": fp.dofs, "force_components": rf.n_F,
           "mesh_s": t_mesh, "estimate_s": t_est, "factorizations": fp.stats.factorizations,
           "solves": fp.stats.solves_total}
    fp.destroy()
    say(f"same-mesh {patient}: E ratio {row['ratio']:.4g} (true {true:g}, "
        f"{100 * row['error']:+.2f} %), RMS {row['rms']:.3g} cm, {row['iterations']} its, "
        f"{t_est:.0f} s")
    return row


def labels_in(patient: str, out: Path, opts: EstimateOptions, quick: bool) -> dict[str, Any]:
    t0 = time.perf_counter()
    case = clinical.make_phantom_case(out / f"{patient}_case", patient=patient, overwrite=True)
    t_case = time.perf_counter() - t0
    rep = clinical.run_phantom_case(case.directory, out / f"{patient}_registration",
                                    options=opts, quick=quick, overwrite=True)
    rows = rep["landmarks"]
    voxel = max(rep["voxel"])
    after = rep["surfaces"]["after"]
    rms = float(np.sqrt(np.mean([s["rms"] ** 2 for s in after.values()])))
    return {"patient": patient, "true_ratio": rep["E_ratio"]["true"],
            "ratio": rep["E_ratio"]["estimated"], "error": rep["E_ratio"]["relative_error"],
            "iterations": rep["iterations"], "trusted": rep["trusted"],
            "warnings": rep["warnings"], "rms": rms, "voxel": voxel, "surfaces_after": after,
            "dofs": rep["dofs"], "landmarks": {k: t["rows"] for k, t in rows.items()},
            "landmark_seconds": {k: t["seconds"] for k, t in rows.items()},
            "timings": rep["timings"], "total_s": rep["total_seconds"], "case_s": t_case,
            "dice": rep["products"].get("dice")}


def _ours_best(rows: list[dict[str, Any]]) -> tuple[bool, str]:
    by = {r["method"]: np.asarray(r["errors"]) for r in rows}
    ours = by.pop("ours (FEM)")
    worst = [m for m, e in by.items() if not np.all(ours < e)]
    return not worst, ", ".join(worst)


def markdown(res: dict[str, Any]) -> str:
    lines = [f"# Pelvis phantom ({res['env']}, {res['ranks']} rank(s), git "
             f"{res.get('git_commit')})", ""]
    if res.get("same_mesh"):
        lines += ["## Same-mesh targets (goal: E ratio within 2 %, RMS ≤ 0.03 cm)", "",
                  "| patient | true ratio | estimated | error | RMS (cm) | iterations | dofs | "
                  "force unknowns | seconds | met |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in res["same_mesh"]:
            met = abs(r["error"]) <= 0.02 and r["rms"] <= 0.03 and r["trusted"]
            lines.append(f"| {r['patient']} | {r['true_ratio']:g} | {r['ratio']:.4g} | "
                         f"{100 * r['error']:+.2f} % | {r['rms']:.2g} | {r['iterations']} | "
                         f"{r['dofs']} | {r['force_components']} | {r['estimate_s']:.0f} | "
                         f"{'yes' if met else 'no'} |")
        lines.append("")
    for r in res.get("labels", []):
        ok, worse = _ours_best(r["landmarks"]["with calcifications"])
        ok2, worse2 = _ours_best(r["landmarks"]["calcifications removed"])
        lines += [f"## Labels in → report out, {r['patient']} (goals: E within 10 %, RMS < "
                  "voxel, landmarks below every other method, < 600 s)", "",
                  f"- E ratio {r['ratio']:.4g} (true {r['true_ratio']:g}): "
                  f"{100 * r['error']:+.1f} % — {'met' if abs(r['error']) <= 0.1 else 'missed'}",
                  f"- RMS surface distance after {r['rms']:.3g} cm vs voxel {r['voxel']:g} cm — "
                  f"{'met' if r['rms'] < r['voxel'] else 'missed'}",
                  "- landmarks, ours below every other method on every landmark: with "
                  f"calcifications {'met' if ok else 'missed (not below ' + worse + ')'}; "
                  f"calcifications removed {'met' if ok2 else 'missed (not below ' + worse2 + ')'}",
                  f"- labels in → report out {r['total_s']:.0f} s — "
                  f"{'met' if r['total_s'] < 600 else 'missed'} (making the phantom case: "
                  f"{r['case_s']:.0f} s, not counted)",
                  "- time split: " + ", ".join(f"{k} {v:.0f} s" for k, v in r["timings"].items()),
                  ""]
        for kind, rows in r["landmarks"].items():
            names = rows[0]["landmarks"]
            lines += [f"Landmark errors (cm), {kind}:", "",
                      "| method | " + " | ".join(names) + " | average | seconds |",
                      "|" + "---|" * (len(names) + 3)]
            for row in rows:
                s = r["landmark_seconds"][kind].get(row["method"])
                lines.append(f"| {row['method']} | " + " | ".join(f"{e:.3f}" for e in row["errors"])
                             + f" | {row['average']:.3f} | {'–' if s is None else f'{s:.0f}'} |")
            lines.append("")
    return "\n".join(lines)


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    cases = res.get("labels", [])
    fig, axes = plt.subplots(1, max(len(cases), 1), figsize=(6 * max(len(cases), 1), 4),
                             squeeze=False)
    for ax, r in zip(axes[0], cases, strict=False):
        rows = r["landmarks"]["with calcifications"]
        names = rows[0]["landmarks"]
        w = 0.8 / len(rows)
        for i, row in enumerate(rows):
            ax.bar(np.arange(len(names)) + i * w, row["errors"], w, label=row["method"])
        ax.set_xticks(np.arange(len(names)) + 0.4 - w / 2, names, rotation=20)
        ax.set_ylabel("landmark error (cm)")
        ax.set_title(f"{r['patient']}: E ratio {r['ratio']:.3g} (true {r['true_ratio']:g})")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--env", default=default_env())
    p.add_argument("--parts", default="same-mesh,labels")
    p.add_argument("--patients", default="patient1,patient2")
    p.add_argument("--max-iterations", type=int, default=300)
    p.add_argument("--quick", action="store_true", help="short competitor settings")
    p.add_argument("--noise-fraction", type=float, default=0.1,
                   help="noise-floor stop of the labels-in estimates (default 0.1)")
    args = p.parse_args()
    out = Path(args.out)
    parts = args.parts.split(",")
    patients = args.patients.split(",")
    opts = EstimateOptions(max_iterations=args.max_iterations)
    res: dict[str, Any] = {"env": args.env, "ranks": comm.size, **machine_info(),
                           "settings": vars(args)}
    if "same-mesh" in parts:
        res["same_mesh"] = [same_mesh(pt, opts) for pt in patients]
    if "labels" in parts:
        # label targets: the noise-floor stop, as `femreg estimate --target-labels` and
        # `phantom-case` default to (run on to the exact-target tolerances, the nodal forces
        # fit the segmentation's voxel noise and E drifts: measured 7.9 instead of 12 after
        # 167 iterations on patient1)
        lopts = EstimateOptions(max_iterations=args.max_iterations,
                                noise_fraction=args.noise_fraction)
        res["labels"] = [labels_in(pt, out / "phantom_cases", lopts, args.quick)
                         for pt in patients]
    write_results(out / f"phantom_{args.env}", res, markdown, plot)


if __name__ == "__main__":
    main()
