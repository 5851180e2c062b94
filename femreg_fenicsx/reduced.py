"""The reduced functional Φ(E, F) and its exact gradient from one adjoint solve.

Controls are one global numpy vector, identical on every rank (so scipy can run
redundantly on each rank)::

    x = [E_1, …, E_m,  f_1x, f_1y, f_1z,  f_2x, …,  c_1, …, c_6,  θ_1, …, θ_k]

* ``E_i``: Young's moduli of the *free* subdomains, in scene order
  (:attr:`ReducedFunctional.E_names`); the reference subdomain's E is not a control.
* ``f``: nodal forces, three components per force node, nodes ordered by input node id
  (:attr:`ReducedFunctional.force_node_ids`).
* ``c`` (floating scenes only): the rigid-body part of u, in length units: translations
  along x, y, z (``rigid_controls="translations"``, the default), then with ``"all"``
  rotations about x, y, z about the mesh centroid scaled by the RMS radius L (c = L θ).
  Rotations are off by default: for round shapes Φ hardly sees them (a rotated sphere is
  the same sphere), so they are nearly unidentifiable and let the forces drift.
* ``θ`` (only when asked for with ``parameters=``): further parameters of the law as
  controls, e.g. ``{"nu": ["core"]}`` for the core's Poisson ratio or a user law's fibre
  stiffness ``{"k_f": ["shell"]}``, in the order given (:attr:`ReducedFunctional.theta_names`,
  ``"nu[core]"``). ∂Φ/∂θ_j = −λᵀ (∂K/∂θ_j) u with the same adjoint λ.

Gradient (K symmetric, one adjoint solve on the forward's factorization):
``K λ = g`` with g = ∂Φ/∂u at the moving-surface vertices; then
``∂Φ/∂f = Sᵀ λ`` (λ at the force dofs) and ``∂Φ/∂E_j = −λᵀ K_j u``.

Floating scenes: forces act through their equilibrated part, ``F = S P_f f`` with P_f the
orthogonal projector off the rigid-body modes restricted to the force nodes, and
u = K⁺F orthogonal to the rigid modes. Φ is then a function of P_f f only and its
gradient lies in the equilibrated subspace (P_f ∇Φ = ∇Φ), so the optimizer never sees a
direction that leaves it. Since K⁺F is orthogonal to the rigid modes while a real target
motion is not, floating scenes also get rigid-body coefficients c as controls
(u = K⁺ P F + R c, ∂Φ/∂c = Rᵀ g); otherwise Φ could not reach 0 at the true parameters.
"""

from __future__ import annotations

from mpi4py import MPI
from petsc4py import PETSc

import dataclasses
import logging
import math
from collections.abc import Mapping

import numpy as np

from femreg_fenicsx.collective import collective
from femreg_fenicsx.exceptions import FemregError, SceneError
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.laplace_beltrami import laplace_beltrami_eigen
from femreg_fenicsx.misfit import (
    DistanceMap,
    TargetSurface,
    check_target_placement,
    check_targets,
    residual_jacobian,
    residuals,
)

__all__ = ["Evaluation", "ProfiledLnE", "RIGID_CONTROLS", "ReducedFunctional", "polynomial_basis",
           "residual_noise_estimate"]

#: rigid-body coefficients that become controls on floating scenes
RIGID_CONTROLS = {"none": 0, "translations": 3, "all": 6}

log = logging.getLogger(__name__)


def polynomial_basis(coords: np.ndarray, degree: int) -> np.ndarray:
    """Orthonormal basis (3N, m) of the nodal vector fields on N points whose every
    component is a polynomial of total degree <= ``degree`` in the coordinates.

    Force-node layout (three components per node, node-major). The monomials are taken in
    centred coordinates scaled to unit radius and orthonormalized by an SVD; directions that
    vanish on the points (e.g. x² + y² + z² − 1 on a sphere) are dropped, so m <= 3
    C(degree + 3, 3). Degree 1 already holds every affine field (translations, rotations,
    uniform stretch). Not collective, and not a basis to share between ranks as computed:
    symmetric point sets give equal singular values, whose vectors are any rotation of their
    subspace (:meth:`ReducedFunctional.polynomial_force_basis` broadcasts rank 0's).
    """
    if not isinstance(degree, int) or degree < 0:
        raise SceneError(f"polynomial_basis: degree = {degree!r}, expected an integer >= 0")
    X = np.asarray(coords, dtype=float)
    n = len(X)
    if n == 0:
        return np.zeros((0, 0))
    X = X - X.mean(axis=0)
    X = X / max(float(np.sqrt((X**2).sum(axis=1)).max()), 1e-300)
    exps = [(a, b, c) for t in range(degree + 1) for a in range(t + 1)
            for b in range(t + 1 - a) for c in [t - a - b]]
    P = np.stack([X[:, 0]**a * X[:, 1]**b * X[:, 2]**c for a, b, c in exps], axis=1)
    U, sv, _ = np.linalg.svd(P, full_matrices=False)
    Q = U[:, sv > 1e-10 * sv[0]]
    B = np.zeros((n, 3, Q.shape[1], 3))
    for comp in range(3):
        B[:, comp, :, comp] = Q
    return B.reshape(3 * n, 3 * Q.shape[1])


@dataclasses.dataclass
class Evaluation:
    """One forward evaluation: Φ, the displacement and per-surface misfits."""

    x: np.ndarray
    phi: float
    u: PETSc.Vec
    g: PETSc.Vec
    surface_phi: dict[str, float]
    n_vertices: int

    @property
    def rms(self) -> float:
        """RMS surface distance sqrt(Σ|d|² / N)."""
        return float(np.sqrt(2.0 * self.phi / max(self.n_vertices, 1)))


@dataclasses.dataclass
class ProfiledLnE:
    """:meth:`ReducedFunctional.profiled_lnE`: the Gauss–Newton model of ln E with the
    forces profiled out. ``step`` and ``inverse_curvature`` ((H⁻¹)_jj) have one entry per
    free subdomain; ``hessian`` (JᵀJ), ``gradient`` (the adjoint gradient) and ``jtr`` (Jᵀr)
    are the joint model's, in the variables [ln E, force coefficients, c, θ]."""

    step: np.ndarray
    inverse_curvature: np.ndarray
    hessian: np.ndarray
    gradient: np.ndarray
    jtr: np.ndarray
    #: (H⁻¹)_kk of the parameter controls θ (in their own units), the forces profiled out
    theta_inverse_curvature: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0))
    #: correlations of [ln E (free subdomains), θ] from H⁻¹, the forces profiled out
    correlation: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    #: nodal forces (:meth:`ReducedFunctional.profiled_nodal`): the parameters' profiled
    #: curvature came from CGLS iterations per parameter; ``converged`` False means it is an
    #: upper bound (the standard deviations lower bounds)
    iterations: int = 0
    converged: bool = True
    #: the force model's fitted-parameter count is not known (nodal forces: up to one per
    #: force dof), so no residual-based noise estimate sqrt(2Φ/(N − p)) exists
    nodal: bool = False
    #: nodal forces: the residual standard deviation the force prior's weight used
    sigma: float | None = None
    #: the profiled mode: Φ of the inner force fit redone at the final E from zero and from
    #: perturbed coefficients (the run's own fit is warm-started along its path), the
    #: farthest from the run's Φ among those below twice it, for
    #: :func:`~femreg_fenicsx.optimizer.fit_warnings`; None elsewhere
    refit_phi: float | None = None

    def std(self, sigma: float) -> np.ndarray:
        """Linearized standard deviation of ln E for residuals of standard deviation σ."""
        return sigma * np.sqrt(np.maximum(self.inverse_curvature, 0.0))

    def theta_std(self, sigma: float) -> np.ndarray:
        """Linearized standard deviation of each parameter control θ (its own units)."""
        return sigma * np.sqrt(np.maximum(self.theta_inverse_curvature, 0.0))

    @property
    def n_parameters(self) -> int:
        """The number of parameters the joint model fits: the numerical rank of JᵀJ (free
        ln E, force coefficients, rigid coefficients, θ) — the p of
        :func:`residual_noise_estimate`. Nodal forces: unknown (−1)."""
        if self.nodal:
            return -1
        H = np.asarray(self.hessian, dtype=float)
        if H.size == 0:
            return 0
        w = np.linalg.eigvalsh(0.5 * (H + H.T))
        return int(np.sum(w > 1e-12 * max(float(w.max()), 0.0)))

    def noise_level(self, phi: float, n_residuals: int, noise: float | None = None) -> float:
        """The residual standard deviation the uncertainty is computed for: ``noise`` when
        given (a known noise level of the targets' normal distance), else
        :func:`residual_noise_estimate` of the final misfit Φ over ``n_residuals`` distance
        residuals (one per moving vertex) with :attr:`n_parameters` fitted."""
        if noise is not None:
            return float(noise)
        if self.nodal:
            raise FemregError("residual noise estimate: nodal forces fit an unknown number of "
                              "parameters; give the noise level")
        return residual_noise_estimate(phi, n_residuals, self.n_parameters)

    def std_of(self, phi: float, n_residuals: int, noise: float | None = None) -> np.ndarray:
        """:meth:`std` for the noise level of :meth:`noise_level`."""
        return self.std(self.noise_level(phi, n_residuals, noise))


def residual_noise_estimate(phi: float, n_residuals: int, n_params: int) -> float:
    """σ̂ = sqrt(2Φ / (N − p)): the standard deviation of independent residuals estimated
    from a least-squares minimum Φ = ½ Σ r² over N residuals with p fitted parameters (the
    unbiased variance of linear regression; the RMS sqrt(2Φ / N) is smaller by
    sqrt((N − p) / N)). N is the number of distance residuals (one per moving vertex: only
    the normal component of a target's 3-D noise enters a distance). Not collective.

    Raises:
        FemregError: N ≤ p (no residual degrees of freedom left to estimate σ from) or a
            negative or non-finite Φ.
    """
    if not (np.isfinite(phi) and phi >= 0):
        raise FemregError(f"residual noise estimate: phi = {phi!r}, expected a finite number >= 0")
    dof = int(n_residuals) - int(n_params)
    if dof <= 0:
        raise FemregError(f"residual noise estimate: {n_residuals} residuals for {n_params} "
                          "parameters leave no degree of freedom to estimate the noise from; "
                          "give the noise level")
    return float(np.sqrt(2.0 * phi / dof))


class _NodalJacobian:
    """The Gauss–Newton Jacobian of the distance residuals at x with respect to the
    force-node displacements w, applied matrix-free (for P1 with a linear law the field
    E w of a Dirichlet-to-Neumann solve at the current E, one solve; else that map and then
    a tangent solve; the rigid columns projected out exactly): :meth:`A`
    maps a global w to this rank's residual rows, :meth:`AT` back. Residual-space vectors
    hold this rank's owned moving vertices (:meth:`dot` sums over ranks). For
    :meth:`ReducedFunctional.profiled_nodal`; owns a DtN factorization (:meth:`destroy`).
    Collective."""

    def __init__(self, rf: ReducedFunctional, x: np.ndarray) -> None:
        self.rf = rf
        self.ev = ev = rf.evaluate(x)
        self.fp = fp = rf.fp
        self.E, _ = rf.split(x)
        self._n_arr = fp.vertex_values(ev.u).size
        self._jac, self.r_cur = rf._linearization(ev)
        self._Q: list[np.ndarray] = []  # orthonormal rigid columns
        for mode in rf._R:
            q = self.to_res(mode)
            for qq in self._Q:
                q = q - self.dot(qq, q) * qq
            nq = math.sqrt(max(self.dot(q, q), 0.0))
            if nq > 0.0:
                self._Q.append(q / nq)
        self.dtn = fp.dirichlet_to_neumann() if rf.n_F else None
        # P1 with K as its own tangent: the response to w is the DtN solve's own field E w
        # (K⁺ B D w = E w less its rigid-body part on a floating scene): one solve per
        # application instead of a DtN solve and a tangent solve, likewise the transpose
        self.direct = bool(fp.disc.is_p1 and fp.tangent_is_K)

    def dot(self, a: np.ndarray, b: np.ndarray) -> float:
        """a · b of two residual-space vectors (summed over ranks)."""
        return float(self.fp.comm.allreduce(float(a @ b), op=MPI.SUM))

    def to_res(self, du: PETSc.Vec) -> np.ndarray:
        """The residuals' first-order change for a solution change du."""
        darr = self.fp.vertex_values(du).reshape(-1, 3)
        return np.concatenate([np.einsum("nij,nj->ni", self._jac[name], darr[nodes.blocks])
                               .ravel() for name, nodes in self.fp.surfaces.items()])

    def proj(self, v: np.ndarray) -> np.ndarray:
        """v with its rigid-column part removed."""
        for q in self._Q:
            v = v - self.dot(q, v) * q
        return v

    def A(self, y: np.ndarray) -> np.ndarray:
        fp, rf = self.fp, self.rf
        if self.direct:
            u = self.dtn.extension(y)
            if fp.floating:  # K⁺ B D y: the solution orthogonal to the rigid modes
                fp.project_rigid(u)
            out = self.to_res(u)
            u.destroy()
            return self.proj(out)
        b = fp.force_vector(rf.project_forces(self.dtn.apply(y)))
        du = fp.tangent_solve(b)
        b.destroy()
        out = self.to_res(du)
        du.destroy()
        return self.proj(out)

    def AT(self, rho: np.ndarray) -> np.ndarray:
        fp, rf = self.fp, self.rf
        rho = self.proj(rho)
        garr = np.zeros(self._n_arr)
        g3 = garr.reshape(-1, 3)
        k = 0
        for name, nodes in fp.surfaces.items():
            m = 3 * nodes.blocks.size
            np.add.at(g3, nodes.blocks,
                      np.einsum("nji,nj->ni", self._jac[name], rho[k:k + m].reshape(-1, 3)))
            k += m
        g3[rf._fixed_owned] = 0.0
        g = fp.adjoint_rhs(garr)
        if self.direct:
            if fp.floating:
                fp.project_rigid(g)
            out = self.dtn.extension_transpose(g)
            g.destroy()
            return out
        lam = fp.adjoint(g)
        rf.n_adjoint += 1
        g.destroy()
        out = self.dtn.apply(rf.project_forces(fp.force_gradient(lam)))
        lam.destroy()
        return np.asarray(out, dtype=float)

    def parameter_columns(self) -> list[np.ndarray]:
        """Each parameter's residual response with the force nodes held (w fixed): ln E of
        every free subdomain, then each θ; rigid part projected out. Collective."""
        fp, rf, ev = self.fp, self.rf, self.ev
        cols = []
        y = fp.K.createVecLeft()
        for name, j, scale in ([("E", int(j), float(self.E[j])) for j in rf._free]
                               + [(n, j, 1.0) for n, j in rf.theta]):
            fp.dK_u(j, ev.u, y, name=name)
            y.scale(-scale)
            du = fp.tangent_solve(y)  # F held
            col = self.to_res(du)
            if rf.n_F:  # w held: take back the response to the force nodes' own motion
                col = col - self.A(fp.restrict_to_forces(du))
            cols.append(self.proj(col))
            du.destroy()
        y.destroy()
        return cols

    def destroy(self) -> None:
        if self.dtn is not None:
            self.dtn.destroy()


class ReducedFunctional:
    """Φ(x) = ½ Σ_surfaces Σ_v |d(v + u(v; x))|², u solving K(E) u = F(f). Collective.

    Args:
        forward: The forward problem (owns K_j and the kept factorization).
        targets: Moving-surface name → target surface (exact mode) or distance map.
    """

    def __init__(self, forward: ForwardProblem,
                 targets: Mapping[str, TargetSurface | DistanceMap], *,
                 rigid_controls: str = "translations",
                 parameters: Mapping[str, object] | None = None) -> None:
        check_targets(list(forward.surfaces), targets)
        check_target_placement({name: (nodes.coords, forward.surface_triangles(name))
                                for name, nodes in forward.surfaces.items()}, targets)
        self.fp = forward
        self.targets = dict(targets)
        subs = forward.scene.subdomains
        self._free = np.array([i for i, s in enumerate(subs) if not s.reference], dtype=int)
        self.E_names = [subs[i].name for i in self._free]
        self.n_E = len(self._free)
        self.n_F = forward.n_force_controls
        if rigid_controls not in RIGID_CONTROLS:
            raise SceneError(f"rigid_controls = {rigid_controls!r}, expected one of "
                             f"{sorted(RIGID_CONTROLS)}")
        self.rigid_controls = rigid_controls if forward.floating else "none"
        self.n_c = RIGID_CONTROLS[self.rigid_controls]
        self._R = self._rigid_modes() if self.n_c else []
        if self.n_F == 0 and self.n_E == 0:
            raise SceneError("reduced functional: the scene has no controls")
        self.force_node_ids = forward.forces.node_ids
        self.theta = self._parameter_controls(parameters or {})
        self.theta_names = [f"{name}[{subs[j].name}]" for name, j in self.theta]
        self.n_theta = len(self.theta)
        self._theta0 = self._current_theta()
        self._Qf = forward.force_rigid_basis() if forward.floating else None
        fixed = forward.fixed_blocks
        self._fixed_owned = fixed[fixed < forward.V.dofmap.index_map.size_local]
        self._last: Evaluation | None = None
        self._last_grad: tuple[np.ndarray, np.ndarray] | None = None
        self._last_version = self._grad_version = -1  # fp.version of the cached values
        self.n_forward = 0
        self.n_adjoint = 0

    # --- layout ---------------------------------------------------------------------------------
    def _parameter_controls(self, parameters: Mapping[str, object]) -> list[tuple[str, int]]:
        fp = self.fp
        subs = [s.name for s in fp.scene.subdomains]
        if not isinstance(parameters, Mapping):
            raise SceneError(f"parameters = {parameters!r}: expected a mapping parameter name "
                             "→ list of subdomain names, e.g. {'nu': ['core']}")
        out: list[tuple[str, int]] = []
        for name, names in parameters.items():
            if name == "E":
                raise SceneError("parameters: E is always a control (of every subdomain but "
                                 "the reference); list other parameters of the law here")
            if name not in fp.parameter_names:
                raise SceneError(f"parameters: {name!r} is not a parameter of the law, "
                                 f"expected one of {sorted(set(fp.parameter_names) - {'E'})}")
            if isinstance(names, str) or not all(isinstance(n, str) for n in names):
                raise SceneError(f"parameters[{name!r}] = {names!r}: expected a list of "
                                 f"subdomain names out of {subs}")
            for sub in names:
                if sub not in subs:
                    raise SceneError(f"parameters[{name!r}]: unknown subdomain {sub!r}, "
                                     f"expected one of {subs}")
                if (name, subs.index(sub)) in out:
                    raise SceneError(f"parameters[{name!r}]: subdomain {sub!r} given twice")
                out.append((name, subs.index(sub)))
        return out

    def _current_theta(self) -> np.ndarray:
        values = {name: self.fp.parameter(name) for name in dict.fromkeys(n for n, _ in self.theta)}
        return np.array([values[name][j] for name, j in self.theta], dtype=float)

    def set_parameters(self, theta: np.ndarray) -> None:
        """Give the forward problem the parameter controls θ (reassembling K only for the
        parameters that changed). Collective."""
        theta = np.asarray(theta, dtype=float)
        for name in dict.fromkeys(n for n, _ in self.theta):
            vals = self.fp.parameter(name)
            new = vals.copy()
            for k, (n, j) in enumerate(self.theta):
                if n == name:
                    new[j] = theta[k]
            if not np.array_equal(new, vals):
                self.fp.set_parameter(name, new)

    @property
    def size(self) -> int:
        return self.n_E + self.n_F + self.n_c + self.n_theta

    @property
    def c_slice(self) -> slice:
        return slice(self.n_E + self.n_F, self.n_E + self.n_F + self.n_c)

    @property
    def theta_slice(self) -> slice:
        return slice(self.n_E + self.n_F + self.n_c, self.size)

    @property
    def E_slice(self) -> slice:
        return slice(0, self.n_E)

    @property
    def F_slice(self) -> slice:
        return slice(self.n_E, self.n_E + self.n_F)

    def layout(self, with_node_ids: bool = True) -> dict[str, object]:
        """The control vector layout, explicitly (slices are [start, stop))."""
        ids = self.force_node_ids.tolist() if with_node_ids else "see forces.node_ids"
        return {"E": {"slice": [0, self.n_E], "subdomains": self.E_names},
                "F": {"slice": [self.n_E, self.n_E + self.n_F], "node_ids": ids,
                      "components": "xyz per node, nodes in node-id order"},
                "c": {"slice": [self.c_slice.start, self.c_slice.stop],
                      "modes": ["tx", "ty", "tz", "L*rx", "L*ry", "L*rz"][:self.n_c]},
                "theta": {"slice": [self.theta_slice.start, self.size],
                          "parameters": self.theta_names}}

    def join(self, E_free: np.ndarray, f: np.ndarray, c: np.ndarray | None = None,
             theta: np.ndarray | None = None) -> np.ndarray:
        """Control vector from free moduli, forces, (floating) rigid coefficients and the
        parameter controls (default: their initial values)."""
        c = np.zeros(self.n_c) if c is None else np.asarray(c, float).ravel()
        theta = self._theta0 if theta is None else np.asarray(theta, float).ravel()
        return np.concatenate([np.asarray(E_free, float).ravel(), np.asarray(f, float).ravel(),
                               c, theta])

    def parameters_of(self, x: np.ndarray) -> dict[str, float]:
        """The parameter controls at x, ``{"nu[core]": value, …}``."""
        return {k: float(v) for k, v in zip(self.theta_names, np.asarray(x)[self.theta_slice])}

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(E of all subdomains in scene order, nodal forces)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.size,):
            raise SceneError(f"control vector: expected shape ({self.size},), got {x.shape}")
        E = self.fp.E.copy() if self.n_E == 0 else self._full_E(x[self.E_slice])
        return E, x[self.F_slice]

    def _full_E(self, E_free: np.ndarray) -> np.ndarray:
        E = np.array([s.E for s in self.fp.scene.subdomains], dtype=float)
        E[self._free] = E_free
        return E

    def initial_controls(self, f: np.ndarray | None = None) -> np.ndarray:
        """Controls with the scene's E and forces ``f`` (default zero)."""
        E0 = np.array([self.fp.scene.subdomains[i].E for i in self._free])
        return self.join(E0, np.zeros(self.n_F) if f is None else f)

    # --- floating scenes ------------------------------------------------------------------------
    def _rigid_modes(self) -> list[PETSc.Vec]:
        V = self.fp.V
        n = V.dofmap.index_map.size_local
        X = V.tabulate_dof_coordinates()[:n, :3]
        comm = self.fp.comm
        N = comm.allreduce(n, op=MPI.SUM)
        X = X - comm.allreduce(X.sum(axis=0), op=MPI.SUM) / N
        L = float(np.sqrt(comm.allreduce(float(np.sum(X * X)), op=MPI.SUM) / N))
        modes = []
        for k in range(self.n_c):
            m = np.zeros((n, 3))
            if k < 3:
                m[:, k] = 1.0
            else:
                axis = np.zeros(3)
                axis[k - 3] = 1.0
                m = np.cross(axis, X) / L
            modes.append(self.fp.prolong(m.ravel()))  # exact: a linear field
        return modes

    def polynomial_force_basis(self, degree: int) -> np.ndarray:
        """Orthonormal basis (3 N_force, m) of force-node displacements that are, on each
        force boundary separately, polynomials of degree <= ``degree``
        (:func:`polynomial_basis`): a bladder and a rectum get independent loads. On floating
        scenes the rigid-body motions are removed (they produce no force: the rigid controls
        c carry them). Collective (the same basis on every rank: rank 0's, broadcast)."""
        fp = self.fp

        def block(name: str, sel: np.ndarray) -> np.ndarray:
            return polynomial_basis(fp.forces.coords[sel], degree)

        return self._force_basis(block, with_triangles=False)

    def laplace_beltrami_force_basis(self, k: int, *, mass: str = "lumped") -> np.ndarray:
        """Orthonormal basis (3 N_force, m) of force-node displacements that are, on each
        force boundary separately, combinations of its first ``k`` Laplace–Beltrami
        eigenfunctions (:func:`~femreg_fenicsx.laplace_beltrami.laplace_beltrami_eigen`, from
        the boundary's own triangles: cotangent stiffness and a ``"lumped"`` or
        ``"consistent"`` mass matrix), each in x, y and z: 3k columns per boundary before the
        rigid-body motions are removed (floating scenes) and the whole is orthonormalized
        in the force-node layout, as for :meth:`polynomial_force_basis`. Unlike polynomials
        in global coordinates the eigenfunctions follow the surface: on a long, curved organ
        the first ones vary slowly along it. Vertices of a force boundary that are not force
        nodes (those on a fixed boundary) carry a zero (Dirichlet) condition. On floating
        scenes the span's directions nearest the rigid motions are dropped (the discrete
        first eigenfunctions are linear only nearly: cosines 0.999999 with the rotations on
        the outer sphere at h = 0.8), the rest projected off them. On a sphere the
        eigenfunctions are the spherical harmonics, so k = (d + 1)² spans what degree d
        does. Collective (the same basis on every rank: rank 0's, broadcast)."""
        fp = self.fp

        def block(name: str, sel: np.ndarray) -> np.ndarray:
            nodes = fp.boundary_nodes(name)
            tris = fp.surface_triangles(name)
            # the force nodes of this boundary among its vertices (fixed vertices are not)
            pos = np.searchsorted(nodes.node_ids, fp.forces.node_ids[sel])
            _, phi = laplace_beltrami_eigen(nodes.coords, tris, k, mass=mass, free=pos)
            phi = phi[pos]
            B = np.zeros((len(sel), 3, k, 3))
            for comp in range(3):
                B[:, comp, :, comp] = phi
            return B.reshape(3 * len(sel), 3 * k)

        return self._force_basis(block, with_triangles=True, near_rigid=0.5)

    def _force_basis(self, block, *, with_triangles: bool,
                     near_rigid: float | None = None) -> np.ndarray:
        """The force-node basis of per-boundary blocks ``block(name, sel)`` ((3 len(sel), m)
        on the force nodes ``sel`` of boundary ``name``), rigid motions removed on floating
        scenes (first, with ``near_rigid``, the directions of the span whose cosine with the
        rigid subspace exceeds it), orthonormalized; computed on rank 0 and broadcast.
        Collective."""
        fp = self.fp
        ids = fp.forces.node_ids
        if len(ids) == 0:
            return np.zeros((0, 0))
        # node sets (and triangles) on every rank (collective); the bases on rank 0 only
        names = [b.name for b in fp.scene.boundaries_with("force")]
        members = [fp.boundary_nodes(name).node_ids for name in names]
        if with_triangles:
            for name in names:
                fp.surface_triangles(name)
        B, err = None, None
        if fp.comm.rank == 0:
            try:
                B = self._force_basis_rank0(block, names, members, near_rigid)
            except FemregError as e:  # raised on every rank, not left to hang the others
                err = e
            except Exception as e:  # noqa: BLE001  (e.g. ARPACK's no-convergence: likewise)
                err = FemregError(f"force basis: {type(e).__name__}: {e}")
        # on rank 0 only, then broadcast: the singular values are nearly all 1, so the
        # singular vectors are any rotation of that subspace, and last-digit differences
        # (threaded BLAS) would give every rank a different basis
        B, err = fp.comm.bcast((B, err), root=0)
        if err is not None:
            raise err
        return B

    def _force_basis_rank0(self, block, names: list[str], members: list[np.ndarray],
                           near_rigid: float | None) -> np.ndarray:
        """The work of :meth:`_force_basis` on rank 0 (not collective)."""
        ids = self.fp.forces.node_ids
        blocks = []
        for name, node_ids in zip(names, members):
            sel = np.flatnonzero(np.isin(ids, node_ids))
            if len(sel) == 0:
                continue
            Bb = block(name, sel)
            full = np.zeros((3 * len(ids), Bb.shape[1]))
            full[(3 * sel[:, None] + np.arange(3)).ravel()] = Bb
            blocks.append(full)
        B = np.hstack(blocks)
        Qf = self._Qf
        if near_rigid is not None and Qf is not None and Qf.size:
            # a span that holds the rigid motions only nearly (a discrete eigenfunction is
            # not exactly linear): drop its directions within acos(near_rigid) of the rigid
            # subspace, else projecting them off leaves a residue of ~1e-3 that
            # orthonormalization would blow up into rough, meaningless columns
            U, sv, _ = np.linalg.svd(B, full_matrices=False)
            B = U[:, sv > 1e-8 * sv[0]]
            P, cos, _ = np.linalg.svd(B.T @ Qf, full_matrices=True)
            n_drop = int(np.sum(cos > near_rigid))
            B = B @ P[:, n_drop:]
        if Qf is not None and Qf.size:
            B = B - Qf @ (Qf.T @ B)
        U, sv, _ = np.linalg.svd(B, full_matrices=False)  # boundaries may share nodes
        return U[:, sv > 1e-8 * sv[0]]

    def project_forces(self, f: np.ndarray) -> np.ndarray:
        """The equilibrated part P_f f of nodal forces (identity for non-floating scenes)."""
        f = np.asarray(f, dtype=float)
        if self._Qf is None or self._Qf.size == 0:
            return f
        return f - self._Qf @ (self._Qf.T @ f)

    # --- evaluation -----------------------------------------------------------------------------
    def evaluate(self, x: np.ndarray) -> Evaluation:
        """Forward solve and misfit at x (cached for the last x). Collective."""
        x = np.asarray(x, dtype=float)
        if (self._last is not None and np.array_equal(self._last.x, x)
                and self._last_version == self.fp.version):
            return self._last
        E, f = self.split(x)
        if self.n_theta:
            self.set_parameters(x[self.theta_slice])
        if not np.array_equal(E, self.fp.E):
            self.fp.set_E(E)
        fp = self.fp
        self._last_version = fp.version
        b = fp.force_vector(self.project_forces(f))
        u = fp.state(b)
        b.destroy()
        for ck, r in zip(x[self.c_slice], self._R):
            u.axpy(float(ck), r)
        uarr = fp.vertex_values(u).reshape(-1, 3)
        garr = np.zeros(uarr.size)
        g3 = garr.reshape(-1, 3)
        phi = 0.0
        surface_phi = {}
        n_vertices = 0
        for name, nodes in fp.surfaces.items():
            P = nodes.local_coords() + uarr[nodes.blocks]
            # a distance map refuses points outside its grid on the ranks that own them
            with collective(fp.comm, f"the misfit of {name!r}"):
                d, gd = residuals(P, self.targets[name])
            phi_s = fp.comm.allreduce(0.5 * float(np.sum(d * d)), op=MPI.SUM)
            surface_phi[name] = phi_s
            phi += phi_s
            n_vertices += nodes.size
            np.add.at(g3, nodes.blocks, gd)
        g3[self._fixed_owned] = 0.0  # fixed vertices do not move
        g = fp.adjoint_rhs(garr)  # Sᵀ g: the vertex misfit's load on the solution space
        if self._last is not None:
            self._last.u.destroy()
            self._last.g.destroy()
        self._last = Evaluation(x=x.copy(), phi=float(phi), u=u, g=g,
                                surface_phi=surface_phi, n_vertices=n_vertices)
        self.n_forward += 1
        return self._last

    def __call__(self, x: np.ndarray) -> float:
        """Φ(x). Collective."""
        return self.evaluate(x).phi

    def gradient(self, x: np.ndarray) -> np.ndarray:
        """∇Φ(x) from one adjoint solve on the kept factorization. Collective."""
        x = np.asarray(x, dtype=float)
        if (self._last_grad is not None and np.array_equal(self._last_grad[0], x)
                and self._grad_version == self.fp.version):
            return self._last_grad[1].copy()
        ev = self.evaluate(x)
        self._grad_version = self.fp.version
        fp = self.fp
        grad = np.zeros(self.size)
        for k, r in enumerate(self._R):
            grad[self.c_slice.start + k] = r.dot(ev.g)
        lam = fp.adjoint(ev.g)
        self.n_adjoint += 1
        if self.n_E:
            grad[self.E_slice] = -fp.sensitivities("E", ev.u, lam)[self._free]
        if self.n_F:
            grad[self.F_slice] = self.project_forces(fp.force_gradient(lam))
        if self.n_theta:
            sens = {name: fp.sensitivities(name, ev.u, lam) for name in dict.fromkeys(n for n, _ in self.theta)}
            grad[self.theta_slice] = [-sens[name][j] for name, j in self.theta]
        lam.destroy()
        self._last_grad = (x.copy(), grad)
        return grad.copy()

    def parameter_gradient(self, x: np.ndarray, name: str) -> np.ndarray:
        """∂Φ/∂θ_j at x for a parameter θ = ``name`` of the law (``"nu"`` or a user one; the
        controls x hold E and the forces), every subdomain j in scene order: −λᵀ (∂K/∂θ_j) u
        with the same adjoint λ as :meth:`gradient`. Change θ with
        ``forward.set_parameter``. Collective."""
        ev = self.evaluate(x)
        lam = self.fp.adjoint(ev.g)
        self.n_adjoint += 1
        out = -self.fp.sensitivities(name, ev.u, lam)
        lam.destroy()
        return out

    def lnE_gauss_newton_steps(self, x: np.ndarray, *, with_curvature: bool = False
                               ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Gauss–Newton estimate of the step in ln E_j (F held fixed), per free subdomain.

        |E_j ∂Φ/∂E_j| / Σ_v |(∂d/∂p) ∂u_v/∂ln E_j|², with ∂u/∂ln E_j = −E_j K⁺ K_j u (one
        re-solve per free subdomain). A scale-aware measure of how far E still is from
        stationarity: 1e-4 means E would change by about 0.01 %. ``with_curvature`` also
        returns the Gauss–Newton curvatures Σ_v |(∂d/∂p) ∂u_v/∂ln E_j|². Collective.
        """
        E, _ = self.split(x)
        grad = self.gradient(x)
        curv = self._gn_curvatures(x, [("E", int(j), float(E[j])) for j in self._free])
        g = E[self._free] * grad[self.E_slice]
        steps = np.where(curv > 0, np.abs(g) / np.where(curv > 0, curv, 1.0), np.inf)
        return (steps, curv) if with_curvature else steps

    def parameter_gauss_newton_steps(self, x: np.ndarray, scales: np.ndarray) -> np.ndarray:
        """Gauss–Newton estimate of the step of each parameter control θ_k (F held fixed) in
        units of ``scales[k]``: |s_k ∂Φ/∂θ_k| / (s_k² Σ_v |(∂d/∂p) ∂u_v/∂θ_k|²) with
        ∂u/∂θ_k = −K⁺ (∂K/∂θ_k) u. Collective."""
        scales = np.asarray(scales, dtype=float)
        grad = self.gradient(x)[self.theta_slice]
        curv = self._gn_curvatures(x, [(name, j, float(s)) for (name, j), s
                                       in zip(self.theta, scales)])
        g = scales * grad
        return np.where(curv > 0, np.abs(g) / np.where(curv > 0, curv, 1.0), np.inf)

    def _linearization(self, ev: Evaluation, with_residuals: bool = True
                       ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """(Gauss–Newton Jacobian ∂d/∂p per moving surface (n, 3, 3), and with
        ``with_residuals`` the residual vectors d of this rank's moving vertices,
        concatenated) at the evaluation ``ev``. Not collective."""
        uarr = self.fp.vertex_values(ev.u).reshape(-1, 3)
        jac, r = {}, []
        for name, nodes in self.fp.surfaces.items():
            P = nodes.local_coords() + uarr[nodes.blocks]
            jac[name] = residual_jacobian(P, self.targets[name])
            if with_residuals:
                r.append(residuals(P, self.targets[name])[0].ravel())
        if not with_residuals:
            return jac, None
        return jac, np.concatenate(r) if r else np.zeros(0)

    def _gn_curvatures(self, x: np.ndarray, directions: list[tuple[str, int, float]]
                       ) -> np.ndarray:
        """Σ_v |(∂d/∂p) ∂u_v/∂(s θ_j)|² for each (parameter θ, subdomain j, scale s), one
        re-solve each on the kept factorization. Collective."""
        ev = self.evaluate(x)
        fp = self.fp
        y = fp.K.createVecLeft()
        dus = []
        for name, j, scale in directions:
            fp.dK_u(j, ev.u, y, name=name)
            y.scale(-scale)
            dus.append(fp.tangent_solve(y))
        y.destroy()
        curv = self.curvatures_along(x, dus)
        for du in dus:
            du.destroy()
        return curv

    def curvatures_along(self, x: np.ndarray, dus: list[PETSc.Vec]) -> np.ndarray:
        """Σ_v |(∂d/∂p) δu_v|² over the moving vertices for each displacement change δu in
        ``dus``: the Gauss–Newton curvature of Φ at x along it. Collective."""
        ev = self.evaluate(x)
        fp = self.fp
        jac, _ = self._linearization(ev, with_residuals=False)
        curv = np.zeros(len(dus))
        for k, du in enumerate(dus):
            darr = fp.vertex_values(du).reshape(-1, 3)
            h_local = 0.0
            for sname, nodes in fp.surfaces.items():
                r = np.einsum("nij,nj->ni", jac[sname], darr[nodes.blocks])
                h_local += float(np.sum(r * r))
            curv[k] = fp.comm.allreduce(h_local, op=MPI.SUM)
        return curv

    def profiled_lnE(self, x: np.ndarray, force_directions: np.ndarray) -> ProfiledLnE:
        """Gauss–Newton step and curvature of ln E with the forces profiled out.

        The joint Gauss–Newton model of Φ in the variables [ln E_j (free subdomains), a
        coefficient along each column of ``force_directions`` (nodal force vectors, shape
        (n_F, m)), the rigid coefficients c] is built from its Jacobian J (residuals per
        moving vertex, one re-solve per variable) and minimized: the E part of that step,
        δ = −(H⁻¹ ∇)_E with H = JᵀJ, is where ln E goes once the forces in the span have
        followed (the Schur complement of the force block), unlike
        :meth:`lnE_gauss_newton_steps`, which holds F fixed and so calls a valley where E
        and F trade off converged. (H⁻¹)_EE is the profiled inverse curvature: times the
        residual variance it is the linearized variance of ln E. Costs n_E + m + (solves)
        re-solves on the kept factorization; meant for a small m (a force basis).
        Collective.
        """
        ev = self.evaluate(x)
        grad = self.gradient(x)
        fp = self.fp
        E, _ = self.split(x)
        D = np.asarray(force_directions, dtype=float).reshape(self.n_F, -1)
        jac, r = self._linearization(ev)
        cols: list[np.ndarray] = []  # this rank's rows of J, one column per variable

        def add_column(du: PETSc.Vec) -> None:
            darr = fp.vertex_values(du).reshape(-1, 3)
            cols.append(np.concatenate(
                [np.einsum("nij,nj->ni", jac[name], darr[nodes.blocks]).ravel()
                 for name, nodes in fp.surfaces.items()]))

        y = fp.K.createVecLeft()
        for j in self._free:
            fp.dK_u(j, ev.u, y)
            y.scale(-E[j])
            du = fp.tangent_solve(y)
            add_column(du)
            du.destroy()
        y.destroy()
        for k in range(D.shape[1]):
            b = fp.force_vector(self.project_forces(D[:, k]))
            du = fp.tangent_solve(b)
            b.destroy()
            add_column(du)
            du.destroy()
        for mode in self._R:
            add_column(mode)
        y = fp.K.createVecLeft()
        for name, j in self.theta:  # parameter controls, in their own units
            fp.dK_u(j, ev.u, y, name=name)
            y.scale(-1.0)
            du = fp.tangent_solve(y)
            add_column(du)
            du.destroy()
        y.destroy()
        J = np.stack(cols, axis=1) if cols else np.zeros((0, 0))
        H = fp.comm.allreduce(J.T @ J, op=MPI.SUM)
        jtr = fp.comm.allreduce(J.T @ r, op=MPI.SUM)
        # the exact (adjoint) gradient in the same variables; Jᵀr equals it where every
        # closest point lies inside a target triangle (a check of J)
        g = np.concatenate([grad[self.E_slice] * x[self.E_slice], D.T @ grad[self.F_slice],
                            grad[self.c_slice], grad[self.theta_slice]])
        Hinv = np.linalg.pinv(H, rcond=1e-12, hermitian=True)
        step = -Hinv @ g
        n = self.n_E
        nt = self.n_theta
        idx = np.r_[np.arange(n), np.arange(len(g) - nt, len(g))]
        C = Hinv[np.ix_(idx, idx)]
        d = np.sqrt(np.maximum(np.diag(C), 1e-300))
        return ProfiledLnE(step=step[:n], inverse_curvature=np.diag(Hinv)[:n].copy(),
                           hessian=H, gradient=g, jtr=jtr,
                           theta_inverse_curvature=np.diag(Hinv)[len(g) - nt:].copy(),
                           correlation=C / np.outer(d, d))

    def profiled_nodal(self, x: np.ndarray, sigma: float, *, prior: float | None = None,
                       rtol: float = 1e-3, maxiter: int = 100) -> ProfiledLnE:
        """Gauss–Newton model of ln E (and θ) with *nodal* forces profiled out.

        With one force unknown per force dof the first-order model alone does not determine
        E: where force nodes can slide along their targets (tangential motion costs nothing
        to first order), a pattern of force-node displacements — often huge and oscillating
        — cancels the residual change of any E change, and the profiled curvature is ~0 on
        a sphere and a box alike. What separates them is how large that pattern has to be.
        So the forces are profiled out under a prior: the force-node displacements w are
        known to within ``prior`` (τ, default: their own RMS at x, floored at σ) per
        component. With residuals of standard deviation ``sigma`` (σ) this is ridge
        regression, and

            S = J_pᵀ (I − A (AᵀA + λ I)⁻¹ Aᵀ) J_p,   λ = (σ / τ)²,

        the profiled curvature of the parameters p = [ln E (free), θ] (the inverse posterior
        covariance times σ²). A: the residuals' response to w (a Dirichlet-to-Neumann map at
        the current E, then a tangent solve), rigid columns profiled out exactly, J_p: each
        parameter's response with w held. An E that only a force pattern much larger than
        τ could compensate keeps its curvature (std ≈ σ/√S); one that a pattern of size τ
        compensates gets std ≈ τ / |y| whatever the noise (y the pattern per unit ln E).
        Solved per parameter by damped CGLS (two DtN solves per iteration for P1 with a
        linear law, see :class:`_NodalJacobian`; else a tangent, an adjoint and two DtN),
        stopped when ten iterations lower the objective by < ``rtol`` of it;
        ``converged`` False means S is an upper bound. ``step``: the profiled Gauss–Newton
        step −S⁻¹ (I − P)J_pᵀ r. Costs one factorization (the DtN map). Collective.
        """
        self.evaluate(x)
        self.fp.factorize_current()  # many solves at this E ahead
        op = _NodalJacobian(self, x)
        ev, fp, dot, A, AT, r_cur = op.ev, op.fp, op.dot, op.A, op.AT, op.r_cur
        try:
            w = fp.restrict_to_forces(ev.u) if self.n_F else np.zeros(0)
            tau = float(prior) if prior is not None else max(
                float(np.sqrt(np.mean(w**2))) if w.size else 0.0, float(sigma))
            if not tau > 0:
                raise FemregError(f"profiled_nodal: prior = {tau!r}, expected > 0")
            lam_ = (float(sigma) / tau) ** 2
            cols = op.parameter_columns()
            n_p = len(cols)
            R: list[np.ndarray] = []
            Y: list[np.ndarray] = []
            its, ok = 0, True
            for col in cols:
                res_k = col.copy()
                yk = np.zeros(self.n_F)
                if self.n_F:
                    s_ = AT(res_k)
                    p = s_.copy()
                    gamma = float(s_ @ s_)  # global vectors: the same on every rank
                    obj = dot(res_k, res_k)
                    drops: list[float] = []
                    done = gamma <= 1e-30 * max(obj, 1e-300)
                    for _ in range(maxiter):
                        if done:
                            break
                        q = A(p)
                        delta = dot(q, q) + lam_ * float(p @ p)
                        its += 1
                        if delta <= 0.0:
                            break
                        alpha = gamma / delta
                        yk = yk + alpha * p
                        res_k = res_k - alpha * q
                        s_ = AT(res_k) - lam_ * yk
                        gnew = float(s_ @ s_)
                        drops.append(alpha * gamma)  # the objective falls by this much
                        obj = max(obj - alpha * gamma, 0.0)
                        p = s_ + (gnew / gamma) * p
                        gamma = gnew
                        if len(drops) >= 10 and sum(drops[-10:]) <= rtol * obj:
                            done = True
                    ok = ok and done
                R.append(res_k)
                Y.append(yk)
            S = (np.array([[dot(a, b) + lam_ * float(ya @ yb) for b, yb in zip(R, Y)]
                           for a, ya in zip(R, Y)]) if n_p else np.zeros((0, 0)))
            gp = np.array([dot(a, r_cur) for a in R])
        finally:
            op.destroy()
        Sinv = np.linalg.pinv(S, rcond=1e-14, hermitian=True) if n_p else S
        step = -Sinv @ gp
        d = np.sqrt(np.maximum(np.diag(Sinv), 1e-300))
        n = self.n_E
        return ProfiledLnE(step=step[:n], inverse_curvature=np.diag(Sinv)[:n].copy(),
                           hessian=S, gradient=gp, jtr=gp,
                           theta_inverse_curvature=np.diag(Sinv)[n:].copy(),
                           correlation=Sinv / np.outer(d, d) if n_p else S,
                           iterations=its, converged=ok, nodal=True, sigma=float(sigma))

    def value_and_gradient(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """(Φ, ∇Φ) with one forward and one adjoint solve. Collective."""
        return self(x), self.gradient(x)

    def rms(self, x: np.ndarray) -> float:
        """RMS surface distance at x. Collective."""
        return self.evaluate(x).rms

    def surface_errors(self, x: np.ndarray | None = None) -> dict[str, dict[str, float]]:
        """Per moving surface: vertex count, RMS and max distance of its vertices to its
        target, at controls x, or before registration (the undeformed surfaces) when x is
        None. Same units as the mesh. Collective; every rank gets the same answer."""
        fp = self.fp
        uarr = None if x is None else fp.vertex_values(self.evaluate(x).u).reshape(-1, 3)
        out = {}
        for name, nodes in fp.surfaces.items():
            P = nodes.local_coords()
            if uarr is not None:
                P = P + uarr[nodes.blocks]
            with collective(fp.comm, f"the misfit of {name!r}"):
                d, _ = residuals(P, self.targets[name])
            dist = np.linalg.norm(np.asarray(d).reshape(-1, 3), axis=1)
            n = fp.comm.allreduce(len(dist), op=MPI.SUM)
            s2 = fp.comm.allreduce(float(np.sum(dist ** 2)), op=MPI.SUM)
            mx = fp.comm.allreduce(float(dist.max(initial=0.0)), op=MPI.MAX)
            out[name] = {"vertices": int(n), "rms": math.sqrt(s2 / max(n, 1)), "max": mx}
        return out

    def displacement(self, x: np.ndarray) -> PETSc.Vec:
        """The displacement at x (a copy). Collective."""
        return self.evaluate(x).u.copy()
