"""The forward problem K(E) u = F and its kept factorization.

:class:`ForwardProblem` assembles one stiffness matrix K_j per subdomain, once, on one shared
sparsity pattern, and forms ``K(E) = Σ_j E_j K_j`` by copy/scale/axpy. The LU factorization
(MUMPS) is kept: a new right-hand side costs a triangular solve, a new E a numeric
refactorization (same pattern, no symbolic phase). ``K`` is symmetric, so the same
factorization solves adjoint systems (:meth:`ForwardProblem.solve` takes any right-hand side).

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

import dataclasses
import logging
import time
from collections.abc import Callable, Mapping, Sequence

import dolfinx
import dolfinx.fem.petsc
import numpy as np

from femreg_fenicsx import compat
from femreg_fenicsx.exceptions import LoadError, SceneError, SolverError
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
from femreg_fenicsx.scene import Scene

__all__ = ["DirichletToNeumann", "ForwardProblem", "SOLVERS", "rigid_body_modes"]

log = logging.getLogger(__name__)

SOLVERS: dict[str, dict[str, object]] = {
    "mumps": {
        "ksp_type": "preonly",
        "pc_type": "lu",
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
}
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


def rigid_body_modes(V: dolfinx.fem.FunctionSpace) -> list[PETSc.Vec]:
    """Orthonormal basis (Euclidean, owned dofs) of the six rigid-body modes. Collective."""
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
    vecs: list[PETSc.Vec] = []
    for m in modes:
        v = PETSc.Vec().createMPI((3 * n, PETSc.DECIDE), bsize=3, comm=V.mesh.comm)
        v.setArray(m.ravel())
        for w in vecs:  # modified Gram-Schmidt, twice for safety
            v.axpy(-v.dot(w), w)
        for w in vecs:
            v.axpy(-v.dot(w), w)
        v.scale(1.0 / v.norm())
        vecs.append(v)
    return vecs


@dataclasses.dataclass
class Stats:
    """Counts and wall-clock seconds of the expensive operations (this rank)."""

    assemble_s: float = 0.0
    factorizations: int = 0
    factorize_s: float = 0.0
    solves: int = 0
    solve_s: float = 0.0
    krylov_solves: int = 0
    krylov_iterations: int = 0
    krylov_fallbacks: int = 0
    krylov_s: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


class ForwardProblem:
    """Linear elasticity K(E) u = F on a scene's mesh, with a kept factorization.

    All methods are collective on the mesh communicator unless stated otherwise.

    Args:
        scene: The scene (subdomains, boundaries).
        meshdata: Its mesh with tags (see :func:`femreg_fenicsx.mesh.for_scene`).
        law: Constitutive law ``law(eps, E, nu) -> sigma`` (UFL), linear in E.
        solver: Key of :data:`SOLVERS` (``"mumps"`` default, ``"cg-gamg"``).
        petsc_options: Extra PETSc options (override the solver's).
        options_prefix: PETSc options prefix of this problem's KSP.
        floating: Treatment of floating scenes with MUMPS: ``"support"`` (default: factorize K
            with a statically determinate 3-2-1 support, exact for equilibrated loads,
            deterministic in parallel) or ``"null-pivots"`` (MUMPS null-pivot detection).
        reuse: After a change of E: ``"refactor"`` (numeric refactorization, default) or
            ``"krylov"``: CG on K(E_new) preconditioned by the kept factorization of
            K(E_old), falling back to refactorization when it needs more than
            ``krylov_max_it`` iterations. Both are exact to solver tolerance.
        krylov_rtol, krylov_max_it: Tolerance and iteration cap of the ``"krylov"`` route.
        krylov_refactor_its: When a kept-factorization CG solve needed more iterations than
            this, the next solve at a new E refactorizes first (the old factorization has
            become a poor preconditioner).

    Attributes:
        V: P1 vector displacement space.
        K_j: Per-subdomain stiffness matrices, in scene subdomain order.
        K: Current K(E).
        forces: Force nodes (vertices of ``force`` boundaries, fixed ones excluded).
        surfaces: Node sets of the moving boundaries, by name.
        floating: True when the scene has no fixed boundary.
        treatment: How the (possibly singular) system is solved, in words.
    """

    def __init__(self, scene: Scene, meshdata: MeshData, *,
                 law: ConstitutiveLaw = isotropic_stress, solver: str = "mumps",
                 petsc_options: Mapping[str, object] | None = None,
                 options_prefix: str = "femreg_forward_", reuse: str = "refactor",
                 krylov_rtol: float = 1e-12, krylov_max_it: int = 30,
                 krylov_refactor_its: int = 12, floating: str = "support") -> None:
        if floating not in FLOATING:
            raise SceneError(f"floating = {floating!r}, expected one of {FLOATING}")
        if solver not in SOLVERS:
            raise SceneError(f"solver = {solver!r}, expected one of {sorted(SOLVERS)}")
        if reuse not in ("refactor", "krylov"):
            raise SceneError(f"reuse = {reuse!r}, expected 'refactor' or 'krylov'")
        if reuse == "krylov" and solver != "mumps":
            raise SceneError("reuse = 'krylov' needs a direct solver (solver='mumps')")
        check_tags(scene, meshdata)
        t0 = time.perf_counter()
        self.scene = scene
        self.meshdata = meshdata
        msh = meshdata.mesh
        self.comm: MPI.Comm = msh.comm
        self.V = compat.vector_space(msh, 1)
        self.forms = elasticity_forms(self.V, meshdata.cell_tags, scene.subdomains, law=law)
        self._a = compat.form(self.forms.a)
        self._dadE = compat.form(self.forms.dadE)
        self._node_ids = block_node_ids(self.V)
        self.floating = scene.is_floating
        self.stats = Stats()
        self._option_keys: dict[str, list[str]] = {}
        self._triangles: dict[str, np.ndarray] = {}
        self._boundary_nodes: dict[str, NodeSet] = {}

        # constraints: only on fixed boundaries
        fixed_tags = [b.tag for b in scene.boundaries_with("fixed")]
        self.fixed_blocks = (boundary_blocks(self.V, meshdata.facet_tags, fixed_tags)
                             if fixed_tags else np.zeros(0, dtype=np.int32))
        zero = np.zeros(3, dtype=PETSc.ScalarType)
        self.bcs = ([dolfinx.fem.dirichletbc(zero, self.fixed_blocks, self.V)]
                    if fixed_tags else [])

        # force unknowns: only on force boundaries
        force_tags = [b.tag for b in scene.boundaries_with("force")]
        self.forces: NodeSet = node_set(self.V, meshdata.facet_tags, force_tags, name="force",
                                        exclude=self.fixed_blocks, node_ids=self._node_ids)
        self.surfaces: dict[str, NodeSet] = {
            b.name: node_set(self.V, meshdata.facet_tags, [b.tag], name=b.name,
                             node_ids=self._node_ids)
            for b in scene.moving_boundaries}

        # per-subdomain matrices on one shared pattern (that of the full form)
        self.K_j: list[PETSc.Mat] = []
        for sub in scene.subdomains:
            set_piecewise(self.forms.chi, meshdata.cell_tags, {sub.tag: 1.0})
            Kj = dolfinx.fem.petsc.create_matrix(self._a)
            compat.assemble_matrix_into(Kj, self._dadE, self.bcs, 0.0)
            self.K_j.append(Kj)
        # (a matrix from create_matrix that is assembled empty loses its pattern: duplicate)
        self.K = self.K_j[0].duplicate(copy=True)
        self.K.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        # the matrix whose factorization is kept (a copy of K at factorization time)
        self._K_fact = self.K_j[0].duplicate(copy=True)
        self._K_fact.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self._bc_diag = self.K.createVecRight()
        if self.bcs:
            arr = self._bc_diag.getArray()
            owned = self.fixed_blocks[self.fixed_blocks < self.V.dofmap.index_map.size_local]
            for c in range(3):
                arr[3 * owned + c] = 1.0
        self._bc_diag.assemble()

        # rigid-body modes: null space of floating scenes, near-null space for AMG
        self._rigid = rigid_body_modes(self.V)
        self._nullspace = PETSc.NullSpace().create(vectors=self._rigid, comm=self.comm)

        # solver with its own options prefix
        self.solver = solver
        opts = dict(SOLVERS[solver])
        self.floating_treatment = floating if (self.floating and solver == "mumps") else None
        self._pins_local = self._pins_global = np.zeros(0, dtype=np.int32)
        if self.floating_treatment == "null-pivots":
            opts.update(_NULL_PIVOT_OPTIONS)
        elif self.floating_treatment == "support":
            self._pins_local, self._pins_global = _support_dofs(self.V)
            self._K_fact.setOption(PETSc.Mat.Option.KEEP_NONZERO_PATTERN, True)
        self._work = self.K.createVecLeft()
        # KSPSolve projects right-hand sides and solutions off an attached null space: right
        # for K and for CG on K_fact, wrong for K_fact with a 3-2-1 support (not singular).
        for M in (self.K, self._K_fact):
            if self.floating and not (M is self._K_fact and self.floating_treatment == "support"):
                M.setNullSpace(self._nullspace)
            M.setNearNullSpace(self._nullspace)
        opts.update(petsc_options or {})
        self._prefix = options_prefix
        self.ksp = self._make_ksp(opts, options_prefix)
        self.reuse = reuse
        self._krylov = self._make_krylov(krylov_rtol, krylov_max_it) if reuse == "krylov" else None
        self._krylov_refactor_its = krylov_refactor_its
        self._krylov_stale = False  # the last CG solve was slow: refactorize at the next E
        self._krylov_E: np.ndarray | None = None  # E of the last CG solve
        self.treatment = self._describe()
        self._E = np.array([s.E for s in scene.subdomains], dtype=np.float64)
        self._fact_E: np.ndarray | None = None
        self.null_pivots: int | None = None
        self.stats.assemble_s += time.perf_counter() - t0
        self.set_E(self._E)

    # --- set-up helpers -------------------------------------------------------------------------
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
                fwd._lu_solve(x, y)

        ksp = self._make_ksp({"ksp_type": "cg", "ksp_rtol": rtol, "ksp_atol": 0.0,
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
        if not self.floating:
            return (f"fixed boundaries {[b.name for b in self.scene.boundaries_with('fixed')]}: "
                    f"nonsingular, {self.solver}")
        if self.floating_treatment == "support":
            return ("floating (no fixed boundary): rigid-body null space; loads equilibrated, "
                    "MUMPS on K with a 3-2-1 support (six dofs at three vertices; exact for "
                    "equilibrated loads), rigid motion removed from the solution "
                    "(pseudo-inverse)")
        if self.solver == "mumps":
            return ("floating (no fixed boundary): rigid-body null space; loads equilibrated, "
                    "MUMPS null-pivot detection (ICNTL(24)=1, CNTL(3)=1e-8), rigid motion "
                    "removed from the solution (pseudo-inverse)")
        return ("floating (no fixed boundary): rigid-body null space attached to CG+GAMG; "
                "loads equilibrated, rigid motion removed from the solution")

    # --- E --------------------------------------------------------------------------------------
    @property
    def E(self) -> np.ndarray:
        """Current Young's moduli, in scene subdomain order (copy; not collective)."""
        return self._E.copy()

    def E_dict(self) -> dict[str, float]:
        """Current Young's moduli by subdomain name."""
        return {s.name: float(e) for s, e in zip(self.scene.subdomains, self._E)}

    def set_E(self, E: Sequence[float] | Mapping[str, float] | np.ndarray) -> None:
        """Set Young's moduli (array in subdomain order, or name → value). Collective.

        Rebuilds K = Σ E_j K_j (cheap); the factorization is redone at the next solve.
        """
        if isinstance(E, Mapping):
            unknown = set(E) - {s.name for s in self.scene.subdomains}
            if unknown:
                raise SceneError(f"set_E: unknown subdomains {sorted(unknown)}")
            E = [float(E.get(s.name, e)) for s, e in zip(self.scene.subdomains, self._E)]
        E = np.asarray(E, dtype=np.float64)
        if E.shape != self._E.shape or not np.all(np.isfinite(E)) or np.any(E <= 0):
            raise SceneError(f"set_E: expected {len(self._E)} positive finite moduli, got {E}")
        t0 = time.perf_counter()
        self._E = E.copy()
        self.K.zeroEntries()
        for e, Kj in zip(E, self.K_j):
            self.K.axpy(float(e), Kj, PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
        if self.bcs:
            self.K.setDiagonal(self._bc_diag, addv=PETSc.InsertMode.ADD_VALUES)
        self.K.assemble()
        set_piecewise(self.forms.E, self.meshdata.cell_tags,
                      {s.tag: float(e) for s, e in zip(self.scene.subdomains, E)})
        self.stats.assemble_s += time.perf_counter() - t0

    # --- factorization and solves ----------------------------------------------------------------
    def factorize(self) -> float:
        """(Re)factorize K(E) now; returns the seconds it took. Collective."""
        t0 = time.perf_counter()
        self.K.copy(self._K_fact, PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
        if self.floating_treatment == "support":
            self._K_fact.zeroRowsColumns(self._pins_global, diag=1.0)
        self.ksp.setOperators(self._K_fact)
        self.ksp.setUp()
        self._release_options(self._prefix)
        dt = time.perf_counter() - t0
        self.stats.factorizations += 1
        self.stats.factorize_s += dt
        self._fact_E = self._E.copy()
        self._krylov_stale = False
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

    def solve(self, b: PETSc.Vec, x: PETSc.Vec | None = None, *, project: bool = False,
              tol: float = 1e-8) -> PETSc.Vec:
        """Solve K x = b with the kept factorization (factorizing first if E changed).

        For floating scenes the load must be equilibrated (|Rᵀb|/|b| ≤ ``tol``) unless
        ``project`` (then its rigid part is removed first, on a copy); the solution is the
        one orthogonal to the rigid modes. Collective.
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
        current = self._fact_E is not None and np.array_equal(self._fact_E, self._E)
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

    def _lu_solve(self, b: PETSc.Vec, x: PETSc.Vec) -> None:
        """x = (kept factorization)⁻¹ b; with a 3-2-1 support the pinned rows get b = 0."""
        if len(self._pins_global) or self.floating_treatment == "support":
            b.copy(self._work)
            arr = self._work.getArray()
            arr[self._pins_local] = 0.0
            b = self._work
        self.ksp.solve(b, x)
        reason = self.ksp.getConvergedReason()
        if reason < 0:
            raise SolverError(f"linear solve diverged (KSP reason {reason})")

    def _solve_krylov(self, b: PETSc.Vec, x: PETSc.Vec) -> bool:
        """CG with the kept factorization of K(E_old) as preconditioner; False if too slow."""
        t0 = time.perf_counter()
        x.set(0.0)
        self._krylov.setOperators(self.K)
        self._krylov.solve(b, x)
        its = self._krylov.getIterationNumber()
        ok = self._krylov.getConvergedReason() > 0
        self._krylov_E = self._E.copy()
        self._krylov_stale = its > self._krylov_refactor_its
        self.stats.krylov_s += time.perf_counter() - t0
        self.stats.krylov_iterations += its
        if ok:
            self.stats.krylov_solves += 1
        else:
            self.stats.krylov_fallbacks += 1
            log.debug("kept-factorization CG stopped after %d iterations: refactorizing", its)
        return ok

    # --- forces ---------------------------------------------------------------------------------
    @property
    def n_force_controls(self) -> int:
        """Length of the global force vector: 3 × number of force nodes."""
        return 3 * self.forces.size

    def force_vector(self, f: np.ndarray, b: PETSc.Vec | None = None) -> PETSc.Vec:
        """The right-hand side F of K u = F for global nodal forces ``f``. Collective.

        ``f`` has 3 entries per force node, nodes ordered by input node id
        (``self.forces.node_ids``), components x, y, z.
        """
        f = np.asarray(f, dtype=np.float64)
        if f.shape != (self.n_force_controls,):
            raise LoadError(f"force vector: expected shape ({self.n_force_controls},), "
                            f"got {f.shape}")
        if b is None:
            b = self.K.createVecRight()
        arr = np.zeros(b.getLocalSize())
        self.forces.scatter_into(arr, f.reshape(-1, 3))
        b.setArray(arr)
        return b

    def restrict_to_forces(self, y: PETSc.Vec) -> np.ndarray:
        """Global (3 N_force,) vector of the entries of ``y`` at the force dofs. Collective."""
        return self.forces.values_of(y.getArray(readonly=True)).ravel()

    def pressure_forces(self, pressure: float, boundaries: Sequence[str] | None = None) -> np.ndarray:
        """Consistent nodal forces of a uniform pressure on exterior force boundaries.

        Positive pressure pushes inward. Returns the global force vector. Collective.
        """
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
        f = self.restrict_to_forces(b)
        b.destroy()
        return f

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

    def solve_prescribed(self, displacement: Mapping[str, Callable[[np.ndarray], np.ndarray]
                                                     | np.ndarray],
                         f: np.ndarray | None = None) -> tuple[PETSc.Vec, np.ndarray]:
        """Solve with u prescribed on some boundaries (plus the fixed ones). Collective.

        Args:
            displacement: boundary name → callable mapping coordinates (3, n) to values
                (3, n), or an (N, 3) array of values at ``boundary_nodes(name)``.
            f: Optional nodal forces on the remaining force nodes.

        Returns:
            (u, reactions): the displacement and the global force vector K u at the force
            nodes (the forces that would produce u; on prescribed force nodes the reactions).
        """
        if not displacement:
            raise LoadError("solve_prescribed: no boundary given")
        bcs = list(self.bcs)
        for name, value in displacement.items():
            bnd = self.scene.boundary(name)
            g = dolfinx.fem.Function(self.V)
            if callable(value):
                g.interpolate(value)
            else:
                nodes = self.boundary_nodes(name)
                value = np.asarray(value, dtype=float)
                if value.shape != (nodes.size, 3):
                    raise LoadError(f"prescribed displacement on {name!r}: expected shape "
                                    f"({nodes.size}, 3) in node-id order, got {value.shape}")
                nodes.scatter_into(g.x.array[:3 * self.V.dofmap.index_map.size_local], value)
                g.x.scatter_forward()
            dofs = boundary_blocks(self.V, self.meshdata.facet_tags, [bnd.tag])
            bcs.append(dolfinx.fem.dirichletbc(g, dofs))
        A = dolfinx.fem.petsc.create_matrix(self._a)
        compat.assemble_matrix_into(A, self._a, bcs, 1.0)
        rhs = dolfinx.fem.Function(self.V)  # lifting needs a ghosted vector
        if f is not None:
            fv = self.force_vector(f)
            rhs.x.array[:fv.getLocalSize()] = fv.getArray(readonly=True)
            fv.destroy()
        b = compat.function_vector(rhs)
        compat.apply_lifting(b, [self._a], [bcs])
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        dolfinx.fem.petsc.set_bc(b, bcs)
        opts = {k: v for k, v in SOLVERS["mumps"].items()}
        ksp = self._make_ksp(opts, self._prefix + "dirichlet_")
        ksp.setOperators(A)
        x = A.createVecLeft()
        t0 = time.perf_counter()
        ksp.solve(b, x)
        self._release_options(self._prefix + "dirichlet_")
        self.stats.factorize_s += time.perf_counter() - t0
        self.stats.factorizations += 1
        r = self.K.createVecLeft()
        self.K.mult(x, r)
        reactions = self.restrict_to_forces(r)
        for obj in (ksp, A, r):
            obj.destroy()
        return x, reactions

    def dirichlet_to_neumann(self) -> DirichletToNeumann:
        """The Dirichlet-to-Neumann map of the force nodes at the current E. Collective."""
        return DirichletToNeumann(self)

    # --- output ---------------------------------------------------------------------------------
    def to_function(self, x: PETSc.Vec, name: str = "u") -> dolfinx.fem.Function:
        """A DOLFINx Function holding x (ghosts updated). Collective."""
        u = dolfinx.fem.Function(self.V, name=name)
        n = self.V.dofmap.index_map.size_local * self.V.dofmap.index_map_bs
        u.x.array[:n] = x.getArray(readonly=True)
        u.x.scatter_forward()
        return u

    def surface_triangles(self, name: str) -> np.ndarray:
        """(M, 3) triangles of a moving surface, indexing ``surfaces[name]``. Collective."""
        if name not in self._triangles:
            bnd = self.scene.boundary(name)
            self._triangles[name] = surface_triangles(self.V, self.meshdata.facet_tags, bnd.tag,
                                                      self.surfaces[name], self._node_ids)
        return self._triangles[name]

    def surface_displacement(self, x: PETSc.Vec, name: str) -> np.ndarray:
        """(N, 3) displacement of a moving surface's vertices, in node-id order. Collective."""
        if name not in self.surfaces:
            raise SceneError(f"no moving surface {name!r}; have {sorted(self.surfaces)}")
        return self.surfaces[name].values_of(x.getArray(readonly=True))

    @property
    def dofs(self) -> int:
        """Global number of displacement dofs."""
        im = self.V.dofmap.index_map
        return im.size_global * self.V.dofmap.index_map_bs

    def destroy(self) -> None:
        """Free PETSc objects (collective)."""
        for prefix in list(self._option_keys):
            self._release_options(prefix)
        objs = [self.ksp, self.K, self._K_fact, self._bc_diag, self._work, *self.K_j, *self._rigid,
                self._nullspace]
        if self._krylov is not None:
            objs.append(self._krylov)
        for obj in objs:
            obj.destroy()


class DirichletToNeumann:
    """f = S w: the nodal forces at the force nodes that hold them at displacement w.

    S = K_ff − K_fi K_ii⁻¹ K_if (Schur complement of K(E₀) onto the force dofs, E₀ the E at
    construction) is symmetric positive semi-definite; its kept factorization of K_ii makes
    an application cost one triangular solve. Used to precondition force estimation:
    forces parametrized by the boundary displacement w they produce. Collective.
    """

    def __init__(self, fp: ForwardProblem) -> None:
        self.fp = fp
        self.E0 = fp.E
        self.K0 = fp.K.copy()
        im = fp.V.dofmap.index_map
        first = im.local_range[0]
        blocks = fp.forces.blocks
        self._rows = np.concatenate([3 * blocks + c for c in range(3)]).astype(np.int32)
        rows_global = np.concatenate([3 * (first + blocks) + c for c in range(3)]).astype(np.int32)
        self.KD = fp.K.copy()
        self.KD.zeroRowsColumns(rows_global, diag=1.0)
        self.ksp = fp._make_ksp(dict(SOLVERS["mumps"]), fp._prefix + "dtn_")
        self.ksp.setOperators(self.KD)
        self.ksp.setUp()
        fp._release_options(fp._prefix + "dtn_")
        self._w = self.K0.createVecLeft()
        self._r = self.K0.createVecLeft()
        self._u = self.K0.createVecLeft()

    def apply(self, w: np.ndarray) -> np.ndarray:
        """f = S w for a global force-node displacement vector w (3 N_force,)."""
        fp = self.fp
        fp.force_vector(w, self._w)
        self.K0.mult(self._w, self._r)
        b = self._r
        b.scale(-1.0)
        arr = b.getArray()
        arr[self._rows] = self._w.getArray(readonly=True)[self._rows]
        self.ksp.solve(b, self._u)
        self.K0.mult(self._u, self._r)
        return fp.restrict_to_forces(self._r)

    def displacement_of(self, f: np.ndarray) -> np.ndarray:
        """A w with S w = f: the force-node displacement of K(E₀) u = f (E₀ must be current)."""
        fp = self.fp
        if not np.array_equal(fp.E, self.E0):
            raise SolverError("DirichletToNeumann.displacement_of needs the forward problem at "
                              f"E0 = {self.E0}, it is at {fp.E}")
        u = fp.solve_forces(f, project=True)
        w = fp.restrict_to_forces(u)
        u.destroy()
        return w

    def destroy(self) -> None:
        for obj in (self.K0, self.KD, self.ksp, self._w, self._r, self._u):
            obj.destroy()
