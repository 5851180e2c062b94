#!/usr/bin/env python3
"""Closest points per misfit evaluation: a search tree built at every call against the one
kept per target (issue 13: "0.86 s per call against a 327k-triangle target, 2 ms with the
tree kept").

Targets: faceted spheres of radius 3 (``sphere_target``, 5 and 7 subdivisions: 20,480 and
327,680 triangles). Query points: ``--points`` points near the sphere (radius 3 × (1 ± 2 %),
about a moving surface's vertex count at the README's mesh sizes). Per backend, the median
over ``--repeats`` calls of

* **per call**: the search as before the kept tree, i.e. ``igl.point_mesh_squared_distance``
  (builds an AABB tree each call) for libigl, a fresh ``_ScipyClosest`` (centroid KD-tree)
  for scipy;
* **first call**: ``closest_points`` on a new target (builds and keeps the tree);
* **kept**: ``closest_points`` again (search only);

and the largest difference of the closest points between the per-call and kept searches
(0 expected: the same tree, the same answers). Serial; shared 2-core machine, the 1-minute
load average is recorded.

Writes ``<out>/closest_<env>.json``, ``.md`` and ``.png``.

Run::

    PYTHONPATH=. .venv/bin/python benchmarks/bench_closest.py --out benchmarks/results
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # noqa: F401  (first: the PyPI wheel must be initialised before petsc4py)

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from femreg_fenicsx import misfit
from femreg_fenicsx.misfit import closest_point_backend, closest_points, sphere_target
from femreg_fenicsx.report import markdown_table

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import default_env, machine_info, write_results  # noqa: E402

RADIUS = 3.0


def points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = rng.standard_normal((n, 3))
    P /= np.linalg.norm(P, axis=1)[:, None]
    return RADIUS * P * (1 + 0.02 * rng.uniform(-1, 1, (n, 1)))


def per_call(backend: str, target: misfit.TargetSurface, P: np.ndarray) -> np.ndarray:
    """The search as it was before the kept tree: a new tree every call."""
    if backend == "libigl":
        _, _, C = misfit._igl.point_mesh_squared_distance(P, target.vertices, target.triangles)
        return np.asarray(C)
    return misfit._ScipyClosest(target.vertices, target.triangles)(P)[0]


def timed(fn, reps: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def run_case(subdivisions: int, n_points: int, repeats: int) -> dict[str, object]:
    P = points(n_points)
    backends = ["scipy"] + (["libigl"] if closest_point_backend() == "libigl" else [])
    case: dict[str, object] = {"subdivisions": subdivisions, "points": n_points}
    for be in backends:
        target = sphere_target("s", RADIUS, subdivisions=subdivisions)
        case["triangles"] = len(target.triangles)
        t_call, C_call = timed(lambda be=be, target=target: per_call(be, target, P), repeats)
        t0 = time.perf_counter()
        closest_points(P, target, backend=be)
        t_first = time.perf_counter() - t0
        t_kept, (C_kept, _) = timed(lambda be=be, target=target:
                                    closest_points(P, target, backend=be), repeats)
        case[be] = {"per_call_s": t_call, "first_call_s": t_first, "kept_s": t_kept,
                    "speedup": t_call / t_kept,
                    "max_difference": float(np.abs(C_call - C_kept).max()),
                    "loadavg_1min": float(os.getloadavg()[0])}
        print(f"{case['triangles']:>7} triangles, {n_points} points, {be}: per call "
              f"{t_call:.4f} s, first {t_first:.4f} s, kept {t_kept:.4f} s "
              f"({t_call / t_kept:.0f}x), max diff {case[be]['max_difference']:.1e}", flush=True)
    return case


def markdown(res: dict) -> str:
    v = res["versions"]
    hdr = ["target triangles", "points", "backend", "per call s (tree rebuilt)", "first call s",
           "kept tree s", "speed-up", "max |ΔC|", "load"]
    body = []
    for c in res["cases"]:
        for be in ("scipy", "libigl"):
            if be in c:
                r = c[be]
                body.append([f"{c['triangles']:,}", c["points"], be, f"{r['per_call_s']:.4f}",
                             f"{r['first_call_s']:.4f}", f"{r['kept_s']:.4f}",
                             f"{r['speedup']:.0f}×", f"{r['max_difference']:.1e}",
                             f"{r['loadavg_1min']:.1f}"])
    return "\n".join([
        f"# Closest points: tree per call vs kept per target — {res['env']}", "",
        f"{res['date']}, git {res['git_commit']}, DOLFINx {v.get('dolfinx')}, numpy "
        f"{v.get('numpy')}, scipy {v.get('scipy')}, libigl {v.get('libigl')}; "
        f"{res['machine'].get('cpu_model')}, 1 rank; median of {res['repeats']} calls.", "",
        markdown_table(hdr, body), ""])


def plot(res: dict, path: Path) -> None:
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(6, 4))
    for be, mk in (("scipy", "o"), ("libigl", "s")):
        cs = [c for c in res["cases"] if be in c]
        if not cs:
            continue
        tri = [c["triangles"] for c in cs]
        ax.loglog(tri, [c[be]["per_call_s"] for c in cs], mk + "-", label=f"{be}, tree per call")
        ax.loglog(tri, [c[be]["kept_s"] for c in cs], mk + "--", label=f"{be}, tree kept")
    ax.set_xlabel("target triangles")
    ax.set_ylabel("seconds per closest_points call")
    ax.set_title(f"{res['cases'][0]['points']} query points — {res['env']}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subdivisions", type=int, nargs="+", default=[5, 7])
    ap.add_argument("--points", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    ap.add_argument("--env", default=None)
    args = ap.parse_args()
    env = args.env or default_env()
    res = {"benchmark": "closest_points_kept_tree", "env": env, **machine_info(),
           "repeats": args.repeats,
           "cases": [run_case(k, args.points, args.repeats) for k in args.subdivisions]}
    args.out.mkdir(parents=True, exist_ok=True)
    write_results(args.out / f"closest_{env}", res, markdown, plot)


if __name__ == "__main__":
    main()
