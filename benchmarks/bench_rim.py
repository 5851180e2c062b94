#!/usr/bin/env python3
"""Open targets' rims (issue 11): the layered box with noisy targets, E with the rims'
tangent planes (``TargetSurface.rim = "plane"``, the default) against the plain closest
point (``"closest"``).

The layered box: bottom face fixed, top face loaded by a uniform pressure, top layer E 30
against the bottom layer's 10 (the reference). Both moving surfaces, the top face and the
interface, are open: they end at the sides. Targets are a forward run's deformed surfaces
on the estimation mesh plus Gaussian noise σ on every target vertex (all three directions),
PN-smoothed (``--smooth 2``). The estimate uses the polynomial force basis, the noise floor
``noise_fraction`` 0.1 and no start check, from E 10 and from 60, for each seed and mode.

Writes ``<out>/rim_<env>.json``, ``.md`` and ``.png``.

Run::

    PYTHONPATH=. .venv/bin/python benchmarks/bench_rim.py                  # 16 seeds, joint + profiled
    PYTHONPATH=. .venv/bin/python benchmarks/bench_rim.py --quick          # 2 seeds, joint
"""

from __future__ import annotations

from mpi4py import MPI

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must be initialised before petsc4py)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import default_env, machine_info, write_results  # noqa: E402

from femreg_fenicsx import mesh as meshmod  # noqa: E402
from femreg_fenicsx.experiments import synthetic_targets  # noqa: E402
from femreg_fenicsx.forward import ForwardProblem  # noqa: E402
from femreg_fenicsx.optimizer import EstimateOptions, estimate  # noqa: E402
from femreg_fenicsx.reduced import ReducedFunctional  # noqa: E402
from femreg_fenicsx.report import write_json  # noqa: E402

comm = MPI.COMM_WORLD
TRUE_E = 30.0


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def run(scene: Any, md: Any, targets: dict, mode: str, E0: float) -> dict[str, Any]:
    rf = ReducedFunctional(ForwardProblem(scene.with_E({"top": E0}), md), targets)
    t = time.perf_counter()
    res = estimate(rf, EstimateOptions(mode=mode, force_basis="polynomial", max_iterations=1500,
                                       check_start=False, noise_fraction=0.1))
    seconds = time.perf_counter() - t
    rf.fp.destroy()
    return {"E": res.E["top"], "ln_ratio": float(np.log(res.E["top"] / TRUE_E)),
            "std": None if res.lnE_std is None else res.lnE_std["top"],
            "iterations": res.iterations, "reason": res.reason, "seconds": seconds,
            "trusted": not res.warnings, "warnings": res.warnings}


def summarize(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    keys = sorted({(r["mode"], r["rim"], r["E0"]) for r in runs})
    for mode, rim, E0 in keys:
        rr = [r for r in runs if (r["mode"], r["rim"], r["E0"]) == (mode, rim, E0)]
        ln = np.array([r["ln_ratio"] for r in rr])
        sd = np.array([r["std"] for r in rr if r["std"] is not None])
        n = len(ln)
        out.append({"mode": mode, "rim": rim, "E0": E0, "n": n, "mean_ln": float(ln.mean()),
                    "se_mean": float(ln.std(ddof=1) / np.sqrt(n)) if n > 1 else None,
                    "scatter": float(ln.std(ddof=1)) if n > 1 else None,
                    "mean_std": float(sd.mean()) if sd.size else None,
                    "trusted": sum(r["trusted"] for r in rr),
                    "median_iterations": float(np.median([r["iterations"] for r in rr])),
                    "mean_seconds": float(np.mean([r["seconds"] for r in rr]))})
    return out


def markdown(res: dict[str, Any]) -> str:
    s = res["settings"]
    lines = [f"Layered box (h {s['h']}), true top-layer E {TRUE_E:g}, noise σ {s['noise']} on "
             f"every target vertex, PN-smoothed ×{s['smooth']}, {s['seeds']} seeds; "
             f"{res['env']}, commit {res.get('git_commit')}.", "",
             "| mode | rim | from E | mean ln(E/E_true) | scatter | mean reported std | "
             "trusted | median its | s/run |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["summary"]:
        se = f" ± {r['se_mean']:.3f}" if r["se_mean"] is not None else ""
        sc = f"{r['scatter']:.3f}" if r["scatter"] is not None else "–"
        ms = f"{r['mean_std']:.3f}" if r["mean_std"] is not None else "–"
        lines.append(f"| {r['mode']} | {r['rim']} | {r['E0']:g} | {r['mean_ln']:+.3f}{se} | "
                     f"{sc} | {ms} | {r['trusted']}/{r['n']} | {r['median_iterations']:g} | "
                     f"{r['mean_seconds']:.1f} |")
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    groups = res["summary"]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k, g in enumerate(groups):
        ln = [r["ln_ratio"] for r in res["runs"]
              if (r["mode"], r["rim"], r["E0"]) == (g["mode"], g["rim"], g["E0"])]
        ax.plot(np.full(len(ln), k) + np.linspace(-0.15, 0.15, len(ln)), ln, ".",
                color="C0" if g["rim"] == "plane" else "C3")
        ax.errorbar(k + 0.3, g["mean_ln"], yerr=g["mean_std"] or 0, fmt="o", color="k",
                    capsize=3)
    ax.axhline(0.0, color="gray", lw=0.8)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels([f"{g['mode']}\n{g['rim']}\nfrom {g['E0']:g}" for g in groups], fontsize=7)
    ax.set_ylabel("ln(E / E_true)")
    ax.set_title(f"layered box, σ {res['settings']['noise']}: runs (dots), mean ± reported std",
                 fontsize=9)
    fig.text(0.01, 0.01, f"{res['env']} · {res.get('git_commit')}", fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--h", type=float, default=0.5)
    p.add_argument("--noise", type=float, default=0.01)
    p.add_argument("--seeds", type=int, default=16)
    p.add_argument("--first-seed", type=int, default=10)
    p.add_argument("--smooth", type=int, default=2)
    p.add_argument("--modes", nargs="+", default=["joint", "profiled"])
    p.add_argument("--quick", action="store_true", help="2 seeds, the joint mode")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--env", default=None)
    args = p.parse_args(argv)
    if args.quick:
        args.seeds, args.modes = 2, ["joint"]
    scene = meshmod.layered_box_scene(mesh_size=args.h)
    md = meshmod.for_scene(scene, comm)
    env = args.env or default_env()
    stem = args.out / f"rim_{env}{'_quick' if args.quick else ''}"
    res: dict[str, Any] = {"benchmark": "rim_layered_box", "env": env, **machine_info(),
                           "settings": {"h": args.h, "noise": args.noise, "seeds": args.seeds,
                                        "first_seed": args.first_seed, "smooth": args.smooth,
                                        "modes": args.modes}, "runs": []}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        noisy = synthetic_targets(scene, md, E_true={"top": TRUE_E}, pressure=1.0,
                                  noise=args.noise, seed=seed, smooth=args.smooth)
        for rim in ("plane", "closest"):
            targets = {k: dataclasses.replace(t, rim=rim) for k, t in noisy.items()}
            for mode in args.modes:
                for E0 in (10.0, 60.0):
                    row = {"seed": seed, "rim": rim, "mode": mode, "E0": E0,
                           **run(scene, md, targets, mode, E0)}
                    res["runs"].append(row)
                    say(f"seed {seed} {rim:7s} {mode:8s} from {E0:g}: E {row['E']:.3f} "
                        f"(ln {row['ln_ratio']:+.3f}, std {row['std'] or float('nan'):.3f}), "
                        f"{row['iterations']} its, {row['reason']}, "
                        f"{'trusted' if row['trusted'] else 'flagged'}")
        write_json(Path(f"{stem}.json"), res, comm)
    res["summary"] = summarize(res["runs"])
    write_results(stem, res, markdown, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
