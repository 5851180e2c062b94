"""Hyperelastic forward problems: Newton on R(u) = ∫ ∂ψ/∂F : ∇v dx − B f = 0.

A law is a strain energy density ``psi(F, params) -> UFL`` (F = I + ∇u the deformation
gradient, ``params`` the per-subdomain DG0 coefficients as for linear laws), written as a user
would write theirs; :data:`LAWS` holds Saint Venant–Kirchhoff and compressible neo-Hookean.
The residual and its tangent come from ``ufl.derivative``. Loads are dead loads (the nodal
forces do not follow the deformation).

:class:`HyperelasticProblem` is a :class:`~femreg_fenicsx.forward.ForwardProblem` with the
nonlinear state: :meth:`~HyperelasticProblem.state` runs Newton (backtracking line search;
load stepping, the increment halved, when a step fails), warm-started from the last
converged state; :meth:`~HyperelasticProblem.adjoint` and
:meth:`~HyperelasticProblem.tangent_solve` reuse the factorization of the tangent at the
converged state; sensitivities are λᵀ ∂R/∂θ_j there. The linear stiffness K(E) of the base
class is the tangent at u = 0: it stays in use for the Dirichlet-to-Neumann preconditioner of
the forces. Floating scenes are held by the base class's 3-2-1 support (its six dofs stay at
zero displacement: with dead loads equilibrated in the reference configuration, the support
takes the small moment the deformation leaves unbalanced, logged). A Newton failure or an
inverted cell (det F ≤ 0) raises :class:`NewtonError` naming where and at which load
fraction; the optimizer treats it as a failed step and backs off.
"""

from __future__ import annotations

from mpi4py import MPI
from petsc4py import PETSc

import logging
import time
from collections.abc import Callable, Mapping

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl

from femreg_fenicsx import compat
from femreg_fenicsx.discretization import owned_global
from femreg_fenicsx.exceptions import LoadError, NewtonError, SceneError, SolverError
from femreg_fenicsx.forms import set_piecewise
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.mesh import MeshData
from femreg_fenicsx.scene import Scene

__all__ = ["LAWS", "HyperelasticProblem", "NewtonError", "neo_hookean",
           "saint_venant_kirchhoff"]

log = logging.getLogger(__name__)

Expr = ufl.core.expr.Expr
StrainEnergy = Callable[[Expr, Mapping[str, Expr]], Expr]


def _lame(params: Mapping[str, Expr]) -> tuple[Expr, Expr]:
    E, nu = params["E"], params["nu"]
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def saint_venant_kirchhoff(F: Expr, params: Mapping[str, Expr]) -> Expr:
    """ψ = μ tr(E²) + λ/2 tr(E)², E = ½(FᵀF − I) the Green–Lagrange strain."""
    mu, lmbda = _lame(params)
    Eg = 0.5 * (F.T * F - ufl.Identity(F.ufl_shape[0]))
    return mu * ufl.tr(Eg * Eg) + 0.5 * lmbda * ufl.tr(Eg) ** 2


def neo_hookean(F: Expr, params: Mapping[str, Expr]) -> Expr:
    """Compressible neo-Hookean: ψ = μ/2 (tr C − 3) − μ ln J + λ/2 (ln J)², C = FᵀF, J = det F."""
    mu, lmbda = _lame(params)
    J = ufl.det(F)
    return 0.5 * mu * (ufl.tr(F.T * F) - 3) - mu * ufl.ln(J) + 0.5 * lmbda * ufl.ln(J) ** 2


#: Built-in strain energies by the name a scene file gives (``law = "neo-hookean"``).
LAWS: dict[str, StrainEnergy] = {"saint-venant-kirchhoff": saint_venant_kirchhoff,
                                 "neo-hookean": neo_hookean}


class HyperelasticProblem(ForwardProblem):
    """Hyperelasticity with a kept tangent factorization (see the module docstring).

    Args:
        scene, meshdata: As for :class:`ForwardProblem`.
        energy: Strain energy ``psi(F, params)`` or a key of :data:`LAWS` (default the
            scene's ``law``).
        rtol, atol: Newton stops when |R| ≤ rtol |F_ext| + atol.
        max_iterations: Newton iterations per load step.
        max_halvings: How often a failed load increment may be halved.
        kwargs: The rest of :class:`ForwardProblem`'s arguments (P1 or P2; the mixed u–p
            element and ``reuse="krylov"`` are for linear laws).
    """

    tangent_is_K = False  # the tangent at the state, not the DtN map's K at u = 0

    def __init__(self, scene: Scene, meshdata: MeshData, *,
                 energy: StrainEnergy | str | None = None, rtol: float = 1e-12,
                 atol: float = 1e-14, max_iterations: int = 25, max_halvings: int = 6,
                 **kwargs: object) -> None:
        energy = scene.law if energy is None else energy
        if isinstance(energy, str):
            if energy not in LAWS:
                raise SceneError(f"law = {energy!r}: expected one of {sorted(LAWS)} for a "
                                 "hyperelastic problem")
            energy = LAWS[energy]
        kind = kwargs.get("discretization") or scene.discretization
        if kind == "P2-P1":
            raise SceneError("hyperelastic laws run on P1 or P2; the mixed u–p element "
                             "(P2-P1) is built for the linear law")
        if kwargs.get("reuse", "refactor") != "refactor":
            raise SceneError("a hyperelastic problem refactorizes its tangent at every state: "
                             "reuse must be 'refactor'")
        kwargs["reuse"] = "refactor"
        super().__init__(scene, meshdata, **kwargs)
        self.energy = energy
        self.rtol, self.atol = float(rtol), float(atol)
        self.max_iterations, self.max_halvings = int(max_iterations), int(max_halvings)
        W = self.W
        self._u = dolfinx.fem.Function(W, name="u")
        v, du = ufl.TestFunction(W), ufl.TrialFunction(W)
        F = ufl.Identity(3) + ufl.grad(self._u)
        self._psi = energy(F, self.forms.params)
        self._R_form = ufl.derivative(self._psi * ufl.dx, self._u, v)
        self._J_form = ufl.derivative(self._R_form, self._u, du)
        self._R = compat.form(self._R_form)
        self._J = compat.form(self._J_form)
        Q = self.forms.E.function_space
        self._detF = compat.form(ufl.det(F) * ufl.TestFunction(Q) * ufl.dx)
        self._vol = compat.form(ufl.TestFunction(Q) * ufl.dx)
        self._Jmat = dolfinx.fem.petsc.create_matrix(self._J)
        self._Jmat.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self._Jmat.setNearNullSpace(self._nullspace)
        self._tksp = self._make_ksp(self._solver_opts_without_null_pivots(),
                                    self._prefix + "tangent_")
        self._tangent_version = -1
        self._state: PETSc.Vec = self.K.createVecLeft()  # the last converged state
        self._state.set(0.0)
        self._state_load: PETSc.Vec = self.K.createVecLeft()  # ... and its load
        self._state_load.set(0.0)
        self._state_version = self.version
        self.newton_iterations = 0
        self.treatment = f"{self.treatment}; hyperelastic ({getattr(energy, '__name__', energy)})"
        if self.floating:
            self.treatment += ", held by the 3-2-1 support"

    # --- assembly -------------------------------------------------------------------------------
    def _set_u(self, x: PETSc.Vec) -> None:
        self._u.x.array[:x.getLocalSize()] = x.getArray(readonly=True)
        self._u.x.scatter_forward()

    def _rows(self, extra: np.ndarray | None = None) -> np.ndarray:
        """Global rows held fixed in Newton: the 3-2-1 support and ``extra`` (global)."""
        rows = [self._pins_global] if self.floating_treatment == "support" else []
        if extra is not None:
            rows.append(extra)
        return np.unique(np.concatenate(rows)).astype(np.int32) if rows \
            else np.zeros(0, dtype=np.int32)

    def _residual(self, x: PETSc.Vec, load: PETSc.Vec, rows: np.ndarray) -> PETSc.Vec:
        """R(x) − load with the constrained rows zero."""
        self._set_u(x)
        r = dolfinx.fem.petsc.assemble_vector(self._R)
        r.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        r.axpy(-1.0, load)
        arr = r.getArray()
        first = r.getOwnershipRange()[0]
        n = r.getLocalSize()
        arr[self._fixed_w[self._fixed_w < n]] = 0.0
        mine = rows[(rows >= first) & (rows < first + n)] - first
        arr[mine] = 0.0
        r.stateIncrease()  # (raw writes keep PETSc's cached norms)
        return r

    def _tangent(self, x: PETSc.Vec, rows: np.ndarray) -> None:
        """Assemble and factorize the tangent at x (constrained rows/columns: identity)."""
        self._set_u(x)
        compat.assemble_matrix_into(self._Jmat, self._J, self.bcs, 1.0)
        if len(rows):  # (the same global list on every rank)
            self._Jmat.zeroRowsColumns(rows, diag=1.0)
        t0 = time.perf_counter()
        self._tksp.setOperators(self._Jmat)
        self._tksp.setUp()
        self._release_options(self._prefix + "tangent_")
        self.stats.factorizations += 1
        self.stats.factorize_s += time.perf_counter() - t0

    def _tangent_apply(self, b: PETSc.Vec, x: PETSc.Vec) -> None:
        t0 = time.perf_counter()
        self._tksp.solve(b, x)
        if self._tksp.getConvergedReason() < 0:
            raise SolverError(f"scene {self.scene.name!r}: tangent solve diverged "
                              f"(KSP reason {self._tksp.getConvergedReason()})")
        self.check_residual(self._Jmat, x, b, "tangent solve")
        self.stats.solves += 1
        self.stats.solve_s += time.perf_counter() - t0

    def inverted_cells(self, x: PETSc.Vec) -> tuple[int, np.ndarray | None]:
        """(number of cells whose mean det F ≤ 0, the centroid of the worst) at x. Collective."""
        self._set_u(x)
        d = dolfinx.fem.petsc.assemble_vector(self._detF)
        vol = dolfinx.fem.petsc.assemble_vector(self._vol)
        mean = d.getArray(readonly=True) / vol.getArray(readonly=True)
        bad = np.flatnonzero(~(mean > 0))
        n = self.comm.allreduce(len(bad), op=MPI.SUM)
        where = None
        if n:
            Q = self.forms.E.function_space
            X = Q.tabulate_dof_coordinates()[:len(mean), :3]
            k = int(np.argmin(np.where(np.isfinite(mean), mean, -np.inf)))
            cand = (float(mean[k]) if len(mean) else np.inf, X[k].tolist() if len(mean) else None)
            where = np.array(min(self.comm.allgather(cand), key=lambda c: c[0])[1])
        d.destroy()
        vol.destroy()
        return n, where

    # --- Newton ---------------------------------------------------------------------------------
    def _newton(self, x: PETSc.Vec, load_from: PETSc.Vec, load_to: PETSc.Vec,
                rows: np.ndarray, prescribed: tuple[np.ndarray, PETSc.Vec, PETSc.Vec] | None
                = None) -> PETSc.Vec:
        """Continue the converged state x (load ``load_from``) to ``load_to``; with
        ``prescribed`` = (local rows, values from, values to) also move prescribed dofs.
        Returns the new state (x is not changed)."""
        x = x.copy()
        scale = max(load_to.norm(), load_from.norm())
        if prescribed is not None:
            scale = max(scale, self._stiffness_scale() * prescribed[2].norm())
        tol = self.rtol * scale + self.atol  # (1e4 × tol: the rounding floor accepted)
        step, done, halvings = 1.0, 0.0, 0
        load = load_to.duplicate()
        while done < 1.0:
            s = min(1.0, done + step)
            load.set(0.0)
            load.axpy(1.0 - s, load_from)
            load.axpy(s, load_to)
            trial = x.copy()
            if prescribed is not None:
                local, v0, v1 = prescribed
                ta = trial.getArray()
                ta[local] = ((1.0 - s) * v0.getArray(readonly=True)[local]
                             + s * v1.getArray(readonly=True)[local])
                trial.stateIncrease()
            ok, info = self._newton_step(trial, load, rows, tol, 1e4 * tol)
            if ok:
                x.destroy()
                x, done = trial, s
                step = min(2 * step, 1.0 - done) if halvings else step
            else:
                trial.destroy()
                halvings += 1
                if halvings > self.max_halvings:
                    n, where = self.inverted_cells(x)
                    raise NewtonError(
                        f"scene {self.scene.name!r}: Newton failed between load fractions "
                        f"{done:.4g} and {done + step:.4g} after {halvings - 1} halvings "
                        f"({info}); E = {self.E_dict()}"
                        + (f"; {n} inverted cell(s) at the last converged state, the worst "
                           f"near {np.round(where, 4).tolist()}" if n else ""))
                step *= 0.5
                log.info("Newton: %s; halving the load increment to %.3g", info, step)
        load.destroy()
        return x

    def _stiffness_scale(self) -> float:
        return float(self.K.norm(PETSc.NormType.INFINITY))

    def _newton_step(self, x: PETSc.Vec, load: PETSc.Vec, rows: np.ndarray,
                     tol: float, floor: float) -> tuple[bool, str]:
        """Newton iterations from x (in place) on R(x) = load; (converged, what happened).
        |R| ≤ tol converges; so does a step that cannot decrease |R| ≤ ``floor`` (rounding:
        the internal forces' own last digits)."""
        r = self._residual(x, load, rows)
        rn = r.norm()
        dx = x.duplicate()
        try:
            for it in range(self.max_iterations):
                if not np.isfinite(rn):
                    return False, f"residual not finite at iteration {it}"
                if rn <= tol:
                    return True, f"converged in {it} iterations"
                self._tangent(x, rows)
                r.scale(-1.0)
                self._tksp.solve(r, dx)
                if self._tksp.getConvergedReason() < 0:
                    return False, "tangent solve failed"
                self.newton_iterations += 1
                alpha, accepted = 1.0, False
                for _ in range(8):  # backtracking on |R| (and det F > 0: ln J finite)
                    x.axpy(alpha, dx)
                    r_try = self._residual(x, load, rows)
                    rn_try = r_try.norm()
                    if np.isfinite(rn_try) and rn_try < max(rn, tol) * (1 - 1e-4 * alpha) \
                            and self.inverted_cells(x)[0] == 0:
                        accepted = True
                        r.destroy()
                        r, rn = r_try, rn_try
                        break
                    r_try.destroy()
                    x.axpy(-alpha, dx)
                    alpha *= 0.5
                if not accepted and rn <= floor:
                    return True, f"converged to the rounding floor |R| = {rn:.2e} in {it} its"
                if not accepted:
                    n, where = self.inverted_cells(x)
                    return False, (f"no decrease of |R| = {rn:.3e} along the Newton step at "
                                   f"iteration {it}" + (f" ({n} inverted cells near "
                                                        f"{np.round(where, 4).tolist()})"
                                                        if n else ""))
            return rn <= tol, f"|R| = {rn:.3e} > {tol:.1e} after {self.max_iterations} iterations"
        finally:
            r.destroy()
            dx.destroy()

    # --- the forward interface --------------------------------------------------------------------
    def state(self, b: PETSc.Vec) -> PETSc.Vec:
        """Newton for the load b, warm-started from the last converged state (from zero after
        a change of E or of the parameters). Collective."""
        if self.floating:
            imb = self.imbalance(b)
            if imb > 1e-8:
                raise LoadError(f"load on the floating scene {self.scene.name!r} has a net "
                                f"force or moment (|Rᵀb|/|b| = {imb:.2e} > 1e-08)")
        rows = self._rows()
        try:  # from the last state (an initial guess only when E has changed since)
            x = self._newton(self._state, self._state_load, b, rows)
        except NewtonError:
            if self._state.norm() == 0:
                raise
            log.info("Newton from the last state failed: continuing from zero")
            zero = self._state.duplicate()
            zero.set(0.0)
            x = self._newton(zero, zero, b, rows)
            zero.destroy()
        self._tangent(x, rows)  # kept for adjoint and tangent solves
        self._tangent_version = self.version
        x.copy(self._state)
        b.copy(self._state_load)
        self._state_version = self.version
        if self.floating:  # as the linear problem: the state without its (small) rigid part
            self._nullspace.remove(x)
        return x

    def _pinned_solve(self, y: PETSc.Vec, project_rhs: bool) -> PETSc.Vec:
        if self._tangent_version != self.version:
            raise SolverError("tangent solve before a state at the current parameters "
                              "(call state() first)")
        b = y.copy()
        if project_rhs and self.floating:
            self._nullspace.remove(b)
        arr = b.getArray()
        arr[self._pins_local] = 0.0
        b.stateIncrease()
        x = b.duplicate()
        self._tangent_apply(b, x)
        b.destroy()
        return x

    def adjoint(self, g: PETSc.Vec) -> PETSc.Vec:
        """λ = J⁻¹ Π g at the last state (J symmetric, the 3-2-1 rows held; Π removes the
        rigid part, as the state returned does on floating scenes). Collective."""
        return self._pinned_solve(g, project_rhs=True)

    def factorize_current(self) -> None:
        """Nothing: the tangent solves are of the last state's tangent, not of K."""

    def tangent_solve(self, y: PETSc.Vec) -> PETSc.Vec:
        """δu = Π J⁻¹ y at the last state: the returned state's derivative along a residual
        change y. Collective."""
        x = self._pinned_solve(y, project_rhs=False)
        if self.floating:
            self._nullspace.remove(x)
        return x

    def dK_u(self, j: int, u: PETSc.Vec, y: PETSc.Vec | None = None, *,
             name: str = "E") -> PETSc.Vec:
        """y = ∂R/∂θ_j at the last state, θ = ``name`` (``u`` is the state :meth:`state`
        returned; R is evaluated at its pinned original). Collective."""
        y = self.K.createVecLeft() if y is None else y
        self._param(name)
        sub = self.scene.subdomains[j]
        set_piecewise(self.forms.chi, self.meshdata.cell_tags, {sub.tag: 1.0})
        key = f"_dR_{name}"
        if key not in self._sens_forms:
            self._sens_forms[key] = compat.form(ufl.derivative(
                self._R_form, self.forms.params[name], self.forms.chi))
        self._set_u(self._state)
        t = dolfinx.fem.petsc.assemble_vector(self._sens_forms[key])  # ghosted
        t.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        if self.bcs:
            dolfinx.fem.petsc.set_bc(t, self.bcs)
        arr = t.getArray(readonly=True).copy()
        arr[self._pins_local] = 0.0
        y.setArray(arr)
        t.destroy()
        return y

    def sensitivities(self, name: str, u: PETSc.Vec, lam: PETSc.Vec) -> np.ndarray:
        """λᵀ ∂R/∂θ_j at the last state for every subdomain j (scene order); ``u`` is the
        state :meth:`state` returned. Collective."""
        self._param(name)
        key = f"_nl_{name}"
        if key not in self._sens_forms:
            lam_fn = dolfinx.fem.Function(self.W)
            theta = self.forms.params[name]
            form = ufl.derivative(ufl.action(self._R_form, lam_fn), theta,
                                  ufl.TestFunction(theta.function_space))
            self._sens_forms[key] = (compat.form(form), lam_fn)
        L, lam_fn = self._sens_forms[key]
        self._set_u(self._state)
        lam_fn.x.array[:lam.getLocalSize()] = lam.getArray(readonly=True)
        lam_fn.x.scatter_forward()
        return self._sum_over_subdomains(L, name)

    def solve_forces(self, f: np.ndarray, *, project: bool = False) -> PETSc.Vec:
        """The (nonlinear) displacement for nodal forces f. Collective."""
        b = self.force_vector(f)
        x = self.state(b)
        b.destroy()
        return x

    def solve_prescribed(self, displacement: Mapping[str, Callable[[np.ndarray], np.ndarray]
                                                     | np.ndarray],
                         f: np.ndarray | None = None) -> tuple[PETSc.Vec, np.ndarray]:
        """Newton with u prescribed on some boundaries (load-stepped from zero); returns
        (u, the internal forces R(u) at the force nodes as nodal forces). Collective."""
        values, local = self._prescribed_values(displacement)
        # (no 3-2-1 support: like the linear problem's, the prescribed boundaries hold it)
        rows = np.unique(np.concatenate(self.comm.allgather(owned_global(self.disc, local))))
        rows = rows.astype(np.int32)
        load = self.force_vector(f) if f is not None else self.K.createVecLeft()
        if f is None:
            load.set(0.0)
        zero = self.K.createVecLeft()
        zero.set(0.0)
        x = self._newton(zero, zero, load, rows, prescribed=(local, zero, values))
        self._set_u(x)
        r = dolfinx.fem.petsc.assemble_vector(self._R)
        r.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        reactions = self.reaction_forces(r)
        for obj in (r, values, load, zero):
            obj.destroy()
        return x, reactions

    def destroy(self) -> None:
        for obj in (self._Jmat, self._tksp, self._state, self._state_load):
            obj.destroy()
        super().destroy()


def forward_problem(scene: Scene, meshdata: MeshData, **kwargs: object) -> ForwardProblem:
    """The forward problem of a scene's ``law``: :class:`ForwardProblem` for ``"linear"``,
    :class:`HyperelasticProblem` otherwise. Collective."""
    if scene.law == "linear":
        return ForwardProblem(scene, meshdata, **kwargs)
    if kwargs.get("reuse") == "krylov":
        kwargs["reuse"] = "refactor"  # the tangent changes with every state
    return HyperelasticProblem(scene, meshdata, **kwargs)

