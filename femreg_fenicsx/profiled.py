"""Variable projection: E (and parameter controls) optimized with the forces solved per E.

``EstimateOptions(mode="profiled")`` with a force basis (polynomial or Laplace–Beltrami).
The force model is the basis' own at every E: the force-node displacements w lie in the
span of the basis B, so the forces are S(E) B a with S(E) the Dirichlet-to-Neumann map at
the *current* E. (The joint and alternating modes parametrize the forces by the map at the
start, S(E₀) B a: a model that depends on the start. Measured on the curved tube's pinch
at h 0.6, Laplace–Beltrami k = 25, exact targets: the profiled misfit min_a Φ(E, a) has its
minimum at core E ≈ 100 with the map at E₀ = 200, ≈ 82 with E₀ = 33.3, ≈ 95 with the map at
E — the runs' start dependence, −3 % against −16 %, was the model's.)

For fixed E the displacement is linear in the coefficients a (and the floating scenes'
rigid coefficients c): u = Σ_k a_k K⁺ S b_k + Σ_l c_l R_l. So each outer point costs two
factorizations (the map's constrained K and K), one re-solve per column for P1 (the map's
held solve is K⁻¹ S b_k itself), two for other elements, and two per outer variable for
its derivative; the inner fit, min over (a, c) of the closest-point misfit, runs on the
columns' vertex values with no solve at all (Levenberg–Marquardt on the distance vectors'
own Jacobian, warm-started at the last accepted point's coefficients). The outer problem
over z = [ln E (free subdomains), θ / θ₀] has a handful of unknowns and the exact
Gauss–Newton model of the joint problem, whose Schur complement profiles the forces out: a
Levenberg–Marquardt iteration, each accepted point one iteration of the history. It stops
when the undamped profiled step is below ``lnE_step_tol`` in every outer variable, after
taking that last step.

Linear laws only (a hyperelastic displacement is not linear in the forces). The inner fit
is local: the closest-point misfit has several minima in the coefficients (see
:meth:`_Profile._fit`), so runs that differ in rounding (1 and 2 ranks) end about 1e-6
apart in E, not at the joint mode's 1e-8.
"""

from __future__ import annotations

from mpi4py import MPI

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from .collective import collective
from .exceptions import SceneError
from .misfit import residuals_and_jacobian
from .reduced import ProfiledLnE, ReducedFunctional

log = logging.getLogger(__name__)

#: largest step of ln E (and θ / θ₀) per outer iteration: a factor e^0.5 ≈ 1.65
MAX_STEP = 0.5
#: Levenberg–Marquardt iterations of the inner force fit at one E (each without a solve)
INNER_ITERATIONS = 100
#: the inner fit stops when Φ falls by less than this fraction in an iteration
INNER_RTOL = 1e-13
#: start each inner fit at the last accepted point's coefficients (else at zero: measured
#: on the tube's pinch, polynomial basis, h 0.4, 5–10× slower, 24 outer iterations against
#: 7, and better fits on exact targets, Φ 1.661e-4 against 1.744e-4 and 1.767e-4)
WARM_START = True
#: at convergence, refit from zero coefficients and go on from there if it fits better, at
#: most this many times (the warm starts can carry a local minimum of the fit along)
MAX_RESTARTS = 3
#: ... when the refit lowers Φ by more than this fraction (a smaller gain is the fit's
#: rounding: with 1e-9 a resumed Table 1 run on 0.11 took 11 more iterations to the same E)
RESTART_GAIN = 1e-3
#: at the answer, the inner fit is redone from zero coefficients and from this many
#: perturbations of the run's own, each coefficient scaled by 1 + REFIT_SPREAD ξ (ξ standard
#: normal, seeded); the refit farthest from the run's misfit, among those below
#: REFIT_WORSE × it, is :attr:`ProfiledLnE.refit_phi` (see
#: :func:`~femreg_fenicsx.optimizer.fit_warnings`). Measured on the layered box with noisy
#: open targets (16 seeds from E 10, 0.5.2 and 0.11): 4 perturbations × (1 + 0.3 ξ) flagged
#: 11 of 16 runs, 8 × (1 + ξ) all 16; on Table 1's exact cases the latter's perturbed fits
#: can end at 1e6 × the run's Φ, which REFIT_WORSE leaves out
REFIT_PERTURBED = 8
REFIT_SPREAD = 1.0
REFIT_WORSE = 2.0
#: rejected outer steps in a row before the run gives up ("no descent direction")
MAX_REJECTIONS = 12


@dataclasses.dataclass
class _Point:
    """The profiled problem at one outer point z: the fitted controls x, Φ, and the joint
    Gauss–Newton model in [z, a, c] (Gram matrix and gradient, allreduced)."""

    z: np.ndarray
    x: np.ndarray
    phi: float
    H: np.ndarray
    g: np.ndarray
    inner_iterations: int
    #: this rank's columns [∂u/∂z, ∂u/∂a, ∂u/∂c] at its moving vertices (n, 3, n_z + m + n_c)
    #: and their displacement u (n, 3)
    columns: np.ndarray
    u: np.ndarray
    #: the inner fit's coefficients [a, c] (global: the same on every rank)
    y: np.ndarray

    @property
    def n_z(self) -> int:
        return self.z.size

    def model(self) -> tuple[np.ndarray, np.ndarray]:
        """(the profiled Gauss–Newton step of z, (H⁻¹)_zz): the joint model's z part, the
        forces profiled out by the Schur complement."""
        Hinv = _pinv(self.H)
        return -(Hinv @ self.g)[:self.n_z], Hinv[:self.n_z, :self.n_z]

    def damped_step(self, mu: float) -> np.ndarray:
        """The z step of the joint model with μ diag(S) added to the Schur complement S."""
        n = self.n_z
        Hff_inv = _pinv(self.H[n:, n:])
        Hzf = self.H[:n, n:]
        S = self.H[:n, :n] - Hzf @ Hff_inv @ Hzf.T
        rhs = -(self.g[:n] - Hzf @ Hff_inv @ self.g[n:])
        S = S + mu * np.diag(np.diag(S))
        return _pinv(S) @ rhs


def _pinv(A: np.ndarray) -> np.ndarray:
    """Pseudo-inverse of a symmetric positive semi-definite matrix, Jacobi-scaled first (the
    columns mix ln E, force coefficients and rigid translations of different sizes)."""
    A = 0.5 * (A + A.T)
    d = np.sqrt(np.maximum(np.diag(A), 0.0))
    s = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
    return s[:, None] * np.linalg.pinv(s[:, None] * A * s[None, :], rcond=1e-12,
                                       hermitian=True) * s[None, :]


class _Profile:
    """Evaluates the profiled problem at outer points (see the module docstring)."""

    def __init__(self, rf: ReducedFunctional, basis: np.ndarray, x0: np.ndarray) -> None:
        self.rf = rf
        self.basis = basis
        fp = rf.fp
        self.names = list(fp.surfaces)
        self.X = np.concatenate([fp.surfaces[n].local_coords() for n in self.names]) \
            if self.names else np.zeros((0, 3))
        self.blocks = np.concatenate([fp.surfaces[n].blocks for n in self.names]) \
            if self.names else np.zeros(0, dtype=int)
        self.sizes = [len(fp.surfaces[n].blocks) for n in self.names]  # this rank's
        # θ in units of its start (1 where that is 0), as the other modes scale it
        t0 = np.abs(x0[rf.theta_slice])
        self.s_theta = np.where(t0 > 0, t0, 1.0)
        self.theta0 = x0[rf.theta_slice].copy()
        self.rigid = [fp.vertex_values(m).reshape(-1, 3)[self.blocks] for m in rf._R]
        self.n_solves = 0
        #: the inner fit's start (the coefficients of the last accepted point), and the last fit
        self.y_warm: np.ndarray | None = None
        self.last_y: np.ndarray | None = None

    # --- z <-> controls ---------------------------------------------------------------------
    def z_of(self, x: np.ndarray) -> np.ndarray:
        rf = self.rf
        return np.concatenate([np.log(x[rf.E_slice]), x[rf.theta_slice] / self.s_theta])

    def E_theta(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.rf.n_E
        return np.exp(z[:n]), z[n:] * self.s_theta

    def bounds(self, E_min: float, parameter_bounds: dict[str, tuple[float | None, float | None]]
               ) -> tuple[np.ndarray, np.ndarray]:
        rf = self.rf
        lo = [np.log(E_min)] * rf.n_E
        hi = [np.inf] * rf.n_E
        for (name, _), s in zip(rf.theta, self.s_theta):
            b = parameter_bounds.get(name, (None, None))
            lo.append(-np.inf if b[0] is None else b[0] / s)
            hi.append(np.inf if b[1] is None else b[1] / s)
        return np.array(lo, dtype=float), np.array(hi, dtype=float)

    # --- the residuals of u = U coefficients -------------------------------------------------
    def _residuals(self, u: np.ndarray, exact: bool = True
                   ) -> tuple[float, np.ndarray, np.ndarray]:
        """(Φ, residual vectors (n, 3), their Jacobians (n, 3, 3)) of this rank's moving
        vertices displaced by u (n, 3): the distance vectors' own
        (:func:`closest_point_jacobian`, for steps) or with ``exact`` False the distance's
        gradient m mᵀ (:func:`residual_jacobian`, for the reported curvature). Collective."""

        fp = self.rf.fp
        r, M = [], []
        start = 0
        for name, n in zip(self.names, self.sizes):
            P = self.X[start:start + n] + u[start:start + n]
            with collective(fp.comm, f"the misfit of {name!r}"):
                d, J = residuals_and_jacobian(P, self.rf.targets[name], vector=exact)
            r.append(d.reshape(-1, 3))
            M.append(J)
            start += n
        r_all = np.concatenate(r) if r else np.zeros((0, 3))
        M_all = np.concatenate(M) if M else np.zeros((0, 3, 3))
        phi = fp.comm.allreduce(0.5 * float(np.sum(r_all * r_all)), op=MPI.SUM)
        return phi, r_all, M_all

    def _fit(self, U: np.ndarray, y0: np.ndarray | None = None
             ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, int]:
        """min over coefficients y of Φ(u = U y), U (n, 3, m): Levenberg–Marquardt from y0
        (the last accepted point's coefficients; zero at the first) on the distance vectors'
        own Jacobian (:func:`closest_point_jacobian`). With the distance's gradient m mᵀ
        instead (point-to-plane everywhere) the fit slides along the targets and back: on
        the tube's pinch 100 steps to converge instead of 12, with plain Gauss–Newton 50
        halved steps and still 1e-5 relative off. The fit is a local one: the closest-point
        misfit has several minima in y (measured on the tube at E 100 from y = 0: Φ 2.2262e-4
        with this Jacobian, 2.2080e-4 with m mᵀ), so the profiled Φ depends on the path
        that led to z. Starting with 20 or 50 m mᵀ iterations and finishing on this Jacobian
        was tried: on the tube's pinch and combined loads from E 200 and 33.3 the starts
        still ended 0.3–1.0 % apart (0.4–1.0 % without). Returns (y, Φ, residuals,
        Jacobians, iterations). Collective."""
        y = np.zeros(U.shape[2]) if y0 is None else y0.copy()
        return self._lm(U, y, True, INNER_ITERATIONS, INNER_RTOL)

    def _lm(self, U: np.ndarray, y: np.ndarray, exact: bool, limit: int, rtol: float
            ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, int]:
        """Levenberg–Marquardt on Φ(u = U y) from y, on the distance vectors' Jacobian
        (``exact``) or m mᵀ, until an iteration lowers Φ by less than ``rtol`` of it.
        Collective."""
        comm = self.rf.fp.comm
        phi, r, M = self._residuals(U @ y, exact)
        mu = 1e-4
        its = 0
        J = np.einsum("nij,njk->nik", M, U).reshape(-1, y.size)
        G = comm.allreduce(J.T @ J, op=MPI.SUM)
        b = comm.allreduce(J.T @ r.ravel(), op=MPI.SUM)
        for its in range(1, limit + 1):  # noqa: B007  (returned)
            step = -_pinv(G + mu * np.diag(np.diag(G))) @ b
            predicted = -(b @ step + 0.5 * step @ G @ step)
            if predicted <= rtol * phi:
                break
            yn = y + step
            phin, rn, Mn = self._residuals(U @ yn, exact)
            if phin < phi:
                decrease = phi - phin
                y, phi, r, M = yn, phin, rn, Mn
                J = np.einsum("nij,njk->nik", M, U).reshape(-1, y.size)
                G = comm.allreduce(J.T @ J, op=MPI.SUM)
                b = comm.allreduce(J.T @ r.ravel(), op=MPI.SUM)
                mu = max(mu / 5.0, 1e-12)
                if decrease <= rtol * phi:
                    break
            else:
                mu *= 8.0
                if mu > 1e8:
                    break
        return y, phi, r, M, its

    # --- one outer point --------------------------------------------------------------------
    def at(self, z: np.ndarray) -> _Point:
        """The profiled problem at z: the map S(E) and K(E) factorized, the columns K⁺ S b_k,
        the inner fit, the controls x it stands for and the joint Gauss–Newton model in
        [z, a, c]. Collective."""
        rf = self.rf
        fp = rf.fp
        E_free, theta = self.E_theta(z)
        fp.set_E(rf._full_E(E_free))
        if rf.n_theta:
            rf.set_parameters(theta)
        dtn = fp.dirichlet_to_neumann()
        try:
            SB, cols = self._columns(dtn)
            U = np.stack(cols + self.rigid, axis=2) if cols or self.rigid else \
                np.zeros((self.X.shape[0], 3, 0))
            y, phi, r, M, its = self._fit(U, self.y_warm if WARM_START else None)
            self.last_y = y
            a, c = y[:SB.shape[1]], y[SB.shape[1]:]
            x = rf.join(E_free, SB @ a, c, theta=theta)
            # the outer columns: ∂u/∂z at fixed a and c (the forces S(E) B a follow E)
            ev = rf.evaluate(x)
            w = self.basis @ a
            zcols = []
            for name, j, scale in (
                    [("E", int(j), float(e)) for j, e in zip(rf._free, E_free)]
                    + [(nm, j, float(s)) for (nm, j), s in zip(rf.theta, self.s_theta)]):
                dfw = dtn.derivative(j, name, w=w) * scale  # ∂(S w)/∂z_k
                b = fp.force_vector(rf.project_forces(dfw))
                y_k = fp.dK_u(j, ev.u, name=name)
                b.axpy(-scale, y_k)
                y_k.destroy()
                du = fp.tangent_solve(b)
                b.destroy()
                zcols.append(fp.vertex_values(du).reshape(-1, 3)[self.blocks])
                du.destroy()
        finally:
            dtn.destroy()
        Uz = np.stack(zcols, axis=2) if zcols else np.zeros((self.X.shape[0], 3, 0))
        cols = np.concatenate([Uz, U], axis=2)
        J = np.einsum("nij,njk->nik", M, cols).reshape(-1, cols.shape[2])
        comm = fp.comm
        H = comm.allreduce(J.T @ J, op=MPI.SUM)
        g = comm.allreduce(J.T @ r.ravel(), op=MPI.SUM)
        if not np.isclose(ev.phi, phi, rtol=1e-6, atol=1e-14 * max(ev.phi, 1e-300)):
            log.warning("profiled mode: Phi of the fitted controls %.9e differs from the "
                        "fit's %.9e", ev.phi, phi)
        return _Point(z=z.copy(), x=x, phi=float(ev.phi), H=H, g=g, inner_iterations=its,
                      columns=cols, u=U @ y, y=y.copy())

    def reported(self, point: _Point) -> _Point:
        """``point`` with its Gauss–Newton model on the distance's gradient m mᵀ
        (:func:`residual_jacobian`, tie-free, the normal distance the noise is in), as every
        mode reports curvatures and standard deviations. Collective."""
        _, r, M = self._residuals(point.u, exact=False)
        J = np.einsum("nij,njk->nik", M, point.columns).reshape(-1, point.columns.shape[2])
        comm = self.rf.fp.comm
        return dataclasses.replace(point, H=comm.allreduce(J.T @ J, op=MPI.SUM),
                                   g=comm.allreduce(J.T @ r.ravel(), op=MPI.SUM))

    def _columns(self, dtn: Any) -> tuple[np.ndarray, list[np.ndarray]]:
        """(S B, the columns K⁺ S b_k at this rank's moving vertices). For P1 the map's held
        solve is K⁻¹ S b itself (S is the exact Schur complement; on a floating scene up to
        its rigid part, projected off as K⁺ does): one solve per column. Otherwise the
        reaction S b_k (one solve) and K⁺ of it (another). Collective."""
        fp = self.rf.fp
        SB, cols = [], []
        for b in self.basis.T:
            if fp.disc.is_p1:
                u = dtn.extension(b)
                SB.append(dtn.reaction())
                if fp.floating:
                    fp.project_rigid(u)
                cols.append(fp.vertex_values(u).reshape(-1, 3)[self.blocks])
                u.destroy()
            else:
                SB.append(dtn.apply(b))
                cols.append(self._response_to_forces(SB[-1]))
        return np.stack(SB, axis=1), cols

    def _response_to_forces(self, f: np.ndarray) -> np.ndarray:
        """K⁺ f at this rank's moving vertices (n, 3): one solve. Collective."""
        fp = self.rf.fp
        b = fp.force_vector(self.rf.project_forces(f))
        u = fp.tangent_solve(b)
        b.destroy()
        out = fp.vertex_values(u).reshape(-1, 3)[self.blocks]
        u.destroy()
        return out


def profiled_lnE_of(point: _Point, rf: ReducedFunctional, s_theta: np.ndarray) -> ProfiledLnE:
    """The result's uncertainty model at the final point: ln E's (and θ's) profiled
    Gauss–Newton step and inverse curvature, from the same joint model the run stopped on."""
    step, C = point.model()
    n = rf.n_E
    scale = np.concatenate([np.ones(n), s_theta])  # θ back in its own units
    C_units = C * np.outer(scale, scale)
    d = np.sqrt(np.maximum(np.diag(C_units), 1e-300))
    return ProfiledLnE(step=step[:n], inverse_curvature=np.diag(C_units)[:n].copy(),
                       hessian=point.H, gradient=point.g, jtr=point.g,
                       theta_inverse_curvature=np.diag(C_units)[n:].copy(),
                       correlation=C_units / np.outer(d, d))


def model_at(rf: ReducedFunctional, opts: Any, x: np.ndarray, basis: np.ndarray
             ) -> ProfiledLnE:
    """The uncertainty model at x's E and θ, the forces fitted anew from zero coefficients
    (for a result whose run's model is gone: a resume past it). Collective."""
    prof = _Profile(rf, basis, x)
    return profiled_lnE_of(prof.reported(prof.at(prof.z_of(x))), rf, prof.s_theta)


def check_profiled(rf: ReducedFunctional, force_basis: str) -> None:
    """Refuse what the profiled mode cannot do, before anything runs."""
    from .nonlinear import HyperelasticProblem
    if force_basis == "nodal":
        raise SceneError("mode = 'profiled' needs a force basis (force_basis = 'polynomial' "
                         "or 'laplace-beltrami'): with nodal forces the inner fit would have "
                         "one unknown per force dof")
    if isinstance(rf.fp, HyperelasticProblem):
        raise SceneError("mode = 'profiled' needs a linear law: a hyperelastic displacement "
                         "is not linear in the forces (use mode = 'joint')")
    if not rf.n_F:
        raise SceneError("mode = 'profiled': the scene has no force boundary to profile out")
    if not (rf.n_E or rf.n_theta):
        raise SceneError("mode = 'profiled': no E or parameter control to optimize")


def run(rf: ReducedFunctional, opts: Any, x: np.ndarray, basis: np.ndarray, E_min: float,
        counter: dict[str, Any], record: Callable[..., None], first: bool
        ) -> tuple[np.ndarray, str, ProfiledLnE]:
    """The profiled (variable-projection) trial from x's E and θ: a Levenberg–Marquardt
    iteration over z on the profiled misfit. ``record(x, block, advance)`` adds an
    iteration to the history; ``counter["profiled_mu"]`` carries the damping across a
    resume. Returns (x, reason, the final model). Collective."""
    check_profiled(rf, opts.force_basis)
    prof = _Profile(rf, basis, x)
    lo, hi = prof.bounds(E_min, opts.parameter_bounds)
    z = np.clip(prof.z_of(x), lo, hi)
    y_resumed = counter.get("profiled_y")
    if y_resumed is not None and y_resumed.size == basis.shape[1] + len(prof.rigid):
        prof.y_warm = y_resumed  # a resume: the inner fit starts where the run had it
    point = prof.at(z)
    prof.y_warm = prof.last_y
    counter["profiled_y"] = prof.y_warm
    counter["profiled_mu"] = float(counter.get("profiled_mu", 0.0))
    if first:
        record(point.x, "initial", advance=False)
    mu = float(counter.get("profiled_mu", 0.0))
    rejections = 0
    restarts = 0
    reason = "converged"
    while True:
        step, _ = point.model()
        if np.all(np.abs(step) < opts.lnE_step_tol):
            # the last step is taken too (kept if Φ did not rise): where the iteration
            # converges fast it moves z by far less than the tolerance, so runs that
            # stopped on either side of it end at the same z to its square, not to it
            zn = np.clip(point.z + step, lo, hi)
            if not np.array_equal(zn, point.z) and counter["it"] < opts.max_iterations:
                last = prof.at(zn)
                if last.phi <= point.phi:
                    point = last
                    prof.y_warm = counter["profiled_y"] = prof.last_y
                    record(point.x, "profiled")
            # the warm-started fits may have carried a local minimum of the force fit along
            # the path: refit from zero coefficients here, and go on if that fits better
            if restarts < MAX_RESTARTS and counter["it"] < opts.max_iterations:
                restarts += 1
                kept = prof.y_warm
                prof.y_warm = None
                cold = prof.at(point.z)
                if cold.phi < point.phi * (1.0 - RESTART_GAIN):
                    log.info("profiled: a fit from zero coefficients at E %s lowers phi "
                             "%.6e -> %.6e; going on from it",
                             ", ".join(f"{e:.6g}" for e in point.x[rf.E_slice]), point.phi,
                             cold.phi)
                    point = cold
                    prof.y_warm = counter["profiled_y"] = prof.last_y
                    record(point.x, "profiled")
                    mu = 0.0
                    continue
                prof.y_warm = kept
            reason = "converged"
            break
        if counter["it"] >= opts.max_iterations:
            reason = "max_iterations"
            break
        d = point.damped_step(mu)
        big = float(np.max(np.abs(d))) if d.size else 0.0
        if big > MAX_STEP:
            d = d * (MAX_STEP / big)
        zn = np.clip(point.z + d, lo, hi)
        if np.array_equal(zn, point.z):  # pressed against a bound
            reason = "converged"
            break
        trial = prof.at(zn)
        if trial.phi < point.phi:
            point = trial
            prof.y_warm = prof.last_y
            mu = mu / 4.0 if mu > 1e-6 else 0.0
            rejections = 0
            counter["profiled_mu"] = mu
            counter["profiled_y"] = prof.y_warm
            record(point.x, "profiled")
            log.info("profiled: E %s, phi %.6e, inner fit %d iterations, mu %.2g",
                     ", ".join(f"{e:.6g}" for e in point.x[rf.E_slice]), point.phi,
                     point.inner_iterations, mu)
        else:
            rejections += 1
            if rejections > MAX_REJECTIONS:
                reason = "no descent direction"
                break
            mu = max(4.0 * mu, 1e-3)
    # the inner fit at the answer once more, from zero coefficients and from perturbed
    # ones: fits that end elsewhere show how far the inner fit's local minima are apart
    # here (no solve: the columns are the final point's; the same on every rank)
    U = point.columns[:, :, point.n_z:]
    rng = np.random.default_rng(0)
    starts = [None] + [point.y * (1.0 + REFIT_SPREAD * rng.standard_normal(point.y.size))
                       for _ in range(REFIT_PERTURBED)]
    # a fit more than REFIT_WORSE times worse than the run's does not fit the data (on
    # exact targets the perturbed starts can end at 1e6 × the run's Φ): not a rival branch
    phis = [p for p in (prof._fit(U, y0)[1] for y0 in starts) if p < REFIT_WORSE * point.phi]
    refit_phi = max(phis, key=lambda p: abs(p - point.phi)) if phis else None
    return point.x, reason, dataclasses.replace(
        profiled_lnE_of(prof.reported(point), rf, prof.s_theta),
        refit_phi=None if refit_phi is None else float(refit_phi))
