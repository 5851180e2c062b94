#!/usr/bin/env python3
"""Side by side with dolfinx-adjoint: one misfit, its gradient, both codes, one process.

The same reduced problem is built twice on the two-sphere scene (``two_spheres_scene``,
floating, P1, MUMPS LU) — once with dolfinx-adjoint 0.4 (pyadjoint's tape, a
``dolfinx_adjoint.LinearProblem``, ``pyadjoint.ReducedFunctional``) and once with this
package's adjoint machinery (``ForwardProblem.state`` / ``.adjoint`` / ``.sensitivities`` /
``.force_gradient`` on the kept factorization) — and each J and gradient is computed by both
and compared (they must agree to 1e-8 relative).

**The misfit** (exactly representable in UFL, so that both codes compute the same number)::

    J(E_inner, f) = ½ Σ_{v ∈ moving-surface vertices} |u(v) − u_d(v)|²

with u = K(E)⁺ f the displacement (the Moore–Penrose solution of the floating scene: rigid
part removed) for nodal forces f on the outer-surface vertices, both spheres' surface
vertices as the moving set, and u_d = K(E_inner = 150)⁺ f_p a forward solve (ours) for the
nodal forces f_p of a unit pressure. Controls: E_inner (E_outer = 10 is the reference) and
the 3 N_force nodal-force components. J is evaluated at E_inner = 200 and
f = P_f (f_p (1 + 0.1 ξ)), ξ standard normal (seed 0), P_f the projection onto equilibrated
forces (zero net force and moment).

In UFL (dolfinx-adjoint side) every vertex sum is an integral with FFCx's *vertex* quadrature
and a lumped-mass weight: with m_i = ∫ φ_i dx (vertex rule), Σ_{v∈S} a(v) = ∫ (χ_S/m) a dx.
The load is L(v) = ∫ (χ_F/m) f·v dx (it assembles to the nodal forces f), the solve is a
``LinearProblem`` with the same 3-2-1 support (six pinned dofs, Dirichlet 0) that our
``ForwardProblem`` factorizes, and the rigid part is removed in UFL-pyadjoint algebra:
u = u_pin − Σ_k c_k r_k with c_k = r_kᵀ u_pin = ∫ u_pin·(r_k/m) dx (r_k the orthonormal
rigid-body modes), so J = ½|e|² − Σ_k c_k (e, r_k) + ½ Σ_kl c_k c_l (r_k, r_l), e = u_pin −
u_d on the moving set: 13 scalar assemblies and AdjFloat arithmetic on pyadjoint's tape.
Both codes then give J of the same u = K⁺ f. Since u depends on f only through its
equilibrated part, the force gradients are compared (and used) after P_f: ours
P_f Bᵀλ, theirs P_f (∂J/∂f from pyadjoint, Riesz map l2 = the raw derivative); ∂J/∂E_inner is
theirs summed over the inner sphere's cells (the control is the DG0 field E).

Measured (medians of ``--repeats``, wall clock, each at a fresh point; the load average is
recorded):

(a) J + dJ after a change of the forces (f ← P_f(f (1 + 1e-3 ξ))): ours one forward and one
    adjoint triangular solve on the kept factorization; theirs ``rf(controls)`` (a replay of
    the tape) + ``rf.derivative()``.
(b) J + dJ after a change of E (E_inner × 1.001): ours ``reuse="refactor"`` (a numeric
    refactorization + two solves) and ``reuse="krylov"`` (CG preconditioned by the kept
    factorization of K(E_old)); theirs the same replay + derivative.
(c) a small estimation: scipy L-BFGS-B on the same reduced problem (controls
    [E_inner / 100, f / max|f_p|], E ≥ 1, at most ``--iterations`` iterations, same start),
    gradient from dolfinx-adjoint vs ours (both E routes).

PETSc's event log counts the numeric factorizations (MatLUFactorNum) and triangular solves
(MatSolve) inside each timed call.

Writes ``<out>/adjoint_<env>.json``, ``.md`` and ``.png``. Needs dolfinx-adjoint in the
wheel env (``bash scripts/setup-wheel.sh --adjoint``). Serial (one rank).

Run::

    PYTHONPATH=. .venv-wheel/bin/python benchmarks/bench_adjoint.py [--quick]
"""

from __future__ import annotations  # noqa: I001  (femreg_fenicsx must precede petsc4py/mpi4py)

import femreg_fenicsx  # noqa: F401  (first: the PyPI wheel must be initialised before petsc4py)

import argparse
import os
import sys
import time
from importlib.metadata import version
from pathlib import Path

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import numpy as np
import ufl

from femreg_fenicsx import ForwardProblem, compat, mesh
from femreg_fenicsx.forward import SOLVERS, _support_dofs, rigid_body_modes
from femreg_fenicsx.report import markdown_table

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import default_env, git_dirty, machine_info, rerender, write_results  # noqa: E402

DEFAULT_H, QUICK_H = 0.23, 0.4
E_TRUE, E_START, E_OUTER = 150.0, 200.0, 10.0
GOAL_F, GOAL_E = 20.0, 2.0
TOL = 1e-8

comm = MPI.COMM_WORLD
PETSc.Log.begin()
_EVENTS = {"factorizations": "MatLUFactorNum", "solves": "MatSolve"}


def say(*args: object) -> None:
    if comm.rank == 0:
        print(*args, flush=True)


def events() -> dict[str, int]:
    return {k: int(PETSc.Log.Event(name).getPerfInfo()["count"]) for k, name in _EVENTS.items()}


def load1() -> float:
    return float(os.getloadavg()[0])


def timed(fn, *args):
    e0, t0 = events(), time.perf_counter()
    out = fn(*args)
    dt = time.perf_counter() - t0
    e1 = events()
    return out, dt, {k: e1[k] - e0[k] for k in e0}


def median_of(samples: list[dict]) -> dict:
    t = [s["s"] for s in samples]
    return {"median_s": float(np.median(t)), "min_s": float(np.min(t)), "times_s": t,
            "factorizations": [s["ev"]["factorizations"] for s in samples],
            "solves": [s["ev"]["solves"] for s in samples]}


def rel_E(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


def rel_F(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


class Setting:
    """The mesh, the target u_d and the vertex sets, shared by both codes."""

    def __init__(self, h: float) -> None:
        self.h = h
        t0 = time.perf_counter()
        self.scene = mesh.two_spheres_scene(E_inner=E_TRUE, E_outer=E_OUTER, mesh_size=h)
        self.md = mesh.two_spheres(comm, mesh_size=h)
        self.mesh_s = time.perf_counter() - t0
        self.fp = ForwardProblem(self.scene, self.md)  # reuse = "refactor"
        fp = self.fp
        self.f_p = fp.pressure_forces(1.0)
        b = fp.force_vector(self.f_p)
        self.u_d = fp.state(b).getArray(readonly=True).copy()  # K(150)⁺ f_p
        b.destroy()
        self.Qf = fp.force_rigid_basis()
        rng = np.random.default_rng(0)
        self.rng = rng
        self.f0 = self.Pf(self.f_p * (1.0 + 0.1 * rng.standard_normal(self.f_p.size)))
        self.moving = np.unique(np.concatenate([s.blocks for s in fp.surfaces.values()]))
        self.n = 3 * fp.V.dofmap.index_map.size_local
        self.n_moving = int(len(self.moving))

    def Pf(self, f: np.ndarray) -> np.ndarray:
        return f - self.Qf @ (self.Qf.T @ f)


class Ours:
    """J and ∇J from ForwardProblem: forward + adjoint on the kept factorization."""

    def __init__(self, s: Setting, reuse: str) -> None:
        self.s = s
        self.fp = (s.fp if reuse == "refactor"
                   else ForwardProblem(s.scene, s.md, reuse="krylov",
                                       options_prefix="femreg_krylov_"))
        self.reuse = reuse
        self._g = self.fp.K.createVecLeft()

    def __call__(self, E_inner: float, f: np.ndarray) -> tuple[float, float, np.ndarray]:
        fp, s = self.fp, self.s
        E = np.array([E_inner, E_OUTER])
        if not np.array_equal(E, fp.E):
            fp.set_E(E)
        b = fp.force_vector(f)
        u = fp.state(b)
        e = (u.getArray(readonly=True) - s.u_d).reshape(-1, 3)[s.moving]
        J = comm.allreduce(0.5 * float(np.sum(e * e)), op=MPI.SUM)
        # the adjoint right-hand side: ∂J/∂u = u − u_d at the moving vertices, 0 elsewhere
        self._g.set(0.0)
        ga = self._g.getArray()
        ga.reshape(-1, 3)[s.moving] = e
        self._g.stateIncrease()
        lam = fp.adjoint(self._g)
        dE = float(-fp.sensitivities("E", u, lam)[0])
        df = s.Pf(fp.force_gradient(lam))
        for v in (b, u, lam):
            v.destroy()
        return J, dE, df


class Theirs:
    """The same J on pyadjoint's tape (dolfinx-adjoint 0.4); see the module docstring."""

    def __init__(self, s: Setting) -> None:
        import dolfinx_adjoint as dxa  # noqa: PLC0415  (optional: setup-wheel.sh --adjoint)
        import pyadjoint  # noqa: PLC0415

        self.dxa, self.pyadjoint = dxa, pyadjoint
        self.s = s
        fp, n = s.fp, s.n
        msh = s.md.mesh
        V = fp.V
        self.V = V
        self.Q = fp.forms.E.function_space
        t0 = time.perf_counter()
        dxv = ufl.Measure("dx", domain=msh,
                          metadata={"quadrature_rule": "vertex", "quadrature_degree": 1})
        v = ufl.TestFunction(V)
        one = dolfinx.fem.Constant(msh, np.ones(3))
        mvec = dolfinx.fem.assemble_vector(dolfinx.fem.form(ufl.inner(one, v) * dxv))
        mvec.scatter_reverse(dolfinx.la.InsertMode.add)
        m = mvec.array[:n].copy()  # lumped mass: the vertex rule's weight of each dof

        def function(space, arr, name):
            f = dxa.Function(space, name=name)
            f.x.array[:len(arr)] = arr
            f.x.scatter_forward()
            return f

        ind = np.zeros((n // 3, 3))
        ind[s.moving] = 1.0
        wJ = function(V, ind.ravel() / m, "w_moving")
        ind[:] = 0.0
        ind[fp.forces.blocks] = 1.0
        wF = function(V, ind.ravel() / m, "w_force")
        ud = function(V, s.u_d, "u_d")
        modes = [r.getArray(readonly=True).copy() for r in rigid_body_modes(V)]
        q = [function(V, r / m, f"q{k}") for k, r in enumerate(modes)]
        r_fn = [function(V, r, f"r{k}") for k, r in enumerate(modes)]
        mv = [r.reshape(-1, 3)[s.moving] for r in modes]
        G = np.array([[float(np.sum(a * b)) for b in mv] for a in mv])  # (r_k, r_l) on S
        nloc = self.Q.dofmap.index_map.size_local
        ct = s.md.cell_tags
        inner_tag = next(sd.tag for sd in s.scene.subdomains if not sd.reference)
        d = compat.dofmap_array(self.Q)[:, 0][ct.indices[ct.values == inner_tag]]
        self.inner_cells = np.zeros(nloc, dtype=bool)  # DG0 dofs of the inner sphere
        self.inner_cells[d[d < nloc]] = True
        self.E_c = function(self.Q, self.E_field(E_START), "E")
        nu = function(self.Q, fp.forms.nu.x.array, "nu")
        a = ufl.replace(fp.forms.a, {fp.forms.E: self.E_c, fp.forms.nu: nu})
        self.f_c = dxa.Function(V, name="f")
        self.set_f(self.f_c, s.f0)
        L = ufl.inner(ufl.elem_mult(wF, self.f_c), v) * dxv
        pins, _ = _support_dofs(V)  # the same 3-2-1 support as ForwardProblem's
        bcs = [dolfinx.fem.dirichletbc(np.float64(0.0), pins[pins % 3 == k].astype(np.int32),
                                       V.sub(k)) for k in range(3)]
        opts = {k: v for k, v in SOLVERS["mumps"].items() if k != "ksp_error_if_not_converged"}
        self.petsc_options = opts
        # kept alive: pyadjoint's blocks replay this object (else it is rebuilt, with a warning)
        self.problem = problem = dxa.LinearProblem(a, L, bcs=bcs, petsc_options=opts,
                                    adjoint_petsc_options=opts,
                                    petsc_options_prefix="dxa_fwd_")
        u_pin = problem.solve()
        if isinstance(u_pin, tuple):
            u_pin = u_pin[0]
        e = u_pin - ud
        c = [dxa.assemble_scalar(ufl.inner(u_pin, qk) * dxv) for qk in q]
        B = [dxa.assemble_scalar(ufl.dot(wJ, ufl.elem_mult(e, rk)) * dxv) for rk in r_fn]
        J = dxa.assemble_scalar(0.5 * ufl.dot(wJ, ufl.elem_mult(e, e)) * dxv)
        for k in range(6):
            J = J - c[k] * B[k]
        for k in range(6):
            for j in range(6):
                J = J + (0.5 * G[k, j]) * c[k] * c[j]
        self.J0 = float(J)
        self.tape_s = time.perf_counter() - t0
        self.rf = pyadjoint.ReducedFunctional(
            J, [pyadjoint.Control(self.E_c), pyadjoint.Control(self.f_c)])
        pyadjoint.pause_annotation()
        self.n_blocks = len(pyadjoint.get_working_tape().get_blocks())
        self._E_in = dxa.Function(self.Q, name="E_in")
        self._f_in = dxa.Function(V, name="f_in")

    def E_field(self, E_inner: float) -> np.ndarray:
        arr = np.full(self.Q.dofmap.index_map.size_local, E_OUTER)
        arr[self.inner_cells] = E_inner
        return arr

    def set_f(self, fun, f: np.ndarray) -> None:
        arr = np.zeros(self.s.n)
        self.s.fp.forces.scatter_into(arr, f.reshape(-1, 3))
        fun.x.array[:self.s.n] = arr
        fun.x.scatter_forward()

    def __call__(self, E_inner: float, f: np.ndarray) -> tuple[float, float, np.ndarray]:
        self._E_in.x.array[:len(self.inner_cells)] = self.E_field(E_inner)
        self._E_in.x.scatter_forward()
        self.set_f(self._f_in, f)
        J = float(self.rf([self._E_in, self._f_in]))
        dE_field, df_field = self.rf.derivative()
        nloc = len(self.inner_cells)
        dE = float(np.sum(np.asarray(dE_field.x.array)[:nloc][self.inner_cells]))
        df = self.s.Pf(self.s.fp.forces.values_of(np.asarray(df_field.x.array)[:self.s.n]).ravel())
        return J, dE, df


def agreement(a: tuple, b: tuple) -> dict[str, float]:
    """Relative differences of (J, dJ/dE, dJ/df) of theirs ``a`` against ours ``b``."""
    return {"J": rel_E(a[0], b[0]), "dE": rel_E(a[1], b[1]), "dF_max": rel_F(a[2], b[2]),
            "dF_norm": float(np.linalg.norm(a[2] - b[2]) / np.linalg.norm(b[2]))}


def worst(items: list[dict[str, float]]) -> dict[str, float]:
    return {k: max(d[k] for d in items) for k in items[0]}


def part_changes(s: Setting, theirs: Theirs, ours: dict[str, Ours], kind: str, repeats: int,
                 start: tuple[float, np.ndarray]) -> dict:
    """J + dJ at ``repeats`` fresh points, each one change (``kind`` F or E) from the last."""
    E, f = start
    samples: dict[str, list] = {"theirs": [], **{k: [] for k in ours}}
    agree = []
    load = [load1()]
    for _ in range(repeats):
        if kind == "F":
            f = s.Pf(f * (1.0 + 1e-3 * s.rng.standard_normal(f.size)))
        else:
            E = E * 1.001
        res_t, dt, ev = timed(theirs, E, f)
        samples["theirs"].append({"s": dt, "ev": ev})
        for name, o in ours.items():
            res_o, dt, ev = timed(o, E, f)
            samples[name].append({"s": dt, "ev": ev})
            agree.append(agreement(res_t, res_o))
        load.append(load1())
    out = {name: median_of(v) for name, v in samples.items()}
    out["agreement_worst"] = worst(agree)
    out["loadavg_1min"] = load
    out["end"] = [E, f]
    return out


def part_estimate(s: Setting, fn, iterations: int, label: str) -> dict:
    """scipy L-BFGS-B on x = [E_inner / 100, f / max|f_p|] with the gradient of ``fn``."""
    from scipy.optimize import minimize  # noqa: PLC0415

    fs = float(np.abs(s.f_p).max())
    history = []
    calls = {"n": 0, "s": 0.0}

    def fun(x):
        E, f = 100.0 * x[0], s.Pf(fs * x[1:])
        t0 = time.perf_counter()
        J, dE, df = fn(E, f)
        calls["s"] += time.perf_counter() - t0
        calls["n"] += 1
        history.append(J)
        return J, np.concatenate([[100.0 * dE], fs * s.Pf(df)])

    x0 = np.concatenate([[E_START / 100.0], s.f0 / fs])
    fp = getattr(fn, "fp", None)
    st0 = fp.stats.as_dict() if fp is not None else None
    e0, l0, t0 = events(), load1(), time.perf_counter()
    r = minimize(fun, x0, jac=True, method="L-BFGS-B",
                 bounds=[(0.01, None)] + [(None, None)] * (x0.size - 1),
                 options={"maxiter": iterations, "maxcor": 10, "gtol": 1e-12, "ftol": 1e-15})
    dt = time.perf_counter() - t0
    e1 = events()
    out = {"label": label, "total_s": dt, "in_J_dJ_s": calls["s"], "evaluations": calls["n"],
           "iterations": int(r.nit), "message": str(r.message), "J_start": history[0],
           "J_end": float(r.fun), "E_end": float(100.0 * r.x[0]),
           "factorizations": e1["factorizations"] - e0["factorizations"],
           "solves": e1["solves"] - e0["solves"], "loadavg_1min": [l0, load1()],
           "f_end_max_abs_scaled": float(np.abs(r.x[1:]).max()), "history_J": history}
    if st0 is not None:
        st1 = fp.stats.as_dict()
        out["ours_stats"] = {k: st1[k] - st0[k] for k in st1}
    say(f"  (c) {label:>14}: {dt:7.2f} s, {r.nit} iterations, {calls['n']} evaluations, "
        f"J {history[0]:.3e} → {r.fun:.3e}, E_inner {100 * r.x[0]:.3f}, "
        f"{out['factorizations']} factorizations, load {load1():.1f}")
    return out


def markdown(res: dict) -> str:
    g = lambda x: f"{x:.3g}"  # noqa: E731
    m = res["machine"]
    lines = [f"# Side by side with dolfinx-adjoint — {res['env']}", "",
             f"Machine: {m.get('cpu_model')}, {m.get('nproc')} cores, "
             f"{m.get('mem_total_gib')} GiB, {res['ranks']} rank; load average (1 min) "
             f"{res['loadavg_range'][0]:.1f}–{res['loadavg_range'][1]:.1f} during the run. "
             f"Stack: " + ", ".join(f"{k} {v}" for k, v in res["versions"].items() if v)
             + f". Commit {res['git_commit']}, {res['date']}.", "",
             f"Two spheres, h = {res['h']:g}: **{res['dofs']:,} dofs**, "
             f"{res['n_force_components']:,} force components + 1 E, {res['n_moving']:,} "
             f"moving-surface vertices; pyadjoint tape of {res['theirs_tape_blocks']} blocks.",
             "", f"Misfit: {res['misfit']}", "",
             "Agreement (worst over every compared point; relative): "
             + ", ".join(f"{k} {v:.1e}" for k, v in res["agreement_worst"].items())
             + f" — {'**within**' if res['agreement_ok'] else '**NOT within**'} "
             f"{TOL:g}.", ""]
    hdr = ["case", "dolfinx-adjoint s", "ours s", "**ratio**", "goal",
           "their factorizations / solves", "our factorizations / solves"]
    body = []
    for key, label, goal in (("F_change", "(a) J + dJ after an F change", GOAL_F),
                             ("E_change", "(b) J + dJ after an E change", GOAL_E)):
        if key not in res:
            continue
        p = res[key]
        t = p["theirs"]
        for name in ("refactor", "krylov"):
            if name not in p:
                continue
            o = p[name]
            ratio = t["median_s"] / o["median_s"]
            body.append([f"{label}, ours {name}", g(t["median_s"]), g(o["median_s"]),
                         f"**{ratio:.1f}×**", f"≥ {goal:g}× "
                         + ("met" if ratio >= goal else "missed"),
                         f"{np.median(t['factorizations']):g} / {np.median(t['solves']):g}",
                         f"{np.median(o['factorizations']):g} / {np.median(o['solves']):g}"])
    lines += [f"Medians of {res['repeats']} repeats, each at a fresh point:", "",
              markdown_table(hdr, body), ""]
    if res.get("estimate"):
        est = res["estimate"]
        t = est["theirs"]
        hdr = ["(c) L-BFGS-B, gradient from", "total s", "iterations", "evaluations",
               "J end", "E_inner end", "factorizations", "ratio to dolfinx-adjoint"]
        body = []
        for r in [t] + [est[k] for k in ("refactor", "krylov") if k in est]:
            body.append([r["label"], g(r["total_s"]), r["iterations"], r["evaluations"],
                         f"{r['J_end']:.3e}", f"{r['E_end']:.4f}",
                         f"{r['factorizations']}" + (
                             f" (+ {r['ours_stats']['krylov_iterations']:g} CG its)"
                             if r.get("ours_stats", {}).get("krylov_iterations") else ""),
                         f"{t['total_s'] / r['total_s']:.1f}×"])
        lines += [f"(c) A small estimation (start E_inner = {E_START:g}, true {E_TRUE:g}, at "
                  f"most {est['max_iterations']} iterations; J at the start "
                  f"{t['J_start']:.3e}):", "", markdown_table(hdr, body), ""]
    lines += [f"Set-up (not in the ratios): ours ForwardProblem {g(res['setup_s']['ours'])} s; "
              f"theirs tape recording incl. first solve {g(res['setup_s']['theirs_tape'])} s, "
              f"first derivative {g(res['setup_s']['theirs_first_derivative'])} s.", ""]
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.4), dpi=110)
    labels, theirs, ours = [], [], []
    for key, short in (("F_change", "F change"), ("E_change", "E change")):
        for name in ("refactor", "krylov"):
            if name in res.get(key, {}):
                labels.append(f"{short}\nours {name}")
                theirs.append(res[key]["theirs"]["median_s"])
                ours.append(res[key][name]["median_s"])
    x = np.arange(len(labels))
    ax[0].bar(x - 0.2, theirs, 0.4, label="dolfinx-adjoint 0.4")
    ax[0].bar(x + 0.2, ours, 0.4, label="femreg_fenicsx")
    for i, (a, b) in enumerate(zip(theirs, ours)):
        ax[0].text(i, max(a, b) * 1.15, f"{a / b:.1f}×", ha="center", fontsize=8)
    ax[0].set_yscale("log")
    ax[0].set_xticks(x, labels, fontsize=8)
    ax[0].set_ylabel("J + dJ, seconds (median)")
    ax[0].set_title(f"{res['dofs']:,} dofs", fontsize=9)
    ax[0].legend(fontsize=8)
    est = res.get("estimate")
    if est:
        for key, style in (("theirs", "o-"), ("refactor", "s--"), ("krylov", "^:")):
            if key in est:
                r = est[key]
                ax[1].semilogy(r["history_J"], style, ms=3,
                               label=f"{r['label']} ({r['total_s']:.0f} s)")
        ax[1].set_xlabel("evaluation")
        ax[1].set_ylabel("J")
        ax[1].set_title("(c) L-BFGS-B on the same reduced problem", fontsize=9)
        ax[1].legend(fontsize=8)
    else:
        ax[1].axis("off")
    fig.suptitle(f"dolfinx-adjoint vs femreg_fenicsx — {res['env']}, load "
                 f"{res['loadavg_range'][0]:.1f}–{res['loadavg_range'][1]:.1f}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


MISFIT = ("J = ½ Σ_{v ∈ moving-surface vertices (both spheres)} |u(v) − u_d(v)|², u = K(E)⁺ f "
          "(floating scene, rigid part removed), u_d = K(E_inner = 150)⁺ f_pressure(1); "
          "evaluated at E_inner = 200, f = P_f(f_pressure (1 + 0.1 ξ)). In UFL: vertex "
          "quadrature with lumped-mass weights (exact vertex sums), 3-2-1 support as "
          "Dirichlet pins, rigid part removed by 6 assembled coefficients c_k = r_kᵀu. "
          "Force gradients compared after P_f (projection onto equilibrated forces).")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--quick", action="store_true", help=f"coarse mesh h = {QUICK_H} (~12k dofs)")
    p.add_argument("--mesh-size", type=float, default=None,
                   help=f"mesh size h (default {DEFAULT_H}, ~50k dofs)")
    p.add_argument("--repeats", type=int, default=None, help="repeats per timing (default 5, "
                   "3 with --quick)")
    p.add_argument("--iterations", type=int, default=30, help="L-BFGS-B iterations in (c)")
    p.add_argument("--no-estimate", action="store_true", help="skip part (c)")
    p.add_argument("--no-krylov", action="store_true", help="skip ours with reuse='krylov'")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out",
                   help="output directory (default benchmarks/out)")
    p.add_argument("--env", default=None, help="name of this environment in the file names")
    p.add_argument("--report-only", action="store_true",
                   help="only re-render .md/.png from an existing JSON")
    args = p.parse_args(argv)
    env = args.env or default_env(with_closest_points=False)
    stem = args.out / f"adjoint_{env}"
    if args.report_only:
        rerender(stem, markdown, plot)
        return 0
    if comm.size > 1:
        say("bench_adjoint.py runs on one rank")
        return 2
    h = args.mesh_size or (QUICK_H if args.quick else DEFAULT_H)
    repeats = args.repeats or (3 if args.quick else 5)
    args.out.mkdir(parents=True, exist_ok=True)
    import dolfinx_adjoint  # noqa: PLC0415  (optional: setup-wheel.sh --adjoint)
    import pyadjoint  # noqa: PLC0415

    res = {"benchmark": "adjoint_side_by_side", "env": env, **machine_info(), "h": h,
           "repeats": repeats, "misfit": MISFIT, "tolerance": TOL}
    dirty = git_dirty()  # femreg_fenicsx/ files differing from the commit (editable install)
    res["package_files_modified"] = None if dirty is None else [ln[3:] for ln in dirty]
    res["versions"]["dolfinx_adjoint"] = dolfinx_adjoint.__version__
    res["versions"]["pyadjoint_ad"] = version("pyadjoint-ad")
    res["versions"]["fenicsx_compat"] = version("fenicsx-compat")
    loads = [load1()]
    agree: list[dict[str, float]] = []
    say(f"adjoint benchmark {env}: h = {h}, repeats {repeats}, load {loads[0]:.1f}")
    s = Setting(h)
    t0 = time.perf_counter()
    ours = {"refactor": Ours(s, "refactor")}
    r0 = ours["refactor"](E_START, s.f0)  # also the first factorization at E_START
    if not args.no_krylov:
        ours["krylov"] = Ours(s, "krylov")
        ours["krylov"](E_START, s.f0)
    res["setup_s"] = {"ours": time.perf_counter() - t0}
    res.update(dofs=s.fp.dofs, n_force_components=s.fp.n_force_controls, n_moving=s.n_moving,
               mesh_s=s.mesh_s)
    say(f"  {s.fp.dofs} dofs, {s.fp.n_force_controls} force components, {s.n_moving} moving "
        f"vertices; {s.fp.treatment}")
    theirs = Theirs(s)
    res["setup_s"]["theirs_tape"] = theirs.tape_s
    res["theirs_tape_blocks"] = theirs.n_blocks
    t0 = time.perf_counter()
    d0 = theirs.rf.derivative()
    res["setup_s"]["theirs_first_derivative"] = time.perf_counter() - t0
    nloc = len(theirs.inner_cells)
    first = (theirs.J0, float(np.sum(np.asarray(d0[0].x.array)[:nloc][theirs.inner_cells])),
             s.Pf(s.fp.forces.values_of(np.asarray(d0[1].x.array)[:s.n]).ravel()))
    agree.append(agreement(first, r0))
    res["at_start"] = {"J": r0[0], "dJ_dE": r0[1], "dJ_df_max": float(np.abs(r0[2]).max()),
                       "agreement": agree[0]}
    say(f"  at the start: J = {r0[0]:.6e}, dJ/dE = {r0[1]:.6e}; theirs vs ours "
        + ", ".join(f"{k} {v:.1e}" for k, v in agree[0].items()))
    theirs(E_START, s.f0)  # a first replay (warm-up of the replay path, not timed)

    point = (E_START, s.f0)
    for key, kind in (("F_change", "F"), ("E_change", "E")):
        r = part_changes(s, theirs, ours, kind, repeats, point)
        point = tuple(r.pop("end"))
        res[key] = r
        agree.append(r["agreement_worst"])
        loads += r["loadavg_1min"]
        say(f"  ({'a' if kind == 'F' else 'b'}) {kind} change: theirs "
            f"{r['theirs']['median_s']:.3f} s (factorizations {r['theirs']['factorizations']})"
            + "".join(f", ours {n} {r[n]['median_s']:.4f} s ({r['theirs']['median_s'] / r[n]['median_s']:.1f}×)"
                      for n in ours)
            + f"; agreement {max(r['agreement_worst'].values()):.1e}; load {load1():.1f}")
        res["agreement_worst"] = worst(agree)
        res["agreement_ok"] = bool(max(res["agreement_worst"].values()) <= TOL)
        write_results(stem, {**res, "loadavg_range": [min(loads), max(loads)]}, markdown, plot,
                      echo=False)
    if not args.no_estimate:
        est = {"max_iterations": args.iterations}
        est["theirs"] = part_estimate(s, theirs, args.iterations, "dolfinx-adjoint")
        for name, o in ours.items():
            est[name] = part_estimate(s, o, args.iterations, f"ours {name}")
        est["E_end_diff_rel"] = max(rel_E(est[k]["E_end"], est["theirs"]["E_end"])
                                    for k in ours)
        res["estimate"] = est
        loads += [x for k in ("theirs", *ours) for x in est[k]["loadavg_1min"]]
    res["agreement_worst"] = worst(agree)
    res["agreement_ok"] = bool(max(res["agreement_worst"].values()) <= TOL)
    res["loadavg_range"] = [min(loads), max(loads)]
    res["loadavg_at_end"] = list(os.getloadavg())
    res["total_s"] = time.perf_counter() - T_START
    write_results(stem, res, markdown, plot)
    pyadjoint.get_working_tape().clear_tape()
    return 0 if res["agreement_ok"] else 1


T_START = time.perf_counter()

if __name__ == "__main__":
    sys.exit(main())
