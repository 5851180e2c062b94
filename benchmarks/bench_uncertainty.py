#!/usr/bin/env python3
"""Calibration of the reported uncertainty of E (issue 11): the linearized standard deviation
of ln E (forces profiled out, ``ReducedFunctional.profiled_lnE``) against the scatter of
ln E over noise draws.

For each true inner E of Table 1 (default 50 and 300) and each seed, targets are a forward
run's deformed surfaces plus Gaussian noise σ on every target vertex (all three directions;
only the normal component, of standard deviation σ, enters a distance), by default on the
estimation mesh, PN-smoothed (``--smooth 2``: without it the flat facets between noisy
vertices bias E by −5 % at E = 50 and −16 % at 300) and not denoised (denoising correlates
the residuals; ``--denoise R`` reports that case). The estimate uses the polynomial force
basis and tight tolerances (no noise floor), so the stopping rule adds no scatter.

Three standard deviations are reported per run, from the same profiled inverse curvature
(H⁻¹)_EE: for σ̂ = the final RMS distance (what ``estimate`` reported before this
calibration), for σ̂ = sqrt(2Φ / (N − p)) (``residual_noise_estimate``: N distance
residuals, p fitted parameters) and for the given σ (``noise=``). Each is compared with the
observed standard deviation of ln E over the seeds. ``--bound`` adds the same model at the
true E and exact forces (the linearized bound of bench_noise.py, from the library).

Writes ``<out>/uncertainty_<tag>_<env>.json``, ``.md`` and ``.png``.

Run::

    PYTHONPATH=. .venv/bin/python benchmarks/bench_uncertainty.py              # h 0.8, 20 seeds
    PYTHONPATH=. .venv/bin/python benchmarks/bench_uncertainty.py --denoise 1.2 --tag denoised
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

from femreg_fenicsx import reduced  # noqa: E402
from femreg_fenicsx.experiments import inward_radial, synthetic_targets, table1_case  # noqa: E402
from femreg_fenicsx.forward import ForwardProblem  # noqa: E402
from femreg_fenicsx.mesh import two_spheres, two_spheres_scene  # noqa: E402
from femreg_fenicsx.optimizer import EstimateOptions  # noqa: E402
from femreg_fenicsx.reduced import ReducedFunctional, residual_noise_estimate  # noqa: E402
from femreg_fenicsx.report import write_json  # noqa: E402

comm = MPI.COMM_WORLD


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


class _Capture:
    """Keeps the last ProfiledLnE the optimizer builds (the model behind lnE_std): of the
    force basis (``profiled_lnE``) or of nodal forces (``profiled_nodal``)."""

    def __init__(self) -> None:
        self.last: reduced.ProfiledLnE | None = None
        self._orig = reduced.ReducedFunctional.profiled_lnE
        self._orig_nodal = reduced.ReducedFunctional.profiled_nodal

    def __enter__(self) -> _Capture:
        orig, orig_nodal, cap = self._orig, self._orig_nodal, self

        def profiled_lnE(rf, x, directions):
            cap.last = orig(rf, x, directions)
            return cap.last

        def profiled_nodal(rf, x, sigma, **kw):
            cap.last = orig_nodal(rf, x, sigma, **kw)
            return cap.last

        reduced.ReducedFunctional.profiled_lnE = profiled_lnE
        reduced.ReducedFunctional.profiled_nodal = profiled_nodal
        return self

    def __exit__(self, *exc: object) -> None:
        reduced.ReducedFunctional.profiled_lnE = self._orig
        reduced.ReducedFunctional.profiled_nodal = self._orig_nodal


def calibration_options(degree: int = 4, forces: str = "polynomial",
                        noise: float | None = None) -> EstimateOptions:
    """Polynomial force basis (or nodal forces with the noise level given: the force prior's
    weight of ``profiled_nodal`` uses it), tolerances 10× tighter than the defaults, no
    noise floor."""
    if forces == "nodal":
        return EstimateOptions(lnE_step_tol=1e-6, f_step_tol=1e-5, noise_fraction=0.0,
                               noise=noise)
    return EstimateOptions(force_basis="polynomial", force_degree=degree, lnE_step_tol=1e-6,
                           f_step_tol=1e-5, noise_fraction=0.0)


def run_case(md, *, true_E: float, initial_E: float, h: float, noise: float, seed: int,
             smooth: int, denoise: float, options: EstimateOptions, target_md=None
             ) -> dict[str, Any]:
    """One noisy estimate and its three standard deviations of ln E."""
    t0 = time.perf_counter()
    with _Capture() as cap:
        rec, res, rf = table1_case(md, true_E=true_E, initial_E=initial_E, mesh_size=h,
                                   options=options, noise=noise, seed=seed, smooth=smooth,
                                   denoise=denoise, target_meshdata=target_md)
    prof = cap.last
    n_res = rf.evaluate(res.x).n_vertices
    p = prof.n_parameters
    ic = float(prof.inverse_curvature[0])
    if prof.nodal:  # the prior's weight depends on σ: each σ its own profile
        std_given = float(prof.std(noise)[0])
        std_rms = float(rf.profiled_nodal(res.x, res.rms_error).std(res.rms_error)[0])
        std_dof = None  # nodal forces: no count of fitted parameters
    else:
        std_given = noise * np.sqrt(ic)
        std_rms = res.rms_error * np.sqrt(ic)
        std_dof = residual_noise_estimate(res.phi, n_res, p) * np.sqrt(ic)
    row = {"true_E": true_E, "initial_E": initial_E, "seed": seed,
           "recovered_E": rec["recovered_E"], "ln_ratio": float(np.log(rec["recovered_E"] / true_E)),
           "iterations": rec["iterations"], "reason": rec["reason"], "phi": res.phi,
           "rms": res.rms_error, "n_residuals": n_res, "n_parameters": p,
           "inverse_curvature": ic,
           "std_rms": std_rms, "std_dof": std_dof, "std_given": std_given,
           "reported_lnE_std": (res.lnE_std or {}).get("inner"),
           "profiled_step": float(prof.step[0]), "seconds": time.perf_counter() - t0}
    rf.fp.destroy()
    return row


def bound_at_truth(md, *, true_E: float, h: float, noise: float, degree: int) -> float:
    """std(ln E) of the profiled model at the true E and the exact load, noise-free targets:
    ``profiled_lnE`` at the truth, the library form of bench_noise.py's linearized bound
    (one residual of standard deviation ``noise`` per moving vertex)."""
    scene = two_spheres_scene(E_inner=true_E, mesh_size=h)
    targets = synthetic_targets(scene, md, E_true={"inner": true_E}, inward=0.75)
    fp = ForwardProblem(scene, md)
    rf = ReducedFunctional(fp, targets)
    u, reactions = fp.solve_prescribed({b.name: inward_radial(0.75)
                                        for b in scene.boundaries_with("force")})
    u.destroy()
    x = rf.join([true_E], rf.project_forces(reactions))
    rf.evaluate(x)
    dtn = fp.dirichlet_to_neumann()
    B = rf.polynomial_force_basis(degree)
    D = np.stack([dtn.apply(b) for b in B.T], axis=1)
    std = float(rf.profiled_lnE(x, D).std(noise)[0])
    dtn.destroy()
    fp.destroy()
    return std


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for E in sorted({r["true_E"] for r in rows}):
        R = [r for r in rows if r["true_E"] == E]
        ln = np.array([r["ln_ratio"] for r in R])
        obs = float(ln.std(ddof=1)) if len(R) > 1 else float("nan")
        s = {"true_E": E, "n": len(R), "mean_ln_ratio": float(ln.mean()),
             "observed_std": obs, "observed_std_se": obs / np.sqrt(2 * max(len(R) - 1, 1)),
             "mean_rms": float(np.mean([r["rms"] for r in R])),
             "iterations": float(np.mean([r["iterations"] for r in R])),
             "not_converged": sum(r["reason"] != "converged" for r in R)}
        for k in ("std_rms", "std_dof", "std_given"):
            if any(r[k] is None for r in R):
                s[k] = s[k + "_ratio"] = None
                continue
            s[k] = float(np.mean([r[k] for r in R]))
            s[k + "_ratio"] = s[k] / obs
        out.append(s)
    return out


def markdown(res: dict[str, Any]) -> str:
    st = res["settings"]
    lines = [f"# Calibrated uncertainty of E ({res['env']}, {res['ranks']} rank(s), git "
             f"{res.get('git_commit')})", "",
             f"Mesh size {st['h']}, targets on mesh {st['h_target']}, noise σ = {st['noise']} "
             f"on every target vertex, PN smoothing {st['smooth']}, denoise radius "
             f"{st['denoise']}, {st['seeds']} seeds per E, "
             + ("nodal forces (the force prior of profiled_nodal; σ given to the estimate)"
                if st.get("forces") == "nodal" else
                f"polynomial force basis degree {st['degree']}")
             + ", tolerances lnE 1e-6 / force 1e-5, no noise floor.", "",
             "| true E | runs | bias of ln E | observed std ln E | reported: RMS σ̂ | "
             "σ̂ = √(2Φ/(N−p)) | given σ | bound at truth | mean RMS | its |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    bound = {b["true_E"]: b["std"] for b in res.get("bound", [])}
    for s in res["summary"]:
        b = bound.get(s["true_E"])
        lines.append(
            f"| {s['true_E']:g} | {s['n']} | {s['mean_ln_ratio']:+.4f} | "
            f"{s['observed_std']:.4f} ± {s['observed_std_se']:.4f} | "
            f"{s['std_rms']:.4f} ({s['std_rms_ratio']:.2f}×) | "
            + (f"{s['std_dof']:.4f} ({s['std_dof_ratio']:.2f}×) | " if s["std_dof"] is not None
               else "— | ")
            + f"{s['std_given']:.4f} ({s['std_given_ratio']:.2f}×) | "
            + (f"{b:.4f} | " if b is not None else "— | ")
            + f"{s['mean_rms']:.4f} | {s['iterations']:.0f}"
            + (f" ({s['not_converged']} not converged)" if s["not_converged"] else "") + " |")
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    summ = res["summary"]
    fig, axes = plt.subplots(1, len(summ), figsize=(5 * len(summ), 3.8), squeeze=False)
    for ax, s in zip(axes[0], summ):
        R = [r for r in res["runs"] if r["true_E"] == s["true_E"]]
        ln = np.array([r["ln_ratio"] for r in R])
        ax.hist(ln, bins=max(5, len(R) // 3), color="0.8", density=True, label="ln(E/E_true)")
        xs = np.linspace(ln.min() - 0.05, ln.max() + 0.05, 200)
        for key, col, lab in (("std_rms", "C0", "RMS σ̂"), ("std_dof", "C1", "√(2Φ/(N−p))"),
                              ("std_given", "C2", "given σ")):
            sd = s[key]
            if sd is None:
                continue
            ax.plot(xs, np.exp(-0.5 * ((xs - ln.mean()) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)),
                    color=col, label=f"{lab}: {sd:.3f}")
        ax.set_title(f"true E {s['true_E']:g}: observed std {s['observed_std']:.3f}")
        ax.set_xlabel("ln(E / E_true)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--h", type=float, default=0.8)
    p.add_argument("--h-target", type=float, default=None, help="default: the estimation mesh")
    p.add_argument("--noise", type=float, default=0.0375, help="σ (1 %% of the outer radius)")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--true-E", type=float, nargs="+", default=[50.0, 300.0])
    p.add_argument("--initial-E", type=float, nargs="+", default=[100.0, 400.0])
    p.add_argument("--smooth", type=int, default=2)
    p.add_argument("--denoise", type=float, default=0.0)
    p.add_argument("--degree", type=int, default=4)
    p.add_argument("--bound", action="store_true", help="add the model at the truth")
    p.add_argument("--forces", choices=("polynomial", "nodal"), default="polynomial",
                   help="nodal: the nodal-force profile (force prior) with σ given")
    p.add_argument("--tag", default="calibration")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    p.add_argument("--env", default=None)
    args = p.parse_args(argv)
    h_t = args.h_target or args.h
    md = two_spheres(comm, mesh_size=args.h)
    md_t = two_spheres(comm, mesh_size=h_t) if h_t != args.h else None
    opts = calibration_options(args.degree, args.forces, args.noise)
    env = args.env or default_env()
    stem = args.out / f"uncertainty_{args.tag}_{env}"
    settings = {"h": args.h, "h_target": h_t, "noise": args.noise, "seeds": args.seeds,
                "smooth": args.smooth, "denoise": args.denoise, "degree": args.degree,
                "forces": args.forces}
    res: dict[str, Any] = {"benchmark": "uncertainty_two_spheres", "env": env, **machine_info(),
                           "settings": settings, "runs": []}
    for E, E0 in zip(args.true_E, args.initial_E):
        for seed in range(args.seeds):
            row = run_case(md, true_E=E, initial_E=E0, h=args.h, noise=args.noise, seed=seed,
                           smooth=args.smooth, denoise=args.denoise, options=opts,
                           target_md=md_t)
            res["runs"].append(row)
            say(f"E {E:g} seed {seed}: ln(E/E_true) {row['ln_ratio']:+.4f}, std rms "
                f"{row['std_rms']:.4f} dof {row['std_dof'] or float('nan'):.4f} given {row['std_given']:.4f}, "
                f"{row['iterations']} its, {row['seconds']:.1f} s")
            write_json(Path(f"{stem}.json"), res, comm)
    res["summary"] = summarize(res["runs"])
    if args.bound:
        res["bound"] = [{"true_E": E, "std": bound_at_truth(md, true_E=E, h=args.h,
                                                            noise=args.noise, degree=args.degree)}
                        for E in args.true_E]
    write_results(stem, res, markdown, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
