"""The forward problem K(E) u = F and its kept factorization.

:class:`ForwardProblem` is the forward interface the reduced functional and the optimizer
talk to: :meth:`~ForwardProblem.force_vector` (the load of nodal forces),
:meth:`~ForwardProblem.solve` (forward and adjoint: K is symmetric),
:meth:`~ForwardProblem.sensitivities` (λᵀ ∂K/∂θ_j u for any parameter θ),
:meth:`~ForwardProblem.force_gradient`, :meth:`~ForwardProblem.vertex_values` and
:meth:`~ForwardProblem.adjoint_rhs` (the vertex maps of :mod:`femreg_fenicsx.discretization`).
Behind it three pieces can be swapped: the discretization (P1, P2, mixed P2–P1), the law (a
UFL function, :mod:`femreg_fenicsx.forms`) and the linear solver (:data:`SOLVERS`), which
every solve uses — forward, adjoint, Dirichlet-to-Neumann and prescribed-displacement ones.

When the form is linear in E (detected: its second derivative in E vanishes), one matrix K_j
per subdomain is assembled once on one shared sparsity pattern and
``K(E) = K_0 + Σ_j E_j K_j`` is formed by copy/scale/axpy (K_0 = a at E = 0, kept only
when it is not zero: a law affine in E);
otherwise K is assembled at each new E. The factorization is kept: a new right-hand side
costs a triangular solve, a new E a numeric refactorization (same pattern). Every solve
checks its normwise backward error |K x − b| / (|K| |x| + |b|): one above ``residual_tol``
is a :class:`SolverError` naming the scene.

Constraints exist only on ``fixed`` boundaries (rows/columns eliminated, unit diagonal);
force unknowns only on the vertices of ``force`` boundaries (minus fixed vertices).

Floating scenes (no ``fixed`` boundary) are singular with the six rigid-body modes R as null
space. Treatment: loads must be equilibrated (Rᵀ F = 0; checked, or projected on request),
MUMPS null-pivot detection (ICNTL(24) = 1, CNTL(3)) gives a particular solution, and its
rigid part is removed: u = P K⁺ P F with P the orthogonal projector off span(R), which is
the Moore–Penrose pseudo-inverse, symmetric, so adjoint solves stay consistent.
"""

from __future__ import annotations

from mpi4py import MPI
from petsc4py import PETSc

import contextlib
import dataclasses
import functools
import logging
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TypeVar

import dolfinx
import dolfinx.fem.petsc
import numpy as np
import ufl

from femreg_fenicsx import compat
from femreg_fenicsx.discretization import (
    Discretization,
    inactive_pressure_dofs,
    load_map,
    owned_global,
)
from femreg_fenicsx.discretization import discretization as discretization_of
from femreg_fenicsx.exceptions import LoadError, LockingWarning, SceneError, SolverError
from femreg_fenicsx.forms import (
    ConstitutiveLaw,
    elasticity_forms,
    isotropic_stress,
    pressure_form,
    set_piecewise,
)
from femreg_fenicsx.mesh import MeshData, check_tags
from femreg_fenicsx.nodes import (
    NodeSet,
    block_node_ids,
    boundary_blocks,
    node_set,
    surface_triangles,
)
from femreg_fenicsx.scene import LOCKING_NU, Scene, is_integer, is_real

__all__ = ["DirichletToNeumann", "ForwardProblem", "SOLVERS", "rigid_body_modes"]

log = logging.getLogger(__name__)
T = TypeVar("T")

SOLVERS: dict[str, dict[str, object]] = {
    "mumps": {  # LU
        "ksp_type": "preonly",
        "pc_type": "lu",
        "pc_factor_mat_solver_type": "mumps",
        "mat_mumps_icntl_14": 100,
        "ksp_error_if_not_converged": True,
    },
    "mumps-cholesky": {  # LDLᵀ (MUMPS SYM=2): any symmetric K, the saddle point included
        "ksp_type": "preonly",
        "pc_type": "cholesky",
        "pc_factor_mat_solver_type": "mumps",
        "mat_mumps_icntl_14": 100,
        "ksp_error_if_not_converged": True,
    },
    "cg-gamg": {
        "ksp_type": "cg",
        "pc_type": "gamg",
        "ksp_rtol": 1e-12,
        "ksp_atol": 1e-30,
        "ksp_max_it": 2000,
        "ksp_error_if_not_converged": True,
    },
    "cg-hypre": {
        "ksp_type": "cg",
        "pc_type": "hypre",
        "pc_hypre_type": "boomeramg",
        "ksp_rtol": 1e-12,
        "ksp_atol": 1e-30,
        "ksp_max_it": 2000,
        "ksp_error_if_not_converged": True,
    },
}
DIRECT = ("mumps", "mumps-cholesky")
_SOLVER_NAMES = {"mumps": "MUMPS LU", "mumps-cholesky": "MUMPS LDLᵀ", "cg-gamg": "CG + GAMG",
                 "cg-hypre": "CG + BoomerAMG (hypre)"}
# MUMPS null-pivot detection for floating bodies (the default threshold misses modes).
_NULL_PIVOT_OPTIONS = {"mat_mumps_icntl_24": 1, "mat_mumps_cntl_3": 1e-8}
FLOATING = ("support", "null-pivots")


def _support_dofs(V: dolfinx.fem.FunctionSpace) -> tuple[np.ndarray, np.ndarray]:
    """A statically determinate 3-2-1 support: six dofs at three far-apart vertices that
    remove all rigid-body motion. Returns (owned local dof indices, their global indices) of
    this rank's share. Collective; the same choice for any partition."""
    comm = V.mesh.comm
    im = V.dofmap.index_map
    n = im.size_local
    X = V.tabulate_dof_coordinates()[:n, :3]
    ids = block_node_ids(V)[:n]
    c = comm.allreduce(X.sum(axis=0), op=MPI.SUM) / max(im.size_global, 1)

    def farthest(score: np.ndarray) -> np.ndarray:
        # ties broken by node id so the choice does not depend on the partition
        k = int(np.lexsort((ids, -score))[0]) if n else -1
        cand = (float(score[k]), -int(ids[k]), X[k].tolist()) if n else (-np.inf, 0, [0.0] * 3)
        best = max(comm.allgather(cand))
        return np.array(best[2])

    A = farthest(np.linalg.norm(X - c, axis=1))
    B = farthest(np.linalg.norm(X - A, axis=1))
    ab = (B - A) / np.linalg.norm(B - A)
    C = farthest(np.linalg.norm(np.cross(X - A, ab), axis=1))
    normal = np.cross(B - A, C - A)
    pins = [(A, [0, 1, 2]), (B, list(np.argsort(np.abs(B - A))[:2])),
            (C, [int(np.argmax(np.abs(normal)))])]
    # the six constraints must remove the six rigid modes
    R = []
    for P, comps in pins:
        r = P - c
        modes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-r[1], r[0], 0],
                          [0, -r[2], r[1]], [r[2], 0, -r[0]]], dtype=float)  # (6 modes, 3)
        R.extend(modes[:, k] for k in comps)
    sv = np.linalg.svd(np.array(R), compute_uv=False)
    if sv[-1] < 1e-8 * sv[0]:
        raise SolverError("could not find a 3-2-1 support for the floating scene")
    local, glob = [], []
    first = im.local_range[0]
    for P, comps in pins:
        hit = np.flatnonzero(np.all(np.isclose(X, P, rtol=0, atol=1e-12 * (1 + np.abs(P).max())),
                                    axis=1))
        if len(hit):
            b = int(hit[0])
            local += [3 * b + k for k in comps]
            glob += [3 * (first + b) + k for k in comps]
    if comm.allreduce(len(local), op=MPI.SUM) != 6:
        raise SolverError("3-2-1 support: the chosen vertices are not owned exactly once")
    return np.array(local, dtype=np.int32), np.array(glob, dtype=np.int32)


def rigid_body_modes(V: dolfinx.fem.FunctionSpace,
                     disc: Discretization | None = None) -> list[PETSc.Vec]:
    """Orthonormal basis (Euclidean, owned dofs) of the six rigid-body modes, in the layout
    of V (P1) or, given ``disc``, of its solution space (interpolated at its nodes; zero
    pressure).
    Collective."""
    im = V.dofmap.index_map
    n = im.size_local
    x = V.tabulate_dof_coordinates()[:n, :3]
    c = V.mesh.comm.allreduce(x.sum(axis=0), op=MPI.SUM) / max(im.size_global, 1)
    x = x - c
    modes = np.zeros((6, n, 3))
    for i in range(3):
        modes[i, :, i] = 1.0
    modes[3, :, 0], modes[3, :, 1] = -x[:, 1], x[:, 0]
    modes[4, :, 1], modes[4, :, 2] = -x[:, 2], x[:, 1]
    modes[5, :, 2], modes[5, :, 0] = -x[:, 0], x[:, 2]

    def mode_fn(k: int) -> Callable[[np.ndarray], np.ndarray]:
        def fn(y: np.ndarray) -> np.ndarray:
            z = y[:3] - c[:, None]
            out = np.zeros_like(z)
            if k < 3:
                out[k] = 1.0
            else:  # the rotations of ``modes`` below
                i, j = [(0, 1), (1, 2), (2, 0)][k - 3]
                out[i], out[j] = -z[j], z[i]
            return out
        return fn

    vecs: list[PETSc.Vec] = []
    for k, m in enumerate(modes):
        if disc is None or disc.is_p1:
            v = PETSc.Vec().createMPI((3 * n, PETSc.DECIDE), bsize=3, comm=V.mesh.comm)
            v.setArray(m.ravel())
        else:  # interpolated at W's nodes: exact on curved cells too
            v = disc.interpolate(mode_fn(k))
        for w in vecs:  # modified Gram-Schmidt, twice for safety
            v.axpy(-v.dot(w), w)
        for w in vecs:
            v.axpy(-v.dot(w), w)
        v.scale(1.0 / v.norm())
        vecs.append(v)
    return vecs


#: the kinds of solve :class:`Stats` counts, by the entry point that asked for it:
#: ``forward`` (:meth:`ForwardProblem.state`), ``adjoint`` (:meth:`~ForwardProblem.adjoint`),
#: ``tangent`` (:meth:`~ForwardProblem.tangent_solve`: Gauss–Newton and profile re-solves),
#: ``forces`` (:meth:`~ForwardProblem.solve_forces`), ``dtn`` (:meth:`DirichletToNeumann.apply`
#: and :meth:`~DirichletToNeumann.solve`, on its own constrained matrix), ``dtn_inverse`` (:meth:`DirichletToNeumann.displacement_of`,
#: a solve with K), ``prescribed`` (:meth:`~ForwardProblem.solve_prescribed`, on its own
#: matrix) and ``other`` (:meth:`~ForwardProblem.solve` called directly)
SOLVE_KINDS = ("forward", "adjoint", "tangent", "forces", "dtn", "dtn_inverse", "prescribed",
               "other")


@dataclasses.dataclass
class Stats:
    """Counts and wall-clock seconds of the expensive operations (this rank).

    Two views of the solves. By path: ``solves`` (direct solves with the kept factorization
    of K, refinement steps not included), ``krylov_solves`` / ``krylov_fallbacks`` (CG
    preconditioned by it, ``reuse="krylov"``; a fallback is followed by a refactorization
    and a direct solve) and ``refinements`` (extra triangular solves of iterative refinement).
    By kind (:data:`SOLVE_KINDS`): ``solves_<kind>`` counts the systems solved (one right-hand
    side each, whichever path served it) for each entry point, the outermost one when they
    nest (:meth:`DirichletToNeumann.displacement_of` calls ``solve_forces``: one
    ``dtn_inverse`` solve); ``solves_total`` (in :meth:`as_dict`) is their sum. For the
    linear problem ``solves + krylov_solves = solves_total − solves_dtn − solves_prescribed``
    (those two are on matrices of their own), and the triangular solves are ``solves +
    refinements + solves_dtn + solves_prescribed``. A nonlinear problem counts a state as one
    ``forward`` solve whatever its Newton iterations.

    ``factorizations`` counts every numeric factorization: of K, of the prescribed-
    displacement systems (``factorizations_prescribed``, one per solve), of the Dirichlet-to-
    Neumann matrix (``factorizations_dtn``, one per map) and, for a nonlinear problem, of the
    tangents; ``factorize_s`` their seconds (the prescribed ones with their solve).
    """

    assemble_s: float = 0.0
    factorizations: int = 0
    factorize_s: float = 0.0
    solves: int = 0
    solve_s: float = 0.0
    krylov_solves: int = 0
    krylov_iterations: int = 0
    krylov_fallbacks: int = 0
    krylov_s: float = 0.0
    #: iterative-refinement steps of direct solves (nearly singular K)
    refinements: int = 0
    solves_forward: int = 0
    solves_adjoint: int = 0
    solves_tangent: int = 0
    solves_forces: int = 0
    solves_dtn: int = 0
    solves_dtn_inverse: int = 0
    solves_prescribed: int = 0
    solves_other: int = 0
    #: seconds of the Dirichlet-to-Neumann solves (:meth:`DirichletToNeumann.apply`)
    dtn_solve_s: float = 0.0
    factorizations_dtn: int = 0
    factorizations_prescribed: int = 0

    @property
    def solves_total(self) -> int:
        """Every system solved, all kinds."""
        return sum(getattr(self, f"solves_{kind}") for kind in SOLVE_KINDS)

    def count_solve(self, kind: str) -> None:
        """One more solve of ``kind`` (one of :data:`SOLVE_KINDS`)."""
        if kind not in SOLVE_KINDS:
            raise ValueError(f"solve kind {kind!r}, expected one of {SOLVE_KINDS}")
        name = f"solves_{kind}"
        setattr(self, name, getattr(self, name) + 1)

    def as_dict(self) -> dict[str, float]:
        return {**dataclasses.asdict(self), "solves_total": self.solves_total}


#: the solving entry points of :class:`ForwardProblem` and the kind each counts as; a
#: subclass's overrides are counted the same way (see ``ForwardProblem.__init_subclass__``)
_COUNTED_METHODS = {"solve": "other", "state": "forward", "adjoint": "adjoint",
                    "tangent_solve": "tangent", "solve_forces": "forces",
                    "solve_prescribed": "prescribed"}


def _counted(kind: str) -> Callable[[Callable[..., T]], Callable[..., T]]:
    """Count each call of a solving method as one ``kind`` solve in ``self.stats``, unless
    it runs inside another counted call (then that one counts it)."""
    def wrap(fn: Callable[..., T]) -> Callable[..., T]:
        @functools.wraps(fn)
        def counted(self: ForwardProblem, *args: object, **kwargs: object) -> T:
            with self.solve_scope(kind):
                return fn(self, *args, **kwargs)
        counted._solve_kind = kind  # type: ignore[attr-defined]
        return counted
    return wrap


def _check_krylov(rtol: object, max_it: object, refactor_its: object,
                  budget: object) -> None:
    """Refuse kept-factorization CG settings that are not what their docs promise."""
    def count(name: str, v: object, *, none: bool = False, least: int = 0) -> None:
        if none and v is None:
            return
        if not is_integer(v) or v < least:
            raise SceneError(f"{name} = {v!r}, expected an integer >= {least}"
                             + (" or None (no limit)" if none else ""))
    if not (is_real(rtol) and 0 < rtol < 1):
        raise SceneError(f"krylov_rtol = {rtol!r}, expected a number in (0, 1)")
    count("krylov_max_it", max_it, least=1)
    count("krylov_refactor_its", refactor_its)
    count("krylov_refactor_budget", budget, none=True)


class ForwardProblem:
    """Linear elasticity K(E) u = F on a scene's mesh, with a kept factorization.

    All methods are collective on the mesh communicator unless stated otherwise. Vectors
    called ``x``, ``u``, ``b`` live in the solution space W; arrays of *vertex values* and
    global force vectors live on the vertices (see :mod:`femreg_fenicsx.discretization`).

    Args:
        scene: The scene (subdomains, boundaries).
        meshdata: Its mesh with tags (see :func:`femreg_fenicsx.mesh.for_scene`).
        discretization: ``"P1"``, ``"P2"`` or ``"P2-P1"`` (mixed u–p); default the scene's.
        law: Constitutive law ``law(eps, params) -> sigma`` (UFL, linear in u); see
            :func:`femreg_fenicsx.forms.isotropic_stress`. Linearity in E is detected.
        parameters: User parameters of ``law``: name → {subdomain name: value}.
        solver: Key of :data:`SOLVERS` (``"mumps"`` LU default, ``"mumps-cholesky"``,
            ``"cg-gamg"``, ``"cg-hypre"``); used by every solve of this problem.
        petsc_options: Extra PETSc options (override the solver's).
        options_prefix: PETSc options prefix of this problem's KSP.
        floating: Treatment of floating scenes with a direct solver: ``"support"`` (default:
            factorize K with a statically determinate 3-2-1 support, exact for equilibrated
            loads, deterministic in parallel) or ``"null-pivots"`` (MUMPS null-pivot
            detection).
        reuse: After a change of E: ``"refactor"`` (numeric refactorization, default) or
            ``"krylov"``: CG (GMRES for mixed u–p) on K(E_new) preconditioned by the kept
            factorization of K(E_old), falling back to refactorization when it needs more than
            ``krylov_max_it`` iterations. Both are exact to solver tolerance.
        krylov_rtol, krylov_max_it: Tolerance and iteration cap of the ``"krylov"`` route.
        krylov_refactor_its: When a kept-factorization CG solve needed more iterations than
            this, the next solve at a new E refactorizes first.
        krylov_refactor_budget: Likewise once the CG solves on one factorization have taken
            more iterations than this in all (None: no limit). Each iteration costs about a
            triangular solve, a factorization 30–70 of them (4k–134k dofs, measured), and
            CG on a factorization made near the current E needs fewer iterations: renting
            up to the price of buying keeps the cost within twice the best choice made in
            hindsight. Measured on a Table 1 case at 40k dofs (``bench_profile.py``): CG
            iterations 757 → 314, refactorizations 0 → 4, the estimate 112 → 98 s.
        residual_tol: Largest accepted normwise backward error |K x − b|∞ / (|K|∞ |x|∞ +
            |b|∞) of a solve (default 1e-10 for direct solvers, which may take up to
            ``REFINEMENT_STEPS`` steps of iterative refinement to meet it, and 100 ×
            ``ksp_rtol`` for iterative ones).

    Attributes:
        disc: The discretization; ``V`` its P1 vertex space, ``W`` its solution space.
        K_j: Per-subdomain stiffness matrices (linear-in-E fast path), scene order.
        K: Current K(E).
        forces: Force nodes (vertices of ``force`` boundaries, fixed ones excluded).
        surfaces: Node sets of the moving boundaries, by name.
        floating: True when the scene has no fixed boundary.
        treatment: How the (possibly singular) system is solved, in words.
    """

    #: the kind of the counted solve under way (see :meth:`solve_scope`), None outside one
    _solve_kind: str | None = None

    def __init_subclass__(cls, **kwargs: object) -> None:
        """A subclass's own solving methods (a nonlinear law's ``state``, ``adjoint``…) are
        counted in ``stats`` as the ones they override."""
        super().__init_subclass__(**kwargs)
        for name, kind in _COUNTED_METHODS.items():
            fn = cls.__dict__.get(name)
            if callable(fn) and getattr(fn, "_solve_kind", None) is None:
                setattr(cls, name, _counted(kind)(fn))

    @contextlib.contextmanager
    def solve_scope(self, kind: str) -> Iterator[None]:
        """Count what runs inside as one ``kind`` solve (:data:`SOLVE_KINDS`) in ``stats``,
        unless a counted solve is already under way (then that one counts it)."""
        if self._solve_kind is not None:
            yield
            return
        self.stats.count_solve(kind)
        self._solve_kind = kind
        try:
            yield
        finally:
            self._solve_kind = None

    def __init__(self, scene: Scene, meshdata: MeshData, *, discretization: str | None = None,
                 law: ConstitutiveLaw = isotropic_stress,
                 parameters: Mapping[str, Mapping[str, float]] | None = None,
                 solver: str = "mumps", petsc_options: Mapping[str, object] | None = None,
                 options_prefix: str = "femreg_forward_", reuse: str = "refactor",
                 krylov_rtol: float = 1e-12, krylov_max_it: int = 30,
                 krylov_refactor_its: int = 12, krylov_refactor_budget: int | None = 60,
                 floating: str = "support",
                 residual_tol: float | None = None) -> None:
        kind = scene.discretization if discretization is None else discretization
        if floating not in FLOATING:
            raise SceneError(f"floating = {floating!r}, expected one of {FLOATING}")
        if solver not in SOLVERS:
            raise SceneError(f"solver = {solver!r}, expected one of {sorted(SOLVERS)}")
        if solver == "cg-hypre" and not PETSc.Sys.hasExternalPackage("hypre"):
            raise SceneError("solver = 'cg-hypre': this PETSc has no hypre; use 'cg-gamg'")
        if reuse not in ("refactor", "krylov"):
            raise SceneError(f"reuse = {reuse!r}, expected 'refactor' or 'krylov'")
        _check_krylov(krylov_rtol, krylov_max_it, krylov_refactor_its, krylov_refactor_budget)
        if reuse == "krylov" and solver not in DIRECT:
            raise SceneError(f"reuse = 'krylov' needs a direct solver {DIRECT}, got {solver!r}")
        if kind == "P2-P1" and solver not in DIRECT:
            raise SceneError(f"solver = {solver!r}: CG needs a positive definite operator and "
                             "the mixed u–p system (P2-P1) is a saddle point; use one of "
                             f"{DIRECT}")
        if scene.law != "linear" and type(self) is ForwardProblem:
            raise SceneError(f"scene {scene.name!r}: law = {scene.law!r} is hyperelastic; "
                             "build it with femreg_fenicsx.nonlinear.forward_problem (or "
                             "HyperelasticProblem)")
        check_tags(scene, meshdata)
        curved = compat.geometry_dofmap(meshdata.mesh).shape[1] > 4
        if curved and kind == "P1" and scene.is_floating:
            # P1 cannot represent rigid rotations on curved cells: the null space is inexact
            # (measured: the kept-factorization CG never converged, 10x the factorizations)
            warnings.warn(f"scene {scene.name!r}: P1 on a curved (ten-node) mesh of a floating "
                          "scene: its rigid-rotation null space is inexact, so E changes "
                          "refactorize (reuse = 'refactor'); P2 or P2-P1 use the curved cells, P1 "
                          "gains nothing from them (geometry_order = 1)", stacklevel=2)
            reuse = "refactor"
        locking = scene.locking_subdomains(kind)
        if locking:
            nus = {s.name: s.nu for s in scene.subdomains if s.name in locking}
            warnings.warn(
                f"scene {scene.name!r}: P1 tetrahedra lock at the Poisson ratios of subdomains "
                f"{nus} (> {LOCKING_NU}): displacements come out too small and E biased; use "
                "discretization = 'P2-P1' (mixed u–p) in the scene file, or --element P2-P1",
                LockingWarning, stacklevel=2)
        t0 = time.perf_counter()
        self.scene = scene
        self.meshdata = meshdata
        msh = meshdata.mesh
        self.comm: MPI.Comm = msh.comm
        self.disc = discretization_of(msh, kind, n_pressures=len(scene.subdomains))
        self.V = self.disc.V
        self.W = self.disc.W
        self.forms = elasticity_forms(self.disc, meshdata.cell_tags, scene.subdomains, law=law,
                                      parameters=parameters)
        self.linear_in_E = self.forms.linear_in_E
        self._a = compat.form(self.forms.a)
        self._dadE = compat.form(self.forms.dadE)
        self._node_ids = block_node_ids(self.V)
        self.floating = scene.is_floating
        self.stats = Stats()
        self._option_keys: dict[str, list[str]] = {}
        self._triangles: dict[str, np.ndarray] = {}
        self._boundary_nodes: dict[str, NodeSet] = {}
        self._sens_forms: dict[str, tuple] = {}

        # constraints: only on fixed boundaries (vertex blocks of V, dofs of W)
        fixed_tags = [b.tag for b in scene.boundaries_with("fixed")]
        self.fixed_blocks = (boundary_blocks(self.V, meshdata.facet_tags, fixed_tags)
                             if fixed_tags else np.zeros(0, dtype=np.int32))
        self.bcs = ([self.disc.dirichletbc(self.disc.facet_dofs(meshdata.facet_tags,
                                                                fixed_tags))]
                    if fixed_tags else [])
        if self.disc.mixed:  # pressure j is zero outside subdomain j
            self.bcs.append(self.disc.dirichletbc(inactive_pressure_dofs(
                self.disc, meshdata.cell_tags, [s.tag for s in scene.subdomains])))
        self._fixed_w = (np.unique(np.concatenate([bc.dof_indices()[0] for bc in self.bcs]))
                         .astype(np.int32) if self.bcs
                         else np.zeros(0, dtype=np.int32))  # local unrolled W dofs

        # force unknowns: only on force boundaries
        force_tags = [b.tag for b in scene.boundaries_with("force")]
        self._force_tags = force_tags
        self.forces: NodeSet = node_set(self.V, meshdata.facet_tags, force_tags, name="force",
                                        exclude=self.fixed_blocks, node_ids=self._node_ids)
        self.surfaces: dict[str, NodeSet] = {
            b.name: node_set(self.V, meshdata.facet_tags, [b.tag], name=b.name,
                             node_ids=self._node_ids)
            for b in scene.moving_boundaries}
        self.B = load_map(self.disc, meshdata.facet_tags, force_tags, self._fixed_w,
                          self.forces.blocks)

        # stiffness: per-subdomain matrices on one shared pattern (that of the full form)
        self.K_j: list[PETSc.Mat] = []
        self.K_0: PETSc.Mat | None = None  # the E-independent part of an affine law
        if self.linear_in_E:
            self._assemble_K_j()
            # (a matrix from create_matrix that is assembled empty loses its pattern: duplicate)
            self.K = self.K_j[0].duplicate(copy=True)
        else:
            self.K = dolfinx.fem.petsc.create_matrix(self._a)
            compat.assemble_matrix_into(self.K, self._a, self.bcs, 1.0)
        self.K.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        # the matrix whose factorization is kept (a copy of K at factorization time)
        self._K_fact = self.K.duplicate(copy=True)
        self._K_fact.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self._bc_diag = self.K.createVecRight()
        if self.bcs:
            arr = self._bc_diag.getArray()
            n_owned = self._bc_diag.getLocalSize()
            arr[self._fixed_w[self._fixed_w < n_owned]] = 1.0
            self._bc_diag.stateIncrease()
        self._bc_diag.assemble()

        # rigid-body modes: null space of floating scenes, near-null space for AMG
        self._rigid = rigid_body_modes(self.V, self.disc)
        self._nullspace = PETSc.NullSpace().create(vectors=self._rigid, comm=self.comm)

        # solver with its own options prefix
        self.solver = solver
        opts = dict(SOLVERS[solver])
        direct = solver in DIRECT
        self.floating_treatment = floating if (self.floating and direct) else None
        self._pins_local = self._pins_global = np.zeros(0, dtype=np.int32)
        if self.floating_treatment == "null-pivots":
            opts.update(_NULL_PIVOT_OPTIONS)
        elif self.floating_treatment == "support":
            self._pins_local, self._pins_global = self._support_pins()
            self._K_fact.setOption(PETSc.Mat.Option.KEEP_NONZERO_PATTERN, True)
        self._work = self.K.createVecLeft()
        self._res = self.K.createVecLeft()
        # KSPSolve projects right-hand sides and solutions off an attached null space: right
        # for K and for CG on K_fact, wrong for K_fact with a 3-2-1 support (not singular).
        for M in (self.K, self._K_fact):
            if self.floating and not (M is self._K_fact and self.floating_treatment == "support"):
                M.setNullSpace(self._nullspace)
            M.setNearNullSpace(self._nullspace)
        opts.update(petsc_options or {})
        self._solver_opts = dict(opts)
        if residual_tol is None:
            residual_tol = 1e-10 if direct else 100.0 * float(opts.get("ksp_rtol", 1e-12))
        if not (is_real(residual_tol) and residual_tol > 0):
            raise SceneError(f"residual_tol = {residual_tol!r}, expected a number > 0")
        self.residual_tol = float(residual_tol)
        self._prefix = options_prefix
        self.ksp = self._make_ksp(opts, options_prefix)
        self.reuse = reuse
        self._krylov = self._make_krylov(krylov_rtol, krylov_max_it) if reuse == "krylov" else None
        self._krylov_refactor_its = krylov_refactor_its
        self._krylov_budget = krylov_refactor_budget
        self._krylov_rent = 0  # CG iterations on the kept factorization since it was made
        self._krylov_stale = False  # the last CG solve was slow: refactorize at the next E
        self._krylov_E: np.ndarray | None = None  # E of the last CG solve
        self.treatment = self._describe()
        self._E = np.array([s.E for s in scene.subdomains], dtype=np.float64)
        self._fact_E: np.ndarray | None = None
        self._fact_version = -1
        self._version = 0  # bumped at every change of K
        self.null_pivots: int | None = None
        self.stats.assemble_s += time.perf_counter() - t0
        self.set_E(self._E)

    # --- set-up helpers -------------------------------------------------------------------------
    def _assemble_K_j(self) -> None:
        """K_j = ∂a/∂E_j (assembled with χ_j) and, when a(E = 0) ≠ 0 (a law affine in E, e.g.
        an E-independent fibre term), K_0 = a(E = 0): then K(E) = K_0 + Σ_j E_j K_j."""
        ct = self.meshdata.cell_tags
        new = not self.K_j
        for j, sub in enumerate(self.scene.subdomains):
            set_piecewise(self.forms.chi, ct, {sub.tag: 1.0})
            Kj = dolfinx.fem.petsc.create_matrix(self._a) if new else self.K_j[j]
            compat.assemble_matrix_into(Kj, self._dadE, self.bcs, 0.0)
            if new:
                self.K_j.append(Kj)
        E = self.forms.E
        saved = E.x.array.copy()
        E.x.array[:] = 0.0
        K0 = dolfinx.fem.petsc.create_matrix(self._a) if self.K_0 is None else self.K_0
        compat.assemble_matrix_into(K0, self._a, self.bcs, 0.0)
        E.x.array[:] = saved
        scale = max(Kj.norm(PETSc.NormType.FROBENIUS) for Kj in self.K_j)
        if K0.norm(PETSc.NormType.FROBENIUS) > 1e-13 * scale:
            self.K_0 = K0
        else:
            K0.destroy()
            self.K_0 = None

    def _support_pins(self) -> tuple[np.ndarray, np.ndarray]:
        """The 3-2-1 support's six dofs in W: (owned local, global). Collective."""
        local_v, global_v = _support_dofs(self.V)
        if self.disc.is_p1:
            return local_v, global_v
        mine = self.disc.v2w[local_v]
        pins = np.concatenate(self.comm.allgather(np.asarray(mine, dtype=np.int64)))
        n_owned = self._work_size()
        first = self.K.getOwnershipRange()[0]
        owned = pins[(pins >= first) & (pins < first + n_owned)]
        return (owned - first).astype(np.int32), pins.astype(np.int32)

    def _work_size(self) -> int:
        return self.K.getLocalSize()[0]

    def _make_ksp(self, opts: Mapping[str, object], prefix: str) -> PETSc.KSP:
        ksp = PETSc.KSP().create(self.comm)
        ksp.setOptionsPrefix(prefix)
        options = PETSc.Options()
        for k, v in opts.items():
            options[f"{prefix}{k}"] = ("true" if v else "false") if isinstance(v, bool) else v
        ksp.setFromOptions()
        # PETSc options are global: they are removed once the solver is set up (MUMPS reads
        # its own at the first factorization), so they cannot leak into later problems.
        self._option_keys.setdefault(prefix, []).extend(f"{prefix}{k}" for k in opts)
        return ksp

    def _release_options(self, prefix: str) -> None:
        options = PETSc.Options()
        for key in self._option_keys.pop(prefix, []):
            if options.hasName(key):
                options.delValue(key)

    def _make_krylov(self, rtol: float, max_it: int) -> PETSc.KSP:
        """CG on K whose preconditioner is the kept factorization (of ``_K_fact``)."""
        fwd = self

        class _KeptLU:
            def apply(self, pc: PETSc.PC, x: PETSc.Vec, y: PETSc.Vec) -> None:
                # no backward-error check per application: CG's own stopping test is on the
                # true residual of K(E_new) (measured: 768 checks, 2.2 s of a 133 s estimate)
                fwd._ksp_solve(fwd._support_rhs(x), y)

        # CG for the positive (semi-)definite K; GMRES for the indefinite mixed u–p system
        # (with the kept factorization of K(E_old) as preconditioner both converge in a few
        # iterations while E changes a little)
        kind = ({"ksp_type": "gmres", "ksp_gmres_restart": max_it + 1, "ksp_pc_side": "right"}
                if self.disc.mixed else {"ksp_type": "cg"})
        ksp = self._make_ksp({**kind, "ksp_rtol": rtol, "ksp_atol": 0.0,
                              "ksp_max_it": max_it, "ksp_norm_type": "unpreconditioned"},
                             self._prefix + "krylov_")
        pc = ksp.getPC()
        pc.setType(PETSc.PC.Type.PYTHON)
        self._kept_lu = _KeptLU()  # petsc4py keeps no reference to the context
        pc.setPythonContext(self._kept_lu)
        ksp.setOperators(self.K)
        self._release_options(self._prefix + "krylov_")
        return ksp

    def _describe(self) -> str:
        disc = f"{self.disc.kind}, {self.solver} ({_SOLVER_NAMES[self.solver]})"
        if not self.floating:
            return (f"fixed boundaries {[b.name for b in self.scene.boundaries_with('fixed')]}: "
                    f"nonsingular, {disc}")
        if self.floating_treatment == "support":
            return ("floating (no fixed boundary): rigid-body null space; loads equilibrated, "
                    f"{disc} on K with a 3-2-1 support (six dofs at three vertices; exact for "
                    "equilibrated loads), rigid motion removed from the solution "
                    "(pseudo-inverse)")
        if self.floating_treatment == "null-pivots":
            return ("floating (no fixed boundary): rigid-body null space; loads equilibrated, "
                    f"{disc} with MUMPS null-pivot detection (ICNTL(24)=1, CNTL(3)=1e-8), "
                    "rigid motion removed from the solution (pseudo-inverse)")
        return (f"floating (no fixed boundary): rigid-body null space attached to {disc}; "
                "loads equilibrated, rigid motion removed from the solution")

    # --- parameters -----------------------------------------------------------------------------
    @property
    def E(self) -> np.ndarray:
        """Current Young's moduli, in scene subdomain order (copy; not collective)."""
        return self._E.copy()

    def E_dict(self) -> dict[str, float]:
        """Current Young's moduli by subdomain name."""
        return {s.name: float(e) for s, e in zip(self.scene.subdomains, self._E)}

    @property
    def version(self) -> int:
        """A counter bumped at every change of K (E or another parameter): a cache key."""
        return self._version

    @property
    def parameter_names(self) -> list[str]:
        """Names of the law's per-subdomain parameters (``"E"``, ``"nu"``, user ones)."""
        return list(self.forms.params)

    def parameter(self, name: str) -> np.ndarray:
        """Current values of a parameter, in scene subdomain order (not collective)."""
        if name == "E":
            return self.E
        f = self._param(name)
        dofs = compat.dofmap_array(f.function_space)[:, 0]
        ct = self.meshdata.cell_tags
        out = np.full(len(self.scene.subdomains), np.nan)
        for i, sub in enumerate(self.scene.subdomains):
            cells = ct.indices[ct.values == sub.tag]
            if len(cells):
                out[i] = f.x.array[dofs[cells[0]]]
        vals = self.comm.allgather(out)
        return np.array([next((v[i] for v in vals if np.isfinite(v[i])), np.nan)
                         for i in range(len(out))])

    def _param(self, name: str) -> dolfinx.fem.Function:
        if name not in self.forms.params:
            raise SceneError(f"unknown parameter {name!r}, expected one of "
                             f"{sorted(self.forms.params)}")
        return self.forms.params[name]

    def _values(self, what: str, values: Sequence[float] | Mapping[str, float] | np.ndarray,
                current: np.ndarray) -> np.ndarray:
        if isinstance(values, Mapping):
            unknown = set(values) - {s.name for s in self.scene.subdomains}
            if unknown:
                raise SceneError(f"{what}: unknown subdomains {sorted(unknown)}")
            values = [float(values.get(s.name, e))
                      for s, e in zip(self.scene.subdomains, current)]
        arr = np.asarray(values, dtype=np.float64)
        if arr.shape != current.shape or not np.all(np.isfinite(arr)):
            kind = "positive finite moduli" if what == "set_E" else "finite values"
            raise SceneError(f"{what}: expected {len(current)} {kind}, got {values}")
        return arr

    def set_E(self, E: Sequence[float] | Mapping[str, float] | np.ndarray) -> None:
        """Set Young's moduli (array in subdomain order, or name → value). Collective.

        Rebuilds K (= Σ E_j K_j on the fast path; cheap); the factorization is redone at the
        next solve.
        """
        E = self._values("set_E", E, self._E)
        if np.any(E <= 0):
            raise SceneError(f"set_E: expected {len(self._E)} positive finite moduli, got {E}")
        self._E = E.copy()
        set_piecewise(self.forms.E, self.meshdata.cell_tags,
                      {s.tag: float(e) for s, e in zip(self.scene.subdomains, E)})
        self._rebuild_K()

    def set_parameter(self, name: str, values: Sequence[float] | Mapping[str, float]) -> None:
        """Set a parameter of the law per subdomain (``"nu"`` or a user one; ``"E"`` goes to
        :meth:`set_E`). Reassembles K (and K_j). Collective."""
        if name == "E":
            self.set_E(values)
            return
        f = self._param(name)
        vals = self._values(f"set_parameter({name!r})", values, self.parameter(name))
        if name == "nu" and not np.all((vals > -1) & (vals < 0.5)):
            raise SceneError(f"set_parameter('nu'): {vals} outside (-1, 0.5)")
        set_piecewise(f, self.meshdata.cell_tags,
                      {s.tag: float(v) for s, v in zip(self.scene.subdomains, vals)})
        if self.linear_in_E:
            self._assemble_K_j()
        self._rebuild_K()

    def _rebuild_K(self) -> None:
        t0 = time.perf_counter()
        if self.linear_in_E:
            self.K.zeroEntries()
            if self.K_0 is not None:
                self.K.axpy(1.0, self.K_0, PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            for e, Kj in zip(self._E, self.K_j):
                self.K.axpy(float(e), Kj, PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            if self.bcs:
                self.K.setDiagonal(self._bc_diag, addv=PETSc.InsertMode.ADD_VALUES)
            self.K.assemble()
        else:
            compat.assemble_matrix_into(self.K, self._a, self.bcs, 1.0)
        self._version += 1
        self.stats.assemble_s += time.perf_counter() - t0

    # --- factorization and solves ----------------------------------------------------------------
    def factorize_current(self) -> None:
        """Factorize K now unless the kept factorization is of the current K: before many
        solves at one E (an uncertainty profile), so that each is a triangular solve rather
        than Krylov iterations preconditioned by an older factorization (measured at 70k
        dofs: 1.3 s per solve that way). Collective."""
        if self._fact_version != self._version:
            self.factorize()

    def factorize(self) -> float:
        """(Re)factorize K now; returns the seconds it took. Collective."""
        t0 = time.perf_counter()
        self.K.copy(self._K_fact, PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
        if self.floating_treatment == "support":
            self._K_fact.zeroRowsColumns(self._pins_global, diag=1.0)
        self.ksp.setOperators(self._K_fact)
        self.ksp.setUp()
        self._K_fact_norm = self._K_fact.norm(PETSc.NormType.NORM_INFINITY)
        self._release_options(self._prefix)
        dt = time.perf_counter() - t0
        self.stats.factorizations += 1
        self.stats.factorize_s += dt
        self._fact_E = self._E.copy()
        self._fact_version = self._version
        self._krylov_stale = False
        self._krylov_rent = 0
        if self.floating_treatment == "null-pivots":
            F = self.ksp.getPC().getFactorMatrix()
            self.null_pivots = int(F.getMumpsInfog(28))
            if self.null_pivots != 6:
                raise SolverError(
                    f"MUMPS found {self.null_pivots} null pivots in the floating scene "
                    f"{self.scene.name!r}, expected the 6 rigid-body modes; adjust "
                    f"-{self._prefix}mat_mumps_cntl_3")
        return dt

    def imbalance(self, b: PETSc.Vec) -> float:
        """|Rᵀ b| / |b|: the net force and moment of a load relative to its size. Collective."""
        nb = b.norm()
        if nb == 0:
            return 0.0
        return float(np.sqrt(sum(b.dot(q) ** 2 for q in self._rigid)) / nb)

    def project_rigid(self, x: PETSc.Vec) -> None:
        """Remove the rigid-body part of x in place (orthogonal projection). Collective."""
        self._nullspace.remove(x)

    @_counted("other")
    def solve(self, b: PETSc.Vec, x: PETSc.Vec | None = None, *, project: bool = False,
              tol: float = 1e-8) -> PETSc.Vec:
        """Solve K x = b with the kept factorization (factorizing first if K changed).

        Forward and adjoint solves alike (K is symmetric). For floating scenes the load must
        be equilibrated (|Rᵀb|/|b| ≤ ``tol``) unless ``project`` (then its rigid part is
        removed first, on a copy); the solution is the one orthogonal to the rigid modes.
        Collective.
        """
        if self.floating:
            imb = self.imbalance(b)
            if imb > tol:
                if not project:
                    raise LoadError(
                        f"load on the floating scene {self.scene.name!r} has a net force or "
                        f"moment (|Rᵀb|/|b| = {imb:.2e} > {tol:.0e}); equilibrate it or pass "
                        "project=True")
                b = b.copy()
                self._nullspace.remove(b)
        if x is None:
            x = self.K.createVecLeft()
        current = self._fact_version == self._version
        if (not current and self._krylov is not None and self._fact_E is not None
                and not (self._krylov_stale and not np.array_equal(self._krylov_E, self._E))):
            if self._solve_krylov(b, x):
                if self.floating:
                    self._nullspace.remove(x)
                return x
            current = False
        if not current:
            self.factorize()
        t0 = time.perf_counter()
        self._lu_solve(b, x)
        self.stats.solve_s += time.perf_counter() - t0
        self.stats.solves += 1
        if self.floating:
            self._nullspace.remove(x)
        return x

    # the three solves of the forward interface (a nonlinear problem overrides them)
    @_counted("forward")
    def state(self, b: PETSc.Vec) -> PETSc.Vec:
        """The displacement for the load b (a new vector). Collective."""
        return self.solve(b)

    @_counted("adjoint")
    def adjoint(self, g: PETSc.Vec) -> PETSc.Vec:
        """λ with Kᵀ λ = g at the last state (K symmetric; rigid part of g removed on
        floating scenes): the adjoint of a functional whose derivative is g. Collective."""
        return self.solve(g, project=True)

    @_counted("tangent")
    def tangent_solve(self, y: PETSc.Vec) -> PETSc.Vec:
        """δu with K δu = y at the last state: the state's derivative along a load or
        parameter change whose residual derivative is y. Collective."""
        return self.solve(y, project=True)

    def _lu_solve(self, b: PETSc.Vec, x: PETSc.Vec) -> None:
        """x = (kept factorization)⁻¹ b; with a 3-2-1 support the pinned rows get b = 0."""
        b = self._support_rhs(b)
        self._ksp_solve(b, x)
        singular = self.floating and self.floating_treatment != "support"
        if self.solver in DIRECT:
            # iterative refinement on the kept factorization (a triangular solve each) when a
            # nearly singular K leaves the direct solve above tolerance; the check below
            # still has the last word
            for _ in range(self.REFINEMENT_STEPS):
                eta = self._backward_error(self._K_fact, x, b, singular, self._K_fact_norm)
                if eta <= self.residual_tol:
                    break
                dx = x.duplicate()
                self._res.scale(-1.0)  # b − K x
                self._ksp_solve(self._res, dx)
                x.axpy(1.0, dx)
                dx.destroy()
                self.stats.refinements += 1
        self.check_residual(self._K_fact, x, b, "solve", singular=singular,
                            A_norm=self._K_fact_norm)

    def _support_rhs(self, b: PETSc.Vec) -> PETSc.Vec:
        """b for the kept factorization: with a 3-2-1 support, a copy with the pinned rows
        zero (in a work vector), else b itself."""
        if self.floating_treatment != "support":
            return b
        b.copy(self._work)
        arr = self._work.getArray()
        arr[self._pins_local] = 0.0
        self._work.stateIncrease()  # (raw writes keep PETSc's cached norms)
        return self._work

    #: :meth:`tangent_solve` solves with K(E) itself, the matrix the Dirichlet-to-Neumann map
    #: constrains (a nonlinear law's tangent is another matrix)
    tangent_is_K = True

    #: iterative-refinement steps a direct solve may take to meet ``residual_tol``
    REFINEMENT_STEPS = 3

    def _ksp_solve(self, b: PETSc.Vec, x: PETSc.Vec) -> None:
        self.ksp.solve(b, x)
        reason = self.ksp.getConvergedReason()
        if reason < 0:
            raise SolverError(f"scene {self.scene.name!r}: linear solve diverged "
                              f"(KSP reason {reason})")

    def _backward_error(self, A: PETSc.Mat, x: PETSc.Vec, b: PETSc.Vec, singular: bool,
                        A_norm: float | None = None) -> float:
        """The normwise backward error |A x − b|∞ / (|A|∞ |x|∞ + |b|∞) (rigid modes left out
        of the residual when ``singular``): the relative change of A and b of which x is the
        exact solution. For A of the solution space's size the residual A x − b is left in
        ``self._res``. Collective."""
        r = A.createVecLeft() if A.getLocalSize()[0] != self._res.getLocalSize() else self._res
        A.mult(x, r)
        r.axpy(-1.0, b)
        if singular:
            self._nullspace.remove(r)
        inf = PETSc.NormType.NORM_INFINITY
        nA = A.norm(inf) if A_norm is None else A_norm
        scale = nA * x.norm(inf) + b.norm(inf)
        nr = r.norm(inf)
        if r is not self._res:
            r.destroy()
        return float(nr / scale) if scale > 0 else float(nr)

    def check_residual(self, A: PETSc.Mat, x: PETSc.Vec, b: PETSc.Vec, what: str, *,
                       singular: bool = False, A_norm: float | None = None) -> float:
        """The normwise backward error of a solve, |A x − b|∞ / (|A|∞ |x|∞ + |b|∞); above
        ``residual_tol`` a :class:`SolverError`. Backward, not |A x − b| / |b|: a backward-
        stable solve of a nearly singular system (a body held by a thin strip) leaves
        |A x − b| / |b| ≈ cond · ε although x is as exact as the data allow. With
        ``singular`` (A has the rigid modes as null space) the part of the residual along
        them, which no solution can remove, is left out. Collective."""
        eta = self._backward_error(A, x, b, singular, A_norm)
        if not eta <= self.residual_tol:
            raise SolverError(
                f"scene {self.scene.name!r}: the {what} left a normwise backward error "
                f"|Kx − b|/(|K||x| + |b|) = {eta:.2e} > {self.residual_tol:.0e} "
                f"({self.treatment}); the system is (nearly) singular or too ill-conditioned "
                "for this solver: check the fixed boundaries and the stiffness contrast, or "
                "use a direct solver")
        return eta

    def _solve_krylov(self, b: PETSc.Vec, x: PETSc.Vec) -> bool:
        """CG with the kept factorization of K(E_old) as preconditioner; False if too slow."""
        t0 = time.perf_counter()
        x.set(0.0)
        self._krylov.setOperators(self.K)
        self._krylov.solve(b, x)
        its = self._krylov.getIterationNumber()
        ok = self._krylov.getConvergedReason() > 0
        self._krylov_E = self._E.copy()
        self._krylov_rent += its
        self._krylov_stale = its > self._krylov_refactor_its or (
            self._krylov_budget is not None and self._krylov_rent > self._krylov_budget)
        self.stats.krylov_s += time.perf_counter() - t0
        self.stats.krylov_iterations += its
        if ok:
            self.stats.krylov_solves += 1
        else:
            self.stats.krylov_fallbacks += 1
            log.debug("kept-factorization CG stopped after %d iterations: refactorizing", its)
        return ok

    # --- sensitivities ----------------------------------------------------------------------------
    def dK_u(self, j: int, u: PETSc.Vec, y: PETSc.Vec | None = None, *,
             name: str = "E") -> PETSc.Vec:
        """y = ∂R/∂θ_j at the state u, R(u) = K u − F the residual and θ = ``name`` (E by
        default, or ``"nu"`` / a user parameter): (∂K/∂θ_j) u (constrained rows zero).
        Collective."""
        y = self.K.createVecLeft() if y is None else y
        if name == "E" and self.linear_in_E:
            self.K_j[j].mult(u, y)
            return y
        self._param(name)
        sub = self.scene.subdomains[j]
        set_piecewise(self.forms.chi, self.meshdata.cell_tags, {sub.tag: 1.0})
        L, ufn = self._dK_action(name)
        ufn.x.array[:u.getLocalSize()] = u.getArray(readonly=True)
        ufn.x.scatter_forward()
        t = dolfinx.fem.petsc.assemble_vector(L)  # ghosted (y need not be)
        t.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        if self.bcs:
            dolfinx.fem.petsc.set_bc(t, self.bcs)
        y.setArray(t.getArray(readonly=True))
        t.destroy()
        return y

    def _dK_action(self, name: str = "E") -> tuple[dolfinx.fem.Form, dolfinx.fem.Function]:
        key = f"_dK_{name}"
        if key not in self._sens_forms:
            ufn = dolfinx.fem.Function(self.W)
            da = ufl.derivative(self.forms.a, self.forms.params[name], self.forms.chi)
            self._sens_forms[key] = (compat.form(ufl.action(da, ufn)), ufn)
        return self._sens_forms[key]

    def sensitivities(self, name: str, u: PETSc.Vec, lam: PETSc.Vec) -> np.ndarray:
        """λᵀ (∂K/∂θ_j) u for the parameter θ = ``name`` and every subdomain j (scene order):
        with λ the adjoint of a misfit, ∂Φ/∂θ_j = −(this). Collective; one DG0 vector
        assembly for all subdomains (E on the fast path: one K_j product each)."""
        self._param(name)
        if name == "E" and self.linear_in_E:
            y = self.K.createVecLeft()
            out = np.empty(len(self.K_j))
            for j, Kj in enumerate(self.K_j):
                Kj.mult(u, y)
                out[j] = lam.dot(y)
            y.destroy()
            return out
        if name not in self._sens_forms:
            fu, fl = dolfinx.fem.Function(self.W), dolfinx.fem.Function(self.W)
            self._sens_forms[name] = (compat.form(self.forms.sensitivity_form(name, fu, fl)),
                                      fu, fl)
        L, fu, fl = self._sens_forms[name]
        for f, vec in ((fu, u), (fl, lam)):
            f.x.array[:vec.getLocalSize()] = vec.getArray(readonly=True)
            f.x.scatter_forward()
        return self._sum_over_subdomains(L, name)

    def _sum_over_subdomains(self, L: dolfinx.fem.Form, name: str) -> np.ndarray:
        """Assemble the DG0 linear form L (of parameter ``name``'s space) and sum its entries
        over each subdomain's cells, scene order. Collective."""
        s = dolfinx.fem.petsc.assemble_vector(L)
        s.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        arr = s.getArray(readonly=True)
        Q = self.forms.params[name].function_space
        n_owned = Q.dofmap.index_map.size_local
        dofs = compat.dofmap_array(Q)[:, 0]
        ct = self.meshdata.cell_tags
        out = np.zeros(len(self.scene.subdomains))
        for j, sub in enumerate(self.scene.subdomains):
            d = dofs[ct.indices[ct.values == sub.tag]]
            out[j] = float(np.sum(arr[d[d < n_owned]]))
        s.destroy()
        return self.comm.allreduce(out, op=MPI.SUM)

    # --- forces ---------------------------------------------------------------------------------
    @property
    def n_force_controls(self) -> int:
        """Length of the global force vector: 3 × number of force nodes."""
        return 3 * self.forces.size

    def force_vector(self, f: np.ndarray, b: PETSc.Vec | None = None) -> PETSc.Vec:
        """The right-hand side B f of K u = F for global nodal forces ``f``. Collective.

        ``f`` has 3 entries per force node, nodes ordered by input node id
        (``self.forces.node_ids``), components x, y, z.
        """
        f = np.asarray(f, dtype=np.float64)
        if f.shape != (self.n_force_controls,):
            raise LoadError(f"force vector: expected shape ({self.n_force_controls},), "
                            f"got {f.shape}")
        if b is None:
            b = self.K.createVecRight()
        if self.B is None:
            arr = np.zeros(b.getLocalSize())
            self.forces.scatter_into(arr, f.reshape(-1, 3))
            b.setArray(arr)
            return b
        y = self.B.createVecRight()
        arr = np.zeros(y.getLocalSize())
        self.forces.scatter_into(arr, f.reshape(-1, 3))
        y.setArray(arr)
        self.B.mult(y, b)
        y.destroy()
        if self.floating:
            # B keeps the net force exactly but the moment only to O(h²) (a vertex's traction
            # patch is centred near, not at, the vertex): remove the rigid part. The
            # gradient Bᵀλ is unchanged by it, since λ is orthogonal to the rigid modes.
            self._nullspace.remove(b)
        return b

    def force_gradient(self, lam: PETSc.Vec) -> np.ndarray:
        """Bᵀ λ at the force nodes: ∂(λᵀ F)/∂f, the global force vector. Collective."""
        if self.B is None:
            return self.forces.values_of(lam.getArray(readonly=True)).ravel()
        y = self.B.createVecRight()
        self.B.multTranspose(lam, y)
        out = self.forces.values_of(y.getArray(readonly=True)).ravel()
        y.destroy()
        return out

    def reaction_forces(self, r: PETSc.Vec) -> np.ndarray:
        """A load r (e.g. K u) as nodal forces at the force nodes: r itself for P1, the
        work-equivalent Pᵀ r otherwise. Global force vector. Collective."""
        return self.forces.values_of(self.disc.prolongation_transpose(r)).ravel()

    def restrict_to_forces(self, y: PETSc.Vec) -> np.ndarray:
        """Global (3 N_force,) vector of the vertex values of ``y`` at the force nodes (for
        P1 the entries of y there). Collective."""
        return self.forces.values_of(self.vertex_values(y)).ravel()

    def vertex_values(self, x: PETSc.Vec) -> np.ndarray:
        """Owned vertex values S x of a solution-space vector, in V's layout. Collective."""
        if self.disc.is_p1:
            return x.getArray(readonly=True)
        return self.disc.vertex_values(x)

    def adjoint_rhs(self, g: np.ndarray, out: PETSc.Vec | None = None) -> PETSc.Vec:
        """Sᵀ g: the right-hand side of the adjoint of a functional of vertex values whose
        derivative is the owned V-layout array ``g``. Collective."""
        return self.disc.from_vertices(g, out if out is not None else self.K.createVecLeft(),
                                       transpose_of_S=True)

    def prolong(self, values: np.ndarray) -> PETSc.Vec:
        """P v: the P1 field of owned vertex values in the solution space. Collective."""
        return self.disc.from_vertices(values, self.K.createVecLeft())

    def force_rigid_basis(self) -> np.ndarray:
        """Orthonormal basis (3 N_force, 6) of the rigid-body motions at the force nodes: the
        net force and moment of nodal forces f are its coefficients. Not collective."""
        X = self.forces.coords
        if len(X) == 0:
            return np.zeros((0, 0))
        X = X - X.mean(axis=0)
        n = len(X)
        R = np.zeros((n, 3, 6))
        for i in range(3):
            R[:, i, i] = 1.0
        R[:, 0, 3], R[:, 1, 3] = -X[:, 1], X[:, 0]
        R[:, 1, 4], R[:, 2, 4] = -X[:, 2], X[:, 1]
        R[:, 2, 5], R[:, 0, 5] = -X[:, 0], X[:, 2]
        Q, _ = np.linalg.qr(R.reshape(3 * n, 6))
        return Q

    def pressure_forces(self, pressure: float, boundaries: Sequence[str] | None = None) -> np.ndarray:
        """Nodal forces of a uniform pressure on exterior force boundaries (the P1-consistent
        load at the vertices). Positive pressure pushes inward. Global force vector.
        Collective."""
        names = boundaries or [b.name for b in self.scene.boundaries_with("force")]
        tags = []
        for name in names:
            bnd = self.scene.boundary(name)
            if bnd.role != "force":
                raise LoadError(f"pressure on boundary {name!r}: its role is {bnd.role!r}, "
                                "expected 'force' (forces act only on force boundaries)")
            tags.append(bnd.tag)
        L = compat.form(pressure_form(self.V, self.meshdata.facet_tags, tags, pressure))
        b = dolfinx.fem.petsc.assemble_vector(L)
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        f = self.forces.values_of(b.getArray(readonly=True)).ravel()
        b.destroy()
        if self.floating and f.size:
            # a uniform pressure on closed surfaces is equilibrated; on curved (ten-node)
            # facets quadrature leaves a net force of ~1e-6: remove it
            Q = self.force_rigid_basis()
            f = f - Q @ (Q.T @ f)
        return f

    @_counted("forces")
    def solve_forces(self, f: np.ndarray, *, project: bool = False) -> PETSc.Vec:
        """Displacement for nodal forces ``f`` (global force vector). Collective."""
        b = self.force_vector(f)
        x = self.solve(b, project=project)
        b.destroy()
        return x

    # --- prescribed displacements ---------------------------------------------------------------
    def boundary_nodes(self, name: str) -> NodeSet:
        """The vertices of a boundary (any role), in node-id order. Collective."""
        if name in self.surfaces:
            return self.surfaces[name]
        if name not in self._boundary_nodes:
            bnd = self.scene.boundary(name)
            self._boundary_nodes[name] = node_set(self.V, self.meshdata.facet_tags, [bnd.tag],
                                                  name=name, node_ids=self._node_ids)
        return self._boundary_nodes[name]

    @_counted("prescribed")
    def solve_prescribed(self, displacement: Mapping[str, Callable[[np.ndarray], np.ndarray]
                                                     | np.ndarray],
                         f: np.ndarray | None = None) -> tuple[PETSc.Vec, np.ndarray]:
        """Solve with u prescribed on some boundaries (plus the fixed ones). Collective.

        Args:
            displacement: boundary name → callable mapping coordinates (3, n) to values
                (3, n) (interpolated into the solution space), or an (N, 3) array of values
                at ``boundary_nodes(name)`` (its P1 field is prescribed).
            f: Optional nodal forces on the remaining force nodes.

        Returns:
            (u, reactions): the displacement and the load K u at the force nodes as nodal
            forces (:meth:`reaction_forces`: the forces that would produce u; on prescribed
            force nodes the reactions).
        """
        x0, local = self._prescribed_values(displacement)
        rows = owned_global(self.disc, local)
        b = self.force_vector(f) if f is not None else self.K.createVecLeft()
        if f is None:
            b.set(0.0)
        # K with the prescribed rows and columns eliminated: b ← b − K x0 off them, and
        # b = x0 on them (the fixed and inactive-pressure rows of K are the identity already)
        A = self.K.copy()
        A.zeroRowsColumns(rows, 1.0, x0, b)
        A.setNearNullSpace(self._nullspace)
        ksp = self._make_ksp(self._solver_opts_without_null_pivots(), self._prefix + "dirichlet_")
        ksp.setOperators(A)
        x = A.createVecLeft()
        t0 = time.perf_counter()
        ksp.solve(b, x)
        self._release_options(self._prefix + "dirichlet_")
        self.stats.factorize_s += time.perf_counter() - t0
        self.stats.factorizations += 1
        self.stats.factorizations_prescribed += 1
        self.check_residual(A, x, b, "prescribed-displacement solve")
        r = self.K.createVecLeft()
        self.K.mult(x, r)
        reactions = self.reaction_forces(r)
        for obj in (ksp, A, r, b, x0):
            obj.destroy()
        return x, reactions

    def _prescribed_values(self, displacement: Mapping[str, Callable[[np.ndarray],
                                                                      np.ndarray] | np.ndarray]
                           ) -> tuple[PETSc.Vec, np.ndarray]:
        """(x0, local): a vector holding the prescribed values of ``displacement`` (see
        :meth:`solve_prescribed`) at the prescribed dofs, and those dofs (owned, local,
        unique, fixed ones excluded). Collective."""
        if not displacement:
            raise LoadError("solve_prescribed: no boundary given")
        n_owned_v = 3 * self.V.dofmap.index_map.size_local
        n_owned = self.K.getLocalSize()[0]
        x0 = self.K.createVecLeft()
        x0.set(0.0)
        xa = x0.getArray()
        prescribed = []
        for name, value in displacement.items():
            bnd = self.scene.boundary(name)
            if callable(value):
                gw = self.disc.interpolate(value)
            else:
                nodes = self.boundary_nodes(name)
                value = np.asarray(value, dtype=float)
                if value.shape != (nodes.size, 3):
                    raise LoadError(f"prescribed displacement on {name!r}: expected shape "
                                    f"({nodes.size}, 3) in node-id order, got {value.shape}")
                arr = np.zeros(n_owned_v)
                nodes.scatter_into(arr, value)
                gw = self.prolong(arr)
            bc = self.disc.dirichletbc(self.disc.facet_dofs(self.meshdata.facet_tags,
                                                            [bnd.tag]))
            local = np.asarray(bc.dof_indices()[0], dtype=np.int32)
            local = np.setdiff1d(local[local < n_owned], self._fixed_w)
            xa[local] = gw.getArray(readonly=True)[local]
            x0.stateIncrease()
            gw.destroy()
            prescribed.append(local)
        return x0, np.unique(np.concatenate(prescribed)).astype(np.int32)

    def _solver_opts_without_null_pivots(self) -> dict[str, object]:
        """This problem's solver options for a nonsingular auxiliary system."""
        return {k: v for k, v in self._solver_opts.items() if k not in _NULL_PIVOT_OPTIONS}

    def dirichlet_to_neumann(self) -> DirichletToNeumann:
        """The Dirichlet-to-Neumann map of the force nodes at the current E. Collective."""
        return DirichletToNeumann(self)

    # --- output ---------------------------------------------------------------------------------
    def to_function(self, x: PETSc.Vec, name: str = "u") -> dolfinx.fem.Function:
        """The vertex displacement S x as a P1 DOLFINx Function (ghosts updated), what the
        XDMF output holds for every discretization. Collective."""
        u = dolfinx.fem.Function(self.V, name=name)
        n = self.V.dofmap.index_map.size_local * self.V.dofmap.index_map_bs
        u.x.array[:n] = self.vertex_values(x)
        u.x.scatter_forward()
        return u

    def surface_triangles(self, name: str) -> np.ndarray:
        """(M, 3) triangles of a boundary (any role: a moving surface, a force boundary),
        indexing ``boundary_nodes(name)`` (``surfaces[name]`` for a moving surface), the same
        on every rank. Collective."""
        if name not in self._triangles:
            bnd = self.scene.boundary(name)
            self._triangles[name] = surface_triangles(self.V, self.meshdata.facet_tags, bnd.tag,
                                                      self.boundary_nodes(name), self._node_ids)
        return self._triangles[name]

    def surface_displacement(self, x: PETSc.Vec, name: str) -> np.ndarray:
        """(N, 3) displacement of a moving surface's vertices, in node-id order. Collective."""
        if name not in self.surfaces:
            raise SceneError(f"no moving surface {name!r}; have {sorted(self.surfaces)}")
        return self.surfaces[name].values_of(self.vertex_values(x))

    @property
    def dofs(self) -> int:
        """Global number of unknowns of the solution space."""
        return int(self.K.getSize()[0])

    def destroy(self) -> None:
        """Free PETSc objects (collective)."""
        for prefix in list(self._option_keys):
            self._release_options(prefix)
        objs = [self.ksp, self.K, self._K_fact, self._bc_diag, self._work, self._res, *self.K_j,
                *self._rigid, self._nullspace]
        if self.K_0 is not None:
            objs.append(self.K_0)
        if self.B is not None:
            objs.append(self.B)
        if self._krylov is not None:
            objs.append(self._krylov)
        for obj in objs:
            obj.destroy()
        self.disc.destroy()


class DirichletToNeumann:
    """f = D w: the nodal forces at the force nodes that hold them at displacement w.

    The force dofs are W's displacement dofs on the force facets (minus fixed ones); w (at
    the vertices) is prescribed there through its P1 field P w, and the reaction K₀ u of
    the Dirichlet solve is returned as nodal forces (:meth:`ForwardProblem.reaction_forces`).
    For P1 this is exactly the Schur complement S = K_ff − K_fi K_ii⁻¹ K_if of K(E₀) onto the
    force dofs (symmetric positive semi-definite, inverse of w ↦ u(f) at the force nodes);
    for P2 and P2–P1 it is its Galerkin projection Pᵀ S P, the same inverse only
    approximately. Either way a fixed linear map, used to precondition force estimation
    (forces parametrized by the displacement w they produce). E₀ is the E at construction;
    the kept factorization of the constrained K makes an application one triangular solve.
    Collective.
    """

    def __init__(self, fp: ForwardProblem) -> None:
        self.fp = fp
        self.E0 = fp.E
        self.K0 = fp.K.copy()
        facet = fp.disc.facet_dofs(fp.meshdata.facet_tags, fp._force_tags)
        if fp._force_tags:
            bc = fp.disc.dirichletbc(facet)
            local = np.setdiff1d(np.asarray(bc.dof_indices()[0], dtype=np.int32), fp._fixed_w)
        else:
            local = np.zeros(0, dtype=np.int32)
        n_owned = fp.K.getLocalSize()[0]
        self._rows = local[local < n_owned].astype(np.int32)
        rows_global = owned_global(fp.disc, local)
        self.KD = fp.K.copy()
        self.KD.zeroRowsColumns(rows_global, diag=1.0)
        self.KD.setNearNullSpace(fp._nullspace)
        self.ksp = fp._make_ksp(fp._solver_opts_without_null_pivots(), fp._prefix + "dtn_")
        self.ksp.setOperators(self.KD)
        t0 = time.perf_counter()
        self.ksp.setUp()
        fp.stats.factorize_s += time.perf_counter() - t0
        fp.stats.factorizations += 1
        fp.stats.factorizations_dtn += 1
        fp._release_options(fp._prefix + "dtn_")
        self._w = self.K0.createVecLeft()
        self._r = self.K0.createVecLeft()
        self._u = self.K0.createVecLeft()
        self._last_w: np.ndarray | None = None  # the w self._u holds the force nodes at

    def apply(self, w: np.ndarray) -> np.ndarray:
        """f = D w for a global force-node displacement vector w (3 N_force,)."""
        self._held_solve(w)
        self.K0.mult(self._u, self._r)
        return self.fp.reaction_forces(self._r)

    def _held_solve(self, w: np.ndarray) -> None:
        """self._u = E w, the displacement field holding the force nodes at w with no other
        load (one solve with KD); remembers w. Collective."""
        fp = self.fp
        w = np.asarray(w, dtype=np.float64)
        if w.shape != (fp.n_force_controls,):
            raise LoadError(f"force-node displacement: expected shape ({fp.n_force_controls},),"
                            f" got {w.shape}")
        self._last_w = w.copy()
        arr = np.zeros(3 * fp.V.dofmap.index_map.size_local)
        fp.forces.scatter_into(arr, w.reshape(-1, 3))
        fp.disc.from_vertices(arr, self._u)
        wa = self._w.getArray()
        wa[:] = 0.0
        wa[self._rows] = self._u.getArray(readonly=True)[self._rows]
        self._w.stateIncrease()
        self.K0.mult(self._w, self._r)
        b = self._r
        b.scale(-1.0)
        arr_b = b.getArray()
        arr_b[self._rows] = wa[self._rows]
        b.stateIncrease()
        self.solve(b, self._u)
        fp.check_residual(self.KD, self._u, b, "Dirichlet-to-Neumann solve")

    def reaction(self) -> np.ndarray:
        """D w for the w of the last :meth:`extension` (or :meth:`apply`): the reaction of
        its held solve, no solve."""
        if self._last_w is None:
            raise SolverError("DirichletToNeumann.reaction: no held solve yet")
        self.K0.mult(self._u, self._r)
        return self.fp.reaction_forces(self._r)

    def extension(self, w: np.ndarray) -> PETSc.Vec:
        """E w: the displacement field that holds the force nodes at w with no other load
        (K(E₀) E w = B D w), a new vector; one solve. Collective."""
        self._held_solve(w)
        return self._u.copy()

    def extension_transpose(self, g: PETSc.Vec) -> np.ndarray:
        """Eᵀ g as a global force-node vector (3 N_force,): for P1 (whose force-node values
        are dof entries) the adjoint of w ↦ E w, g_f − K_fi K_ii⁻¹ g_i on the force dofs;
        one solve with KD. ``g`` must be zero on the scene's fixed dofs (an adjoint
        right-hand side). Collective."""
        fp = self.fp
        b = g.copy()
        arr = b.getArray()
        g_f = arr[self._rows].copy()
        arr[self._rows] = 0.0
        b.stateIncrease()
        z = b.duplicate()
        self.solve(b, z)
        fp.check_residual(self.KD, z, b, "Dirichlet-to-Neumann transpose solve")
        self.K0.mult(z, b)
        z.set(0.0)  # z now holds the result on the force dofs
        za = z.getArray()
        za[self._rows] = g_f - b.getArray(readonly=True)[self._rows]
        z.stateIncrease()
        res = fp.restrict_to_forces(z)
        b.destroy()
        z.destroy()
        return res

    def derivative(self, j: int, name: str = "E", *, w: np.ndarray | None = None,
                   du: PETSc.Vec | None = None) -> np.ndarray:
        """∂(D w)/∂θ_j (θ = E by default, or another parameter of the law), the forward
        problem at E₀, for ``w`` (default: the w of the last :meth:`apply`; a different one
        is applied first): with u the held-force-dof solution of w, y = (∂K/∂θ_j) u and
        δu = KD⁻¹(−y, zero on the force dofs), the change of the reaction y + K₀ δu.
        ``du``: also receives δu, the displacement change at the held force nodes
        (∂u/∂θ_j with w held). One triangular solve. Collective."""
        fp = self.fp
        if not np.array_equal(fp.E, self.E0):
            raise SolverError("DirichletToNeumann.derivative needs the forward problem at "
                              f"E0 = {self.E0}, it is at {fp.E}")
        if w is not None and not np.array_equal(w, self._last_w):
            self._held_solve(w)
        y = fp.dK_u(j, self._u, name=name)
        b = y.copy()
        b.scale(-1.0)
        arr_b = b.getArray()
        arr_b[self._rows] = 0.0
        b.stateIncrease()
        dx = self.K0.createVecLeft() if du is None else du
        self.solve(b, dx)
        fp.check_residual(self.KD, dx, b, "Dirichlet-to-Neumann derivative solve")
        self.K0.multAdd(dx, y, self._r)  # r = K0 dx + y
        y.destroy()
        b.destroy()
        if du is None:
            dx.destroy()
        return fp.reaction_forces(self._r)

    def solve(self, b: PETSc.Vec, x: PETSc.Vec) -> PETSc.Vec:
        """x = KD⁻¹ b with the kept factorization of the constrained matrix KD (K(E₀) with
        the force dofs held: rows and columns identity), counted in the forward problem's
        ``stats`` as a ``dtn`` solve; b must be zero on the force dofs for the solution of K
        with them held at zero. No residual check (the caller's). Collective."""
        fp = self.fp
        with fp.solve_scope("dtn"):
            t0 = time.perf_counter()
            self.ksp.solve(b, x)
            fp.stats.dtn_solve_s += time.perf_counter() - t0
        if self.ksp.getConvergedReason() < 0:
            raise SolverError(f"scene {fp.scene.name!r}: Dirichlet-to-Neumann solve diverged "
                              f"(KSP reason {self.ksp.getConvergedReason()})")
        return x

    def displacement_of(self, f: np.ndarray) -> np.ndarray:
        """The force-node displacement w of K(E₀) u = B f (E₀ must be current); for P1,
        ``apply(displacement_of(f)) = f``."""
        fp = self.fp
        if not np.array_equal(fp.E, self.E0):
            raise SolverError("DirichletToNeumann.displacement_of needs the forward problem at "
                              f"E0 = {self.E0}, it is at {fp.E}")
        with fp.solve_scope("dtn_inverse"):
            u = fp.solve_forces(f, project=True)
        w = fp.restrict_to_forces(u)
        u.destroy()
        return w

    def destroy(self) -> None:
        for obj in (self.K0, self.KD, self.ksp, self._w, self._r, self._u):
            obj.destroy()
